"""The particle-particle contact stage: hash-grid candidates, exact narrow phase per pair, gather."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import contact as kcontact
from ..kernels import ellipsoid as kell
from .mass_scaling import contact_masses

__all__ = ["hash_grid_dims", "check_list_capacity", "ContactStage", "CONTACT_METHODS", "build_contact_stage"]

CONTACT_METHODS = {"descent": kell.CONTACT_METHOD_DESCENT, "perram_wertheim": kell.CONTACT_METHOD_PW, "depth": kell.CONTACT_METHOD_DEPTH}


def hash_grid_dims(plate_size, cell: float, layers: int = 8, max_cells: int = 1 << 23) -> tuple[int, int, int]:
    """Hash-grid dimensions that cover the plate with cells of edge ``cell`` [m] without aliasing.

    A ``wp.HashGrid`` folds space periodically onto its ``dim_x x dim_y x dim_z`` cells; a plate
    wider than the grid makes distant cells share buckets, and every query then walks the
    aliased particles too (with a fixed 128 x 128 x 16 grid the broad phase of a 1e6-needle
    monolayer took 1.8x longer per particle than at 1e5: H100, benchmarks/bench_contacts.py,
    2026-12-14). ``layers`` cells cover the height of a pile; the total is capped at
    ``max_cells`` (8 bytes each), beyond which the plate's cells alias (still correct, slower).
    """
    if cell <= 0.0:
        return (4, 4, 4)
    nx = max(4, int(np.ceil(plate_size[0] / cell)) + 2)
    ny = max(4, int(np.ceil(plate_size[1] / cell)) + 2)
    shrink = max(1.0, (nx * ny * layers / max_cells) ** 0.5)
    return (max(4, int(nx / shrink)), max(4, int(ny / shrink)), layers)


INT32_MAX = 2**31 - 1


def check_list_capacity(n: int, slots: int):
    """Per-particle lists of ``slots`` entries for ``n`` particles are indexed ``i * slots + k``
    in int32 (Warp's array shapes and the kernels' slot arithmetic): refuse a size past it."""
    if n * slots > INT32_MAX:
        raise ValueError(
            f"contacts: {n:,d} particles x {slots} list slots = {n * slots:,d} entries exceeds the int32 index range "
            f"({INT32_MAX:,d}); use fewer particles per device (a distributed run splits them)"
        )


class ContactStage:
    """Soft-particle contacts between all pairs of touching ellipsoids.

    Candidates come from a hash grid over the step's positions, queried with radius 2 a_max
    (a_max the largest semi-axis: every particle whose bounding sphere can touch). Alone, the
    stage builds its own grid of 2 a_max cells every step (its cost is measured in
    benchmarks/bench_contacts.py); in a step that also has the magnetic near field it queries
    that field's grid instead (:meth:`share_grid`, set up by ``stages.build_stages``): one grid
    per step, built by the magnetic stage, which runs first, over the same positions.

    Perram-Wertheim starts cold every step: a per-contact warm start measured no faster
    (docs/design/contacts.md).

    Each contact keeps the R* of its first touching step (``kernels.contact``: the normal force
    is then conservative); the per-particle lists of touching partners are the stage's own state,
    saved in checkpoints (:meth:`persistent_arrays`).

    Attributes:
        contact_count: touching contacts per particle after the last ``eval``, int32 (N,).
    """

    name = "contacts"
    capturable = True
    uses_clock = False
    scaling = None
    """The solver's ``MassScaling`` (``None``: the model's masses)."""
    history_slots = 16
    """Touching partners remembered per particle (R* kept per contact); a dense pile of
    ellipsoids touches at most about 12 neighbours."""
    pair_slots = 16
    """Candidate pairs a particle can own (partners of higher index past the capsule test)."""
    neighbor_slots = 32
    """Neighbours past the capsule test a particle can list (both directions)."""

    def __init__(self, model):
        self.model = model
        n = model.particle_count
        dev = model.device
        self.a_max = model.max_semi_axis if n else 0.0
        self.cell = 2.0 * self.a_max
        cfg = model.scene.contact
        self.method = CONTACT_METHODS[cfg.method]
        self.pw_iter_max = int(cfg.pw_iter_max)
        self.newton_iter_max = int(cfg.newton_iter_max)
        self.descent_iter_max = int(cfg.descent_iter_max)
        self.grid_dims = hash_grid_dims(model.scene.plate.size, self.cell)
        self._own_grid = None  # allocated at the first build when the stage shares no grid
        self.grid_source = None
        """The holder of the grid the stage queries when it does not build its own (``None``:
        its own; see :meth:`share_grid`)."""
        self.contact_count = wp.zeros(n, dtype=wp.int32, device=dev)
        k = self.history_slots
        self.history_partner = wp.full((n, k), -1, dtype=wp.int32, device=dev)
        self.history_radius = wp.zeros((n, k), dtype=float, device=dev)
        self.history_normal = wp.zeros((n, k), dtype=wp.vec3, device=dev)
        self.overflow = wp.zeros(2, dtype=wp.int32, device=dev)
        """Candidates dropped since the last :meth:`grow_if_needed` because a particle had more
        than ``neighbor_slots`` neighbours (``[0]``) or owned more than ``pair_slots`` pairs
        (``[1]``); 0 in every scene shipped. Nothing past a list's end is ever written."""
        self.dropped = 0
        """Candidates dropped over the run so far, counted at each host check (their contacts
        were missed in the steps before the lists grew)."""
        self.growth_log: list[str] = []
        """One line per growth of the lists (what grew, to what, and why)."""
        self._allocate_lists(n)

    max_slots = 1024
    """Upper bound of ``neighbor_slots`` and ``pair_slots``: a particle with more candidates than
    this is not a pile of filings but an input error (particles strewn on top of each other)."""

    def _allocate_lists(self, n: int):
        """The per-particle candidate and pair lists at the current slot counts (zeroed)."""
        dev = self.model.device
        p, nb = self.pair_slots, self.neighbor_slots
        check_list_capacity(n, max(p, nb, self.history_slots))
        self._neighbor = wp.zeros((n, nb), dtype=wp.int32, device=dev)
        self._neighbor_count = wp.zeros(n, dtype=wp.int32, device=dev)
        self._owned = wp.zeros((n, p), dtype=wp.int32, device=dev)
        self._owned_count = wp.zeros(n, dtype=wp.int32, device=dev)
        self._owned_count_grid = wp.zeros(n, dtype=wp.int32, device=dev)
        self._owned_offset_grid = wp.zeros(n, dtype=wp.int32, device=dev)
        self._pair_slot = wp.zeros(n * p, dtype=wp.int32, device=dev)
        self._pair_total = wp.zeros(1, dtype=wp.int32, device=dev)
        self._deep_slot = wp.zeros(n * p, dtype=wp.int32, device=dev)
        self._deep_total = wp.zeros(1, dtype=wp.int32, device=dev)
        self._pair_force = wp.zeros((n, p), dtype=wp.vec3, device=dev)
        self._pair_torque_a = wp.zeros((n, p), dtype=wp.vec3, device=dev)
        self._pair_torque_b = wp.zeros((n, p), dtype=wp.vec3, device=dev)
        self._pair_radius = wp.zeros((n, p), dtype=float, device=dev)
        self._pair_normal = wp.zeros((n, p), dtype=wp.vec3, device=dev)
        self._pair_ratio = wp.zeros((n, p), dtype=float, device=dev)

    def grow_if_needed(self, model, state=None) -> bool:
        """Read the overflow counters (a host synchronisation) and double the lists that overflowed.

        With ``state``, first find this state's candidates once, so the lists are sized before
        a step uses them (the solver does this before its first step); the pass only counts and
        changes no particle's state. Returns True when the lists were reallocated (a captured
        graph that recorded the old ones must then be captured again).

        Raises:
            ValueError: a particle has more candidates than ``max_slots`` (particles strewn on
                top of each other, or a cell size far below the particles' size).
        """
        n = model.particle_count
        grew = False
        while True:
            if state is not None:
                self.overflow.zero_()
                self.build_grid(state)
                self._find_candidates(model, state)
            over = self.overflow.numpy()
            if not over.any():
                return grew
            if state is None:
                self.dropped += int(over.sum())
            what = []
            if over[0]:
                self.neighbor_slots *= 2
                what.append(f"neighbor_slots -> {self.neighbor_slots}")
            if over[1]:
                self.pair_slots *= 2
                what.append(f"pair_slots -> {self.pair_slots}")
            if max(self.neighbor_slots, self.pair_slots) > self.max_slots:
                raise ValueError(
                    f"contacts: a particle has more than {self.max_slots} contact candidates (neighbor_slots / pair_slots capacity "
                    f"{self.max_slots}); particles lie on top of each other (check the strewing region and particles.count)"
                )
            check_list_capacity(n, max(self.neighbor_slots, self.pair_slots))
            self.growth_log.append(f"step {getattr(state, 'step', '?')}: {int(over[0])} + {int(over[1])} candidates over the lists: " + ", ".join(what))
            self._allocate_lists(n)
            self.overflow.zero_()
            grew = True
            if state is None:
                return grew

    def dropped_candidates(self) -> int:
        """Candidates dropped over the run, including those not yet counted by a host check."""
        return self.dropped + int(self.overflow.numpy().sum())

    def persistent_arrays(self) -> dict[str, wp.array]:
        """The stage's state that a resumed run needs to repeat bit for bit (by name)."""
        return {"history_partner": self.history_partner, "history_radius": self.history_radius, "history_normal": self.history_normal}

    def particle_arrays(self) -> dict[str, wp.array]:
        """Arrays whose first axis is the particle (permuted when the particles are sorted)."""
        return {"history_radius": self.history_radius, "history_normal": self.history_normal, "contact_count": self.contact_count}

    def particle_index_arrays(self) -> dict[str, wp.array]:
        """Per-particle lists of particle indices (renamed when the particles are sorted)."""
        return {"history_partner": self.history_partner}

    @property
    def grid(self) -> wp.HashGrid:
        """The hash grid the candidates are found in: the stage's own, or its grid source's."""
        return self._grid_of_its_own() if self.grid_source is None else self.grid_source.grid

    def _grid_of_its_own(self) -> wp.HashGrid:
        """The stage's own grid, allocated (with room for every particle) on first use: in the
        sizing pass before the first step (``grow_if_needed``), never inside a captured graph;
        a stage that shares a grid never allocates one."""
        if self._own_grid is None:
            self._own_grid = wp.HashGrid(*self.grid_dims, device=self.model.device)
            if self.model.particle_count:
                self._own_grid.reserve(self.model.particle_count)
        return self._own_grid

    def share_grid(self, source) -> None:
        """Query ``source``'s hash grid instead of building one (``source``: an object with a
        ``grid`` (``wp.HashGrid``) and ``build_grid(positions)``, the magnetic near field's
        ``DipoleInteractions``). :meth:`eval` then builds nothing: the step must have built the
        source's grid over the same positions before it (the magnetic stage runs before the
        contacts in ``stages.STAGES`` and builds it in its ``eval``). Any grid serves: a query
        returns every particle within its radius whatever the cell size, so the candidate sets
        are the same; only their order (hence the rounding of the contact sums) and the cells
        visited per query change (docs/performance.md, "One neighbour grid per step": the
        measured cost, ``warpmag bench --scaling --grids shared|own``)."""
        self.grid_source = source
        self._own_grid = None

    def build_grid(self, state):
        """Bin the particle centres (the first half of :meth:`eval`; the grid source's grid
        when the stage shares one)."""
        if self.grid_source is None:
            self._grid_of_its_own().build(state.particle_pos, self.cell)
        else:
            self.grid_source.build_grid(state.particle_pos)

    def kernel_inputs(self, model, state, method: int | None = None) -> tuple[list, list]:
        """The contact kernels' common inputs (grid, cell, model, state, history lists; the
        measure ``method``, default the scene's) and the mass-scaling outputs."""
        masses, track = contact_masses(model, self.scaling)
        common = [
            self.grid.id,
            self.cell,
            model.particle_axes,
            *masses,
            model.material,
            self.method if method is None else int(method),
            self.pw_iter_max,
            self.newton_iter_max,
            self.descent_iter_max,
            state.particle_pos,
            state.particle_quat,
            state.particle_vel,
            state.particle_omega,
            self.history_partner,
            self.history_radius,
            self.history_normal,
        ]
        return common, track

    def launch(self, model, state, method: int | None = None):
        """The contact pipeline on the current grid (the second half of :meth:`eval`):
        candidates, pair compaction, one narrow phase per pair, the gather."""
        n = model.particle_count
        common, track = self.kernel_inputs(model, state, method)
        dev = model.device
        pairs = [self._pair_force, self._pair_torque_a, self._pair_torque_b, self._pair_radius, self._pair_normal, self._pair_ratio]
        self._find_candidates(model, state)
        wp.utils.array_scan(self._owned_count_grid, self._owned_offset_grid, inclusive=False)
        wp.launch(
            kcontact.compact_contact_pairs,
            dim=n,
            inputs=[self.grid.id, self._owned_count, self._owned_offset_grid],
            outputs=[self._pair_slot, self._pair_total],
            device=dev,
        )
        # the lists' lengths stay on the device (no sync, capturable): the launches cover
        # every slot, and threads past a list's end return at once
        code = common[6]
        inputs = common[2:6] + common[7:] + [self._owned, self._pair_slot, self._pair_total]
        self._deep_total.zero_()
        wp.launch(kcontact.pair_list_kernel(code), dim=n * self.pair_slots, inputs=inputs, outputs=[*pairs, self._deep_slot, self._deep_total], device=dev)
        if code == kell.CONTACT_METHOD_DEPTH:
            wp.launch(kcontact.pair_list_kernel(code, True), dim=n * self.pair_slots, inputs=inputs, outputs=[*pairs, self._deep_slot, self._deep_total], device=dev)
        # pass 3 read last step's lists, the gather (a later launch) overwrites them in place
        wp.launch(
            kcontact.gather_contact_pair_list,
            dim=n,
            inputs=[self._neighbor, self._neighbor_count, self._owned, self._owned_count, *pairs],
            outputs=[state.particle_f, state.particle_tau, self.contact_count, self.history_partner, self.history_radius, self.history_normal, *track],
            device=dev,
        )

    def _find_candidates(self, model, state):
        wp.launch(
            kcontact.find_contact_candidates,
            dim=model.particle_count,
            inputs=[self.grid.id, self.cell, model.particle_axes, state.particle_pos, state.particle_quat],
            outputs=[self._neighbor, self._neighbor_count, self._owned, self._owned_count, self._owned_count_grid, self.overflow],
            device=model.device,
        )

    def eval(self, model, state, control=None):
        """Add the contact forces and torques (``control`` is not read: contacts do not depend on
        time). Builds the stage's own grid first; a shared grid was built earlier in the step."""
        if self.grid_source is None:
            self.build_grid(state)
        self.launch(model, state)


def build_contact_stage(model, control=None) -> ContactStage | None:
    """The particle-particle contact stage, or ``None`` when the scene switches contacts off or
    the run has fewer than two particles."""
    if not model.scene.physics.contacts or model.run_particle_count <= 1:
        return None
    return ContactStage(model)
