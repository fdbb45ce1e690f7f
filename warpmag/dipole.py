"""Host API for particle-particle dipole interactions (Klein & Ertl sec. 3.3, eq. 4).

The field at particle i from all other particles is split into

* a **near field**, the exact pair sum over Omega_i (the particles of the 3x3x3 block of cells of
  size ``cell_size`` around i's cell, gathered with a ``wp.HashGrid``), and
* a **far field** from one virtual dipole per occupied cell (sum of the cell's moments), summed
  over the occupied cells outside i's block, either directly (``"cells"``, O(M^2) in the number
  M of occupied cells) or by an FFT convolution on the cell lattice (``"fft"``, O(P log P) in
  the padded lattice size P, Warp tile FFTs on the device: ``warpmag.lattice_fft``; the float64
  host convolution ``far_field_fft_lattice`` is its reference). ``far_order=2`` adds each cell's
  first moment and a second-order Taylor step to the particles, ``far_order=3`` also the
  second moment and a third-order step; ``far_every=k`` recomputes the
  far part on every k-th ``bind`` only and reuses it in between.

See ``warpmag.kernels.dipole`` for the formulas and sign conventions and
``docs/design/dipole.md`` for the measured errors.

Example:
    >>> import numpy as np, warp as wp
    >>> from warpmag.dipole import DipoleInteractions
    >>> rng = np.random.default_rng(0)
    >>> pos = wp.array(rng.uniform(0.0, 0.01, (100, 3)), dtype=wp.vec3, device="cpu")
    >>> mom = wp.array(np.tile([0.0, 0.0, 1e-6], (100, 1)), dtype=wp.vec3, device="cpu")
    >>> dip = DipoleInteractions(cell_size=0.002, far_field="cells", device="cpu")
    >>> field, field_grad = dip.compute(pos, mom)   # B [T], dB/dx [T/m] per particle
    >>> force, torque = dip.forces(pos, mom)        # F [N], tau [N·m] per particle
"""

from __future__ import annotations

import itertools
import time

import numpy as np
import scipy.fft
import warp as wp

from warpmag.constants import MU_0_OVER_4PI as MU0_OVER_4PI  # mu0 / (4 pi) [T·m/A]
from warpmag.multipoles import _SYM2, _SYM3, _SYM4, _inverse_power_derivative, _multiplicity, _sym3_full, _sym4_full, _sym_full  # noqa: F401
from warpmag.kernels import dipole as kd

FAR_FIELD_MODES = ("none", "cells", "fft")
FAR_ORDERS = (1, 2, 3)
_CELL_SOURCES = {"moment": 0, "centroid": 1, "lattice": 2}
_FAR_ASSIGN = {"constant": 0, "taylor": 1}
_GRID_CELLS_MAX = 1 << 23  # hash-grid cells (8 bytes each) of the near-field grid
_QUERY_PAD = 1.0e-3  # query radius = h (near_block + pad): covers the block despite float32 rounding


class DipoleInteractions:
    """Dipole-dipole fields, gradients, forces and torques of a particle set (gathered, deterministic).

    .. math::

        \\mathbf B_i = \\sum_{j \\in \\Omega_i} \\mathbf B_{dip}(\\mathbf m_j, \\mathbf x_i - \\mathbf x_j)
                     + \\mathbf B_{grid}(\\mathbf x_i), \\qquad
        \\mathbf F_i = G_i^T \\mathbf m_i, \\qquad \\boldsymbol\\tau_i = \\mathbf m_i \\times \\mathbf B_i

    Two ways to call it: ``compute(positions, moments)`` (bin, build, evaluate), or, when the
    positions stay fixed for several evaluations (the magnetisation sweeps of one step),
    ``bind(positions)`` once and then ``evaluate(moments)`` as often as needed: the hash grid and
    the cell sort are built once.

    Args:
        cell_size: Cell edge h [m] of the hash grid and of the far-field cells. Omega_i is the
            block of (2 ``near_block`` + 1)^3 cells around particle i's cell, c = floor(x / h).
        far_field: ``"none"`` (near field only), ``"cells"`` (virtual dipoles, direct O(M^2)
            sum), or ``"fft"`` (virtual dipoles at cell centres, FFT convolution on the device).
        cutoff: Only with ``far_field="none"``: replace the cell block by the sphere
            |x_i - x_j| < cutoff [m], cutoff <= cell_size. ``None`` keeps the block.
        cell_source: Where a cell's virtual dipole sits for ``"cells"``: ``"moment"`` (moment-
            weighted centre, default), ``"centroid"`` (the paper's centre of mass for equal
            masses) or ``"lattice"`` (cell centre plus one global offset, the particles' mean
            offset from their cell centres; this is what ``"fft"`` uses).
        far_assign: ``"taylor"`` (B_cell + G_cell (x_i - x_cell), default) or ``"constant"``.
        far_order: ``1`` (default, the paper: one dipole per cell, first-order Taylor step) or
            ``2``: each cell also carries its first moment Q = sum_j m_j (x_j - x_cell)^T
            [A·m³], and the far field goes to the particle with a second-order Taylor step
            (B_far = B + G d + 1/2 d·H d, G_far = G + H d, H the second derivatives of the far
            field at the cell). ``3``: also the second moment S_bcd = sum_j m_j,b d_j,c d_j,d
            [A·m⁴] (d_j = x_j - x_cell), and a third-order Taylor step with the third
            derivatives K of the far field (B_far += 1/6 K ddd, G_far += 1/2 K dd). Both
            far-field modes. See ``warpmag.kernels.dipole``.
        far_every: Recompute the far part (cell fields and their derivatives) only on every
            ``far_every``-th ``bind`` (the first included), for all ``evaluate`` calls until the
            next bind; the calls after other binds reuse the last recomputed cell fields, looked
            up by each particle's current cell, with a fresh Taylor step to its current
            position. The near field is always exact and fresh. The decision is made on the
            device (a captured graph replays it). ``1`` (default): every call, as before. With
            ``far_every > 1`` the cell gradient is always computed, also for ``want_grad=False``,
            because a later call may reuse it.
        near_block: Half-width of the near block in cells: ``1`` (default, the paper's 3x3x3
            block) or ``2`` (5x5x5) or ``3``. A wider block with smaller cells keeps the far cells
            better separated (the nearest far cell is block + 1 cells away); measured speed and
            error against the 3x3x3 block in docs/design/dipole.md ("A wider near block").
        device: Warp device.
        grid_dim_max: Upper bound on the hash grid's cells per axis (cells beyond alias,
            which only adds candidates that the near rule then rejects).
        profile: Synchronise after every stage and record wall times [s] in ``stage_times``.
        domain: ``None``, or a fixed box ``(lo, hi)`` [m] (two 3-vectors) that fixes the cell
            lattice once: no per-call bounding box and no host read-back, so the near field and
            ``"cells"`` run inside a CUDA graph. A particle outside the box still gets its exact
            near field (the hash grid aliases, the integer cell rule filters); it is left out of
            the virtual dipoles and receives no far field. With ``None`` the lattice is the
            particles' bounding box, read back to the host (6 ints) on every ``bind``.
    """

    def __init__(
        self,
        cell_size: float,
        far_field: str = "none",
        cutoff: float | None = None,
        cell_source: str = "moment",
        far_assign: str = "taylor",
        far_order: int = 1,
        far_every: int = 1,
        near_block: int = 1,
        device=None,
        grid_dim_max: int = 1024,
        profile: bool = False,
        domain=None,
    ):
        if far_field not in FAR_FIELD_MODES:
            raise ValueError(f"far_field must be one of {FAR_FIELD_MODES}, got {far_field!r}")
        if cell_source not in _CELL_SOURCES:
            raise ValueError(f"cell_source must be one of {tuple(_CELL_SOURCES)}, got {cell_source!r}")
        if far_assign not in _FAR_ASSIGN:
            raise ValueError(f"far_assign must be one of {tuple(_FAR_ASSIGN)}, got {far_assign!r}")
        if cutoff is not None and (far_field != "none" or not 0.0 < cutoff <= cell_size):
            raise ValueError("cutoff needs far_field='none' and 0 < cutoff <= cell_size")
        if isinstance(far_order, bool) or far_order not in FAR_ORDERS:
            raise ValueError(f"far_order must be one of {FAR_ORDERS}, got {far_order!r}")
        if isinstance(far_every, bool) or not isinstance(far_every, (int, np.integer)) or far_every < 1:
            raise ValueError(f"far_every must be an integer >= 1, got {far_every!r}")
        self.cell_size = float(cell_size)
        self.far_field = far_field
        self.cutoff = cutoff
        self.cell_source = "lattice" if far_field == "fft" else cell_source
        self.far_assign = far_assign
        self.far_order = int(far_order)
        self.far_every = int(far_every)
        if isinstance(near_block, bool) or near_block not in (1, 2, 3):
            raise ValueError(f"near_block must be 1, 2 or 3, got {near_block!r}")
        self.near_block = int(near_block)
        self.query_radius = self.cell_size * (self.near_block + _QUERY_PAD)
        """Hash-grid query radius [m]: reaches every cell of the near block despite float32 rounding."""
        self.device = wp.get_device(device)
        self.grid_dim_max = int(grid_dim_max)
        self.profile = profile
        self.softening_radius = None
        self.charge_offsets = None
        """Optional per-particle charge-pair half-separations d [m] (wp.array of vec3): the near
        field then comes from charge pairs +-|m|/(2|d|) at x +- d (``kernels.near_charges``)
        instead of point dipoles; the far field is unchanged. ``None``: point dipoles."""
        self.cell_exchange = None
        """Optional object whose ``merge(self)`` runs after each call's per-cell sums and before
        the far field, and ``restore(self)`` before the sums: a distributed run replaces the
        occupied cells of this rank's particles by the whole plate's, and puts the rank's own
        cell runs (of ``bind``) back for the next call (``warpmag.distributed.far_field``).
        ``None``: the particles' own cells."""
        self.binds = 0
        """``bind`` calls so far."""
        self.charge_smear = None
        """With ``charge_offsets``: per-particle smearing radii rho [m] (wp.array of float; a pair's
        charges interact as balls of radius rho_i + rho_j, ``kernels.dipole_charges``). ``None``: 0."""
        """Optional per-particle radii [m] (wp.array of float): pairs closer than R_i + R_j see
        the field at R_i + R_j (see ``kernels.dipole.eval_dipole_near``). ``None``: exact point dipoles."""
        # inv_h exactly as wp.HashGrid computes it (1.0f / float(h)), so cell coordinates agree
        self._inv_h = float(np.float32(1.0) / np.float32(self.cell_size))
        self._grid = None
        self._grid_dims = None
        self._capacity = -1
        self._lattice_fft = None  # warpmag.lattice_fft.LatticeFFT of the current lattice ("fft")
        self._positions = None
        self._origin = None
        self._dims = None
        self.domain = None
        if domain is not None:
            lo, hi = (np.asarray(v, dtype=np.float64).reshape(3) for v in domain)
            if np.any(hi <= lo):
                raise ValueError(f"domain: hi must exceed lo on every axis, got {lo} .. {hi}")
            self.domain = (lo, hi)
            inv = np.float32(self._inv_h)
            self._origin = np.floor(lo.astype(np.float32) * inv).astype(np.int64)
            self._dims = np.floor(hi.astype(np.float32) * inv).astype(np.int64) - self._origin + 1
            self._check_lattice(self._dims)
        self.stage_times: dict[str, float] = {}
        self.neighbor_count: wp.array | None = None
        """Near-set size |Omega_i| of the last call, shape (particle_count,), dtype int32."""
        self.cell_count: int | None = None
        """Occupied cells M of the last far-field call (set by ``cells()``, which reads them back)."""

    @property
    def capturable(self) -> bool:
        """True when ``bind``/``evaluate`` do no host synchronisation (a fixed domain).

        ``far_every`` does not change it: whether a call recomputes the far part is decided on
        the device (``kernels.dipole.advance_far_clock``), and the skipped work is gated inside
        the kernels, so a captured graph of several steps replays the right pattern.
        """
        return self.domain is not None

    @staticmethod
    def _check_lattice(dims):
        if int(np.prod(dims)) >= 2**31 - 1:
            raise ValueError(f"far-field cell lattice {tuple(int(v) for v in dims)} exceeds int32 keys; increase cell_size")

    # ------------------------------------------------------------------ buffers and timing
    def reserve(self, n: int):
        """Allocate every buffer for ``n`` particles (and, with a fixed domain, the hash grid).

        Called by the first ``bind``; call it beforehand to keep allocations out of a graph capture.
        """
        if n == self._capacity:
            return
        d = self.device
        self._capacity = n
        self.neighbor_count = wp.zeros(n, dtype=wp.int32, device=d)
        self._near_field = wp.zeros(n, dtype=wp.vec3, device=d)
        self._near_grad = wp.zeros(n, dtype=wp.mat33, device=d)
        self._field = wp.zeros(n, dtype=wp.vec3, device=d)
        self._grad = wp.zeros(n, dtype=wp.mat33, device=d)
        self._force = wp.zeros(n, dtype=wp.vec3, device=d)
        self._torque = wp.zeros(n, dtype=wp.vec3, device=d)
        self._particle_cell = wp.zeros(n, dtype=wp.vec3i, device=d)
        self._bounds = wp.zeros(6, dtype=wp.int32, device=d)
        self._zero_radius = wp.zeros(max(n, 1), dtype=float, device=d)
        if self.far_field != "none":
            self._keys = wp.zeros(2 * n, dtype=wp.int32, device=d)  # radix sort needs 2n
            self._index = wp.zeros(2 * n, dtype=wp.int32, device=d)
            self._particle_cell_index = wp.zeros(n, dtype=wp.int32, device=d)
            self._far_b = wp.zeros(n, dtype=wp.vec3, device=d)
            self._far_g = wp.zeros(n, dtype=wp.mat33, device=d)
            self._run_count = wp.zeros(1, dtype=wp.int32, device=d)
            self._lattice_offset = wp.zeros(1, dtype=wp.vec3, device=d)
            self._cell_capacity = -1
            self.reserve_cells(n)
            # far_every: device clock and the cache of the last recomputation (placeholders at 1)
            self._far_clock = wp.zeros(1, dtype=wp.int32, device=d)
            self._far_due = wp.ones(1, dtype=wp.int32, device=d)
            c = n if self.far_every > 1 else 1
            self._cache_lattice = wp.zeros(2, dtype=wp.vec3i, device=d)
            self._cache_key = wp.zeros(c, dtype=wp.int32, device=d)
            self._cache_count = wp.zeros(1, dtype=wp.int32, device=d)
            self._cache_pos = wp.zeros(c, dtype=wp.vec3, device=d)
            self._cache_field = wp.zeros(c, dtype=wp.vec3, device=d)
            self._cache_grad = wp.zeros(c, dtype=wp.mat33, device=d)
            self._cache_hess = wp.zeros((c if self.far_order >= 2 else 1, 3), dtype=wp.mat33, device=d)
            self._cache_d3 = wp.zeros(c if self.far_order == 3 else 1, dtype=kd.vec15f, device=d)
            self._cache_particle_cell = wp.full(c, -1, dtype=wp.int32, device=d)
        if self.domain is not None and n > 0:
            # build once on placeholder points so the grid's buffers exist before any capture
            self._build_grid(wp.zeros(n, dtype=wp.vec3, device=d), self._dims)
            if self.far_field == "fft" and self._lattice_fft is None:
                self._lattice_fft = self._new_lattice_fft()

    def reserve_cells(self, m: int):
        """Allocate the per-cell buffers for ``m`` occupied cells (``reserve`` sizes them to the
        particle count, the most cells the particles can occupy; a distributed run's rank holds
        the whole plate's cells, which can be more than its particles)."""
        if m <= self._cell_capacity:
            return
        d = self.device
        n = m
        self._cell_capacity = m
        self._run_key = wp.zeros(n, dtype=wp.int32, device=d)
        self._run_length = wp.zeros(n, dtype=wp.int32, device=d)
        self._run_start = wp.zeros(n, dtype=wp.int32, device=d)
        self._cell_coord = wp.zeros(n, dtype=wp.vec3i, device=d)
        self._cell_pos = wp.zeros(n, dtype=wp.vec3, device=d)
        self._cell_offset = wp.zeros(n, dtype=wp.vec3, device=d)
        self._cell_moment = wp.zeros(n, dtype=wp.vec3, device=d)
        self._cell_field = wp.zeros(n, dtype=wp.vec3, device=d)
        self._cell_grad = wp.zeros(n, dtype=wp.mat33, device=d)
        # order >= 2: first moments and second derivatives; order 3: second moments and
        # third derivatives (placeholders below that order)
        m2 = n if self.far_order >= 2 else 1
        m3 = n if self.far_order == 3 else 1
        self._cell_quad = wp.zeros(m2, dtype=wp.mat33, device=d)
        self._cell_hess = wp.zeros((m2, 3), dtype=wp.mat33, device=d)
        self._cell_oct = wp.zeros(m3, dtype=kd.vec10f, device=d)
        self._cell_oct_raw = wp.zeros((m3 if self.cell_source == "lattice" else 1, 3), dtype=wp.mat33, device=d)
        self._cell_d3 = wp.zeros(m3, dtype=kd.vec15f, device=d)

    def _smear(self) -> wp.array:
        if self.charge_smear is None:
            n = self._capacity
            if getattr(self, "_zero_smear", None) is None or self._zero_smear.shape[0] != max(n, 1):
                self._zero_smear = wp.zeros(max(n, 1), dtype=float, device=self.device)
            return self._zero_smear
        return self.charge_smear

    def _mark(self, name: str, t0: float) -> float:
        if not self.profile:
            return t0
        wp.synchronize_device(self.device)
        t1 = time.perf_counter()
        self.stage_times[name] = self.stage_times.get(name, 0.0) + (t1 - t0)
        return t1

    # ------------------------------------------------------------------ stages
    def _bin_particles(self, positions: wp.array):
        """Integer cells of all particles; without a fixed domain also their bounding box (host read)."""
        n = positions.shape[0]
        track = int(self.domain is None)
        if track:
            big = np.iinfo(np.int32).max
            self._bounds.assign(np.array([big, big, big, -big, -big, -big], dtype=np.int32))
        wp.launch(
            kd.compute_particle_cells,
            dim=n,
            inputs=[positions, self._inv_h, track],
            outputs=[self._particle_cell, self._bounds],
            device=self.device,
        )
        if track:
            b = self._bounds.numpy()
            self._origin = b[:3].astype(np.int64)
            self._dims = (b[3:] - b[:3] + 1).astype(np.int64)

    def _build_grid(self, positions: wp.array, dims: np.ndarray):
        # >= 2 block + 2 cells per axis: a padded query spans up to that many, which must not alias; the
        # lattice itself where it fits (a grid smaller than the plate aliases distant cells,
        # and every query then walks their particles too), at most _GRID_CELLS_MAX cells
        span = 2 * self.near_block + 2
        gd = np.clip(np.asarray(dims, dtype=np.int64) + 2, span, self.grid_dim_max)
        total = float(np.prod(gd))
        if total > _GRID_CELLS_MAX:
            gd = np.maximum(span, (gd / (total / _GRID_CELLS_MAX) ** (1.0 / 3.0)).astype(np.int64))
        gd = tuple(int(v) for v in gd)
        if self._grid is None or gd != self._grid_dims:
            self._grid = wp.HashGrid(*gd, device=self.device)
            self._grid_dims = gd
        self._grid.build(positions, self.cell_size)

    def _near(self, moments: wp.array, want_grad: bool):
        positions = self._positions
        if self.charge_offsets is not None:
            from warpmag.kernels import near_charges as knc

            wp.launch(
                knc.eval_charge_near,
                dim=positions.shape[0],
                inputs=[self._grid.id, self.query_radius, self._inv_h, self.near_block, int(want_grad), positions, moments, self.charge_offsets, self._smear()],
                outputs=[self._near_field, self._near_grad, self.neighbor_count],
                device=self.device,
            )
            return
        rule = 0 if self.cutoff is None else 1
        wp.launch(
            kd.eval_dipole_near,
            dim=positions.shape[0],
            inputs=[
                self._grid.id,
                self.query_radius,
                self._inv_h,
                self.near_block,
                rule,
                float(self.cutoff or 0.0),
                int(self.softening_radius is not None),
                self.softening_radius if self.softening_radius is not None else self._zero_radius,
                int(want_grad),
                positions,
                moments,
            ],
            outputs=[self._near_field, self._near_grad, self.neighbor_count],
            device=self.device,
        )

    def _sort_cells(self):
        """Sort particles by dense cell key and find the runs (positions only, once per bind)."""
        n = self._positions.shape[0]
        self._check_lattice(self._dims)
        o = wp.vec3i(*[int(v) for v in self._origin])
        nd = wp.vec3i(*[int(v) for v in self._dims])
        wp.launch(
            kd.compute_cell_keys,
            dim=n,
            inputs=[self._particle_cell, o, nd],
            outputs=[self._keys, self._index],
            device=self.device,
        )
        wp.utils.radix_sort_pairs(self._keys, self._index, n)
        wp.utils.runlength_encode(
            self._keys, self._run_key, self._run_length, run_count=self._run_count, value_count=n
        )
        wp.utils.array_scan(self._run_length, self._run_start, inclusive=False)

    def _cell_dipoles(self, moments):
        if self.cell_exchange is not None:
            self.cell_exchange.restore(self)
        positions = self._positions
        n = positions.shape[0]
        o = wp.vec3i(*[int(v) for v in self._origin])
        nd = wp.vec3i(*[int(v) for v in self._dims])
        wp.launch(
            kd.compute_cell_dipoles,
            dim=n,
            inputs=[
                self._index,
                self._run_key,
                self._run_start,
                self._run_length,
                self._run_count,
                o,
                nd,
                self.cell_size,
                _CELL_SOURCES[self.cell_source],
                self.far_order,
                positions,
                moments,
            ],
            outputs=[
                self._cell_coord,
                self._cell_pos,
                self._cell_offset,
                self._cell_moment,
                self._cell_quad,
                self._cell_oct,
                self._cell_oct_raw,
                self._particle_cell_index,
            ],
            device=self.device,
        )
        if self.cell_exchange is not None:
            self.cell_exchange.merge(self)
        if self.cell_source == "lattice":
            wp.launch(
                kd.compute_lattice_offset,
                dim=1,
                inputs=[self._run_key, self._run_length, self._cell_offset, self._run_count, int(np.prod(self._dims))],
                outputs=[self._lattice_offset],
                device=self.device,
            )
            wp.launch(
                kd.compute_lattice_cell_pos,
                dim=self._cell_capacity,
                inputs=[self._cell_coord, self._run_count, self._lattice_offset, self.cell_size, self.far_order, self._cell_moment, self._cell_oct_raw],
                outputs=[self._cell_pos, self._cell_quad, self._cell_oct],
                device=self.device,
            )

    def _far_direct(self, n: int, want_grad: bool):
        if self.far_order == 3:
            wp.launch(
                kd.eval_far_cells_direct_order3,
                dim=n,
                inputs=[self._cell_coord, self._cell_pos, self._cell_moment, self._cell_quad, self._cell_oct, self._run_count, self._far_due, self.near_block],
                outputs=[self._cell_field, self._cell_grad, self._cell_hess, self._cell_d3],
                device=self.device,
            )
            return
        if self.far_order == 2:
            wp.launch(
                kd.eval_far_cells_direct_order2,
                dim=n,
                inputs=[self._cell_coord, self._cell_pos, self._cell_moment, self._cell_quad, self._run_count, self._far_due, self.near_block],
                outputs=[self._cell_field, self._cell_grad, self._cell_hess],
                device=self.device,
            )
            return
        wp.launch(
            kd.eval_far_cells_direct,
            dim=n,
            inputs=[self._cell_coord, self._cell_pos, self._cell_moment, self._run_count, int(want_grad), self._far_due, self.near_block],
            outputs=[self._cell_field, self._cell_grad],
            device=self.device,
        )

    def _new_lattice_fft(self):
        # imported here: only far_field = "fft" needs it
        from warpmag.lattice_fft import LatticeFFT

        return LatticeFFT(self._dims, self.cell_size, self.far_order, self.device, block=self.near_block)

    def persistent_arrays(self) -> dict[str, wp.array]:
        """State a resumed run needs to repeat bit for bit (by name): with ``far_every > 1`` the
        far field's device clock and the cache of its last recomputation; otherwise nothing."""
        if self.far_field == "none" or self.far_every == 1 or self._capacity < 0:
            return {}
        names = ("far_clock", "far_due", "cache_lattice", "cache_key", "cache_count", "cache_pos", "cache_field", "cache_grad", "cache_hess", "cache_d3", "cache_particle_cell")
        return {name: getattr(self, "_" + name) for name in names}

    def particle_arrays(self) -> dict[str, wp.array]:
        """Per-particle arrays that outlive a call: with ``far_every > 1`` each particle's cell in
        the far field's cache; otherwise none (everything else is recomputed by ``bind``)."""
        if self.far_field == "none" or self.far_every == 1 or self._capacity < 0:
            return {}
        return {"cache_particle_cell": self._cache_particle_cell}

    def _far_fft(self):
        """Far field of the occupied cells by the device FFT convolution (``warpmag.lattice_fft``):
        device launches only; the kernels skip their work when ``far_every`` reuses the cache."""
        dims = tuple(int(v) for v in self._dims)
        lf = self._lattice_fft
        if lf is None or lf.dims != dims:
            # a new lattice (without a fixed domain, when the particles' bounding box changes):
            # its kernel spectra, once, on the host
            lf = self._lattice_fft = self._new_lattice_fft()
        lf.run(
            self._run_key,
            self._run_count,
            self._far_due,
            self._cell_capacity,
            self._cell_moment,
            self._cell_quad,
            self._cell_oct,
            self._cell_field,
            self._cell_grad,
            self._cell_hess,
            self._cell_d3,
        )

    # ------------------------------------------------------------------ public
    def bind(self, positions: wp.array):
        """Bin ``positions`` [m] (shape (N,), vec3), build the hash grid and sort the cells.

        The array is kept by reference: later ``evaluate`` calls read it, so it must not change
        between ``bind`` and ``evaluate``.
        """
        n = positions.shape[0]
        self.reserve(n)
        self._positions = positions
        self.binds += 1
        if n == 0:
            return
        t0 = time.perf_counter()
        self._bin_particles(positions)
        t0 = self._mark("bin", t0)
        self._build_grid(positions, self._dims)
        t0 = self._mark("grid_build", t0)
        if self.far_field != "none":
            self._sort_cells()
            if self.far_every > 1:
                wp.launch(kd.advance_far_clock, dim=1, inputs=[self.far_every], outputs=[self._far_clock, self._far_due], device=self.device)
            self._mark("sort", t0)

    def evaluate(self, moments: wp.array, want_grad: bool = True) -> tuple[wp.array, wp.array]:
        """Field and (``want_grad``) gradient at the bound positions from all the other particles.

        Args:
            moments: Magnetic moments [A·m²], shape (N,), dtype vec3.
            want_grad: ``False`` skips the gradient (the returned gradient array is then stale).
                At ``far_order=1``, ``far_every=1`` the ``"cells"`` far field then has no cell
                gradient either, so its Taylor step drops out (as ``far_assign="constant"``);
                at ``far_order >= 2`` or ``far_every > 1`` the cell gradient is always computed.

        Returns:
            ``(field, field_grad)``: B [T], shape (N,), vec3, and G = dB/dx [T/m], shape (N,),
            mat33. Arrays are owned by this object and overwritten by the next call. With a far
            field, ``far_part()`` returns the far part of the same call.
        """
        if self._positions is None:
            raise RuntimeError("evaluate() needs a previous bind(positions)")
        n = self._positions.shape[0]
        if n == 0:
            return self._field, self._grad
        t0 = time.perf_counter()
        self._near(moments, want_grad)
        t0 = self._mark("near", t0)
        if self.far_field == "none":
            return self._near_field, self._near_grad
        self._cell_dipoles(moments)
        t0 = self._mark("cells", t0)
        cached = self.far_every > 1
        if self.far_field == "cells":
            self._far_direct(self._cell_capacity, want_grad or cached)
        else:
            self._far_fft()
        if cached:
            wp.launch(
                kd.store_far_cache,
                dim=n,
                inputs=[
                    self._far_due,
                    self.far_order,
                    wp.vec3i(*[int(v) for v in self._origin]),
                    wp.vec3i(*[int(v) for v in self._dims]),
                    self._run_key,
                    self._run_count,
                    self._cell_pos,
                    self._cell_field,
                    self._cell_grad,
                    self._cell_hess,
                    self._cell_d3,
                    self._particle_cell_index,
                ],
                outputs=[
                    self._cache_lattice,
                    self._cache_key,
                    self._cache_count,
                    self._cache_pos,
                    self._cache_field,
                    self._cache_grad,
                    self._cache_hess,
                    self._cache_d3,
                    self._cache_particle_cell,
                ],
                device=self.device,
            )
            cells = (self._cache_pos, self._cache_field, self._cache_grad, self._cache_hess, self._cache_d3)
        else:
            cells = (self._cell_pos, self._cell_field, self._cell_grad, self._cell_hess, self._cell_d3)
        t0 = self._mark("far", t0)
        wp.launch(
            kd.add_far_field,
            dim=n,
            inputs=[
                self._positions,
                self._particle_cell_index,
                self._near_field,
                self._near_grad,
                *cells,
                _FAR_ASSIGN[self.far_assign],
                self.far_order,
                int(cached),
                self._cell_coord,
                self._cache_lattice,
                self._cache_key,
                self._cache_count,
                self._cache_particle_cell,
            ],
            outputs=[self._field, self._grad, self._far_b, self._far_g],
            device=self.device,
        )
        self._mark("assign", t0)
        return self._field, self._grad

    def far_part(self) -> tuple[wp.array, wp.array]:
        """Far part (B_far [T], G_far [T/m]) of the last ``evaluate`` alone, per particle.

        ``field = near + far`` exactly as float32 sums (the arrays are owned by this object). With
        ``far_every > 1`` it is the reused far field on the calls that do not recompute it.
        """
        if self.far_field == "none" or self._capacity <= 0:
            raise RuntimeError("far_part() needs a far-field mode and a previous evaluate() call")
        return self._far_b, self._far_g

    def far_recomputed(self) -> bool:
        """Whether the calls since the last ``bind`` recompute the far part (reads one int back)."""
        if self.far_field == "none" or self._capacity <= 0:
            return False
        return bool(self._far_due.numpy()[0])

    def compute(self, positions: wp.array, moments: wp.array) -> tuple[wp.array, wp.array]:
        """Field and field gradient at every particle from all the other particles.

        Args:
            positions: Particle centres [m], shape (N,), dtype vec3.
            moments: Magnetic moments [A·m²], shape (N,), dtype vec3.

        Returns:
            ``(field, field_grad)``: B [T], shape (N,), vec3, and G = dB/dx [T/m], shape (N,),
            mat33. Arrays are owned by this object and overwritten by the next call.
        """
        self.bind(positions)
        return self.evaluate(moments)

    def cells(self) -> dict[str, np.ndarray]:
        """Host copy of the last call's occupied cells (far-field modes only), for diagnostics.

        Returns:
            Dict of arrays over the M occupied cells, in dense-index order: ``coord`` (M, 3)
            int, ``pos`` (M, 3) [m] virtual dipole / expansion point, ``moment`` (M, 3) [A·m²],
            ``field`` (M, 3) [T] and ``field_grad`` (M, 3, 3) [T/m] far field at ``pos``; at
            ``far_order=2`` also ``quad`` (M, 3, 3) [A·m³], the symmetric traceless first moment
            about ``pos``, and ``field_hess`` (M, 3, 3, 3) [T/m²], ``[t, c, a, d]`` =
            d²B_a/dx_c dx_d; at ``far_order=3`` also ``oct`` (M, 3, 3, 3) [A·m⁴], the
            symmetric traceless second moment, and ``field_d3`` (M, 3, 3, 3, 3) [T/m³],
            ``[t, a, c, d, e]`` = d³B_a/dx_c dx_d dx_e. Particles outside a fixed domain are not part of any cell. With
            ``far_every > 1`` the field entries are meaningful only after a recomputing call.
        """
        if self.far_field == "none" or self._capacity <= 0:
            raise RuntimeError("cells() needs a far-field mode and a previous compute() call")
        count = int(self._run_count.numpy()[0])
        keep = self._run_key.numpy()[:count] < int(np.prod(self._dims))
        self.cell_count = int(keep.sum())
        out = {
            "coord": self._cell_coord.numpy()[:count][keep],
            "pos": self._cell_pos.numpy()[:count][keep],
            "moment": self._cell_moment.numpy()[:count][keep],
            "field": self._cell_field.numpy()[:count][keep],
            "field_grad": self._cell_grad.numpy()[:count][keep],
        }
        if self.far_order >= 2:
            out["quad"] = self._cell_quad.numpy()[:count][keep]
            out["field_hess"] = self._cell_hess.numpy()[:count][keep]
        if self.far_order == 3:
            out["oct"] = _sym3_full(self._cell_oct.numpy()[:count][keep])
            out["field_d3"] = _sym4_full(self._cell_d3.numpy()[:count][keep])
        return out

    def forces(self, positions: wp.array, moments: wp.array) -> tuple[wp.array, wp.array]:
        """Force F_i = G_i^T m_i [N] and torque tau_i = m_i x B_i [N·m] on every particle.

        Args:
            positions: Particle centres [m], shape (N,), dtype vec3.
            moments: Magnetic moments [A·m²], shape (N,), dtype vec3.

        Returns:
            ``(force, torque)``, shape (N,), dtype vec3 each (owned by this object).
        """
        field, grad = self.compute(positions, moments)
        t0 = time.perf_counter()
        wp.launch(
            kd.compute_dipole_forces,
            dim=positions.shape[0],
            inputs=[moments, field, grad],
            outputs=[self._force, self._torque],
            device=self.device,
        )
        self._mark("forces", t0)
        return self._force, self._torque


# ---------------------------------------------------------------------------------------------
# FFT far field on the cell lattice
# ---------------------------------------------------------------------------------------------


def _lattice_offsets(dims, block: int = 1):
    """Cell offsets of the zero-padded (z, y, x) lattice: (padded shape, unit directions
    (3, Pz, Py, Px) in world order x, y, z, distances in cells (1 inside the block), mask of the
    offsets outside the 3x3x3 block |d|_inf <= 1)."""
    nx, ny, nz = dims
    shape = tuple(scipy.fft.next_fast_len(2 * n - 1, real=True) for n in (nz, ny, nx))
    axes_d = []
    for p, n in zip(shape, (nz, ny, nx)):
        i = np.arange(p)
        axes_d.append(np.where(i < n, i, i - p).astype(np.float64))
    dz, dy, dx = np.meshgrid(*axes_d, indexing="ij")
    d = np.stack([dx, dy, dz])
    dist = np.sqrt((d * d).sum(0))
    keep = np.abs(d).max(0) > float(block)
    safe = np.where(keep, dist, 1.0)
    return shape, d / safe, safe, keep


def _lattice_kernels(dims: tuple[int, int, int], h: float, block: int = 1) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
    """Spectra of the far-field dipole kernels on the zero-padded (z, y, x) lattice.

    Returns (padded shape, T_hat (3, 3, ...), T3_hat (3, 3, 3, ...)) with
    T_ab = k/r^3 (3 n_a n_b - delta_ab) and T3_abc = 3k/r^4 (n_a d_bc + n_b d_ac + n_c d_ab - 5 n_a n_b n_c),
    so B_a = T_ab m_b and G_ab = T3_abc m_c; both are zero on the 3x3x3 block |d|_inf <= 1.
    """
    shape, nvec, safe, keep = _lattice_offsets(dims, block)
    r = safe * h
    eye = np.eye(3)[:, :, None, None, None]
    t2 = MU0_OVER_4PI / r**3 * (3.0 * nvec[:, None] * nvec[None, :] - eye) * keep
    t3 = (
        3.0
        * MU0_OVER_4PI
        / r**4
        * (
            nvec[:, None, None] * eye[None]
            + nvec[None, :, None] * eye[:, None]
            + nvec[None, None, :] * eye[:, :, None]
            - 5.0 * nvec[:, None, None] * nvec[None, :, None] * nvec[None, None, :]
        )
        * keep
    )
    ax = (-3, -2, -1)
    return shape, scipy.fft.rfftn(t2, axes=ax), scipy.fft.rfftn(t3, axes=ax)


def _lattice_derivative_spectra(dims: tuple[int, int, int], h: float, orders=(2, 3, 4), block: int = 1) -> tuple[tuple[int, ...], dict]:
    """Spectra of the far-field kernels k d^n(1/r), n in ``orders``, on the padded lattice.

    Returns (padded shape, {sorted index tuple: spectrum}), one spectrum per distinct component
    (6 + 10 + 15 for n = 2, 3, 4 at order 2, + 21 for n = 5 at order 3; every derivative tensor
    of 1/r is fully symmetric), zero on the 3x3x3 block.
    """
    shape, nvec, safe, keep = _lattice_offsets(dims, block)
    inv_r = keep / (safe * h)
    ax = (-3, -2, -1)
    spectra = {}
    for order in orders:
        scale = MU0_OVER_4PI * inv_r ** (order + 1)
        for idx in itertools.combinations_with_replacement(range(3), order):
            spectra[idx] = scipy.fft.rfftn(scale * _inverse_power_derivative(nvec, idx), axes=ax)
    return shape, spectra


def _far_field_fft_moments(keys, moments, quads, octs, dims, h, cache, block=1):
    """``far_field_fft_lattice`` with first moments (order 2) and, given ``octs``, second moments (order 3).

    With T^(n) = k d^n(1/r) (fully symmetric), Q = ``quads`` (symmetric) and S = ``octs`` (fully
    symmetric):

    * order 2: B_a = T2_ab M_b - T3_abc Q_bc, G_ad = T3_adb M_b - T4_adbc Q_bc, H_cad = T4_acdb M_b;
    * order 3: B and G also + 1/2 T4_abcd S_bcd and + 1/2 T5_aebcd S_bcd, H_aef = T4_aefb M_b -
      T5_aefbc Q_bc, and K_aefg = T5_aefgb M_b (third derivatives of B).

    Each sum over a symmetric source index set runs over its sorted components with their number
    of permutations as weight. Order 2: 3 + 6 forward and 3 + 6 + 10 inverse FFTs, 6 + 10 + 15
    kernel spectra; order 3: 3 + 6 + 10 forward and 3 + 6 + 10 + 15 inverse, + 21 spectra.
    Returns (B, G, H) at order 2 and (B, G, H, K) at order 3.
    """
    order = 2 if octs is None else 3
    nx, ny, nz = (int(v) for v in dims)
    ck = ((nx, ny, nz), float(h), order, int(block))
    if cache is not None and ck in cache:
        shape, spec = cache[ck]
    else:
        shape, spec = _lattice_derivative_spectra((nx, ny, nz), h, orders=tuple(range(2, order + 3)), block=block)
        if cache is not None:
            cache.clear()
            cache[ck] = (shape, spec)
    t = lambda *idx: spec[tuple(sorted(idx))]  # noqa: E731
    ax = (-3, -2, -1)

    def forward(values):
        grid = np.zeros(nz * ny * nx)
        grid[keys] = values
        return scipy.fft.rfftn(grid.reshape(nz, ny, nx), s=shape, axes=ax)

    def inverse(spectrum):
        return scipy.fft.irfftn(spectrum, s=shape, axes=ax)[:nz, :ny, :nx].reshape(-1)[keys]

    mh = [forward(moments[:, b]) for b in range(3)]
    qh = {bc: _multiplicity(bc) * forward(quads[:, bc[0], bc[1]]) for bc in _SYM2}
    sh = {}
    if order == 3:
        sh = {bcd: _multiplicity(bcd) * forward(octs[:, bcd[0], bcd[1], bcd[2]]) for bcd in _SYM3}
    count = len(keys)
    field = np.zeros((count, 3))
    grad = np.zeros((count, 3, 3))
    hess = np.zeros((count, 3, 3, 3))

    def source_terms(*out, with_s=True, with_q=True):
        acc = sum(t(*out, b) * mh[b] for b in range(3))
        if with_q:
            acc = acc - sum(t(*out, *bc) * q for bc, q in qh.items())
        if with_s and sh:
            acc = acc + 0.5 * sum(t(*out, *bcd) * v for bcd, v in sh.items())
        return acc

    for a in range(3):
        field[:, a] = inverse(source_terms(a))
    for a, d in _SYM2:
        grad[:, a, d] = grad[:, d, a] = inverse(source_terms(a, d))
    for idx in _SYM3:
        v = inverse(source_terms(*idx, with_s=False, with_q=order == 3))
        for perm in set(itertools.permutations(idx)):
            hess[(slice(None),) + perm] = v
    if order == 2:
        return field, grad, hess
    d3 = np.zeros((count, 3, 3, 3, 3))
    for idx in _SYM4:
        v = inverse(source_terms(*idx, with_s=False, with_q=False))
        for perm in set(itertools.permutations(idx)):
            d3[(slice(None),) + perm] = v
    return field, grad, hess, d3


def far_field_fft_lattice(
    keys: np.ndarray,
    moments: np.ndarray,
    dims,
    h: float,
    cache: dict | None = None,
    quads: np.ndarray | None = None,
    octs: np.ndarray | None = None,
    block: int = 1,
) -> tuple[np.ndarray, ...]:
    """Far field of lattice virtual dipoles at occupied cells, by zero-padded FFT convolution.

    Args:
        keys: Occupied cells' dense indices ix + nx (iy + ny iz), shape (M,).
        moments: Cell moments [A·m²] placed at the cell centres, shape (M, 3).
        dims: Lattice size (nx, ny, nz).
        h: Cell size [m].
        cache: Optional dict that keeps kernel spectra per (dims, h) between calls.
        quads: Optional first moments [A·m³] about the lattice points, shape (M, 3, 3),
            symmetric and traceless (``far_order=2``; see ``kernels.dipole``).
        octs: Optional second moments [A·m⁴] about the lattice points, shape (M, 3, 3, 3),
            fully symmetric and traceless (``far_order=3``; needs ``quads``).
        block: Half-width of the excluded near block in cells (``near_block``).

    Returns:
        ``(field, field_grad)`` at the occupied cells' centres: (M, 3) [T] and (M, 3, 3) [T/m],
        float64, each the sum over occupied cells outside the cell's 3x3x3 block; with
        ``quads`` also ``field_hess`` (M, 3, 3, 3) [T/m²], ``[t, c, a, d]`` = d²B_a/dx_c dx_d;
        with ``octs`` also ``field_d3`` (M, 3, 3, 3, 3) [T/m³], the third derivatives of B
        (fully symmetric).
    """
    if octs is not None:
        if quads is None:
            raise ValueError("octs needs quads")
    if quads is not None:
        return _far_field_fft_moments(keys, moments, quads, octs, dims, h, cache, block)
    nx, ny, nz = (int(v) for v in dims)
    ck = ((nx, ny, nz), float(h), int(block))
    if cache is not None and ck in cache:
        shape, t2h, t3h = cache[ck]
    else:
        shape, t2h, t3h = _lattice_kernels((nx, ny, nz), h, block)
        if cache is not None:
            cache.clear()  # one lattice at a time: spectra are large and dims change rarely
            cache[ck] = (shape, t2h, t3h)
    grid = np.zeros((3, nz * ny * nx))
    grid[:, keys] = moments.T
    grid = grid.reshape(3, nz, ny, nx)
    ax = (-3, -2, -1)
    mh = scipy.fft.rfftn(grid, s=shape, axes=ax)
    b = scipy.fft.irfftn(np.einsum("ab...,b...->a...", t2h, mh), s=shape, axes=ax)[:, :nz, :ny, :nx]
    g = scipy.fft.irfftn(np.einsum("abc...,c...->ab...", t3h, mh), s=shape, axes=ax)[:, :, :nz, :ny, :nx]
    b = b.reshape(3, -1)[:, keys].T
    g = g.reshape(3, 3, -1)[:, :, keys].transpose(2, 0, 1)
    return b, g


# ---------------------------------------------------------------------------------------------
# References
# ---------------------------------------------------------------------------------------------


def dipole_fields_all_pairs(positions: wp.array, moments: wp.array) -> tuple[wp.array, wp.array, wp.array, wp.array]:
    """O(N^2) Warp reference (float32 pairs, float64 sums): field, gradient, force, torque.

    Forces and torques come from the pair functions (``dipole_pair_force`` /
    ``dipole_pair_torque``), not from G^T m, so they check that route independently.

    Returns:
        ``(field [T], field_grad [T/m], force [N], torque [N·m])``, shape (N,) each.
    """
    n = positions.shape[0]
    d = positions.device
    out = [
        wp.zeros(n, dtype=wp.vec3, device=d),
        wp.zeros(n, dtype=wp.mat33, device=d),
        wp.zeros(n, dtype=wp.vec3, device=d),
        wp.zeros(n, dtype=wp.vec3, device=d),
    ]
    wp.launch(kd.eval_dipole_all_pairs, dim=n, inputs=[positions, moments, n], outputs=out, device=d)
    return tuple(out)


def _pair_blocks(positions, rows, cutoff):
    r = positions[rows, None, :] - positions[None, :, :]  # (b, N, 3), r_ij = x_i - x_j
    dist = np.linalg.norm(r, axis=-1)
    valid = dist > 0.0
    if cutoff is not None:
        valid &= dist < cutoff
    safe = np.where(valid, dist, 1.0)
    return r / safe[..., None], safe, valid


_PAIR_BLOCK_ENTRIES = 1 << 24
"""Pairs per chunk of the O(N^2) references at the most (~30 doubles each: about 4 GB)."""


def _target_rows(n, targets, block):
    t = np.arange(n) if targets is None else np.asarray(targets, dtype=np.int64)
    # fewer rows per chunk for large N, so that a chunk's (rows x N) temporaries stay bounded
    block = max(1, min(int(block), _PAIR_BLOCK_ENTRIES // max(n, 1)))
    for s in range(0, len(t), block):
        yield slice(s, min(s + block, len(t))), t[s : s + block]


def dipole_fields_direct(
    positions: np.ndarray,
    moments: np.ndarray,
    cutoff: float | None = None,
    targets: np.ndarray | None = None,
    block: int = 128,
) -> tuple[np.ndarray, np.ndarray]:
    """Float64 numpy O(N^2) field and gradient at every particle (or ``targets``) from all others.

    Args:
        positions: (N, 3) [m].
        moments: (N, 3) [A·m²].
        cutoff: If given, only pairs with |r_ij| < cutoff [m] count.
        targets: Optional particle indices (T,) to evaluate at; default all N.
        block: Rows per chunk (memory ~ block * N * 30 doubles; fewer for large N, so that a
            chunk holds at most ``_PAIR_BLOCK_ENTRIES`` pairs).

    Returns:
        ``(field (T, 3) [T], field_grad (T, 3, 3) [T/m])``, G[i, a, b] = dB_a/dx_b.
    """
    x = np.asarray(positions, dtype=np.float64)
    m = np.asarray(moments, dtype=np.float64)
    n = x.shape[0] if targets is None else len(targets)
    field = np.zeros((n, 3))
    grad = np.zeros((n, 3, 3))
    eye = np.eye(3)
    for out, rows in _target_rows(x.shape[0], targets, block):
        nv, d, valid = _pair_blocks(x, rows, cutoff)
        mn = np.einsum("bjk,jk->bj", nv, m)
        c3 = np.where(valid, MU0_OVER_4PI / d**3, 0.0)
        field[out] = np.einsum("bj,bjk->bk", c3, 3.0 * mn[..., None] * nv - m[None])
        c4 = np.where(valid, 3.0 * MU0_OVER_4PI / d**4, 0.0)
        g = (
            nv[..., :, None] * m[None, :, None, :]
            + m[None, :, :, None] * nv[..., None, :]
            + mn[..., None, None] * eye
            - 5.0 * mn[..., None, None] * nv[..., :, None] * nv[..., None, :]
        )
        grad[out] = np.einsum("bj,bjkl->bkl", c4, g)
    return field, grad


def dipole_forces_direct(
    positions: np.ndarray,
    moments: np.ndarray,
    cutoff: float | None = None,
    targets: np.ndarray | None = None,
    block: int = 128,
) -> tuple[np.ndarray, np.ndarray]:
    """Float64 numpy O(N^2) pair-summed force and torque on every particle (or ``targets``).

    The force is the closed-form pair force (not G^T m):
    F_ij = 3k/r^4 [(m_i·n) m_j + (m_j·n) m_i + (m_i·m_j) n - 5 (m_i·n)(m_j·n) n], n = r_ij/|r_ij|.

    Args: as :func:`dipole_fields_direct`.

    Returns:
        ``(force (T, 3) [N], torque (T, 3) [N·m])``.
    """
    x = np.asarray(positions, dtype=np.float64)
    m = np.asarray(moments, dtype=np.float64)
    n = x.shape[0] if targets is None else len(targets)
    force = np.zeros((n, 3))
    torque = np.zeros((n, 3))
    for out, rows in _target_rows(x.shape[0], targets, block):
        nv, d, valid = _pair_blocks(x, rows, cutoff)
        mi = m[rows][:, None, :]
        a = np.einsum("bjk,bk->bj", nv, m[rows])
        b = np.einsum("bjk,jk->bj", nv, m)
        mimj = m[rows] @ m.T
        c4 = np.where(valid, 3.0 * MU0_OVER_4PI / d**4, 0.0)
        f = a[..., None] * m[None] + b[..., None] * mi + (mimj - 5.0 * a * b)[..., None] * nv
        force[out] = np.einsum("bj,bjk->bk", c4, f)
        c3 = np.where(valid, MU0_OVER_4PI / d**3, 0.0)
        bfield = np.einsum("bj,bjk->bk", c3, 3.0 * b[..., None] * nv - m[None])
        torque[out] = np.cross(m[rows], bfield)
    return force, torque


def sample_plate_layer(
    particle_count: int, spacing: float, rng: np.random.Generator, moment: float = 1.0e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Plate-like test layer: jittered square lattice in a thin slab, moments along a smooth field.

    Particles sit on a square lattice of pitch ``spacing`` [m] in x, y, jittered by up to
    +-0.3 spacing (so no two are closer than 0.4 spacing in plane), with z uniform in
    [0, 0.2 spacing]. Moments [A·m²] have magnitude ``moment`` +-20 % and follow a smoothly
    tilting direction (up to ~35 degrees from +z), plus 5 % isotropic noise: the state of
    filings magnetised by a smooth external field.

    Returns:
        ``(positions (N, 3) [m], moments (N, 3) [A·m²])``, float64.
    """
    n = int(particle_count)
    k = int(np.ceil(np.sqrt(n)))
    ij = np.stack(np.meshgrid(np.arange(k), np.arange(k), indexing="ij"), -1).reshape(-1, 2)[:n].astype(np.float64)
    xy = (ij + 0.5 + rng.uniform(-0.3, 0.3, (n, 2))) * spacing
    x = np.column_stack([xy, rng.uniform(0.0, 0.2 * spacing, n)])
    size = k * spacing
    tilt = 0.6 * np.sin(2.0 * np.pi * x[:, 0] / size) * np.cos(np.pi * x[:, 1] / size)
    azim = np.pi * x[:, 1] / size
    u = np.column_stack([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), np.cos(tilt)])
    m = moment * (u * rng.uniform(0.8, 1.2, n)[:, None] + 0.05 * rng.normal(size=(n, 3)))
    return x, m
