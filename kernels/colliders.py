"""Ellipsoid contacts with static convex colliders: capsules, cylinders and boxes.

Conventions: a collider is a kind, a centre ``c_K`` [m], a unit quaternion ``q_K`` (x, y, z, w;
body to world) and a size vector [m]: capsule (half-length L of its segment along body z,
radius r, 0); cylinder (half-height L along body z, radius R, 0); box (half extents along body
x, y, z). The normal ``n`` points from the ellipsoid into the collider (the particle is pushed
along -n); depth > 0 when they overlap.

**Depth.** As for two ellipsoids (docs/design/contacts.md), the penetration depth along the
common normal is ``min over unit n of phi(n)``, with
``phi(n) = h_E(n) + h_K(-n) - n . (c_K - c_E)`` and ``h`` the support functions. For the
colliders ``h_K`` is only piecewise smooth (it has kinks exactly at the typical minimisers: a face
normal, a normal perpendicular to an edge), so a Newton iteration on ``n`` is the wrong tool.
Instead, every minimiser lies in the normal cone of one feature of the collider, and on that
cone ``phi`` reduces to a problem with a closed-form or 1-D answer:

* a face (box faces, cylinder ends): ``n`` is minus the face normal;
* an edge or axis line (box edges, capsule and cylinder sides, direction ``e``): ``n`` is
  perpendicular to ``e`` and minimises the 2-D support gap of the ellipsoid's shadow along ``e``
  (an ellipse) against the line's trace, i.e. the normal of the closest point of that ellipse to
  a point (a 2-D point-ellipse problem);
* a point (box vertices, capsule end-cap centres): ``n`` is the ellipsoid's normal at its point
  closest to the vertex (a 3-D point-ellipsoid problem);
* a rim circle (cylinder ends): the rim's support function R |P u| is smooth on its cone, so a
  safeguarded Riemannian Newton on ``n`` (seeded by the normal at the rim point deepest in the
  ellipsoid, from a golden-section search over the rim angle) finds it. The deepest rim point
  alone is not enough: unlike a straight edge the rim curves back into the translated body, so
  that max-min is only a lower bound (measured: 0.6 c too shallow on a random pose).

The point-ellipse(oid) problems are solved exactly (Eberly, "Distance from a point to an
ellipse, an ellipsoid, or a hyperellipsoid"): the closest point is x_i = a_i^2 p_i / (a_i^2 + t)
with t the root in (-a_min^2, inf) of F(t) = sum (a_i p_i / (a_i^2 + t))^2 - 1, which is convex and
decreasing there, so Newton started left of the root at max_i(a_i |p_i| - a_i^2) climbs to it
monotonically; that root gives the global closest point for points inside and outside.
Each candidate normal is then scored with the *exact* ``phi`` (full support function, float64,
because phi is a difference of lengths of order |c_K - c_E|): a candidate from the wrong cone
only scores higher, so the minimum over candidates is the depth whenever the minimiser's
feature is among them, and an upper bound of the depth otherwise. Candidates are pruned by exact
bounding tests (the ellipsoid lies in the ball of radius a about its centre).

Contact point: half-way into the overlap, ``c_E + s_E(n) - depth/2 n``. R* for the Hertz law is
the ellipsoid's Gaussian curvature radius at ``c_E + s_E(n)``, combined with the end-cap radius
of a capsule when the cap is the contact feature; flat faces, sides (Gaussian curvature 0) and
sharp edges count as flat, like the plate.
"""

import warp as wp

from .contact_law import ContactMaterial, raise_scale_demand, static_contact_wrench
from .math import ellipsoid_gaussian_radius, ellipsoid_support, sphere_newton_step

wp.set_module_options({"enable_backward": False})

COLLIDER_CAPSULE = wp.constant(0)
COLLIDER_CYLINDER = wp.constant(1)
COLLIDER_BOX = wp.constant(2)

CLOSEST_ITER_MAX = wp.constant(40)  # Newton steps on t (monotone; 5-10 typical)
CLOSEST_TOL = wp.constant(1.0e-7)  # [-] relative step in t below which the root is reached
RIM_ITER_MAX = wp.constant(40)  # golden-section steps over the rim angle (bracket / 1.6^40)
INV_GOLDEN = wp.constant(0.6180339887)  # [-] (sqrt(5) - 1) / 2
RIM_NEWTON_MAX = wp.constant(8)  # Newton steps refining a rim normal
FLAT_RADIUS = wp.constant(1.0e30)  # [m] curvature radius of flat or sharp collider features


# ---------------------------------------------------------------------------------------------
# Point - ellipsoid / ellipse closest points (body frame, centred)
# ---------------------------------------------------------------------------------------------


@wp.func
def ellipsoid_closest_point(p: wp.vec3, h: wp.vec3):
    """Closest point on the ellipsoid surface sum (x_i / h_i)^2 = 1 to ``p`` (body frame), h_2 smallest.

    Returns:
        (x, sd): the closest surface point [m] and the signed distance [m] (negative inside).
    """
    s = h[2]
    pn = p / s
    an = h / s
    a2 = wp.cw_mul(an, an)
    t = wp.max(wp.max(an[0] * wp.abs(pn[0]) - a2[0], an[1] * wp.abs(pn[1]) - a2[1]), an[2] * wp.abs(pn[2]) - a2[2])
    x = wp.vec3(0.0)
    degenerate = bool(False)
    if t <= -a2[2] + 1.0e-6:
        # p on the minor axis' plane (p_z = 0) and deep inside: the root may sit at the pole t = -c^2
        g0 = an[0] * pn[0] / (a2[0] - a2[2])
        g1 = an[1] * pn[1] / wp.max(a2[1] - a2[2], 1.0e-12)
        if g0 * g0 + g1 * g1 <= 1.0:
            degenerate = True
            x0 = a2[0] * pn[0] / (a2[0] - a2[2])
            x1 = a2[1] * pn[1] / wp.max(a2[1] - a2[2], 1.0e-12)
            rest = wp.max(1.0 - (x0 / an[0]) * (x0 / an[0]) - (x1 / an[1]) * (x1 / an[1]), 0.0)
            x = wp.vec3(x0, x1, wp.sign(pn[2] + 1.0e-30) * an[2] * wp.sqrt(rest))
        t = -a2[2] + 1.0e-6
    if not degenerate:
        for _it in range(CLOSEST_ITER_MAX):
            d = a2 + wp.vec3(t)
            g = wp.cw_div(wp.cw_mul(an, pn), d)
            f = wp.dot(g, g) - 1.0
            if f <= 0.0:
                break
            fp = -2.0 * (g[0] * g[0] / d[0] + g[1] * g[1] / d[1] + g[2] * g[2] / d[2])
            step = -f / fp
            t = t + step
            if step <= CLOSEST_TOL * (1.0 + wp.abs(t)):
                break
        x = wp.cw_div(wp.cw_mul(a2, pn), a2 + wp.vec3(t))
    # sign: outside when sum (p_i / a_i)^2 > 1
    q = wp.cw_div(pn, an)
    sd = wp.length(pn - x) * s
    if wp.dot(q, q) < 1.0:
        sd = -sd
    return x * s, sd


@wp.func
def ellipse_closest_point(p: wp.vec2, h: wp.vec2):
    """Closest point on the ellipse (x/h_0)^2 + (y/h_1)^2 = 1 to ``p`` (h_0 >= h_1): as above in 2-D."""
    s = h[1]
    pn = p / s
    an = h / s
    a2 = wp.cw_mul(an, an)
    t = wp.max(an[0] * wp.abs(pn[0]) - a2[0], an[1] * wp.abs(pn[1]) - a2[1])
    x = wp.vec2(0.0)
    degenerate = bool(False)
    if t <= -a2[1] + 1.0e-6:
        gap = wp.max(a2[0] - a2[1], 1.0e-12)
        x0 = a2[0] * pn[0] / gap
        if an[0] * wp.abs(pn[0]) / gap <= 1.0:
            degenerate = True
            rest = wp.max(1.0 - (x0 / an[0]) * (x0 / an[0]), 0.0)
            x = wp.vec2(x0, wp.sign(pn[1] + 1.0e-30) * an[1] * wp.sqrt(rest))
        t = -a2[1] + 1.0e-6
    if not degenerate:
        for _it in range(CLOSEST_ITER_MAX):
            d = a2 + wp.vec2(t)
            g = wp.cw_div(wp.cw_mul(an, pn), d)
            f = wp.dot(g, g) - 1.0
            if f <= 0.0:
                break
            fp = -2.0 * (g[0] * g[0] / d[0] + g[1] * g[1] / d[1])
            step = -f / fp
            t = t + step
            if step <= CLOSEST_TOL * (1.0 + wp.abs(t)):
                break
        x = wp.cw_div(wp.cw_mul(a2, pn), a2 + wp.vec2(t))
    return x * s


# ---------------------------------------------------------------------------------------------
# Candidate normals (world frame, from the ellipsoid into the collider)
# ---------------------------------------------------------------------------------------------


@wp.func
def point_candidate_normal(c: wp.vec3, q: wp.quat, h: wp.vec3, p: wp.vec3):
    """Normal of the ellipsoid at its point closest to the world point ``p`` (outward, world)."""
    pb = wp.quat_rotate_inv(q, p - c)
    x, sd = ellipsoid_closest_point(pb, h)
    nb = wp.cw_div(x, wp.cw_mul(h, h))
    return wp.quat_rotate(q, wp.normalize(nb)), sd


@wp.func
def line_candidate_normal(c: wp.vec3, q: wp.quat, h: wp.vec3, p: wp.vec3, e: wp.vec3):
    """Normal perpendicular to ``e`` minimising the support gap of the ellipsoid against the line p + s e.

    The ellipsoid's shadow along e is the ellipse with 2x2 shape matrix U^T S U (S = R diag(h^2) R^T,
    U a basis of the plane normal to e); the answer is its outward normal at the point closest to
    the line's trace.
    """
    eb = wp.quat_rotate_inv(q, e)
    helper = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(eb[0]) > 0.6:
        helper = wp.vec3(0.0, 1.0, 0.0)
    u1 = wp.normalize(wp.cross(eb, helper))
    u2 = wp.cross(eb, u1)
    h2 = wp.cw_mul(h, h)
    s11 = wp.dot(u1, wp.cw_mul(h2, u1))
    s12 = wp.dot(u1, wp.cw_mul(h2, u2))
    s22 = wp.dot(u2, wp.cw_mul(h2, u2))
    # eigen-decomposition of [[s11, s12], [s12, s22]]: angle of the major axis
    ang = 0.5 * wp.atan2(2.0 * s12, s11 - s22)
    ca = wp.cos(ang)
    sa = wp.sin(ang)
    v1 = ca * u1 + sa * u2  # major axis
    v2 = -sa * u1 + ca * u2
    l1 = wp.dot(v1, wp.cw_mul(h2, v1))
    l2 = wp.dot(v2, wp.cw_mul(h2, v2))
    ax = wp.vec2(wp.sqrt(wp.max(l1, 1.0e-30)), wp.sqrt(wp.max(l2, 1.0e-30)))
    pb = wp.quat_rotate_inv(q, p - c)
    p2 = wp.vec2(wp.dot(pb, v1), wp.dot(pb, v2))
    x = ellipse_closest_point(p2, ax)
    n2 = wp.vec2(x[0] / (ax[0] * ax[0]), x[1] / (ax[1] * ax[1]))
    nb = n2[0] * v1 + n2[1] * v2
    return wp.quat_rotate(q, wp.normalize(nb))


@wp.func
def _rim_gap_terms(m: wp.vec3, rot: wp.mat33, h: wp.vec3, d: wp.vec3, e: wp.vec3, radius: float):
    """phi(m) = h_E(m) + R |P m| - m . d of the ellipsoid against a circle (P = I - e e^T), gradient, Hessian."""
    w = wp.cw_mul(h, wp.transpose(rot) * m)
    he = wp.max(wp.length(w), 1.0e-30)
    se = rot * wp.cw_mul(h, w) / he
    pm = m - wp.dot(m, e) * e
    rho = wp.max(wp.length(pm), 1.0e-6)
    ph = pm / rho
    phi = he + radius * rho - wp.dot(m, d)
    g = se + radius * ph - d
    s_mat = rot * wp.diag(wp.cw_mul(h, h)) * wp.transpose(rot)
    hess = (s_mat - wp.outer(se, se)) / he + (radius / rho) * (wp.identity(n=3, dtype=float) - wp.outer(e, e) - wp.outer(ph, ph))
    return phi, g, hess


@wp.func
def rim_newton(c: wp.vec3, q: wp.quat, h: wp.vec3, rc: wp.vec3, e: wp.vec3, radius: float, m0: wp.vec3):
    """Safeguarded Riemannian Newton for the support gap against a circle, from the unit normal ``m0``."""
    m = m0
    # lengths in units of the minor semi-axis
    sig = h[2]
    rot = wp.quat_to_matrix(q)
    hs = h / sig
    d = (rc - c) / sig
    rs = radius / sig
    phi, g, hess = _rim_gap_terms(m, rot, hs, d, e, rs)
    noise = 1.0e-6 * (wp.length(d) + hs[0] + rs)
    for _it in range(RIM_NEWTON_MAX):
        step = sphere_newton_step(m, g, hess, phi)
        accepted = bool(False)
        mn = m
        phin = phi
        gn = g
        hn = hess
        for _k in range(8):
            mn = wp.normalize(m + step)
            phin, gn, hn = _rim_gap_terms(mn, rot, hs, d, e, rs)
            if phin <= phi + noise:
                accepted = True
                break
            step = 0.5 * step
        if not accepted:
            break
        moved = wp.length(mn - m)
        m = mn
        phi = phin
        g = gn
        hess = hn
        if moved < 1.0e-6:
            break
    return m


@wp.func
def rim_candidate_normal(c: wp.vec3, q: wp.quat, h: wp.vec3, rc: wp.vec3, e: wp.vec3, radius: float):
    """Normal minimising the support gap of the ellipsoid against the circle (centre rc, axis e, radius).

    On a rim's normal cone the cylinder's support function is that of the circle, R |P u|, smooth
    there, so a safeguarded Riemannian Newton on the sphere (as in the ellipsoid narrow phase:
    Levenberg shift, 0.5 rad step cap, backtracking) converges. Seed: the normal at the rim point
    deepest in the ellipsoid (a golden-section search of the point-ellipsoid distance over the rim
    angle), which is exact for a straight edge and close for a rim. Lengths are divided by the
    ellipsoid's minor semi-axis.
    """
    helper = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(e[0]) > 0.6:
        helper = wp.vec3(0.0, 1.0, 0.0)
    u1 = wp.normalize(wp.cross(e, helper))
    u2 = wp.cross(e, u1)
    dc = c - rc
    th0 = wp.atan2(wp.dot(dc, u2), wp.dot(dc, u1))
    half = wp.min(3.14159265, 2.0 * h[0] / radius + 0.5)
    lo = th0 - half
    hi = th0 + half
    x1 = hi - INV_GOLDEN * (hi - lo)
    x2 = lo + INV_GOLDEN * (hi - lo)
    n1, f1 = point_candidate_normal(c, q, h, rc + radius * (wp.cos(x1) * u1 + wp.sin(x1) * u2))
    n2, f2 = point_candidate_normal(c, q, h, rc + radius * (wp.cos(x2) * u1 + wp.sin(x2) * u2))
    for _it in range(RIM_ITER_MAX):
        if f1 < f2:
            hi = x2
            x2 = x1
            f2 = f1
            x1 = hi - INV_GOLDEN * (hi - lo)
            n1, f1 = point_candidate_normal(c, q, h, rc + radius * (wp.cos(x1) * u1 + wp.sin(x1) * u2))
        else:
            lo = x1
            x1 = x2
            f1 = f2
            x2 = lo + INV_GOLDEN * (hi - lo)
            n2, f2 = point_candidate_normal(c, q, h, rc + radius * (wp.cos(x2) * u1 + wp.sin(x2) * u2))
    th = 0.5 * (lo + hi)
    m, f = point_candidate_normal(c, q, h, rc + radius * (wp.cos(th) * u1 + wp.sin(th) * u2))
    return rim_newton(c, q, h, rc, e, radius, m)


# ---------------------------------------------------------------------------------------------
# Exact support gap and the per-kind search
# ---------------------------------------------------------------------------------------------


@wp.func
def collider_support_gap(
    c: wp.vec3, q: wp.quat, h: wp.vec3, kind: int, ck: wp.vec3, qk: wp.quat, size: wp.vec3, n: wp.vec3
):
    """phi(n) = h_E(n) + h_K(-n) - n . (c_K - c_E) [m] with the collider's exact support function (float64)."""
    n64 = wp.normalize(wp.vec3d(n))
    re = wp.quat_to_matrix(wp.normalize(wp.quatd(q)))
    rk = wp.quat_to_matrix(wp.normalize(wp.quatd(qk)))
    he = wp.length(wp.cw_mul(wp.vec3d(h), wp.transpose(re) * n64))
    ub = -(wp.transpose(rk) * n64)
    s = wp.vec3d(size)
    hk = wp.float64(0.0)
    if kind == COLLIDER_CAPSULE:
        hk = s[0] * wp.abs(ub[2]) + s[1]
    elif kind == COLLIDER_CYLINDER:
        hk = s[0] * wp.abs(ub[2]) + s[1] * wp.sqrt(ub[0] * ub[0] + ub[1] * ub[1])
    else:
        hk = s[0] * wp.abs(ub[0]) + s[1] * wp.abs(ub[1]) + s[2] * wp.abs(ub[2])
    phi = he + hk - wp.dot(n64, wp.vec3d(ck) - wp.vec3d(c))
    return float(phi)


@wp.func
def _keep(best_n: wp.vec3, best_phi: float, best_r: float, n: wp.vec3, phi: float, r: float):
    """The candidate with the smaller phi (ties keep the first)."""
    if phi < best_phi:
        return n, phi, r
    return best_n, best_phi, best_r


@wp.func
def collider_contact(c: wp.vec3, q: wp.quat, h: wp.vec3, kind: int, ck: wp.vec3, qk: wp.quat, size: wp.vec3):
    """Penetration depth of an ellipsoid (a >= b >= c) into a static collider, along the common normal.

    Returns:
        (depth, n, r_k): signed depth [m] (<= 0 when the exact bounding tests reject the pair or no
        candidate overlaps; then n is undefined), unit normal from the ellipsoid into the collider,
        and the collider's curvature radius at the contact [m] (FLAT_RADIUS for flat or sharp
        features).
    """
    reach = h[0]
    pb = wp.quat_rotate_inv(qk, c - ck)  # ellipsoid centre in the collider's frame
    ez = wp.quat_rotate(qk, wp.vec3(0.0, 0.0, 1.0))
    best_n = wp.vec3(0.0, 0.0, 1.0)
    best_phi = float(1.0e30)
    best_r = float(FLAT_RADIUS)
    if kind == COLLIDER_CAPSULE:
        zc = wp.clamp(pb[2], -size[0], size[0])
        dist = wp.length(pb - wp.vec3(0.0, 0.0, zc))
        if dist >= reach + size[1]:
            return -1.0, best_n, best_r
        n = line_candidate_normal(c, q, h, ck, ez)
        best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), FLAT_RADIUS)
        for k in range(2):
            sgn = 2.0 * float(k) - 1.0
            end = ck + sgn * size[0] * ez
            if wp.length(c - end) < reach + size[1]:
                n, sd = point_candidate_normal(c, q, h, end)
                best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), size[1])
    elif kind == COLLIDER_CYLINDER:
        rho = wp.sqrt(pb[0] * pb[0] + pb[1] * pb[1])
        gap_r = wp.max(rho - size[1], 0.0)
        gap_z = wp.max(wp.abs(pb[2]) - size[0], 0.0)
        if gap_r * gap_r + gap_z * gap_z >= reach * reach:
            return -1.0, best_n, best_r
        for k in range(2):
            sgn = 2.0 * float(k) - 1.0
            n = sgn * ez
            best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), FLAT_RADIUS)
        n_side = line_candidate_normal(c, q, h, ck, ez)
        best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n_side, collider_support_gap(c, q, h, kind, ck, qk, size, n_side), FLAT_RADIUS)
        for k in range(2):
            sgn = 2.0 * float(k) - 1.0
            # the rim can touch only if the ellipsoid's ball reaches the rim circle
            dz = pb[2] - sgn * size[0]
            dr = rho - size[1]
            if dz * dz + dr * dr < reach * reach:
                rc = ck + sgn * size[0] * ez
                n = rim_candidate_normal(c, q, h, rc, ez, size[1])
                best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), FLAT_RADIUS)
                # deep overlaps: the gap against the circle can have several minima; restart from
                # the side normal and from between the side and the face normals
                n = rim_newton(c, q, h, rc, ez, size[1], n_side)
                best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), FLAT_RADIUS)
                n = rim_newton(c, q, h, rc, ez, size[1], wp.normalize(n_side - sgn * ez))
                best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), FLAT_RADIUS)
    else:
        cl = wp.vec3(wp.clamp(pb[0], -size[0], size[0]), wp.clamp(pb[1], -size[1], size[1]), wp.clamp(pb[2], -size[2], size[2]))
        if wp.length(pb - cl) >= reach:
            return -1.0, best_n, best_r
        # faces: both signs of each axis
        for k in range(6):
            ek = wp.vec3(0.0)
            ek[k % 3] = 1.0
            if k >= 3:
                ek = -ek
            n = wp.quat_rotate(qk, ek)
            best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), FLAT_RADIUS)
        # edges: 4 parallel to each axis; only those whose segment passes within reach
        for axis in range(3):
            ea = wp.vec3(0.0)
            ea[axis] = 1.0
            for k in range(4):
                v = wp.vec3(0.0)
                o1 = (axis + 1) % 3
                o2 = (axis + 2) % 3
                v[o1] = size[o1] * (2.0 * float(k % 2) - 1.0)
                v[o2] = size[o2] * (2.0 * float(k / 2) - 1.0)
                w = pb - v
                w[axis] = w[axis] - wp.clamp(pb[axis], -size[axis], size[axis])
                if wp.length(w) < reach:
                    n = line_candidate_normal(c, q, h, ck + wp.quat_rotate(qk, v), wp.quat_rotate(qk, ea))
                    best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), FLAT_RADIUS)
        # vertices inside the ball
        for k in range(8):
            v = wp.vec3(size[0] * (2.0 * float(k % 2) - 1.0), size[1] * (2.0 * float((k / 2) % 2) - 1.0), size[2] * (2.0 * float(k / 4) - 1.0))
            if wp.length(pb - v) < reach:
                n, sd = point_candidate_normal(c, q, h, ck + wp.quat_rotate(qk, v))
                best_n, best_phi, best_r = _keep(best_n, best_phi, best_r, n, collider_support_gap(c, q, h, kind, ck, qk, size, n), FLAT_RADIUS)
    return best_phi, best_n, best_r


@wp.func
def collider_contact_wrench(
    pos: wp.vec3,
    quat: wp.quat,
    axes: wp.vec3,
    vel: wp.vec3,
    omega: wp.vec3,
    mass: float,
    inertia: wp.vec3,
    kind: int,
    ck: wp.vec3,
    qk: wp.quat,
    size: wp.vec3,
    mat: ContactMaterial,
):
    """Force [N] and torque about the centre [N m] of one static collider on one ellipsoid, the
    depth [m] and the contact's stiffness ratio (``contact_stiffness_ratio``)."""
    depth, n, r_k = collider_contact(pos, quat, axes, kind, ck, qk, size)
    if depth <= 0.0:
        return wp.vec3(0.0), wp.vec3(0.0), 0.0, 0.0
    s = ellipsoid_support(quat, axes, n)  # centre -> deepest point of the ellipsoid
    r_e = ellipsoid_gaussian_radius(axes, wp.quat_rotate_inv(quat, s))
    r_eff = r_e
    if r_k < FLAT_RADIUS:
        r_eff = r_e * r_k / (r_e + r_k)
    f, t, ratio = static_contact_wrench(mat, depth, -n, s - 0.5 * depth * n, r_eff, quat, vel, omega, mass, inertia)
    return f, t, depth, ratio


@wp.kernel
def eval_collider_contact(
    # Model:
    collider_count: int,
    collider_kind: wp.array[wp.int32],
    collider_center: wp.array[wp.vec3],
    collider_quat: wp.array[wp.quat],
    collider_size: wp.array[wp.vec3],
    particle_axes: wp.array[wp.vec3],
    particle_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    material: ContactMaterial,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_vel: wp.array[wp.vec3],
    particle_omega: wp.array[wp.vec3],
    # State out:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
    contact_count: wp.array[wp.int32],
    # Selective mass scaling (``track_scale``; the arrays are not read without it):
    track_scale: bool,
    mass_scale: wp.array[float],
    scale_demand: wp.array[float],
):
    i = wp.tid()
    x = particle_pos[i]
    qi = particle_quat[i]
    h = particle_axes[i]
    f = wp.vec3(0.0)
    t = wp.vec3(0.0)
    count = int(0)
    ratio_max = float(0.0)
    for k in range(collider_count):
        fk, tk, depth, ratio = collider_contact_wrench(
            x, qi, h, particle_vel[i], particle_omega[i], particle_mass[i], particle_inertia[i],
            collider_kind[k], collider_center[k], collider_quat[k], collider_size[k], material,
        )  # fmt: skip
        if depth > 0.0:
            f += fk
            t += tk
            count += 1
            ratio_max = wp.max(ratio_max, ratio)
    particle_f[i] = particle_f[i] + f
    particle_tau[i] = particle_tau[i] + t
    contact_count[i] = count
    raise_scale_demand(track_scale, mass_scale, scale_demand, i, ratio_max)


@wp.kernel
def eval_collider_depth(
    # Pairs:
    pos: wp.array[wp.vec3],
    quat: wp.array[wp.quat],
    axes: wp.array[wp.vec3],
    kind: wp.array[wp.int32],
    center: wp.array[wp.vec3],
    collider_quat: wp.array[wp.quat],
    size: wp.array[wp.vec3],
    # Outputs:
    depth_out: wp.array[float],
    normal_out: wp.array[wp.vec3],
):
    """Depth and normal of a batch of (ellipsoid, collider) pairs, one thread per pair (tests, tools)."""
    i = wp.tid()
    d, n, r = collider_contact(pos[i], quat[i], axes[i], kind[i], center[i], collider_quat[i], size[i])
    depth_out[i] = d
    normal_out[i] = n
