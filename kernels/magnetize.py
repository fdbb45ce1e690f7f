"""Single-particle magnetisation of ferromagnetic ellipsoids on the device (float32).

Conventions: SI units. ``H`` [A/m] is the local field seen by the particle (applied + other
particles, world frame); ``Ms`` [A/m] saturation magnetisation; moments [A·m²] are returned in
the world frame. Quaternions are Warp's ``(x, y, z, w)``, body to world; semi-axes ``(a, b, c)``
lie along body x, y, z and ``demag = (Nx, Ny, Nz)`` are the body-frame demagnetisation factors
(sum 1), e.g. from :func:`demag_factors`.

Models (Klein & Ertl, eq. 2, and a soft-iron alternative):

* saturated single domain: ``|M| = Ms``, direction u minimises
  ``E(u)/(mu0 V Ms^2) = -h·u + 1/2 sum_k N_k u_k^2`` on the unit sphere, h = H_body / Ms. The
  global minimiser solves ``(diag(N) + sigma I) u = h`` with ``sigma >= -N_min`` (a trust-region
  subproblem); see :func:`saturated_direction`.
* linear soft iron: ``M_k = H_k / (N_k + 1/chi)`` per body axis, then capped at ``|M| <= Ms``.
"""

import math

import warp as wp

wp.set_module_options({"enable_backward": False})

MODEL_SATURATED = wp.constant(0)
MODEL_LINEAR = wp.constant(1)

# Carlson R_D stopping rule: the truncation error of the final series is ~ tol^6 (Carlson 1995),
# 0.01^6 = 1e-12, far below float32 resolution.
RD_TOL = wp.constant(0.01)
RD_MAX_ITER = wp.constant(40)
# Secular-equation Newton: monotone from the left, quadratic near the root; float32 relative
# step tolerance (a few ulp) and an iteration cap that the measured worst cases stay well under.
SECULAR_TOL = wp.constant(2.0e-7)
SECULAR_MAX_ITER = wp.constant(50)
FOUR_THIRDS_PI = wp.constant(4.0 * math.pi / 3.0)


@wp.func
def carlson_rd(x: float, y: float, z: float):
    """Carlson's symmetric elliptic integral R_D(x, y, z) (duplication algorithm), x, y >= 0, z > 0."""
    s = float(0.0)
    fac = float(1.0)
    xt = x
    yt = y
    zt = z
    ave = (xt + yt + 3.0 * zt) * 0.2
    for _it in range(RD_MAX_ITER):
        ave = (xt + yt + 3.0 * zt) * 0.2
        dx = (ave - xt) / ave
        dy = (ave - yt) / ave
        dz = (ave - zt) / ave
        if wp.max(wp.max(wp.abs(dx), wp.abs(dy)), wp.abs(dz)) < RD_TOL:
            break
        sx = wp.sqrt(xt)
        sy = wp.sqrt(yt)
        sz = wp.sqrt(zt)
        lam = sx * (sy + sz) + sy * sz
        s += fac / (sz * (zt + lam))
        fac *= 0.25
        xt = 0.25 * (xt + lam)
        yt = 0.25 * (yt + lam)
        zt = 0.25 * (zt + lam)
    ave = (xt + yt + 3.0 * zt) * 0.2
    dx = (ave - xt) / ave
    dy = (ave - yt) / ave
    dz = (ave - zt) / ave
    ea = dx * dy
    eb = dz * dz
    ec = ea - eb
    ed = ea - 6.0 * eb
    ee = ed + ec + ec
    series = 1.0 + ed * (-3.0 / 14.0 + (9.0 / 88.0) * ed - (9.0 / 52.0) * dz * ee) + dz * (
        ee / 6.0 + dz * (-(9.0 / 22.0) * ec + dz * (3.0 / 26.0) * ea)
    )
    return 3.0 * s + fac * series / (ave * wp.sqrt(ave))


@wp.func
def demag_factors(axes: wp.vec3):
    """Demagnetisation factors (Nx, Ny, Nz) of an ellipsoid with semi-axes ``axes`` [m] (any order).

    Osborne (1945): N_x = (abc/3) R_D(b^2, c^2, a^2), cyclically. Axes are scaled by the largest
    first, and the three factors are divided by their sum (1 up to rounding) so they sum to 1.
    """
    amax = wp.max(wp.max(axes[0], axes[1]), axes[2])
    a = axes[0] / amax
    b = axes[1] / amax
    c = axes[2] / amax
    abc3 = a * b * c / 3.0
    nx = abc3 * carlson_rd(b * b, c * c, a * a)
    ny = abc3 * carlson_rd(c * c, a * a, b * b)
    nz = abc3 * carlson_rd(a * a, b * b, c * c)
    return wp.vec3(nx, ny, nz) / (nx + ny + nz)


@wp.func
def _secular_u(h: wp.vec3, d: wp.vec3, t: float):
    """u_k = h_k / (d_k + t), with 0 where h_k = 0 (so t = 0 is allowed in the hard case)."""
    u = wp.vec3(0.0)
    for k in range(3):
        if h[k] != 0.0:
            u[k] = h[k] / (d[k] + t)
    return u


@wp.func
def saturated_direction(h: wp.vec3, demag: wp.vec3):
    """Global minimiser u (unit, body frame) of -h·u + 1/2 sum_k N_k u_k^2 over |u| = 1.

    With d = N - N_min >= 0 and t = sigma + N_min >= 0 the optimality conditions are
    u_k = h_k / (d_k + t) and sum_k u_k^2 = 1. psi(t) = 1/|u(t)| - 1 is increasing and concave
    (More & Sorensen 1983), so Newton's method started at a point with psi <= 0 climbs
    monotonically to the root. Such a point is t_lo = max_k(|h_k| - d_k, 0) (one term alone
    already gives |u| >= 1). Hard case: h has no component on the N_min axis and
    sum_{others} (h_k/d_k)^2 <= 1; then t = 0 and the N_min component of u is
    +sqrt(1 - sum_{others} u_k^2) (sign +: both signs are global minima). Zero field gives u along
    the N_min axis.

    Args:
        h: H_body / Ms (dimensionless), body frame.
        demag: (Nx, Ny, Nz), body frame.
    """
    nmin = wp.min(wp.min(demag[0], demag[1]), demag[2])
    kmin = int(0)  # lowest index of the smallest factor
    if demag[1] < demag[kmin]:
        kmin = 1
    if demag[2] < demag[kmin]:
        kmin = 2
    d = demag - wp.vec3(nmin, nmin, nmin)
    t = float(0.0)
    for k in range(3):
        t = wp.max(t, wp.abs(h[k]) - d[k])
    t_hi = wp.length(h)
    if t_hi == 0.0:
        u0 = wp.vec3(0.0)
        u0[kmin] = 1.0
        return u0
    for _it in range(SECULAR_MAX_ITER):
        u = _secular_u(h, d, t)
        un2 = wp.dot(u, u)
        if un2 <= 1.0:
            break  # psi(t) >= 0: at the root (or t = 0 in the hard case)
        un = wp.sqrt(un2)
        dsum = float(0.0)
        for k in range(3):
            dk = d[k] + t
            if dk > 0.0:
                dsum += u[k] * u[k] / dk
        t_new = wp.min(t + (un - 1.0) * un2 / dsum, t_hi)
        if t_new - t <= SECULAR_TOL * t_new:
            t = t_new
            break
        t = t_new
    u = _secular_u(h, d, t)
    un2 = wp.dot(u, u)
    if t == 0.0 and un2 < 1.0:
        u[kmin] = wp.sqrt(1.0 - un2)  # hard case: h has no N_min component, t stayed 0
    return wp.normalize(u)


@wp.func
def moment_saturated(h_world: wp.vec3, q: wp.quat, axes: wp.vec3, demag: wp.vec3, ms: float):
    """Saturated single-domain moment m = Ms V u [A·m²], world frame; ``h_world`` is H [A/m]."""
    hb = wp.quat_rotate_inv(q, h_world) / ms
    u = saturated_direction(hb, demag)
    vol = FOUR_THIRDS_PI * axes[0] * axes[1] * axes[2]
    return wp.quat_rotate(q, (ms * vol) * u)


@wp.func
def moment_linear(h_world: wp.vec3, q: wp.quat, axes: wp.vec3, demag: wp.vec3, ms: float, chi: float):
    """Linear soft-iron moment [A·m²]: M_k = H_k / (N_k + 1/chi) per body axis, |M| capped at Ms."""
    hb = wp.quat_rotate_inv(q, h_world)
    inv_chi = 1.0 / chi
    mb = wp.vec3(hb[0] / (demag[0] + inv_chi), hb[1] / (demag[1] + inv_chi), hb[2] / (demag[2] + inv_chi))
    mn = wp.length(mb)
    if mn > ms:
        mb = mb * (ms / mn)
    vol = FOUR_THIRDS_PI * axes[0] * axes[1] * axes[2]
    return wp.quat_rotate(q, vol * mb)


@wp.kernel
def compute_demag_factors(
    # Model:
    particle_axes: wp.array[wp.vec3],
    # Output:
    particle_demag_out: wp.array[wp.vec3],
):
    """Body-frame demagnetisation factors of each particle."""
    tid = wp.tid()
    particle_demag_out[tid] = demag_factors(particle_axes[tid])


@wp.kernel
def compute_moments(
    # Model:
    particle_axes: wp.array[wp.vec3],
    particle_demag: wp.array[wp.vec3],
    saturation: float,
    susceptibility: float,
    model: int,
    # State in:
    particle_quat_in: wp.array[wp.quat],
    particle_h_in: wp.array[wp.vec3],
    # State out:
    particle_moment_out: wp.array[wp.vec3],
):
    """Moment of each particle in its local field H [A/m] (model 0: saturated, 1: linear)."""
    tid = wp.tid()
    if model == MODEL_SATURATED:
        particle_moment_out[tid] = moment_saturated(
            particle_h_in[tid], particle_quat_in[tid], particle_axes[tid], particle_demag[tid], saturation
        )
    else:
        particle_moment_out[tid] = moment_linear(
            particle_h_in[tid],
            particle_quat_in[tid],
            particle_axes[tid],
            particle_demag[tid],
            saturation,
            susceptibility,
        )
