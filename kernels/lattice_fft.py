"""Device FFT convolution of the cell far field on the zero-padded cell lattice.

The far field of every occupied cell is a sum over all the other occupied cells of derivative
tensors of 1/r contracted with the cells' moments (``warpmag.dipole`` has the formulas), i.e. a
set of lattice convolutions. They run here on the device, with no host round trip, so that the
``"fft"`` far field can be captured in a CUDA graph:

1. ``scatter_lattice_sources``: the cells' source components (M; Q at order >= 2; S at order 3)
   into complex grids, two real components per grid (real and imaginary part);
2. a forward 3-D FFT of each grid (``fft_rows`` along the last axis, ``transpose_batched`` to
   bring the next axis last, three times; axes of at most ``DFT_MAX`` points by ``dft_cycle_axes``, a direct
   DFT fused with the cycle);
3. ``multiply_lattice_spectra``: per frequency, unpack the two real sources of each grid
   (Hermitian symmetry), sum kernel spectrum x source over a table of terms, and pack two real
   outputs per grid again;
4. an inverse 3-D FFT of each output grid;
5. ``gather_lattice_outputs``: the outputs at the occupied cells, divided by the lattice size,
   into the cell field, gradient, second and third derivatives.

Every lattice axis is a power of two (``tile_fft`` takes any power of two on every backend).
The kernel spectra are real (derivatives of even order) or imaginary (odd order) because the
padded lattice's offsets are laid out symmetrically; ``warpmag.dipole`` computes them once per
lattice in float64 on the host and stores the one non-zero part. All kernels take the device
flag ``due`` (``far_every``) and do nothing when it is 0.
"""

import functools

import warp as wp

from .far_field import CellFields, CellSources, vec15f

wp.set_module_options({"enable_backward": False})

DFT_MAX = 16
"""Axes this short are transformed by a direct DFT: a tile FFT of a few points in many small
batches takes cuFFTDx a minute to compile (``wp.compile_aot_module`` for sm_90 on the
development CPU, 2026-12-14: 55 s for 2 points and 256 rows per block, 20 s for 4 points and
128 rows, against 10 s for 512 points)."""


@functools.cache
def fft_rows_kernel(n: int, rows: int, inverse: bool):
    """Kernel that transforms ``rows`` rows of length ``n`` per block, in place, unnormalized.

    Launch with ``wp.launch_tiled(k, dim=[total_rows // rows], inputs=[a, due], block_dim=...)``
    on ``a`` of shape (total_rows, n), dtype vec2f.
    """

    @wp.kernel(module="unique")
    def fft_rows(a: wp.array2d[wp.vec2f], due: wp.array[wp.int32]):
        i = wp.tid()
        if due[0] == 0:
            return
        t = wp.tile_load(a, shape=(rows, n), offset=(i * rows, 0))
        if wp.static(inverse):
            wp.tile_ifft(t)
        else:
            wp.tile_fft(t)
        wp.tile_store(a, t, offset=(i * rows, 0))

    return fft_rows


TRANSPOSE_TILE = 32


@wp.kernel(module="unique")
def transpose_batched(src: wp.array2d[wp.vec2f], rows: int, due: wp.array[wp.int32], dst: wp.array2d[wp.vec2f]):
    """Per batch b, dst[b C + c, r] = src[b R + r, c] (src (B R, C), dst (B C, R)): with R = A1 A2
    and C = L, the cycle (B, A1, A2, L) -> (B, L, A1, A2) that brings the next axis last, through 32 x 32 tiles so that reads and writes are both coalesced.
    Launch tiled over (B, ceil(R / 32), ceil(C / 32)); a tile past a batch's R rows reads the
    next batch's rows, whose transposed columns fall outside dst and are not stored."""
    b, ti, tj = wp.tid()
    if due[0] == 0:
        return
    cols = src.shape[1]
    t = wp.tile_load(src, shape=(TRANSPOSE_TILE, TRANSPOSE_TILE), offset=(b * rows + ti * TRANSPOSE_TILE, tj * TRANSPOSE_TILE))
    wp.tile_store(dst, wp.tile_transpose(t), offset=(b * cols + tj * TRANSPOSE_TILE, ti * TRANSPOSE_TILE))


@wp.kernel
def dft_cycle_axes(src: wp.array4d[wp.vec2f], sign: float, due: wp.array[wp.int32], dst: wp.array4d[wp.vec2f]):
    """dst[b, k, i, j] = sum_l src[b, i, j, l] exp(sign 2 pi i l k / L): a direct DFT along the last
    axis (for the short axes, where it costs L multiply-adds per value) fused with the cycle
    (B, A1, A2, L) -> (B, L, A1, A2)."""
    b, k, i, j = wp.tid()
    if due[0] == 0:
        return
    n = src.shape[3]
    acc = wp.vec2f(0.0, 0.0)
    for l in range(n):
        ang = sign * 2.0 * wp.pi * float((l * k) % n) / float(n)
        c = wp.cos(ang)
        s = wp.sin(ang)
        z = src[b, i, j, l]
        acc += wp.vec2f(z[0] * c - z[1] * s, z[0] * s + z[1] * c)
    dst[b, k, i, j] = acc


@wp.kernel
def zero_grids(a: wp.array2d[wp.vec2f], due: wp.array[wp.int32]):
    b, k = wp.tid()
    if due[0] == 0:
        return
    a[b, k] = wp.vec2f(0.0, 0.0)


@wp.func
def _put(grids: wp.array2d[wp.vec2f], comp: int, idx: int, value: float):
    half = comp % 2
    g = comp // 2
    v = grids[g, idx]
    v[half] = value
    grids[g, idx] = v


SKIP = wp.constant(-1)  # no work for this thread (not due, or past the occupied cells)
OUTSIDE = wp.constant(-2)  # the run of particles outside the lattice


@wp.struct
class LatticeCells:
    """The occupied cells as the far field's cell sort leaves them, and the padded grid they go
    to: ``run_key`` (dense keys ix + nx (iy + ny iz), ascending; the run of particles outside
    the lattice, key nx ny nz, last), ``run_count`` (the number of runs, one entry), ``due``
    (the ``far_every`` flag), ``dims`` (nx, ny, nz) and ``padded`` (the padded grid's shape)."""

    run_key: wp.array[wp.int32]
    run_count: wp.array[wp.int32]
    due: wp.array[wp.int32]
    dims: wp.vec3i
    padded: wp.vec3i


@wp.func
def occupied_cell_index(cells: LatticeCells, t: int) -> int:
    """Index in the padded grid of occupied cell ``t`` (dense key ix + nx (iy + ny iz)), or SKIP
    or OUTSIDE."""
    if cells.due[0] == 0 or t >= cells.run_count[0]:
        return SKIP
    key = cells.run_key[t]
    dims = cells.dims
    if key >= dims[0] * dims[1] * dims[2]:
        return OUTSIDE
    ix = key % dims[0]
    rest = key // dims[0]
    iy = rest % dims[1]
    iz = rest // dims[1]
    return ix + cells.padded[0] * (iy + cells.padded[1] * iz)


@wp.kernel
def scatter_lattice_sources(cells: LatticeCells, order: int, inv_h: float, sources: CellSources, grids: wp.array2d[wp.vec2f]):
    """Source components of every occupied cell into the grids: M (3), then Q's six distinct
    components 00 01 02 11 12 22 (order >= 2), then S's ten (order 3), in cell units (Q / h,
    S / h^2: the two components of a grid then have like magnitudes, and float32 round-off of
    the larger does not swamp the smaller)."""
    t = wp.tid()
    idx = occupied_cell_index(cells, t)
    if idx < 0:
        return
    m = sources.moment[t]
    for a in range(3):
        _put(grids, a, idx, m[a])
    if order >= 2:
        q = sources.quad[t] * inv_h
        _put(grids, 3, idx, q[0, 0])
        _put(grids, 4, idx, q[0, 1])
        _put(grids, 5, idx, q[0, 2])
        _put(grids, 6, idx, q[1, 1])
        _put(grids, 7, idx, q[1, 2])
        _put(grids, 8, idx, q[2, 2])
    if order == 3:
        s = sources.oct[t] * (inv_h * inv_h)
        for c in range(10):
            _put(grids, 9 + c, idx, s[c])


@wp.func
def _source_spectrum(src: wp.array2d[wp.vec2f], comp: int, k: int, kneg: int) -> wp.vec2f:
    """Spectrum at frequency k of real source ``comp`` from its packed grid: with Z = A + iB,
    A = (Z(k) + conj Z(-k)) / 2 and B = (Z(k) - conj Z(-k)) / 2i."""
    z = src[comp // 2, k]
    zc = src[comp // 2, kneg]
    if comp % 2 == 0:
        return wp.vec2f(0.5 * (z[0] + zc[0]), 0.5 * (z[1] - zc[1]))
    return wp.vec2f(0.5 * (z[1] + zc[1]), -0.5 * (z[0] - zc[0]))


@wp.kernel
def multiply_lattice_spectra(
    src: wp.array2d[wp.vec2f],
    spectra: wp.array2d[wp.float32],
    term_start: wp.array[wp.int32],
    term_source: wp.array[wp.int32],
    term_spectrum: wp.array[wp.int32],
    term_coef: wp.array[wp.vec2f],
    output_count: int,
    padded: wp.vec3i,
    due: wp.array[wp.int32],
    out: wp.array2d[wp.vec2f],
):
    """out_o(k) = sum over o's terms of coef * spectrum_j(k) * source_s(k), packed two outputs
    per grid (output 2q in the real part, 2q + 1 in the imaginary part after the inverse FFT)."""
    k = wp.tid()
    if due[0] == 0:
        return
    kx = k % padded[0]
    rest = k // padded[0]
    ky = rest % padded[1]
    kz = rest // padded[1]
    kneg = (padded[0] - kx) % padded[0] + padded[0] * ((padded[1] - ky) % padded[1] + padded[1] * ((padded[2] - kz) % padded[2]))
    packed = wp.vec2f(0.0, 0.0)
    for o in range(output_count):
        acc = wp.vec2f(0.0, 0.0)
        for t in range(term_start[o], term_start[o + 1]):
            x = _source_spectrum(src, term_source[t], k, kneg)
            c = term_coef[t] * spectra[term_spectrum[t], k]
            acc += wp.vec2f(c[0] * x[0] - c[1] * x[1], c[0] * x[1] + c[1] * x[0])
        if o % 2 == 0:
            packed = acc
        else:
            # Y_even + i Y_odd
            out[o // 2, k] = wp.vec2f(packed[0] - acc[1], packed[1] + acc[0])
    if output_count % 2 == 1:
        out[output_count // 2, k] = packed


@wp.func
def _get(out: wp.array2d[wp.vec2f], comp: int, idx: int) -> float:
    return out[comp // 2, idx][comp % 2]


@wp.kernel
def gather_lattice_outputs(
    cells: LatticeCells,
    order: int,
    scale: wp.vec4,
    sym2_of: wp.array2d[wp.int32],
    sym3_of: wp.array3d[wp.int32],
    out: wp.array2d[wp.vec2f],
    fields: CellFields,
):
    """Outputs in the order B (3), G's six distinct components, H's ten, K's fifteen (the
    sorted index tuples) into ``fields`` (its ``pos`` is not read); ``sym2_of[a, d]`` /
    ``sym3_of[a, c, d]`` give a full index's place among the distinct ones. ``scale[r - 1]``
    turns a rank-r output from cell units to SI and includes 1 / (lattice size), the inverse
    FFT's normalization."""
    t = wp.tid()
    idx = occupied_cell_index(cells, t)
    if idx == SKIP:
        return
    if idx == OUTSIDE:
        # the run of particles outside the lattice: no far field
        fields.field[t] = wp.vec3()
        fields.grad[t] = wp.mat33()
        return
    fields.field[t] = scale[0] * wp.vec3(_get(out, 0, idx), _get(out, 1, idx), _get(out, 2, idx))
    g = wp.mat33()
    for a in range(3):
        for d in range(3):
            g[a, d] = scale[1] * _get(out, 3 + sym2_of[a, d], idx)
    fields.grad[t] = g
    if order >= 2:
        for c in range(3):
            h = wp.mat33()
            for a in range(3):
                for d in range(3):
                    h[a, d] = scale[2] * _get(out, 9 + sym3_of[a, c, d], idx)
            fields.hess[t, c] = h
    if order == 3:
        k3 = vec15f()
        for c in range(15):
            k3[c] = scale[3] * _get(out, 19 + c, idx)
        fields.d3[t] = k3
