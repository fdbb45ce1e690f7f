"""Magnetics step kernels: moment update from the local field, and the field's force and torque.

The local field at particle i is B_i = B_ext(x_i) + B_dip,i (the other particles' dipole
fields), H_i = B_i / mu0 (free space outside the particle). The force on the (rigid, fixed)
moment is F_i = grad(m_i . B) = G_i^T m_i with G[a, b] = dB_a / dx_b, and the torque is
tau_i = m_i x B_i (Klein & Ertl, sec. 3.2).
"""

import math

import warp as wp

from .magnetize import moment_linear, moment_saturated

wp.set_module_options({"enable_backward": False})

MU_0 = wp.constant(4.0e-7 * math.pi)  # [T m / A]
MODEL_SOFT = wp.constant(0)
MODEL_SATURATED = wp.constant(1)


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
):
    """m_i <- (1 - w) m_i + w m(H_i): one Jacobi sweep of the coupled magnetization."""
    i = wp.tid()
    b = field_ext[i]
    if use_dip != 0:
        b = b + field_dip[i]
    h = b / MU_0
    m = wp.vec3(0.0)
    if model_kind == MODEL_SATURATED:
        m = moment_saturated(h, particle_quat[i], particle_axes[i], particle_demag[i], saturation_magnetization)
    else:
        m = moment_linear(h, particle_quat[i], particle_axes[i], particle_demag[i], saturation_magnetization, susceptibility)
    particle_moment[i] = (1.0 - relaxation) * particle_moment[i] + relaxation * m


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
