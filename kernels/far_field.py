"""The dipole far field: one virtual multipole per occupied cell, summed over the cells outside
each cell's near block, and its Taylor step to the particles (Klein & Ertl sec. 3.3, eq. 4).

The near/far split, the cell rule c(x) = floor(x * inv_h) and the pair maths of a point dipole
are ``kernels.dipole``'s (module docstring); this module holds what the far side adds, in the
order a call runs it:

1. binning: each particle's integer cell and the lattice's bounding box
   (``compute_particle_cells``), a dense key per particle for the sort (``compute_cell_keys``);
2. per occupied cell, its moments about its expansion point (``compute_cell_dipoles``; for the
   lattice source the global offset, ``compute_lattice_offset``, and the points,
   ``compute_lattice_cell_pos``);
3. the far field at every occupied cell from the cells outside its block, summed directly
   (``eval_far_cells_direct*``, O(M^2); the FFT on the lattice is ``kernels.lattice_fft``);
4. with ``far_every > 1`` the device clock that says when that is due (``advance_far_clock``)
   and the cache of the last recomputation (``store_far_cache``, looked up by ``math.find_sorted``);
5. the Taylor step from the cell's point to each particle, added to its near field
   (``add_far_field``).

The cells' multipoles (``CellSources``) and the far field at their points (``CellFields``, also
the cache's layout) travel between these kernels and ``kernels.lattice_fft`` as structs of arrays.

Far-field order (``far_order``). Order 1 (the paper): cell s is one dipole M_s = sum_j m_j at
its point x_s; the cell field B_t, G_t at x_t goes to particle i of cell t by B_t + G_t d_i,
G_t, with d_i = x_i - x_t. Order 2 adds, on the source side, the first moment about x_s,
Q_s = sum_j m_j (x_j - x_s)^T (only its symmetric traceless part Q' radiates, see
``far_pair_order2``), and on the target side the next Taylor term with the
second derivatives H_t[c][a, d] = d^2 B_a / dx_c dx_d of the far field at x_t:

    B_far(x_i) = B_t + G_t d + 1/2 sum_c d_c H_t[c] d,   G_far(x_i) = G_t + sum_c d_c H_t[c],
    B_t = sum_s T(R) M_s - dT/dR : Q_s,   G_t = sum_s dT/dR M_s - d2T/dR2 : Q_s,
    H_t = sum_s d2T/dR2 M_s,   R = x_t - x_s,  T(R) = mu0/(4 pi) grad grad (1/|R|).

B keeps every term of order <= 2 in (|x_j - x_s|, |d|) / |R| except the one with the second
moment sum_j m_j (x_j - x_s)(x_j - x_s)^T; G, one derivative further, every term of order <= 1.

Order 3 adds the second moment S_s[b, c, e] = sum_j m_j,b d_j,c d_j,e (d_j = x_j - x_s; its
symmetric traceless part, 10 numbers) and one more Taylor term with the third derivatives
K_t = sum_s d^3T/dR^3 M_s of B (``far_pair_order3``):

    B_t += 1/2 d2T/dR2 : S_s,   G_t += 1/2 d3T/dR3 : S_s,   H_t -= d3T/dR3 : Q_s,
    B_far += 1/6 (K_t d d) d,   G_far += 1/2 K_t d d.

B then keeps every term of order <= 3 except the third source moment, G every term of order
<= 2. The next order of G (d^6(1/R): S in H, Q in K, fourth derivatives of B) is not
implemented; docs/design/dipole.md measures it as the error left at order 3, mostly in F.

Precision as in ``kernels.dipole``: per-pair maths in float32, per-cell sums in float64.

The order of the direct sum is fixed at compile time: one cell loop, built once per order by
``_far_cells_direct_kernel`` with the order's source terms, all three kernels in this one module
(compiled once). The cell source, the assignment and the order in the other kernels are runtime
``int`` flags, uniform across a launch (no divergence).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

from .dipole import DIPOLE_R_MIN, dipole_cell_coord, dipole_cells_adjacent, dipole_field, dipole_field_gradient  # noqa: E402
from .math import MU_0_OVER_4PI as MU0_OVER_4PI  # noqa: E402  mu0 / (4 pi) [T·m/A]
from .math import find_sorted  # noqa: E402

CELL_SOURCE_MOMENT = wp.constant(0)  # virtual dipole at sum_j (m_j·M) x_j / |M|^2 (clamped to the cell)
CELL_SOURCE_CENTROID = wp.constant(1)  # virtual dipole at the particles' centroid (paper's centre of mass)
CELL_SOURCE_LATTICE = wp.constant(2)  # virtual dipole at cell centre + one global offset (a lattice; FFT-compatible)

FAR_ASSIGN_CONSTANT = wp.constant(0)  # each particle takes its cell's far field
FAR_ASSIGN_TAYLOR = wp.constant(1)  # B_far(x_i) = B_cell + G_cell (x_i - x_cell)
CELL_COORD_NONE = wp.constant(-(2**30))  # cell coordinate of the zero-moment run of particles outside the lattice

FAR_ORDER_DIPOLE = wp.constant(1)  # one dipole per cell, first-order Taylor step to the particle (the paper)
FAR_ORDER_QUADRUPOLE = wp.constant(2)  # + the cell's first moment, second-order Taylor step
FAR_ORDER_OCTUPOLE = wp.constant(3)  # + the cell's second moment, third-order Taylor step

vec10d = wp.types.vector(length=10, dtype=wp.float64)  # distinct components of a symmetric 3-tensor
vec10f = wp.types.vector(length=10, dtype=wp.float32)
vec15d = wp.types.vector(length=15, dtype=wp.float64)  # distinct components of a symmetric 4-tensor
vec15f = wp.types.vector(length=15, dtype=wp.float32)


@wp.struct
class CellSources:
    """The occupied cells' virtual multipoles, one entry per cell run (``compute_cell_dipoles``).

    ``moment`` M [A·m²]; from ``far_order = 2`` ``quad``, the symmetric traceless first moment
    Q' [A·m³] about the cell's point; at ``far_order = 3`` ``oct``, the symmetric traceless
    second moment S' [A·m⁴] as 10 components (``symmetric_traceless3``). Below its order an
    array is a placeholder of one entry that no kernel reads.
    """

    moment: wp.array[wp.vec3]
    quad: wp.array[wp.mat33]
    oct: wp.array[vec10f]


@wp.struct
class CellFields:
    """The far field at the occupied cells' expansion points, one entry per cell run.

    ``pos`` the point x_c [m] (where the cell's virtual multipole sits and its far field is
    evaluated), ``field`` B [T] and ``grad`` G [T/m] there; from ``far_order = 2`` ``hess``
    (cells, 3) [T/m²], hess[t, c][a, d] = d²B_a/dx_c dx_d; at ``far_order = 3`` ``d3`` [T/m³],
    the 15 distinct components of K[abcd] = d³B_a/dx_b dx_c dx_d (sorted 0000 0001 ... 2222).
    Below its order an array is a placeholder of one entry that no kernel reads. The same
    layout holds the cache of the last recomputation (``store_far_cache``).
    """

    pos: wp.array[wp.vec3]
    field: wp.array[wp.vec3]
    grad: wp.array[wp.mat33]
    hess: wp.array2d[wp.mat33]
    d3: wp.array[vec15f]


# ---------------------------------------------------------------------------------------------
# Multipole algebra
# ---------------------------------------------------------------------------------------------


@wp.func
def symmetric_traceless(a: wp.mat33d):
    """(A + A^T)/2 - tr(A)/3 I."""
    s = wp.float64(0.5) * (a + wp.transpose(a))
    return s - wp.diag(wp.vec3d(wp.trace(s) / wp.float64(3.0)))


@wp.func
def kron(i: int, j: int):
    """Kronecker delta as a float32."""
    if i == j:
        return 1.0
    return 0.0


@wp.func
def _second_moment(s0: wp.mat33d, s1: wp.mat33d, s2: wp.mat33d, b: int, c: int, d: int):
    # S_bcd with S_b = s_b (row b of the moment index)
    if b == 0:
        return s0[c, d]
    if b == 1:
        return s1[c, d]
    return s2[c, d]


@wp.func
def _second_moment_sym(s0: wp.mat33d, s1: wp.mat33d, s2: wp.mat33d, i: int, j: int, k: int):
    # full symmetrisation of S_bcd (already symmetric in c, d)
    return (_second_moment(s0, s1, s2, i, j, k) + _second_moment(s0, s1, s2, j, i, k) + _second_moment(s0, s1, s2, k, i, j)) / wp.float64(3.0)


@wp.func
def _second_moment_stf(s0: wp.mat33d, s1: wp.mat33d, s2: wp.mat33d, v: wp.vec3d, i: int, j: int, k: int):
    t = _second_moment_sym(s0, s1, s2, i, j, k)
    tr = wp.float64(kron(i, j)) * v[k] + wp.float64(kron(i, k)) * v[j] + wp.float64(kron(j, k)) * v[i]
    return wp.float32(t - tr / wp.float64(5.0))


@wp.func
def symmetric_traceless3(s0: wp.mat33d, s1: wp.mat33d, s2: wp.mat33d):
    """Symmetric traceless part of S_bcd = s_b[c, d] (symmetric in c, d), distinct components.

    S' = sym(S) - 1/5 (d_ab v_c + d_ac v_b + d_bc v_a), v_a = sym(S)_abb; in the order
    000 001 002 011 012 022 111 112 122 222 (vec10f).
    """
    v = wp.vec3d(0.0)
    for a in range(3):
        for b in range(3):
            v[a] = v[a] + _second_moment_sym(s0, s1, s2, a, b, b)
    return vec10f(
        _second_moment_stf(s0, s1, s2, v, 0, 0, 0),
        _second_moment_stf(s0, s1, s2, v, 0, 0, 1),
        _second_moment_stf(s0, s1, s2, v, 0, 0, 2),
        _second_moment_stf(s0, s1, s2, v, 0, 1, 1),
        _second_moment_stf(s0, s1, s2, v, 0, 1, 2),
        _second_moment_stf(s0, s1, s2, v, 0, 2, 2),
        _second_moment_stf(s0, s1, s2, v, 1, 1, 1),
        _second_moment_stf(s0, s1, s2, v, 1, 1, 2),
        _second_moment_stf(s0, s1, s2, v, 1, 2, 2),
        _second_moment_stf(s0, s1, s2, v, 2, 2, 2),
    )


@wp.func
def shift_second_moment(s_b: wp.mat33d, q_b: wp.vec3d, m_b: wp.float64, o: wp.vec3d):
    """Row b of the second moment moved by ``o``: sum_j m_b (d_j - o)(d_j - o)^T from the sums about 0.

    ``s_b`` = sum_j m_b d_j d_j^T, ``q_b`` = sum_j m_b d_j (row b of the first moment), ``m_b``.
    """
    return s_b - wp.outer(q_b, o) - wp.outer(o, q_b) + m_b * wp.outer(o, o)


@wp.func
def second_moment_about(s0: wp.mat33d, s1: wp.mat33d, s2: wp.mat33d, q: wp.mat33d, m: wp.vec3d, o: wp.vec3d):
    """Symmetric traceless second moment about ``o`` (``symmetric_traceless3``, vec10f) from the
    sums about 0: the rows ``s_b`` of the second moment, the first moment ``q`` (row b:
    sum_j m_b d_j) and the moment ``m`` (``shift_second_moment`` row by row)."""
    return symmetric_traceless3(
        shift_second_moment(s0, q[0], m[0], o),
        shift_second_moment(s1, q[1], m[1], o),
        shift_second_moment(s2, q[2], m[2], o),
    )


@wp.func
def _count01(a: int, counts: wp.vec2i):
    """Add index ``a`` to the tally (number of 0s, number of 1s) of a symmetric multi-index."""
    if a == 0:
        counts[0] += 1
    elif a == 1:
        counts[1] += 1
    return counts


@wp.func
def sym3_index(a: int, b: int, c: int):
    """Position of the symmetric 3-index (a, b, c) in the order 000 001 002 011 012 022 111 112 122 222."""
    n = _count01(c, _count01(b, _count01(a, wp.vec2i(0, 0))))
    return (3 - n[0]) * (4 - n[0]) / 2 + (3 - n[0] - n[1])


@wp.func
def sym4_index(a: int, b: int, c: int, d: int):
    """Position of the symmetric 4-index (a, b, c, d) among the 15 sorted ones (0000 0001 ... 2222)."""
    n = _count01(d, _count01(c, _count01(b, _count01(a, wp.vec2i(0, 0)))))
    return (4 - n[0]) * (5 - n[0]) / 2 + (4 - n[0] - n[1])


@wp.func
def sym4_contract2(k: vec15f, d: wp.vec3):
    """(K d d)_ab = sum_ce K_abce d_c d_e of a fully symmetric 4-tensor from its 15 components."""
    out = wp.mat33(0.0)
    for a in range(3):
        for b in range(3):
            acc = float(0.0)
            for c in range(3):
                for e in range(3):
                    acc += k[sym4_index(a, b, c, e)] * d[c] * d[e]
            out[a, b] = acc
    return out


# ---------------------------------------------------------------------------------------------
# Cell binning (virtual multipoles)
# ---------------------------------------------------------------------------------------------


@wp.kernel
def compute_particle_cells(
    # State in:
    particle_pos: wp.array[wp.vec3],
    inv_h: float,
    track_bounds: int,
    # out:
    particle_cell_out: wp.array[wp.vec3i],
    cell_bounds_out: wp.array[wp.int32],
):
    """Integer cell per particle, and (``track_bounds``) the cell bounding box (min xyz, max xyz).

    The bounds use integer atomic min/max, which are order-independent (deterministic); with a
    fixed domain they are not needed and ``track_bounds = 0`` skips the atomics.
    """
    i = wp.tid()
    c = dipole_cell_coord(particle_pos[i], inv_h)
    particle_cell_out[i] = c
    if track_bounds != 0:
        for a in range(3):
            wp.atomic_min(cell_bounds_out, a, c[a])
            wp.atomic_max(cell_bounds_out, 3 + a, c[a])


@wp.kernel
def compute_cell_keys(
    particle_cell: wp.array[wp.vec3i],
    cell_origin: wp.vec3i,
    cell_dims: wp.vec3i,
    # out:
    key_out: wp.array[wp.int32],
    index_out: wp.array[wp.int32],
):
    """Dense linear cell index ix + nx (iy + ny iz) per particle (sort key) and the particle index.

    A particle outside the lattice gets the key nx ny nz (one past the last cell), so it sorts
    after every cell and ``compute_cell_dipoles`` leaves it out of the virtual dipoles.
    """
    i = wp.tid()
    c = particle_cell[i] - cell_origin
    inside = c[0] >= 0 and c[1] >= 0 and c[2] >= 0 and c[0] < cell_dims[0] and c[1] < cell_dims[1] and c[2] < cell_dims[2]
    if inside:
        key_out[i] = c[0] + cell_dims[0] * (c[1] + cell_dims[1] * c[2])
    else:
        key_out[i] = cell_dims[0] * cell_dims[1] * cell_dims[2]
    index_out[i] = i


@wp.kernel
def compute_cell_dipoles(
    # Binning:
    sorted_index: wp.array[wp.int32],
    run_key: wp.array[wp.int32],
    run_start: wp.array[wp.int32],
    run_length: wp.array[wp.int32],
    run_count: wp.array[wp.int32],
    cell_origin: wp.vec3i,
    cell_dims: wp.vec3i,
    h: float,
    cell_source: int,
    far_order: int,
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_moment: wp.array[wp.vec3],
    # out:
    cell_coord_out: wp.array[wp.vec3i],
    cell_pos_out: wp.array[wp.vec3],
    cell_offset_out: wp.array[wp.vec3],
    cell_moment_out: wp.array[wp.vec3],
    cell_quad_out: wp.array[wp.mat33],
    cell_oct_out: wp.array[vec10f],
    cell_oct_raw_out: wp.array2d[wp.mat33],
    particle_cell_index_out: wp.array[wp.int32],
):
    """Virtual dipole of each occupied cell: moment sum and position x_c (see ``CELL_SOURCE_*``).

    The moment-weighted position minimises |sum_j m_j (x_j - x_c)^T|_F, the first moment of the
    cell's magnetisation about x_c: x_c = sum_j (m_j·M) x_j / |M|^2 with M = sum_j m_j. For
    parallel moments it is the |m|-weighted mean and cancels the first moment exactly. Weights can
    be negative when moments oppose, so x_c is clamped to the cell; it falls back to the centroid
    when |M| < 1e-6 sum_j |m_j| (cancelling moments: the dipole term is then negligible anyway).
    For ``CELL_SOURCE_LATTICE`` x_c is the cell centre here; ``compute_lattice_cell_pos`` then
    adds the global offset. ``cell_offset_out`` is the centroid minus the cell centre. The run of
    particles outside the lattice (key nx ny nz) gets a zero moment and cell index -1.

    ``far_order = 2`` also writes the cell's first moment [A·m³] (``cell_quad_out``, not
    touched at order 1): the symmetric traceless part of Q = sum_j m_j (x_j - x_c)^T, summed in
    float64 about the cell centre and shifted, Q = Q_centre - M (x_c - centre)^T. For the
    lattice source it is left about the centre, unreduced; ``compute_lattice_cell_pos`` shifts
    and reduces it once the offset is known.

    ``far_order = 3`` also writes the second moment [A·m⁴], S_bcd = sum_j m_j,b d_j,c d_j,d
    with d_j = x_j - x_c, as its symmetric traceless part (``cell_oct_out``, 10 components, see
    ``symmetric_traceless3``; only that part radiates). Summed about the centre like Q and moved
    with ``second_moment_about``; for the lattice source it is left about the centre, unreduced,
    in ``cell_oct_raw_out[t, b]`` (row b), for ``compute_lattice_cell_pos``.
    """
    t = wp.tid()
    if t >= run_count[0]:
        return
    key = run_key[t]
    if key >= cell_dims[0] * cell_dims[1] * cell_dims[2]:
        # the run of particles outside the lattice: no virtual dipole, no far field for them
        for k in range(run_start[t], run_start[t] + run_length[t]):
            particle_cell_index_out[sorted_index[k]] = -1
        cell_coord_out[t] = wp.vec3i(CELL_COORD_NONE, CELL_COORD_NONE, CELL_COORD_NONE)
        cell_pos_out[t] = wp.vec3(0.0)
        cell_offset_out[t] = wp.vec3(0.0)
        cell_moment_out[t] = wp.vec3(0.0)
        if far_order >= FAR_ORDER_QUADRUPOLE:
            cell_quad_out[t] = wp.mat33(0.0)
        if far_order == FAR_ORDER_OCTUPOLE:
            cell_oct_out[t] = vec10f()
            if cell_source == CELL_SOURCE_LATTICE:
                for b in range(3):
                    cell_oct_raw_out[t, b] = wp.mat33(0.0)
        return
    ix = key % cell_dims[0]
    iy = (key / cell_dims[0]) % cell_dims[1]
    iz = key / (cell_dims[0] * cell_dims[1])
    c = wp.vec3i(ix, iy, iz) + cell_origin
    center = wp.vec3((float(c[0]) + 0.5) * h, (float(c[1]) + 0.5) * h, (float(c[2]) + 0.5) * h)
    start = run_start[t]
    end = start + run_length[t]
    m_sum = wp.vec3d(0.0)
    m_abs = wp.float64(0.0)
    d_mean = wp.vec3d(0.0)
    q_sum = wp.mat33d(0.0)
    s_0 = wp.mat33d(0.0)
    s_1 = wp.mat33d(0.0)
    s_2 = wp.mat33d(0.0)
    for k in range(start, end):
        j = sorted_index[k]
        m_j = wp.vec3d(particle_moment[j])
        m_sum += m_j
        m_abs += wp.length(m_j)
        d_j = wp.vec3d(particle_pos[j] - center)  # offsets from the centre keep float64 sums small
        d_mean += d_j
        if far_order >= FAR_ORDER_QUADRUPOLE:
            q_sum += wp.outer(m_j, d_j)
        if far_order == FAR_ORDER_OCTUPOLE:
            dd = wp.outer(d_j, d_j)
            s_0 += m_j[0] * dd
            s_1 += m_j[1] * dd
            s_2 += m_j[2] * dd
        particle_cell_index_out[j] = t
    d_mean = d_mean / wp.float64(end - start)
    offset = wp.vec3d(0.0)
    if cell_source == CELL_SOURCE_CENTROID:
        offset = d_mean
    elif cell_source == CELL_SOURCE_MOMENT:
        mm = wp.dot(m_sum, m_sum)
        if mm > wp.float64(1.0e-12) * m_abs * m_abs:
            d_w = wp.vec3d(0.0)
            for k in range(start, end):
                j = sorted_index[k]
                d_w += wp.dot(wp.vec3d(particle_moment[j]), m_sum) * wp.vec3d(particle_pos[j] - center)
            offset = d_w / mm
        else:
            offset = d_mean
        half = wp.float64(0.5 * h)
        offset = wp.vec3d(
            wp.clamp(offset[0], -half, half), wp.clamp(offset[1], -half, half), wp.clamp(offset[2], -half, half)
        )
    cell_coord_out[t] = c
    cell_pos_out[t] = center + wp.vec3(offset)
    cell_offset_out[t] = wp.vec3(d_mean)
    cell_moment_out[t] = wp.vec3(m_sum)
    if far_order >= FAR_ORDER_QUADRUPOLE:
        if cell_source == CELL_SOURCE_LATTICE:
            cell_quad_out[t] = wp.mat33(q_sum)  # about the centre; compute_lattice_cell_pos shifts it
        else:
            cell_quad_out[t] = wp.mat33(symmetric_traceless(q_sum - wp.outer(m_sum, offset)))
    if far_order == FAR_ORDER_OCTUPOLE:
        if cell_source == CELL_SOURCE_LATTICE:
            cell_oct_raw_out[t, 0] = wp.mat33(s_0)  # about the centre; compute_lattice_cell_pos shifts it
            cell_oct_raw_out[t, 1] = wp.mat33(s_1)
            cell_oct_raw_out[t, 2] = wp.mat33(s_2)
        else:
            cell_oct_out[t] = second_moment_about(s_0, s_1, s_2, q_sum, m_sum, offset)


@wp.kernel
def compute_lattice_offset(
    run_key: wp.array[wp.int32],
    run_length: wp.array[wp.int32],
    cell_offset: wp.array[wp.vec3],
    run_count: wp.array[wp.int32],
    key_end: int,
    # out:
    lattice_offset_out: wp.array[wp.vec3],
):
    """Mean offset of all particles from their cell centres (one thread, ordered float64 sum).

    A lattice of virtual dipoles at centre + offset is still a lattice (FFT-compatible), and in a
    layer thinner than h it sits in the layer instead of half a cell above or below it.
    """
    s = wp.vec3d(0.0)
    w = wp.float64(0.0)
    for t in range(run_count[0]):
        if run_key[t] >= key_end:
            continue  # particles outside the lattice
        n_t = wp.float64(run_length[t])
        s += n_t * wp.vec3d(cell_offset[t])
        w += n_t
    lattice_offset_out[0] = wp.vec3(s / wp.max(w, wp.float64(1.0)))


@wp.kernel
def compute_lattice_cell_pos(
    cell_coord: wp.array[wp.vec3i],
    run_count: wp.array[wp.int32],
    lattice_offset: wp.array[wp.vec3],
    h: float,
    far_order: int,
    cell_moment: wp.array[wp.vec3],
    cell_oct_raw: wp.array2d[wp.mat33],
    # out:
    cell_pos_out: wp.array[wp.vec3],
    cell_quad: wp.array[wp.mat33],
    cell_oct_out: wp.array[vec10f],
):
    """Lattice virtual-dipole position of each occupied cell: (c + 1/2) h + global offset.

    At ``far_order = 2`` also moves the first moment (in ``cell_quad``, about the centre) to that
    point and keeps its symmetric traceless part: Q = Q_centre - M offset^T. At ``far_order = 3``
    the second moment (``cell_oct_raw``, about the centre) moves with the unreduced Q
    (``second_moment_about``) before Q is reduced, and its symmetric traceless part goes to
    ``cell_oct_out``. The run of particles outside the lattice has M = Q = S = 0 and stays zero.
    """
    t = wp.tid()
    if t >= run_count[0]:
        return
    c = cell_coord[t]
    center = wp.vec3((float(c[0]) + 0.5) * h, (float(c[1]) + 0.5) * h, (float(c[2]) + 0.5) * h)
    cell_pos_out[t] = center + lattice_offset[0]
    if far_order >= FAR_ORDER_QUADRUPOLE:
        o = wp.vec3d(lattice_offset[0])
        mc = wp.vec3d(cell_moment[t])
        qc = wp.mat33d(cell_quad[t])
        if far_order == FAR_ORDER_OCTUPOLE:
            s_0 = wp.mat33d(cell_oct_raw[t, 0])
            s_1 = wp.mat33d(cell_oct_raw[t, 1])
            s_2 = wp.mat33d(cell_oct_raw[t, 2])
            cell_oct_out[t] = second_moment_about(s_0, s_1, s_2, qc, mc, o)
        cell_quad[t] = wp.mat33(symmetric_traceless(qc - wp.outer(mc, o)))


# ---------------------------------------------------------------------------------------------
# Far field at the cells: direct sums
# ---------------------------------------------------------------------------------------------


@wp.func
def far_pair_order2(m: wp.vec3, q: wp.mat33, r: wp.vec3):
    """Order-2 far-field terms of one source cell (moment ``m`` [A·m²], first moment ``q`` [A·m³]).

    A group of dipoles m_j at x_s + d_j seen from r = x - x_s has, to first order in d_j,
    B_a = T_ab(r) M_b - dT_ab/dr_c Q_bc with Q = sum_j m_j d_j^T and T = k grad grad (1/|r|).
    dT/dr is fully symmetric and traceless, so only the symmetric traceless part of Q radiates;
    ``q`` must be that part (``compute_cell_dipoles`` stores it). With n = r/|r|, mu = m·n,
    s = n·q n and c_p = mu0/(4 pi |r|^p), the three returned terms are

        B = c3 (3 mu n - m) - 3 c4 (2 q n - 5 s n)                                          [T]
        G = dB/dx = 3 c4 (n m^T + m n^T + mu I - 5 mu n n^T)
            - c5 (105 s n n^T - 30 (n (q n)^T + (q n) n^T) - 15 s I + 6 q)                  [T/m]
        H_acd = d²B_a/dx_c dx_d of the dipole part, fully symmetric, its ten distinct components
            in the order 000 001 002 011 012 022 111 112 122 222 (vec10d)                    [T/m²]
              = p n_a n_c n_d + v_a n_c n_d + v_c n_a n_d + v_d n_a n_c + w_a d_cd + w_c d_ad + w_d d_ac,
            p = 105 c5 mu, v = -15 c5 m, w = c5 (3 m - 15 mu n).

    G is symmetric and traceless, H traceless in every pair. One normalisation serves all terms.
    Zero for |r| < DIPOLE_R_MIN.
    """
    d = wp.length(r)
    if d < DIPOLE_R_MIN:
        return wp.vec3(0.0), wp.mat33(0.0), vec10d()
    inv_d = 1.0 / d
    n = r * inv_d
    c3 = MU0_OVER_4PI * inv_d * inv_d * inv_d
    c4 = c3 * inv_d
    c5 = c4 * inv_d
    mu = wp.dot(m, n)
    qn = q * n
    s = wp.dot(n, qn)
    b = c3 * (3.0 * mu * n - m) - (3.0 * c4) * (2.0 * qn - (5.0 * s) * n)
    u = (3.0 * c4) * m + (30.0 * c5) * qn
    g = wp.outer(n, u) + wp.outer(u, n) + (-15.0 * c4 * mu - 105.0 * c5 * s) * wp.outer(n, n)
    g += wp.diag(wp.vec3(3.0 * c4 * mu + 15.0 * c5 * s)) - (6.0 * c5) * q
    p = 105.0 * c5 * mu
    v = (-15.0 * c5) * m
    w = c5 * (3.0 * m - (15.0 * mu) * n)
    x = n[0]
    y = n[1]
    z = n[2]
    h = vec10d(
        wp.float64(p * x * x * x + 3.0 * v[0] * x * x + 3.0 * w[0]),
        wp.float64(p * x * x * y + 2.0 * v[0] * x * y + v[1] * x * x + w[1]),
        wp.float64(p * x * x * z + 2.0 * v[0] * x * z + v[2] * x * x + w[2]),
        wp.float64(p * x * y * y + v[0] * y * y + 2.0 * v[1] * x * y + w[0]),
        wp.float64(p * x * y * z + v[0] * y * z + v[1] * x * z + v[2] * x * y),
        wp.float64(p * x * z * z + v[0] * z * z + 2.0 * v[2] * x * z + w[0]),
        wp.float64(p * y * y * y + 3.0 * v[1] * y * y + 3.0 * w[1]),
        wp.float64(p * y * y * z + 2.0 * v[1] * y * z + v[2] * y * y + w[2]),
        wp.float64(p * y * z * z + v[1] * z * z + 2.0 * v[2] * y * z + w[1]),
        wp.float64(p * z * z * z + 3.0 * v[2] * z * z + 3.0 * w[2]),
    )
    return b, g, h


@wp.func
def sym3_dot(s: vec10f, n: wp.vec3):
    """(S n)_ab = sum_c S_abc n_c of a fully symmetric 3-tensor given by its 10 components."""
    x = n[0]
    y = n[1]
    z = n[2]
    a00 = s[0] * x + s[1] * y + s[2] * z
    a01 = s[1] * x + s[3] * y + s[4] * z
    a02 = s[2] * x + s[4] * y + s[5] * z
    a11 = s[3] * x + s[6] * y + s[7] * z
    a12 = s[4] * x + s[7] * y + s[8] * z
    a22 = s[5] * x + s[8] * y + s[9] * z
    return wp.mat33(a00, a01, a02, a01, a11, a12, a02, a12, a22)


@wp.func
def _far_hess_component(
    n: wp.vec3, m: wp.vec3, mu: float, q: wp.mat33, qn: wp.vec3, s: float, c5: float, c6: float, a: int, b: int, c: int
):
    # H_abc = (T4 M)_abc - (T5 : Q')_abc, T^(p) = k d^p(1/r) (see far_pair_order3)
    na = n[a]
    nb = n[b]
    nc = n[c]
    dab = kron(a, b)
    dac = kron(a, c)
    dbc = kron(b, c)
    nnn = na * nb * nc
    dn = dab * nc + dac * nb + dbc * na
    t4m = 105.0 * mu * nnn - 15.0 * (m[a] * nb * nc + m[b] * na * nc + m[c] * na * nb) - 15.0 * mu * dn
    t4m += 3.0 * (m[a] * dbc + m[b] * dac + m[c] * dab)
    t5q = -945.0 * s * nnn + 210.0 * (qn[a] * nb * nc + qn[b] * na * nc + qn[c] * na * nb) + 105.0 * s * dn
    t5q -= 30.0 * (q[a, b] * nc + q[a, c] * nb + q[b, c] * na) + 30.0 * (qn[a] * dbc + qn[b] * dac + qn[c] * dab)
    return wp.float64(c5 * t4m - c6 * t5q)


@wp.func
def _far_d3_component(n: wp.vec3, m: wp.vec3, mu: float, c6: float, a: int, b: int, c: int, d: int):
    # K_abcd = (T5 M)_abcd (see far_pair_order3)
    na = n[a]
    nb = n[b]
    nc = n[c]
    nd = n[d]
    dab = kron(a, b)
    dac = kron(a, c)
    dad = kron(a, d)
    dbc = kron(b, c)
    dbd = kron(b, d)
    dcd = kron(c, d)
    v = -945.0 * mu * na * nb * nc * nd
    v += 105.0 * (m[a] * nb * nc * nd + m[b] * na * nc * nd + m[c] * na * nb * nd + m[d] * na * nb * nc)
    v += 105.0 * mu * (dab * nc * nd + dac * nb * nd + dad * nb * nc + dbc * na * nd + dbd * na * nc + dcd * na * nb)
    v -= 15.0 * mu * (dab * dcd + dac * dbd + dad * dbc)
    v -= 15.0 * (
        m[a] * (nb * dcd + nc * dbd + nd * dbc)
        + m[b] * (na * dcd + nc * dad + nd * dac)
        + m[c] * (na * dbd + nb * dad + nd * dab)
        + m[d] * (na * dbc + nb * dac + nc * dab)
    )
    return wp.float64(c6 * v)


@wp.func
def far_pair_order3(m: wp.vec3, q: wp.mat33, so: vec10f, r: wp.vec3):
    """Order-3 far-field terms of one source cell: moment ``m``, first moment ``q``, second moment ``so``.

    A group of dipoles m_j at x_s + d_j seen from r = x - x_s has, to second order in d_j,
    B_a = T_ab M_b - T_abc Q_bc + 1/2 T_abcd S_bcd, T_a..(r) = k d^p(1/|r|)/dr_a.. (p indices),
    Q = sum_j m_j d_j^T, S_bcd = sum_j m_j,b d_j,c d_j,d. T^(p) is fully symmetric and traceless,
    so ``q`` and ``so`` must be the symmetric traceless parts (``compute_cell_dipoles``); ``so``
    as 10 components (``symmetric_traceless3``). With n = r/|r|, c_p = mu0/(4 pi |r|^p),
    mu = m·n, u = q n, s = n·u, P = so·n (matrix), w = P n, sigma = n·w:

        B = [far_pair_order2's B] + c5 (105 sigma n - 45 w) / 2                               [T]
        G = [far_pair_order2's G] + c6 (-945 sigma n n^T + 105 sigma I + 315 (w n^T + n w^T) - 90 P) / 2
        H_abc = (T4 M - T5 : Q)_abc, the second derivatives of the M and Q parts           [T/m²]
            T4 M = c5 [105 mu nnn - 15 sym3(m n n) - 15 mu sym3(d n) + 3 sym3(m d)]
            T5 : Q = c6 [-945 s nnn + 210 sym3(u n n) + 105 s sym3(d n) - 30 sym3(q n) - 30 sym3(u d)]
        K_abcd = (T5 M)_abcd, the third derivatives of the dipole part                        [T/m³]
            = c6 [-945 mu nnnn + 105 sym4(m n n n) + 105 mu sym6(d n n) - 15 mu sym3(d d) - 15 sym12(m n d)]

    (symN: the N distinct index placements; d = the Kronecker delta.) H in the order of
    ``far_pair_order2`` (vec10d), K as 15 components in sorted order 0000 0001 ... 2222 (vec15d).
    G and H are what order 2 computes plus the next source moment each (S in G, Q in H); B
    keeps every term to second order in d_j. One normalisation serves all terms; float32 pair
    maths, float64 components out. Zero for |r| < DIPOLE_R_MIN.
    """
    d = wp.length(r)
    if d < DIPOLE_R_MIN:
        return wp.vec3(0.0), wp.mat33(0.0), vec10d(), vec15d()
    inv_d = 1.0 / d
    n = r * inv_d
    c3 = MU0_OVER_4PI * inv_d * inv_d * inv_d
    c4 = c3 * inv_d
    c5 = c4 * inv_d
    c6 = c5 * inv_d
    mu = wp.dot(m, n)
    qn = q * n
    s = wp.dot(n, qn)
    pm = sym3_dot(so, n)
    w = pm * n
    sigma = wp.dot(n, w)
    b = c3 * (3.0 * mu * n - m) - (3.0 * c4) * (2.0 * qn - (5.0 * s) * n) + c5 * ((52.5 * sigma) * n - 22.5 * w)
    u = (3.0 * c4) * m + (30.0 * c5) * qn + (157.5 * c6) * w
    g = wp.outer(n, u) + wp.outer(u, n) + (-15.0 * c4 * mu - 105.0 * c5 * s - 472.5 * c6 * sigma) * wp.outer(n, n)
    g += wp.diag(wp.vec3(3.0 * c4 * mu + 15.0 * c5 * s + 52.5 * c6 * sigma)) - (6.0 * c5) * q - (45.0 * c6) * pm
    h = vec10d(
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 0, 0, 0),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 0, 0, 1),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 0, 0, 2),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 0, 1, 1),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 0, 1, 2),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 0, 2, 2),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 1, 1, 1),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 1, 1, 2),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 1, 2, 2),
        _far_hess_component(n, m, mu, q, qn, s, c5, c6, 2, 2, 2),
    )
    k = vec15d(
        _far_d3_component(n, m, mu, c6, 0, 0, 0, 0),
        _far_d3_component(n, m, mu, c6, 0, 0, 0, 1),
        _far_d3_component(n, m, mu, c6, 0, 0, 0, 2),
        _far_d3_component(n, m, mu, c6, 0, 0, 1, 1),
        _far_d3_component(n, m, mu, c6, 0, 0, 1, 2),
        _far_d3_component(n, m, mu, c6, 0, 0, 2, 2),
        _far_d3_component(n, m, mu, c6, 0, 1, 1, 1),
        _far_d3_component(n, m, mu, c6, 0, 1, 1, 2),
        _far_d3_component(n, m, mu, c6, 0, 1, 2, 2),
        _far_d3_component(n, m, mu, c6, 0, 2, 2, 2),
        _far_d3_component(n, m, mu, c6, 1, 1, 1, 1),
        _far_d3_component(n, m, mu, c6, 1, 1, 1, 2),
        _far_d3_component(n, m, mu, c6, 1, 1, 2, 2),
        _far_d3_component(n, m, mu, c6, 1, 2, 2, 2),
        _far_d3_component(n, m, mu, c6, 2, 2, 2, 2),
    )
    return b, g, h, k


@wp.func(inline=True)
def _add_far_source_order1(sources: CellSources, s: int, r: wp.vec3, want_grad: int, b: wp.vec3d, g: wp.mat33d, h: vec10d, k: vec15d):
    """Order 1: source cell ``s``'s dipole M_s seen from ``r`` [m], added to the float64 sums of
    B (and, with ``want_grad``, G); H and K pass through."""
    m_s = sources.moment[s]
    b += wp.vec3d(dipole_field(m_s, r))
    if want_grad != 0:
        g += wp.mat33d(dipole_field_gradient(m_s, r))
    return b, g, h, k


@wp.func(inline=True)
def _add_far_source_order2(sources: CellSources, s: int, r: wp.vec3, want_grad: int, b: wp.vec3d, g: wp.mat33d, h: vec10d, k: vec15d):
    """Order 2: ``far_pair_order2`` of source cell ``s`` (M_s, Q_s) added to B, G and H (always
    all three: the second-order Taylor step needs G and H); K passes through."""
    b_s, g_s, h_s = far_pair_order2(sources.moment[s], sources.quad[s], r)
    b += wp.vec3d(b_s)
    g += wp.mat33d(g_s)
    h += h_s
    return b, g, h, k


@wp.func(inline=True)
def _add_far_source_order3(sources: CellSources, s: int, r: wp.vec3, want_grad: int, b: wp.vec3d, g: wp.mat33d, h: vec10d, k: vec15d):
    """Order 3: ``far_pair_order3`` of source cell ``s`` (M_s, Q_s, S_s) added to B, G, H and K."""
    b_s, g_s, h_s, k_s = far_pair_order3(sources.moment[s], sources.quad[s], sources.oct[s], r)
    b += wp.vec3d(b_s)
    g += wp.mat33d(g_s)
    h += h_s
    k += k_s
    return b, g, h, k


def _far_cells_direct_kernel(order: int, add_source, key: str):
    """The direct far-field kernel of one ``far_order``: the cell loop written once, with the
    order's source terms (``add_source``, one of ``_add_far_source_order*``) and outputs fixed
    at compile time; registered in this module under ``key``."""

    @wp.kernel(name=key)
    def eval_far_cells_direct(
        cell_coord: wp.array[wp.vec3i],
        sources: CellSources,
        run_count: wp.array[wp.int32],
        want_grad: int,
        far_due: wp.array[wp.int32],
        block: int,
        # in: the points (fields.pos); out: the far field there
        fields: CellFields,
    ):
        """O(M^2) far field at each occupied cell's point from the cells outside its block.

        At cell t, with R = x_t - x_s over the occupied cells s outside t's block, and the
        source moments of the order (``sources``: M_s; Q_s from order 2; S_s at order 3):

            order 1: B_t = sum_s T2 M_s,  G_t = sum_s T3 M_s (only with ``want_grad``)
            order 2: B_t = sum_s T2 M_s - T3 : Q_s,  G_t = sum_s T3 M_s - T4 : Q_s,
                     H_t = sum_s T4 M_s                                   (far_pair_order2)
            order 3: B_t += 1/2 T4 : S_s,  G_t += 1/2 T5 : S_s,  H_t -= T5 : Q_s,
                     K_t = sum_s T5 M_s                                   (far_pair_order3)

        (T_p = mu0/(4 pi) d^p(1/R); into ``fields``: B, G, from order 2 H, at order 3 K; from
        order 2 ``want_grad`` is not read: the Taylor step to the particles needs G and H).
        ``fields.pos`` is both where a cell's virtual dipole sits and where its far field is
        evaluated: in a layer thinner than h the particles sit far from the geometric cell
        centres, and using the same point on both sides cancels that common offset. One thread
        per target cell, float64 sums in source order (deterministic). Does nothing when
        ``far_due[0] == 0`` (``far_every`` > 1: the cached far field of an earlier call is
        reused).
        """
        t = wp.tid()
        count = run_count[0]
        if t >= count or far_due[0] == 0:
            return
        c_t = cell_coord[t]
        x_t = fields.pos[t]
        b = wp.vec3d(0.0)
        g = wp.mat33d(0.0)
        h = vec10d()
        k = vec15d()
        for s in range(count):
            if dipole_cells_adjacent(c_t, cell_coord[s], block):
                continue
            b, g, h, k = add_source(sources, s, x_t - fields.pos[s], want_grad, b, g, h, k)
        fields.field[t] = wp.vec3(b)
        fields.grad[t] = wp.mat33(g)
        if wp.static(order >= FAR_ORDER_QUADRUPOLE):
            # hess[t, c][a, d] = H_acd from the distinct components (fully symmetric)
            fields.hess[t, 0] = wp.mat33(wp.mat33d(h[0], h[1], h[2], h[1], h[3], h[4], h[2], h[4], h[5]))
            fields.hess[t, 1] = wp.mat33(wp.mat33d(h[1], h[3], h[4], h[3], h[6], h[7], h[4], h[7], h[8]))
            fields.hess[t, 2] = wp.mat33(wp.mat33d(h[2], h[4], h[5], h[4], h[7], h[8], h[5], h[8], h[9]))
        if wp.static(order == FAR_ORDER_OCTUPOLE):
            fields.d3[t] = vec15f(k)

    return eval_far_cells_direct


eval_far_cells_direct = _far_cells_direct_kernel(FAR_ORDER_DIPOLE, _add_far_source_order1, "eval_far_cells_direct")
eval_far_cells_direct_order2 = _far_cells_direct_kernel(FAR_ORDER_QUADRUPOLE, _add_far_source_order2, "eval_far_cells_direct_order2")
eval_far_cells_direct_order3 = _far_cells_direct_kernel(FAR_ORDER_OCTUPOLE, _add_far_source_order3, "eval_far_cells_direct_order3")
FAR_CELLS_DIRECT = {FAR_ORDER_DIPOLE: eval_far_cells_direct, FAR_ORDER_QUADRUPOLE: eval_far_cells_direct_order2, FAR_ORDER_OCTUPOLE: eval_far_cells_direct_order3}
"""The direct far-field kernel of each ``far_order`` (one argument list for all three)."""


# ---------------------------------------------------------------------------------------------
# Reuse of the far field (far_every) and the Taylor step to the particles
# ---------------------------------------------------------------------------------------------


@wp.kernel
def advance_far_clock(
    far_every: int,
    # in/out:
    far_clock: wp.array[wp.int32],
    # out:
    far_due_out: wp.array[wp.int32],
):
    """One thread: the far field is due on every ``far_every``-th call (the first one included).

    due = (clock mod far_every == 0), then clock += 1; on the device, so a captured CUDA graph
    replays the pattern instead of freezing one decision.
    """
    k = far_clock[0]
    if k % far_every == 0:
        far_due_out[0] = 1
    else:
        far_due_out[0] = 0
    far_clock[0] = (k + 1) % far_every


@wp.kernel
def store_far_cache(
    far_due: wp.array[wp.int32],
    far_order: int,
    cell_origin: wp.vec3i,
    cell_dims: wp.vec3i,
    run_key: wp.array[wp.int32],
    run_count: wp.array[wp.int32],
    cells: CellFields,
    particle_cell_index: wp.array[wp.int32],
    # out:
    cache_lattice_out: wp.array[wp.vec3i],
    cache_key_out: wp.array[wp.int32],
    cache_count_out: wp.array[wp.int32],
    cache_out: CellFields,
    cache_particle_cell_out: wp.array[wp.int32],
):
    """When the far field was recomputed (``far_due[0] != 0``), keep it for the calls that reuse it.

    Thread k copies run k (sorted dense key, expansion point, far field, its derivatives) and
    particle k's cell index; thread 0 the run count and the lattice (origin, dims) the keys refer
    to (without a fixed domain the lattice follows the bounding box and may differ later).
    Launched with dim = particle capacity >= run count. The sorted keys let a later call find a
    particle's current cell by bisection.
    """
    k = wp.tid()
    if far_due[0] == 0:
        return
    if k == 0:
        cache_count_out[0] = run_count[0]
        cache_lattice_out[0] = cell_origin
        cache_lattice_out[1] = cell_dims
    cache_particle_cell_out[k] = particle_cell_index[k]
    if k >= run_count[0]:
        return
    cache_key_out[k] = run_key[k]
    cache_out.pos[k] = cells.pos[k]
    cache_out.field[k] = cells.field[k]
    cache_out.grad[k] = cells.grad[k]
    if far_order >= FAR_ORDER_QUADRUPOLE:
        for c in range(3):
            cache_out.hess[k, c] = cells.hess[k, c]
    if far_order == FAR_ORDER_OCTUPOLE:
        cache_out.d3[k] = cells.d3[k]


@wp.kernel
def add_far_field(
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_cell_index: wp.array[wp.int32],
    near_field: wp.array[wp.vec3],
    near_field_grad: wp.array[wp.mat33],
    # Cells (the current ones, or with ``use_cache`` those of the last recomputation):
    cells: CellFields,
    far_assign: int,
    far_order: int,
    # Cache look-up (``far_every`` > 1):
    use_cache: int,
    cell_coord: wp.array[wp.vec3i],
    cache_lattice: wp.array[wp.vec3i],
    cache_key: wp.array[wp.int32],
    cache_count: wp.array[wp.int32],
    cache_particle_cell: wp.array[wp.int32],
    # out:
    field_out: wp.array[wp.vec3],
    field_grad_out: wp.array[wp.mat33],
    far_field_out: wp.array[wp.vec3],
    far_field_grad_out: wp.array[wp.mat33],
):
    """Total field = near + far, with the far field taken from the particle's own cell.

    A particle outside the far-field lattice (cell index -1) keeps its near field only.

    Taylor assignment, B_far(x_i) = B_c + G_c (x_i - x_c) about the cell's point x_c, is first
    order inside the cell; it
    stays consistent with the near/far split because every particle of a cell excludes the same
    27-cell block (interpolating between cells would mix different exclusion sets). At
    ``far_order = 2`` it is second order: B_far = B_c + G_c d + 1/2 sum_c d_c H_c[c] d and
    G_far = G_c + sum_c d_c H_c[c], d = x_i - x_c. At ``far_order = 3`` it is third order, with the
    third derivatives K_c (``cells.d3``): B_far += 1/6 (K_c d d) d, G_far += 1/2 K_c d d.

    With ``use_cache`` ``cells`` is the cache of the last recomputation (``far_every``):
    the particle's current cell (``cell_coord[t]``, as a dense key of the cached lattice) is
    looked up among the cached keys,
    so a particle that crossed into a neighbouring cell takes that cell's far field, which
    excludes the same block as its fresh near field; the Taylor step starts from the cached
    expansion point. A cell that was empty then falls back to the particle's cell of that time.
    ``far_field_out`` / ``far_field_grad_out`` receive the far part alone.
    """
    i = wp.tid()
    t = particle_cell_index[i]
    if t >= 0 and use_cache != 0:
        u = int(-1)
        c = cell_coord[t] - cache_lattice[0]
        nd = cache_lattice[1]
        if c[0] >= 0 and c[1] >= 0 and c[2] >= 0 and c[0] < nd[0] and c[1] < nd[1] and c[2] < nd[2]:
            u = find_sorted(cache_key, cache_count[0], c[0] + nd[0] * (c[1] + nd[1] * c[2]))
        if u < 0:
            u = cache_particle_cell[i]
        t = u
    if t < 0:
        # outside the far-field lattice: near field only
        field_out[i] = near_field[i]
        field_grad_out[i] = near_field_grad[i]
        far_field_out[i] = wp.vec3(0.0)
        far_field_grad_out[i] = wp.mat33(0.0)
        return
    b_far = cells.field[t]
    g_far = cells.grad[t]
    if far_assign == FAR_ASSIGN_TAYLOR:
        d = particle_pos[i] - cells.pos[t]
        if far_order >= FAR_ORDER_QUADRUPOLE:
            dg = d[0] * cells.hess[t, 0] + d[1] * cells.hess[t, 1] + d[2] * cells.hess[t, 2]
            if far_order == FAR_ORDER_OCTUPOLE:
                kdd = sym4_contract2(cells.d3[t], d)
                b_far = b_far + g_far * d + 0.5 * (dg * d) + (kdd * d) * (1.0 / 6.0)
                g_far = g_far + dg + 0.5 * kdd
            else:
                b_far = b_far + g_far * d + 0.5 * (dg * d)
                g_far = g_far + dg
        else:
            b_far = b_far + g_far * d
    field_out[i] = near_field[i] + b_far
    field_grad_out[i] = near_field_grad[i] + g_far
    far_field_out[i] = b_far
    far_field_grad_out[i] = g_far
