"""Kernels of the distributed run's ghost refresh: rows of per-particle words packed and unpacked on
the device, and the test whether a particle moved to where a rank needs it that does not hold it,
or into another rank's rectangle.

A per-particle array is seen as a 2-D array of 32-bit words (one row a particle: every field the
solver carries is made of 4-byte scalars); a message row is the concatenation of a particle's
fields, each at its word offset. Index fields (lists of particle indices, -1 for none) travel as
global ids: the sender maps local indices to ids, the receiver maps ids back to its own indices by
a binary search of its sorted ids (-1 where it holds no such particle).
"""

import warp as wp

from .math import find_sorted


@wp.kernel
def pack_words(src: wp.array2d(dtype=wp.uint32), rows: wp.array(dtype=wp.int32), offset: int, out: wp.array2d(dtype=wp.uint32)):
    """out[s, offset + w] = src[rows[s], w]."""
    s, w = wp.tid()
    out[s, offset + w] = src[rows[s], w]


@wp.kernel
def pack_index_words(src: wp.array2d(dtype=wp.int32), rows: wp.array(dtype=wp.int32), ids: wp.array(dtype=wp.int32), offset: int,
                     out: wp.array2d(dtype=wp.int32)):
    """out[s, offset + w] = the global id of the local index src[rows[s], w] (-1 stays -1)."""
    s, w = wp.tid()
    k = src[rows[s], w]
    g = int(-1)
    if k >= 0:
        g = ids[k]
    out[s, offset + w] = g


@wp.kernel
def unpack_words(msg: wp.array2d(dtype=wp.uint32), rows: wp.array(dtype=wp.int32), offset: int, dst: wp.array2d(dtype=wp.uint32)):
    """dst[rows[s], w] = msg[s, offset + w]."""
    s, w = wp.tid()
    dst[rows[s], w] = msg[s, offset + w]


@wp.kernel
def unpack_index_words(msg: wp.array2d(dtype=wp.int32), rows: wp.array(dtype=wp.int32), ids: wp.array(dtype=wp.int32), n: int, offset: int,
                       dst: wp.array2d(dtype=wp.int32)):
    """dst[rows[s], w] = this rank's index of the global id msg[s, offset + w] (-1: not held here)."""
    s, w = wp.tid()
    dst[rows[s], w] = find_sorted(ids, n, msg[s, offset + w])  # -1 (none) is in no list of ids


@wp.func
def within(cx: int, cy: int, rects: wp.array2d(dtype=wp.int32), r: int, g: int):
    """Whether column (cx, cy) lies in rank r's rectangle grown by g columns."""
    return cx >= rects[r, 0] - g and cx < rects[r, 1] + g and cy >= rects[r, 2] - g and cy < rects[r, 3] + g


@wp.kernel
def count_membership_changes(pos: wp.array(dtype=wp.vec3), rows: wp.array(dtype=wp.int32), col_then: wp.array2d(dtype=wp.int32),
                             rects: wp.array2d(dtype=wp.int32), need: int, hold: int, rank: int,
                             inv_cell: float, origin_x: int, origin_y: int, nx: int, ny: int,
                             counts: wp.array(dtype=wp.int32)):
    """For the particles ``rows`` (this rank's owned), count into ``counts[0]`` those that a
    rank needs (its rectangle grown by ``need`` columns) but does not hold (it holds them
    where their column at the last full exchange, ``col_then``, lay in its rectangle grown by
    ``hold``; ``col_then`` is indexed like ``pos``), and into ``counts[1]`` those whose column
    now lies in another rank's rectangle.
    The column is binned as the host bins it (``Decomposition.columns``: float32
    ``floor(x * inv_cell)``, clamped to the plate before the conversion to int); a position that
    is not finite counts into ``counts[0]``."""
    i = wp.tid()
    p = pos[rows[i]]
    x = p[0] * inv_cell
    y = p[1] * inv_cell
    if not (wp.isfinite(x) and wp.isfinite(y)):
        wp.atomic_add(counts, 0, 1)
        return
    cx = int(wp.clamp(wp.floor(x) - float(origin_x), 0.0, float(nx - 1)))
    cy = int(wp.clamp(wp.floor(y) - float(origin_y), 0.0, float(ny - 1)))
    tx = col_then[rows[i], 0]
    ty = col_then[rows[i], 1]
    missing = int(0)
    owner = int(-1)
    for r in range(rects.shape[0]):
        if within(cx, cy, rects, r, 0):
            owner = r
        if within(cx, cy, rects, r, need) and not within(tx, ty, rects, r, hold):
            missing = 1
    if missing != 0:
        wp.atomic_add(counts, 0, 1)
    if owner != rank:
        wp.atomic_add(counts, 1, 1)
