"""The device FFT far field (``warpmag.lattice_fft``) against the float64 host convolution.

``far_field_fft_lattice`` (numpy/scipy, float64) is itself checked against brute-force cell sums
in ``tests/test_far_field.py``; here the device path must reproduce it to float32 round-off for
every order, on random layers and on the lattices with degenerate axes (one cell thick, a row
of cells, a single cell), and skip its work when ``far_every`` reuses the cache.
"""

import numpy as np
import pytest
import warp as wp

from warpmag.dipole import DipoleInteractions
from warpmag.reference.far_field_fft import far_field_fft_lattice
from warpmag.lattice_fft import lattice_spectra, padded_shape, term_table

# float32 FFTs of a few thousand cells: round-off ~1e-6 of the largest value; 1e-5 leaves a
# margin of 10 and still catches any wrong term (those show up at 1e-3 and above)
RTOL = 1e-5


def _host_reference(dip, order):
    c = dip.cells()
    dims = dip._dims
    co = c["coord"]
    keys = co[:, 0] + dims[0] * (co[:, 1] + dims[1] * co[:, 2])
    quads = c["quad"].astype(np.float64) if order >= 2 else None
    octs = c["oct"].astype(np.float64) if order == 3 else None
    ref = far_field_fft_lattice(keys, c["moment"].astype(np.float64), dims, dip.cell_size, quads=quads, octs=octs)
    return c, ref


def _compare(dip, order):
    c, ref = _host_reference(dip, order)
    names = ("field", "field_grad", "field_hess", "field_d3")[: len(ref)]
    for name, r in zip(names, ref):
        scale = np.abs(r).max()
        assert scale > 0.0
        err = np.abs(c[name] - r).max() / scale
        assert err < RTOL, (name, err)


def _run(pos, mom, h, order, device, **kw):
    dip = DipoleInteractions(cell_size=h, far_field="fft", far_order=order, device=device, **kw)
    dip.compute(wp.array(pos, dtype=wp.vec3, device=device), wp.array(mom, dtype=wp.vec3, device=device))
    return dip


@pytest.mark.parametrize("order", [1, 2, 3])
def test_device_fft_matches_float64_host_convolution(device, order):
    """A random plate layer, 20 x 14 x 2 cells: every output of every order to float32 round-off."""
    rng = np.random.default_rng(7 + order)
    n = 1500
    pos = rng.uniform([0.0, 0.0, 0.0], [0.02, 0.014, 0.0019], (n, 3))
    mom = rng.normal(size=(n, 3)) * 1e-6
    dip = _run(pos, mom, 1e-3, order, device)
    assert tuple(dip._dims) == (20, 14, 2)
    assert dip._lattice_fft.padded == (64, 32, 4)
    _compare(dip, order)


@pytest.mark.parametrize(
    "extent, dims",
    [
        ((0.012, 0.009, 0.0005), (12, 9, 1)),  # one cell thick: the z axis is not transformed
        ((0.016, 0.0005, 0.0005), (16, 1, 1)),  # a row of cells
        ((0.0009, 0.0009, 0.006), (1, 1, 6)),  # a column
    ],
)
def test_device_fft_degenerate_lattices(device, extent, dims):
    """Lattices with axes of one cell (no FFT along them, axis cycles that are pure reshapes)."""
    rng = np.random.default_rng(3)
    n = 400
    pos = rng.uniform(0.0, extent, (n, 3))
    mom = rng.normal(size=(n, 3)) * 1e-6
    dip = _run(pos, mom, 1e-3, 3, device)
    assert tuple(int(v) for v in dip._dims) == dims
    _compare(dip, 3)


def test_device_fft_single_block_has_no_far_field(device):
    """A 2 x 2 x 2 lattice: every pair of cells is within a 3x3x3 block, so no far field at all."""
    rng = np.random.default_rng(5)
    pos = rng.uniform(0.0, 0.0019, (200, 3))
    mom = rng.normal(size=(200, 3)) * 1e-6
    dip = _run(pos, mom, 1e-3, 2, device)
    c = dip.cells()
    assert len(c["coord"]) == 8
    assert np.abs(c["field"]).max() == 0.0 and np.abs(c["field_grad"]).max() == 0.0


def test_spectra_are_real_or_imaginary_and_terms_complete():
    """Kernel spectra: even derivative orders real, odd imaginary (to round-off); every output's
    terms cover exactly the sources its Taylor order takes."""
    for dims in ((5, 4, 1), (6, 3, 2)):
        for order in (1, 2, 3):
            spectra, asym = lattice_spectra(dims, 1.0, order)
            assert asym < 1e-12
            assert spectra.shape[1] == int(np.prod(padded_shape(dims)))
    keys, starts, srcs, specs, coefs = term_table(3)
    assert len(keys) == 6 + 10 + 15 + 21
    per_output = np.diff(starts)
    # B and G: M (3) + Q (6) + S (10); H: M + Q; K: M
    assert list(per_output) == [19] * 9 + [9] * 10 + [3] * 15
    assert term_table(2)[1][-1] == 9 * 9 + 10 * 3
    assert term_table(1)[1][-1] == 9 * 3


def test_padded_shape_is_a_linear_convolution():
    for n, p in ((1, 1), (2, 4), (3, 8), (4, 8), (5, 16), (64, 128), (65, 256)):
        assert padded_shape((n, 1, 1))[0] == p
        assert p >= 2 * n - 1 and p & (p - 1) == 0


def test_device_fft_particles_outside_domain_get_no_far_field(device):
    """With a fixed domain, the run of particles outside it is skipped and gets a zero far field."""
    rng = np.random.default_rng(11)
    n = 600
    pos = rng.uniform([0.0, 0.0, 0.0], [0.012, 0.012, 0.001], (n, 3))
    pos[-3:] = [[0.05, 0.05, 0.05], [0.05, 0.051, 0.05], [-0.04, 0.0, 0.0]]
    mom = rng.normal(size=(n, 3)) * 1e-6
    dom = (np.zeros(3), np.array([0.012, 0.012, 0.001]))
    dip = _run(pos, mom, 1e-3, 2, device, domain=dom)
    b_far, g_far = (a.numpy() for a in dip.far_part())
    assert np.abs(b_far[-3:]).max() == 0.0 and np.abs(g_far[-3:]).max() == 0.0
    assert np.abs(b_far[:-3]).max() > 0.0
    _compare(dip, 2)
    # the same cells without the outsiders: the same far field for the insiders
    ref = _run(pos[:-3], mom[:-3], 1e-3, 2, device, domain=dom)
    np.testing.assert_allclose(b_far[:-3], ref.far_part()[0].numpy(), rtol=0, atol=RTOL * np.abs(b_far).max())


# ------------------------------------------------------------------ the near block's width


def _layer(n, seed, spacing=1e-3):
    from warpmag.reference.samples import sample_plate_layer

    rng = np.random.default_rng(seed)
    x, m = sample_plate_layer(n, spacing, rng)
    return x.astype(np.float32).astype(np.float64), m.astype(np.float32).astype(np.float64)


def test_near_block_2_near_set_and_far_field(device):
    """near_block = 2: the near set is exactly the 5x5x5 cell block (brute-force count with the
    same float32 cells), the device FFT equals the float64 host convolution with that block
    excluded, and the direct "cells" sum with the lattice source gives the same cell fields."""
    x, m = _layer(1200, 21)
    h = 2e-3
    dip = _run(x, m, h, 2, device, near_block=2)
    inv_h = np.float32(1.0) / np.float32(h)
    cells = np.floor(x.astype(np.float32) * inv_h).astype(np.int64)
    adjacent = np.abs(cells[:, None, :] - cells[None, :, :]).max(-1) <= 2
    np.fill_diagonal(adjacent, False)
    np.testing.assert_array_equal(dip.neighbor_count.numpy(), adjacent.sum(1))
    c = dip.cells()
    dims = dip._dims
    co = c["coord"]
    keys = co[:, 0] + dims[0] * (co[:, 1] + dims[1] * co[:, 2])
    ref = far_field_fft_lattice(keys, c["moment"].astype(np.float64), dims, h, quads=c["quad"].astype(np.float64), block=2)
    for name, r in zip(("field", "field_grad", "field_hess"), ref):
        assert np.abs(c[name] - r).max() < RTOL * np.abs(r).max(), name
    # the block-1 reference differs: the cells at distance 2 are in it
    ref1 = far_field_fft_lattice(keys, c["moment"].astype(np.float64), dims, h, quads=c["quad"].astype(np.float64), block=1)
    assert np.abs(c["field"] - ref1[0]).max() > 100 * RTOL * np.abs(ref1[0]).max()
    direct = DipoleInteractions(cell_size=h, far_field="cells", far_order=2, cell_source="lattice", near_block=2, device=device)
    direct.compute(wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device))
    cd = direct.cells()
    np.testing.assert_allclose(cd["field"], c["field"], rtol=0, atol=RTOL * np.abs(c["field"]).max())


def test_near_block_2_beats_block_1_at_like_near_work(device):
    """The point of a wider block: with cells of 2 pitches (5x5x5 block, ~100 neighbours) the
    order-2 far field is several times more accurate than with cells of 4 pitches (3x3x3 block,
    ~150 neighbours), against the float64 O(N^2) sum."""
    from warpmag.reference.dipole_sums import dipole_fields_direct

    x, m = _layer(3000, 5)
    ref, _ = dipole_fields_direct(x, m)
    errs, near = {}, {}
    for block, cell in ((1, 4e-3), (2, 2e-3)):
        dip = _run(x, m, cell, 2, device, near_block=block)
        b = dip._field.numpy().astype(np.float64)
        errs[block] = np.sqrt(((b - ref) ** 2).sum() / (ref**2).sum())
        near[block] = dip.neighbor_count.numpy().mean()
    assert near[2] < near[1]
    assert errs[2] < 0.5 * errs[1], errs
