"""Particle order in memory: sort the particles along a Z-order curve of the plate's cells.

Strewing numbers the filings along this curve (:func:`zorder_permutation`), so a run starts
with spatial neighbours near in memory; as they move, or where particles come in another order
(``Simulation.from_arrays``), a neighbour loop reads scattered addresses. :class:`ParticleOrder` sorts the particles by the Morton key of
their plate cell every ``simulation.sort_every`` steps and permutes every per-particle array
with them, so that spatial neighbours are memory neighbours. What it permutes is declared, not
guessed: the model's and the state's per-particle arrays, the mass scaling's, and each stage's
``particle_arrays()`` (arrays whose first axis is the particle) and ``particle_index_arrays()``
(lists of particle indices, renamed to the new indices). ``state.particle_id`` travels with
the particles: snapshots, frames and checkpoints are written in id order, and a checkpoint
stores the order (``solver/particle_order``) so that a resumed run repeats bit for bit.

Sorting changes the order of the floating-point sums over neighbours, so a sorted run is not
bit-identical to an unsorted one; it is deterministic (the same scene, seed and device give the
same trajectory: the sort is stable and runs at fixed steps).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import reorder as kre

__all__ = ["ParticleOrder", "MAX_CELLS", "zorder_permutation"]

MAX_CELLS = 1 << 15
"""Cells per plate axis of the sort key (15 bits each keep the Morton key a positive int32)."""


def _spread_bits_16(v: np.ndarray) -> np.ndarray:
    x = v.astype(np.int64) & 0x0000FFFF
    x = (x | (x << 8)) & 0x00FF00FF
    x = (x | (x << 4)) & 0x0F0F0F0F
    x = (x | (x << 2)) & 0x33333333
    x = (x | (x << 1)) & 0x55555555
    return x


def zorder_permutation(positions: np.ndarray, plate_size, cell: float) -> np.ndarray:
    """The stable order of ``positions`` (N, 3) along the Z-order curve of the plate's cells of
    edge ``cell`` (the cells and key of :class:`ParticleOrder`, computed on the host):
    ``positions[perm]`` lists spatial neighbours next to each other."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    w, h = (float(v) for v in plate_size)
    extent = max(w, h)
    cells = int(min(MAX_CELLS, max(1, np.ceil(extent / max(cell, 1e-12)))))
    inv = cells / extent
    cx = np.clip(np.floor((p[:, 0] + 0.5 * w) * inv), 0, cells - 1).astype(np.int64)
    cy = np.clip(np.floor((p[:, 1] + 0.5 * h) * inv), 0, cells - 1).astype(np.int64)
    key = _spread_bits_16(cx) | (_spread_bits_16(cy) << 1)
    return np.argsort(key, kind="stable")


class ParticleOrder:
    """Sorts and permutes all per-particle arrays of a solver's model, state and stages.

    Args:
        model: the :class:`~warpmag.model.Model`.
        state: the :class:`~warpmag.state.State` whose particles are sorted.
        holders: the solver's stages and mass scaling (anything with ``particle_arrays`` /
            ``particle_index_arrays``).
        cell: edge of the sort key's cells [m] (the contact stage's cell: two largest semi-axes).
    """

    def __init__(self, model, state, holders, cell: float):
        n = model.particle_count
        dev = model.device
        self.model, self.state, self.holders = model, state, list(holders)
        self.device = dev
        w, h = (float(s) for s in model.scene.plate.size)
        extent = max(w, h)
        self.cells = int(min(MAX_CELLS, max(1, np.ceil(extent / max(cell, 1e-12)))))
        self.inv_cell = self.cells / extent
        self.lo = wp.vec2(-0.5 * w, -0.5 * h)
        self._keys = wp.zeros(2 * n, dtype=wp.int32, device=dev)  # radix sort needs 2n
        self._values = wp.zeros(2 * n, dtype=wp.int32, device=dev)
        self._inverse = wp.zeros(n, dtype=wp.int32, device=dev)
        self._scratch: dict = {}
        self.sorts = 0
        """Sorts applied so far."""

    def arrays(self) -> tuple[list[wp.array], list[wp.array]]:
        """(per-particle arrays, per-particle index lists) to permute together, each once."""
        m, s = self.model, self.state
        per = [m.particle_axes, m.particle_volume, m.particle_mass, m.particle_inv_mass, m.particle_inertia]
        per += [s.particle_pos, s.particle_quat, s.particle_vel, s.particle_omega, s.particle_moment, s.particle_id]
        idx = []
        for h in self.holders:
            per += list(getattr(h, "particle_arrays", dict)().values())
            idx += list(getattr(h, "particle_index_arrays", dict)().values())
        seen, unique = set(), []
        for a in per + idx:
            if a.ptr not in seen:
                seen.add(a.ptr)
                unique.append(a)
        return [a for a in unique if not any(a is b for b in idx)], idx

    def _tmp(self, a: wp.array) -> wp.array:
        key = (a.dtype, a.shape)
        if key not in self._scratch:
            self._scratch[key] = wp.empty(a.shape, dtype=a.dtype, device=self.device)
        return self._scratch[key]

    def sort(self):
        """Sort the particles by cell now (device launches only)."""
        n = self.model.particle_count
        if n < 2:
            return
        wp.launch(kre.morton_keys, dim=n, inputs=[self.state.particle_pos, self.lo, self.inv_cell, self.cells], outputs=[self._keys, self._values], device=self.device)
        wp.utils.radix_sort_pairs(self._keys, self._values, n)
        self._apply(self._values[:n])
        self.sorts += 1

    def permute(self, perm: np.ndarray):
        """Apply a given permutation: new index k holds the particle at old index ``perm[k]``."""
        perm = np.asarray(perm, dtype=np.int32)
        n = self.model.particle_count
        if perm.shape != (n,) or not np.array_equal(np.sort(perm), np.arange(n)):
            raise ValueError(f"particle order: not a permutation of {n} particles")
        self._apply(wp.array(perm, dtype=wp.int32, device=self.device))

    def _apply(self, perm: wp.array):
        n = self.model.particle_count
        wp.launch(kre.invert_permutation, dim=n, inputs=[perm], outputs=[self._inverse], device=self.device)
        per, idx = self.arrays()
        for a in per + idx:
            tmp = self._tmp(a)
            if a.ndim == 1:
                wp.launch(kre.gather, dim=n, inputs=[a, perm], outputs=[tmp], device=self.device)
            else:
                wp.launch(kre.gather_rows, dim=a.shape, inputs=[a, perm], outputs=[tmp], device=self.device)
            wp.copy(a, tmp)
        for a in idx:
            wp.launch(kre.remap_index_rows, dim=a.shape, inputs=[self._inverse], outputs=[a], device=self.device)
