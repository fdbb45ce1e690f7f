"""Float64 host reference of the FFT far field on the cell lattice (numpy/scipy).

``far_field_fft_lattice`` sums the far field of lattice virtual dipoles (and, with ``quads`` and
``octs``, their first and second moments) at the occupied cells by a zero-padded FFT
convolution; ``warpmag.lattice_fft`` (Warp tile FFTs, the production path of
``DipoleInteractions(far_field="fft")``) is checked against it.
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.fft

from warpmag.constants import MU_0_OVER_4PI as MU0_OVER_4PI  # mu0 / (4 pi) [T·m/A]
from warpmag.multipoles import _SYM2, _SYM3, _SYM4, _inverse_power_derivative, _multiplicity


def _lattice_offsets(dims, block: int = 1):
    """Cell offsets of the zero-padded (z, y, x) lattice: (padded shape, unit directions
    (3, Pz, Py, Px) in world order x, y, z, distances in cells (1 inside the block), mask of the
    offsets outside the 3x3x3 block |d|_inf <= 1)."""
    nx, ny, nz = dims
    shape = tuple(scipy.fft.next_fast_len(2 * n - 1, real=True) for n in (nz, ny, nx))
    axes_d = []
    for p, n in zip(shape, (nz, ny, nx)):
        i = np.arange(p)
        axes_d.append(np.where(i < n, i, i - p).astype(np.float64))
    dz, dy, dx = np.meshgrid(*axes_d, indexing="ij")
    d = np.stack([dx, dy, dz])
    dist = np.sqrt((d * d).sum(0))
    keep = np.abs(d).max(0) > float(block)
    safe = np.where(keep, dist, 1.0)
    return shape, d / safe, safe, keep


def _lattice_kernels(dims: tuple[int, int, int], h: float, block: int = 1) -> tuple[tuple[int, ...], np.ndarray, np.ndarray]:
    """Spectra of the far-field dipole kernels on the zero-padded (z, y, x) lattice.

    Returns (padded shape, T_hat (3, 3, ...), T3_hat (3, 3, 3, ...)) with
    T_ab = k/r^3 (3 n_a n_b - delta_ab) and T3_abc = 3k/r^4 (n_a d_bc + n_b d_ac + n_c d_ab - 5 n_a n_b n_c),
    so B_a = T_ab m_b and G_ab = T3_abc m_c; both are zero on the 3x3x3 block |d|_inf <= 1.
    """
    shape, nvec, safe, keep = _lattice_offsets(dims, block)
    r = safe * h
    eye = np.eye(3)[:, :, None, None, None]
    t2 = MU0_OVER_4PI / r**3 * (3.0 * nvec[:, None] * nvec[None, :] - eye) * keep
    t3 = (
        3.0
        * MU0_OVER_4PI
        / r**4
        * (
            nvec[:, None, None] * eye[None]
            + nvec[None, :, None] * eye[:, None]
            + nvec[None, None, :] * eye[:, :, None]
            - 5.0 * nvec[:, None, None] * nvec[None, :, None] * nvec[None, None, :]
        )
        * keep
    )
    ax = (-3, -2, -1)
    return shape, scipy.fft.rfftn(t2, axes=ax), scipy.fft.rfftn(t3, axes=ax)


def _lattice_derivative_spectra(dims: tuple[int, int, int], h: float, orders=(2, 3, 4), block: int = 1) -> tuple[tuple[int, ...], dict]:
    """Spectra of the far-field kernels k d^n(1/r), n in ``orders``, on the padded lattice.

    Returns (padded shape, {sorted index tuple: spectrum}), one spectrum per distinct component
    (6 + 10 + 15 for n = 2, 3, 4 at order 2, + 21 for n = 5 at order 3; every derivative tensor
    of 1/r is fully symmetric), zero on the 3x3x3 block.
    """
    shape, nvec, safe, keep = _lattice_offsets(dims, block)
    inv_r = keep / (safe * h)
    ax = (-3, -2, -1)
    spectra = {}
    for order in orders:
        scale = MU0_OVER_4PI * inv_r ** (order + 1)
        for idx in itertools.combinations_with_replacement(range(3), order):
            spectra[idx] = scipy.fft.rfftn(scale * _inverse_power_derivative(nvec, idx), axes=ax)
    return shape, spectra


def _far_field_fft_moments(keys, moments, quads, octs, dims, h, cache, block=1):
    """``far_field_fft_lattice`` with first moments (order 2) and, given ``octs``, second moments (order 3).

    With T^(n) = k d^n(1/r) (fully symmetric), Q = ``quads`` (symmetric) and S = ``octs`` (fully
    symmetric):

    * order 2: B_a = T2_ab M_b - T3_abc Q_bc, G_ad = T3_adb M_b - T4_adbc Q_bc, H_cad = T4_acdb M_b;
    * order 3: B and G also + 1/2 T4_abcd S_bcd and + 1/2 T5_aebcd S_bcd, H_aef = T4_aefb M_b -
      T5_aefbc Q_bc, and K_aefg = T5_aefgb M_b (third derivatives of B).

    Each sum over a symmetric source index set runs over its sorted components with their number
    of permutations as weight. Order 2: 3 + 6 forward and 3 + 6 + 10 inverse FFTs, 6 + 10 + 15
    kernel spectra; order 3: 3 + 6 + 10 forward and 3 + 6 + 10 + 15 inverse, + 21 spectra.
    Returns (B, G, H) at order 2 and (B, G, H, K) at order 3.
    """
    order = 2 if octs is None else 3
    nx, ny, nz = (int(v) for v in dims)
    ck = ((nx, ny, nz), float(h), order, int(block))
    if cache is not None and ck in cache:
        shape, spec = cache[ck]
    else:
        shape, spec = _lattice_derivative_spectra((nx, ny, nz), h, orders=tuple(range(2, order + 3)), block=block)
        if cache is not None:
            cache.clear()
            cache[ck] = (shape, spec)
    t = lambda *idx: spec[tuple(sorted(idx))]  # noqa: E731
    ax = (-3, -2, -1)

    def forward(values):
        grid = np.zeros(nz * ny * nx)
        grid[keys] = values
        return scipy.fft.rfftn(grid.reshape(nz, ny, nx), s=shape, axes=ax)

    def inverse(spectrum):
        return scipy.fft.irfftn(spectrum, s=shape, axes=ax)[:nz, :ny, :nx].reshape(-1)[keys]

    mh = [forward(moments[:, b]) for b in range(3)]
    qh = {bc: _multiplicity(bc) * forward(quads[:, bc[0], bc[1]]) for bc in _SYM2}
    sh = {}
    if order == 3:
        sh = {bcd: _multiplicity(bcd) * forward(octs[:, bcd[0], bcd[1], bcd[2]]) for bcd in _SYM3}
    count = len(keys)
    field = np.zeros((count, 3))
    grad = np.zeros((count, 3, 3))
    hess = np.zeros((count, 3, 3, 3))

    def source_terms(*out, with_s=True, with_q=True):
        acc = sum(t(*out, b) * mh[b] for b in range(3))
        if with_q:
            acc = acc - sum(t(*out, *bc) * q for bc, q in qh.items())
        if with_s and sh:
            acc = acc + 0.5 * sum(t(*out, *bcd) * v for bcd, v in sh.items())
        return acc

    for a in range(3):
        field[:, a] = inverse(source_terms(a))
    for a, d in _SYM2:
        grad[:, a, d] = grad[:, d, a] = inverse(source_terms(a, d))
    for idx in _SYM3:
        v = inverse(source_terms(*idx, with_s=False, with_q=order == 3))
        for perm in set(itertools.permutations(idx)):
            hess[(slice(None),) + perm] = v
    if order == 2:
        return field, grad, hess
    d3 = np.zeros((count, 3, 3, 3, 3))
    for idx in _SYM4:
        v = inverse(source_terms(*idx, with_s=False, with_q=False))
        for perm in set(itertools.permutations(idx)):
            d3[(slice(None),) + perm] = v
    return field, grad, hess, d3


def far_field_fft_lattice(
    keys: np.ndarray,
    moments: np.ndarray,
    dims,
    h: float,
    cache: dict | None = None,
    quads: np.ndarray | None = None,
    octs: np.ndarray | None = None,
    block: int = 1,
) -> tuple[np.ndarray, ...]:
    """Far field of lattice virtual dipoles at occupied cells, by zero-padded FFT convolution.

    Args:
        keys: Occupied cells' dense indices ix + nx (iy + ny iz), shape (M,).
        moments: Cell moments [A·m²] placed at the cell centres, shape (M, 3).
        dims: Lattice size (nx, ny, nz).
        h: Cell size [m].
        cache: Optional dict that keeps kernel spectra per (dims, h) between calls.
        quads: Optional first moments [A·m³] about the lattice points, shape (M, 3, 3),
            symmetric and traceless (``far_order=2``; see ``kernels.dipole``).
        octs: Optional second moments [A·m⁴] about the lattice points, shape (M, 3, 3, 3),
            fully symmetric and traceless (``far_order=3``; needs ``quads``).
        block: Half-width of the excluded near block in cells (``near_block``).

    Returns:
        ``(field, field_grad)`` at the occupied cells' centres: (M, 3) [T] and (M, 3, 3) [T/m],
        float64, each the sum over occupied cells outside the cell's 3x3x3 block; with
        ``quads`` also ``field_hess`` (M, 3, 3, 3) [T/m²], ``[t, c, a, d]`` = d²B_a/dx_c dx_d;
        with ``octs`` also ``field_d3`` (M, 3, 3, 3, 3) [T/m³], the third derivatives of B
        (fully symmetric).
    """
    if octs is not None:
        if quads is None:
            raise ValueError("octs needs quads")
    if quads is not None:
        return _far_field_fft_moments(keys, moments, quads, octs, dims, h, cache, block)
    nx, ny, nz = (int(v) for v in dims)
    ck = ((nx, ny, nz), float(h), int(block))
    if cache is not None and ck in cache:
        shape, t2h, t3h = cache[ck]
    else:
        shape, t2h, t3h = _lattice_kernels((nx, ny, nz), h, block)
        if cache is not None:
            cache.clear()  # one lattice at a time: spectra are large and dims change rarely
            cache[ck] = (shape, t2h, t3h)
    grid = np.zeros((3, nz * ny * nx))
    grid[:, keys] = moments.T
    grid = grid.reshape(3, nz, ny, nx)
    ax = (-3, -2, -1)
    mh = scipy.fft.rfftn(grid, s=shape, axes=ax)
    b = scipy.fft.irfftn(np.einsum("ab...,b...->a...", t2h, mh), s=shape, axes=ax)[:, :nz, :ny, :nx]
    g = scipy.fft.irfftn(np.einsum("abc...,c...->ab...", t3h, mh), s=shape, axes=ax)[:, :, :nz, :ny, :nx]
    b = b.reshape(3, -1)[:, keys].T
    g = g.reshape(3, 3, -1)[:, :, keys].transpose(2, 0, 1)
    return b, g
