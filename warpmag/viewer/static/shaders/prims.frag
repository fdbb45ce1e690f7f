// Ray cast of one scene primitive (splat.ray_box, ray_tube, ray_sphere_local): box, capped
// hollow cylinder along local z (inner radius 0: solid), or sphere. Magnets show their poles
// (north red, south blue: splat.POLE_*_COLOR); the paper's grain noise is left out.
uniform vec3 u_pc;
uniform vec4 u_pq;
uniform int u_kind;      // 0 box, 1 tube, 2 sphere
uniform vec3 u_psize;    // box: half extents; tube: (outer r, inner r, half height); sphere: (r, 0, 0)
uniform vec3 u_pole;     // world north-pole direction, zero for a plain colour
uniform vec3 u_pcolor;   // linear RGB
uniform vec3 u_pmat;     // (roughness, metallic, grain)
out vec4 fragColor;

const float T_MISS = 1.0e30;

float rayBox(vec3 o, vec3 d, vec3 half_, out vec3 nOut) {
    float tNear = -1.0e30, tFar = 1.0e30;
    vec3 nNear = vec3(0.0), nFar = vec3(0.0);
    for (int k = 0; k < 3; k++) {
        if (abs(d[k]) < 1.0e-12) {
            if (abs(o[k]) > half_[k]) { nOut = nNear; return T_MISS; }
        } else {
            float inv = 1.0 / d[k];
            float t1 = (-half_[k] - o[k]) * inv;
            float t2 = (half_[k] - o[k]) * inv;
            vec3 nk = vec3(0.0);
            nk[k] = -sign(d[k]);
            if (min(t1, t2) > tNear) { tNear = min(t1, t2); nNear = nk; }
            if (max(t1, t2) < tFar) { tFar = max(t1, t2); nFar = -nk; }
        }
    }
    nOut = nNear;
    if (tNear > tFar) return T_MISS;
    if (tNear > 0.0) return tNear;
    if (tFar > 0.0) { nOut = nFar; return tFar; }
    return T_MISS;
}

float rayTube(vec3 o, vec3 d, vec3 size, out vec3 nOut) {
    float rOut = size.x, rIn = size.y, hh = size.z;
    float best = T_MISS;
    nOut = vec3(0.0, 0.0, 1.0);
    float a = d.x * d.x + d.y * d.y;
    if (a > 1.0e-20) {
        float b = o.x * d.x + o.y * d.y;
        float cc = o.x * o.x + o.y * o.y;
        for (int wall = 0; wall < 2; wall++) {
            float r = wall == 0 ? rOut : rIn;
            float sgn = wall == 0 ? 1.0 : -1.0;
            if (r > 0.0) {
                float disc = b * b - a * (cc - r * r);
                if (disc >= 0.0) {
                    float sq = sqrt(disc);
                    for (int root = 0; root < 2; root++) {
                        float t = root == 0 ? (-b - sq) / a : (-b + sq) / a;
                        float z = o.z + t * d.z;
                        if (t > 0.0 && t < best && abs(z) <= hh) {
                            vec3 p = o + d * t;
                            best = t;
                            nOut = normalize(vec3(p.xy, 0.0)) * sgn;
                        }
                    }
                }
            }
        }
    }
    if (abs(d.z) > 1.0e-20) {
        for (int cap = 0; cap < 2; cap++) {
            float zc = cap == 0 ? hh : -hh;
            float t = (zc - o.z) / d.z;
            vec3 p = o + d * t;
            float rho2 = dot(p.xy, p.xy);
            if (t > 0.0 && t < best && rho2 <= rOut * rOut && rho2 >= rIn * rIn) {
                best = t;
                nOut = vec3(0.0, 0.0, sign(zc));
            }
        }
    }
    return best;
}

float raySphere(vec3 o, vec3 d, float r, out vec3 nOut) {
    float t0 = -dot(o, d);
    vec3 p = o + d * t0;
    float disc = r * r - dot(p, p);
    nOut = vec3(0.0, 0.0, 1.0);
    if (disc < 0.0) return T_MISS;
    float sq = sqrt(disc);
    float t = t0 - sq;
    if (t <= 0.0) t = t0 + sq;
    if (t <= 0.0) return T_MISS;
    nOut = normalize(o + d * t);
    return t;
}

void main() {
    vec3 o, d;
    eyeRay(o, d);
    vec3 ol = quatRotateInv(u_pq, o - u_pc);
    vec3 dl = quatRotateInv(u_pq, d);
    vec3 nl;
    float t;
    if (u_kind == 0) t = rayBox(ol, dl, u_psize, nl);
    else if (u_kind == 1) t = rayTube(ol, dl, u_psize, nl);
    else t = raySphere(ol, dl, u_psize.x, nl);
    if (t >= T_MISS) discard;
    vec3 n = quatRotate(u_pq, nl);
    vec3 hit = o + d * t;
    vec3 albedo = u_pcolor;
    if (dot(u_pole, u_pole) > 0.0) {
        albedo = dot(hit - u_pc, u_pole) >= 0.0 ? vec3(0.62, 0.06, 0.05) : vec3(0.05, 0.12, 0.50);
    }
    vec3 view = -d;
    if (dot(n, view) < 0.0) n = -n;
    if (!writeDepth(hit)) discard;
    fragColor = vec4(linearToSrgb(surfaceRadiance(albedo, u_pmat, n, view)), 1.0);
}
