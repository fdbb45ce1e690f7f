"""Particle-particle contact forces: hash-grid broad phase, exact narrow phase per pair, gather.

The step finds each particle's candidates in the hash grid (``find_contact_candidates``: bounding
spheres and the capsule prefilter), compacts the pairs each particle owns (partners of higher
index) into one flat list (``compact_contact_pairs``), evaluates every pair once
(``pair_list_kernel``: the narrow phase and the contact law) and lets each particle sum its
touching pairs in its candidate order (``gather_contact_pair_list``: no atomics, so a run
repeats bit for bit). Threads of the per-particle passes run in the grid's cell order
(``hash_grid_point_id``), so that on a GPU neighbouring threads read neighbouring particles.
The one-kernel variant in which both particles of a pair evaluate it
(``warpmag.kernels.reference.eval_contact_ellipsoid``) is the pipeline's reference: the same
forces bit for bit (tests/test_contacts.py).

**Canonical pair order.** A pair is evaluated as (A, B) = (min(i, j), max(i, j)), and both
particles apply its one result with opposite signs:
F_ij = -F_ji exactly, and tau_i + tau_j + (x_i - x_j) x F_ij = 0 to float32 rounding of the
cross products. Evaluating (i, j) in each thread's own order instead leaves the narrow phase's
iteration tolerance in the balance (measured in benchmarks/bench_contacts.py).

The pair is evaluated by ``warpmag.kernels.ellipsoid.ellipsoid_contact`` (bounding spheres, then
its capsule prefilter, separation test (a float32 filter, float64 Sturm chain for the pairs it cannot decide) and the chosen overlap measure), whose normal
``n`` points from A to B; A is pushed along -n. The contact point is the midpoint of the two
contact points (for "depth" the lever arms then give exactly the torques of the potential
U(depth): the midpoint differs from each support point only along n). The law is
``warpmag.kernels.contact_law`` with R* = R_A R_B / (R_A + R_B) from the Gaussian curvature radii
at the two contact points, and the effective mass of the contact point along n (translation and
rotation of both bodies).

**R* per contact.** R* is taken at a contact's first touching step and kept while it touches: the
normal force is then -dU/d(depth) grad(depth) of the fixed potential U = k(R*) depth^(5/2), which
is conservative (an elastic bounce returns its kinetic energy), whereas R* following the moving
contact points adds the ignored term dU/dR* grad(R*). Each particle keeps a list of up to
``slots`` = ``history_partner.shape[1]`` touching partners and their R* from the previous step
(``history_*``, read) and writes this step's list (``history_*_out``, partner -1 = free slot).
Both particles of a pair compute R* from the same canonical (A, B) inputs at first touch, so
both lists hold the same value. A particle with more than ``slots`` contacts recomputes R* for
the ones beyond its list each step (still deterministic; the pair's two R* may then differ).
"""

import warp as wp

from .contact_law import (
    ContactMaterial,
    contact_friction_force,
    contact_normal_force,
    contact_rolling_torque,
    contact_stiffness_ratio,
    inv_inertia_along,
    raise_scale_demand,
)
from .ellipsoid import CONTACT_METHOD_DEPTH, capsule_gap, ellipsoid_contact
from .math import ellipsoid_gaussian_radius, safe_normalize

wp.set_module_options({"enable_backward": False})


@wp.func(inline=True)
def pair_contact_wrench(
    xa: wp.vec3,
    qa: wp.quat,
    ha: wp.vec3,
    va: wp.vec3,
    wa: wp.vec3,
    ma: float,
    ia: wp.vec3,
    xb: wp.vec3,
    qb: wp.quat,
    hb: wp.vec3,
    vb: wp.vec3,
    wb: wp.vec3,
    mb: float,
    ib: wp.vec3,
    mat: ContactMaterial,
    method: int,
    lam0: float,
    pw_iter_max: int,
    newton_iter_max: int,
    descent_iter_max: int,
    r_fixed: float,
    multistart: bool,
    n_warm: wp.vec3,
):
    """Contact of ellipsoids A and B (A pushed along -n, n from A to B).

    ``r_fixed > 0`` is the contact's R* [m] stored at its first step (see the module docstring);
    ``r_fixed <= 0`` computes R* from the curvature at the contact points (a new contact).
    ``multistart`` and ``n_warm`` (the stored normal): see ``ellipsoid_contact``.

    Returns:
        (touching, f_a, tau_a, tau_b, lam, depth, r_eff, deep, n, ratio): the force on A [N] (B
        gets -f_a), the torques on A and on B about their centres [N m], the Perram-Wertheim
        lambda, the overlap [m], the R* used [m], whether the overlap is in the multi-start's
        range, the unit normal A -> B, the stiffness ratio S_n / k_max (``contact_stiffness_ratio``).
    """
    f_a = wp.vec3(0.0)
    tau_a = wp.vec3(0.0)
    tau_b = wp.vec3(0.0)
    separated, depth, n, pa, pb, dist, lam, iters, deep = ellipsoid_contact(
        xa, qa, ha, xb, qb, hb, method, lam0, pw_iter_max, descent_iter_max, newton_iter_max, False, multistart, n_warm
    )
    if separated or depth <= 0.0:
        return False, f_a, tau_a, tau_b, lam, 0.0, 0.0, deep, n, 0.0
    p = 0.5 * (pa + pb)
    arm_a = p - xa
    arm_b = p - xb
    v_rel = (va + wp.cross(wa, arm_a)) - (vb + wp.cross(wb, arm_b))
    v_app = wp.dot(v_rel, n)  # > 0: A moves toward B
    r_eff = r_fixed
    if r_eff <= 0.0:
        r_a = ellipsoid_gaussian_radius(ha, wp.quat_rotate_inv(qa, pa - xa))
        r_b = ellipsoid_gaussian_radius(hb, wp.quat_rotate_inv(qb, pb - xb))
        r_eff = r_a * r_b / (r_a + r_b)
    inv_m_n = 1.0 / ma + 1.0 / mb + inv_inertia_along(qa, ia, wp.cross(arm_a, n)) + inv_inertia_along(qb, ib, wp.cross(arm_b, n))
    fn = contact_normal_force(mat, depth, r_eff, inv_m_n, v_app)
    v_t = v_rel - v_app * n
    t_dir = safe_normalize(v_t, wp.vec3(1.0, 0.0, 0.0))
    inv_m_t = 1.0 / ma + 1.0 / mb + inv_inertia_along(qa, ia, wp.cross(arm_a, t_dir)) + inv_inertia_along(qb, ib, wp.cross(arm_b, t_dir))
    f_a = -fn * n + contact_friction_force(mat, fn, v_t, inv_m_t)
    w_rel = wa - wb
    w_dir = safe_normalize(w_rel - wp.dot(w_rel, n) * n, wp.vec3(1.0, 0.0, 0.0))
    inv_i_r = inv_inertia_along(qa, ia, w_dir) + inv_inertia_along(qb, ib, w_dir)
    roll = contact_rolling_torque(mat, fn, r_eff, w_rel, n, inv_i_r)
    tau_a = wp.cross(arm_a, f_a) + roll
    tau_b = wp.cross(arm_b, -f_a) - roll
    return True, f_a, tau_a, tau_b, lam, depth, r_eff, deep, n, contact_stiffness_ratio(mat, depth, r_eff, inv_m_n)


@wp.func
def bounding_spheres_overlap(xi: wp.vec3, hi: wp.vec3, xj: wp.vec3, hj: wp.vec3):
    """The spheres of radius a (the long semi-axis) around the two centres overlap (the first,
    cheapest candidate test of every broad-phase loop; symmetric in i and j)."""
    r = xj - xi
    reach = hi[0] + hj[0]
    return wp.dot(r, r) < reach * reach


@wp.func
def stored_contact(
    history_partner: wp.array2d[wp.int32], history_radius: wp.array2d[float], history_normal: wp.array2d[wp.vec3], i: int, j: int
):
    """R* [m] and unit normal (min id -> max id) that particle i stored for its contact with j at
    the previous step; (0, zero vector) if none."""
    for k in range(history_partner.shape[1]):
        partner = history_partner[i, k]
        if partner < 0:  # the list is packed: the rest is free
            break
        if partner == j:
            return history_radius[i, k], history_normal[i, k]
    return 0.0, wp.vec3(0.0)


@wp.kernel
def find_contact_candidates(
    # Model:
    grid: wp.uint64,
    query_radius: float,
    particle_axes: wp.array[wp.vec3],
    # State in:
    particle_pos: wp.array[wp.vec3],
    particle_quat: wp.array[wp.quat],
    # Out:
    neighbor: wp.array2d[wp.int32],
    neighbor_count: wp.array[wp.int32],
    owned_partner: wp.array2d[wp.int32],
    owned_count: wp.array[wp.int32],
    owned_count_grid: wp.array[wp.int32],
    overflow: wp.array[wp.int32],
):
    """Pass 1: the broad phase and the capsule prefilter, per particle i (thread in grid order).

    Every neighbour j whose bounding sphere and enclosing capsule both reach i's goes to i's
    ``neighbor`` list in hash-grid query order (the capsule test in canonical (min, max) order,
    so that i lists j exactly when j lists i); those with j > i also go to i's ``owned`` list,
    the pairs whose narrow phase i's slots will hold. ``owned_count_grid[tid]`` is the owned count
    in thread order, for the compaction. Candidates beyond a list's length are never written:
    they are counted in ``overflow[0]`` (neighbour list full) or ``overflow[1]`` (owned list
    full), and the contact stage grows its lists at the next host check (their contacts were
    missed until then; the simulation reports how many).
    """
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    nslots = neighbor.shape[1]
    oslots = owned_partner.shape[1]
    xi = particle_pos[i]
    hi = particle_axes[i]
    nn = int(0)
    no = int(0)
    query = wp.hash_grid_query(grid, xi, query_radius)
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if j == i:
            continue
        xj = particle_pos[j]
        hj = particle_axes[j]
        if not bounding_spheres_overlap(xi, hi, xj, hj):
            continue
        a = wp.min(i, j)
        b = wp.max(i, j)
        gap, sa, sb = capsule_gap(particle_pos[a], particle_quat[a], particle_axes[a], particle_pos[b], particle_quat[b], particle_axes[b])
        if gap > 0.0:
            continue
        if nn < nslots:
            neighbor[i, nn] = j
            nn += 1
        else:
            wp.atomic_add(overflow, 0, 1)
            continue
        if j > i:
            if no < oslots:
                owned_partner[i, no] = j
                no += 1
            else:
                wp.atomic_add(overflow, 1, 1)
    neighbor_count[i] = nn
    owned_count[i] = no
    owned_count_grid[tid] = no


@wp.kernel
def compact_contact_pairs(
    grid: wp.uint64,
    owned_count: wp.array[wp.int32],
    owned_offset_grid: wp.array[wp.int32],
    pair_slot: wp.array[wp.int32],
    pair_total: wp.array[wp.int32],
):
    """Pass 2 (after an exclusive scan of the owned counts in thread order): the flat list of
    owned slots ``i * slots + k``, in grid order, so that neighbouring threads of the narrow
    phase read neighbouring particles and every thread has a pair to evaluate."""
    tid = wp.tid()
    i = wp.hash_grid_point_id(grid, tid)
    slots = pair_slot.shape[0] // owned_count.shape[0]
    base = owned_offset_grid[tid]
    c = owned_count[i]
    for k in range(c):
        pair_slot[base + k] = i * slots + k
    if tid == owned_count.shape[0] - 1:
        pair_total[0] = base + c


_PAIR_LIST_KERNELS = {}


def pair_list_kernel(method: int, deep_pass: bool = False):
    """Pass 3 with the overlap measure ``method`` fixed at compile time (one kernel per measure).

    The narrow phase is inlined with ``method`` a literal, so the compiler can drop the measures
    not asked for. For "depth" the pass runs in two kernels: the first (``deep_pass=False``)
    solves every pair from one seed and hands the pairs deeper than DEEP_OVERLAP to a list, the
    second (``deep_pass=True``) solves those again with the multi-start. A lane that needs the
    multi-start then need not hold up the 31 others of its warp (not yet measured on a GPU); the result of each pair is the
    one-kernel reference's, bit for bit (same function, same inputs, same branch).
    """
    key = (int(method), bool(deep_pass))
    if key in _PAIR_LIST_KERNELS:
        return _PAIR_LIST_KERNELS[key]
    method_c, deep_c = key

    @wp.kernel(enable_backward=False, module="unique")
    def eval_contact_pair_list(
        # Model:
        particle_axes: wp.array[wp.vec3],
        particle_mass: wp.array[float],
        particle_inertia: wp.array[wp.vec3],
        material: ContactMaterial,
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
        owned_partner: wp.array2d[wp.int32],
        pair_slot: wp.array[wp.int32],
        pair_total: wp.array[wp.int32],
        # Out, in the owner's slots:
        pair_force: wp.array2d[wp.vec3],
        pair_torque_a: wp.array2d[wp.vec3],
        pair_torque_b: wp.array2d[wp.vec3],
        pair_radius: wp.array2d[float],
        pair_normal: wp.array2d[wp.vec3],
        pair_ratio: wp.array2d[float],
        deep_slot: wp.array[wp.int32],
        deep_total: wp.array[wp.int32],
    ):
        """Pass 3: one thread per candidate pair (A, B) = (i, j > i): the narrow phase and the
        contact law, exactly as the reference ``eval_contact_ellipsoid`` evaluates it (same function, same
        inputs, R* from i's history). ``pair_radius`` is the contact's R*, 0 for a pair that
        does not touch; ``pair_ratio`` its stiffness ratio S_n / k_max. The deep pass reads its pairs from (``deep_slot``, ``deep_total``)."""
        p = wp.tid()
        s = int(0)
        if wp.static(deep_c):
            if p >= deep_total[0]:
                return
            s = deep_slot[p]
        else:
            if p >= pair_total[0]:
                return
            s = pair_slot[p]
        slots = owned_partner.shape[1]
        i = s // slots
        k = s - i * slots
        j = owned_partner[i, k]
        r_fixed, n_warm = stored_contact(history_partner, history_radius, history_normal, i, j)
        touching, fa, ta, tb, lam, depth, r_eff, deep, n, ratio = pair_contact_wrench(
            particle_pos[i], particle_quat[i], particle_axes[i], particle_vel[i], particle_omega[i], particle_mass[i], particle_inertia[i],
            particle_pos[j], particle_quat[j], particle_axes[j], particle_vel[j], particle_omega[j], particle_mass[j], particle_inertia[j],
            material, wp.static(method_c), float(-1.0), pw_iter_max, newton_iter_max, descent_iter_max, r_fixed, wp.static(deep_c), n_warm,
        )  # fmt: skip
        if wp.static(not deep_c and method_c == CONTACT_METHOD_DEPTH):
            if deep:  # the multi-start's case: the deep pass writes this pair
                deep_slot[wp.atomic_add(deep_total, 0, 1)] = s
                return
        if touching:
            pair_force[i, k] = fa
            pair_torque_a[i, k] = ta
            pair_torque_b[i, k] = tb
            pair_radius[i, k] = r_eff
            pair_normal[i, k] = n
            pair_ratio[i, k] = ratio
        else:
            pair_radius[i, k] = 0.0

    _PAIR_LIST_KERNELS[key] = eval_contact_pair_list
    return eval_contact_pair_list


@wp.kernel
def gather_contact_pair_list(
    neighbor: wp.array2d[wp.int32],
    neighbor_count: wp.array[wp.int32],
    owned_partner: wp.array2d[wp.int32],
    owned_count: wp.array[wp.int32],
    pair_force: wp.array2d[wp.vec3],
    pair_torque_a: wp.array2d[wp.vec3],
    pair_torque_b: wp.array2d[wp.vec3],
    pair_radius: wp.array2d[float],
    pair_normal: wp.array2d[wp.vec3],
    pair_ratio: wp.array2d[float],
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
    """Pass 4: each particle sums its touching pairs in its query order (no atomics).

    For a neighbour j > i the pair is in i's own slots, for j < i in j's (found by scanning
    j's few slots for i); the sums run in the same order as in the reference ``eval_contact_ellipsoid``, so the
    forces equal its forces bit for bit, and the touching partners with their R* go to the
    history lists for the next step. With ``track_scale`` the largest stiffness ratio of its
    contacts times ``mass_scale[i]`` raises ``scale_demand[i]``.
    """
    i = wp.tid()
    hslots = history_partner_out.shape[1]
    f = wp.vec3(0.0)
    t = wp.vec3(0.0)
    count = int(0)
    own = int(0)
    ratio_max = float(0.0)
    for m in range(neighbor_count[i]):
        j = neighbor[i, m]
        owner = i
        slot = int(-1)
        if j > i:
            slot = own  # i's owned list is its neighbours j > i in the same order
            own += 1
        else:
            owner = j
            for k in range(owned_count[j]):
                if owned_partner[j, k] == i:
                    slot = k
                    break
        if slot < 0 or slot >= owned_count[owner]:
            continue  # an owner whose list overflowed
        r_eff = pair_radius[owner, slot]
        if r_eff <= 0.0:
            continue
        if owner == i:
            f += pair_force[owner, slot]
            t += pair_torque_a[owner, slot]
        else:
            f -= pair_force[owner, slot]
            t += pair_torque_b[owner, slot]
        if track_scale:
            ratio_max = wp.max(ratio_max, pair_ratio[owner, slot])
        if count < hslots:
            history_partner_out[i, count] = j
            history_radius_out[i, count] = r_eff
            history_normal_out[i, count] = pair_normal[owner, slot]
        count += 1
    for k in range(count, hslots):
        history_partner_out[i, k] = -1
    particle_f[i] = particle_f[i] + f
    particle_tau[i] = particle_tau[i] + t
    contact_count[i] = count
    raise_scale_demand(track_scale, mass_scale, scale_demand, i, ratio_max)
