"""The ``"fft"`` cell far field on the device: lattice convolutions by Warp tile FFTs.

``LatticeFFT`` holds, for one cell lattice (nx, ny, nz) and cell size h, the kernel spectra
(computed once, float64 on the host, stored float32 on the device), the complex grids and the
tables of terms; ``run`` turns the occupied cells' moments into their far field, gradient and
(order >= 2) higher derivatives with device launches only, so the ``"fft"`` far field is
graph-capturable with a fixed domain. The float64 host convolution
(``warpmag.reference.far_field_fft.far_field_fft_lattice``) is its reference.

Work per call: (sources + 1) / 2 forward and (outputs + 1) / 2 inverse complex 3-D FFTs on the
padded lattice (two real components per complex grid): order 1: 2 + 5, order 2: 5 + 10,
order 3: 10 + 17, each three passes of ``tile_fft`` (or a direct DFT on axes of up to 16
points) and three axis cycles (tiled transposes).
"""

from __future__ import annotations

import itertools

import numpy as np
import warp as wp

from warpmag.constants import MU_0_OVER_4PI as MU0_OVER_4PI
from warpmag.kernels import lattice_fft as kl
from warpmag.multipoles import _SYM2, _SYM3, _SYM4, _inverse_power_derivative, _multiplicity

SPECTRUM_ASYMMETRY_MAX = 1e-9
"""Largest discarded (imaginary or real) part of a kernel spectrum, relative to its kept part:
round-off is ~1e-16 (the offsets are symmetric); anything larger means a wrong lattice layout."""


def padded_shape(dims) -> tuple[int, int, int]:
    """(Px, Py, Pz): per axis the smallest power of two >= 2 n - 1 (a linear convolution)."""
    return tuple(1 << max(0, int(2 * int(n) - 2).bit_length()) if int(n) > 1 else 1 for n in dims)


def _sources(order: int) -> list[tuple[tuple[int, ...], float]]:
    """Source components in grid order with their weight in B_a = T_ab M_b - T_abc Q_bc + 1/2 T_abcd S_bcd."""
    src = [((b,), 1.0) for b in range(3)]
    if order >= 2:
        src += [(bc, -_multiplicity(bc)) for bc in _SYM2]
    if order == 3:
        src += [(bcd, 0.5 * _multiplicity(bcd)) for bcd in _SYM3]
    return src


def _outputs(order: int) -> list[tuple[tuple[int, ...], int]]:
    """Output components (B, G, H, K distinct components) with the highest source rank they take:
    B and G all sources; H M and (order 3) Q; K M only (each Taylor series truncated at its order)."""
    out = [((a,), 3) for a in range(3)] + [(ad, 3) for ad in _SYM2]
    if order >= 2:
        out += [(idx, 2 if order == 3 else 1) for idx in _SYM3]
    if order == 3:
        out += [(idx, 1) for idx in _SYM4]
    return out


def term_table(order: int):
    """(spectrum index tuples, CSR start per output, source, spectrum, complex coefficient) of
    out_o = sum_s coef * spectrum(sorted(o + s)) * source_s; the coefficient carries the source's
    weight and the factor i of an odd-order (imaginary) spectrum."""
    spec_keys = [idx for n in range(2, order + 3) for idx in itertools.combinations_with_replacement(range(3), n)]
    spec_of = {k: j for j, k in enumerate(spec_keys)}
    starts, srcs, specs, coefs = [0], [], [], []
    sources = _sources(order)
    for o, max_rank in _outputs(order):
        for s, (sidx, w) in enumerate(sources):
            if len(sidx) > max_rank:
                continue
            key = tuple(sorted(o + sidx))
            srcs.append(s)
            specs.append(spec_of[key])
            coefs.append((w, 0.0) if len(key) % 2 == 0 else (0.0, w))
        starts.append(len(srcs))
    return spec_keys, np.array(starts, np.int32), np.array(srcs, np.int32), np.array(specs, np.int32), np.array(coefs, np.float32)


def lattice_spectra(dims, h: float, order: int, block: int = 1) -> tuple[np.ndarray, float]:
    """Kernel spectra k d^n(1/r) on the padded lattice outside the near block |d|_inf <= ``block``, float64, one row per spectrum key of
    ``term_table`` (real part for even n, imaginary part for odd n), shape (S, Pz*Py*Px), and the
    largest relative size of the discarded part (round-off: the lattice offsets are symmetric).

    The offset of padded index i on an axis of length P is i for i < P/2, i - P for i > P/2 and
    unused (zero) at i = P/2; every offset a pair of cells can have lies in (-n, n), never at P/2.
    """
    px, py, pz = padded_shape(dims)
    axes = []
    for p in (pz, py, px):
        i = np.arange(p)
        off = np.where(i < p / 2, i, i - p).astype(np.float64)
        valid = ~((p > 1) & (i == p // 2))
        axes.append((off, valid))
    dz, dy, dx = np.meshgrid(*[a[0] for a in axes], indexing="ij")
    vz, vy, vx = np.meshgrid(*[a[1] for a in axes], indexing="ij")
    d = np.stack([dx, dy, dz])
    keep = (np.abs(d).max(0) > float(block)) & vz & vy & vx
    dist = np.sqrt((d * d).sum(0))
    safe = np.where(keep, dist, 1.0)
    nvec = d / safe
    inv_r = keep / (safe * float(h))
    keys = term_table(order)[0]
    out = np.empty((len(keys), pz * py * px), dtype=np.float64)
    worst = 0.0
    for j, idx in enumerate(keys):
        n = len(idx)
        spec = np.fft.fftn(MU0_OVER_4PI * inv_r ** (n + 1) * _inverse_power_derivative(nvec, idx))
        part, other = (spec.real, spec.imag) if n % 2 == 0 else (spec.imag, spec.real)
        scale = max(float(np.abs(part).max()), 1e-300)
        worst = max(worst, float(np.abs(other).max()) / scale)
        out[j] = part.reshape(-1)
    return out, worst


def _fft_block_dim(n: int, device) -> int:
    if device.is_cpu:
        return 1
    # block_dim divides n with at least 2 elements per thread (cuFFTDx), at most 128 threads
    return max(1, min(128, n // 4 if n >= 8 else n // 2))


class LatticeFFT:
    """Device far-field convolution for one lattice, cell size and order (see the module doc)."""

    def __init__(self, dims, h: float, order: int, device, block: int = 1):
        self.dims = tuple(int(v) for v in dims)
        self.h = float(h)
        self.order = int(order)
        self.block = int(block)
        self.device = wp.get_device(device)
        self.padded = padded_shape(self.dims)
        px, py, pz = self.padded
        self.size = px * py * pz
        # in cell units (h = 1): a rank-r output is h^-(r + 2) times its value in them, once the
        # sources of rank p are given as (source) / h^(p - 1)
        spectra, asymmetry = lattice_spectra(self.dims, 1.0, self.order, self.block)
        if asymmetry > SPECTRUM_ASYMMETRY_MAX:
            raise RuntimeError(f"lattice {self.dims}: kernel spectra not real/imaginary ({asymmetry:.1e}); only one part is stored")
        keys, starts, srcs, specs, coefs = term_table(self.order)
        d = self.device
        self._spectra = wp.array(spectra.astype(np.float32), dtype=wp.float32, device=d)
        self._term_start = wp.array(starts, dtype=wp.int32, device=d)
        self._term_source = wp.array(srcs, dtype=wp.int32, device=d)
        self._term_spectrum = wp.array(specs, dtype=wp.int32, device=d)
        self._term_coef = wp.array(coefs, dtype=wp.vec2f, device=d)
        self.source_count = len(_sources(self.order))
        self.output_count = len(_outputs(self.order))
        self.source_grids = (self.source_count + 1) // 2
        self.output_grids = (self.output_count + 1) // 2
        self._src = wp.zeros((self.source_grids, self.size), dtype=wp.vec2f, device=d)
        self._out = wp.zeros((self.output_grids, self.size), dtype=wp.vec2f, device=d)
        self._scratch = wp.zeros(max(self.source_grids, self.output_grids) * self.size, dtype=wp.vec2f, device=d)
        sym2 = np.zeros((3, 3), np.int32)
        sym3 = np.zeros((3, 3, 3), np.int32)
        for a, b in itertools.product(range(3), repeat=2):
            sym2[a, b] = _SYM2.index(tuple(sorted((a, b))))
        for a, b, c in itertools.product(range(3), repeat=3):
            sym3[a, b, c] = _SYM3.index(tuple(sorted((a, b, c))))
        self._out_scale = wp.vec4(*[float(self.h ** -(r + 2) / self.size) for r in range(1, 5)])
        self._sym2 = wp.array(sym2, dtype=wp.int32, device=d)
        self._sym3 = wp.array(sym3, dtype=wp.int32, device=d)
        self._cells = None  # (run_key, run_count, due, their LatticeCells), see _lattice_cells

    def _fft3(self, grids: wp.array, count: int, due: wp.array, inverse: bool) -> wp.array:
        """3-D FFT of ``count`` grids of shape (Pz, Py, Px) held in ``grids`` (count, P), in place
        or into the scratch buffer; returns the (count, P) array that holds the result."""
        px, py, pz = self.padded
        total = count * self.size
        bufs = [grids.reshape((total,)), self._scratch[:total]]
        cur = 0
        shape = (count, pz, py, px)  # the last axis is transformed next
        for _ in range(3):
            n = shape[3]
            new_shape = (count, n, shape[1], shape[2])
            if 1 < n <= kl.DFT_MAX:
                wp.launch(
                    kl.dft_cycle_axes,
                    dim=new_shape,
                    inputs=[bufs[cur].reshape(shape), 1.0 if inverse else -1.0, due],
                    outputs=[bufs[1 - cur].reshape(new_shape)],
                    device=self.device,
                )
                cur = 1 - cur
                shape = new_shape
                continue
            if n > 1:
                rows = total // n
                per_block = max(1, min(512 // n, shape[1] * shape[2]))
                k = kl.fft_rows_kernel(n, per_block, inverse)
                wp.launch_tiled(
                    k,
                    dim=[rows // per_block],
                    inputs=[bufs[cur].reshape((rows, n)), due],
                    block_dim=_fft_block_dim(n, self.device),
                    device=self.device,
                )
            if n > 1 and shape[1] * shape[2] > 1:
                # (count, A1, A2, n) -> (count, n, A1, A2): per grid a transpose of (A1 A2, n)
                r = shape[1] * shape[2]
                tile = kl.TRANSPOSE_TILE
                wp.launch_tiled(
                    kl.transpose_batched,
                    dim=[count, (r + tile - 1) // tile, (n + tile - 1) // tile],
                    inputs=[bufs[cur].reshape((count * r, n)), r, due],
                    outputs=[bufs[1 - cur].reshape((count * n, r))],
                    block_dim=1 if self.device.is_cpu else 256,
                    device=self.device,
                )
                cur = 1 - cur
            shape = new_shape
        return bufs[cur].reshape((count, self.size))

    def _lattice_cells(self, run_key, run_count, due):
        """The ``kernels.lattice_fft.LatticeCells`` of these arrays, built once per set of arrays
        (filling a struct costs about what a launch costs on the host)."""
        held = self._cells
        if held is None or held[0] is not run_key or held[1] is not run_count or held[2] is not due:
            cells = kl.LatticeCells()
            cells.run_key, cells.run_count, cells.due = run_key, run_count, due
            cells.dims, cells.padded = wp.vec3i(*self.dims), wp.vec3i(*self.padded)
            held = self._cells = (run_key, run_count, due, cells)
        return held[3]

    def run(self, run_key, run_count, due, capacity: int, sources, fields):
        """Far field of the occupied cells (the first ``run_count`` runs of ``run_key``) from their
        multipoles ``sources`` (``kernels.far_field.CellSources``) into ``fields``
        (``kernels.far_field.CellFields``: B, G, and H, K at orders 2, 3)."""
        d = self.device
        padded = wp.vec3i(*self.padded)
        cells = self._lattice_cells(run_key, run_count, due)
        wp.launch(kl.zero_grids, dim=self._src.shape, inputs=[self._src, due], device=d)
        wp.launch(
            kl.scatter_lattice_sources,
            dim=capacity,
            inputs=[cells, self.order, 1.0 / self.h, sources],
            outputs=[self._src],
            device=d,
        )
        spec = self._fft3(self._src, self.source_grids, due, inverse=False)
        wp.launch(
            kl.multiply_lattice_spectra,
            dim=self.size,
            inputs=[spec, self._spectra, self._term_start, self._term_source, self._term_spectrum, self._term_coef, self.output_count, padded, due],
            outputs=[self._out],
            device=d,
        )
        res = self._fft3(self._out, self.output_grids, due, inverse=True)
        wp.launch(
            kl.gather_lattice_outputs,
            dim=capacity,
            inputs=[cells, self.order, self._out_scale, self._sym2, self._sym3, res],
            outputs=[fields],
            device=d,
        )
