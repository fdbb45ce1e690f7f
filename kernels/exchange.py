"""Kernels of the distributed run's ghost refresh: rows of per-particle words packed and unpacked on
the device, and the test whether any particle changed the ranks that hold it.

A per-particle array is seen as a 2-D array of 32-bit words (one row a particle: every field the
solver carries is made of 4-byte scalars); a message row is the concatenation of a particle's
fields, each at its word offset. Index fields (lists of particle indices, -1 for none) travel as
global ids: the sender maps local indices to ids, the receiver maps ids back to its own indices by
a binary search of its sorted ids (-1 where it holds no such particle).
"""

import warp as wp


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


@wp.func
def local_index(ids: wp.array(dtype=wp.int32), n: int, g: int):
    """The index of id ``g`` in the sorted ``ids[:n]``, or -1."""
    if g < 0:
        return -1
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) // 2
        if ids[mid] < g:
            lo = mid + 1
        else:
            hi = mid
    if lo < n:
        if ids[lo] == g:
            return lo
    return -1


@wp.kernel
def unpack_index_words(msg: wp.array2d(dtype=wp.int32), rows: wp.array(dtype=wp.int32), ids: wp.array(dtype=wp.int32), n: int, offset: int,
                       dst: wp.array2d(dtype=wp.int32)):
    """dst[rows[s], w] = this rank's index of the global id msg[s, offset + w] (-1: not held here)."""
    s, w = wp.tid()
    dst[rows[s], w] = local_index(ids, n, msg[s, offset + w])


@wp.kernel
def count_membership_changes(pos: wp.array(dtype=wp.vec3), rows: wp.array(dtype=wp.int32), code_then: wp.array(dtype=wp.int32),
                             code_map: wp.array2d(dtype=wp.int32), inv_cell: float, origin_x: int, origin_y: int,
                             changed: wp.array(dtype=wp.int32)):
    """Count the particles ``rows`` whose column's membership code (which rank owns it, which hold
    it as a ghost) differs from ``code_then``. The column is binned as the host bins it
    (``Decomposition.columns``: float32 ``floor(x * inv_cell)``, clamped to the plate); a position
    that is not finite counts as a change."""
    i = wp.tid()
    p = pos[rows[i]]
    x = p[0] * inv_cell
    y = p[1] * inv_cell
    if not (wp.isfinite(x) and wp.isfinite(y)):
        wp.atomic_add(changed, 0, 1)
        return
    nx = code_map.shape[0]
    ny = code_map.shape[1]
    # clamp before the conversion to int (a position far off the plate must not overflow it)
    fx = wp.clamp(wp.floor(x) - float(origin_x), 0.0, float(nx - 1))
    fy = wp.clamp(wp.floor(y) - float(origin_y), 0.0, float(ny - 1))
    if code_map[int(fx), int(fy)] != code_then[i]:
        wp.atomic_add(changed, 0, 1)
