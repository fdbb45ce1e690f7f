"""The far field across ranks: every rank gets the whole plate's occupied cells, each filled by one rank.

A rank's particles (owned and ghosts) occupy cells of the far-field lattice; the cells of its own
columns hold exactly its owned particles (the columns are the lattice's cells in the plate's
plane, and a particle is owned by the rank of its column), so the per-cell sums it computes for
them (``kernels.far_field.compute_cell_dipoles``: moment, first and second moments, offsets, in id
order) are the single-rank run's. :class:`CellExchange` gathers those own cells from every rank,
sorts them by lattice key, and puts them in place of the rank's own occupied-cell list, with
each particle's index into it; the global offset, the far field (``"cells"`` or ``"fft"``) and
its Taylor step to the particles then run on every rank over the same cells in the same order
as in a single-rank run. The lattice's cell records are small (about 100 bytes per occupied
cell at order 1, 250 at order 3): one all-gather per evaluation.
"""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["CellExchange", "cell_arrays"]



class CellExchange:
    """Installed as ``DipoleInteractions.cell_exchange`` on every rank of a distributed run.

    Args:
        comm: the communicator.
        owner_of_column: (nx, ny) rank of each column (``Decomposition.owner_map()``).
        column_origin: (cx, cy) lattice index of column (0, 0).
    """

    def __init__(self, comm, owner_of_column: np.ndarray, column_origin):
        self.comm = comm
        self.rank = comm.Get_rank()
        self.owner = owner_of_column
        self.origin = np.asarray(column_origin, dtype=np.int64)
        self._saved = None  # (interactions, bind count, its cell runs) of the last bind
        self.calls = 0
        self.bytes = 0
        """Bytes of cell records this rank sent so far."""

    def take_part(self, calls: int):
        """What a rank without particles does in place of ``calls`` evaluations: its empty share."""
        for _ in range(calls):
            self.comm.allgather(({}, 0))
            self.calls += 1

    RUNS = ("_run_key", "_run_length", "_run_start", "_run_count")
    """The cell runs that ``bind`` leaves (``merge`` overwrites three of them)."""

    def restore(self, d):
        """Before a call's per-cell sums: the runs of this bind, saved at its first call."""
        if d._positions is None or d._positions.shape[0] == 0:
            return
        saved = self._saved
        if saved is None or saved[0] is not d or saved[1] != d.binds:
            self._saved = (d, d.binds, {k: wp.clone(getattr(d, k)) for k in self.RUNS})
            return
        for k, a in saved[2].items():
            wp.copy(getattr(d, k), a)

    def merge(self, d):
        count = int(d._run_count.numpy()[0]) if d._positions is not None and d._positions.shape[0] else 0
        dims = np.asarray(d._dims, dtype=np.int64)
        end = int(np.prod(dims))
        local = {}
        if count:
            for name in cell_arrays(d):
                local[name] = getattr(d, name).numpy()[:count].copy()
        keys = local.get("_run_key", np.zeros(0, dtype=np.int32)).astype(np.int64)
        inside = keys < end
        ix = keys % dims[0] + int(d._origin[0]) - self.origin[0]
        iy = (keys // dims[0]) % dims[1] + int(d._origin[1]) - self.origin[1]
        nx, ny = self.owner.shape
        ok = inside & (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        mine = np.zeros(len(keys), dtype=bool)
        mine[ok] = self.owner[ix[ok], iy[ok]] == self.rank
        part = {k: v[mine] for k, v in local.items()}
        outside = int(local["_run_length"][~inside].sum()) if count else 0
        self.bytes += sum(v.nbytes for v in part.values())
        parts = self.comm.allgather((part, outside))
        self.calls += 1
        if d._positions is None or d._positions.shape[0] == 0:
            return  # a rank without particles only takes part
        names = cell_arrays(d)
        merged = {k: np.concatenate([p[k] for p, _ in parts if k in p]) for k in names}
        order = np.argsort(merged["_run_key"], kind="stable")
        merged = {k: v[order] for k, v in merged.items()}
        total_outside = sum(o for _, o in parts)
        m = len(merged["_run_key"])
        if total_outside:
            # the run of particles outside the lattice, last (its key is the largest), as the
            # single-rank run has it: no moment, no cell
            sentinel = local_sentinel(d, local, inside)
            for k in names:
                merged[k] = np.concatenate([merged[k], sentinel[k]])
            merged["_run_length"][-1] = total_outside
        m_all = m + (1 if total_outside else 0)
        d.reserve_cells(m_all)
        for k, v in merged.items():  # the first m_all cells; the rest of each array is not read
            arr = getattr(d, k)
            arr[:m_all].assign(wp.array(np.ascontiguousarray(v), dtype=arr.dtype, device=arr.device))
        d._run_count.assign(np.array([m_all], dtype=np.int32))
        # each particle's index into the merged list (its own run's key found there)
        n = d._positions.shape[0]
        idx = d._particle_cell_index.numpy()[:n].copy()
        has = idx >= 0
        if has.any():
            idx[has] = np.searchsorted(merged["_run_key"][:m], keys[idx[has]])
            d._particle_cell_index[:n].assign(wp.array(idx, dtype=wp.int32, device=d.device))


def cell_arrays(d) -> list[str]:
    """The per-cell arrays of ``d``'s far-field order and cell source (the others are
    placeholders)."""
    names = ["_run_key", "_run_length", "_cell_coord", "_cell_pos", "_cell_offset", "_cell_moment"]
    if d.far_order >= 2:
        names.append("_cell_quad")
    if d.far_order == 3:
        names.append("_cell_oct")
        if d.cell_source == "lattice":
            names.append("_cell_oct_raw")
    return names


def local_sentinel(d, local: dict, inside: np.ndarray) -> dict:
    """The outside-the-lattice run's records: this rank's when it has one, else zeros with the
    sentinel key (``compute_cell_dipoles`` writes zeros and ``CELL_COORD_NONE`` for it)."""
    if len(inside) and (~inside).any():
        j = int(np.nonzero(~inside)[0][0])
        return {k: v[j : j + 1] for k, v in local.items()}
    from ..kernels import far_field as kf

    end = int(np.prod(np.asarray(d._dims, dtype=np.int64)))
    out = {}
    for k in cell_arrays(d):
        arr = getattr(d, k)
        z = np.zeros((1, *arr.numpy().shape[1:]), dtype=arr.numpy().dtype)
        if k == "_run_key":
            z[0] = end
        if k == "_cell_coord":
            z[0] = int(kf.CELL_COORD_NONE)
        out[k] = z
    return out
