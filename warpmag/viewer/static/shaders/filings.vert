// One filing per two indexed triangles (4 vertices: gl_VertexID >> 2 is the filing, its low two
// bits the corner) or per point sprite (POINTS defined; gl_VertexID is the filing), both
// covering the tight screen bound of its projected ellipsoid; the fragment shader
// (filings.frag) ray-casts the ellipsoid in either. All filings are one non-instanced draw.
//
// Vertex pulling. The filing's data is fetched from textures (texelFetch at the filing's
// index: TEX_SHIFT below) rather than from instanced attributes: in SwiftShader, the CPU WebGL
// the page is tested and timed in, an instanced draw costs per instance about what a draw
// costs, whatever its shaders do; an instanced draw of 100,000 culled point sprites took 2.7 to
// 14 s there, the same count drawn without instancing 20 to 100 ms (docs/viewer.md). Indexed
// triangles, 4 vertex invocations a filing, cost about 30 % less vertex time there than 6
// unindexed. On a GPU, fetching a few texels a vertex costs about what instanced attributes do.
//
// Points and quads. The paper draws one GL_POINT per ellipsoid. A point sprite is square and
// its size is capped by the hardware (ALIASED_POINT_SIZE_RANGE: 64..2048 px on GPUs, 1023 in
// SwiftShader), and a point whose centre leaves the screen may be dropped whole; a quad has
// neither limit and can be the exact rectangle, at 4 vertex invocations per filing instead of
// one. Quads are the default. With ?points=1 the page draws filings as points while they are
// small (at most u_pointMax px) and wholly on screen and as quads otherwise, issuing the quad
// pass only when a filing can be that large (told from the largest semi-axis and the nearest
// depth, no per-filing work on the CPU).
//
// The rectangle is the tight screen bound of the ellipsoid's silhouette, as the offline
// renderer's splat_rect_tight (docs/design/rendering.md, "Tight bounds"): with S = Mc Mc^T the
// ellipsoid's shape in camera axes and c its centre, orthographic half extents are sqrt(Sxx),
// sqrt(Syy); perspective bounds x/z = k0 + delta solve alpha delta^2 - 2 beta delta - gamma = 0
// (alpha = cz^2 - Szz, beta = k0 Szz - Sxz, gamma = Sxx - 2 k0 Sxz + k0^2 Szz), free of the
// float32 cancellation that expanding the dual quadric suffers.
// textures are 2^TEX_SHIFT texels wide (defined by viewer.js: 11), filing i at (i & (W - 1), i >> TEX_SHIFT)
uniform highp sampler2D u_posTex;   // centres [m] (RGB32F)
uniform highp sampler2D u_quatTex;  // (x, y, z, w), body to world (RGBA16F or RGBA32F)
uniform highp sampler2D u_axesTex;  // semi-axes (a, b, c) [m] along body x, y, z (RGB32F)
uniform highp sampler2D u_valueTex; // colour value: angle [deg] or |B| [T] (R16F or R32F)

uniform int u_colorMode;   // 0 iron, 1 alignment angle, 2 |B| (log10 over u_range)
uniform vec2 u_range;      // log10 |B| mapped to 0 and 1
uniform vec3 u_iron;       // sRGB
uniform vec3 u_cmap[11];   // viridis stops (sRGB), as render.renderer.colormap
uniform int u_split;       // 1: points take the small on-screen filings, quads the rest; 0: this pass takes all
uniform float u_pointMax;  // [px] largest point sprite side
uniform int u_oriented;    // 1: quads along the silhouette ellipse's axes; 0: its axis-aligned box

flat out vec3 v_c;                  // centre relative to the eye
flat out vec3 v_m0, v_m1, v_m2;     // rows of M^-1 = diag(1/a, 1/b, 1/c) R^T
flat out vec3 v_albedo;             // linear RGB

vec3 colormap(float v) {
    float x = clamp(v, 0.0, 1.0) * 10.0;
    int i = min(int(floor(x)), 9);
    return mix(u_cmap[i], u_cmap[i + 1], x - float(i));
}

void cull() {
    gl_Position = vec4(2.0, 2.0, 2.0, 1.0); // outside the clip volume: nothing is rasterised
}

// Bounds of x/z (or y/z) of the perspective silhouette; false when it reaches behind the eye.
bool perspectiveBounds(float cx, float cz, float sxx, float sxz, float szz, out vec2 k) {
    float alpha = cz * cz - szz;
    if (alpha <= 0.0) return false;
    float k0 = cx / cz;
    float beta = k0 * szz - sxz;
    float gamma = sxx - 2.0 * k0 * sxz + k0 * k0 * szz;
    float sq = sqrt(max(beta * beta + alpha * gamma, 0.0));
    k = vec2(k0 + (beta - sq) / alpha, k0 + (beta + sq) / alpha);
    return true;
}

void main() {
#ifdef POINTS
    int id = gl_VertexID;
#else
    int id = gl_VertexID >> 2; // indexed: 4 i + (0, 1, 2), 4 i + (2, 1, 3)
    int corner = gl_VertexID & 3;
#endif
    ivec2 tc = ivec2(id & ((1 << TEX_SHIFT) - 1), id >> TEX_SHIFT);
    vec3 a_pos = texelFetch(u_posTex, tc, 0).xyz;
    vec4 a_quat = texelFetch(u_quatTex, tc, 0);
    vec3 a_axes = texelFetch(u_axesTex, tc, 0).xyz;
    float ql = length(a_quat);
    vec3 rel = a_pos - u_eye;
    if (!(ql > 0.5) || any(isnan(a_pos)) || any(isinf(a_pos)) || !(a_axes.z > 0.0)) { cull(); return; }
    vec4 q = a_quat / ql;
    vec3 ex = quatRotate(q, vec3(1.0, 0.0, 0.0));
    vec3 ey = quatRotate(q, vec3(0.0, 1.0, 0.0));
    vec3 ez = quatRotate(q, vec3(0.0, 0.0, 1.0));
    v_c = rel;
    v_m0 = ex / a_axes.x;
    v_m1 = ey / a_axes.y;
    v_m2 = ez / a_axes.z;

    // columns of Mc = (camera axes) R diag(a, b, c)
    vec3 c0 = vec3(dot(u_right, ex), dot(u_up, ex), dot(u_fwd, ex)) * a_axes.x;
    vec3 c1 = vec3(dot(u_right, ey), dot(u_up, ey), dot(u_fwd, ey)) * a_axes.y;
    vec3 c2 = vec3(dot(u_right, ez), dot(u_up, ez), dot(u_fwd, ez)) * a_axes.z;
    float sxx = c0.x * c0.x + c1.x * c1.x + c2.x * c2.x;
    float syy = c0.y * c0.y + c1.y * c1.y + c2.y * c2.y;
    float szz = c0.z * c0.z + c1.z * c1.z + c2.z * c2.z;
    float sxz = c0.x * c0.z + c1.x * c1.z + c2.x * c2.z;
    float syz = c0.y * c0.z + c1.y * c1.z + c2.y * c2.z;
    float sxy = c0.x * c0.y + c1.x * c1.y + c2.x * c2.y;
    vec3 cc = vec3(dot(rel, u_right), dot(rel, u_up), dot(rel, u_fwd));

    vec2 lo, hi;
    bool whole = false; // the quad covers the whole screen
    if (u_ortho == 1) {
        if (cc.z + sqrt(szz) <= 0.0) { cull(); return; } // wholly behind the image plane
        vec2 h = vec2(sqrt(sxx), sqrt(syy));
        lo = (cc.xy - h) / u_half;
        hi = (cc.xy + h) / u_half;
    } else {
        vec2 kx, ky;
        if (perspectiveBounds(cc.x, cc.z, sxx, sxz, szz, kx) && perspectiveBounds(cc.y, cc.z, syy, syz, szz, ky)) {
            if (cc.z <= 0.0) { cull(); return; } // wholly behind the eye
            lo = vec2(kx.x, ky.x) / u_half;
            hi = vec2(kx.y, ky.y) / u_half;
        } else if (cc.z > 0.0) {
            lo = vec2(-1.0); // the eye is inside or beside it: the whole screen
            hi = vec2(1.0);
            whole = true;
        } else { cull(); return; }
    }
    if (hi.x < -1.0 || lo.x > 1.0 || hi.y < -1.0 || lo.y > 1.0) { cull(); return; }
    vec2 sizePx = 0.5 * (hi - lo) * u_viewport;
    float side = max(sizePx.x, sizePx.y);
    bool small = side <= u_pointMax && all(greaterThanEqual(lo, vec2(-1.0))) && all(lessThanEqual(hi, vec2(1.0)));
#ifdef POINTS
    if (u_split == 1 && !small) { cull(); return; }
    gl_Position = vec4(0.5 * (lo + hi), 0.0, 1.0);
    gl_PointSize = side + 1.0; // half a pixel of margin each side (sizes may be rounded)
#else
    if (u_split == 1 && small) { cull(); return; }
    vec2 uv = vec2(float(corner & 1), float(corner >> 1));
    if (u_oriented == 1 && !whole) {
        // The silhouette's ellipse: centre x0 and shape E (x - x0)^T E^-1 (x - x0) <= 1, in
        // image-plane units (x/z, or metres when orthographic). Perspective: the silhouette's
        // dual conic is c c^T - S; divided by alpha = cz^2 - Szz it gives x0 = (cz u - s) / alpha
        // and alpha^2 E = Szz u u^T - cz (u s^T + s u^T) + s s^T + alpha Sxy (u = c.xy,
        // s = (Sxz, Syz)): the diagonal is the alpha gamma + beta^2 of the rectangle above, so
        // the same numbers and no cancellation. The quad is the rectangle along E's axes (in
        // pixels, where the screen's aspect is 1): pi/4 of it is silhouette, against pi ab /
        // (the axis-aligned box) for a tilted filing.
        vec2 x0;
        vec3 e; // (Exx, Exy, Eyy)
        if (u_ortho == 1) {
            x0 = cc.xy;
            e = vec3(sxx, sxy, syy);
        } else {
            float alpha = cc.z * cc.z - szz;
            vec2 sv = vec2(sxz, syz);
            x0 = (cc.z * cc.xy - sv) / alpha;
            e = (szz * vec3(cc.x * cc.x, cc.x * cc.y, cc.y * cc.y) - cc.z * vec3(2.0 * cc.x * sv.x, cc.x * sv.y + sv.x * cc.y, 2.0 * cc.y * sv.y)
                 + vec3(sv.x * sv.x, sv.x * sv.y, sv.y * sv.y) + alpha * vec3(sxx, sxy, syy)) / (alpha * alpha);
        }
        vec2 g = 0.5 * u_viewport / u_half; // pixels per image-plane unit
        e *= vec3(g.x * g.x, g.x * g.y, g.y * g.y);
        float m = 0.5 * (e.x + e.z);
        float r = length(vec2(0.5 * (e.x - e.z), e.y));
        float l1 = m + r;
        // half sides [px]: the minor one kept above round-off (1e-5 of the major eigenvalue is
        // far above float32's error in m - r), both with a twentieth of a pixel of margin
        vec2 h = sqrt(vec2(l1, max(m - r, 0.0) + 1.0e-5 * l1)) + 0.05;
        float th = 0.5 * atan(2.0 * e.y, e.x - e.z);
        vec2 v1 = vec2(cos(th), sin(th));
        vec2 v2 = vec2(-v1.y, v1.x);
        vec2 off = (2.0 * uv.x - 1.0) * h.x * v1 + (2.0 * uv.y - 1.0) * h.y * v2; // [px]
        gl_Position = vec4(x0 / u_half + off / (0.5 * u_viewport), 0.0, 1.0);
    } else {
        vec2 pad = 0.1 / u_viewport; // a twentieth of a pixel against round-off (the ray test is exact)
        lo = max(lo - pad, vec2(-1.01));
        hi = min(hi + pad, vec2(1.01));
        gl_Position = vec4(mix(lo, hi, uv), 0.0, 1.0);
    }
#endif

    vec3 srgb = u_iron;
    float a_value = u_colorMode == 0 ? 0.0 : texelFetch(u_valueTex, tc, 0).r;
    if (u_colorMode == 1 && !isnan(a_value)) {
        srgb = colormap(cos(radians(a_value))); // |cos| of the angle: color_by_alignment
    } else if (u_colorMode == 2 && a_value > 0.0) {
        float span = u_range.y > u_range.x ? u_range.y - u_range.x : 1.0;
        srgb = colormap((log(a_value) / log(10.0) - u_range.x) / span); // color_by_magnitude(log=True)
    }
    v_albedo = srgbToLinear(srgb);
}
