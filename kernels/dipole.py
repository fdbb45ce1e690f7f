"""Particle-particle magnetic dipole interactions: field, gradient, pair force and torque.

Conventions (see ``warpmag.kernels`` for the package-wide ones):

* A particle is a point dipole ``m`` [A·m²] at its centre ``x`` [m].
* The flux density [T] at ``x`` of a dipole ``m`` at ``x_j`` is, with ``r = x - x_j``,
  ``B = mu0/(4 pi) (3 (m·n) n - m) / |r|^3``, ``n = r / |r|``; ``H = B / mu0`` in free space.
* ``G[a, b] = dB_a / dx_b`` [T/m] is the field gradient. Away from the source it is symmetric
  and traceless (curl B = 0, div B = 0).
* For a pair (i, j): ``r_ij = x_i - x_j`` points from j to i. ``F_ij`` is the force on i from j,
  ``F_ij = grad_x (m_i · B_j)(x_i) = G_j(r_ij)^T m_i``, ``tau_ij = m_i x B_j(r_ij)``.
  Newton's third law ``F_ji = -F_ij`` holds exactly; torques satisfy
  ``tau_ij + tau_ji + r_ij x F_ij = 0``.

Near/far split (Klein & Ertl eq. 4). With cell size ``h`` the integer cell of a point is
``c(x) = floor(x * inv_h)`` per axis, computed in float32 exactly as ``wp.HashGrid`` does
(``inv_h = 1.0f / h``). The near set of particle i is

    Omega_i = { j != i : max_axis |c(x_j) - c(x_i)| <= 1 }        (the 27-cell block)

and the far field of i is the field of the per-cell virtual dipoles of every occupied cell
whose coordinate differs from c(x_i) by more than 1 on some axis, so near and far add up to
every particle exactly once. A second near rule, ``|r_ij| < cutoff`` (``cutoff <= h``), is for
runs without far field.

Precision: per-pair maths in float32; per-particle and per-cell sums in float64. The pair
functions never form ``r^-5`` or ``r^-7`` products: they normalise ``r`` first and multiply
the constant by ``1/|r|`` one power at a time, so that with ``|r|`` in 1e-6..1 m and ``|m|``
in 1e-12..1e-2 A·m² no intermediate leaves float32's normal range (tested at the extremes).

The two sides live in their own modules, on this one's pair maths: the near-field loop over
Omega_i in ``kernels.near_field``; the far field (the cells' virtual multipoles and their
orders, the direct sum over the cells, its reuse and the Taylor step to the particles) in
``kernels.far_field``, its FFT on the cell lattice in ``kernels.lattice_fft``.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

from .math import MU_0_OVER_4PI as MU0_OVER_4PI  # noqa: E402  mu0 / (4 pi) [T·m/A]
DIPOLE_R_MIN = wp.constant(1.0e-12)  # [m] separations below this give zero (self term, coincident points)

NEAR_RULE_BLOCK = wp.constant(0)  # Omega = the 3x3x3 cell block around the particle's cell
NEAR_RULE_SPHERE = wp.constant(1)  # Omega = particles with |r_ij| < cutoff


# ---------------------------------------------------------------------------------------------
# Pair physics
# ---------------------------------------------------------------------------------------------


@wp.func
def dipole_field(m: wp.vec3, r: wp.vec3):
    """Flux density [T] at offset ``r`` [m] from a point dipole ``m`` [A·m²].

    B = mu0/(4 pi) (3 (m·n) n - m) / |r|^3, n = r/|r|; zero for |r| < DIPOLE_R_MIN.
    """
    d = wp.length(r)
    if d < DIPOLE_R_MIN:
        return wp.vec3(0.0)
    inv_d = 1.0 / d
    n = r * inv_d
    c = MU0_OVER_4PI * inv_d * inv_d * inv_d
    return c * (3.0 * wp.dot(m, n) * n - m)


@wp.func
def dipole_field_gradient(m: wp.vec3, r: wp.vec3):
    """Field gradient G[a, b] = dB_a/dx_b [T/m] at offset ``r`` [m] from dipole ``m`` [A·m²].

    G = 3 mu0/(4 pi |r|^4) (n m^T + m n^T + (m·n) I - 5 (m·n) n n^T): symmetric, traceless.
    """
    d = wp.length(r)
    if d < DIPOLE_R_MIN:
        return wp.mat33(0.0)
    inv_d = 1.0 / d
    n = r * inv_d
    c = 3.0 * MU0_OVER_4PI * inv_d * inv_d * inv_d * inv_d
    mn = wp.dot(m, n)
    g = wp.outer(n, m) + wp.outer(m, n) + wp.diag(wp.vec3(mn)) - (5.0 * mn) * wp.outer(n, n)
    return c * g


@wp.func
def dipole_pair_force(m_i: wp.vec3, m_j: wp.vec3, r_ij: wp.vec3):
    """Force [N] on dipole ``m_i`` at x_i from dipole ``m_j`` at x_j, ``r_ij = x_i - x_j`` [m].

    F_ij = 3 mu0/(4 pi r^4) [(m_i·n) m_j + (m_j·n) m_i + (m_i·m_j) n - 5 (m_i·n)(m_j·n) n],
    n = r_ij/|r_ij|. Head-to-tail (m_i = m_j = m n): F_ij = -6 mu0 m²/(4 pi r^4) n (attraction).
    """
    d = wp.length(r_ij)
    if d < DIPOLE_R_MIN:
        return wp.vec3(0.0)
    inv_d = 1.0 / d
    n = r_ij * inv_d
    c = 3.0 * MU0_OVER_4PI * inv_d * inv_d * inv_d * inv_d
    a = wp.dot(m_i, n)
    b = wp.dot(m_j, n)
    return c * (a * m_j + b * m_i + (wp.dot(m_i, m_j) - 5.0 * a * b) * n)


@wp.func
def dipole_pair_torque(m_i: wp.vec3, m_j: wp.vec3, r_ij: wp.vec3):
    """Torque [N·m] on dipole ``m_i`` about its own centre from dipole ``m_j``: m_i x B_j(r_ij)."""
    return wp.cross(m_i, dipole_field(m_j, r_ij))


@wp.func
def dipole_cell_coord(x: wp.vec3, inv_h: float):
    """Integer cell of point ``x`` [m]: floor(x * inv_h) per axis, as ``wp.HashGrid`` bins it."""
    return wp.vec3i(int(wp.floor(x[0] * inv_h)), int(wp.floor(x[1] * inv_h)), int(wp.floor(x[2] * inv_h)))


@wp.func
def dipole_cells_adjacent(a: wp.vec3i, b: wp.vec3i, block: int):
    """True when cells ``a`` and ``b`` differ by at most ``block`` on every axis (the same
    (2 block + 1)^3 block; ``block = 1`` is the paper's 27 cells)."""
    d = a - b
    return wp.abs(d[0]) <= block and wp.abs(d[1]) <= block and wp.abs(d[2]) <= block


# ---------------------------------------------------------------------------------------------
# Near field (hash grid gather)
# ---------------------------------------------------------------------------------------------


# The near-field loop over Omega_i and its pair evaluators (point dipoles, softened point
# dipoles, charge pairs): kernels/near_field.py.


@wp.kernel
def compute_dipole_forces(
    # State in:
    particle_moment: wp.array[wp.vec3],
    field: wp.array[wp.vec3],
    field_grad: wp.array[wp.mat33],
    # State out:
    force_out: wp.array[wp.vec3],
    torque_out: wp.array[wp.vec3],
):
    """Force F = G^T m [N] and torque tau = m x B [N·m] of each particle in its field (B, G)."""
    i = wp.tid()
    m = particle_moment[i]
    force_out[i] = wp.transpose(field_grad[i]) * m
    torque_out[i] = wp.cross(m, field[i])

