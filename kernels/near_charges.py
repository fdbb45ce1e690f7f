"""Near field of the charge-pair close-range model (``magnetics.close_range = "charges"``).

Each particle's moment m is carried by a pair of magnetic charges +-Q at x +- d along m
(``kernels.dipole_charges``; |d| from the ellipsoid's shape so the pair's far field matches the
uniformly magnetized ellipsoid's to octupole order, Q = |m| / (2 |d|)). Within the near set
Omega_i (the 27 cells around particle i, the same set as the point-dipole near field):

* the field at x_i (magnetization sweeps) is the charge pairs' field;
* the force and torque on i are the four charge-charge Coulomb terms of each pair (charges
  smeared over ``particle_smear[i] + particle_smear[j]``, see ``kernels.dipole_charges``), which stay
  finite and, for touching needles, within tens of percent of the true force between uniformly
  magnetized ellipsoids where the point dipole is 10-165 times off (docs/design/close_range.md).

The external field and the far field act on the moment at the centre (F = G^T m, tau = m x B).

Precision: float32 throughout, in the pair's relative coordinates r = x_i - x_j, except the
pair force of pairs farther apart than CHARGE_F32_REACH = 25 times the shorter charge half-length
(and the rare charge pairs straddling a smearing ball), which ``charge_pair_interaction`` sums in
float64 (``kernels/dipole_charges.py``, module docstring: the measured errors and why). The field
and gradient sums over the neighbours are float32 (each pair term is accurate to a few ulps, so
the sum of ~50 terms keeps ~1e-5 of the terms' magnitudes).
"""

import warp as wp

from .dipole import NEAR_RULE_BLOCK, dipole_cell_coord, dipole_cells_adjacent  # noqa: F401
from .dipole_charges import charge_pair_field, charge_pair_field_gradient, charge_pair_interaction

wp.set_module_options({"enable_backward": False})


@wp.kernel
def eval_charge_near(
    # Neighbors:
    grid: wp.uint64,
    query_radius: float,
    inv_h: float,
    block: int,
    want_grad: int,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_moment: wp.array[wp.vec3],
    particle_offset: wp.array[wp.vec3],
    particle_smear: wp.array[float],
    # out:
    field_out: wp.array[wp.vec3],
    field_grad_out: wp.array[wp.mat33],
    neighbor_count_out: wp.array[wp.int32],
):
    """Field (and gradient) at each centre from the charge pairs of its near set Omega_i."""
    i = wp.tid()
    x_i = particle_pos[i]
    c_i = dipole_cell_coord(x_i, inv_h)
    b = wp.vec3(0.0)
    g = wp.mat33(0.0)
    count = int(0)
    query = wp.hash_grid_query(grid, x_i, query_radius)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j == i:
            continue
        x_j = particle_pos[j]
        if not dipole_cells_adjacent(c_i, dipole_cell_coord(x_j, inv_h), block):
            continue
        count += 1
        m_j = particle_moment[j]
        if wp.length(m_j) == 0.0:
            continue
        r = x_i - x_j
        rs = particle_smear[i] + particle_smear[j]
        b += charge_pair_field(m_j, particle_offset[j], r, rs)
        if want_grad != 0:
            g += charge_pair_field_gradient(m_j, particle_offset[j], r, rs)
    field_out[i] = b
    field_grad_out[i] = g
    neighbor_count_out[i] = count


@wp.kernel
def eval_charge_wrench(
    # Neighbors:
    grid: wp.uint64,
    query_radius: float,
    inv_h: float,
    block: int,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_moment: wp.array[wp.vec3],
    particle_offset: wp.array[wp.vec3],
    particle_smear: wp.array[float],
    field_ext: wp.array[wp.vec3],
    grad_ext: wp.array[wp.mat33],
    field_all: wp.array[wp.vec3],
    grad_all: wp.array[wp.mat33],
    field_near: wp.array[wp.vec3],
    grad_near: wp.array[wp.mat33],
    use_far: int,
    # State out:
    particle_f: wp.array[wp.vec3],
    particle_tau: wp.array[wp.vec3],
):
    """f_i += sum_near F_charges + (G_ext + G_far)^T m_i; tau_i likewise with m_i x (B_ext + B_far).

    ``field_all``/``grad_all`` are the particle fields with the far field added and
    ``field_near``/``grad_near`` their near part, so the far part is their difference.
    """
    i = wp.tid()
    x_i = particle_pos[i]
    m_i = particle_moment[i]
    d_i = particle_offset[i]
    b = field_ext[i]
    g = grad_ext[i]
    if use_far != 0:
        b = b + (field_all[i] - field_near[i])
        g = g + (grad_all[i] - grad_near[i])
    f = wp.transpose(g) * m_i
    t = wp.cross(m_i, b)
    if wp.length(m_i) > 0.0:
        c_i = dipole_cell_coord(x_i, inv_h)
        query = wp.hash_grid_query(grid, x_i, query_radius)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if j == i:
                continue
            x_j = particle_pos[j]
            if not dipole_cells_adjacent(c_i, dipole_cell_coord(x_j, inv_h), block):
                continue
            m_j = particle_moment[j]
            if wp.length(m_j) == 0.0:
                continue
            fp, tp = charge_pair_interaction(x_i - x_j, m_i, d_i, m_j, particle_offset[j], particle_smear[i] + particle_smear[j])
            f += fp
            t += tp
    particle_f[i] = particle_f[i] + f
    particle_tau[i] = particle_tau[i] + t
