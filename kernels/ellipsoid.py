"""Ellipsoid-ellipsoid contact geometry: prefilter, exact separation test, three contact measures.

Conventions (see also ``warpmag.kernels``):

* An ellipsoid is a centre ``c`` [m], a unit quaternion ``q`` (Warp ``(x, y, z, w)``, body to world)
  and semi-axes ``h = (a, b, c)`` [m] along body x, y, z with ``a >= b >= c`` (the capsule
  prefilter relies on this ordering; every other function accepts any order).
* ``M = R diag(h)`` maps the unit sphere onto the centred ellipsoid. Support extent
  ``h(n) = |M^T n|``, support point ``s(n) = M M^T n / |M^T n|`` (offset from the centre).
* The contact normal ``n`` points from body A to body B. ``r = c_B - c_A``.
* Signed depth: ``depth = min over unit n of phi(n)``, ``phi(n) = h_A(n) + h_B(n) - n . r``.
  It is the penetration depth (shortest translation of B along ``+n`` that separates the bodies)
  when they overlap, and minus the distance between them when they are separated.
  At the minimiser, ``p_a = c_A + s_A(n)`` and ``p_b = c_B - s_B(n)`` are the common-normal
  points: ``p_a - p_b = depth * n`` (``p_a`` is the point of A deepest inside B). For separated
  bodies the same points are the closest points.
* Iterative parts work in the body frame of A with lengths divided by
  ``sigma = min(c_A, c_B)`` (the smaller minor axis), so that tolerances are relative to it.

Precision: per-pair iterations run in float32, in the pair's relative coordinates (r = c_b - c_a;
absolute positions, 1e3 minor axes from the origin in a scene, never enter a float32 difference).
The capsule prefilter subtracts a bound on its float32 rounding (CAPSULE_GAP_ULPS eps32 L, L = |r|
+ a_A + a_B; measured max 2.6 eps32 L) so that ``gap > 0`` still proves separation. The separation
test (Wang, Wang & Kim) is a float32 filter with a float64 fallback: the filter certifies overlap
by a point inside both bodies or separation by a separating plane, each trusted beyond a rounding
margin FILTER_ULPS eps32 L (measured max 7.1 eps32 L against an a-priori operation count of ~30);
the trial point and normal come from the Perram-Wertheim solve that seeds the contact measure
anyway (or from the contact's stored normal), and only the pairs it cannot decide, those within
1e-5 to 1e-3 minor axes of touching (the margin scales with the pair's size: long needles tip to
tip defer the most), run the float64 Sturm chain (the chain alone in float32 misclassifies 20 % of
needle pairs 1e-2 minor axes from touching, 3 % of disc pairs at 1e-3; float64 none down to 1e-7).
The filter's verdicts equal the float64 test's on random, settled-layer and near-touching pairs
(``tests/test_geometry.py``); it defers 0.16 % of the capsule-passing pairs of a settled needle
layer, 0.24 % of random pairs and 85 % of a near-touching set (depths 1e-4 to -1e-4 minor axes;
``python benchmarks/bench_precision.py``). On one CPU thread, where float64 costs what float32
does, the filter is slower than the chain it replaces (the test alone 270-390 ns per pair against
130-150; the whole narrow phase 3-8 % slower on random and settled-layer pairs, since touching
pairs reuse the Perram-Wertheim solve); it is built for GPUs, whose float64 rate is 1/2 (H100) to
1/64 (consumer cards) of float32. The final evaluation of ``phi`` and of the contact points is
float64 (``phi`` is a difference of lengths of order ``|r|``, so float32 leaves an absolute error
~6e-8 |r|, i.e. 2 % of a depth of 1e-4 minor axes for needles touching tip to tip); the float32
Newton iterate is accurate enough to feed it because ``phi`` is stationary at its minimum. Depth
error of the default measure (Perram-Wertheim 8 + Newton 4) on held-out near-touching pairs: <=
4.7e-5 relative at 1e-5 minor axes and deeper, 3.3e-4 at 1e-6, never more than 2e-10 minor axes
absolute; no pair farther than 1e-7 minor axes from touching misclassified.
"""

from typing import Any

import warp as wp

from .math import safe_normalize, sphere_newton_step

wp.set_module_options({"enable_backward": False})

# Loop bounds kept as Python ints and passed through int() at run time, so that Warp does not
# unroll the loops (it unrolls constant ranges of up to 16 iterations)
BACKTRACK_HALVINGS = 8  # step halvings of one Newton step on the support gap
SEED_CANDIDATES = 9  # restart directions of the deep-overlap multi-start

CONTACT_METHOD_DESCENT = wp.constant(0)  # paper's steepest-descent walk on the surfaces
CONTACT_METHOD_PW = wp.constant(1)  # Perram-Wertheim contact function
CONTACT_METHOD_DEPTH = wp.constant(2)  # refined true penetration depth (support-function Newton)

PW_TOL = wp.constant(1.0e-5)  # [-] lambda tolerance; float32 noise in F' is ~1e-5 for 20:1 bodies
DESCENT_TOL = wp.constant(1.0e-4)  # [-] stop when sin(angle between the two gradients) < this
DEPTH_TOL = wp.constant(1.0e-6)  # [rad] stop when the Newton step on the normal falls below this
PARALLEL_EPS = wp.constant(1.0e-6)  # [-] sin^2 of the angle below which two segments are parallel
DEEP_OVERLAP = wp.constant(0.25)  # [sigma] depth above which the depth Newton tries a second seed
COS_10_DEG = wp.constant(0.9848078)  # [-] cos(10 deg): second seed must differ from the first result
F32_EPS = wp.constant(5.9604645e-8)  # [-] float32 unit roundoff 2^-24
CAPSULE_GAP_ULPS = wp.constant(16.0)  # [-] rounding bound of the float32 capsule gap, in eps32 (|r| + a_a + a_b)
FILTER_PW_ITERS = 4  # Perram-Wertheim iterations of the separation filter (runtime trip count)
FILTER_ULPS = wp.constant(32.0)  # [-] rounding bound of the float32 separation filter's certificates, in eps32 L (measured max 7.1; a-priori count ~30)


# ---------------------------------------------------------------------------------------------
# Capsule prefilter
# ---------------------------------------------------------------------------------------------


@wp.func
def segment_closest_points(p1: wp.vec3, q1: wp.vec3, p2: wp.vec3, q2: wp.vec3):
    """Closest points of segments [p1, q1] and [p2, q2] (Ericson, Real-Time Collision Detection 5.1.9).

    For (nearly) parallel segments the point on the first segment is the middle of the part of it
    that overlaps the projection of the second, which makes a good seed for parallel needles.

    Returns:
        (c1, c2): the closest point on each segment [m].
    """
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = wp.dot(d1, d1)
    e = wp.dot(d2, d2)
    f = wp.dot(d2, r)
    tiny = 1.0e-30
    s = float(0.0)
    t = float(0.0)
    if a <= tiny and e <= tiny:
        s = 0.0
        t = 0.0
    elif a <= tiny:
        s = 0.0
        t = wp.clamp(f / e, 0.0, 1.0)
    else:
        c = wp.dot(d1, r)
        if e <= tiny:
            t = 0.0
            s = wp.clamp(-c / a, 0.0, 1.0)
        else:
            b = wp.dot(d1, d2)
            denom = a * e - b * b
            if denom > PARALLEL_EPS * a * e:
                s = wp.clamp((b * f - c * e) / denom, 0.0, 1.0)
            else:
                # (nearly) parallel: on the overlap [lo, hi] of segment 2's projection with [0, 1]
                # the distance is that to line 2, |w0 + s w1| with w the parts normal to d2; its
                # minimiser there (well conditioned in value: the function is as flat as s* is
                # uncertain), or the middle of the overlap for parallel segments. The middle alone
                # overestimated the distance of segments 1e-3 rad apart by up to half their
                # divergence (0.015 minor axes for 20:1 needles), so that the capsule test
                # rejected needle pairs up to ~1e-4 minor axes deep
                s0 = -c / a
                s1 = (b - c) / a
                lo = wp.max(0.0, wp.min(s0, s1))
                hi = wp.min(1.0, wp.max(s0, s1))
                if lo <= hi:
                    s = 0.5 * (lo + hi)
                    w0 = r - (f / e) * d2
                    w1 = d1 - (b / e) * d2
                    ww = wp.dot(w1, w1)
                    if ww > 1.0e-14 * a:  # sin^2 of the angle > 1e-14: below, the middle is within 1e-7 |d1| of it
                        s = wp.clamp(-wp.dot(w0, w1) / ww, lo, hi)
                else:
                    s = wp.clamp(0.5 * (s0 + s1), 0.0, 1.0)
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = wp.clamp(-c / a, 0.0, 1.0)
            elif t > 1.0:
                t = 1.0
                s = wp.clamp((b - c) / a, 0.0, 1.0)
    return p1 + d1 * s, p2 + d2 * t


@wp.func
def capsule_gap_local(r: wp.vec3, qa: wp.quat, ha: wp.vec3, qb: wp.quat, hb: wp.vec3):
    """Lower bound on the gap between the capsules that contain two ellipsoids, from c_a.

    An ellipsoid with a >= b >= c lies in the capsule of radius b around the segment
    c +- (a - b) e_x: at x = a - b + t (0 <= t <= b) its cross-section radius is at most
    b sqrt(1 - x^2/a^2) <= sqrt(b^2 - t^2), the radius of the capsule's end cap there (and at most
    b for |x| <= a - b). So ``gap > 0`` proves separation.

    Float32 with the pair's relative coordinates (``r = c_b - c_a``: the absolute positions, which
    may be 1e3 minor axes from the origin in a scene, never enter), and the returned gap is the
    computed one less CAPSULE_GAP_ULPS * eps32 * (|r| + a_a + a_b), a bound on its rounding error
    (the largest error measured on random, aligned and offset pairs is 2.6 eps32 times that
    length, ``tests/test_geometry.py::test_capsule_gap_bound_holds``). Without the bound the
    float32 gap of capsules that are tight to their ellipsoids (parallel needles side by side,
    spheres) came out positive for pairs 1e-6 minor axes deep at the origin and 4e-5 deep
    1,000 minor axes from it, and those pairs were rejected as separated.

    Returns:
        (gap, sa, sb): capsule gap lower bound [m] (negative when the capsules may overlap) and
        the closest points of the two axis segments relative to c_a [m].
    """
    qan = wp.normalize(qa)
    qbn = wp.normalize(qb)
    ua = wp.quat_rotate(qan, wp.vec3(ha[0] - ha[1], 0.0, 0.0))
    ub = wp.quat_rotate(qbn, wp.vec3(hb[0] - hb[1], 0.0, 0.0))
    sa, sb = segment_closest_points(-ua, ua, r - ub, r + ub)
    bound = CAPSULE_GAP_ULPS * F32_EPS * (wp.length(r) + ha[0] + hb[0])
    gap = wp.length(sb - sa) - (ha[1] + hb[1]) - bound
    return gap, sa, sb


@wp.func
def capsule_gap(ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3):
    """:func:`capsule_gap_local` for world centres: (gap lower bound [m], closest axis points [m], world)."""
    gap, sa, sb = capsule_gap_local(cb - ca, qa, ha, qb, hb)
    return gap, ca + sa, ca + sb


# ---------------------------------------------------------------------------------------------
# Exact separation test (Wang, Wang & Kim 2001), precision-generic
# ---------------------------------------------------------------------------------------------


@wp.func
def separation_frame(r: Any, qa: Any, ha: Any, qb: Any, hb: Any):
    """Ellipsoid B in the affine frame where A is the unit sphere at the origin.

    With x' = diag(ha)^-1 R_a^T (x - c_a), B becomes (x' - c)^T Q (x' - c) = 1 with
    Q = diag(ha) R_ab diag(hb)^-2 R_ab^T diag(ha), R_ab = R_a^T R_b, c = diag(ha)^-1 R_a^T r.

    Args:
        r: c_b - c_a [m], vector of the working precision.
        qa, qb: orientations (any norm; normalised here), quaternion of the working precision.
        ha, hb: semi-axes [m], vector of the working precision.

    Returns:
        (Q, c, det Q): dimensionless shape matrix, centre, and det Q = (a1 a2 a3 / b1 b2 b3)^2.
    """
    one = type(ha[0])(1.0)
    ra = wp.quat_to_matrix(wp.normalize(qa))
    rb = wp.quat_to_matrix(wp.normalize(qb))
    rab = wp.transpose(ra) * rb
    da = wp.diag(ha)
    w = wp.vector(one / (hb[0] * hb[0]), one / (hb[1] * hb[1]), one / (hb[2] * hb[2]))
    q = da * rab * wp.diag(w) * wp.transpose(rab) * da
    c = wp.cw_div(wp.transpose(ra) * r, ha)
    vr = (ha[0] * ha[1] * ha[2]) / (hb[0] * hb[1] * hb[2])
    return q, c, vr * vr


@wp.func
def separation_quartic(q: Any, c: Any, det: Any):
    """Monic g(x) = -det(x diag(1,1,1,-1) + B4) = x^4 + b x^3 + c x^2 + d x + e.

    B4 is the 4x4 matrix of B in the unit-sphere frame of A. By the Schur complement,
    det(x D + B4) = det(xI + Q) (s - 1 - x) - u^T adj(xI + Q) u with u = Q c, s = c.u, and
    adj(xI + Q) = x^2 I + x (tr Q I - Q) + adj Q, which gives the coefficients below.

    Returns:
        (b, c, d, e) with e = det Q > 0.
    """
    one = type(det)(1.0)
    u = q * c
    s = wp.dot(c, u)
    t = q[0, 0] + q[1, 1] + q[2, 2]
    m = (
        (q[0, 0] * q[1, 1] - q[0, 1] * q[1, 0])
        + (q[0, 0] * q[2, 2] - q[0, 2] * q[2, 0])
        + (q[1, 1] * q[2, 2] - q[1, 2] * q[2, 1])
    )
    uu = wp.dot(u, u)
    uqu = wp.dot(u, q * u)
    cb = one + t - s
    cc = m + uu - t * (s - one)
    cd = det + t * uu - uqu - m * (s - one)
    return cb, cc, cd, det


@wp.func
def _sign(v: Any):
    """-1, 0 or 1."""
    zero = type(v)(0.0)
    if v > zero:
        return 1
    if v < zero:
        return -1
    return 0


@wp.func
def _variation_step(last: int, count: int, s: int):
    """Fold one sign into a running count of sign variations (zeros are skipped)."""
    if s == 0:
        return last, count
    if last != 0 and s != last:
        return s, count + 1
    return s, count


@wp.func
def _variations(s0: int, s1: int, s2: int, s3: int, s4: int):
    """Number of sign variations of a sequence of five signs, zeros skipped."""
    last = s0
    count = int(0)
    last, count = _variation_step(last, count, s1)
    last, count = _variation_step(last, count, s2)
    last, count = _variation_step(last, count, s3)
    last, count = _variation_step(last, count, s4)
    return count


@wp.func
def quartic_positive_root_count(b: Any, c: Any, d: Any, e: Any):
    """Number of distinct real roots in (0, inf) of x^4 + b x^3 + c x^2 + d x + e (e > 0), by Sturm.

    The Sturm chain p0 = g, p1 = g', p2 = -rem(p0, p1), p3 = -rem(p1, p2), p4 = -rem(p2, p3) is
    formed division-free (each p_k scaled by a positive factor, which keeps its signs), and only
    its values at 0 (constant terms) and at infinity (leading coefficients) are needed.

    p2's leading coefficient is (3b^2 - 8c)/16 = sum_{i<j} (x_i - x_j)^2 / 16 over the roots; it is
    positive whenever all four roots are real and distinct, which separation requires (two
    negative roots always exist), so a2 <= 0 returns 0 (not separated) without the rest.
    """
    zero = type(e)(0.0)
    a2 = type(e)(3.0 / 16.0) * b * b - type(e)(0.5) * c
    if a2 <= zero:
        return 0
    b2 = type(e)(0.125) * b * c - type(e)(0.75) * d
    c2 = type(e)(1.0 / 16.0) * b * d - e
    k = type(e)(3.0) * b * a2 - type(e)(4.0) * b2
    a3 = type(e)(4.0) * a2 * c2 + k * b2 - type(e)(2.0) * c * a2 * a2
    b3 = k * c2 - d * a2 * a2
    v0 = int(0)
    vinf = int(0)
    if a3 == zero:
        # p3 is the constant b3 and the chain ends there
        v0 = _variations(_sign(e), _sign(d), _sign(c2), _sign(b3), 0)
        vinf = _variations(1, 1, 1, _sign(b3), 0)
    else:
        p4 = -(a2 * b3 * b3 - b2 * b3 * a3 + c2 * a3 * a3)
        v0 = _variations(_sign(e), _sign(d), _sign(c2), _sign(b3), _sign(p4))
        vinf = _variations(1, 1, 1, _sign(a3), _sign(p4))
    return v0 - vinf


@wp.func
def ellipsoid_separation_root_count(
    ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3
):
    """Distinct positive roots of det(x A + B) (Wang, Wang & Kim 2001), evaluated in float64.

    2: separated, 1: touching externally (double root), 0: overlapping. Float64 because float32
    misclassifies needle pairs already at gaps of 1e-2 minor axes (docs/design/contacts.md).
    """
    r = wp.vec3d(cb) - wp.vec3d(ca)
    q, c, det = separation_frame(r, wp.quatd(qa), wp.vec3d(ha), wp.quatd(qb), wp.vec3d(hb))
    b, cc, cd, e = separation_quartic(q, c, det)
    return quartic_positive_root_count(b, cc, cd, e)


@wp.func
def ellipsoids_separated_f64(ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3):
    """True when the two ellipsoids are disjoint (algebraic test, float64 throughout); touching counts as not separated."""
    return ellipsoid_separation_root_count(ca, qa, ha, cb, qb, hb) >= 2


# ---------------------------------------------------------------------------------------------
# Float32 filter in front of the float64 test: certificates with a rounding margin
# ---------------------------------------------------------------------------------------------


@wp.func
def separation_certificate(rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, p: wp.vec3, m: wp.vec3):
    """Decide separation in float32 from a trial point and a trial direction, with a rounding margin.

    Works in the pair's local frame (``pair_local_frame``: A's body frame, c_a at the origin,
    lengths in sigma), so absolute positions never enter. Two certificates, each valid for any
    choice of its point or direction, trusted only beyond a bound on their float32 rounding
    error, tol = FILTER_ULPS * eps32 * L with L = |r| + a_A + a_B:

    * overlap: ``p`` inside both, G_A(p) < 1 - 2 tol / c_A and G_B(p) < 1 - 2 tol / c_B, with
      G = |diag(h)^-1 R^T (p - c)|^2 (an error in p - c of tol moves G by at most 2 sqrt(G) tol / c);
    * separation: phi(m) = h_A(m) + h_B(m) - m.r < -tol: a separating plane (depth = min phi <= phi(m)).

    A decided pair is then at least ~tol from touching, far outside the ~1e-7 minor axes within
    which the float64 Sturm chain can err, so the filter and the float64 test agree
    (``tests/test_geometry.py``: random, aligned and near-touching pairs, the margins checked
    against float64 evaluations of G and phi).

    Returns:
        1: separated, 0: overlapping, -1: undecided (run the float64 test).
    """
    tol = FILTER_ULPS * F32_EPS * (wp.length(r) + wp.max(wp.max(da[0], da[1]), da[2]) + wp.max(wp.max(db[0], db[1]), db[2]))
    za = wp.cw_div(p, da)
    zb = wp.cw_div(wp.transpose(rab) * (p - r), db)
    ca_min = wp.min(wp.min(da[0], da[1]), da[2])
    cb_min = wp.min(wp.min(db[0], db[1]), db[2])
    if wp.dot(za, za) < 1.0 - 2.0 * tol / ca_min and wp.dot(zb, zb) < 1.0 - 2.0 * tol / cb_min:
        return 0
    ml = wp.length(m)
    if ml > 1.0e-20:
        mu = m / ml
        ea = wp.length(wp.cw_mul(da, mu))
        eb = wp.length(wp.cw_mul(db, wp.transpose(rab) * mu))
        if ea + eb - wp.dot(mu, r) < -tol:
            return 1
    return -1


@wp.func
def pw_certificate(rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, lam: float, y: wp.vec3):
    """:func:`separation_certificate` at the Perram-Wertheim point and normal of ``lam`` (local frame).

    For any lambda, y = C(lambda)^-1 r with C = (1 - lambda) A^-1 + lambda B^-1 gives the
    minimiser p = (1 - lambda) A^-1 y of lambda G_A + (1 - lambda) G_B, where the two surfaces'
    normals are both along y; at the maximising lambda G_A(p) = G_B(p) = F, so p is inside both
    exactly when the bodies overlap and y is their separating direction when they do not.
    ``y`` is ``perram_wertheim_local``'s (any rounding in it only moves the trial point).
    """
    return separation_certificate(rab, r, da, db, (1.0 - lam) * wp.cw_mul(wp.cw_mul(da, da), y), y)


@wp.func
def normal_certificate(rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, m: wp.vec3):
    """:func:`separation_certificate` from a trial normal ``m`` (local frame, e.g. last step's):
    the direction itself, and the midpoint of the two support points along it (inside both
    when the bodies overlap along m by more than the margin)."""
    ea, pa = _support_local(m, wp.identity(n=3, dtype=float), da)
    eb, pb = _support_local(-m, rab, db)
    return separation_certificate(rab, r, da, db, 0.5 * (pa + r + pb), m)


@wp.func
def separation_filter(ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3, pw_iter: int):
    """Float32 filter of the separation test: up to ``pw_iter`` Perram-Wertheim iterations from
    the sphere start, stopping at an iterate whose normal separates, then :func:`pw_certificate`. Returns (verdict 1 / 0 / -1, F, lambda, normal
    A -> B (world), iterations) so that a caller can reuse the Perram-Wertheim solve."""
    rab, r, da, db, sigma = pair_local_frame(ca, qa, ha, cb, qb, hb)
    f, lam, y, iters, sep = perram_wertheim_filtered(rab, r, da, db, -1.0, pw_iter, True)
    verdict = int(1)
    if not sep:
        verdict = pw_certificate(rab, r, da, db, lam, y)
    return verdict, f, lam, wp.quat_rotate(wp.normalize(qa), wp.normalize(y)), iters


@wp.func
def separation_decide(ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3):
    """Separation test after the capsule prefilter: the float32 filter (FILTER_PW_ITERS
    Perram-Wertheim iterations and its certificates), the float64 Sturm chain only for the
    pairs it defers.

    Returns:
        (separated, deferred): the test's verdict and whether the float64 chain gave it.
    """
    verdict, f, lam, n, iters = separation_filter(ca, qa, ha, cb, qb, hb, int(FILTER_PW_ITERS))
    if verdict < 0:
        return ellipsoids_separated_f64(ca, qa, ha, cb, qb, hb), True
    return verdict == 1, False


@wp.func
def ellipsoids_separated(ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3):
    """True when the two ellipsoids are disjoint; touching counts as not separated.

    The float32 filter decides the clear cases and the float64 algebraic test the rest
    (:func:`separation_decide`); the verdict is the float64 test's (tested).
    """
    sep, deferred = separation_decide(ca, qa, ha, cb, qb, hb)
    return sep


# ---------------------------------------------------------------------------------------------
# Shared local frame, support function and its float64 evaluation
# ---------------------------------------------------------------------------------------------


@wp.func
def pair_local_frame(ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3):
    """The pair in the body frame of A, lengths divided by sigma = the smallest semi-axis of the two.

    Returns:
        (rab, r, da, db, sigma): rotation B body -> A body, c_b - c_a in A's frame [sigma],
        semi-axes of A and B [sigma], sigma [m].
    """
    qan = wp.normalize(qa)
    qbn = wp.normalize(qb)
    sigma = wp.min(wp.min(wp.min(ha[0], ha[1]), ha[2]), wp.min(wp.min(hb[0], hb[1]), hb[2]))
    rab = wp.transpose(wp.quat_to_matrix(qan)) * wp.quat_to_matrix(qbn)
    r = wp.quat_rotate_inv(qan, cb - ca) / sigma
    return rab, r, ha / sigma, hb / sigma, sigma


@wp.func
def _support_local(m: wp.vec3, rot: wp.mat33, d: wp.vec3):
    """Extent |M^T m| and support offset M M^T m / |M^T m| of M = rot diag(d)."""
    w = wp.cw_mul(d, wp.transpose(rot) * m)
    h = wp.max(wp.length(w), 1.0e-30)
    return h, rot * wp.cw_mul(d, w) / h


@wp.func
def support_gap_f64(ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3, n: wp.vec3):
    """phi(n) = h_A(n) + h_B(n) - n.(c_b - c_a) and the support points, evaluated in float64.

    phi is a difference of lengths of order |c_b - c_a|; float32 leaves an error ~6e-8 |r| in it,
    too large for small depths of long bodies, hence float64 here.

    Returns:
        (phi, p_a, p_b): phi [m]; p_a = c_a + s_A(n) and p_b = c_b - s_B(n) [m].
    """
    n64 = wp.normalize(wp.vec3d(n))
    ra = wp.quat_to_matrix(wp.normalize(wp.quatd(qa)))
    rb = wp.quat_to_matrix(wp.normalize(wp.quatd(qb)))
    ha64 = wp.vec3d(ha)
    hb64 = wp.vec3d(hb)
    wa = wp.cw_mul(ha64, wp.transpose(ra) * n64)
    wb = wp.cw_mul(hb64, wp.transpose(rb) * n64)
    ea = wp.length(wa)
    eb = wp.length(wb)
    ca64 = wp.vec3d(ca)
    cb64 = wp.vec3d(cb)
    phi = ea + eb - wp.dot(n64, cb64 - ca64)
    pa = ca64 + ra * wp.cw_mul(ha64, wa) / ea
    pb = cb64 - rb * wp.cw_mul(hb64, wb) / eb
    return float(phi), wp.vec3(pa), wp.vec3(pb)


@wp.func
def contact_seed_normal(ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, sa: wp.vec3, sb: wp.vec3):
    """Seed normal A -> B from the closest points of the capsule axes, with fallbacks.

    Crossing axes give their common perpendicular, coincident centres with parallel axes give
    A's minor axis (body z).
    """
    sigma = ha[2]
    d = sb - sa
    r = cb - ca
    if wp.length(d) > 1.0e-4 * sigma:
        return wp.normalize(d)
    cr = wp.cross(wp.quat_rotate(qa, wp.vec3(1.0, 0.0, 0.0)), wp.quat_rotate(qb, wp.vec3(1.0, 0.0, 0.0)))
    if wp.length(cr) > 1.0e-3:
        n = wp.normalize(cr)
        if wp.dot(n, r) < 0.0:
            n = -n
        return n
    if wp.length(r) > 1.0e-6 * sigma:
        return wp.normalize(r)
    return wp.quat_rotate(qa, wp.vec3(0.0, 0.0, 1.0))


# ---------------------------------------------------------------------------------------------
# (b) Perram-Wertheim contact function
# ---------------------------------------------------------------------------------------------


@wp.func
def perram_wertheim(
    ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3, lam0: float, max_iter: int
):
    """Perram-Wertheim contact function F = max_{0<=l<=1} l (1-l) r^T [(1-l) A^-1 + l B^-1]^-1 r.

    F < 1 means overlap; both ellipsoids scaled by sqrt(F) about their centres touch, with common
    normal along C(l)^-1 r. F(l) is concave (Perram & Wertheim 1985), so a Newton iteration on
    F'(l) = 0 kept inside the bracket [lo, hi] (F' > 0 at lo, < 0 at hi; bisection when the Newton
    point leaves it) converges from any start. With u = r^T C^-1 r, x = C^-1 r, C' = B^-1 - A^-1:
    u' = -x^T C' x, u'' = 2 (C' x)^T C^-1 (C' x), F' = (1-2l) u + l(1-l) u',
    F'' = -2u + 2(1-2l) u' + l(1-l) u''.

    Args:
        lam0: warm start in (0, 1) (e.g. the previous step's lambda); any other value starts at
            the sphere solution l = e_A / (e_A + e_B) with e the extents along r.
        max_iter: iteration cap.

    Returns:
        (F, lam, n, iters): F [-], the maximising lambda [-], unit normal A -> B (world), iterations.
    """
    rab, r, da, db, sigma = pair_local_frame(ca, qa, ha, cb, qb, hb)
    f, lam, y, iters = perram_wertheim_local(rab, r, da, db, lam0, max_iter)
    return f, lam, wp.quat_rotate(wp.normalize(qa), wp.normalize(y)), iters


@wp.func
def perram_wertheim_local(rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, lam0: float, max_iter: int):
    """:func:`perram_wertheim` in the pair's local frame (``pair_local_frame``).

    Returns:
        (F, lam, y, iters): y = C(lam)^-1 r (local frame, along the normal A -> B).
    """
    f, lam, y, iters, sep = perram_wertheim_filtered(rab, r, da, db, lam0, max_iter, False)
    return f, lam, y, iters


@wp.func
def perram_wertheim_filtered(rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, lam0: float, max_iter: int, sep_exit: bool):
    """:func:`perram_wertheim_local`; with ``sep_exit`` each iterate's normal y is also tried as a
    separating plane (:func:`separation_certificate`'s phi test, float32 with its margin) and the
    iteration stops at the first that proves separation: most separated candidates then cost one
    iteration, and an iteration that does not stop is unchanged (same F, lambda, y).

    Returns:
        (F, lam, y, iters, separated): ``separated`` True when an iterate proved separation
        (F, lam, y are then that iterate's).
    """
    tol = FILTER_ULPS * F32_EPS * (wp.length(r) + wp.max(wp.max(da[0], da[1]), da[2]) + wp.max(wp.max(db[0], db[1]), db[2]))
    sa = wp.diag(wp.cw_mul(da, da))
    sb = rab * wp.diag(wp.cw_mul(db, db)) * wp.transpose(rab)
    cdiff = sb - sa
    rr = wp.dot(r, r)
    if rr < 1.0e-24:
        # concentric: F = 0 for every lambda; the normal is arbitrary, take A's minor axis
        return 0.0, 0.5, wp.vec3(0.0, 0.0, 1.0), 0, False
    lam = lam0
    if not (lam0 > 0.0 and lam0 < 1.0):
        rh = r / wp.sqrt(rr)
        ea = wp.sqrt(wp.dot(rh, sa * rh))
        eb = wp.sqrt(wp.dot(rh, sb * rh))
        lam = ea / (ea + eb)
    lo = float(0.0)
    hi = float(1.0)
    dx_old = float(1.0)
    iters = int(0)
    for _it in range(max_iter):
        iters += 1
        ci = wp.inverse((1.0 - lam) * sa + lam * sb)
        x = ci * r
        if sep_exit:
            xl = wp.length(x)
            if xl > 1.0e-20:
                mu = x / xl
                if wp.length(wp.cw_mul(da, mu)) + wp.length(wp.cw_mul(db, wp.transpose(rab) * mu)) - wp.dot(mu, r) < -tol:
                    return lam * (1.0 - lam) * wp.dot(r, x), lam, x, iters, True
        y = cdiff * x
        u = wp.dot(r, x)
        u1 = -wp.dot(x, y)
        u2 = 2.0 * wp.dot(y, ci * y)
        w = lam * (1.0 - lam)
        f1 = (1.0 - 2.0 * lam) * u + w * u1
        f2 = -2.0 * u + 2.0 * (1.0 - 2.0 * lam) * u1 + w * u2
        if f1 > 0.0:
            lo = lam
        else:
            hi = lam
        new = 0.5 * (lo + hi)
        if f2 < 0.0:
            nt = lam - f1 / f2
            # rtsafe rule: bisect unless the Newton point is inside the bracket and at least halves
            # the previous step, so float32 noise in F' near the root cannot stall the iteration
            if nt >= lo and nt <= hi and wp.abs(nt - lam) <= 0.5 * wp.abs(dx_old):
                new = nt
        step = new - lam
        dx_old = step
        lam = new
        if wp.abs(step) < PW_TOL or hi - lo < PW_TOL:
            break
    x = wp.inverse((1.0 - lam) * sa + lam * sb) * r
    f = lam * (1.0 - lam) * wp.dot(r, x)
    return f, lam, x, iters, False


# ---------------------------------------------------------------------------------------------
# (a) Steepest-descent walk (Klein & Ertl, section 3.1)
# ---------------------------------------------------------------------------------------------


@wp.func
def _quadric_other(x: wp.vec3, co: wp.vec3, ro: wp.mat33, do: wp.vec3):
    """G(x) = |diag(do)^-1 ro^T (x - co)|^2 - 1 and its gradient."""
    z = wp.cw_div(wp.transpose(ro) * (x - co), do)
    return wp.dot(z, z) - 1.0, 2.0 * (ro * wp.cw_div(z, do))


@wp.func
def descent_walk(
    cs: wp.vec3, rs: wp.mat33, ds: wp.vec3, co: wp.vec3, ro: wp.mat33, do: wp.vec3, y0: wp.vec3, max_iter: int
):
    """Walk on the surface x = cs + rs diag(ds) y (|y| = 1) of one ellipsoid to the minimum of G_other.

    The direction is -grad G_other projected on the tangent plane; the trial point x + h d is
    projected back onto the surface radially in the unit-sphere frame. The step is halved when
    G_other does not decrease or the direction reverses ("leaping over the contact point") and
    grows by 1.5 after a step that neither overshoots nor reverses. Stops when
    |tangential part| < DESCENT_TOL |grad G_other| (gradients (anti)parallel).

    Returns:
        (y, x, iters): unit-sphere direction and point of the minimum, iterations used.
    """
    y = wp.normalize(y0)
    x = cs + rs * wp.cw_mul(ds, y)
    dmin = wp.min(wp.min(ds[0], ds[1]), ds[2])
    dmax = wp.max(wp.max(ds[0], ds[1]), ds[2])
    h = 0.5 * dmin
    g, grad = _quadric_other(x, co, ro, do)
    dprev = wp.vec3(0.0)
    iters = int(0)
    for _it in range(max_iter):
        nrm = wp.normalize(rs * wp.cw_div(y, ds))
        d = -(grad - wp.dot(grad, nrm) * nrm)
        dl = wp.length(d)
        if dl <= DESCENT_TOL * wp.length(grad):
            break
        iters += 1
        dh = d / dl
        if wp.dot(dh, dprev) < 0.0:
            h = 0.5 * h
        xt = x + h * dh
        yt = wp.normalize(wp.cw_div(wp.transpose(rs) * (xt - cs), ds))
        xn = cs + rs * wp.cw_mul(ds, yt)
        gn, gradn = _quadric_other(xn, co, ro, do)
        if gn < g:
            if wp.dot(dh, dprev) >= 0.0:
                h = wp.min(1.5 * h, dmax)
            y = yt
            x = xn
            g = gn
            grad = gradn
            dprev = dh
        else:
            h = 0.5 * h
        if h < 1.0e-7 * dmin:
            break
    return y, x, iters


@wp.func
def _surface_point_f64(c: wp.vec3, q: wp.quat, h: wp.vec3, y: wp.vec3):
    """c + R diag(h) y/|y| in float64."""
    rot = wp.quat_to_matrix(wp.normalize(wp.quatd(q)))
    return wp.vec3d(c) + rot * wp.cw_mul(wp.vec3d(h), wp.normalize(wp.vec3d(y)))


@wp.func
def descent_contact(
    ca: wp.vec3, qa: wp.quat, ha: wp.vec3, cb: wp.vec3, qb: wp.quat, hb: wp.vec3, n0: wp.vec3, max_iter: int
):
    """Contact points by the paper's steepest descent, once on each surface.

    q_A minimises G_B on the surface of A, q_B minimises G_A on the surface of B; each walk starts
    at the support point along the seed normal (A along +n0, B along -n0), so that a degenerate
    pair (concentric spheres, where no direction is preferred) keeps consistent points.

    Returns:
        (depth, n, q_a, q_b, iters): |q_a - q_b| [m] (float64 difference), unit normal A -> B from the
        two surface normals, the points [m] (world), iterations of both walks.
    """
    rab, r, da, db, sigma = pair_local_frame(ca, qa, ha, cb, qb, hb)
    qan = wp.normalize(qa)
    ident = wp.identity(n=3, dtype=float)
    n0l = wp.quat_rotate_inv(qan, n0)
    ya0 = wp.cw_mul(da, n0l)
    yb0 = -wp.cw_mul(db, wp.transpose(rab) * n0l)
    ya, xa, ia = descent_walk(wp.vec3(0.0), ident, da, r, rab, db, ya0, max_iter)
    yb, xb, ib = descent_walk(r, rab, db, wp.vec3(0.0), ident, da, yb0, max_iter)
    na = wp.normalize(wp.cw_div(ya, da))
    nb = wp.normalize(rab * wp.cw_div(yb, db))
    n = wp.quat_rotate(qan, safe_normalize(na - nb, n0l))
    pa = _surface_point_f64(ca, qa, ha, ya)
    pb = _surface_point_f64(cb, qb, hb, yb)
    depth = float(wp.length(pa - pb))
    return depth, n, wp.vec3(pa), wp.vec3(pb), ia + ib


# ---------------------------------------------------------------------------------------------
# (c) True penetration depth / distance: Newton on the support-function gap over unit normals
# ---------------------------------------------------------------------------------------------


@wp.func
def _gap_terms(m: wp.vec3, rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, sa: wp.mat33, sb: wp.mat33):
    """phi(m), its gradient s_A + s_B - r and Hessian sum (S - s s^T)/h, in the local frame."""
    ea, pa = _support_local(m, wp.identity(n=3, dtype=float), da)
    eb, pb = _support_local(m, rab, db)
    phi = ea + eb - wp.dot(m, r)
    g = pa + pb - r
    hess = (sa - wp.outer(pa, pa)) / ea + (sb - wp.outer(pb, pb)) / eb
    return phi, g, hess


@wp.func
def _try_seed(
    m: wp.vec3,
    best: wp.vec3,
    best_phi: float,
    rab: wp.mat33,
    r: wp.vec3,
    da: wp.vec3,
    db: wp.vec3,
):
    """Keep whichever of ``m`` (oriented along r) and ``best`` has the smaller phi."""
    mm = m
    if wp.dot(mm, r) < 0.0:
        mm = -mm
    ea, pa = _support_local(mm, wp.identity(n=3, dtype=float), da)
    eb, pb = _support_local(mm, rab, db)
    phi = ea + eb - wp.dot(mm, r)
    if phi < best_phi:
        return mm, phi
    return best, best_phi


@wp.func
def _best_seed(rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, m0: wp.vec3):
    """Smallest-phi direction (m, phi) among m0, r, the six body axes and the long axes' common perpendicular."""
    best = m0
    best_phi = float(1.0e30)
    best, best_phi = _try_seed(wp.normalize(m0), best, best_phi, rab, r, da, db)
    rl = wp.length(r)
    if rl > 1.0e-12:
        best, best_phi = _try_seed(r / rl, best, best_phi, rab, r, da, db)
    for k in range(3):
        ek = wp.vec3(0.0)
        ek[k] = 1.0
        best, best_phi = _try_seed(ek, best, best_phi, rab, r, da, db)
        best, best_phi = _try_seed(rab * ek, best, best_phi, rab, r, da, db)
    cr = wp.cross(wp.vec3(1.0, 0.0, 0.0), rab * wp.vec3(1.0, 0.0, 0.0))
    if wp.length(cr) > 1.0e-3:
        best, best_phi = _try_seed(wp.normalize(cr), best, best_phi, rab, r, da, db)
    return best, best_phi


@wp.func
def _gap_newton(
    m0: wp.vec3, rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, sa: wp.mat33, sb: wp.mat33, max_iter: int
):
    """Safeguarded Riemannian Newton for min phi over unit m from m0; returns (m, phi, iters)."""
    m = m0
    phi, g, hess = _gap_terms(m, rab, r, da, db, sa, sb)
    rl = wp.length(r)
    scale = rl + wp.max(wp.max(da[0], da[1]), da[2]) + wp.max(wp.max(db[0], db[1]), db[2])
    noise = 1.0e-6 * scale  # ~16 float32 ulps of the terms that phi is a difference of
    iters = int(0)
    # a runtime trip count: Warp unrolls constant ranges up to 16, which copied the phi
    # evaluation eight times into every caller (and the kernels grew accordingly)
    halvings = int(BACKTRACK_HALVINGS)
    for _it in range(max_iter):
        iters += 1
        step = sphere_newton_step(m, g, hess, phi)
        accepted = bool(False)
        mn = m
        phin = phi
        gn = g
        hn = hess
        for _k in range(halvings):
            mn = wp.normalize(m + step)
            phin, gn, hn = _gap_terms(mn, rab, r, da, db, sa, sb)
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
        if moved < DEPTH_TOL:
            break
    return m, phi, iters


@wp.func
def _seed_candidate(k: int, rab: wp.mat33, r: wp.vec3, m0: wp.vec3):
    """Candidate k of the multi-start: 0 m0, 1 r, 2-4 A's axes, 5-7 B's axes, 8 long axes' perpendicular."""
    c = m0
    if k == 1:
        c = r
    elif k >= 2 and k <= 4:
        c = wp.vec3(0.0)
        c[k - 2] = 1.0
    elif k >= 5 and k <= 7:
        e = wp.vec3(0.0)
        e[k - 5] = 1.0
        c = rab * e
    elif k == 8:
        c = wp.cross(wp.vec3(1.0, 0.0, 0.0), rab * wp.vec3(1.0, 0.0, 0.0))
    if wp.dot(c, r) < 0.0:
        c = -c
    return c


@wp.func
def support_gap_newton(rab: wp.mat33, r: wp.vec3, da: wp.vec3, db: wp.vec3, m0: wp.vec3, max_iter: int, multistart: bool):
    """Minimise phi(m) = |diag(da) m| + |diag(db) rab^T m| - m.r over unit m (local frame, float32).

    Riemannian Newton on the sphere: tangent gradient P g, Hessian P (H_A + H_B) P - phi P
    (P = I - m m^T, H = (S - s s^T)/h), solved in a 2-D tangent basis. Safeguards: a Levenberg
    shift keeps the 2x2 Hessian positive definite (deep overlaps, saddles), the step is capped at
    0.5 rad, and a backtracking search (8 halvings) requires phi not to increase beyond float32
    noise. The seed is the best of m0, r, the six body axes and the axes' common perpendicular.
    phi can have several local minima when the overlap is deep; when the result is deeper than
    DEEP_OVERLAP, Newton also runs from every candidate more than 10 degrees away from the
    first result, and the smallest minimum wins (rare in a simulation, so cheap on average).
    ``multistart=False`` skips those reruns (the GPU pipeline runs them in a second pass over
    the deep pairs only, so that the warps of the first stay coherent).

    Returns:
        (m, phi, iters, deep): unit minimiser (local frame), phi [sigma], Newton iterations (all
        runs), whether the first result was deeper than DEEP_OVERLAP (the multi-start's case).
    """
    sa = wp.diag(wp.cw_mul(da, da))
    sb = rab * wp.diag(wp.cw_mul(db, db)) * wp.transpose(rab)
    seed, seed_phi = _best_seed(rab, r, da, db, m0)
    m, phi, iters = _gap_newton(seed, rab, r, da, db, sa, sb, max_iter)
    deep = bool(phi > DEEP_OVERLAP)
    if deep and multistart:
        m1 = m
        candidates = int(SEED_CANDIDATES)  # runtime trip count: one inlined Newton, not nine
        for k in range(candidates):
            c = _seed_candidate(k, rab, r, m0)
            cl = wp.length(c)
            if cl > 1.0e-6:
                c = c / cl
                if wp.abs(wp.dot(c, m1)) < COS_10_DEG:
                    m2, phi2, iters2 = _gap_newton(c, rab, r, da, db, sa, sb, max_iter)
                    iters += iters2
                    if phi2 < phi:
                        m = m2
                        phi = phi2
    return m, phi, iters, deep


@wp.func
def penetration_depth(
    ca: wp.vec3,
    qa: wp.quat,
    ha: wp.vec3,
    cb: wp.vec3,
    qb: wp.quat,
    hb: wp.vec3,
    n0: wp.vec3,
    max_iter: int,
    multistart: bool,
):
    """Signed depth min_n phi(n) along the common normal (penetration depth, or minus the distance).

    Args:
        n0: seed normal A -> B (world), e.g. the Perram-Wertheim normal or the capsule seed.
        max_iter: Newton iteration cap.
        multistart: rerun from the other seeds when the overlap is deep (``support_gap_newton``).

    Returns:
        (depth, n, p_a, p_b, iters, deep): signed depth [m] (float64-evaluated), unit normal
        A -> B, common-normal points p_a on A and p_b on B [m] with p_a - p_b = depth n,
        iterations, whether the overlap is deep enough for the multi-start.
    """
    rab, r, da, db, sigma = pair_local_frame(ca, qa, ha, cb, qb, hb)
    qan = wp.normalize(qa)
    m, phi, iters, deep = support_gap_newton(rab, r, da, db, wp.quat_rotate_inv(qan, n0), max_iter, multistart)
    n = wp.quat_rotate(qan, m)
    depth, pa, pb = support_gap_f64(ca, qa, ha, cb, qb, hb, n)
    return depth, n, pa, pb, iters, deep


# ---------------------------------------------------------------------------------------------
# Per-pair composition and kernels
# ---------------------------------------------------------------------------------------------


@wp.func(inline=True)
def ellipsoid_contact(
    ca: wp.vec3,
    qa: wp.quat,
    ha: wp.vec3,
    cb: wp.vec3,
    qb: wp.quat,
    hb: wp.vec3,
    method: int,
    lam0: float,
    pw_iter_max: int,
    descent_iter_max: int,
    newton_iter_max: int,
    closest_points: bool,
    multistart: bool,
    n_warm: wp.vec3,
):
    """Full narrow phase of one pair: capsule prefilter, exact separation test, contact measure.

    Args:
        method: CONTACT_METHOD_DESCENT, CONTACT_METHOD_PW or CONTACT_METHOD_DEPTH.
        lam0: Perram-Wertheim warm start (outside (0, 1): cold start).
        closest_points: for separated pairs, also find the closest points and the distance
            (the simulation passes False and skips that work).
        multistart: for "depth", rerun Newton from the other seeds when the overlap is deep
            (False: leave that to a second pass, told by ``deep``).
        n_warm: for "depth", the contact's normal A -> B at the previous step (the simulation
            keeps it per contact), or zero for a new contact. A warm normal seeds the Newton
            refinement in place of the Perram-Wertheim normal, whose solve is then skipped; the
            result is the same minimum to the Newton tolerance (tested).

    Returns:
        (separated, depth, n, p_a, p_b, distance, lam, iters, deep): depth [m] >= 0 (0 when separated),
        unit normal A -> B, contact points [m] (common-normal points for "depth", support points
        along the normal for "perram_wertheim", the walks' end points for "descent"; closest points
        for separated pairs), distance [m] (separated pairs, else 0), PW lambda, iterations
        (PW, descent, Newton), whether "depth" found the overlap deep (the multi-start's case).
    """
    gap, sa_rel, sb_rel = capsule_gap_local(cb - ca, qa, ha, qb, hb)
    sa = ca + sa_rel
    sb = ca + sb_rel
    n0 = contact_seed_normal(ca, qa, ha, cb, qb, sa, sb)
    separated = bool(gap > 0.0)
    depth = float(0.0)
    distance = float(0.0)
    n = n0
    pa = sa
    pb = sb
    lam = lam0
    iters = wp.vec3i(0, 0, 0)
    deep = bool(False)
    # the normal that seeds "depth": the contact's stored one, else Perram-Wertheim's (one call
    # site of the Newton refinement, so that a kernel inlines it once)
    seed = n_warm
    if not separated:
        # separation test: a float32 certificate where one is at hand (the Perram-Wertheim solve
        # that seeds the contact measure, or the stored normal), the float64 chain where it is not
        rab, r, da, db, sigma = pair_local_frame(ca, qa, ha, cb, qb, hb)
        qan = wp.normalize(qa)
        verdict = int(-1)
        if method == CONTACT_METHOD_DEPTH and wp.dot(n_warm, n_warm) > 0.25:
            verdict = normal_certificate(rab, r, da, db, wp.quat_rotate_inv(qan, n_warm))
        else:
            pw_it = pw_iter_max
            if method == CONTACT_METHOD_DESCENT:
                pw_it = int(FILTER_PW_ITERS)
            f, lam, y, k, sep_early = perram_wertheim_filtered(rab, r, da, db, lam0, pw_it, True)
            iters[0] = k
            seed = wp.quat_rotate(qan, wp.normalize(y))
            verdict = 1
            if not sep_early:
                verdict = pw_certificate(rab, r, da, db, lam, y)
        if verdict < 0:
            separated = ellipsoids_separated_f64(ca, qa, ha, cb, qb, hb)
        else:
            separated = verdict == 1
    if separated:
        if closest_points:
            d, n, pa, pb, k, far = penetration_depth(ca, qa, ha, cb, qb, hb, n0, newton_iter_max, True)
            distance = wp.max(-d, 0.0)
            iters[2] = k
    elif method == CONTACT_METHOD_DESCENT:
        d, n, pa, pb, k = descent_contact(ca, qa, ha, cb, qb, hb, n0, descent_iter_max)
        depth = d
        iters[1] = k
    else:
        if method == CONTACT_METHOD_PW:
            n = seed
            depth, pa, pb = support_gap_f64(ca, qa, ha, cb, qb, hb, seed)
        else:
            depth, n, pa, pb, k2, deep = penetration_depth(ca, qa, ha, cb, qb, hb, seed, newton_iter_max, multistart)
            iters[2] = k2
        # the algebraic test has the last word at touching: no negative depth for a touching pair
        depth = wp.max(depth, 0.0)
    return separated, depth, n, pa, pb, distance, lam, iters, deep


@wp.kernel
def eval_ellipsoid_overlap(
    # Pairs:
    pos_a: wp.array[wp.vec3],
    quat_a: wp.array[wp.quat],
    axes_a: wp.array[wp.vec3],
    pos_b: wp.array[wp.vec3],
    quat_b: wp.array[wp.quat],
    axes_b: wp.array[wp.vec3],
    lambda_in: wp.array[float],
    # Options:
    method: int,
    pw_iter_max: int,
    descent_iter_max: int,
    newton_iter_max: int,
    closest_points: int,
    # Outputs:
    separated_out: wp.array[wp.int32],
    depth_out: wp.array[float],
    normal_out: wp.array[wp.vec3],
    point_a_out: wp.array[wp.vec3],
    point_b_out: wp.array[wp.vec3],
    distance_out: wp.array[float],
    lambda_out: wp.array[float],
    iters_out: wp.array[wp.vec3i],
):
    """Narrow phase for a batch of pairs, one thread per pair.

    ``method`` is a runtime argument rather than a ``wp.static`` variant: it is uniform over a
    launch (no divergence) and one module compiles instead of three, which matters on 2-core CI.
    """
    i = wp.tid()
    sep, depth, n, pa, pb, dist, lam, iters, deep = ellipsoid_contact(
        pos_a[i],
        quat_a[i],
        axes_a[i],
        pos_b[i],
        quat_b[i],
        axes_b[i],
        method,
        lambda_in[i],
        pw_iter_max,
        descent_iter_max,
        newton_iter_max,
        closest_points != 0,
        True,
        wp.vec3(0.0),
    )
    separated_out[i] = wp.where(sep, 1, 0)
    depth_out[i] = depth
    normal_out[i] = n
    point_a_out[i] = pa
    point_b_out[i] = pb
    distance_out[i] = dist
    lambda_out[i] = lam
    iters_out[i] = iters


SEPARATION_MODE_F64 = wp.constant(0)  # the float64 Sturm chain on every pair
SEPARATION_MODE_FILTERED = wp.constant(1)  # float32 filter, float64 chain for the deferred pairs
SEPARATION_MODE_FILTER_ONLY = wp.constant(2)  # the filter's verdict alone (-1: deferred)


@wp.kernel
def eval_ellipsoid_separation_mode(
    # Pairs:
    pos_a: wp.array[wp.vec3],
    quat_a: wp.array[wp.quat],
    axes_a: wp.array[wp.vec3],
    pos_b: wp.array[wp.vec3],
    quat_b: wp.array[wp.quat],
    axes_b: wp.array[wp.vec3],
    # Options:
    use_prefilter: int,
    mode: int,
    # Outputs:
    separated_out: wp.array[wp.int32],
    deferred_out: wp.array[wp.int32],
):
    """Separation flag by ``mode`` (SEPARATION_MODE_*), after the capsule prefilter if ``use_prefilter``.

    ``separated_out``: 1 separated, 0 not (-1 for a pair the filter defers in FILTER_ONLY mode);
    ``deferred_out``: 1 where the float64 chain ran (FILTERED) or would run (FILTER_ONLY).
    """
    i = wp.tid()
    ca = pos_a[i]
    qa = quat_a[i]
    ha = axes_a[i]
    cb = pos_b[i]
    qb = quat_b[i]
    hb = axes_b[i]
    sep = int(0)
    deferred = int(0)
    gap, sa, sb = capsule_gap_local(cb - ca, qa, ha, qb, hb)
    if use_prefilter != 0 and gap > 0.0:
        sep = 1
    elif mode == SEPARATION_MODE_F64:
        sep = wp.where(ellipsoids_separated_f64(ca, qa, ha, cb, qb, hb), 1, 0)
    elif mode == SEPARATION_MODE_FILTERED:
        s, d = separation_decide(ca, qa, ha, cb, qb, hb)
        sep = wp.where(s, 1, 0)
        deferred = wp.where(d, 1, 0)
    else:
        verdict, f, lam, n, iters = separation_filter(ca, qa, ha, cb, qb, hb, int(FILTER_PW_ITERS))
        sep = verdict
        deferred = wp.where(sep < 0, 1, 0)
    separated_out[i] = sep
    deferred_out[i] = deferred
