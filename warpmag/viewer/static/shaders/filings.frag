// The paper's fragment program (Klein & Ertl, 4.1-4.2): the eye ray through this pixel, moved
// into the ellipsoid's unit-sphere space, solved as eq. 7; misses are discarded, hits write the
// exact depth and are lit at the sphere point's normal mapped back by M^-T. The ray origin is
// first slid to the point nearest the centre (t0), as splat.ellipsoid_ray_local does, so the
// quadratic's numbers are O(1) in float32 however far the eye is.
flat in vec3 v_c;
flat in vec3 v_m0, v_m1, v_m2;
flat in vec3 v_albedo;
uniform vec3 u_material; // (roughness, metallic, -) of iron
out vec4 fragColor;

void main() {
    vec3 o, d;
    eyeRay(o, d);
    float t0 = dot(v_c - o, d);
    vec3 p = o + d * t0 - v_c;
    vec3 e = vec3(dot(p, v_m0), dot(p, v_m1), dot(p, v_m2));
    vec3 dd = vec3(dot(d, v_m0), dot(d, v_m1), dot(d, v_m2));
    float qa = dot(dd, dd);
    float qb = dot(e, dd);
    float qc = dot(e, e) - 1.0;
    float disc = qb * qb - qa * qc;
    if (disc < 0.0) discard;
    float sq = sqrt(disc);
    float s = (-qb - sq) / qa;
    if (t0 + s <= 0.0) {
        s = (-qb + sq) / qa;
        if (t0 + s <= 0.0) discard;
    }
    vec3 so = e + dd * s;
    vec3 n = normalize(so.x * v_m0 + so.y * v_m1 + so.z * v_m2);
    vec3 view = -d;
    if (dot(n, view) < 0.0) n = -n;
    if (!writeDepth(o + d * (t0 + s))) discard;
    fragColor = vec4(linearToSrgb(surfaceRadiance(v_albedo, u_material, n, view)), 1.0);
}
