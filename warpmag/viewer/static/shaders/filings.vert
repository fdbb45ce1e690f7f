// One filing per instance: a point sprite (POINTS defined) or a 4-vertex quad (a triangle
// strip; gl_VertexID picks the corner), both covering the tight screen rectangle of its
// projected ellipsoid; the fragment shader (filings.frag) ray-casts the ellipsoid in either.
//
// Points and quads. The paper draws one GL_POINT per ellipsoid. A point sprite is square and
// its size is capped by the hardware (ALIASED_POINT_SIZE_RANGE: 64..2048 px on GPUs, 1023 in
// SwiftShader), and a point whose centre leaves the screen may be dropped whole; a quad has
// neither limit and can be the exact rectangle, at 4 vertex invocations per filing instead of
// one. Quads are the default. With ?points=1 the page draws filings as points while they are
// small (at most u_pointMax px) and wholly on screen and as quads otherwise, issuing the quad
// pass only when a filing can be that large (told from the largest semi-axis and the nearest
// depth, no per-filing work on the CPU). Measured in SwiftShader at 100,000 filings both took
// the same time a frame (docs/viewer.md), so the fewer vertex invocations bought nothing there.
//
// The rectangle is the tight screen bound of the ellipsoid's silhouette, as the offline
// renderer's splat_rect_tight (docs/design/rendering.md, "Tight bounds"): with S = Mc Mc^T the
// ellipsoid's shape in camera axes and c its centre, orthographic half extents are sqrt(Sxx),
// sqrt(Syy); perspective bounds x/z = k0 + delta solve alpha delta^2 - 2 beta delta - gamma = 0
// (alpha = cz^2 - Szz, beta = k0 Szz - Sxz, gamma = Sxx - 2 k0 Sxz + k0^2 Szz), free of the
// float32 cancellation that expanding the dual quadric suffers.
layout(location = 0) in vec3 a_pos;    // centre [m]
layout(location = 1) in vec4 a_quat;   // (x, y, z, w), body to world (float16 or float32)
layout(location = 2) in vec3 a_axes;   // semi-axes (a, b, c) [m] along body x, y, z
layout(location = 3) in float a_value; // colour value: angle [deg] or |B| [T]

uniform int u_colorMode;   // 0 iron, 1 alignment angle, 2 |B| (log10 over u_range)
uniform vec2 u_range;      // log10 |B| mapped to 0 and 1
uniform vec3 u_iron;       // sRGB
uniform vec3 u_cmap[11];   // viridis stops (sRGB), as render.renderer.colormap
uniform int u_split;       // 1: points take the small on-screen filings, quads the rest; 0: this pass takes all
uniform float u_pointMax;  // [px] largest point sprite side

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
    vec3 cc = vec3(dot(rel, u_right), dot(rel, u_up), dot(rel, u_fwd));

    vec2 lo, hi;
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
    vec2 pad = 0.1 / u_viewport; // a twentieth of a pixel against round-off (the ray test is exact)
    lo = max(lo - pad, vec2(-1.01));
    hi = min(hi + pad, vec2(1.01));
    vec2 uv = vec2(float(gl_VertexID & 1), float(gl_VertexID >> 1));
    gl_Position = vec4(mix(lo, hi, uv), 0.0, 1.0);
#endif

    vec3 srgb = u_iron;
    if (u_colorMode == 1 && !isnan(a_value)) {
        srgb = colormap(cos(radians(a_value))); // |cos| of the angle: color_by_alignment
    } else if (u_colorMode == 2 && a_value > 0.0) {
        float span = u_range.y > u_range.x ? u_range.y - u_range.x : 1.0;
        srgb = colormap((log(a_value) / log(10.0) - u_range.x) / span); // color_by_magnitude(log=True)
    }
    v_albedo = srgbToLinear(srgb);
}
