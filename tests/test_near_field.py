"""The near-field loop (``kernels.near_field``) with each of its pair evaluators, against float64
brute-force O(N^2) sums over the same near set Omega_i on random particles.

The near set is enumerated here independently of the hash grid: every pair (i, j != i) whose
float32 cells floor(x * (1/h)) differ by at most ``block`` on every axis, or, with the sphere
rule, whose float32 distance is below the cutoff. Per pair the float64 terms come from numpy
(``warpmag.reference``: point-dipole and charge-pair formulas), summed per particle. The
kernels' float32 pair terms keep ~1e-6 of a term (dipoles: float64 sums; charges: float32 sums,
module docstring of ``kernels.near_field``), so the bounds below are relative RMS over all
particles of 1e-5 (dipoles) and 1e-4 (charges); the neighbour counts are exact.
"""

import numpy as np
import pytest
import warp as wp

from warpmag.constants import MU_0_OVER_4PI as K
from warpmag.dipole import DipoleInteractions
from warpmag.kernels import near_field as knf
from warpmag.reference.dipole_sums import dipole_fields_direct
from warpmag.reference.magnets import charge_pair_field_np, charge_pair_force_torque_np

H = 1.0e-3  # cell size [m]
N = 300
DIPOLE_RTOL = 1.0e-5
CHARGE_RTOL = 1.0e-4


def _rel_rms(a, b):
    return np.sqrt(np.sum((a - b) ** 2) / np.sum(b**2))


def _particles(seed=7, n=N, zero_fraction=0.1):
    """Float32-exact positions over ~4 cells per axis, moments (some zero), charge offsets, radii."""
    rng = np.random.default_rng(seed)
    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
    x = f32(rng.uniform(-1.7 * H, 2.3 * H, (n, 3)))
    m = f32(rng.normal(size=(n, 3)) * 1e-6)
    m[rng.random(n) < zero_fraction] = 0.0
    u = rng.normal(size=(n, 3))
    d = f32(u / np.linalg.norm(u, axis=1, keepdims=True) * rng.uniform(0.5e-4, 2.5e-4, (n, 1)))
    rho = f32(rng.uniform(0.2e-4, 0.8e-4, n))
    radius = f32(rng.uniform(0.1 * H, 0.25 * H, n))
    return x, m, d, rho, radius


def _near_pairs(x, block=1, cutoff=None):
    """(i, j) of every pair of Omega_i, enumerated over all N^2 pairs."""
    if cutoff is None:
        c = np.floor(x * (np.float32(1.0) / np.float32(H))).astype(np.int64)
        mask = np.abs(c[:, None, :] - c[None, :, :]).max(-1) <= block
    else:
        r = x[:, None, :] - x[None, :, :]  # float32, as the kernel forms r
        mask = np.sqrt(np.sum(r * r, -1)) < np.float32(cutoff)
    np.fill_diagonal(mask, False)
    return np.nonzero(mask)


def _dipole_bg(m, r):
    """Float64 field [T] and gradient [T/m] of dipoles m at offsets r, batched (P, 3)."""
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    n = r / d
    mn = np.sum(m * n, -1, keepdims=True)
    b = K / d**3 * (3.0 * mn * n - m)
    g = n[:, :, None] * m[:, None, :] + m[:, :, None] * n[:, None, :] + mn[..., None] * np.eye(3)
    g = 3.0 * K / d[..., None] ** 4 * (g - 5.0 * mn[..., None] * n[:, :, None] * n[:, None, :])
    return b, g


def _softened_bg(m, r, r_min):
    """Float64 softened dipole field and gradient: B(f(r)), (r_min/|r|) G(f) (I - n n^T) inside r_min."""
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    inside = d < r_min[:, None]
    s = np.where(inside, r_min[:, None] / d, 1.0)
    b, g = _dipole_bg(m, r * s)
    n = r / d
    proj = np.eye(3) - np.where(inside[..., None], n[:, :, None] * n[:, None, :], 0.0)
    return b, s[..., None] * g @ proj


def _coulomb_grad(p, r_soft):
    """d(p_a / max(|p|, r_soft)^3) / dp_b, batched."""
    d = np.linalg.norm(p, axis=-1)[:, None, None]
    n = p / d[:, :, 0]
    out = (np.eye(3) - 3.0 * n[:, :, None] * n[:, None, :]) / d**3
    return np.where(d < r_soft[:, None, None], np.eye(3) / r_soft[:, None, None] ** 3, out)


def _charge_grad(m, d, r, r_soft):
    q = np.linalg.norm(m, axis=-1) / (2.0 * np.linalg.norm(d, axis=-1))
    return K * q[:, None, None] * (_coulomb_grad(r - d, r_soft) - _coulomb_grad(r + d, r_soft))


def _per_particle(i, values, n):
    out = np.zeros((n,) + values.shape[1:])
    np.add.at(out, i, values)
    return out


def _wp(a, dtype, device):
    return wp.array(a, dtype=dtype, device=device)


@pytest.mark.parametrize("block", [1, 2])
@pytest.mark.parametrize("softening", [False, True])
def test_point_dipole_block_rule_matches_brute_force(device, block, softening):
    """near_field_dipole, block rule (3^3 and 5^3 cells), plain and softened, against the float64
    sum over the enumerated block; a first call with other moments and no gradient leaves nothing
    stale behind (the evaluator's struct is refilled where its fields change)."""
    x, m, _, _, radius = _particles()
    dip = DipoleInteractions(H, far_field="none", near_block=block, device=device)
    if softening:
        dip.softening_radius = _wp(radius, float, device)
    px = _wp(x, wp.vec3, device)
    dip.bind(px)
    dip.evaluate(_wp(2.0 * m, wp.vec3, device), want_grad=False)
    b, g = dip.evaluate(_wp(m, wp.vec3, device), want_grad=True)
    i, j = _near_pairs(x, block)
    x64, m64 = x.astype(np.float64), m.astype(np.float64)
    r = x64[i] - x64[j]
    if softening:
        bp, gp = _softened_bg(m64[j], r, radius.astype(np.float64)[i] + radius.astype(np.float64)[j])
        assert np.count_nonzero(np.linalg.norm(r, axis=1) < radius[i] + radius[j]) >= 100  # the softened core is exercised
    else:
        bp, gp = _dipole_bg(m64[j], r)
    np.testing.assert_array_equal(dip.neighbor_count.numpy(), np.bincount(i, minlength=N))
    assert _rel_rms(b.numpy().astype(np.float64), _per_particle(i, bp, N)) <= DIPOLE_RTOL
    assert _rel_rms(g.numpy().astype(np.float64), _per_particle(i, gp, N)) <= DIPOLE_RTOL


def test_point_dipole_sphere_rule_matches_brute_force(device):
    """near_field_dipole, sphere rule |r_ij| < cutoff, against the float64 reference sum with the
    same cutoff (``dipole_fields_direct``), and the counts against the enumerated sphere."""
    x, m, _, _, _ = _particles()
    cutoff = 0.8 * H
    dip = DipoleInteractions(H, far_field="none", cutoff=cutoff, device=device)
    b, g = dip.compute(_wp(x, wp.vec3, device), _wp(m, wp.vec3, device))
    i, _ = _near_pairs(x, cutoff=cutoff)
    np.testing.assert_array_equal(dip.neighbor_count.numpy(), np.bincount(i, minlength=N))
    b_ref, g_ref = dipole_fields_direct(x, m, cutoff=cutoff)
    assert _rel_rms(b.numpy().astype(np.float64), b_ref) <= DIPOLE_RTOL
    assert _rel_rms(g.numpy().astype(np.float64), g_ref) <= DIPOLE_RTOL


@pytest.mark.parametrize("block", [1, 2])
def test_charge_field_matches_brute_force(device, block):
    """near_field_charge: the charge pairs' field and gradient (smeared charges), counts with the
    zero-moment neighbours included."""
    x, m, d, rho, _ = _particles()
    dip = DipoleInteractions(H, far_field="none", near_block=block, device=device)
    dip.charge_offsets = _wp(d, wp.vec3, device)
    dip.charge_smear = _wp(rho, float, device)
    dip.bind(_wp(x, wp.vec3, device))
    dip.evaluate(_wp(m, wp.vec3, device), want_grad=False)
    b, g = dip.evaluate(_wp(m, wp.vec3, device), want_grad=True)
    i, j = _near_pairs(x, block)
    np.testing.assert_array_equal(dip.neighbor_count.numpy(), np.bincount(i, minlength=N))
    x64, m64, d64, rho64 = (a.astype(np.float64) for a in (x, m, d, rho))
    r, rs = x64[i] - x64[j], rho64[i] + rho64[j]
    live = np.linalg.norm(m64[j], axis=1) > 0.0
    bp = np.where(live[:, None], charge_pair_field_np(m64[j], d64[j], r, rs), 0.0)
    gp = np.where(live[:, None, None], _charge_grad(m64[j], d64[j], r, rs), 0.0)
    assert _rel_rms(b.numpy().astype(np.float64), _per_particle(i, bp, N)) <= CHARGE_RTOL
    assert _rel_rms(g.numpy().astype(np.float64), _per_particle(i, gp, N)) <= CHARGE_RTOL


@pytest.mark.parametrize("use_far", [0, 1])
def test_charge_wrench_matches_brute_force(device, use_far):
    """near_field_charge_wrench: f_i += sum over Omega_i of the charge-pair force + (G_ext + G_far)^T m_i,
    tau_i likewise; a particle without moment takes nothing."""
    x, m, d, rho, _ = _particles()
    rng = np.random.default_rng(3)
    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731
    b_ext, b_all, b_near = (f32(rng.normal(size=(N, 3)) * 1e-3) for _ in range(3))
    g_ext, g_all, g_near = (f32(rng.normal(size=(N, 3, 3)) * 1e-1) for _ in range(3))
    f0, t0 = f32(rng.normal(size=(N, 3)) * 1e-9), f32(rng.normal(size=(N, 3)) * 1e-12)
    dip = DipoleInteractions(H, far_field="none", device=device)
    px = _wp(x, wp.vec3, device)
    dip.bind(px)
    f, t = _wp(f0, wp.vec3, device), _wp(t0, wp.vec3, device)
    p = knf.ChargeWrenchParams()
    p.moment, p.offset, p.smear = _wp(m, wp.vec3, device), _wp(d, wp.vec3, device), _wp(rho, float, device)
    p.field_ext, p.field_all, p.field_near = (_wp(a, wp.vec3, device) for a in (b_ext, b_all, b_near))
    p.grad_ext, p.grad_all, p.grad_near = (_wp(a, wp.mat33, device) for a in (g_ext, g_all, g_near))
    p.use_far, p.particle_f, p.particle_tau = use_far, f, t
    inputs = [dip._grid.id, dip.query_radius, dip._inv_h, dip.near_block, knf.NEAR_RULE_BLOCK, 0.0, px, p]
    wp.launch(knf.near_field_charge_wrench, dim=N, inputs=inputs, device=device)

    x64, m64, d64, rho64 = (a.astype(np.float64) for a in (x, m, d, rho))
    b_c = b_ext.astype(np.float64) + use_far * (b_all.astype(np.float64) - b_near)
    g_c = g_ext.astype(np.float64) + use_far * (g_all.astype(np.float64) - g_near)
    i, j = _near_pairs(x)
    live = (np.linalg.norm(m64[i], axis=1) > 0.0) & (np.linalg.norm(m64[j], axis=1) > 0.0)
    i, j = i[live], j[live]
    fp, tp = charge_pair_force_torque_np(x64[i] - x64[j], m64[i], d64[i], m64[j], d64[j], rho64[i] + rho64[j])
    f_ref = f0 + np.einsum("nab,na->nb", g_c, m64) + _per_particle(i, fp, N)
    t_ref = t0 + np.cross(m64, b_c) + _per_particle(i, tp, N)
    assert _rel_rms(f.numpy() - f0, f_ref - f0) <= CHARGE_RTOL
    assert _rel_rms(t.numpy() - t0, t_ref - t0) <= CHARGE_RTOL
    dead = np.linalg.norm(m, axis=1) == 0.0
    assert dead.any()
    np.testing.assert_array_equal(f.numpy()[dead], f0[dead])
    np.testing.assert_array_equal(t.numpy()[dead], t0[dead])


def test_one_kernel_per_evaluator_with_stable_names():
    """The factory's kernels carry their evaluator's name (the benchmark and the ptxas table match
    kernels by key); the point dipoles compile apart from the charge pairs."""
    names = {k.key: k.module.name for k in (knf.near_field_dipole, knf.near_field_charge, knf.near_field_charge_wrench)}
    assert list(names) == ["near_field_dipole", "near_field_charge", "near_field_charge_wrench"]
    assert names["near_field_charge"] == names["near_field_charge_wrench"] != names["near_field_dipole"]
