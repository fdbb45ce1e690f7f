"""The ghost refresh: the steps of a distributed run on which no rank needs a particle it does not hold.

A full exchange (``warpmag.distributed.exchange``) moves every held particle's records through the
host and builds or reloads the local problem from them. It gives each rank the particles of its
rectangle grown by the ghost width plus a skin (``Decomposition.holds``), while a step needs only
those within the ghost width (``Decomposition.needs``). Until a particle moves to where a rank
needs it that does not hold it, every rank already holds what its steps need, in the right (id)
order, and its owned particles' values are those its last step computed; only the ghosts' values
are stale. :class:`GhostPlan`, made at a full exchange, refreshes them in place:

1. each rank tests its owned particles on the device (``count_membership_changes``): is one needed
   by a rank that does not hold it (it was beyond that rank's skin at the exchange), and has one
   entered another rank's rectangle? The ranks add the counts in one all-reduce; a needed
   particle missing anywhere sends every rank through a full exchange instead;
2. otherwise each rank packs, on the device, the rows of its owned particles for the ranks that
   hold them (every field the solver carries, index fields as global ids), one ``Alltoallv`` of
   counts fixed by the plan carries them, and the receivers unpack them into their ghosts' rows;
3. where a particle entered another rank's rectangle, its new owner already holds it (the new
   owner's rectangle lies within what it needs) and has just received its old owner's values:
   every rank takes the owners of its held particles from their columns now, and the plan's
   lists follow (:meth:`GhostPlan.follow_owners`). Ownership is a flag: nothing else moves.

The result is the full exchange's, bit for bit: the same particles' steps over a superset of the
particles they read, in the same order (a particle held beyond the ghost width is one a step
reads past, as the single-rank run, which holds all of them, does); the owned particles' values
untouched (the full exchange sends them through the host and back unchanged), the ghosts' values
their owners'. What crosses per step is the ghosts' rows and two integers, instead of every held
particle's records to the host and back.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpmag.kernels import exchange as kx

from .local import LocalProblem, particle_fields

__all__ = ["GhostPlan"]


def _words(arr: wp.array) -> int:
    """32-bit words per particle of a per-particle array."""
    nbytes = wp.types.type_size_in_bytes(arr.dtype) * int(np.prod(arr.shape[1:], dtype=np.int64))
    if nbytes % 4:
        raise TypeError(f"ghost refresh: a per-particle array of {nbytes} bytes a row is not made of 32-bit words")
    return nbytes // 4


def _view(arr: wp.array, words: int, dtype) -> wp.array:
    """``arr`` (contiguous, one row a particle) as an (n, words) array of ``dtype`` (no copy)."""
    if not arr.is_contiguous:
        raise TypeError("ghost refresh: a per-particle array is not contiguous")
    return wp.array(ptr=arr.ptr, dtype=dtype, shape=(arr.shape[0], words), device=arr.device)


class GhostPlan:
    """What each rank sends and receives while every rank holds what it needs (see the module).

    Args:
        comm: the communicator.
        problem: this rank's local problem, just built or reloaded by a full exchange.
        positions: its particles' positions at that exchange (host, id order).
        owned: which of its particles this rank owns.
        decomposition: the partition of that exchange.
        device_buffers: hand MPI device buffers (a CUDA-aware MPI) instead of host buffers.
    """

    def __init__(self, comm, problem: LocalProblem, positions: np.ndarray, owned: np.ndarray, decomposition, device_buffers: bool = False):
        self.comm = comm
        self.problem = problem
        self.decomposition = dec = decomposition
        self.device_buffers = bool(device_buffers)
        self.rank, self.size = comm.Get_rank(), comm.Get_size()
        self.device = problem.state.particle_pos.device if problem.count else None
        n = problem.count
        cols = dec.columns(positions) if n else np.zeros((0, 2), dtype=np.int64)
        self._holders = np.stack([dec.holds(d, cols) for d in range(self.size)], axis=1) if n else np.zeros((0, self.size), dtype=bool)
        """(n, K): the ranks that hold each particle since the exchange (they all received it)."""
        fields, index = particle_fields(problem.state, problem.solver)
        self._layout = [(name, _words(a), name in index) for name, a in fields.items()]
        self.row_words = int(sum(w for _, w, _ in self._layout))
        # each field as (n, words) 32-bit words, its offset in a message row (the arrays are the
        # stages' own, allocated once with the problem: the views hold for the plan's life)
        self._fields = []
        at = 0
        for name, words, is_index in self._layout:
            if n:
                self._fields.append((_view(fields[name], words, wp.int32 if is_index else wp.uint32), words, at, is_index))
            at += words
        words = comm.allgather(tuple((nm, w) for nm, w, _ in self._layout) if n else None)
        if len({w for w in words if w is not None}) > 1:
            raise RuntimeError(f"ghost plan on rank {self.rank}: the ranks disagree on the row layout")
        if n:
            if n >= 2**31 or problem.ids.max() >= 2**31:
                raise RuntimeError("ghost plan: particle ids beyond int32")
            dev = self.device
            self._ids = wp.array(problem.ids.astype(np.int32), dtype=wp.int32, device=dev)
            self._col_then = wp.array(cols.astype(np.int32), dtype=wp.int32, device=dev)
            self._rects = wp.array(np.asarray(dec.rects, dtype=np.int32), dtype=wp.int32, device=dev)
            self._counts = wp.zeros(2, dtype=wp.int32, device=dev)
        owners = dec.owners(cols) if n else np.zeros(0, dtype=np.int64)
        if not np.array_equal(owners == self.rank, np.asarray(owned, dtype=bool)):
            raise RuntimeError(f"ghost plan on rank {self.rank}: the owned particles are not those of this rank's rectangle")
        self._lists(owners)

    def _lists(self, owners: np.ndarray):
        """Send and receive lists for these owners of the held particles (collective: the ranks
        check that each one's sends are what its receivers expect)."""
        rank, size, n = self.rank, self.size, self.problem.count
        self.owned = owners == rank
        owned_rows = np.nonzero(self.owned)[0]
        ghost_rows = np.nonzero(~self.owned)[0]
        send = [owned_rows[self._holders[owned_rows, d]] if d != rank else owned_rows[:0] for d in range(size)]
        recv = [ghost_rows[owners[ghost_rows] == s] if s != rank else ghost_rows[:0] for s in range(size)]
        self.send_counts = np.array([len(s) for s in send], dtype=np.int64)
        self.recv_counts = np.array([len(r) for r in recv], dtype=np.int64)
        expected = np.zeros(size, dtype=np.int64)
        self.comm.Alltoall(self.send_counts, expected)
        if not np.array_equal(expected, self.recv_counts) or (n and self.recv_counts.sum() != len(ghost_rows)):
            raise RuntimeError(
                f"ghost plan on rank {rank}: the ranks disagree on the ghosts ({expected.tolist()} sent here, "
                f"{self.recv_counts.tolist()} expected, {len(ghost_rows)} held)"
            )
        if not n:
            return
        dev = self.device
        to_dev = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=wp.int32, device=dev)  # noqa: E731
        self._owned_rows = to_dev(owned_rows)
        self._send_rows = to_dev(np.concatenate(send))
        self._recv_rows = to_dev(np.concatenate(recv))
        n_send, n_recv = int(self.send_counts.sum()), int(self.recv_counts.sum())
        w = max(self.row_words, 1)
        self._send = wp.empty((n_send, w), dtype=wp.uint32, device=dev)
        self._recv = wp.empty((n_recv, w), dtype=wp.uint32, device=dev)
        self._send_i32 = _view(self._send, w, wp.int32) if n_send else None  # the same rows, for index fields
        self._recv_i32 = _view(self._recv, w, wp.int32) if n_recv else None
        # host buffers for MPI, pinned on a GPU; on the CPU too, so that the CPU's runs (the tests)
        # take the GPU's path (the copy costs the ghosts' rows only)
        staged = not self.device_buffers
        pinned = not wp.get_device(dev).is_cpu
        self._send_host = wp.empty((n_send, w), dtype=wp.uint32, device="cpu", pinned=pinned) if staged else None
        self._recv_host = wp.empty((n_recv, w), dtype=wp.uint32, device="cpu", pinned=pinned) if staged else None
        rb = 4 * w
        self._scount, self._rcount = self.send_counts * rb, self.recv_counts * rb
        self._sdispl = np.concatenate([[0], np.cumsum(self._scount)[:-1]]).astype(np.int64)
        self._rdispl = np.concatenate([[0], np.cumsum(self._rcount)[:-1]]).astype(np.int64)

    @property
    def bytes_per_refresh(self) -> int:
        """Bytes this rank sends and receives per refresh."""
        return int(4 * self.row_words * (self.send_counts.sum() + self.recv_counts.sum()))

    def changes(self) -> tuple[int, int]:
        """(owned particles a rank needs and does not hold, owned particles now in another rank's
        rectangle), of this rank only."""
        prob = self.problem
        if not prob.count or not len(self._owned_rows):
            return 0, 0
        dec = self.decomposition
        self._counts.zero_()
        inv = float(np.float32(1.0) / np.float32(dec.cell))
        wp.launch(kx.count_membership_changes, dim=len(self._owned_rows), device=self.device,
                  inputs=[prob.state.particle_pos, self._owned_rows, self._col_then, self._rects, int(dec.ghost_cells), int(dec.ghost_cells + dec.skin),
                          self.rank, inv, int(dec.origin[0]), int(dec.origin[1]), int(dec.shape[0]), int(dec.shape[1]), self._counts])
        c = self._counts.numpy()
        return int(c[0]), int(c[1])

    def follow_owners(self) -> np.ndarray:
        """After a refresh on a step where particles entered other ranks' rectangles: the owners
        of the held particles from their columns now (every held particle's position is its
        owner's), and the lists for them (collective). Returns the new owned flags."""
        prob = self.problem
        if prob.count:
            dec = self.decomposition
            owners = dec.owners(dec.columns(prob.state.particle_pos.numpy()))
        else:
            owners = np.zeros(0, dtype=np.int64)
        self._lists(owners)
        return self.owned

    def refresh(self):
        """Every rank's ghosts set to their owners' current values (collective)."""
        from mpi4py import MPI

        prob = self.problem
        n_send, n_recv = int(self.send_counts.sum()), int(self.recv_counts.sum())
        if n_send:
            for src, words, at, is_index in self._fields:
                if is_index:
                    wp.launch(kx.pack_index_words, dim=(n_send, words), device=self.device, inputs=[src, self._send_rows, self._ids, at, self._send_i32])
                else:
                    wp.launch(kx.pack_words, dim=(n_send, words), device=self.device, inputs=[src, self._send_rows, at, self._send])
            if self._send_host is not None:
                wp.copy(self._send_host, self._send)
        if self.device is not None:
            wp.synchronize_device(self.device)
        send, recv = self._buffers()
        self.comm.Alltoallv([send, (self._scount, self._sdispl), MPI.BYTE], [recv, (self._rcount, self._rdispl), MPI.BYTE])
        if n_recv:
            if self._recv_host is not None:
                wp.copy(self._recv, self._recv_host)
            for dst, words, at, is_index in self._fields:
                if is_index:
                    wp.launch(kx.unpack_index_words, dim=(n_recv, words), device=self.device, inputs=[self._recv_i32, self._recv_rows, self._ids, prob.count, at, dst])
                else:
                    wp.launch(kx.unpack_words, dim=(n_recv, words), device=self.device, inputs=[self._recv, self._recv_rows, at, dst])

    def _buffers(self):
        """The buffers MPI reads and writes: device arrays (a CUDA-aware MPI) or host copies."""
        if not self.problem.count:
            return np.zeros(1, np.uint8), np.zeros(1, np.uint8)
        if self.device_buffers:  # MPI reads an empty device array's null pointer badly: one word instead
            one = lambda a: a if a.size else wp.zeros(1, dtype=wp.uint32, device=self.device)  # noqa: E731
            return one(self._send), one(self._recv)
        return self._send_host.numpy().reshape(-1).view(np.uint8), self._recv_host.numpy().reshape(-1).view(np.uint8)
