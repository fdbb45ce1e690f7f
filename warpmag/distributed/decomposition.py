"""The plate's cells split into K rectangles, one per rank, by recursive coordinate bisection.

Space is cut into columns of square cells of edge ``cell`` [m] in the plate's plane (the plate's
thin z direction is never split). A particle belongs to the column that holds its centre, as the
kernels bin it (``floor(x * inv_cell)`` in float32, ``kernels.dipole.dipole_cell_coord``), so a
column's particles are the near-field lattice's particles of those cells. Particles beyond the
plate's columns (fallen off its edge) count to the nearest edge column.

Each rank owns the particles of its rectangle and needs as ghosts the particles of the columns
within ``ghost_cells`` of it (a Chebyshev distance in columns); a full exchange gives it those
within ``ghost_cells + skin``, so that particles may move about a skin's width before a rank
needs one it does not hold (``warpmag.distributed.ghosts``). The rectangles come from
recursive coordinate bisection of a per-column cost (particles, or what the step measured):
every split runs along the longer side, on a column boundary, where the cumulative cost reaches
the share of the ranks on that side. All ranks compute the same rectangles from the same
integer histogram, so the partition needs no communication beyond that histogram.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = ["Decomposition", "DecompositionError", "bisect"]


class DecompositionError(ValueError):
    """K ranks cannot be given a part of the plate each (more ranks than columns)."""


@dataclass(frozen=True)
class Decomposition:
    """K rectangles ``[x0, x1) x [y0, y1)`` in column indices that tile the plate's columns.

    Attributes:
        cell: column edge [m].
        origin: (cx, cy) index of the first column (``floor(-size/2 / cell)``).
        shape: (nx, ny) columns over the plate.
        rects: (K, 4) int64 rows ``x0, x1, y0, y1`` relative to ``origin``.
        ghost_cells: columns around a rectangle whose particles a rank needs as ghosts.
        skin: columns beyond those whose particles a full exchange sends it too.
    """

    cell: float
    origin: tuple[int, int]
    shape: tuple[int, int]
    rects: np.ndarray
    ghost_cells: int
    skin: int = 0

    @classmethod
    def for_plate(cls, plate_size, cell: float, ranks: int, ghost_cells: int, weights: np.ndarray | None = None, skin: int = 0) -> "Decomposition":
        """The plate ``plate_size`` (w, h) [m] in columns of ``cell`` [m], cut for ``ranks``
        ranks by the per-column ``weights`` ((nx, ny); default uniform)."""
        if cell <= 0.0:
            raise DecompositionError(f"decomposition: column edge must be > 0, got {cell}")
        inv = np.float32(1.0) / np.float32(cell)  # as the kernels' inv_h
        lo = np.floor(np.float32(-0.5 * plate_size[0]) * inv), np.floor(np.float32(-0.5 * plate_size[1]) * inv)
        hi = np.floor(np.float32(0.5 * plate_size[0]) * inv), np.floor(np.float32(0.5 * plate_size[1]) * inv)
        origin = (int(lo[0]), int(lo[1]))
        shape = (int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1)
        if weights is None:
            weights = np.ones(shape, dtype=np.int64)
        return cls(float(cell), origin, shape, bisect(np.asarray(weights), ranks), int(ghost_cells), int(skin))

    def rebalanced(self, weights: np.ndarray) -> "Decomposition":
        """The same columns cut anew for the per-column ``weights`` (nx, ny)."""
        return Decomposition(self.cell, self.origin, self.shape, bisect(np.asarray(weights), len(self.rects)), self.ghost_cells, self.skin)

    @property
    def ranks(self) -> int:
        return len(self.rects)

    def columns(self, positions: np.ndarray) -> np.ndarray:
        """(N, 2) column of each position (N, 3) [m] relative to ``origin``, clamped to the plate's
        columns, computed as the kernels bin it (float32 ``floor(x * inv_cell)``)."""
        inv = np.float32(1.0) / np.float32(self.cell)
        p = np.asarray(positions, dtype=np.float32).reshape(-1, 3)
        # clamped before the conversion to int, as kernels/exchange.py does: a position far off
        # the plate lands in the nearest edge column, not wherever an int64 overflow sends it;
        # one that is not finite in column 0
        with np.errstate(invalid="ignore", over="ignore"):
            f = np.floor(p[:, :2] * inv).astype(np.float64) - np.asarray(self.origin, dtype=np.float64)
        f = np.where(np.isnan(f), 0.0, f)
        c = np.empty(f.shape, dtype=np.int64)
        c[:, 0] = np.clip(f[:, 0], 0, self.shape[0] - 1)
        c[:, 1] = np.clip(f[:, 1], 0, self.shape[1] - 1)
        return c

    @functools.cached_property
    def _owner_map(self) -> np.ndarray:
        out = np.full(self.shape, -1, dtype=np.int32)
        for r, (x0, x1, y0, y1) in enumerate(self.rects):
            out[x0:x1, y0:y1] = r
        out.setflags(write=False)
        return out

    def owner_map(self) -> np.ndarray:
        """(nx, ny) int32, read-only: the rank that owns each column (built once per partition)."""
        return self._owner_map

    def owners(self, cols: np.ndarray) -> np.ndarray:
        """The owning rank of each column (N, 2)."""
        return self.owner_map()[cols[:, 0], cols[:, 1]]

    def holds(self, rank: int, cols: np.ndarray) -> np.ndarray:
        """Boolean (N,): the columns whose particles a full exchange gives rank ``rank`` (its
        own, and its ghosts' within ``ghost_cells + skin``)."""
        return self._within(rank, cols, self.ghost_cells + self.skin)

    def needs(self, rank: int, cols: np.ndarray) -> np.ndarray:
        """Boolean (N,): the columns whose particles rank ``rank`` needs for a step (its own,
        and its ghosts' within ``ghost_cells``)."""
        return self._within(rank, cols, self.ghost_cells)

    def _within(self, rank: int, cols: np.ndarray, g: int) -> np.ndarray:
        x0, x1, y0, y1 = self.rects[rank]
        return (cols[:, 0] >= x0 - g) & (cols[:, 0] < x1 + g) & (cols[:, 1] >= y0 - g) & (cols[:, 1] < y1 + g)

    def histogram(self, cols: np.ndarray, cost: np.ndarray | None = None) -> np.ndarray:
        """(nx, ny) sum of ``cost`` (default 1 per particle) per column."""
        w = np.ones(len(cols)) if cost is None else np.asarray(cost, dtype=np.float64)
        h = np.zeros(self.shape, dtype=np.float64)
        np.add.at(h, (cols[:, 0], cols[:, 1]), w)
        return h

    def imbalance(self, weights: np.ndarray) -> float:
        """max / mean of the ranks' summed ``weights`` (1: perfectly balanced)."""
        loads = np.array([weights[x0:x1, y0:y1].sum() for x0, x1, y0, y1 in self.rects])
        mean = loads.mean()
        return float(loads.max() / mean) if mean > 0 else 1.0


def bisect(weights: np.ndarray, parts: int) -> np.ndarray:
    """Recursive coordinate bisection of a (nx, ny) cost grid into ``parts`` rectangles.

    Each split runs across the longer side of the rectangle, on the column boundary where the
    cumulative cost comes closest to the share ``k / parts`` of the ranks on the low side
    (k = parts // 2), keeping at least k and parts - k columns on either side. Zero cost counts
    as a small cost (1e-9 of the mean) so that empty regions are still split evenly.

    Returns (parts, 4) int64 rows ``x0, x1, y0, y1``.

    Raises:
        DecompositionError: fewer columns than ``parts`` along every way of cutting.
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2:
        raise DecompositionError(f"decomposition: weights must be 2-D (columns x, y), got shape {w.shape}")
    nx, ny = w.shape
    if parts < 1:
        raise DecompositionError(f"decomposition: ranks must be >= 1, got {parts}")
    if parts > nx * ny:
        raise DecompositionError(
            f"decomposition: {parts} ranks but the plate has only {nx} x {ny} = {nx * ny} columns of the near-field cell; "
            f"use at most {nx * ny} ranks (or a larger plate)"
        )
    mean = w.sum() / max(w.size, 1)
    w = w + (1e-9 * mean if mean > 0 else 1.0)
    out: list[tuple[int, int, int, int]] = []

    def split(x0, x1, y0, y1, k):
        if k == 1:
            out.append((x0, x1, y0, y1))
            return
        lo_parts = k // 2
        sx, sy = x1 - x0, y1 - y0
        # along the longer side where it has room for both halves' ranks (at least one column each)
        axes = [0, 1] if sx >= sy else [1, 0]
        for axis in axes:
            length = sx if axis == 0 else sy
            other = sy if axis == 0 else sx
            need_lo = -(-lo_parts // other)  # columns needed on each side for its ranks
            need_hi = -(-(k - lo_parts) // other)
            if need_lo + need_hi > length:
                continue
            sub = w[x0:x1, y0:y1]
            profile = sub.sum(axis=1 - axis)
            cum = np.cumsum(profile)
            target = cum[-1] * lo_parts / k
            cuts = np.arange(need_lo, length - need_hi + 1)
            cut = int(cuts[np.argmin(np.abs(cum[cuts - 1] - target))])
            if axis == 0:
                split(x0, x0 + cut, y0, y1, lo_parts)
                split(x0 + cut, x1, y0, y1, k - lo_parts)
            else:
                split(x0, x1, y0, y0 + cut, lo_parts)
                split(x0, x1, y0 + cut, y1, k - lo_parts)
            return
        raise DecompositionError(f"decomposition: a {sx} x {sy}-column part cannot be cut for {k} ranks; use fewer ranks")

    split(0, nx, 0, ny, parts)
    return np.asarray(out, dtype=np.int64).reshape(parts, 4)
