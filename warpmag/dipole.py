"""Host API for particle-particle dipole interactions (Klein & Ertl sec. 3.3, eq. 4).

The field at particle i from all other particles is split into

* a **near field**, the exact pair sum over Omega_i (the particles of the 3x3x3 block of cells of
  size ``cell_size`` around i's cell, gathered with a ``wp.HashGrid``), and
* a **far field** from one virtual dipole per occupied cell (sum of the cell's moments), summed
  over the occupied cells outside i's block, either directly (``"cells"``, O(M^2) in the number
  M of occupied cells) or by an FFT convolution on the cell lattice (``"fft"``, O(P log P) in
  the padded lattice size P, Warp tile FFTs on the device: ``warpmag.lattice_fft``; the float64
  host convolution ``warpmag.reference.far_field_fft.far_field_fft_lattice`` is its reference). ``far_order=2`` adds each cell's
  first moment and a second-order Taylor step to the particles, ``far_order=3`` also the
  second moment and a third-order step; ``far_every=k`` recomputes the
  far part on every k-th ``bind`` only and reuses it in between.

See ``warpmag.kernels.dipole`` for the formulas and sign conventions,
``warpmag.kernels.far_field`` for the far field's orders, and ``docs/design/dipole.md`` for
the measured errors.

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

import time

import numpy as np
import warp as wp

from warpmag.kernels import dipole as kd
from warpmag.kernels import far_field as kf
from warpmag.kernels import near_field as knf
from warpmag.multipoles import _sym3_full, _sym4_full

FAR_FIELD_MODES = ("none", "cells", "fft")
_UNSET = object()  # a field of an evaluator struct not yet set (DipoleInteractions.evaluator_params)
FAR_ORDERS = (1, 2, 3)
_CELL_SOURCES = {"moment": 0, "centroid": 1, "lattice": 2}
_FAR_ASSIGN = {"constant": 0, "taylor": 1}
_GRID_CELLS_MAX = 1 << 23  # hash-grid cells (8 bytes each) of the near-field grid
_QUERY_PAD = 1.0e-3  # query radius = h (near_block + pad): covers the block despite float32 rounding


def _struct_of(cls, **fields):
    """An instance of the Warp struct ``cls`` holding ``fields`` (built when its arrays are
    allocated: filling a struct costs about what a launch costs on the host)."""
    s = cls()
    for k, v in fields.items():
        setattr(s, k, v)
    return s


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
            far-field modes. See ``warpmag.kernels.far_field``.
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
        field then comes from charge pairs +-|m|/(2|d|) at x +- d (``kernels.near_field.near_field_charge``)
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
        the field at R_i + R_j (see ``kernels.near_field.DipoleFieldParams``). ``None``: exact point dipoles."""
        # inv_h exactly as wp.HashGrid computes it (1.0f / float(h)), so cell coordinates agree
        self._inv_h = float(np.float32(1.0) / np.float32(self.cell_size))
        self._grid = None
        self._grid_dims = None
        self._evaluator_params = {}  # struct class -> (instance, its fields), see evaluator_params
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
        the device (``kernels.far_field.advance_far_clock``), and the skipped work is gated inside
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
            self._cache_d3 = wp.zeros(c if self.far_order == 3 else 1, dtype=kf.vec15f, device=d)
            self._cache_particle_cell = wp.full(c, -1, dtype=wp.int32, device=d)
            self._cache_fields = _struct_of(kf.CellFields, pos=self._cache_pos, field=self._cache_field, grad=self._cache_grad, hess=self._cache_hess, d3=self._cache_d3)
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
        self._cell_oct = wp.zeros(m3, dtype=kf.vec10f, device=d)
        self._cell_oct_raw = wp.zeros((m3 if self.cell_source == "lattice" else 1, 3), dtype=wp.mat33, device=d)
        self._cell_d3 = wp.zeros(m3, dtype=kf.vec15f, device=d)
        self._sources = _struct_of(kf.CellSources, moment=self._cell_moment, quad=self._cell_quad, oct=self._cell_oct)
        self._fields = _struct_of(kf.CellFields, pos=self._cell_pos, field=self._cell_field, grad=self._cell_grad, hess=self._cell_hess, d3=self._cell_d3)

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
            kf.compute_particle_cells,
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
        """Near field and |Omega_i| of every particle (``kernels.near_field``: point dipoles, or
        charge pairs with ``charge_offsets``)."""
        positions = self._positions
        out = {"field_out": self._near_field, "field_grad_out": self._near_grad, "neighbor_count_out": self.neighbor_count}
        if self.charge_offsets is not None:
            kernel, rule = knf.near_field_charge, kd.NEAR_RULE_BLOCK
            p = self.evaluator_params(knf.ChargeFieldParams, moment=moments, offset=self.charge_offsets, smear=self._smear(), want_grad=int(want_grad), **out)
        else:
            kernel, rule = knf.near_field_dipole, kd.NEAR_RULE_BLOCK if self.cutoff is None else kd.NEAR_RULE_SPHERE
            radius = self.softening_radius if self.softening_radius is not None else self._zero_radius
            p = self.evaluator_params(
                knf.DipoleFieldParams, moment=moments, radius=radius, softening=int(self.softening_radius is not None), want_grad=int(want_grad), **out
            )
        wp.launch(
            kernel,
            dim=positions.shape[0],
            inputs=[self._grid.id, self.query_radius, self._inv_h, self.near_block, rule, float(self.cutoff or 0.0), positions, p],
            device=self.device,
        )

    def evaluator_params(self, cls, **fields):
        """The instance of ``cls`` (a near-field evaluator's struct, ``kernels.near_field``) that
        holds ``fields``: one instance per struct, refilled only where a field changed (an array
        by identity, a flag by value), since filling a whole struct costs about what a launch
        costs on the host (~15 us). A launch copies the struct, so refilling after it is safe."""
        if cls not in self._evaluator_params:
            self._evaluator_params[cls] = (cls(), {})
        p, held = self._evaluator_params[cls]
        for k, v in fields.items():
            h = held.get(k, _UNSET)
            if not (v is h or (h is not _UNSET and not isinstance(v, wp.array) and v == h)):
                setattr(p, k, v)
                held[k] = v  # also keeps the array alive while the struct points at it
        return p

    def _sort_cells(self):
        """Sort particles by dense cell key and find the runs (positions only, once per bind)."""
        n = self._positions.shape[0]
        self._check_lattice(self._dims)
        o = wp.vec3i(*[int(v) for v in self._origin])
        nd = wp.vec3i(*[int(v) for v in self._dims])
        wp.launch(
            kf.compute_cell_keys,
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
            kf.compute_cell_dipoles,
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
                kf.compute_lattice_offset,
                dim=1,
                inputs=[self._run_key, self._run_length, self._cell_offset, self._run_count, int(np.prod(self._dims))],
                outputs=[self._lattice_offset],
                device=self.device,
            )
            wp.launch(
                kf.compute_lattice_cell_pos,
                dim=self._cell_capacity,
                inputs=[self._cell_coord, self._run_count, self._lattice_offset, self.cell_size, self.far_order, self._cell_moment, self._cell_oct_raw],
                outputs=[self._cell_pos, self._cell_quad, self._cell_oct],
                device=self.device,
            )

    def _far_direct(self, n: int, want_grad: bool):
        """Direct far field of the occupied cells (``kernels.far_field``, the kernel of this
        ``far_order``; ``want_grad`` counts at order 1 only)."""
        wp.launch(
            kf.FAR_CELLS_DIRECT[self.far_order],
            dim=n,
            inputs=[self._cell_coord, self._sources, self._run_count, int(want_grad), self._far_due, self.near_block],
            outputs=[self._fields],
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
        lf.run(self._run_key, self._run_count, self._far_due, self._cell_capacity, self._sources, self._fields)

    # ------------------------------------------------------------------ public
    @property
    def grid(self) -> wp.HashGrid | None:
        """The near field's hash grid (cells of ``cell_size``), as last built; ``None`` before
        the first :meth:`reserve` or :meth:`bind`. The contact stage queries it too
        (``ContactStage.share_grid``)."""
        return self._grid

    def build_grid(self, positions: wp.array):
        """Bin ``positions`` and build the hash grid only (no cell sort, no far-field clock):
        what a sharer of the grid needs when it runs outside a step (``ContactStage``'s sizing
        pass). ``positions`` must be the array the next :meth:`bind` gets."""
        n = positions.shape[0]
        self.reserve(n)
        if n:
            self._bin_particles(positions)
            self._build_grid(positions, self._dims)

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
                wp.launch(kf.advance_far_clock, dim=1, inputs=[self.far_every], outputs=[self._far_clock, self._far_due], device=self.device)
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
                kf.store_far_cache,
                dim=n,
                inputs=[
                    self._far_due,
                    self.far_order,
                    wp.vec3i(*[int(v) for v in self._origin]),
                    wp.vec3i(*[int(v) for v in self._dims]),
                    self._run_key,
                    self._run_count,
                    self._fields,
                    self._particle_cell_index,
                ],
                outputs=[self._cache_lattice, self._cache_key, self._cache_count, self._cache_fields, self._cache_particle_cell],
                device=self.device,
            )
        cells = self._cache_fields if cached else self._fields
        t0 = self._mark("far", t0)
        wp.launch(
            kf.add_far_field,
            dim=n,
            inputs=[
                self._positions,
                self._particle_cell_index,
                self._near_field,
                self._near_grad,
                cells,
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
