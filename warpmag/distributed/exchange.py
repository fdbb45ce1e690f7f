"""The particle exchange: records packed into one byte row per particle, one ``Alltoallv``.

Every field of a record set (``warpmag.distributed.local``) has a fixed dtype and row shape, so a
particle is one row of ``row_bytes`` bytes (:class:`RecordLayout`); a rank sends each other rank
the rows of the particles it owns or holds as ghosts there, in one ``Alltoallv`` of bytes after
one ``Alltoall`` of the row counts.

The buffers are host memory unless ``device_buffers`` (``warpmag.distributed.mpi.
use_device_buffers``): the packed rows are then copied to the device and MPI reads and writes
device memory through ``__cuda_array_interface__`` (a CUDA-aware MPI). The records are packed on
the host in both cases.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RecordLayout", "exchange"]


class RecordLayout:
    """Field names, dtypes and row shapes of a record set, and how a row of bytes holds them."""

    def __init__(self, example: dict):
        self.fields = [(k, np.asarray(v).dtype, np.asarray(v).shape[1:]) for k, v in example.items()]
        self.sizes = [int(dt.itemsize * int(np.prod(shape, dtype=np.int64))) for _, dt, shape in self.fields]
        self.row_bytes = int(sum(self.sizes))

    def pack(self, records: dict) -> np.ndarray:
        """(n, row_bytes) uint8 rows of ``records`` (an empty dict: no rows)."""
        if not records or len(records["id"]) == 0:
            return np.zeros((0, self.row_bytes), dtype=np.uint8)
        n = len(records["id"])
        missing = [k for k, _, _ in self.fields if k not in records]
        if missing:
            raise ValueError(f"particle exchange: records lack the fields {missing}")
        cols = [np.ascontiguousarray(np.asarray(records[k], dtype=dt).reshape(n, -1)).view(np.uint8).reshape(n, -1) for k, dt, _ in self.fields]
        return np.concatenate(cols, axis=1)

    def unpack(self, rows: np.ndarray) -> dict:
        """Records from (n, row_bytes) uint8 rows."""
        n = rows.shape[0]
        out, at = {}, 0
        for (k, dt, shape), size in zip(self.fields, self.sizes):
            out[k] = np.ascontiguousarray(rows[:, at : at + size]).view(dt).reshape((n, *shape))
            at += size
        return out


def _device_buffer(host: np.ndarray, device):
    """A device copy of ``host`` that MPI reads through ``__cuda_array_interface__``."""
    import warp as wp

    return wp.array(host, dtype=wp.uint8, device=device)


def exchange(comm, sends: list[dict], layout: RecordLayout, device_buffers: bool = False, device=None, to_device=None) -> list[dict]:
    """Send ``sends[d]`` to rank ``d`` for every ``d``; returns what each rank sent here.

    Args:
        comm: the communicator.
        sends: one record set per rank (``{}``: nothing).
        layout: the records' layout (the same on every rank).
        device_buffers: hand MPI device buffers instead of host buffers.
        device: the Warp device of the device buffers.
        to_device: how a host byte array becomes a device buffer (default: a Warp array on
            ``device``); a test passes an object with a host pointer in ``__cuda_array_interface__``.
    """
    from mpi4py import MPI

    size = comm.Get_size()
    rows = [layout.pack(s) for s in sends]
    counts = np.array([len(r) for r in rows], dtype=np.int64)
    recv_counts = np.zeros(size, dtype=np.int64)
    comm.Alltoall(counts, recv_counts)
    rb = layout.row_bytes
    send = np.concatenate(rows, axis=0).reshape(-1) if rows else np.zeros(0, dtype=np.uint8)
    scount = counts * rb
    rcount = recv_counts * rb
    sdispl = np.concatenate([[0], np.cumsum(scount)[:-1]])
    rdispl = np.concatenate([[0], np.cumsum(rcount)[:-1]])
    total = int(rcount.sum())
    if device_buffers:
        wrap = to_device or (lambda a: _device_buffer(a, device))
        send_buf = wrap(np.ascontiguousarray(send) if send.size else np.zeros(1, dtype=np.uint8))
        recv_host = np.zeros(max(total, 1), dtype=np.uint8)
        recv_buf = wrap(recv_host)
        comm.Alltoallv([send_buf, (scount, sdispl), MPI.BYTE], [recv_buf, (rcount, rdispl), MPI.BYTE])
        recv = _to_host(recv_buf, recv_host)[:total]
    else:
        recv = np.zeros(total, dtype=np.uint8)
        comm.Alltoallv([send, (scount, sdispl), MPI.BYTE], [recv, (rcount, rdispl), MPI.BYTE])
    out, at = [], 0
    for c in recv_counts:
        nbytes = int(c) * rb
        out.append(layout.unpack(recv[at : at + nbytes].reshape(int(c), rb)) if c else {})
        at += nbytes
    return out


def _to_host(buf, host: np.ndarray) -> np.ndarray:
    numpy = getattr(buf, "numpy", None)
    return numpy() if callable(numpy) else host
