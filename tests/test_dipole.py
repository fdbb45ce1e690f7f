"""Dipole-dipole interactions: pair functions, near field, far field (cells, FFT), references."""

import magpylib as magpy
import numpy as np
import pytest
import warp as wp

from warpmag.dipole import DipoleInteractions
from warpmag.reference.dipole_sums import dipole_fields_all_pairs, dipole_fields_direct, dipole_forces_direct
from warpmag.reference.samples import sample_plate_layer
from warpmag.kernels import dipole as kd

K = 1.0e-7  # mu0 / (4 pi) [T·m/A]

# float32 pair maths with float64 sums: a handful of roundings of eps32 = 1.2e-7 per term
FLOAT32_RTOL = 1.0e-5
# float64 numpy against float64 (magpylib, finite differences with step 1e-4 |r|: error ~1e-8)
FLOAT64_RTOL = 1.0e-7
FD_RTOL = 1.0e-6
# Far-field approximation error on the N=300 plate layer at h = 2 spacings. Measured relative
# RMS over seeds 42, 1..4: B 0.0098..0.0109, F 0.0083..0.0098 (near field only: B ~0.10,
# F ~0.016). The bound is ~2x the measurement: room for seeds, not for a worse method.
FAR_B_RMS_BOUND = 0.02
FAR_F_RMS_BOUND = 0.02


@wp.kernel
def _eval_pair_terms(
    m_i: wp.array[wp.vec3],
    m_j: wp.array[wp.vec3],
    r_ij: wp.array[wp.vec3],
    field_out: wp.array[wp.vec3],
    grad_out: wp.array[wp.mat33],
    force_out: wp.array[wp.vec3],
    torque_out: wp.array[wp.vec3],
):
    k = wp.tid()
    field_out[k] = kd.dipole_field(m_j[k], r_ij[k])
    grad_out[k] = kd.dipole_field_gradient(m_j[k], r_ij[k])
    force_out[k] = kd.dipole_pair_force(m_i[k], m_j[k], r_ij[k])
    torque_out[k] = kd.dipole_pair_torque(m_i[k], m_j[k], r_ij[k])


def _pair_terms(m_i, m_j, r, device):
    n = len(r)
    arrs = [wp.array(np.asarray(a, dtype=np.float32), dtype=wp.vec3, device=device) for a in (m_i, m_j, r)]
    out = [
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.mat33, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
    ]
    wp.launch(_eval_pair_terms, dim=n, inputs=arrs, outputs=out, device=device)
    return [o.numpy().astype(np.float64) for o in out]


def _field_np(m, r):
    """Float64 dipole flux density [T], broadcasting over leading axes."""
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    n = r / d
    return K / d**3 * (3.0 * np.sum(m * n, -1, keepdims=True) * n - m)


def _grad_fd(m, r, step):
    """Central finite-difference gradient G[..., a, b] = dB_a/dr_b of ``_field_np``."""
    cols = []
    for b in range(3):
        e = np.zeros(3)
        e[b] = step
        cols.append((_field_np(m, r + e) - _field_np(m, r - e)) / (2.0 * step))
    return np.stack(cols, axis=-1)


def _f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _rel_rms(a, b):
    return np.sqrt(np.sum((a - b) ** 2) / np.sum(b**2))


def _random_pairs(rng, n):
    m_i = rng.normal(size=(n, 3)) * 1e-6
    m_j = rng.normal(size=(n, 3)) * 1e-6
    r = rng.normal(size=(n, 3)) * 1e-3
    return _f32(m_i), _f32(m_j), _f32(r)


def test_dipole_field_on_axis_and_equator(device):
    """Check the field on the dipole axis (2 k m / r^3) and in its equatorial plane (-k m / r^3)."""
    m, r = 2.0e-6, 3.0e-3
    mom = np.array([[0.0, 0.0, m]] * 2)
    off = np.array([[0.0, 0.0, r], [r, 0.0, 0.0]])
    b, _, _, _ = _pair_terms(mom, mom, off, device)
    np.testing.assert_allclose(b[0], [0.0, 0.0, 2.0 * K * m / r**3], rtol=FLOAT32_RTOL, atol=1e-12 * K * m / r**3)
    np.testing.assert_allclose(b[1], [0.0, 0.0, -K * m / r**3], rtol=FLOAT32_RTOL, atol=1e-12 * K * m / r**3)


def test_pair_functions_match_float64(device):
    """Compare field, gradient, force and torque with float64 formulas and finite differences."""
    rng = np.random.default_rng(42)
    m_i, m_j, r = _random_pairs(rng, 64)
    b, g, f, t = _pair_terms(m_i, m_j, r, device)
    b_ref = _field_np(m_j, r)
    step = 1e-4 * np.linalg.norm(r, axis=-1).min()
    g_ref = _grad_fd(m_j, r, step)
    # F_i = grad_x (m_i·B_j(x - x_j)) = G^T m_i, from the finite-difference gradient
    f_ref = np.einsum("nab,na->nb", g_ref, m_i)
    t_ref = np.cross(m_i, b_ref)
    for val, ref in ((b, b_ref), (g, g_ref), (f, f_ref), (t, t_ref)):
        scale = np.linalg.norm(ref.reshape(len(ref), -1), axis=-1)
        err = np.linalg.norm((val - ref).reshape(len(ref), -1), axis=-1)
        assert np.all(err <= FLOAT32_RTOL * scale)


def test_gradient_symmetric_and_traceless(device):
    """Check that the field gradient is symmetric and traceless (curl B = div B = 0)."""
    rng = np.random.default_rng(42)
    m_i, m_j, r = _random_pairs(rng, 64)
    _, g, _, _ = _pair_terms(m_i, m_j, r, device)
    scale = np.linalg.norm(g, axis=(1, 2))
    assert np.all(np.linalg.norm(g - g.transpose(0, 2, 1), axis=(1, 2)) <= FLOAT32_RTOL * scale)
    assert np.all(np.abs(np.trace(g, axis1=1, axis2=2)) <= FLOAT32_RTOL * scale)


def test_head_to_tail_attract_side_by_side_repel(device):
    """Check the two textbook pair forces: -6 k m^2 / r^4 (head to tail), +3 k m^2 / r^4 (side by side)."""
    m, r = 1.5e-6, 2.0e-3
    mom = np.array([[0.0, 0.0, m]] * 2)
    # r_ij = x_i - x_j: i above j on the axis, i beside j along +x
    off = np.array([[0.0, 0.0, r], [r, 0.0, 0.0]])
    _, _, f, t = _pair_terms(mom, mom, off, device)
    unit = K * m * m / r**4
    np.testing.assert_allclose(f[0], [0.0, 0.0, -6.0 * unit], rtol=FLOAT32_RTOL, atol=1e-9 * unit)
    np.testing.assert_allclose(f[1], [3.0 * unit, 0.0, 0.0], rtol=FLOAT32_RTOL, atol=1e-9 * unit)
    np.testing.assert_allclose(t, 0.0, atol=1e-9 * unit * r)


def test_newton_third_law_and_angular_momentum(device):
    """Check F_ij = -F_ji and tau_ij + tau_ji + r_ij x F_ij = 0 for random pairs."""
    rng = np.random.default_rng(42)
    m_i, m_j, r = _random_pairs(rng, 128)
    _, _, f_ij, t_ij = _pair_terms(m_i, m_j, r, device)
    _, _, f_ji, t_ji = _pair_terms(m_j, m_i, -r, device)
    fs = np.linalg.norm(f_ij, axis=1)
    assert np.all(np.linalg.norm(f_ij + f_ji, axis=1) <= FLOAT32_RTOL * fs)
    balance = t_ij + t_ji + np.cross(r, f_ij)
    ts = np.linalg.norm(t_ij, axis=1) + np.linalg.norm(t_ji, axis=1) + np.linalg.norm(r, axis=1) * fs
    assert np.all(np.linalg.norm(balance, axis=1) <= FLOAT32_RTOL * ts)


@pytest.mark.parametrize("dist", [1.0e-6, 1.0e-4, 1.0e-1, 1.0])
def test_pair_functions_at_extreme_scales(device, dist):
    """Check float32 pair terms stay finite and accurate for |r| in 1e-6..1 m and |m| in 1e-12..1e-2."""
    rng = np.random.default_rng(42)
    mags = np.array([1.0e-12, 1.0e-9, 1.0e-4, 1.0e-2])
    mi_mag, mj_mag = np.meshgrid(mags, mags, indexing="ij")
    n = mi_mag.size
    u = rng.normal(size=(3, n, 3))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    m_i = _f32(u[0] * mi_mag.reshape(-1, 1))
    m_j = _f32(u[1] * mj_mag.reshape(-1, 1))
    r = _f32(u[2] * dist)
    b, g, f, _ = _pair_terms(m_i, m_j, r, device)
    d = np.linalg.norm(r, axis=1, keepdims=True)
    nv = r / d
    b_ref = _field_np(m_j, r)
    mn = np.sum(m_j * nv, 1)[:, None, None]
    g_ref = (
        3.0
        * K
        / d[:, :, None] ** 4
        * (
            nv[:, :, None] * m_j[:, None]
            + m_j[:, :, None] * nv[:, None]
            + mn * np.eye(3)
            - 5 * mn * nv[:, :, None] * nv[:, None]
        )
    )
    f_ref = np.einsum("nab,na->nb", g_ref, m_i)
    for val, ref in ((b, b_ref), (g, g_ref), (f, f_ref)):
        v = val.reshape(n, -1)
        rf = ref.reshape(n, -1)
        assert np.all(np.isfinite(v))
        assert np.all(np.linalg.norm(v - rf, axis=1) <= FLOAT32_RTOL * np.linalg.norm(rf, axis=1))


def test_numpy_reference_matches_magpylib_and_pair_force():
    """Check the float64 O(N^2) helpers against magpylib dipoles and the G^T m force."""
    rng = np.random.default_rng(42)
    x = rng.uniform(0.0, 0.01, (40, 3))
    m = rng.normal(size=(40, 3)) * 1e-6
    b, g = dipole_fields_direct(x, m)
    f, t = dipole_forces_direct(x, m)
    b_mp = np.zeros_like(b)
    for j in range(len(x)):
        others = np.delete(np.arange(len(x)), j)
        src = magpy.Collection(*[magpy.misc.Dipole(moment=m[k], position=x[k]) for k in others])
        b_mp[j] = src.getB(x[j])
    np.testing.assert_allclose(b, b_mp, rtol=FLOAT64_RTOL, atol=FLOAT64_RTOL * np.abs(b_mp).max())
    np.testing.assert_allclose(f, np.einsum("nab,na->nb", g, m), rtol=FLOAT64_RTOL, atol=1e-12 * np.abs(f).max())
    np.testing.assert_allclose(t, np.cross(m, b), rtol=FLOAT64_RTOL, atol=1e-12 * np.abs(t).max())
    # gradient against central differences of magpylib's field at particle 0
    step = 1e-7
    src = magpy.Collection(*[magpy.misc.Dipole(moment=m[k], position=x[k]) for k in range(1, len(x))])
    g_fd = np.stack([(src.getB(x[0] + e) - src.getB(x[0] - e)) / (2 * step) for e in np.eye(3) * step], axis=1)
    np.testing.assert_allclose(g[0], g_fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(g_fd).max())


def test_all_pairs_kernel_matches_numpy(device):
    """Compare the O(N^2) Warp reference kernel with the float64 numpy O(N^2) sum."""
    rng = np.random.default_rng(42)
    x, m = sample_plate_layer(150, 1.0e-3, rng)
    x, m = _f32(x), _f32(m)
    out = dipole_fields_all_pairs(
        wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
    )
    b, g, f, t = (a.numpy().astype(np.float64) for a in out)
    b_ref, g_ref = dipole_fields_direct(x, m)
    f_ref, t_ref = dipole_forces_direct(x, m)
    for val, ref in ((b, b_ref), (g, g_ref), (f, f_ref), (t, t_ref)):
        assert _rel_rms(val, ref) <= FLOAT32_RTOL


def _block_mask(x, h):
    """Brute-force Omega: pairs whose float32 cells floor(x * (1/h)) differ by <= 1 on every axis."""
    inv = np.float32(1.0) / np.float32(h)
    c = np.floor(x.astype(np.float32) * inv).astype(np.int64)
    mask = np.abs(c[:, None, :] - c[None, :, :]).max(-1) <= 1
    np.fill_diagonal(mask, False)
    return mask, c


@pytest.mark.parametrize("grid_dim_max", [4, 128])
def test_near_set_matches_cell_block_enumeration(device, grid_dim_max):
    """Check |Omega_i| from the hash grid equals a brute-force 3x3x3 cell-block count, exactly."""
    rng = np.random.default_rng(42)
    h = 1.0e-3
    x = rng.uniform(-4.0 * h, 5.0 * h, (300, 3))
    x[:40, 0] = np.round(x[:40, 0] / h) * h  # points exactly on cell faces, where rounding decides the cell
    x[40:80, 2] = np.round(x[40:80, 2] / h) * h
    x = _f32(x)
    m = _f32(rng.normal(size=(300, 3)) * 1e-6)
    dip = DipoleInteractions(h, far_field="none", grid_dim_max=grid_dim_max, device=device)
    b, g = dip.compute(wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device))
    mask, _ = _block_mask(x, h)
    np.testing.assert_array_equal(dip.neighbor_count.numpy(), mask.sum(1))
    # the near field is the exact sum over that set
    r = x[:, None, :] - x[None, :, :]
    safe = np.where(mask[..., None], r, 1.0)
    b_ref = np.where(mask[..., None], _field_np(m[None], safe), 0.0).sum(1)
    assert _rel_rms(b.numpy().astype(np.float64), b_ref) <= FLOAT32_RTOL


def test_sphere_cutoff_matches_reference(device):
    """Check the |r| < cutoff near rule against the float64 sum with the same cutoff."""
    rng = np.random.default_rng(42)
    x, m = sample_plate_layer(200, 1.0e-3, rng)
    x, m = _f32(x), _f32(m)
    h, cutoff = 3.0e-3, 2.5e-3
    dip = DipoleInteractions(h, far_field="none", cutoff=cutoff, device=device)
    px, pm = wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
    f, t = dip.forces(px, pm)
    f_ref, t_ref = dipole_forces_direct(x, m, cutoff=cutoff)
    assert _rel_rms(f.numpy().astype(np.float64), f_ref) <= FLOAT32_RTOL
    assert _rel_rms(t.numpy().astype(np.float64), t_ref) <= FLOAT32_RTOL


def test_no_far_field_with_cells_covering_system_equals_direct_sum(device):
    """Check far_field='none' with one cell block covering everything equals the O(N^2) sum."""
    rng = np.random.default_rng(42)
    x, m = sample_plate_layer(200, 1.0e-3, rng)
    x, m = _f32(x), _f32(m)
    extent = np.ptp(x, axis=0).max()
    dip = DipoleInteractions(1.01 * extent, far_field="none", device=device)
    px, pm = wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
    f, t = dip.forces(px, pm)
    b, g = dip.compute(px, pm)
    assert np.all(dip.neighbor_count.numpy() == len(x) - 1)
    b_ref, g_ref = dipole_fields_direct(x, m)
    f_ref, t_ref = dipole_forces_direct(x, m)
    for val, ref in ((b, b_ref), (g, g_ref), (f, f_ref), (t, t_ref)):
        assert _rel_rms(val.numpy().astype(np.float64), ref) <= FLOAT32_RTOL


def test_near_field_forces_conserve_momentum(device):
    """Check sum F_i = 0 and sum (tau_i + x_i x F_i) = 0 for the symmetric cell-block near set."""
    rng = np.random.default_rng(42)
    x, m = sample_plate_layer(300, 1.0e-3, rng)
    x, m = _f32(x), _f32(m)
    dip = DipoleInteractions(2.0e-3, far_field="none", device=device)
    f, t = dip.forces(wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device))
    f, t = f.numpy().astype(np.float64), t.numpy().astype(np.float64)
    assert np.linalg.norm(f.sum(0)) <= FLOAT32_RTOL * np.abs(f).sum()
    ang = t + np.cross(x, f)
    assert np.linalg.norm(ang.sum(0)) <= FLOAT32_RTOL * np.abs(ang).sum()


def _cell_far_field_numpy(x, m, h, source, assign):
    """Float64 re-implementation of near + far (``"cells"``, moment/centroid source, taylor/constant)."""
    mask, c = _block_mask(x, h)
    keys, cell_of = np.unique(c, axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
    ncell = len(keys)
    m_cell = np.zeros((ncell, 3))
    np.add.at(m_cell, cell_of, m)
    center = (keys + 0.5) * h
    w = np.einsum("ij,ij->i", m, m_cell[cell_of])
    first = np.zeros((ncell, 3))
    np.add.at(first, cell_of, w[:, None] * (x - center[cell_of]))
    if source == "moment":
        pos = center + np.clip(first / np.sum(m_cell**2, 1, keepdims=True), -0.5 * h, 0.5 * h)
    else:
        offset = np.zeros((ncell, 3))
        np.add.at(offset, cell_of, x - center[cell_of])
        pos = center + offset / np.bincount(cell_of)[:, None]
    far = np.abs(keys[:, None, :] - keys[None, :, :]).max(-1) > 1
    r = pos[:, None, :] - pos[None, :, :]
    r = np.where(far[..., None], r, 1.0)
    b_cell = np.where(far[..., None], _field_np(m_cell[None], r), 0.0).sum(1)
    d = np.linalg.norm(r, axis=-1)[..., None, None]
    nv = r / d[..., 0]
    mn = np.sum(m_cell[None] * nv, -1)[..., None, None]
    mc = np.broadcast_to(m_cell[None], nv.shape)
    g = (
        3
        * K
        / d**4
        * (
            nv[..., :, None] * mc[..., None, :]
            + mc[..., :, None] * nv[..., None, :]
            + mn * np.eye(3)
            - 5 * mn * nv[..., :, None] * nv[..., None, :]
        )
    )
    g_cell = np.where(far[..., None, None], g, 0.0).sum(1)
    rr = x[:, None, :] - x[None, :, :]
    safe = np.where(mask[..., None], rr, 1.0)
    b_near = np.where(mask[..., None], _field_np(m[None], safe), 0.0).sum(1)
    b_far = b_cell[cell_of]
    if assign == "taylor":
        b_far = b_far + np.einsum("nab,nb->na", g_cell[cell_of], x - pos[cell_of])
    return b_near + b_far


@pytest.mark.parametrize("source,assign", [("moment", "taylor"), ("centroid", "constant")])
def test_cell_far_field_matches_numpy_reimplementation(device, source, assign):
    """Check near + far ('cells') against an independent float64 version of the same approximation."""
    rng = np.random.default_rng(42)
    x, m = sample_plate_layer(300, 1.0e-3, rng)
    x, m = _f32(x), _f32(m)
    h = 2.0e-3
    dip = DipoleInteractions(h, far_field="cells", cell_source=source, far_assign=assign, device=device)
    b, _ = dip.compute(wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device))
    ref = _cell_far_field_numpy(x, m, h, source, assign)
    assert _rel_rms(b.numpy().astype(np.float64), ref) <= FLOAT32_RTOL


def test_near_plus_far_cells_error_vs_direct_sum(device):
    """Bound the relative RMS error of B and F (near + cell far field) against the O(N^2) sum."""
    rng = np.random.default_rng(42)
    x, m = sample_plate_layer(300, 1.0e-3, rng)
    x, m = _f32(x), _f32(m)
    px, pm = wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
    b_ref, _ = dipole_fields_direct(x, m)
    f_ref, _ = dipole_forces_direct(x, m)
    err = {}
    for mode in ("none", "cells"):
        dip = DipoleInteractions(2.0e-3, far_field=mode, device=device)
        b = dip.compute(px, pm)[0].numpy().astype(np.float64)
        f = dip.forces(px, pm)[0].numpy().astype(np.float64)
        err[mode] = (_rel_rms(b, b_ref), _rel_rms(f, f_ref))
    assert err["cells"][0] <= FAR_B_RMS_BOUND
    assert err["cells"][1] <= FAR_F_RMS_BOUND
    # the far field is what makes B usable: near-only misses the layer's collective field
    assert err["cells"][0] <= 0.25 * err["none"][0]


def test_fft_far_field_equals_direct_lattice(device):
    """Check the FFT far field equals the direct sum over the same lattice virtual dipoles."""
    rng = np.random.default_rng(42)
    x, m = sample_plate_layer(300, 1.0e-3, rng)
    x = _f32(x + np.array([-4.0e-3, 1.3e-3, -0.7e-3]))  # negative cells too
    m = _f32(m)
    px, pm = wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
    res = {}
    for mode in ("cells", "fft"):
        dip = DipoleInteractions(1.7e-3, far_field=mode, cell_source="lattice", device=device)
        dip.compute(px, pm)
        res[mode] = dip.cells()
    np.testing.assert_array_equal(res["fft"]["coord"], res["cells"]["coord"])
    for key in ("field", "field_grad"):
        assert _rel_rms(res["fft"][key].astype(np.float64), res["cells"][key].astype(np.float64)) <= FLOAT32_RTOL


def test_direct_reference_in_small_chunks_is_the_same_sum(monkeypatch):
    """The O(N^2) reference gives the same field when large N forces fewer rows per chunk."""
    import warpmag.reference.dipole_sums as wd

    rng = np.random.default_rng(5)
    x = rng.uniform(-1e-3, 1e-3, (300, 3))
    m = rng.normal(size=(300, 3)) * 1e-9
    b0, g0 = wd.dipole_fields_direct(x, m)
    monkeypatch.setattr(wd, "_PAIR_BLOCK_ENTRIES", 1000)  # 3 rows per chunk instead of 128
    b1, g1 = wd.dipole_fields_direct(x, m)
    np.testing.assert_allclose(b1, b0, rtol=1e-12, atol=1e-12 * np.abs(b0).max())
    np.testing.assert_allclose(g1, g0, rtol=1e-12, atol=1e-12 * np.abs(g0).max())
