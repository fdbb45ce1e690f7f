"""The ghost refresh: the steps of a distributed run on which no particle changes the ranks that hold it.

A full exchange (``warpmag.distributed.exchange``) moves every held particle's records through the
host and builds or reloads the local problem from them. On most steps nothing calls for it: every
particle stays owned by the same rank and held as a ghost by the same ranks, so each rank already
holds the right particles, in the right (id) order, and its owned particles' values are the ones
its last step computed. Only the ghosts' values are stale. :class:`GhostPlan`, made at a full
exchange, refreshes them in place:

1. each rank tests its owned particles' columns against the membership they had at the full
   exchange (``count_membership_changes``: a code per column naming its owner and the ranks that
   hold it as a ghost); the ranks agree by one all-reduce, and any change anywhere sends every
   rank through a full exchange instead;
2. otherwise each rank packs, on the device, the rows of its owned particles that other ranks hold
   as ghosts (every field the solver carries, index fields as global ids), one ``Alltoallv`` of
   fixed counts carries them, and the receiver unpacks them into its ghosts' rows on the device.

The result is the full exchange's, bit for bit: the same particles in the same order, the owned
particles' values untouched (the full exchange sends them through the host and back unchanged),
the ghosts' values their owners'. What crosses per step is the ghosts' rows and one integer,
instead of every held particle's records to the host and back.
"""

from __future__ import annotations

import functools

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
    """What each rank sends and receives while no particle changes membership (see the module).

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
        self.decomposition = decomposition
        self.device_buffers = bool(device_buffers)
        rank, size = comm.Get_rank(), comm.Get_size()
        device = problem.state.particle_pos.device if problem.count else None
        self.device = device
        cols = decomposition.columns(positions) if len(positions) else np.zeros((0, 2), dtype=np.int64)
        owners = decomposition.owners(cols) if len(cols) else np.zeros(0, dtype=np.int32)
        owned = np.asarray(owned, dtype=bool)
        owned_rows = np.nonzero(owned)[0]
        ghost_rows = np.nonzero(~owned)[0]
        if np.any(owners[owned_rows] != rank) or np.any(owners[ghost_rows] == rank):
            raise RuntimeError(f"ghost plan on rank {rank}: the owned particles are not those of this rank's columns")
        codes = decomposition.membership_codes()
        send = [owned_rows[decomposition.holds(d, cols[owned_rows])] if d != rank else owned_rows[:0] for d in range(size)]
        recv = [ghost_rows[owners[ghost_rows] == s] for s in range(size)]
        self.send_counts = np.array([len(s) for s in send], dtype=np.int64)
        self.recv_counts = np.array([len(r) for r in recv], dtype=np.int64)
        fields, index = particle_fields(problem.state, problem.solver)
        self._layout = [(name, _words(a), name in index) for name, a in fields.items()]
        self.row_words = int(sum(w for _, w, _ in self._layout))
        # every rank must agree on what it sends and on the row layout: checked once per plan
        expected = np.zeros(size, dtype=np.int64)
        comm.Alltoall(self.send_counts, expected)
        words = comm.allgather(tuple((n, w) for n, w, _ in self._layout) if problem.count else None)
        layouts = {w for w in words if w is not None}
        if not np.array_equal(expected, self.recv_counts) or len(layouts) > 1:
            raise RuntimeError(f"ghost plan on rank {rank}: the ranks disagree on the ghosts ({expected.tolist()} sent here, {self.recv_counts.tolist()} expected) or on the row layout")
        self.codes = codes
        n_send, n_recv = int(self.send_counts.sum()), int(self.recv_counts.sum())
        self.ghost_count = n_recv
        if not problem.count:
            return
        to_dev = lambda a: wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=wp.int32, device=device)  # noqa: E731
        self._owned_rows = to_dev(owned_rows)
        self._code_then = to_dev(codes[cols[owned_rows, 0], cols[owned_rows, 1]] if len(owned_rows) else np.zeros(0, np.int32))
        self._code_map = wp.array(codes, dtype=wp.int32, device=device)
        self._changed = wp.zeros(1, dtype=wp.int32, device=device)
        self._send_rows = to_dev(np.concatenate(send) if send else np.zeros(0, np.int32))
        self._recv_rows = to_dev(np.concatenate(recv) if recv else np.zeros(0, np.int32))
        if problem.count >= 2**31 or (len(problem.ids) and problem.ids.max() >= 2**31):
            raise RuntimeError("ghost plan: particle ids beyond int32")
        self._ids = to_dev(problem.ids)
        w = max(self.row_words, 1)
        self._send = wp.empty((n_send, w), dtype=wp.uint32, device=device)
        self._recv = wp.empty((n_recv, w), dtype=wp.uint32, device=device)
        # host buffers for MPI, pinned on a GPU; on the CPU too, so that the CPU's runs (the tests)
        # take the GPU's path (the copy costs the ghosts' rows only)
        staged = not self.device_buffers
        pinned = not wp.get_device(device).is_cpu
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

    def changes(self) -> int:
        """Owned particles of this rank whose membership changed since the plan was made (this rank only)."""
        prob = self.problem
        if not prob.count or not len(self._owned_rows):
            return 0
        dec = self.decomposition
        self._changed.zero_()
        inv = float(np.float32(1.0) / np.float32(dec.cell))
        wp.launch(kx.count_membership_changes, dim=len(self._owned_rows), device=self.device,
                  inputs=[prob.state.particle_pos, self._owned_rows, self._code_then, self._code_map, inv, int(dec.origin[0]), int(dec.origin[1]), self._changed])
        return int(self._changed.numpy()[0])

    def refresh(self):
        """Every rank's ghosts set to their owners' current values (collective)."""
        from mpi4py import MPI

        prob = self.problem
        fields = particle_fields(prob.state, prob.solver)[0] if prob.count else {}
        n_send, n_recv = int(self.send_counts.sum()), int(self.recv_counts.sum())
        if n_send:
            at = 0
            for name, words, is_index in self._layout:
                a = fields[name]
                if is_index:
                    wp.launch(kx.pack_index_words, dim=(n_send, words), device=self.device,
                              inputs=[_view(a, words, wp.int32), self._send_rows, self._ids, at, _view(self._send, self.row_words, wp.int32)])
                else:
                    wp.launch(kx.pack_words, dim=(n_send, words), device=self.device, inputs=[_view(a, words, wp.uint32), self._send_rows, at, self._send])
                at += words
        send, recv = self._buffers()
        if n_send and self._send_host is not None:
            wp.copy(self._send_host, self._send)
        if self.device is not None:
            wp.synchronize_device(self.device)
        self.comm.Alltoallv([send, (self._scount, self._sdispl), MPI.BYTE], [recv, (self._rcount, self._rdispl), MPI.BYTE])
        if n_recv:
            if self._recv_host is not None:
                wp.copy(self._recv, self._recv_host)
            at = 0
            for name, words, is_index in self._layout:
                a = fields[name]
                if is_index:
                    wp.launch(kx.unpack_index_words, dim=(n_recv, words), device=self.device,
                              inputs=[_view(self._recv, self.row_words, wp.int32), self._recv_rows, self._ids, prob.count, at, _view(a, words, wp.int32)])
                else:
                    wp.launch(kx.unpack_words, dim=(n_recv, words), device=self.device, inputs=[self._recv, self._recv_rows, at, _view(a, words, wp.uint32)])
                at += words

    def _buffers(self):
        """The buffers MPI reads and writes: device arrays (a CUDA-aware MPI) or host copies."""
        if not self.problem.count:
            return np.zeros(1, np.uint8), np.zeros(1, np.uint8)
        if self.device_buffers:  # MPI reads an empty device array's null pointer badly: one word instead
            one = lambda a: a if a.size else wp.zeros(1, dtype=wp.uint32, device=self.device)  # noqa: E731
            return one(self._send), one(self._recv)
        return self._send_host.numpy().reshape(-1).view(np.uint8), self._recv_host.numpy().reshape(-1).view(np.uint8)
