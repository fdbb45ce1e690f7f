"""Kernels that exist only as references: no production stage launches them.

``eval_dipole_all_pairs`` is the O(N^2) dipole sum behind
``warpmag.reference.dipole_sums.dipole_fields_all_pairs``; ``eval_pair_model`` evaluates one pair
model (point dipole, charge pair, softened dipole) on a batch of independent pairs, behind
``warpmag.reference.magnets.pair_model_forces`` and ``benchmarks/bench_close_range.py``.
``eval_contact_ellipsoid`` is the contact stage's one-kernel variant (each particle gathers its
contacts and evaluates every pair itself, so each pair twice), the reference of the pair-list
pipeline in ``kernels.contact``: ``warpmag.reference.contacts.use_one_kernel_contacts``;
``count_contact_candidates`` times the broad phase alone (``benchmarks/bench_contacts.py``,
``benchmarks/bench_pile.py``).
"""

import warp as wp

from .contact import bounding_spheres_overlap, pair_contact_wrench, stored_contact
from .ellipsoid import capsule_gap, ellipsoids_separated
from .contact_law import ContactMaterial, raise_scale_demand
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


@wp.kernel
def eval_contact_ellipsoid(
    # Model:
    grid: wp.uint64,
    query_radius: float,
    particle_axes: wp.array[wp.vec3],
    particle_mass: wp.array[float],
    particle_inertia: wp.array[wp.vec3],
    material: ContactMaterial,
    method: int,
    pw_iter_max: int,
    newton_iter_max: int,
    descent_iter_max: int,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    particle_vel: wp.array[wp.vec3],
    particle_omega: wp.array[wp.vec3],
    history_partner: wp.array2d[wp.int32],
    history_radius: wp.array2d[float],
    history_normal: wp.array2d[wp.vec3],
    # State out:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
    contact_count: wp.array[wp.int32],
    history_partner_out: wp.array2d[wp.int32],
    history_radius_out: wp.array2d[float],
    history_normal_out: wp.array2d[wp.vec3],
    # Selective mass scaling (``track_scale``; the arrays are not read without it):
    track_scale: bool,
    mass_scale: wp.array[float],
    scale_demand: wp.array[float],
):
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    slots = history_partner.shape[1]
    xi = particle_pos[i]
    qi = particle_quat[i]
    hi = particle_axes[i]
    vi = particle_vel[i]
    wi = particle_omega[i]
    mi = particle_mass[i]
    ii = particle_inertia[i]
    f = wp.vec3(0.0)
    t = wp.vec3(0.0)
    count = int(0)
    ratio_max = float(0.0)
    query = wp.hash_grid_query(grid, xi, query_radius)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j == i:
            continue
        xj = particle_pos[j]
        hj = particle_axes[j]
        if not bounding_spheres_overlap(xi, hi, xj, hj):
            continue
        # cold Perram-Wertheim start (a stored lambda per contact did not pay: docs/design/contacts.md)
        lam0 = float(-1.0)
        r_fixed, n_warm = stored_contact(history_partner, history_radius, history_normal, i, j)
        # one call site for both orders: the i-thread and the j-thread run the same instructions
        # on the same (A, B) inputs (two inlined copies may be contracted into FMAs differently)
        a = wp.min(i, j)
        b = wp.max(i, j)
        touching, fa, ta, tb, lam, depth, r_eff, deep, n, ratio = pair_contact_wrench(
            particle_pos[a], particle_quat[a], particle_axes[a], particle_vel[a], particle_omega[a], particle_mass[a], particle_inertia[a],
            particle_pos[b], particle_quat[b], particle_axes[b], particle_vel[b], particle_omega[b], particle_mass[b], particle_inertia[b],
            material, method, lam0, pw_iter_max, newton_iter_max, descent_iter_max, r_fixed, True, n_warm,
        )  # fmt: skip
        if touching:
            if i == a:
                f += fa
                t += ta
            else:
                f -= fa
                t += tb
        if touching:
            if count < slots:
                history_partner_out[i, count] = j
                history_radius_out[i, count] = r_eff
                history_normal_out[i, count] = n
            count += 1
            ratio_max = wp.max(ratio_max, ratio)
    for k in range(count, slots):
        history_partner_out[i, k] = -1
    particle_f[i] = particle_f[i] + f
    particle_tau[i] = particle_tau[i] + t
    contact_count[i] = count
    raise_scale_demand(track_scale, mass_scale, scale_demand, i, ratio_max)


@wp.kernel
def count_contact_candidates(
    # Model:
    grid: wp.uint64,
    query_radius: float,
    particle_axes: wp.array[wp.vec3],
    separation_test: int,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    # Outputs:
    candidate_count: wp.array[wp.int32],
    capsule_count: wp.array[wp.int32],
    overlap_count: wp.array[wp.int32],
):
    """Broad phase only (benchmark): neighbours within the bounding spheres, and those the capsule
    prefilter keeps, per particle. Same loop as the reference ``eval_contact_ellipsoid`` without the narrow phase.
    With ``separation_test`` = 1 the separation test (float32 filter, float64 chain when undecided) also runs, once per pair (j > i),
    and ``overlap_count`` counts the overlapping pairs i owns."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    xi = particle_pos[i]
    qi = particle_quat[i]
    hi = particle_axes[i]
    n_sphere = int(0)
    n_capsule = int(0)
    n_overlap = int(0)
    query = wp.hash_grid_query(grid, xi, query_radius)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j == i:
            continue
        xj = particle_pos[j]
        hj = particle_axes[j]
        if not bounding_spheres_overlap(xi, hi, xj, hj):
            continue
        n_sphere += 1
        qj = particle_quat[j]
        gap, sa, sb = capsule_gap(xi, qi, hi, xj, qj, hj)
        if gap <= 0.0:
            n_capsule += 1
            if separation_test != 0 and j > i:
                if not ellipsoids_separated(xi, qi, hi, xj, qj, hj):
                    n_overlap += 1
    candidate_count[i] = n_sphere
    capsule_count[i] = n_capsule
    overlap_count[i] = n_overlap


# ---------------------------------------------------------------------------------------------
# Pair-list pipeline: candidates, a compacted list of pairs, one narrow phase per pair, a gather
# ---------------------------------------------------------------------------------------------
