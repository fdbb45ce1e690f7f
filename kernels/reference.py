"""Kernels that exist only as references: no production stage launches them.

``eval_dipole_all_pairs`` is the O(N^2) dipole sum behind
``warpmag.reference.dipole_sums.dipole_fields_all_pairs``; ``eval_pair_model`` evaluates one pair
model (point dipole, charge pair, softened dipole) on a batch of independent pairs, behind
``warpmag.reference.magnets.pair_model_forces`` and ``benchmarks/bench_close_range.py``.
"""

import warp as wp

from .dipole import dipole_field, dipole_field_gradient, dipole_pair_force, dipole_pair_torque
from .dipole_charges import (
    MODEL_CHARGE_PAIR,
    MODEL_SOFTENED_DIPOLE,
    charge_pair_force_torque,
    softened_dipole_pair_force,
    softened_dipole_pair_torque,
    softening_length,
)

wp.set_module_options({"enable_backward": False})


@wp.kernel
def eval_dipole_all_pairs(
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_moment: wp.array[wp.vec3],
    particle_count: int,
    # out:
    field_out: wp.array[wp.vec3],
    field_grad_out: wp.array[wp.mat33],
    force_out: wp.array[wp.vec3],
    torque_out: wp.array[wp.vec3],
):
    """O(N^2) reference: field, gradient, and pair-summed force and torque on every particle."""
    i = wp.tid()
    x_i = particle_pos[i]
    m_i = particle_moment[i]
    b = wp.vec3d(0.0)
    g = wp.mat33d(0.0)
    f = wp.vec3d(0.0)
    t = wp.vec3d(0.0)
    for j in range(particle_count):
        if j == i:
            continue
        r = x_i - particle_pos[j]
        m_j = particle_moment[j]
        b += wp.vec3d(dipole_field(m_j, r))
        g += wp.mat33d(dipole_field_gradient(m_j, r))
        f += wp.vec3d(dipole_pair_force(m_i, m_j, r))
        t += wp.vec3d(dipole_pair_torque(m_i, m_j, r))
    field_out[i] = wp.vec3(b)
    field_grad_out[i] = wp.mat33(g)
    force_out[i] = wp.vec3(f)
    torque_out[i] = wp.vec3(t)


@wp.kernel
def eval_pair_model(
    # Model switch:
    model: int,
    kappa: float,
    # Body i:
    pos_i: wp.array[wp.vec3],
    quat_i: wp.array[wp.quat],
    axes_i: wp.array[wp.vec3],
    moment_i: wp.array[wp.vec3],
    # Body j:
    pos_j: wp.array[wp.vec3],
    quat_j: wp.array[wp.quat],
    axes_j: wp.array[wp.vec3],
    moment_j: wp.array[wp.vec3],
    # out:
    force_out: wp.array[wp.vec3],
    torque_out: wp.array[wp.vec3],
):
    """Force on i [N] and torque on i [N·m] for a batch of independent pairs (i_k, j_k), one model.

    ``model``: MODEL_POINT_DIPOLE, MODEL_CHARGE_PAIR or MODEL_SOFTENED_DIPOLE (softening
    eps = kappa sqrt(l_i² + l_j²)); uniform across the launch.
    """
    k = wp.tid()
    r = pos_i[k] - pos_j[k]
    m_i = moment_i[k]
    m_j = moment_j[k]
    if model == MODEL_CHARGE_PAIR:
        f, t = charge_pair_force_torque(r, m_i, quat_i[k], axes_i[k], m_j, quat_j[k], axes_j[k])
        force_out[k] = f
        torque_out[k] = t
    elif model == MODEL_SOFTENED_DIPOLE:
        eps = softening_length(quat_i[k], axes_i[k], m_i, quat_j[k], axes_j[k], m_j, kappa)
        force_out[k] = softened_dipole_pair_force(m_i, m_j, r, eps)
        torque_out[k] = softened_dipole_pair_torque(m_i, m_j, r, eps)
    else:
        force_out[k] = dipole_pair_force(m_i, m_j, r)
        torque_out[k] = dipole_pair_torque(m_i, m_j, r)
