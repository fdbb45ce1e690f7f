"""Float64 reference for the magnetic force and torque between uniformly magnetised ellipsoids.

Everything here exists to *measure* the particle-particle models of ``warpmag.kernels.dipole``
and ``warpmag.kernels.dipole_charges``; nothing runs in a step. The reference is numpy/scipy in
float64; at the end are float64 numpy versions of the close-range models and batched Warp
launchers (numpy in / out) of the Warp models, :func:`charge_pair_forces` and
:func:`pair_model_forces`, for tests and benchmarks.

Conventions: SI units. A body is given by its centre [m], a unit quaternion ``(x, y, z, w)``
(body to world, as Warp's), semi-axes ``(a, b, c)`` [m] along body x, y, z, and a uniform
magnetisation ``M`` [A/m] in the **world** frame. Fields are ``H`` [A/m]; ``B = mu0 H`` outside
the bodies. Forces [N] and torques [N·m] act on body i from body j; torques are about i's centre.

Physics (Gilbert / magnetic-charge picture, exact for uniform M):

* A uniformly magnetised body carries only the surface charge ``sigma = M·n`` [A/m].
* Its field outside is ``H(x) = 1/(4 pi) ∮ sigma(y) (x - y)/|x - y|^3 dA_y``
  (:func:`ellipsoid_field_quadrature`). For an ellipsoid the same field has a closed form in
  Carlson's R_D with the exterior ellipsoidal coordinate (:func:`ellipsoid_field_analytic`), and
  for a prolate spheroid (b = c) it equals the field of a line of point dipoles on the focal
  segment (:func:`spheroid_field_line`).
* Force on i: ``F = mu0 ∮ sigma_i H_j dA_i``; torque about c_i: ``tau = mu0 ∮ (x - c_i) x
  sigma_i H_j dA_i`` (:func:`ellipsoid_pair_force_torque`, one-sided). The charge forces' moment
  already contains the ``m x B`` torque (it is ``mu0 V M x H`` for a uniform H).
  :func:`pair_force_torque_reference` picks the better-conditioned side and refines until
  converged; use it for arbitrary placements near contact.

Quadrature on an ellipsoid surface: body point ``p = (a cos t, b sin t cos f, c sin t sin f)``,
polar angle t along the long axis (so the charge-carrying tips get the Gauss-Legendre end
clustering), with ``dA n = sin t (bc cos t, ac sin t cos f, ab sin t sin f) dt df``.
Gauss-Legendre in t on [0, pi]; in the periodic angle f the trapezoidal rule (uniform nodes),
which converges geometrically for periodic analytic integrands and beats Gauss-Legendre there.

Example:
    >>> import numpy as np
    >>> from warpmag.reference.magnets import ellipsoid_pair_force_torque
    >>> q = np.array([0.0, 0.0, 0.0, 1.0]); ax = np.array([5e-4, 1e-4, 1e-4]); M = np.array([1e5, 0, 0])
    >>> f, tau = ellipsoid_pair_force_torque([0, 0, 0], q, ax, M, [1e-3, 0, 0], q, ax, M)
    >>> bool(f[0] > 0.0)   # i sits behind j, head to tail: pulled towards +x
    True
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
from scipy.special import elliprd

from warpmag.constants import MU_0 as MU0  # [T·m/A]
from warpmag.constants import MU_0_OVER_4PI as MU0_OVER_4PI  # [T·m/A]
from warpmag.rotation import quat_to_matrix

# Default surface quadrature of the one-sided integral (Gauss-Legendre nodes in t, trapezoid nodes
# in f). Measured with benchmarks/bench_close_range.py: relative change of F between (96, 64) and
# (192, 128) below 3e-14 for 5:1 and 10:1 needles side by side and end to end at contact (see
# docs/design/close_range.md). A tip touching a side needs more: pair_force_torque_reference.
DEFAULT_N_THETA = 96
DEFAULT_N_PHI = 64


# ---------------------------------------------------------------------------------------------
# Geometry helpers
# ---------------------------------------------------------------------------------------------


def random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniformly distributed unit quaternions ``(x, y, z, w)``, shape (n, 4)."""
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def ellipsoid_volume(axes) -> float:
    """Volume 4/3 pi a b c [m³]."""
    a = np.asarray(axes, dtype=np.float64)
    return 4.0 / 3.0 * np.pi * float(np.prod(a))


def ellipsoid_surface_nodes(center, quat, axes, n_theta: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadrature nodes on an ellipsoid surface and their weighted outward area vectors.

    Args:
        center: (3,) [m]. quat: (4,) body to world. axes: (a, b, c) [m].
        n_theta: Gauss-Legendre nodes in the polar angle t (axis = body x).
        n_phi: Uniform (trapezoid) nodes in the azimuth f.

    Returns:
        ``(points (n, 3) [m], area_vectors (n, 3) [m²])`` with ``sum_k g(x_k) area_k`` ≈
        ``∮ g n dA``, n = n_theta * n_phi.
    """
    a, b, c = (float(v) for v in axes)
    xg, wg = np.polynomial.legendre.leggauss(n_theta)
    t = 0.5 * np.pi * (xg + 1.0)
    wt = 0.5 * np.pi * wg
    f = 2.0 * np.pi * np.arange(n_phi) / n_phi
    wf = 2.0 * np.pi / n_phi
    t, f = np.meshgrid(t, f, indexing="ij")
    w = (wt[:, None] * wf) * np.ones_like(f)
    st, ct, sf, cf = np.sin(t), np.cos(t), np.sin(f), np.cos(f)
    p = np.stack([a * ct, b * st * cf, c * st * sf], -1).reshape(-1, 3)
    nv = (st[..., None] * np.stack([b * c * ct, a * c * st * cf, a * b * st * sf], -1)).reshape(-1, 3)
    rot = quat_to_matrix(quat)
    pts = p @ rot.T + np.asarray(center, dtype=np.float64)
    area = (nv * w.reshape(-1, 1)) @ rot.T
    return pts, area


def ellipsoid_contact_distance(direction, quat_i, axes_i, quat_j, axes_j) -> float:
    """Centre distance [m] at which two ellipsoids touch when j sits at ``x_i + t * direction``.

    Perram-Wertheim: the bodies are separated iff ``max_s F(s) > 1`` with
    ``F(s) = s (1 - s) r^T [(1 - s) E_i + s E_j]^{-1} r``, ``E = R diag(a², b², c²) R^T``. F
    scales as |r|², so contact is at ``t = 1 / sqrt(max_s s (1 - s) n^T [...]^{-1} n)``.
    """
    n = np.asarray(direction, dtype=np.float64)
    n = n / np.linalg.norm(n)
    ri, rj = quat_to_matrix(quat_i), quat_to_matrix(quat_j)
    ei = ri @ np.diag(np.asarray(axes_i, dtype=np.float64) ** 2) @ ri.T
    ej = rj @ np.diag(np.asarray(axes_j, dtype=np.float64) ** 2) @ rj.T

    def neg_f(s):
        return -s * (1.0 - s) * float(n @ np.linalg.solve((1.0 - s) * ei + s * ej, n))

    # F(s) is concave on [0, 1] (Perram & Wertheim 1985), so the bounded search finds the maximum
    res = scipy.optimize.minimize_scalar(neg_f, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-12})
    return 1.0 / np.sqrt(-res.fun)


# ---------------------------------------------------------------------------------------------
# Exterior field of one uniformly magnetised ellipsoid
# ---------------------------------------------------------------------------------------------


def ellipsoid_field_quadrature(points, center, quat, axes, magnetization, n_theta: int = 64, n_phi: int = 64):
    """H [A/m] at ``points`` (P, 3) outside the ellipsoid, by surface-charge quadrature.

    ``H(x) = 1/(4 pi) sum_k (M·A_k) (x - y_k)/|x - y_k|^3`` over the surface nodes y_k with
    area vectors A_k (:func:`ellipsoid_surface_nodes`). Accurate only where the distance from x
    to the surface is large compared with the node spacing; near or on the surface use
    :func:`ellipsoid_field_analytic`.
    """
    x = np.atleast_2d(np.asarray(points, dtype=np.float64))
    y, area = ellipsoid_surface_nodes(center, quat, axes, n_theta, n_phi)
    sigma = area @ np.asarray(magnetization, dtype=np.float64)  # sigma dA [A·m]
    out = np.empty_like(x)
    block = max(1, 4_000_000 // len(y))
    for s in range(0, len(x), block):
        d = x[s : s + block, None, :] - y[None, :, :]
        inv3 = np.sum(d * d, -1) ** -1.5
        out[s : s + block] = np.einsum("pk,pkc->pc", sigma[None, :] * inv3, d) / (4.0 * np.pi)
    return out


def ellipsoidal_lambda(p_body, axes) -> np.ndarray:
    """Exterior ellipsoidal coordinate: the root L >= 0 of sum_k p_k² / (a_k² + L) = 1 (0 inside).

    Newton's method from ``max(0, |p|² - a²)``: the left-hand side is convex and decreasing in L,
    so the iterates rise monotonically to the root (quadratic convergence).
    """
    p2 = np.asarray(p_body, dtype=np.float64) ** 2
    a2 = np.asarray(axes, dtype=np.float64) ** 2
    lam = np.maximum(0.0, p2.sum(-1) - a2.max())
    inside = np.sum(p2 / a2, -1) <= 1.0
    for _ in range(60):
        g = p2 / (a2 + lam[..., None])
        f = g.sum(-1) - 1.0
        df = -np.sum(g / (a2 + lam[..., None]), -1)
        step = np.where(inside, 0.0, -f / np.where(df < 0.0, df, -1.0))
        lam = lam + step
        # quadratic convergence: after a relative step of 1e-9 the next one is below rounding
        if np.all(np.abs(step) <= 1e-9 * (lam + a2.min())):
            g = p2 / (a2 + lam[..., None])
            lam = lam + np.where(inside, 0.0, (g.sum(-1) - 1.0) / np.sum(g / (a2 + lam[..., None]), -1))
            break
    return np.where(inside, 0.0, lam)


def ellipsoid_field_analytic(points, center, quat, axes, magnetization) -> np.ndarray:
    """H [A/m] of a uniformly magnetised ellipsoid at ``points`` (P, 3), closed form.

    With body-frame point p, semi-axes a_k and L the exterior ellipsoidal coordinate (0 inside),
    ``H = -(abc/2) [diag(I_k(L)) M - 2 g (g·M) / (S D(L))]``, ``g_k = p_k / (a_k² + L)``,
    ``S = |g|²``, ``D(L) = sqrt(prod_k (a_k² + L))``, ``I_k(L) = ∫_L^∞ ds / ((a_k² + s) D(s))
    = 2/3 R_D(..., a_k² + L)``. It is H = (1/4 pi) Hess(Phi) M with Phi the Newtonian potential
    of the solid ellipsoid; inside it gives the demagnetising field ``-N M`` (N_k = abc I_k(0) / 2),
    outside it is the exterior field (B = mu0 H).
    """
    x = np.atleast_2d(np.asarray(points, dtype=np.float64))
    rot = quat_to_matrix(quat)
    ax = np.asarray(axes, dtype=np.float64)
    a2 = ax**2
    p = (x - np.asarray(center, dtype=np.float64)) @ rot  # body frame
    mb = rot.T @ np.asarray(magnetization, dtype=np.float64)
    lam = ellipsoidal_lambda(p, ax)
    s = a2[None, :] + lam[:, None]  # (P, 3)
    ik = np.stack([(2.0 / 3.0) * elliprd(s[:, (k + 1) % 3], s[:, (k + 2) % 3], s[:, k]) for k in range(3)], -1)
    abc = float(np.prod(ax))
    h = -0.5 * abc * ik * mb[None, :]
    outside = lam > 0.0
    g = p / s
    ssum = np.sum(g * g, -1)
    dl = np.sqrt(np.prod(s, -1))
    coef = np.where(outside, abc / np.where(outside, ssum * dl, 1.0), 0.0)
    h = h + coef[:, None] * g * (g @ mb)[:, None]
    return h @ rot.T


def _graded_gauss(n_panels: int, n_per: int, ratio: float = 0.3, n_uniform: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights on [-1, 1]: Gauss-Legendre panels, uniform inside, graded towards both ends.

    Breakpoints on [0, 1] are the union of k / n_uniform and 1 - ratio^k (k < n_panels), mirrored
    on [-1, 0]: the uniform part resolves points near the side of a slender body (distance ~ b),
    the geometric part points near a tip (distance ~ a - f << b).
    """
    brk = np.unique(np.concatenate([np.linspace(0.0, 1.0, n_uniform + 1), 1.0 - ratio ** np.arange(1, n_panels)]))
    xg, wg = np.polynomial.legendre.leggauss(n_per)
    lo, hi = brk[:-1, None], brk[1:, None]
    x = (0.5 * (hi - lo) * xg + 0.5 * (hi + lo)).ravel()
    w = (0.5 * (hi - lo) * wg).ravel()
    return np.concatenate([-x[::-1], x]), np.concatenate([w[::-1], w])


def spheroid_line_sources(center, quat, axes, magnetization, n_panels: int = 12, n_per: int = 16):
    """Focal-segment dipole line equivalent (outside the body) to a uniformly magnetised prolate spheroid.

    For a > b = c the Newtonian potential of the solid spheroid outside it equals that of a rod on
    the focal segment |z| <= f = sqrt(a² - b²) with density ``mu(z) = 3 V (f² - z²) / (4 f³)``, so
    the exterior H field is that of point dipoles ``mu(z) M dz``. For a sphere (f = 0) this is one
    point dipole ``V M``.

    Returns:
        ``(points (n, 3) [m], moments (n, 3) [A·m²])``.
    """
    ax = np.asarray(axes, dtype=np.float64)
    if not np.isclose(ax[1], ax[2], rtol=1e-12, atol=0.0) or ax[0] < ax[1]:
        raise ValueError("spheroid_line_sources needs a prolate spheroid a >= b = c")
    vol = ellipsoid_volume(ax)
    m = np.asarray(magnetization, dtype=np.float64)
    c0 = np.asarray(center, dtype=np.float64)
    f = np.sqrt(max(ax[0] ** 2 - ax[1] ** 2, 0.0))
    if f <= 1e-12 * ax[0]:
        return c0[None, :], (vol * m)[None, :]
    u, w = _graded_gauss(n_panels, n_per)
    z = f * u
    mu = 3.0 * vol * (f * f - z * z) / (4.0 * f**3) * (f * w)
    axis = quat_to_matrix(quat)[:, 0]
    return c0[None, :] + z[:, None] * axis[None, :], mu[:, None] * m[None, :]


def point_dipole_field(points, src_pos, src_moment) -> np.ndarray:
    """H [A/m] at ``points`` (P, 3) of point dipoles (S, 3) [A·m²] at ``src_pos`` (S, 3) [m]."""
    x = np.atleast_2d(np.asarray(points, dtype=np.float64))
    d = x[:, None, :] - np.atleast_2d(src_pos)[None, :, :]
    r = np.linalg.norm(d, axis=-1)
    n = d / r[..., None]
    m = np.atleast_2d(src_moment)[None, :, :]
    mn = np.sum(m * n, -1)
    return np.sum((3.0 * mn[..., None] * n - m) / (4.0 * np.pi * r[..., None] ** 3), axis=1)


def spheroid_field_line(points, center, quat, axes, magnetization, n_panels: int = 12, n_per: int = 16):
    """H [A/m] of a uniformly magnetised prolate spheroid outside it, from its focal dipole line."""
    src, mom = spheroid_line_sources(center, quat, axes, magnetization, n_panels, n_per)
    return point_dipole_field(points, src, mom)


# ---------------------------------------------------------------------------------------------
# Pair force and torque
# ---------------------------------------------------------------------------------------------


def ellipsoid_pair_force_torque(
    center_i,
    quat_i,
    axes_i,
    magnetization_i,
    center_j,
    quat_j,
    axes_j,
    magnetization_j,
    n_theta: int = DEFAULT_N_THETA,
    n_phi: int = DEFAULT_N_PHI,
    field: str = "analytic",
    n_theta_j: int = 64,
    n_phi_j: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
    """Force [N] and torque [N·m] (about c_i) on uniformly magnetised ellipsoid i from ellipsoid j.

    ``F = mu0 sum_k (M_i·A_k) H_j(x_k)``, ``tau = mu0 sum_k (x_k - c_i) x (M_i·A_k) H_j(x_k)``
    over i's surface nodes. ``field="analytic"`` takes H_j in closed form (accurate up to
    contact: H_j is analytic on i's surface as long as the bodies do not overlap);
    ``field="quadrature"`` takes H_j from j's surface charges with (n_theta_j, n_phi_j) nodes
    (a double surface integral; needs the gap to exceed j's node spacing).
    """
    x, area = ellipsoid_surface_nodes(center_i, quat_i, axes_i, n_theta, n_phi)
    if field == "analytic":
        h = ellipsoid_field_analytic(x, center_j, quat_j, axes_j, magnetization_j)
    elif field == "quadrature":
        h = ellipsoid_field_quadrature(x, center_j, quat_j, axes_j, magnetization_j, n_theta_j, n_phi_j)
    else:
        raise ValueError(f"field must be 'analytic' or 'quadrature', got {field!r}")
    sig = MU0 * (area @ np.asarray(magnetization_i, dtype=np.float64))
    fk = sig[:, None] * h
    return fk.sum(0), np.cross(x - np.asarray(center_i, dtype=np.float64), fk).sum(0)


def pair_force_torque_reference(
    center_i,
    quat_i,
    axes_i,
    magnetization_i,
    center_j,
    quat_j,
    axes_j,
    magnetization_j,
    rtol: float = 1.0e-9,
    n_theta: int = 32,
    n_phi: int = 24,
    max_doublings: int = 4,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Converged force on i [N] and torque on i about c_i [N·m], with the achieved relative change.

    The closed-form H_j is analytic on i's surface except near j's focal set (segment or
    ellipse), which comes close to i's surface when j's tip or thin edge touches i. Integrating
    over j's surface instead (F_i = -F_j, tau_i = -tau_j - r_ij x F_i) is then well conditioned.
    Both sides are tried at (n_theta, n_phi) and twice that; the side with the smaller relative
    change of F is refined (doubling both counts) until the change is below ``rtol`` or
    ``max_doublings`` more doublings are spent.

    Returns:
        ``(force (3,), torque (3,), change)``; ``change`` = relative difference of F between the
        last two resolutions (an error estimate of the coarser one, so a bound for the finer one).
    """
    ci, cj = np.asarray(center_i, dtype=np.float64), np.asarray(center_j, dtype=np.float64)
    bodies = ((ci, quat_i, axes_i, magnetization_i), (cj, quat_j, axes_j, magnetization_j))
    best = None
    for side in (0, 1):
        a, b = bodies[side], bodies[1 - side]
        f1, _ = ellipsoid_pair_force_torque(*a, *b, n_theta, n_phi)
        f2, t2 = ellipsoid_pair_force_torque(*a, *b, 2 * n_theta, 2 * n_phi)
        change = float(np.linalg.norm(f2 - f1) / max(np.linalg.norm(f2), 1e-300))
        if best is None or change < best[0]:
            best = (change, side, f2, t2)
    change, side, f, t = best
    a, b = bodies[side], bodies[1 - side]
    n_t, n_f = 2 * n_theta, 2 * n_phi
    for _ in range(max_doublings):
        if change <= rtol:
            break
        n_t, n_f = 2 * n_t, 2 * n_f
        f_new, t = ellipsoid_pair_force_torque(*a, *b, n_t, n_f)
        change = float(np.linalg.norm(f_new - f) / max(np.linalg.norm(f_new), 1e-300))
        f = f_new
    if side == 1:  # integrated over j: force and torque on j; Newton's third law and torque balance
        f = -f
        t = -t - np.cross(ci - cj, f)
    return f, t, change


def spheroid_pair_force_torque_line(
    center_i, quat_i, axes_i, magnetization_i, center_j, quat_j, axes_j, magnetization_j, n_panels=12, n_per=16
) -> tuple[np.ndarray, np.ndarray]:
    """Force and torque of two prolate spheroids from their focal dipole lines (independent check).

    Each body's exterior field is its focal line's, and each focal segment lies outside the
    other body, so the surface-charge force equals the force between the two dipole lines.
    The torque on i about c_i is ``sum_k [(y_k - c_i) x F_k + m_k x B_j(y_k)]``.
    """
    yi, mi = spheroid_line_sources(center_i, quat_i, axes_i, magnetization_i, n_panels, n_per)
    yj, mj = spheroid_line_sources(center_j, quat_j, axes_j, magnetization_j, n_panels, n_per)
    fk, tk = point_dipole_pair_sums(yi, mi, yj, mj, per_source=True)
    arm = yi - np.asarray(center_i, dtype=np.float64)
    return fk.sum(0), (tk + np.cross(arm, fk)).sum(0)


def point_dipole_pair_sums(yi, mi, yj, mj, per_source: bool = False):
    """Sum over dipoles k of set i of the force [N] and own-centre torque m_k x B_j [N·m] from set j.

    ``F = 3 k / r^4 [(m_i·n) m_j + (m_j·n) m_i + (m_i·m_j) n - 5 (m_i·n)(m_j·n) n]``, k = mu0/4pi.
    With ``per_source`` the (n_i, 3) per-dipole forces and torques are returned instead of sums.
    """
    d = np.asarray(yi)[:, None, :] - np.asarray(yj)[None, :, :]
    r = np.linalg.norm(d, axis=-1)
    n = d / r[..., None]
    a = np.einsum("ikc,ic->ik", n, mi)
    b = np.einsum("ikc,kc->ik", n, mj)
    mm = mi @ mj.T
    c4 = 3.0 * MU0_OVER_4PI / r**4
    f = c4[..., None] * (a[..., None] * mj[None] + b[..., None] * mi[:, None] + (mm - 5.0 * a * b)[..., None] * n)
    bfield = (MU0_OVER_4PI / r**3)[..., None] * (3.0 * b[..., None] * n - mj[None])
    fk = f.sum(1)
    tk = np.cross(mi, bfield.sum(1))
    if per_source:
        return fk, tk
    return fk.sum(0), tk.sum(0)


def point_dipole_force_torque(m_i, m_j, r_ij) -> tuple[np.ndarray, np.ndarray]:
    """Point-dipole force [N] and torque [N·m] on i from j, ``r_ij = x_i - x_j`` [m]; batched (..., 3)."""
    m_i, m_j, r = (np.asarray(v, dtype=np.float64) for v in (m_i, m_j, r_ij))
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    n = r / d
    a = np.sum(m_i * n, -1, keepdims=True)
    b = np.sum(m_j * n, -1, keepdims=True)
    mm = np.sum(m_i * m_j, -1, keepdims=True)
    f = 3.0 * MU0_OVER_4PI / d**4 * (a * m_j + b * m_i + (mm - 5.0 * a * b) * n)
    bj = MU0_OVER_4PI / d**3 * (3.0 * b * n - m_j)
    return f, np.cross(m_i, bj)


# ---------------------------------------------------------------------------------------------
# Float64 numpy versions of the close-range models (to check the Warp funcs against)
# ---------------------------------------------------------------------------------------------


def charge_pair_offset_np(moment, quat, axes, l_floor: float = 1.0e-3) -> np.ndarray:
    """Charge-pair half-separation d [m] (world), batched (..., 3): d = l u, u = m / |m|.

    l² = 9/10 (u_bᵀ diag(a², b², c²) u_b - (a² + b² + c²)/3), at least (l_floor a)².
    """
    m = np.asarray(moment, dtype=np.float64)
    rot = quat_to_matrix(quat)
    ax = np.asarray(axes, dtype=np.float64)
    mag = np.linalg.norm(m, axis=-1, keepdims=True)
    u = np.where(mag > 0.0, m / np.where(mag > 0.0, mag, 1.0), rot[..., :, 0])
    ub = np.einsum("...ji,...j->...i", rot, u)
    a2 = np.broadcast_to(ax**2, ub.shape)
    l2 = 0.9 * (np.sum(ub * ub * a2, -1) - a2.sum(-1) / 3.0)
    l_min = l_floor * np.broadcast_to(ax, ub.shape)[..., 0]
    return np.sqrt(np.maximum(l2, l_min**2))[..., None] * u


def _coulomb_np(p, r_soft):
    """p / max(|p|, r_soft)^3: a point charge, or a uniformly charged ball of radius r_soft inside it."""
    d = np.linalg.norm(p, axis=-1, keepdims=True)
    return p / np.maximum(d, np.asarray(r_soft, dtype=np.float64)[..., None]) ** 3


def charge_pair_force_torque_np(r_ij, m_i, d_i, m_j, d_j, r_soft=0.0) -> tuple[np.ndarray, np.ndarray]:
    """Float64 charge-pair force on i [N] and torque on i [N·m], batched (..., 3), r_ij = x_i - x_j.

    ``r_soft`` [m]: charges smeared over balls of that radius (``kernels.dipole_charges``); 0: point charges.
    """
    r, m_i, d_i, m_j, d_j = (np.asarray(v, dtype=np.float64) for v in (r_ij, m_i, d_i, m_j, d_j))
    qi = np.linalg.norm(m_i, axis=-1) / (2.0 * np.linalg.norm(d_i, axis=-1))
    qj = np.linalg.norm(m_j, axis=-1) / (2.0 * np.linalg.norm(d_j, axis=-1))
    kqq = (MU0_OVER_4PI * qi * qj)[..., None]
    f = np.zeros(np.broadcast_shapes(r.shape, d_i.shape, d_j.shape))
    t = np.zeros_like(f)
    for s in (1.0, -1.0):
        for u in (1.0, -1.0):
            p = r + s * d_i - u * d_j
            fp = s * u * kqq * _coulomb_np(p, r_soft)
            f = f + fp
            t = t + np.cross(s * d_i, fp)
    return f, t


def charge_pair_energy_np(r_ij, m_i, d_i, m_j, d_j, r_soft=0.0) -> np.ndarray:
    """Float64 charge-pair interaction energy [J], batched: k Q_i Q_j sum_{s,t} s t / |p_st|
    (inside ``r_soft`` the ball potential (3 r_soft² - |p|²) / (2 r_soft³))."""
    r, m_i, d_i, m_j, d_j = (np.asarray(v, dtype=np.float64) for v in (r_ij, m_i, d_i, m_j, d_j))
    qi = np.linalg.norm(m_i, axis=-1) / (2.0 * np.linalg.norm(d_i, axis=-1))
    qj = np.linalg.norm(m_j, axis=-1) / (2.0 * np.linalg.norm(d_j, axis=-1))
    e = 0.0
    for s in (1.0, -1.0):
        for u in (1.0, -1.0):
            d = np.linalg.norm(r + s * d_i - u * d_j, axis=-1)
            rs = np.asarray(r_soft, dtype=np.float64)
            inside = d < rs
            rs_safe = np.where(rs > 0.0, rs, 1.0)
            e = e + s * u * np.where(inside, (3.0 * rs_safe**2 - d**2) / (2.0 * rs_safe**3), 1.0 / np.where(inside, 1.0, d))
    return MU0_OVER_4PI * qi * qj * e


def charge_pair_field_np(m, d, r, r_soft=0.0) -> np.ndarray:
    """Float64 flux density B [T] at offset r [m] from a charge pair (moment m, half-separation d;
    charges smeared over ``r_soft``)."""
    m, d, r = (np.asarray(v, dtype=np.float64) for v in (m, d, r))
    q = np.linalg.norm(m, axis=-1, keepdims=True) / (2.0 * np.linalg.norm(d, axis=-1, keepdims=True))
    return MU0_OVER_4PI * q * (_coulomb_np(r - d, r_soft) - _coulomb_np(r + d, r_soft))


def softened_dipole_force_torque_np(m_i, m_j, r_ij, eps) -> tuple[np.ndarray, np.ndarray]:
    """Float64 softened-dipole force on i [N] and torque [N·m], s² = r² + eps², batched (..., 3)."""
    m_i, m_j, r = (np.asarray(v, dtype=np.float64) for v in (m_i, m_j, r_ij))
    s2 = np.sum(r * r, -1, keepdims=True) + np.asarray(eps, dtype=np.float64)[..., None] ** 2
    a = np.sum(m_i * r, -1, keepdims=True)
    b = np.sum(m_j * r, -1, keepdims=True)
    mm = np.sum(m_i * m_j, -1, keepdims=True)
    f = 3.0 * MU0_OVER_4PI / s2**2.5 * (mm * r + b * m_i + a * m_j - 5.0 * a * b * r / s2)
    bj = MU0_OVER_4PI * (3.0 * b * r / s2**2.5 - m_j / s2**1.5)
    return f, np.cross(m_i, bj)


# ---------------------------------------------------------------------------------------------
# Batched Warp launchers (numpy in / out) for tests and benchmarks
# ---------------------------------------------------------------------------------------------

PAIR_MODELS = {"point_dipole": 0, "charge_pair": 1, "softened_dipole": 2}


def pair_model_forces(
    model: str, pos_i, quat_i, axes_i, m_i, pos_j, quat_j, axes_j, m_j, kappa: float = 0.0, device=None
) -> tuple[np.ndarray, np.ndarray]:
    """Force on i [N] and torque on i [N·m] of N independent pairs with one Warp pair model.

    Args:
        model: ``"point_dipole"``, ``"charge_pair"`` or ``"softened_dipole"``.
        pos_i, pos_j: Centres (N, 3) [m]. quat_i, quat_j: (N, 4) ``(x, y, z, w)``.
        axes_i, axes_j: Semi-axes (N, 3) [m]. m_i, m_j: Moments (N, 3) [A·m²], world frame.
        kappa: Softening factor for ``"softened_dipole"``: eps = kappa sqrt(l_i² + l_j²).
        device: Warp device.

    Returns:
        ``(force (N, 3) [N], torque (N, 3) [N·m])``, float64 copies of the float32 results.
    """
    import warp as wp

    from warpmag.kernels import reference as kref

    if model not in PAIR_MODELS:
        raise ValueError(f"model must be one of {tuple(PAIR_MODELS)}, got {model!r}")
    n = np.atleast_2d(pos_i).shape[0]

    def arr(v, dtype, width):
        a = np.broadcast_to(np.asarray(v, dtype=np.float32), (n, width))
        return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)

    inputs = []
    for pos, quat, axes, m in ((pos_i, quat_i, axes_i, m_i), (pos_j, quat_j, axes_j, m_j)):
        inputs += [arr(pos, wp.vec3, 3), arr(quat, wp.quat, 4), arr(axes, wp.vec3, 3), arr(m, wp.vec3, 3)]
    force = wp.zeros(n, dtype=wp.vec3, device=device)
    torque = wp.zeros(n, dtype=wp.vec3, device=device)
    wp.launch(
        kref.eval_pair_model,
        dim=n,
        inputs=[PAIR_MODELS[model], float(kappa), *inputs],
        outputs=[force, torque],
        device=device,
    )
    return force.numpy().astype(np.float64), torque.numpy().astype(np.float64)


def charge_pair_forces(pos_i, quat_i, axes_i, m_i, pos_j, quat_j, axes_j, m_j, device=None):
    """Charge-pair force on i [N] and torque on i about x_i [N·m] for N pairs (numpy in / out).

    Shapes as :func:`pair_model_forces`; the force on j is ``-force`` and the torque on j is
    ``charge_pair_forces`` with i and j swapped.
    """
    return pair_model_forces("charge_pair", pos_i, quat_i, axes_i, m_i, pos_j, quat_j, axes_j, m_j, device=device)
