// Shared by every shader of the viewer (prepended after "#version 300 es" and the precision).
// The camera is the offline renderer's (render/camera.py): unit right, up, forward vectors, and
// half extents (tangents of the half fields of view, or half sizes [m] when orthographic).
// Positions are handled relative to the eye, so float32 keeps sub-micrometre detail.
uniform vec3 u_eye;
uniform vec3 u_right;
uniform vec3 u_up;
uniform vec3 u_fwd;
uniform vec2 u_half;     // (half_w, half_h)
uniform int u_ortho;     // 1 orthographic, 0 perspective
uniform vec2 u_viewport; // drawing buffer (W, H) [px]
uniform vec2 u_depth;    // (near, far) along forward [m]

// The offline renderer's light (Renderer.render, splat.surface_radiance), without its shadows.
uniform vec3 u_lightDir;
uniform vec3 u_lightColor;
uniform vec3 u_sky;
uniform vec3 u_ground;

const float PI = 3.14159265358979;

// NDC depth of a point at distance ze along the forward axis (OpenGL's projections).
float ndcDepth(float ze) {
    float n = u_depth.x, f = u_depth.y;
    if (u_ortho == 1) return 2.0 * (ze - n) / (f - n) - 1.0;
    return (f + n) / (f - n) - 2.0 * f * n / ((f - n) * ze);
}

// Clip coordinates of a point given relative to the eye (linear: fine for interpolated geometry).
vec4 clipOf(vec3 rel) {
    float x = dot(rel, u_right), y = dot(rel, u_up), z = dot(rel, u_fwd);
    float n = u_depth.x, f = u_depth.y;
    if (u_ortho == 1) return vec4(x / u_half.x, y / u_half.y, 2.0 * (z - n) / (f - n) - 1.0, 1.0);
    return vec4(x / u_half.x, y / u_half.y, (f + n) / (f - n) * z - 2.0 * f * n / (f - n), z);
}

#ifdef FRAGMENT
// The eye ray through this fragment's pixel centre (splat.camera_ray): origin relative to the
// eye, unit direction. gl_FragCoord holds pixel centres; its y runs up, as the offline sy does.
void eyeRay(out vec3 o, out vec3 d) {
    vec2 s = 2.0 * gl_FragCoord.xy / u_viewport - 1.0;
    if (u_ortho == 1) {
        o = u_right * (s.x * u_half.x) + u_up * (s.y * u_half.y);
        d = u_fwd;
    } else {
        o = vec3(0.0);
        d = normalize(u_fwd + u_right * (s.x * u_half.x) + u_up * (s.y * u_half.y));
    }
}

// Write the exact depth of a hit (relative to the eye); false when it lies outside near..far.
bool writeDepth(vec3 hit) {
    float z = ndcDepth(dot(hit, u_fwd));
    if (!(abs(z) <= 1.0)) return false;
    gl_FragDepth = 0.5 * z + 0.5;
    return true;
}
#endif

vec3 srgbToLinear(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(c / 12.92, pow((c + 0.055) / 1.055, vec3(2.4)), step(vec3(0.04045), c));
}

vec3 linearToSrgb(vec3 c) {
    c = clamp(c, 0.0, 1.0);
    return mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(vec3(0.0031308), c));
}

vec3 quatRotate(vec4 q, vec3 v) {
    vec3 t = 2.0 * cross(q.xyz, v);
    return v + q.w * t + cross(q.xyz, t);
}

vec3 quatRotateInv(vec4 q, vec3 v) {
    return quatRotate(vec4(-q.xyz, q.w), v);
}

// splat.surface_radiance with full visibility: Blinn-Phong with a metallic split and a
// sky/ground ambient; material = (roughness, metallic, -). Linear RGB.
vec3 surfaceRadiance(vec3 albedo, vec3 material, vec3 n, vec3 view) {
    float rough = material.x;
    float metal = material.y;
    vec3 L = u_lightDir;
    float ndl = max(dot(n, L), 0.0);
    vec3 h = normalize(L + view);
    float shininess = 2.0 / max(rough * rough * rough * rough, 1.0e-4) - 2.0;
    vec3 specCol = vec3(0.04) * (1.0 - metal) + albedo * metal;
    float ndh = max(dot(n, h), 0.0);
    vec3 spec = specCol * ((shininess + 8.0) / (8.0 * PI) * pow(ndh, shininess));
    vec3 diffuse = albedo * ((1.0 - metal) / PI);
    vec3 direct = (diffuse + spec) * u_lightColor * ndl;
    float skyW = 0.5 + 0.5 * n.z;
    vec3 amb = u_sky * skyW + u_ground * (1.0 - skyW);
    vec3 refl = n * (2.0 * dot(n, view)) - view;
    float envW = 0.5 + 0.5 * refl.z;
    vec3 env = u_sky * envW + u_ground * (1.0 - envW);
    vec3 ambient = albedo * (1.0 - metal) * amb + specCol * env * (0.6 + 0.4 * (1.0 - rough));
    return direct + ambient;
}
