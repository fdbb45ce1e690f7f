"""Close-range magnetic interaction of elongated particles: magnetic charge pairs, softened dipoles.

Conventions (see ``warpmag.kernels`` for the package-wide ones): SI units; fields are flux
density B [T] (H = B / mu0 in free space); quaternions ``(x, y, z, w)`` body to world; semi-axes
``(a, b, c)`` along body x, y, z; for a pair (i, j), ``r_ij = x_i - x_j`` [m] points from j to
i, and functions return the force on i [N] and the torque on i about x_i [N·m].

**Charge pair.** Particle i with moment m [A·m²] is a magnetic charge +Q [A·m] at x + d and -Q
at x - d, with d = l u along the moment direction u = m / |m| and Q = |m| / (2 l), so 2 Q d = m
exactly. The half-length l is fixed by matching the next (octupole) term of the multipole
expansion of a uniformly magnetised ellipsoid magnetised along u (docs/design/close_range.md):

    l² = 9/10 (u_bᵀ diag(a², b², c²) u_b - (a² + b² + c²) / 3),   u_b = body-frame u,

which is 3 (a² - b²) / 5 for a prolate spheroid magnetised along its axis (then the charge pair
is the two-point Gauss rule of the spheroid's exact focal line charge). Where the formula gives
l² < (CHARGE_PAIR_L_FLOOR a)² (spheres, moments far off the long axis) l is clamped to that
floor: the pair is then a point dipole to within (floor a / r)².

Pair force and torque are the four Coulomb interactions ``mu0 Q_s Q_t p / (4 pi |p|³)`` between
the charges, ``p = r_ij + s d_i - t d_j``; each is central, so F_ji = -F_ij and
tau_i + tau_j + r_ij x F_ij = 0 hold to rounding.

**Smeared charges.** A charge can sit close to its particle's surface (moments off the long
axis), so two touching or slightly overlapping particles could bring charges within micrometres
and a near-singular 1/|p|² force would overpower the contact (the cause of filings ejected at
up to 7e3 m/s: tests/test_magnetics_charges.py::test_dense_patch_at_a_pole_ejects_no_filing). With ``r_soft`` > 0 the kernel is that of a uniformly charged
ball of radius ``r_soft`` inside it: p / max(|p|, r_soft)³, potential (3 r_soft² - |p|²) /
(2 r_soft³) inside (continuous, still a potential). The simulation takes r_soft = rho_i + rho_j
with rho = CHARGE_SMEAR c per particle, which two charges on the long axes of non-overlapping
particles do not come within (side by side their axes are >= c_i + c_j apart; end to end the
charges of 5:1 needles are 2.3 c apart), so touching configurations keep the exact charge
force. ``r_soft = 0``: point charges.

**Softened dipole.** The point-dipole pair energy with 1/r replaced by 1/s, s² = r² + eps²
(a Plummer-smoothed dipole): ``U = k [m_i·m_j / s³ - 3 (m_i·r)(m_j·r) / s⁵]``, force -grad U,
torque m_i x B_soft. eps = 0 gives the point dipole of ``warpmag.kernels.dipole`` exactly.

Precision: a charge pair's field is a difference of two Coulomb terms and the pair force a
second difference of four, each ~(l / r) (force: (l / r)^2) of a term, so the plain float32 sum
loses (r / l) (force: (r / l)^2) ulps: measured (``python benchmarks/bench_precision.py``), the
plain float32 force is off by 2.6e-3 (relative) at r = 2-6 a for 5:1 needles, by 4.3 at 20-60 a,
and by 1.3 for spheres (l at the floor, 1e-3 a) already at contact; the plain field by up to
1.7e-2. Float32 evaluation here forms each first difference f(x + d) - f(x - d) without
cancellation (``_coulomb_diff``, ``_coulomb_grad_diff``: every term the size of the result),
which leaves one difference in the force, losing r / l ulps. Against float64 numpy on the same
float32 inputs (4,000 random pairs per shape and distance band: 5:1 and 10:1 needles with moments
along and off the axis, spheres, 3:2:1, 0.1-60 a apart, smeared charges, overlaps included): field
max 2.2e-6, gradient 2.5e-5 of its norm (2e-6 beyond contact), force 1.0e-5, torque 2.2e-5 of
itself and 1.3e-6 of |m_i| |B_j| at i's charges, where the force runs in float32, i.e. where
|r| <= CHARGE_F32_REACH min(l_i, l_j) = 25 l (the one difference left then costs <= 25 x a few
ulps). Beyond that (distant pairs, and spheres or moments off the long axis, whose l sits at or
near the floor) the force keeps the float64 sum of the four terms (error 2e-7-8e-7, the float32
rounding of the output). A pair whose charges straddle a smearing ball (overlaps deeper than
the ball) also takes float64 (the kink of the smeared kernel has no cancellation-free
difference). The field and gradient are float32 for every other pair. Share of pair forces in
float32: 5:1 needles with moments near their axes 97 % at 0.1-2 a apart, 96 % at 2-6 a, 64 % at
6-20 a; 10:1 with 6:1.5:1 needles 97 / 95 / 26 %; moments off the axis 20 / 18 / 5 %; 3:2:1
blobs 36 / 32 / 9 %; spheres none. On one CPU thread float32 costs the same or slightly more
(force and torque 45 ns per pair against 41 ns for the float64 sum, field and gradient 46
against 43 ns); the gain is on GPUs, whose float64 rate is 1/2 (H100) to 1/64 (consumer cards)
of float32.
The softened dipole does not cancel and stays float32, normalising first as ``kernels/dipole.py`` does.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

from warpmag.kernels.math import MU_0_OVER_4PI as MU0_OVER_4PI  # noqa: E402  mu0 / (4 pi) [T·m/A]
CHARGE_PAIR_L_FLOOR = wp.constant(1.0e-3)  # minimum half-length l as a fraction of the long semi-axis a [-]
CHARGE_R_MIN = wp.constant(1.0e-12)  # [m] charge-charge separations below this contribute nothing
CHARGE_F32_REACH = wp.constant(25.0)  # [-] pair force in float32 where |r| <= this times the shorter half-length (module docstring)
CHARGE_SMEAR = wp.constant(0.5)  # smearing radius rho of a particle's charges as a fraction of its minor semi-axis c [-]

MODEL_POINT_DIPOLE = wp.constant(0)
MODEL_CHARGE_PAIR = wp.constant(1)
MODEL_SOFTENED_DIPOLE = wp.constant(2)


# ---------------------------------------------------------------------------------------------
# Charge pair geometry
# ---------------------------------------------------------------------------------------------


@wp.func
def charge_pair_half_length(u_body: wp.vec3, axes: wp.vec3):
    """Half-length l [m] of the charge pair of an ellipsoid magnetised along unit ``u_body`` (body frame).

    l² = 9/10 (sum_k a_k² u_k² - (a² + b² + c²)/3), clamped below at (CHARGE_PAIR_L_FLOOR a)².
    """
    a2 = wp.cw_mul(axes, axes)
    l2 = 0.9 * (wp.dot(wp.cw_mul(u_body, u_body), a2) - (a2[0] + a2[1] + a2[2]) / 3.0)
    floor = CHARGE_PAIR_L_FLOOR * axes[0]
    return wp.sqrt(wp.max(l2, floor * floor))


@wp.func
def charge_pair_offset(m: wp.vec3, q: wp.quat, axes: wp.vec3):
    """Half-separation vector d [m] (world) of a particle's charge pair: +Q at x + d, -Q at x - d.

    d = l u with u = m / |m| (the body x axis when m = 0) and l from :func:`charge_pair_half_length`.
    """
    mag = wp.length(m)
    u = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    if mag > 0.0:
        u = m / mag
    return charge_pair_half_length(wp.quat_rotate_inv(q, u), axes) * u


@wp.func
def _coulomb_d(p: wp.vec3d, r_soft: wp.float64):
    """p / max(|p|, r_soft)³ [1/m²] in float64; zero for |p| < CHARGE_R_MIN when r_soft = 0."""
    d = wp.length(p)
    if d < r_soft:
        inv = wp.float64(1.0) / r_soft
        return p * (inv * inv * inv)
    if d < wp.float64(CHARGE_R_MIN):
        return wp.vec3d(0.0)
    inv = wp.float64(1.0) / d
    return p * (inv * inv * inv)


@wp.func
def _coulomb_grad_d(p: wp.vec3d, r_soft: wp.float64):
    """d(p_a / |p|³)/dp_b = (delta_ab - 3 n_a n_b) / |p|³ [1/m³] in float64 (delta_ab / r_soft³ inside r_soft)."""
    d = wp.length(p)
    if d < r_soft:
        inv = wp.float64(1.0) / r_soft
        return wp.identity(n=3, dtype=wp.float64) * (inv * inv * inv)
    if d < wp.float64(CHARGE_R_MIN):
        return wp.mat33d(0.0)
    inv = wp.float64(1.0) / d
    n = p * inv
    return (wp.identity(n=3, dtype=wp.float64) - wp.float64(3.0) * wp.outer(n, n)) * (inv * inv * inv)


@wp.func
def _charge(m: wp.vec3, d: wp.vec3):
    """Charge Q = |m| / (2 |d|) [A·m] of a pair with moment ``m`` and half-separation ``d``, float64."""
    return wp.float64(wp.length(m)) / (wp.float64(2.0) * wp.float64(wp.length(d)))


@wp.func
def _coulomb_diff(x: wp.vec3, d: wp.vec3, r_soft: float):
    """f(x + d) - f(x - d) for f(p) = p / max(|p|, r_soft)^3, in float32 without cancellation.

    With a = x + d, b = x - d and g(s) = 1 / max(s, r_soft)^3: f(a) - f(b) = 2 d g_a + b (g_a - g_b),
    and g_a - g_b = (m_b - m_a)(m_a^2 + m_a m_b + m_b^2) / (m_a m_b)^3 (m = max(|.|, r_soft)) with
    m_b - m_a = -4 x.d / (|a| + |b|) when both are outside r_soft: every term is of the size of
    the result (~|d| / |x|^3), so float32 keeps a few ulps of it where the plain difference of two
    terms ~1 / |x|^2 loses |x| / |d| of them. Point charges (r_soft = 0) closer than CHARGE_R_MIN
    contribute nothing, as in ``_coulomb_d``.
    """
    a = x + d
    b = x - d
    la = wp.length(a)
    lb = wp.length(b)
    if r_soft < CHARGE_R_MIN and wp.min(la, lb) < CHARGE_R_MIN:
        ga = float(0.0)
        gb = float(0.0)
        if la >= CHARGE_R_MIN:
            ga = 1.0 / (la * la * la)
        if lb >= CHARGE_R_MIN:
            gb = 1.0 / (lb * lb * lb)
        return a * ga - b * gb
    if (la < r_soft) != (lb < r_soft):
        # one charge inside the ball, one outside (overlaps deeper than the ball radius): the
        # kink of g lies between them and m_b - m_a has no cancellation-free form; float64
        xd = wp.vec3d(x)
        dd = wp.vec3d(d)
        rs = wp.float64(r_soft)
        return wp.vec3(_coulomb_d(xd + dd, rs) - _coulomb_d(xd - dd, rs))
    ma = wp.max(la, r_soft)
    mb = wp.max(lb, r_soft)
    dm = float(0.0)  # both inside: g_a = g_b
    if la >= r_soft:
        dm = -4.0 * wp.dot(x, d) / (la + lb)
    ia = 1.0 / ma
    ib = 1.0 / mb
    ga = ia * ia * ia
    dg = dm * (ma * ma + ma * mb + mb * mb) * ga * (ib * ib * ib)
    return 2.0 * ga * d + dg * b


@wp.func
def _coulomb_grad_diff(x: wp.vec3, d: wp.vec3, r_soft: float):
    """grad f(x + d) - grad f(x - d) [1/m^3], float32 without cancellation (see ``_coulomb_diff``).

    grad f(p) = I g(|p|) - 3 p p^T h(|p|), g = 1/max(|p|, r_soft)^3, h = 1/|p|^5 outside r_soft and
    0 inside; a a^T - b b^T = 2 (x d^T + d x^T) and g_a - g_b, h_a - h_b factored through
    |b| - |a| = -4 x.d / (|a| + |b|).
    """
    a = x + d
    b = x - d
    la = wp.length(a)
    lb = wp.length(b)
    ident = wp.identity(n=3, dtype=float)
    if r_soft < CHARGE_R_MIN and wp.min(la, lb) < CHARGE_R_MIN:
        out = wp.mat33(0.0)
        if la >= CHARGE_R_MIN:
            na = a / la
            out += (ident - 3.0 * wp.outer(na, na)) / (la * la * la)
        if lb >= CHARGE_R_MIN:
            nb = b / lb
            out -= (ident - 3.0 * wp.outer(nb, nb)) / (lb * lb * lb)
        return out
    if (la < r_soft) != (lb < r_soft):
        # one inside the ball, one outside: float64 (as in ``_coulomb_diff``)
        xd = wp.vec3d(x)
        dd = wp.vec3d(d)
        rs = wp.float64(r_soft)
        return wp.mat33(_coulomb_grad_d(xd + dd, rs) - _coulomb_grad_d(xd - dd, rs))
    ma = wp.max(la, r_soft)
    mb = wp.max(lb, r_soft)
    outside = la >= r_soft
    dm = float(0.0)  # both inside: g_a = g_b, h_a = h_b = 0
    if outside:
        dm = -4.0 * wp.dot(x, d) / (la + lb)
    ia = 1.0 / ma
    ib = 1.0 / mb
    ga = ia * ia * ia
    gb = ib * ib * ib
    dg = dm * (ma * ma + ma * mb + mb * mb) * ga * gb
    ha = float(0.0)
    hb = float(0.0)
    if la >= r_soft:
        ha = ga * ia * ia
    if lb >= r_soft:
        hb = gb * ib * ib
    dh = float(0.0)
    if outside:
        # (|b|^5 - |a|^5) / (|a| |b|)^5
        dh = dm * (ma * ma * ma * ma + ma * ma * ma * mb + ma * ma * mb * mb + ma * mb * mb * mb + mb * mb * mb * mb) * ha * hb
    return dg * ident - 3.0 * (2.0 * ha * (wp.outer(x, d) + wp.outer(d, x)) + dh * wp.outer(b, b))


@wp.func
def _charge32(m: wp.vec3, d: wp.vec3):
    """Charge Q = |m| / (2 |d|) [A·m], float32."""
    return wp.length(m) / (2.0 * wp.length(d))


# ---------------------------------------------------------------------------------------------
# Charge pair: field at a point, pair force and torque
# ---------------------------------------------------------------------------------------------


@wp.func
def charge_pair_field_f64(m: wp.vec3, d: wp.vec3, r: wp.vec3, r_soft: float):
    """:func:`charge_pair_field` with the two Coulomb terms formed in float64 (the reference)."""
    rd = wp.vec3d(r)
    dd = wp.vec3d(d)
    rs = wp.float64(r_soft)
    c = wp.float64(MU0_OVER_4PI) * _charge(m, d)
    return wp.vec3(c * (_coulomb_d(rd - dd, rs) - _coulomb_d(rd + dd, rs)))


@wp.func
def charge_pair_field(m: wp.vec3, d: wp.vec3, r: wp.vec3, r_soft: float):
    """Flux density B [T] at offset ``r`` [m] from the centre of a charge pair (moment m, offset d).

    B = mu0/(4 pi) Q [(r - d)/|r - d|³ - (r + d)/|r + d|³], Q = |m| / (2 |d|) (each charge
    smeared over a ball of radius ``r_soft`` [m], 0 for point charges). Float32, the difference
    formed without cancellation (``_coulomb_diff``; error against float64 in the module docstring).
    """
    return (-MU0_OVER_4PI * _charge32(m, d)) * _coulomb_diff(r, d, r_soft)


@wp.func
def charge_pair_field_gradient_f64(m: wp.vec3, d: wp.vec3, r: wp.vec3, r_soft: float):
    """:func:`charge_pair_field_gradient` with the two terms formed in float64 (the reference)."""
    rd = wp.vec3d(r)
    dd = wp.vec3d(d)
    rs = wp.float64(r_soft)
    c = wp.float64(MU0_OVER_4PI) * _charge(m, d)
    return wp.mat33(c * (_coulomb_grad_d(rd - dd, rs) - _coulomb_grad_d(rd + dd, rs)))


@wp.func
def charge_pair_field_gradient(m: wp.vec3, d: wp.vec3, r: wp.vec3, r_soft: float):
    """Field gradient G[a, b] = dB_a/dx_b [T/m] at offset ``r`` from a charge pair (symmetric;
    traceless outside r_soft). Float32 without cancellation (``_coulomb_grad_diff``)."""
    return (-MU0_OVER_4PI * _charge32(m, d)) * _coulomb_grad_diff(r, d, r_soft)


@wp.func
def charge_pair_interaction_f64(r_ij: wp.vec3, m_i: wp.vec3, d_i: wp.vec3, m_j: wp.vec3, d_j: wp.vec3, r_soft: float):
    """:func:`charge_pair_interaction` with the four Coulomb terms summed in float64 (the reference)."""
    r = wp.vec3d(r_ij)
    di = wp.vec3d(d_i)
    dj = wp.vec3d(d_j)
    rs = wp.float64(r_soft)
    kqq = wp.float64(MU0_OVER_4PI) * _charge(m_i, d_i) * _charge(m_j, d_j)
    c_pp = _coulomb_d(r + di - dj, rs)  # s = +1, t = +1
    c_pm = _coulomb_d(r + di + dj, rs)  # s = +1, t = -1
    c_mp = _coulomb_d(r - di - dj, rs)  # s = -1, t = +1
    c_mm = _coulomb_d(r - di + dj, rs)  # s = -1, t = -1
    force = kqq * ((c_pp + c_mm) - (c_pm + c_mp))
    torque = kqq * wp.cross(di, (c_pp + c_mp) - (c_pm + c_mm))
    return wp.vec3(force), wp.vec3(torque)


@wp.func
def charge_pair_interaction(r_ij: wp.vec3, m_i: wp.vec3, d_i: wp.vec3, m_j: wp.vec3, d_j: wp.vec3, r_soft: float):
    """Force on i [N] and torque on i about x_i [N·m] between two charge pairs, as a tuple.

    F = k Q_i Q_j sum_{s,t = ±1} s t p_st / |p_st|³, p_st = r_ij + s d_i - t d_j,
    tau_i = sum_{s,t} s d_i x (k Q_i Q_j s t p_st / |p_st|³); k = mu0 / (4 pi); |p_st| floored
    at ``r_soft`` [m] (smeared charges, module docstring; 0: point charges).

    Precision (module docstring): with D(y, e) = f(y + e) - f(y - e) formed without cancellation,
    F = -k Q_i Q_j [D(r + d_i, d_j) - D(r - d_i, d_j)] and tau_i = -k Q_i Q_j d_i x [D(r + d_i, d_j)
    + D(r - d_i, d_j)] in float32 (the one difference left loses |r| / |d_i| ulps), where
    |r| <= CHARGE_F32_REACH min(|d_i|, |d_j|) (a criterion symmetric in i and j, so that both
    particles of a pair take the same branch); the float64 sum of the four terms
    (:func:`charge_pair_interaction_f64`) otherwise.
    """
    if wp.length(r_ij) <= CHARGE_F32_REACH * wp.min(wp.length(d_i), wp.length(d_j)):
        kqq = MU0_OVER_4PI * _charge32(m_i, d_i) * _charge32(m_j, d_j)
        d1 = _coulomb_diff(r_ij + d_i, d_j, r_soft)
        d2 = _coulomb_diff(r_ij - d_i, d_j, r_soft)
        return -kqq * (d1 - d2), -kqq * wp.cross(d_i, d1 + d2)
    return charge_pair_interaction_f64(r_ij, m_i, d_i, m_j, d_j, r_soft)


@wp.func
def _coulomb_potential_d(p: wp.vec3d, r_soft: wp.float64):
    """1 / |p| [1/m], or the uniformly charged ball's (3 r_soft² - |p|²) / (2 r_soft³) inside r_soft."""
    d = wp.length(p)
    if d < r_soft:
        return (wp.float64(3.0) * r_soft * r_soft - d * d) / (wp.float64(2.0) * r_soft * r_soft * r_soft)
    return wp.float64(1.0) / d


@wp.func
def charge_pair_energy(r_ij: wp.vec3, m_i: wp.vec3, d_i: wp.vec3, m_j: wp.vec3, d_j: wp.vec3, r_soft: float):
    """Interaction energy U [J] of two charge pairs: k Q_i Q_j sum_{s,t} s t / |p_st| (float64; smeared inside r_soft)."""
    r = wp.vec3d(r_ij)
    di = wp.vec3d(d_i)
    dj = wp.vec3d(d_j)
    rs = wp.float64(r_soft)
    kqq = wp.float64(MU0_OVER_4PI) * _charge(m_i, d_i) * _charge(m_j, d_j)
    e = _coulomb_potential_d(r + di - dj, rs) + _coulomb_potential_d(r - di + dj, rs)
    e = e - _coulomb_potential_d(r + di + dj, rs) - _coulomb_potential_d(r - di - dj, rs)
    return float(kqq * e)


@wp.func
def charge_smear_radius(axes: wp.vec3):
    """Smearing radius rho [m] of a particle's charges: CHARGE_SMEAR times its minor semi-axis."""
    return CHARGE_SMEAR * wp.min(wp.min(axes[0], axes[1]), axes[2])


@wp.func
def charge_pair_force_torque(
    r_ij: wp.vec3, m_i: wp.vec3, q_i: wp.quat, axes_i: wp.vec3, m_j: wp.vec3, q_j: wp.quat, axes_j: wp.vec3
):
    """Charge-pair force on i [N] and torque on i [N·m] from particle shapes, orientations, moments
    (charges smeared over rho_i + rho_j, as in the simulation)."""
    return charge_pair_interaction(
        r_ij, m_i, charge_pair_offset(m_i, q_i, axes_i), m_j, charge_pair_offset(m_j, q_j, axes_j),
        charge_smear_radius(axes_i) + charge_smear_radius(axes_j),
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Softened (Plummer) dipole
# ---------------------------------------------------------------------------------------------


@wp.func
def softened_dipole_field(m: wp.vec3, r: wp.vec3, eps: float):
    """Softened dipole flux density [T]: B = k (3 (m·r) r / s⁵ - m / s³), s² = |r|² + eps²."""
    s = wp.sqrt(wp.dot(r, r) + eps * eps)
    if s < CHARGE_R_MIN:
        return wp.vec3(0.0)
    inv = 1.0 / s
    n = r * inv  # |n| <= 1
    c = MU0_OVER_4PI * inv * inv * inv
    return c * (3.0 * wp.dot(m, n) * n - m)


@wp.func
def softened_dipole_field_gradient(m: wp.vec3, r: wp.vec3, eps: float):
    """G[a, b] = dB_a/dx_b [T/m] of the softened dipole: 3k/s⁵ (r mᵀ + m rᵀ + (m·r) I) - 15k (m·r) r rᵀ / s⁷.

    Symmetric; its trace 15 k (m·r) eps² / s⁷ is the smeared source (not a vacuum field).
    """
    s = wp.sqrt(wp.dot(r, r) + eps * eps)
    if s < CHARGE_R_MIN:
        return wp.mat33(0.0)
    inv = 1.0 / s
    n = r * inv
    mn = wp.dot(m, n)
    c = 3.0 * MU0_OVER_4PI * inv * inv * inv * inv
    return c * (wp.outer(n, m) + wp.outer(m, n) + wp.diag(wp.vec3(mn)) - (5.0 * mn) * wp.outer(n, n))


@wp.func
def softened_dipole_pair_force(m_i: wp.vec3, m_j: wp.vec3, r_ij: wp.vec3, eps: float):
    """Force on i [N]: F = 3k/s⁵ [(m_i·m_j) r + (m_j·r) m_i + (m_i·r) m_j - 5 (m_i·r)(m_j·r) r / s²]."""
    s = wp.sqrt(wp.dot(r_ij, r_ij) + eps * eps)
    if s < CHARGE_R_MIN:
        return wp.vec3(0.0)
    inv = 1.0 / s
    n = r_ij * inv
    c = 3.0 * MU0_OVER_4PI * inv * inv * inv * inv
    a = wp.dot(m_i, n)
    b = wp.dot(m_j, n)
    return c * (a * m_j + b * m_i + (wp.dot(m_i, m_j) - 5.0 * a * b) * n)


@wp.func
def softened_dipole_pair_torque(m_i: wp.vec3, m_j: wp.vec3, r_ij: wp.vec3, eps: float):
    """Torque on i about x_i [N·m]: m_i x B_soft,j(r_ij)."""
    return wp.cross(m_i, softened_dipole_field(m_j, r_ij, eps))


@wp.func
def softening_length(q_i: wp.quat, axes_i: wp.vec3, m_i: wp.vec3, q_j: wp.quat, axes_j: wp.vec3, m_j: wp.vec3, kappa: float):
    """Pair softening eps = kappa sqrt(l_i² + l_j²) [m] from the charge-pair half-lengths (0 for spheres)."""
    di = charge_pair_offset(m_i, q_i, axes_i)
    dj = charge_pair_offset(m_j, q_j, axes_j)
    return kappa * wp.sqrt(wp.dot(di, di) + wp.dot(dj, dj))


# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@wp.kernel
def compute_charge_offsets(
    # Model:
    particle_axes: wp.array[wp.vec3],
    # State in:
    particle_quat: wp.array[wp.quat],
    particle_moment: wp.array[wp.vec3],
    # out:
    charge_offset_out: wp.array[wp.vec3],
):
    """Charge-pair half-separation d [m] of every particle (charge Q = |m| / (2 |d|))."""
    i = wp.tid()
    charge_offset_out[i] = charge_pair_offset(particle_moment[i], particle_quat[i], particle_axes[i])
