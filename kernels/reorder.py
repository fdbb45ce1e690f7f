"""Particle reordering kernels: sort keys along a space-filling curve, and permutation gathers.

Particles sorted along a Z-order (Morton) curve of the plate's cells sit next to their spatial
neighbours in memory, so the neighbour loops of the contact and near-field kernels read
neighbouring addresses (coalesced on a GPU, cached on a CPU). ``warpmag.reorder`` applies one
permutation to every per-particle array at once with the gathers below.
"""

from typing import Any

import warp as wp


@wp.func
def spread_bits_16(v: int):
    """The low 16 bits of ``v`` spread to the even bits of a 32-bit word (Morton interleave)."""
    x = v & 0x0000FFFF
    x = (x | (x << 8)) & 0x00FF00FF
    x = (x | (x << 4)) & 0x0F0F0F0F
    x = (x | (x << 2)) & 0x33333333
    x = (x | (x << 1)) & 0x55555555
    return x


@wp.kernel
def morton_keys(
    particle_pos: wp.array[wp.vec3],
    lo: wp.vec2,
    inv_cell: float,
    cells: int,
    # Out:
    keys: wp.array[wp.int32],
    values: wp.array[wp.int32],
):
    """Z-order key of each particle's plate cell (x and y clamped to ``cells`` per axis, at most
    2^15, so keys stay positive int32) and its current index as the sort's value."""
    i = wp.tid()
    p = particle_pos[i]
    cx = wp.clamp(int(wp.floor((p[0] - lo[0]) * inv_cell)), 0, cells - 1)
    cy = wp.clamp(int(wp.floor((p[1] - lo[1]) * inv_cell)), 0, cells - 1)
    keys[i] = spread_bits_16(cx) | (spread_bits_16(cy) << 1)
    values[i] = i


@wp.kernel
def invert_permutation(perm: wp.array[wp.int32], inverse: wp.array[wp.int32]):
    """``inverse[perm[k]] = k``: the new index of the particle at old index ``perm[k]``."""
    k = wp.tid()
    inverse[perm[k]] = k


@wp.kernel
def gather(src: wp.array(dtype=Any), perm: wp.array[wp.int32], dst: wp.array(dtype=Any)):
    """``dst[k] = src[perm[k]]`` (any element type)."""
    k = wp.tid()
    dst[k] = src[perm[k]]


@wp.kernel
def gather_rows(src: wp.array2d(dtype=Any), perm: wp.array[wp.int32], dst: wp.array2d(dtype=Any)):
    """``dst[k, s] = src[perm[k], s]``: per-particle lists (any element type)."""
    k, s = wp.tid()
    dst[k, s] = src[perm[k], s]


@wp.kernel
def remap_index_rows(inverse: wp.array[wp.int32], idx: wp.array2d[wp.int32]):
    """Particle indices stored in lists (``-1``: empty) renamed to their new indices, in place."""
    k, s = wp.tid()
    v = idx[k, s]
    if v >= 0:
        idx[k, s] = inverse[v]
