"""Magnetics step kernels: moment update from the local field, the field's force and torque.

The local field at particle i is B_i = B_ext(x_i) + B_dip,i (the other particles' dipole
fields), H_i = B_i / mu0 (free space outside the particle). The force on the (rigid, fixed)
moment is F_i = grad(m_i . B) = G_i^T m_i with G[a, b] = dB_a / dx_b, and the torque is
tau_i = m_i x B_i (Klein & Ertl, sec. 3.2).

Both magnetisation models are minimisers of a per-particle energy, so that at the coupled fixed
point the forces and torques are exact derivatives of one total energy (envelope theorem) and an
isolated group of particles conserves energy:

* saturated (Klein & Ertl eq. 2): |M| = Ms, u minimises -mu0 V Ms H.u + mu0 V Ms^2/2 sum N_k u_k^2;
* soft: M minimises e(M) = mu0 V [1/2 M^T (N + 1/chi) M - M.H] over the ball |M| <= Ms. Inside
  the ball this is the linear law M_k = H_k / (N_k + 1/chi); on the sphere |M| = Ms the
  isotropic 1/chi term is a constant, so the constrained minimiser is the saturated model's.
  (Scaling the linear moment back onto the sphere, ``kernels.magnetize.moment_linear``'s cap,
  is not a minimiser: its torque m x B is not the gradient of any energy and a spinning needle
  can gain energy from it.)

Conventions: SI, B [T], H [A/m], moments [A m^2] in the world frame, Warp (x, y, z, w)
quaternions body to world, semi-axes (a, b, c) along body x, y, z.
"""

import math

import warp as wp

from .magnetize import moment_saturated
from .math import MU_0

wp.set_module_options({"enable_backward": False})

FOUR_THIRDS_PI = wp.constant(4.0 * math.pi / 3.0)
MODEL_SOFT = wp.constant(0)
MODEL_SATURATED = wp.constant(1)


@wp.func
def moment_soft(h_world: wp.vec3, q: wp.quat, axes: wp.vec3, demag: wp.vec3, ms: float, chi: float):
    """Soft-iron moment [A m^2]: the minimiser of the linear-material energy over |M| <= Ms.

    M_k = H_k / (N_k + 1/chi) in the body frame while |M| <= Ms, else the saturated model's
    direction (the minimiser on the sphere); continuous where |M_lin| = Ms.
    """
    hb = wp.quat_rotate_inv(q, h_world)
    inv_chi = 1.0 / chi
    mb = wp.vec3(hb[0] / (demag[0] + inv_chi), hb[1] / (demag[1] + inv_chi), hb[2] / (demag[2] + inv_chi))
    if wp.length(mb) > ms:
        return moment_saturated(h_world, q, axes, demag, ms)
    vol = FOUR_THIRDS_PI * axes[0] * axes[1] * axes[2]
    return wp.quat_rotate(q, vol * mb)


@wp.func
def moment_model(h_world: wp.vec3, q: wp.quat, axes: wp.vec3, demag: wp.vec3, ms: float, chi: float, model_kind: int):
    """Moment [A m^2] of one particle in its local field ``h_world`` [A/m] (``MODEL_*``)."""
    if model_kind == MODEL_SATURATED:
        return moment_saturated(h_world, q, axes, demag, ms)
    return moment_soft(h_world, q, axes, demag, ms, chi)


@wp.kernel
def update_moments(
    # Model:
    particle_axes: wp.array[wp.vec3],
    particle_demag: wp.array[wp.vec3],
    saturation_magnetization: float,
    susceptibility: float,
    model_kind: int,
    relaxation: float,
    # State in:
    particle_quat: wp.array[wp.quat],
    field_ext: wp.array[wp.vec3],
    field_dip: wp.array[wp.vec3],
    use_dip: int,
    # State in/out:
    particle_moment: wp.array[wp.vec3],
    moment_quat: wp.array[wp.quat],
):
    """m_i <- (1 - w) R_i m_i + w m(H_i): one Jacobi sweep of the coupled magnetization.

    ``moment_quat[i]`` is the orientation the stored moment was last set at; R_i carries the
    stored moment with the particle's rotation since then, so that under-relaxation lags only
    the change of the field *in the particle's frame*. Relaxing the world-frame moment instead
    (m <- (1 - w) m + w m(H)) makes the restoring torque m x B act on a lagged orientation, a
    delayed spring that pumps energy into a filing's oscillation about the field at a rate
    ~omega^2 tau (tau = dt (1 - w) / w): in two_solenoids' 70 mT bore (omega ~ 1.6e4 rad/s at
    w = 0.3, 5 us) that outgrew the angular drag and filings tumbled at 70 degrees to the field.
    A zero ``moment_quat`` (a fresh state) carries nothing.
    """
    i = wp.tid()
    q = particle_quat[i]
    b = field_ext[i]
    if use_dip != 0:
        b = b + field_dip[i]
    m = moment_model(b / MU_0, q, particle_axes[i], particle_demag[i], saturation_magnetization, susceptibility, model_kind)
    m_old = particle_moment[i]
    q_old = moment_quat[i]
    if wp.dot(q_old, q_old) > 0.0:
        m_old = wp.quat_rotate(q, wp.quat_rotate_inv(q_old, m_old))
    particle_moment[i] = (1.0 - relaxation) * m_old + relaxation * m
    moment_quat[i] = q


@wp.kernel
def apply_field_wrench(
    # State in:
    particle_moment: wp.array[wp.vec3],
    field_ext: wp.array[wp.vec3],
    grad_ext: wp.array[wp.mat33],
    field_dip: wp.array[wp.vec3],
    grad_dip: wp.array[wp.mat33],
    use_dip: int,
    # State out:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
):
    """f_i += G_i^T m_i, tau_i += m_i x B_i."""
    i = wp.tid()
    m = particle_moment[i]
    b = field_ext[i]
    g = grad_ext[i]
    if use_dip != 0:
        b = b + field_dip[i]
        g = g + grad_dip[i]
    particle_f[i] = particle_f[i] + wp.transpose(g) * m
    particle_tau[i] = particle_tau[i] + wp.cross(m, b)


@wp.kernel
def compute_magnetic_rates(
    # Model:
    particle_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    particle_radius: wp.array[float],
    # State in:
    particle_moment: wp.array[wp.vec3],
    field_ext: wp.array[wp.vec3],
    grad_ext: wp.array[wp.mat33],
    field_dip: wp.array[wp.vec3],
    grad_dip: wp.array[wp.mat33],
    use_dip: int,
    # out:
    rate_sq_out: wp.array[float],
):
    """Squared angular frequency [1/s^2] of the stiffest magnetic mode of each particle (estimate).

    Rotation: a moment m in a field B has angular stiffness at most |m||B| about any axis, so
    w_rot^2 = |m||B| / I_min. Translation: the force G^T m changes over the particle's own size
    R (the softening radius, below which pair fields stop growing), w_lin^2 = |m||G|_F / (M R).
    The symplectic step is stable for w dt < 2.
    """
    i = wp.tid()
    m = particle_moment[i]
    b = field_ext[i]
    g = grad_ext[i]
    if use_dip != 0:
        b = b + field_dip[i]
        g = g + grad_dip[i]
    inertia = particle_inertia[i]
    i_min = wp.min(wp.min(inertia[0], inertia[1]), inertia[2])
    mm = wp.length(m)
    g_norm = float(0.0)
    for a in range(3):
        for c in range(3):
            g_norm += g[a, c] * g[a, c]
    w_rot = mm * wp.length(b) / i_min
    w_lin = mm * wp.sqrt(g_norm) / (particle_mass[i] * particle_radius[i])
    rate_sq_out[i] = wp.max(w_rot, w_lin)
