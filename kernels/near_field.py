"""The magnetic near field: one neighbour loop over Omega_i, with pluggable pair evaluators.

The near set Omega_i of particle i (``kernels.dipole``'s module docstring: the particles of the
(2 block + 1)^3 cells around i's cell, or, for runs without far field, those with
|r_ij| < cutoff) is gathered by one loop, :func:`near_field_kernel`: a ``wp.HashGrid`` query
around x_i, the membership test :func:`in_near_set` (j != i, then the cell block by
``dipole_cells_adjacent`` or the sphere cutoff), and per member one call of a *pair evaluator*
(the pattern of HOOMD-blue's pair potentials: one pair loop, many evaluators). An evaluator
(:class:`NearFieldEvaluator`) is a ``wp.struct`` ``p`` of its arrays and flags, the types of
the loop's two sums ``a``, ``b`` (field and gradient, force and torque), and these ``wp.func``
functions:

* ``pair(p, i, j, r) -> (terms, da, db)``: member j's terms, ``r = x_i - x_j``; the loop adds
  ``da`` to ``a`` where ``terms`` has SUM_A, ``db`` to ``b`` where it has SUM_B (SUM_NONE: j
  adds nothing, SUM_BOTH: both);
* ``end(p, a, b, i, count)``: the outputs, ``count`` = |Omega_i| (every member, whatever
  ``pair`` returns for it);
* optional ``begin(p, i) -> (a, b)``: the sums before the loop (default: zeros);
* optional ``gather(p, i) -> bool``: whether i visits its near set at all (default: always).

Each sum takes each term with one addition, in the order of the hash-grid query, as the three
kernels that this loop replaced did: on the CPU the results are theirs bit for bit. The sums
stay in the loop and the evaluator returns terms (as HOOMD's evaluators return a force): sums
passed through ``pair`` and back, or a struct of them carried by the loop, made the CPU build
of the charge kernels 13-16 % slower than the kernels they replaced; this way they are 4-10 %
faster and the charge wrench 3.5 % slower (it reads i's moment and offset in every pair;
development CPU, 2 cores, 6,000 particles, best of repeated launches, 2026-12-22: a one-off
comparison with the replaced kernels loaded from 12636c7, whose script is not kept). On CUDA the compiler then cannot fuse a sum's addition
with the last product of the charge field's pair term (a multiply and an add where the old
kernel had a fused multiply-add), so there the charge near field may differ from before in the
last bits.

The factory builds one kernel per evaluator, named ``near_field_<evaluator name>``; the
evaluator and whether the sphere rule exists are fixed at compile time, the rest (near rule of
the point dipoles, softening, ``want_grad``, far field) stays a runtime flag, uniform across a
launch; the point dipoles and the charge pairs compile in Warp modules of their own (a run
compiles the model it uses). The evaluators' pair maths lives with the models:
``kernels.dipole`` (point dipole), ``kernels.dipole_charges`` (charge pairs). Evaluators of this
module:

* ``DIPOLE_FIELD`` (``near_field_dipole``): field and gradient of point dipoles at each centre,
  per pair float32, summed in float64 (vec3d, mat33d); block or sphere rule; optional softening
  (:func:`dipole_softened_field_gradient`).
* ``CHARGE_FIELD`` (``near_field_charge``, ``magnetics.close_range = "charges"``): the field and
  gradient of the neighbours' charge pairs at each centre (magnetization sweeps), float32 sums;
  members with zero moment are counted and skipped.
* ``CHARGE_WRENCH`` (``near_field_charge_wrench``): the force and torque on i, the four
  charge-charge Coulomb terms of each pair (charges smeared over ``smear[i] + smear[j]``), plus
  the external and far field on the moment at the centre (F = G^T m, tau = m x B), float32.

Charge-pair model (``kernels.dipole_charges``): each particle's moment m is carried by a pair
of magnetic charges +-Q at x +- d along m (|d| from the ellipsoid's shape so that the pair's far
field matches the uniformly magnetized ellipsoid's to octupole order, Q = |m| / (2 |d|)). For
touching needles the charge force stays finite and within tens of percent of the true force
between uniformly magnetized ellipsoids where the point dipole is 10-165 times off
(docs/design/close_range.md). Precision: float32 in the pair's relative coordinates, except the
pair force of pairs farther apart than CHARGE_F32_REACH = 25 times the shorter charge half-length
(and the rare charge pairs straddling a smearing ball), which ``charge_pair_interaction`` sums in
float64 (``kernels/dipole_charges.py``'s module docstring: the measured errors and why). The
field and gradient sums over the neighbours are float32 (each pair term is accurate to a few
ulps, so the sum of ~50 terms keeps ~1e-5 of the terms' magnitudes).
"""

from typing import NamedTuple

import warp as wp

from .dipole import (
    DIPOLE_R_MIN,
    NEAR_RULE_BLOCK,
    dipole_cell_coord,
    dipole_cells_adjacent,
    dipole_field,
    dipole_field_gradient,
)
from .dipole_charges import charge_pair_field, charge_pair_field_gradient, charge_pair_interaction

wp.set_module_options({"enable_backward": False})

SUM_NONE = wp.constant(0)  # what a pair evaluator's ``terms`` says: the member adds nothing,
SUM_A = wp.constant(1)  # its first term to the first sum,
SUM_B = wp.constant(2)  # its second term to the second sum,
SUM_BOTH = wp.constant(3)  # both


# ---------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------


@wp.func
def in_near_set(near_rule: int, c_i: wp.vec3i, x_j: wp.vec3, r: wp.vec3, inv_h: float, block: int, cutoff: float):
    """Whether a particle j != i at ``x_j`` (``r = x_i - x_j`` [m]) is in Omega_i, i in cell ``c_i``:
    the cells differ by at most ``block`` on every axis (NEAR_RULE_BLOCK), or |r| < ``cutoff``."""
    if near_rule == NEAR_RULE_BLOCK:
        return dipole_cells_adjacent(c_i, dipole_cell_coord(x_j, inv_h), block)
    if wp.length(r) >= cutoff:
        return False
    return True


class NearFieldEvaluator(NamedTuple):
    """What a pair of Omega_i contributes (module docstring): the kernel is ``near_field_<name>``."""

    name: str
    params: type  # wp.struct: the evaluator's arrays (inputs and outputs) and flags
    sums: tuple  # the types of the two accumulators (a, b)
    pair: object  # wp.func (p, i, j, r) -> (terms, da, db)
    end: object  # wp.func (p, a, b, i, count)
    begin: object = None  # wp.func (p, i) -> (a, b); None: zeros
    gather: object = None  # wp.func (p, i) -> bool; None: every particle gathers


def near_field_kernel(evaluator: NearFieldEvaluator, sphere_rule: bool = False, module: str | None = None):
    """The near-set loop with ``evaluator`` plugged in, as a kernel ``near_field_<evaluator.name>``.

    Kernel arguments: ``grid`` (hash grid of the positions, cell size h), ``query_radius`` [m]
    (reaches every cell of the block), ``inv_h`` (1.0f / h), ``block``, ``near_rule``
    (NEAR_RULE_BLOCK or NEAR_RULE_SPHERE) and ``cutoff`` [m], ``particle_pos``, and ``p`` (an
    instance of ``evaluator.params``). ``sphere_rule=False`` compiles the block rule alone (then
    ``near_rule`` and ``cutoff`` are not read); ``True`` reads ``near_rule`` at run time.
    ``module``: the Warp module to compile it in (default: this file's).
    """
    Params, (SumA, SumB) = evaluator.params, evaluator.sums
    begin, gather, pair, end = evaluator.begin, evaluator.gather, evaluator.pair, evaluator.end

    @wp.kernel(name=f"near_field_{evaluator.name}", enable_backward=False, module=module)
    def near_field(
        # Neighbors:
        grid: wp.uint64,
        query_radius: float,
        inv_h: float,
        block: int,
        near_rule: int,
        cutoff: float,
        # State in:
        particle_pos: wp.array[wp.vec3],
        # The evaluator's arrays and flags:
        p: Params,
    ):
        i = wp.tid()
        if wp.static(begin is None):
            a = SumA(0.0)
            b = SumB(0.0)
        else:
            a, b = begin(p, i)
        count = int(0)
        rule = near_rule
        if wp.static(not sphere_rule):
            rule = NEAR_RULE_BLOCK
        visit = True
        if wp.static(gather is not None):
            visit = gather(p, i)
        if visit:
            x_i = particle_pos[i]
            c_i = dipole_cell_coord(x_i, inv_h)
            query = wp.hash_grid_query(grid, x_i, query_radius)
            j = int(0)
            while wp.hash_grid_query_next(query, j):
                if j == i:
                    continue
                x_j = particle_pos[j]
                r = x_i - x_j
                if not in_near_set(rule, c_i, x_j, r, inv_h, block, cutoff):
                    continue
                count += 1
                terms, da, db = pair(p, i, j, r)
                if (terms & SUM_A) != 0:
                    a += da
                if (terms & SUM_B) != 0:
                    b += db
        end(p, a, b, i, count)

    return near_field


# ---------------------------------------------------------------------------------------------
# Point dipoles: field and gradient (float64 sums)
# ---------------------------------------------------------------------------------------------


@wp.func
def dipole_softened_field_gradient(m: wp.vec3, r: wp.vec3, r_min: float):
    """Field [T] and gradient [T/m] of dipole ``m`` at offset ``r``, softened below ``r_min`` [m].

    The softened field is B_s(r) = B(f(r)) with f(r) = r_min r/|r| for |r| < r_min (the field
    at distance r_min along the same direction) and f(r) = r beyond. Its gradient is the chain
    rule G_s = G(f) df/dr = (r_min/|r|) G(f) (I - n n^T), n = r/|r|, so the pair force
    G_s^T m_i is the exact gradient of the softened pair energy -m_i·B_s(r_ij): no work is
    created in a cycle through the softened core (a plain G(f) would push radially with a
    force that no energy accounts for). G_s is not symmetric (B_s is not a vacuum field).
    """
    rl = wp.length(r)
    if rl < r_min and rl > DIPOLE_R_MIN:
        s = r_min / rl
        n = r / rl
        r_s = r * s
        g = dipole_field_gradient(m, r_s)
        return dipole_field(m, r_s), s * (g - wp.outer(g * n, n))
    return dipole_field(m, r), dipole_field_gradient(m, r)


@wp.struct
class DipoleFieldParams:
    """Arrays and flags of ``near_field_dipole``.

    With ``softening`` on, a pair closer than r_min = R_i + R_j (``radius``, the particles'
    equivalent-sphere radii) sees the field at distance r_min along the same direction
    (:func:`dipole_softened_field_gradient`): the point-dipole 1/r^4 force between touching or
    overlapping filings is an artefact of the point model and would otherwise diverge as
    centres approach. ``want_grad = 0`` (magnetisation sweeps) skips the gradient.
    """

    moment: wp.array[wp.vec3]  # [A·m²]
    radius: wp.array[float]  # [m], read only with softening
    softening: int
    want_grad: int
    field_out: wp.array[wp.vec3]  # [T]
    field_grad_out: wp.array[wp.mat33]  # [T/m]
    neighbor_count_out: wp.array[wp.int32]  # |Omega_i|


@wp.func
def _dipole_pair(p: DipoleFieldParams, i: int, j: int, r: wp.vec3):
    m_j = p.moment[j]
    bf = wp.vec3(0.0)
    gf = wp.mat33(0.0)
    if p.softening != 0:
        bf, gf = dipole_softened_field_gradient(m_j, r, p.radius[i] + p.radius[j])
    else:
        bf = dipole_field(m_j, r)
        if p.want_grad != 0:
            gf = dipole_field_gradient(m_j, r)
    if p.want_grad != 0:
        return SUM_BOTH, wp.vec3d(bf), wp.mat33d(gf)
    return SUM_A, wp.vec3d(bf), wp.mat33d(0.0)


@wp.func
def _dipole_end(p: DipoleFieldParams, b: wp.vec3d, g: wp.mat33d, i: int, count: int):
    p.field_out[i] = wp.vec3(b)
    p.field_grad_out[i] = wp.mat33(g)
    p.neighbor_count_out[i] = count


DIPOLE_FIELD = NearFieldEvaluator("dipole", DipoleFieldParams, (wp.vec3d, wp.mat33d), _dipole_pair, _dipole_end)

# one Warp module per near-field model, so that a run compiles only the model it uses
near_field_dipole = near_field_kernel(DIPOLE_FIELD, sphere_rule=True, module=f"{__name__}.dipole")
"""Field and (``want_grad``) gradient at each particle from the point dipoles of Omega_i."""


# ---------------------------------------------------------------------------------------------
# Charge pairs: field and gradient (float32 sums)
# ---------------------------------------------------------------------------------------------


@wp.struct
class ChargeFieldParams:
    """Arrays and flags of ``near_field_charge``."""

    moment: wp.array[wp.vec3]  # [A·m²]
    offset: wp.array[wp.vec3]  # charge half-separations d [m] (``compute_charge_offsets``)
    smear: wp.array[float]  # smearing radii rho [m]
    want_grad: int
    field_out: wp.array[wp.vec3]  # [T]
    field_grad_out: wp.array[wp.mat33]  # [T/m]
    neighbor_count_out: wp.array[wp.int32]  # |Omega_i|, zero moments included


@wp.func
def _charge_pair(p: ChargeFieldParams, i: int, j: int, r: wp.vec3):
    m_j = p.moment[j]
    if wp.length(m_j) == 0.0:
        return SUM_NONE, wp.vec3(0.0), wp.mat33(0.0)
    d_j = p.offset[j]  # loaded once for both terms: two loads through ``p`` were not merged (sm_90 PTX)
    rs = p.smear[i] + p.smear[j]
    bf = charge_pair_field(m_j, d_j, r, rs)
    if p.want_grad != 0:
        return SUM_BOTH, bf, charge_pair_field_gradient(m_j, d_j, r, rs)
    return SUM_A, bf, wp.mat33(0.0)


@wp.func
def _charge_end(p: ChargeFieldParams, b: wp.vec3, g: wp.mat33, i: int, count: int):
    p.field_out[i] = b
    p.field_grad_out[i] = g
    p.neighbor_count_out[i] = count


CHARGE_FIELD = NearFieldEvaluator("charge", ChargeFieldParams, (wp.vec3, wp.mat33), _charge_pair, _charge_end)

near_field_charge = near_field_kernel(CHARGE_FIELD, module=f"{__name__}.charges")
"""Field (and gradient) at each centre from the charge pairs of its near set Omega_i (block rule)."""


# ---------------------------------------------------------------------------------------------
# Charge pairs: force and torque (+ external and far field)
# ---------------------------------------------------------------------------------------------


@wp.struct
class ChargeWrenchParams:
    """Arrays and flags of ``near_field_charge_wrench``.

    f_i += sum_near F_charges + (G_ext + G_far)^T m_i; tau_i likewise with m_i x (B_ext + B_far).
    ``field_all``/``grad_all`` are the particle fields with the far field added and
    ``field_near``/``grad_near`` their near part, so the far part is their difference (read
    only with ``use_far``). A particle with zero moment takes no pair terms.
    """

    moment: wp.array[wp.vec3]  # [A·m²]
    offset: wp.array[wp.vec3]  # [m]
    smear: wp.array[float]  # [m]
    field_ext: wp.array[wp.vec3]
    grad_ext: wp.array[wp.mat33]
    field_all: wp.array[wp.vec3]
    grad_all: wp.array[wp.mat33]
    field_near: wp.array[wp.vec3]
    grad_near: wp.array[wp.mat33]
    use_far: int
    particle_f: wp.array[wp.vec3]  # [N], added to
    particle_tau: wp.array[wp.vec3]  # [N·m], added to


@wp.func
def _wrench_begin(p: ChargeWrenchParams, i: int):
    m_i = p.moment[i]
    b = p.field_ext[i]
    g = p.grad_ext[i]
    if p.use_far != 0:
        b = b + (p.field_all[i] - p.field_near[i])
        g = g + (p.grad_all[i] - p.grad_near[i])
    return wp.transpose(g) * m_i, wp.cross(m_i, b)


@wp.func
def _wrench_gather(p: ChargeWrenchParams, i: int):
    return wp.length(p.moment[i]) > 0.0


@wp.func
def _wrench_pair(p: ChargeWrenchParams, i: int, j: int, r: wp.vec3):
    m_j = p.moment[j]
    if wp.length(m_j) == 0.0:
        return SUM_NONE, wp.vec3(0.0), wp.vec3(0.0)
    fp, tp = charge_pair_interaction(r, p.moment[i], p.offset[i], m_j, p.offset[j], p.smear[i] + p.smear[j])
    return SUM_BOTH, fp, tp


@wp.func
def _wrench_end(p: ChargeWrenchParams, f: wp.vec3, t: wp.vec3, i: int, count: int):
    p.particle_f[i] = p.particle_f[i] + f
    p.particle_tau[i] = p.particle_tau[i] + t


CHARGE_WRENCH = NearFieldEvaluator(
    "charge_wrench", ChargeWrenchParams, (wp.vec3, wp.vec3), _wrench_pair, _wrench_end, begin=_wrench_begin, gather=_wrench_gather
)

near_field_charge_wrench = near_field_kernel(CHARGE_WRENCH, module=f"{__name__}.charges")
"""Charge-pair force and torque on each particle from Omega_i, plus the external and far field."""
