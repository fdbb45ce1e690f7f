"""Far field of the particle dipoles: second- and third-order cells (``far_order=2, 3``) and ``far_every`` reuse."""

import itertools

import numpy as np
import pytest
import warp as wp

import warpmag
from warpmag.dipole import DipoleInteractions
from warpmag.reference.dipole_sums import dipole_fields_direct, dipole_forces_direct
from warpmag.reference.samples import sample_plate_layer
from warpmag.kernels import dipole as kd
from warpmag.kernels import far_field as kf
from warpmag.scene import SceneError, parse_scene

K = 1.0e-7  # mu0 / (4 pi) [T·m/A]

# float32 pair maths with float64 sums, as tests/test_dipole.py
FLOAT32_RTOL = 1.0e-5
# central differences of float64 closed forms with step 1e-4 |r|: truncation ~1e-8 relative
FD_RTOL = 1.0e-6
# Order-2 approximation error on plate layers (N = 300, h = 2 spacings), measured relative RMS
# over seeds 42, 1..5 (benchmarks/bench_far_field.py draws the same layers at larger N):
#   order 1: B 0.0098..0.0122, F 0.0083..0.0101 ("cells" and "fft")
#   order 2: B 0.0054..0.0065, F 0.0029..0.0037
# The bounds sit between the two: order 2 must meet them and order 1 must not.
ORDER2_B_RMS_BOUND = 0.008
ORDER2_F_RMS_BOUND = 0.005
# improvement measured: B 1.8-1.9x, F 2.6-3.0x
ORDER2_B_GAIN = 1.5
ORDER2_F_GAIN = 2.2
# Order-3 error on the same layers (seeds 42, 1..5, "cells" and "fft"):
#   order 2: B 0.0054..0.0065, F 0.0029..0.0037
#   order 3: B 0.0012..0.0016, F 0.0018..0.0024
# B gains 4.0-4.6x, F only 1.50-1.59x: G keeps the terms to second order only (the next ones
# need d^6(1/r); docs/design/dipole.md). Bounds between the two orders, as for order 2.
ORDER3_B_RMS_BOUND = 0.0025
ORDER3_F_RMS_BOUND = 0.0027
ORDER3_B_GAIN = 3.0
ORDER3_F_GAIN = 1.3


def _f32(a):
    return np.asarray(a, dtype=np.float32).astype(np.float64)


def _rel_rms(a, b):
    return float(np.sqrt(np.sum((a - b) ** 2) / np.sum(b**2)))


def _wp(a, dtype, device):
    return wp.array(np.asarray(a, dtype=np.float32), dtype=dtype, device=device)


# ------------------------------------------------------------------ float64 references


def _field_np(m, r):
    """Float64 dipole flux density [T] of moment(s) m at offset(s) r, broadcasting."""
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    n = r / d
    return K / d**3 * (3.0 * np.sum(m * n, -1, keepdims=True) * n - m)


def _derivative_tensors(r):
    """k d^n(1/|r|) for n = 2, 3, 4 as full tensors (..., 3, ..., 3), by explicit index sums.

    An independent construction from warpmag.reference.far_field_fft's helper (which builds single
    components); T2 m is the dipole field, T3 m its gradient, T4 m its second derivatives.
    """
    d = np.linalg.norm(r, axis=-1)
    n = r / d[..., None]
    eye = np.eye(3)
    lead = r.shape[:-1]
    t2 = np.zeros(lead + (3,) * 2)
    t3 = np.zeros(lead + (3,) * 3)
    t4 = np.zeros(lead + (3,) * 4)
    for a, b in itertools.product(range(3), repeat=2):
        t2[..., a, b] = 3 * n[..., a] * n[..., b] - eye[a, b]
    for a, b, c in itertools.product(range(3), repeat=3):
        t3[..., a, b, c] = -15 * n[..., a] * n[..., b] * n[..., c] + 3 * (n[..., a] * eye[b, c] + n[..., b] * eye[a, c] + n[..., c] * eye[a, b])
    for a, b, c, e in itertools.product(range(3), repeat=4):
        nn = (
            n[..., a] * n[..., b] * eye[c, e]
            + n[..., a] * n[..., c] * eye[b, e]
            + n[..., a] * n[..., e] * eye[b, c]
            + n[..., b] * n[..., c] * eye[a, e]
            + n[..., b] * n[..., e] * eye[a, c]
            + n[..., c] * n[..., e] * eye[a, b]
        )
        dd = eye[a, b] * eye[c, e] + eye[a, c] * eye[b, e] + eye[a, e] * eye[b, c]
        t4[..., a, b, c, e] = 105 * n[..., a] * n[..., b] * n[..., c] * n[..., e] - 15 * nn + 3 * dd
    return K * t2 / d[..., None, None] ** 3, K * t3 / d[..., None, None, None] ** 4, K * t4 / d[..., None, None, None, None] ** 5


def _fifth_derivative_tensor(r):
    """k d^5(1/|r|) as a full tensor (..., 3, 3, 3, 3, 3) by explicit index sums.

    r^6 d^5(1/r) = -945 n^5 + 105 (ten n n n d terms) - 15 (fifteen n d d terms).
    """
    d = np.linalg.norm(r, axis=-1)
    n = r / d[..., None]
    eye = np.eye(3)
    t5 = np.zeros(r.shape[:-1] + (3,) * 5)
    for idx in itertools.product(range(3), repeat=5):
        v = -945.0 * np.prod([n[..., i] for i in idx], axis=0)
        for a, b in itertools.combinations(range(5), 2):
            if idx[a] == idx[b]:
                rest = [idx[c] for c in range(5) if c not in (a, b)]
                v = v + 105.0 * n[..., rest[0]] * n[..., rest[1]] * n[..., rest[2]]
        for i in range(5):
            p = [idx[c] for c in range(5) if c != i]
            w = eye[p[0], p[1]] * eye[p[2], p[3]] + eye[p[0], p[2]] * eye[p[1], p[3]] + eye[p[0], p[3]] * eye[p[1], p[2]]
            v = v - 15.0 * w * n[..., idx[i]]
        t5[(Ellipsis,) + idx] = v
    return K * t5 / d[(Ellipsis,) + (None,) * 5] ** 6


def _sym_traceless(q):
    s = 0.5 * (q + np.swapaxes(q, -1, -2))
    return s - np.trace(s, axis1=-2, axis2=-1)[..., None, None] / 3.0 * np.eye(3)


def _cells_and_points(x, m, h, source):
    """Float64 binning as the kernels do it (float32 cell coordinates): per particle its cell
    (N, 3), the occupied cells' keys (M, 3), each particle's cell index (N,), the cells' summed
    moments (M, 3) and expansion points (M, 3): the moment-weighted centre clipped to the cell
    (``"moment"``) or the lattice's common offset from the cell centres (``"lattice"``)."""
    inv = np.float32(1.0) / np.float32(h)
    c = np.floor(x.astype(np.float32) * inv).astype(np.int64)
    keys, cell_of = np.unique(c, axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
    ncell = len(keys)
    m_cell = np.zeros((ncell, 3))
    np.add.at(m_cell, cell_of, m)
    center = (keys + 0.5) * h
    if source == "moment":
        w = np.einsum("ij,ij->i", m, m_cell[cell_of])
        first = np.zeros((ncell, 3))
        np.add.at(first, cell_of, w[:, None] * (x - center[cell_of]))
        pos = center + np.clip(first / np.sum(m_cell**2, 1, keepdims=True), -0.5 * h, 0.5 * h)
    else:
        pos = center + (x - center[cell_of]).mean(0)
    return c, keys, cell_of, m_cell, pos


def _near_numpy(x, m, c):
    """Exact dipole field and gradient at each particle from the others in its 27-cell block."""
    near = np.abs(c[:, None, :] - c[None, :, :]).max(-1) <= 1
    np.fill_diagonal(near, False)
    rr = np.where(near[..., None], x[:, None, :] - x[None, :, :], 1.0)
    t2n, t3n, _ = _derivative_tensors(rr)
    wn = near.astype(float)
    return np.einsum("ij,ijab,jb->ia", wn, t2n, m), np.einsum("ij,ijabc,jb->iac", wn, t3n, m)


def _cells_order2_numpy(x, m, h, source):
    """Float64 re-implementation of near + far at order 2 (``"cells"``, moment or lattice source).

    Returns (B (N, 3), G (N, 3, 3)): exact near field over the 27-cell block plus the far field
    of every outside cell's M and Q at the cell point, Taylor-expanded to second order.
    """
    c, keys, cell_of, m_cell, pos = _cells_and_points(x, m, h, source)
    ncell = len(keys)
    q = np.zeros((ncell, 3, 3))
    np.add.at(q, cell_of, m[:, :, None] * (x - pos[cell_of])[:, None, :])
    q = _sym_traceless(q)
    far = np.abs(keys[:, None, :] - keys[None, :, :]).max(-1) > 1
    r = pos[:, None, :] - pos[None, :, :]
    r = np.where(far[..., None], r, 1.0)
    t2, t3, t4 = _derivative_tensors(r)
    w = far.astype(float)
    b_cell = np.einsum("ts,tsab,sb->ta", w, t2, m_cell) - np.einsum("ts,tsabc,sbc->ta", w, t3, q)
    g_cell = np.einsum("ts,tsabc,sb->tac", w, t3, m_cell) - np.einsum("ts,tsabcd,sbc->tad", w, t4, q)
    h_cell = np.einsum("ts,tsabcd,sb->tacd", w, t4, m_cell)  # [t, a, c, d] = d2 B_a / dx_c dx_d
    d = x - pos[cell_of]
    hd = np.einsum("iacd,ic->iad", h_cell[cell_of], d)
    b_far = b_cell[cell_of] + np.einsum("iab,ib->ia", g_cell[cell_of], d) + 0.5 * np.einsum("iad,id->ia", hd, d)
    g_far = g_cell[cell_of] + hd
    b_near, g_near = _near_numpy(x, m, c)
    return b_near + b_far, g_near + g_far


def _cells_order3_numpy(x, m, h, source):
    """Float64 re-implementation of near + far at order 3 (``"cells"``, moment or lattice source).

    As ``_cells_order2_numpy`` plus the full second moment S_bcd = sum m_b d_c d_d about the
    cell point (not reduced: only its symmetric traceless part may matter), in B and G, the first
    moment in H, and the third derivatives K = T5 M with a third-order Taylor step.
    """
    c, keys, cell_of, m_cell, pos = _cells_and_points(x, m, h, source)
    ncell = len(keys)
    dj = x - pos[cell_of]
    q = np.zeros((ncell, 3, 3))
    np.add.at(q, cell_of, m[:, :, None] * dj[:, None, :])
    s2 = np.zeros((ncell, 3, 3, 3))
    np.add.at(s2, cell_of, m[:, :, None, None] * dj[:, None, :, None] * dj[:, None, None, :])
    far = np.abs(keys[:, None, :] - keys[None, :, :]).max(-1) > 1
    r = pos[:, None, :] - pos[None, :, :]
    r = np.where(far[..., None], r, 1.0)
    t2, t3, t4 = _derivative_tensors(r)
    t5 = _fifth_derivative_tensor(r)
    w = far.astype(float)
    b_cell = (
        np.einsum("ts,tsab,sb->ta", w, t2, m_cell)
        - np.einsum("ts,tsabc,sbc->ta", w, t3, q)
        + 0.5 * np.einsum("ts,tsabcd,sbcd->ta", w, t4, s2)
    )
    g_cell = (
        np.einsum("ts,tsabe,sb->tae", w, t3, m_cell)
        - np.einsum("ts,tsabce,sbc->tae", w, t4, q)
        + 0.5 * np.einsum("ts,tsabcde,sbcd->tae", w, t5, s2)
    )
    h_cell = np.einsum("ts,tsabcd,sb->tacd", w, t4, m_cell) - np.einsum("ts,tsabcde,sbc->tade", w, t5, q)
    k_cell = np.einsum("ts,tsabcde,sb->tacde", w, t5, m_cell)  # [t, a, c, d, e] = d3 B_a / dx_c dx_d dx_e
    d = x - pos[cell_of]
    hd = np.einsum("iacd,ic->iad", h_cell[cell_of], d)
    kdd = np.einsum("iacde,id,ie->iac", k_cell[cell_of], d, d)
    b_far = (
        b_cell[cell_of]
        + np.einsum("iab,ib->ia", g_cell[cell_of], d)
        + 0.5 * np.einsum("iad,id->ia", hd, d)
        + np.einsum("iac,ic->ia", kdd, d) / 6.0
    )
    g_far = g_cell[cell_of] + hd + 0.5 * kdd
    b_near, g_near = _near_numpy(x, m, c)
    return b_near + b_far, g_near + g_far


# ------------------------------------------------------------------ pair functions


@wp.kernel
def _eval_far_terms(
    m: wp.array[wp.vec3],
    q: wp.array[wp.mat33],
    r: wp.array[wp.vec3],
    b_out: wp.array[wp.vec3],
    g_out: wp.array[wp.mat33],
    h_out: wp.array2d[wp.float64],
    b_dip_out: wp.array[wp.vec3],
    g_dip_out: wp.array[wp.mat33],
):
    k = wp.tid()
    b, g, h = kf.far_pair_order2(m[k], q[k], r[k])
    b_out[k] = b
    g_out[k] = g
    for c in range(10):
        h_out[k, c] = h[c]
    b_dip_out[k] = kd.dipole_field(m[k], r[k])
    g_dip_out[k] = kd.dipole_field_gradient(m[k], r[k])


_SYM3 = list(itertools.combinations_with_replacement(range(3), 3))


def _far_terms(m, q, r, device):
    """far_pair_order2 on the device: B, G, H as (n, 3, 3, 3) [c, a, d], and the plain dipole B, G."""
    n = len(r)
    out = [
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.mat33, device=device),
        wp.zeros((n, 10), dtype=wp.float64, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.mat33, device=device),
    ]
    wp.launch(_eval_far_terms, dim=n, inputs=[_wp(m, wp.vec3, device), _wp(q, wp.mat33, device), _wp(r, wp.vec3, device)], outputs=out, device=device)
    b, g, h10, b_dip, g_dip = (o.numpy().astype(np.float64) for o in out)
    h = np.zeros((n, 3, 3, 3))
    for k, idx in enumerate(_SYM3):
        for perm in set(itertools.permutations(idx)):
            h[(slice(None),) + perm] = h10[:, k]
    return b, g, h, b_dip, g_dip


def _first_moment_field_fd(q_full, r, step):
    """B of a first moment by differences of dipole fields: -sum_c d/dr_c B_dip(Q[:, c], r)."""
    out = 0.0
    for c in range(3):
        e = np.zeros(3)
        e[c] = step
        out = out - (_field_np(q_full[..., :, c], r + e) - _field_np(q_full[..., :, c], r - e)) / (2.0 * step)
    return out


def _scale_err(val, ref):
    n = len(ref)
    return np.linalg.norm((val - ref).reshape(n, -1), axis=1), np.linalg.norm(ref.reshape(n, -1), axis=1)


def test_far_pair_terms_match_finite_differences(device):
    """Check far_pair_order2 against float64 central differences of the dipole field.

    B and G of the dipole part equal dipole_field / dipole_field_gradient; the first-moment
    part is fed the symmetric traceless part of a random full Q while the reference uses the
    full Q: equal values confirm that only that part radiates. H must be the derivative of G and
    traceless (B is a vacuum field); G symmetric and traceless.
    """
    rng = np.random.default_rng(42)
    n = 64
    m = _f32(rng.normal(size=(n, 3)) * 1e-6)
    q_full = _f32(rng.normal(size=(n, 3, 3)) * 1e-10)
    q = _f32(_sym_traceless(q_full))
    r = _f32(rng.normal(size=(n, 3)) * 3e-3)
    b, g, hess, b_dip, g_dip = _far_terms(m, q, r, device)
    step = 1e-4 * np.linalg.norm(r, axis=-1).min()

    def b_ref_at(rr):
        return _field_np(m, rr) + _first_moment_field_fd(q_full, rr, step)

    b_ref = b_ref_at(r)
    g_ref = np.stack([(b_ref_at(r + e) - b_ref_at(r - e)) / (2 * step) for e in np.eye(3) * step], -1)
    # hess[k, c][a, d] = d/dx_c of the dipole part of G[a, d], from its closed form
    h_ref = np.zeros((n, 3, 3, 3))
    for c in range(3):
        e = np.zeros(3)
        e[c] = step
        gp = np.einsum("nabd,nb->nad", _derivative_tensors(r + e)[1], m)
        gm = np.einsum("nabd,nb->nad", _derivative_tensors(r - e)[1], m)
        h_ref[:, c] = (gp - gm) / (2 * step)
    for val, ref in ((b, b_ref), (g, g_ref), (hess, h_ref)):
        err, scale = _scale_err(val, ref)
        assert np.all(err <= FLOAT32_RTOL * scale + FD_RTOL * scale)
    # with q = 0 the dipole part is the pair function's
    b0, g0, _, _, _ = _far_terms(m, np.zeros_like(q), r, device)
    for val, ref in ((b0, b_dip), (g0, g_dip)):
        err, scale = _scale_err(val, ref)
        assert np.all(err <= FLOAT32_RTOL * scale)
    gs = np.linalg.norm(g, axis=(1, 2))
    assert np.all(np.linalg.norm(g - g.transpose(0, 2, 1), axis=(1, 2)) <= FLOAT32_RTOL * gs)
    assert np.all(np.abs(np.trace(g, axis1=1, axis2=2)) <= FLOAT32_RTOL * gs)
    hs = np.linalg.norm(hess.reshape(n, -1), axis=1)
    assert np.all(np.abs(np.einsum("ncaa->nc", hess)).max(1) <= FLOAT32_RTOL * hs)


@wp.kernel
def _eval_far_terms3(
    m: wp.array[wp.vec3],
    q: wp.array[wp.mat33],
    so: wp.array[kf.vec10f],
    r: wp.array[wp.vec3],
    b_out: wp.array[wp.vec3],
    g_out: wp.array[wp.mat33],
    h_out: wp.array2d[wp.float64],
    k_out: wp.array2d[wp.float64],
):
    i = wp.tid()
    b, g, h, k = kf.far_pair_order3(m[i], q[i], so[i], r[i])
    b_out[i] = b
    g_out[i] = g
    for c in range(10):
        h_out[i, c] = h[c]
    for c in range(15):
        k_out[i, c] = k[c]


_SYM4 = list(itertools.combinations_with_replacement(range(3), 4))


def _sym_full(distinct, table):
    out = np.zeros(distinct.shape[:-1] + (3,) * len(table[0]))
    for k, idx in enumerate(table):
        for perm in set(itertools.permutations(idx)):
            out[(Ellipsis,) + perm] = distinct[..., k]
    return out


def _stf3(s_full):
    """Symmetric traceless part of S_bcd (symmetric in c, d), as the 10 sorted components."""
    sym = (s_full + np.einsum("...bcd->...cbd", s_full) + np.einsum("...bcd->...cdb", s_full)) / 3.0  # S_abc + S_bac + S_cab
    v = np.einsum("...abb->...a", sym)
    eye = np.eye(3)
    stf = sym - (np.einsum("ab,...c->...abc", eye, v) + np.einsum("ac,...b->...abc", eye, v) + np.einsum("bc,...a->...abc", eye, v)) / 5.0
    return np.stack([stf[(Ellipsis,) + idx] for idx in _SYM3], -1)


def _far_terms3(m, q, so10, r, device):
    """far_pair_order3 on the device: B, G, H as (n, 3, 3, 3), K as (n, 3, 3, 3, 3) (full)."""
    n = len(r)
    out = [
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.mat33, device=device),
        wp.zeros((n, 10), dtype=wp.float64, device=device),
        wp.zeros((n, 15), dtype=wp.float64, device=device),
    ]
    so = wp.array(np.asarray(so10, dtype=np.float32), dtype=kf.vec10f, device=device)
    wp.launch(_eval_far_terms3, dim=n, inputs=[_wp(m, wp.vec3, device), _wp(q, wp.mat33, device), so, _wp(r, wp.vec3, device)], outputs=out, device=device)
    b, g, h10, k15 = (o.numpy().astype(np.float64) for o in out)
    return b, g, _sym_full(h10, _SYM3), _sym_full(k15, _SYM4)


def test_far_pair_order3_matches_finite_differences(device):
    """Check far_pair_order3 against float64 closed forms and central differences.

    The reference B is T2 M - T3 Q + 1/2 T4 S with the full (unsymmetrised, with traces) Q and S,
    while the kernel gets their symmetric traceless parts: equal values confirm that only those
    radiate. G is the derivative of that B; H the derivative of the M and Q parts of G; K the
    derivative of H's M part. G symmetric and traceless, H and K traceless (vacuum field).
    """
    rng = np.random.default_rng(42)
    n = 64
    m = _f32(rng.normal(size=(n, 3)) * 1e-6)
    q_full = _f32(rng.normal(size=(n, 3, 3)) * 1e-10)
    d = rng.normal(size=(n, 3, 3))  # three offsets per source: S symmetric in its last two indices
    s_full = np.einsum("njb,njc,njd->nbcd", rng.normal(size=(n, 3, 3)), d, d) * 1e-12
    q = _f32(_sym_traceless(q_full))
    so10 = _f32(_stf3(s_full))
    r = _f32(rng.normal(size=(n, 3)) * 3e-3)
    b, g, hess, k3 = _far_terms3(m, q, so10, r, device)
    step = 1e-4 * np.linalg.norm(r, axis=-1).min()

    def b_ref_at(rr, with_s=True):
        t2, t3, t4 = _derivative_tensors(rr)
        out = np.einsum("nab,nb->na", t2, m) - np.einsum("nabc,nbc->na", t3, q_full)
        return out + 0.5 * np.einsum("nabcd,nbcd->na", t4, s_full) if with_s else out

    def g_mq_at(rr):
        t2, t3, t4 = _derivative_tensors(rr)
        return np.einsum("nabe,nb->nae", t3, m) - np.einsum("nabce,nbc->nae", t4, q_full)

    def fd(fun):
        return np.stack([(fun(r + e) - fun(r - e)) / (2 * step) for e in np.eye(3) * step], -1)

    b_ref = b_ref_at(r)
    g_ref = fd(b_ref_at)
    h_ref = fd(g_mq_at)  # [n, a, e, c] = d/dx_c of G_ae, fully symmetric
    k_ref = fd(lambda rr: np.einsum("nabcd,nb->nacd", _derivative_tensors(rr)[2], m))
    for val, ref in ((b, b_ref), (g, g_ref), (hess, h_ref), (k3, k_ref)):
        err, scale = _scale_err(val, ref)
        assert np.all(err <= FLOAT32_RTOL * scale + FD_RTOL * scale)
    # the S terms matter in this test: without them B misses by far more than the tolerance
    err, scale = _scale_err(b_ref_at(r, with_s=False), b_ref)
    assert np.median(err / scale) > 100 * (FLOAT32_RTOL + FD_RTOL)
    # with S = 0 the B, G, H of the order-2 pair function come out (K is new)
    b2, g2, h2, _, _ = _far_terms(m, q, r, device)
    b0, g0, h0, _ = _far_terms3(m, q, np.zeros_like(so10), r, device)
    for val, ref in ((b0, b2), (g0, g2)):
        err, scale = _scale_err(val, ref)
        assert np.all(err <= FLOAT32_RTOL * scale)
    # order 2's H lacks the first-moment part that order 3 adds: compare the M part alone
    h0m = _far_terms3(m, np.zeros_like(q), np.zeros_like(so10), r, device)[2]
    err, scale = _scale_err(h0m, h2)
    assert np.all(err <= FLOAT32_RTOL * scale)
    gs = np.linalg.norm(g, axis=(1, 2))
    assert np.all(np.linalg.norm(g - g.transpose(0, 2, 1), axis=(1, 2)) <= FLOAT32_RTOL * gs)
    assert np.all(np.abs(np.trace(g, axis1=1, axis2=2)) <= FLOAT32_RTOL * gs)
    hs = np.linalg.norm(hess.reshape(n, -1), axis=1)
    assert np.all(np.abs(np.einsum("ncaa->nc", hess)).max(1) <= FLOAT32_RTOL * hs)
    ks = np.linalg.norm(k3.reshape(n, -1), axis=1)
    assert np.all(np.abs(np.einsum("nabcc->nab", k3)).reshape(n, -1).max(1) <= FLOAT32_RTOL * ks)


def test_second_moment_expansion_converges_at_third_order(device):
    """Check that M + Q + S of a cluster converges as (size/R)^3 (as test_first_moment_... for order 2).

    Same cluster and directions: halving the size must divide the order-3 error by ~8.
    """
    rng = np.random.default_rng(42)
    mom = (np.array([0.0, 0.0, 1.0]) + 0.5 * rng.normal(size=(8, 3))) * 1e-6
    off = rng.normal(size=(8, 3))
    u = rng.normal(size=(30, 3))
    targets = 1e-2 * u / np.linalg.norm(u, axis=1, keepdims=True)
    errs = []
    for size in (0.5e-3, 0.25e-3):
        d = off * size
        q = _sym_traceless(np.einsum("jb,jc->bc", mom, d))
        so10 = _stf3(np.einsum("jb,jc,jd->bcd", mom, d, d))
        exact = sum(_field_np(mom[j], targets - d[j]) for j in range(len(mom)))
        b3, _, _, _ = _far_terms3(np.tile(mom.sum(0), (30, 1)), np.tile(q, (30, 1, 1)), np.tile(so10, (30, 1)), targets, device)
        errs.append(np.linalg.norm(b3 - exact) / np.linalg.norm(exact))
    ratio = errs[0] / errs[1]
    assert 7.0 < ratio < 9.0, ratio


def test_first_moment_expansion_converges_at_second_order(device):
    """Check that dipole + first moment of a cluster converges as (size/R)^2, the dipole alone as (size/R).

    A cluster of 8 dipoles (along z with 50 % noise, offsets ~s, not centred on x_s), seen
    from 30 random directions at R = 10 mm: halving s from 0.5 mm must quarter the order-2
    error and only halve the order-1 error (measured ratios 2.06 and 4.00).
    """
    rng = np.random.default_rng(42)
    mom = (np.array([0.0, 0.0, 1.0]) + 0.5 * rng.normal(size=(8, 3))) * 1e-6
    off = rng.normal(size=(8, 3))
    u = rng.normal(size=(30, 3))
    targets = 1e-2 * u / np.linalg.norm(u, axis=1, keepdims=True)
    errs = {1: [], 2: []}
    for size in (0.5e-3, 0.25e-3):
        d = off * size
        q = _sym_traceless(np.einsum("jb,jc->bc", mom, d))
        exact = sum(_field_np(mom[j], targets - d[j]) for j in range(len(mom)))
        dip = _field_np(mom.sum(0), targets)
        b2, _, _, _, _ = _far_terms(np.tile(mom.sum(0), (30, 1)), np.tile(q, (30, 1, 1)), targets, device)
        errs[1].append(np.linalg.norm(dip - exact) / np.linalg.norm(exact))
        errs[2].append(np.linalg.norm(b2 - exact) / np.linalg.norm(exact))
    ratio1 = errs[1][0] / errs[1][1]
    ratio2 = errs[2][0] / errs[2][1]
    assert 1.8 < ratio1 < 2.4, ratio1
    assert 3.6 < ratio2 < 4.4, ratio2
    assert errs[2][1] < 0.2 * errs[1][1]


# ------------------------------------------------------------------ order 2 on particle sets


def _layer(n, seed, device, shift=(0.0, 0.0, 0.0)):
    rng = np.random.default_rng(seed)
    x, m = sample_plate_layer(n, 1.0e-3, rng)
    x, m = _f32(x + np.asarray(shift)), _f32(m)
    return x, m, wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)


@pytest.mark.parametrize("source", ["moment", "lattice"])
def test_order2_cells_match_numpy_reimplementation(device, source):
    """Check near + far at order 2 (B and G per particle) against an independent float64 version."""
    x, m, px, pm = _layer(300, 42, device, shift=(-4.0e-3, 1.3e-3, -0.7e-3))
    h = 2.0e-3
    dip = DipoleInteractions(h, far_field="cells", far_order=2, cell_source=source, device=device)
    b, g = dip.compute(px, pm)
    b_ref, g_ref = _cells_order2_numpy(x, m, h, source)
    assert _rel_rms(b.numpy().astype(np.float64), b_ref) <= FLOAT32_RTOL
    assert _rel_rms(g.numpy().astype(np.float64), g_ref) <= FLOAT32_RTOL
    # the far part alone is what order 2 changes; it must match to float32 as well
    b_far = dip.far_part()[0].numpy().astype(np.float64)
    near = DipoleInteractions(h, far_field="none", device=device).compute(px, pm)[0].numpy().astype(np.float64)
    assert _rel_rms(b_far, b_ref - near) <= 10 * FLOAT32_RTOL


@pytest.mark.parametrize("source", ["moment", "lattice"])
def test_order3_cells_match_numpy_reimplementation(device, source):
    """Check near + far at order 3 (B and G per particle) against an independent float64 version."""
    x, m, px, pm = _layer(300, 42, device, shift=(-4.0e-3, 1.3e-3, -0.7e-3))
    h = 2.0e-3
    dip = DipoleInteractions(h, far_field="cells", far_order=3, cell_source=source, device=device)
    b, g = dip.compute(px, pm)
    b_ref, g_ref = _cells_order3_numpy(x, m, h, source)
    assert _rel_rms(b.numpy().astype(np.float64), b_ref) <= FLOAT32_RTOL
    assert _rel_rms(g.numpy().astype(np.float64), g_ref) <= FLOAT32_RTOL
    b_far = dip.far_part()[0].numpy().astype(np.float64)
    near = DipoleInteractions(h, far_field="none", device=device).compute(px, pm)[0].numpy().astype(np.float64)
    assert _rel_rms(b_far, b_ref - near) <= 10 * FLOAT32_RTOL
    # order 3 differs from order 2 by far more than the tolerance (so the comparison tests it)
    b2 = _cells_order2_numpy(x, m, h, source)[0]
    assert _rel_rms(b2 - near, b_ref - near) > 100 * FLOAT32_RTOL


@pytest.mark.parametrize("mode", ["cells", "fft"])
@pytest.mark.parametrize("seed", [42, 3])
def test_order3_error_bound_and_gain_over_order2(device, mode, seed):
    """Bound the order-3 relative RMS error of B and F against the float64 O(N^2) sum.

    Order 2 must miss the same bounds, and order 3 must beat it on the same particles: by 3x in
    B; in F only by 1.3x (measured 1.5-1.6x: G keeps terms to second order, one less than B).
    """
    x, m, px, pm = _layer(300, seed, device)
    b_ref, _ = dipole_fields_direct(x, m)
    f_ref, _ = dipole_forces_direct(x, m)
    err = {}
    for order in (2, 3):
        dip = DipoleInteractions(2.0e-3, far_field=mode, far_order=order, device=device)
        f, _ = dip.forces(px, pm)
        err[order] = (_rel_rms(dip._field.numpy().astype(np.float64), b_ref), _rel_rms(f.numpy().astype(np.float64), f_ref))
    assert err[3][0] <= ORDER3_B_RMS_BOUND and err[3][1] <= ORDER3_F_RMS_BOUND, err
    assert err[2][0] > ORDER3_B_RMS_BOUND and err[2][1] > ORDER3_F_RMS_BOUND, err
    assert err[2][0] >= ORDER3_B_GAIN * err[3][0], err
    assert err[2][1] >= ORDER3_F_GAIN * err[3][1], err


@pytest.mark.parametrize("mode", ["cells", "fft"])
@pytest.mark.parametrize("seed", [42, 3])
def test_order2_error_bound_and_gain_over_order1(device, mode, seed):
    """Bound the order-2 relative RMS error of B and F against the float64 O(N^2) sum.

    Order 1 must miss the same bounds (so they test the order), and order 2 must beat it by a
    clear factor on the same particles.
    """
    x, m, px, pm = _layer(300, seed, device)
    b_ref, _ = dipole_fields_direct(x, m)
    f_ref, _ = dipole_forces_direct(x, m)
    err = {}
    for order in (1, 2):
        dip = DipoleInteractions(2.0e-3, far_field=mode, far_order=order, device=device)
        f, _ = dip.forces(px, pm)
        err[order] = (_rel_rms(dip._field.numpy().astype(np.float64), b_ref), _rel_rms(f.numpy().astype(np.float64), f_ref))
    assert err[2][0] <= ORDER2_B_RMS_BOUND and err[2][1] <= ORDER2_F_RMS_BOUND, err
    assert err[1][0] > ORDER2_B_RMS_BOUND and err[1][1] > ORDER2_F_RMS_BOUND, err
    assert err[1][0] >= ORDER2_B_GAIN * err[2][0], err
    assert err[1][1] >= ORDER2_F_GAIN * err[2][1], err


def test_order3_fft_equals_direct_lattice(device):
    """Check the order-3 FFT (second moments, third derivatives) equals the direct lattice sum."""
    x, m, px, pm = _layer(300, 42, device, shift=(-4.0e-3, 1.3e-3, -0.7e-3))
    res, fields = {}, {}
    for mode in ("cells", "fft"):
        dip = DipoleInteractions(1.7e-3, far_field=mode, far_order=3, cell_source="lattice", device=device)
        b, g = dip.compute(px, pm)
        res[mode] = dip.cells()
        fields[mode] = (b.numpy().astype(np.float64), g.numpy().astype(np.float64))
    np.testing.assert_array_equal(res["fft"]["coord"], res["cells"]["coord"])
    np.testing.assert_array_equal(res["fft"]["quad"], res["cells"]["quad"])
    np.testing.assert_array_equal(res["fft"]["oct"], res["cells"]["oct"])
    assert np.abs(res["cells"]["oct"]).max() > 0.0
    # the stored second moment is symmetric and traceless
    o = res["cells"]["oct"].astype(np.float64)
    assert np.abs(o - o.transpose(0, 2, 1, 3)).max() == 0.0
    assert np.abs(np.einsum("tabb->ta", o)).max() <= 1e-5 * np.abs(o).max()
    for key in ("field", "field_grad", "field_hess", "field_d3"):
        assert _rel_rms(res["fft"][key].astype(np.float64), res["cells"][key].astype(np.float64)) <= FLOAT32_RTOL, key
    for a, b in zip(fields["fft"], fields["cells"]):
        assert _rel_rms(a, b) <= FLOAT32_RTOL


def test_order2_fft_equals_direct_lattice(device):
    """Check the order-2 FFT (first moments, second derivatives) equals the direct lattice sum."""
    x, m, px, pm = _layer(300, 42, device, shift=(-4.0e-3, 1.3e-3, -0.7e-3))
    res, fields = {}, {}
    for mode in ("cells", "fft"):
        dip = DipoleInteractions(1.7e-3, far_field=mode, far_order=2, cell_source="lattice", device=device)
        b, g = dip.compute(px, pm)
        res[mode] = dip.cells()
        fields[mode] = (b.numpy().astype(np.float64), g.numpy().astype(np.float64))
    np.testing.assert_array_equal(res["fft"]["coord"], res["cells"]["coord"])
    np.testing.assert_array_equal(res["fft"]["quad"], res["cells"]["quad"])
    assert np.abs(res["cells"]["quad"]).max() > 0.0
    for key in ("field", "field_grad", "field_hess"):
        assert _rel_rms(res["fft"][key].astype(np.float64), res["cells"][key].astype(np.float64)) <= FLOAT32_RTOL, key
    for a, b in zip(fields["fft"], fields["cells"]):
        assert _rel_rms(a, b) <= FLOAT32_RTOL


@pytest.mark.parametrize("order", [1, 2, 3])
def test_one_particle_per_cell_is_exact(device, order):
    """With one particle per cell the expansion is exact: near + far equals the O(N^2) sum.

    Each cell's point is its particle (moment-weighted centre), so the first moment and the
    Taylor offsets vanish and every order must reproduce the direct sum to float32 rounding.
    """
    rng = np.random.default_rng(42)
    h = 1.0e-3
    cells = np.stack(np.meshgrid(np.arange(9), np.arange(9), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
    x = _f32((cells + rng.uniform(0.1, 0.9, cells.shape)) * h)
    m = _f32(rng.normal(size=x.shape) * 1e-6)
    px, pm = wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
    dip = DipoleInteractions(h, far_field="cells", far_order=order, device=device)
    b, g = dip.compute(px, pm)
    b_ref, g_ref = dipole_fields_direct(x, m)
    assert _rel_rms(b.numpy().astype(np.float64), b_ref) <= FLOAT32_RTOL
    assert _rel_rms(g.numpy().astype(np.float64), g_ref) <= FLOAT32_RTOL
    # the far field matters here: without it B is far off the bound
    assert _rel_rms(dip._near_field.numpy().astype(np.float64), b_ref) > 100 * FLOAT32_RTOL


@pytest.mark.parametrize("mode", ["cells", "fft"])
def test_far_forces_obey_newtons_third_law(device, mode):
    """Check the net force of two separated clusters vanishes to float32 at both orders.

    Near pairs cancel exactly. Far pairs cancel cell pair by cell pair: at order 1 the cells
    interact as point dipoles M_t, M_s; at order 2 the extra terms pair up, the force of Q_s on
    M_t (first-moment gradient) against that of M_t on Q_s (the H step of G at the particles),
    both -d4(1/R) : M Q; at order 3 likewise S_s on M_t (in G) against M_t on S_s (K step),
    and Q_s on Q_t (in H) with Q_t on Q_s. A wrong sign or a missing term leaves an imbalance of the order of the
    far-field error (1e-3 of the clusters' mutual force); float32 leaves ~2e-5.
    """
    rng = np.random.default_rng(42)
    xa, ma = sample_plate_layer(64, 1.0e-3, rng)
    xb, mb = sample_plate_layer(64, 1.0e-3, rng)
    xb = xb + np.array([13.0e-3, 2.0e-3, 0.0])  # >= 3 cells apart at h = 2 mm: all A-B pairs are far pairs
    x, m = _f32(np.vstack([xa, xb])), _f32(np.vstack([ma, mb]))
    px, pm = wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
    f_ref, _ = dipole_forces_direct(x, m)
    f_ab = f_ref[:64].sum(0)  # net force of B on A (A's internal forces cancel)
    for order in (1, 2, 3):
        dip = DipoleInteractions(2.0e-3, far_field=mode, far_order=order, device=device)
        f = dip.forces(px, pm)[0].numpy().astype(np.float64)
        imbalance = np.linalg.norm(f.sum(0)) / np.linalg.norm(f_ab)
        assert imbalance < 1.0e-4, (order, imbalance)
        # the far part carries the mutual force (within the ~3 % error of the second moment at
        # orders 1 and 2): a far field that dropped it would balance trivially
        assert np.linalg.norm(f[:64].sum(0) - f_ab) < 0.1 * np.linalg.norm(f_ab)


# ------------------------------------------------------------------ far_every


def test_defaults_and_argument_validation():
    """Default to the paper's method (order 1, far field every call) and reject bad settings."""
    dip = DipoleInteractions(1e-3, far_field="cells", device="cpu")
    assert dip.far_order == 1 and dip.far_every == 1
    for kw in (dict(far_order=4), dict(far_order=0), dict(far_order=True), dict(far_every=0), dict(far_every=2.5), dict(far_every=True)):
        with pytest.raises(ValueError, match=next(iter(kw))):
            DipoleInteractions(1e-3, far_field="cells", device="cpu", **kw)


@pytest.mark.parametrize("mode", ["cells", "fft"])
def test_far_every_one_recomputes_on_every_call(device, mode):
    """Check far_every = 1 keeps no state: each call equals a fresh object's, bit for bit."""
    x, m, px, pm = _layer(200, 42, device)
    rng = np.random.default_rng(1)
    dip = DipoleInteractions(2.0e-3, far_field=mode, device=device)
    for _ in range(3):
        x = _f32(x + rng.normal(size=x.shape) * 2e-4)
        m = _f32(m * 1.1)
        px, pm = wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
        dip.bind(px)
        b, g = dip.evaluate(pm)
        assert dip.far_recomputed()
        fresh = DipoleInteractions(2.0e-3, far_field=mode, device=device)
        b0, g0 = fresh.compute(px, pm)
        np.testing.assert_array_equal(b.numpy(), b0.numpy())
        np.testing.assert_array_equal(g.numpy(), g0.numpy())


def _taylor_from_cells(cells, x, h, order):
    """Far part at positions x from a cells() snapshot: each particle's current cell, Taylor step."""
    inv = np.float32(1.0) / np.float32(h)
    c = np.floor(x.astype(np.float32) * inv).astype(np.int64)
    index = {tuple(k): t for t, k in enumerate(cells["coord"])}
    rows = np.array([index[tuple(k)] for k in c])
    d = x - cells["pos"][rows].astype(np.float64)
    g = cells["field_grad"][rows].astype(np.float64)
    b = cells["field"][rows].astype(np.float64) + np.einsum("iab,ib->ia", g, d)
    if order >= 2:
        hd = np.einsum("icad,ic->iad", cells["field_hess"][rows].astype(np.float64), d)
        b = b + 0.5 * np.einsum("iad,id->ia", hd, d)
        g = g + hd
    if order == 3:
        kdd = np.einsum("iacde,id,ie->iac", cells["field_d3"][rows].astype(np.float64), d, d)
        b = b + np.einsum("iac,ic->ia", kdd, d) / 6.0
        g = g + 0.5 * kdd
    return b, g, rows


@pytest.mark.parametrize("mode,order", [("cells", 1), ("cells", 2), ("fft", 2), ("cells", 3), ("fft", 3)])
def test_far_every_reuses_the_last_far_part(device, mode, order):
    """Check far_every = 3: recompute on binds 0, 3, 6; in between fresh near field + reused far part.

    * On recomputing binds the result equals far_every = 1 bit for bit.
    * With unchanged positions and new moments the far part is bit-identical to the last
      recomputed one, and the field is exactly the fresh near field plus that far part.
    * With moved positions (some particles cross into neighbouring cells, one rises into a
      cell that was empty, so the lattice changes too) the far part is the cached cells' field,
      looked up by each particle's current cell (its old cell for the one in the new cell),
      Taylor-stepped to the new position.
    """
    h = 2.0e-3
    x0, m0, px, pm = _layer(200, 42, device)
    rng = np.random.default_rng(7)
    dip = DipoleInteractions(h, far_field=mode, far_order=order, far_every=3, device=device)
    ref = DipoleInteractions(h, far_field=mode, far_order=order, device=device)
    near = DipoleInteractions(h, far_field="none", device=device)
    pattern = []
    for call in range(7):
        x = x0.copy()
        if call in (4, 5):
            # moved within the layer's bounding box (every cell there is occupied) ...
            x = _f32(np.clip(x0 + rng.normal(size=x0.shape) * [4e-4, 4e-4, 2e-5], x0.min(0), x0.max(0)))
            x[0, 2] += h  # ... but one particle rises into a cell above the layer, empty at the recomputation
        m = _f32(m0 * (1.0 + 0.2 * call))
        px, pm = wp.array(x, dtype=wp.vec3, device=device), wp.array(m, dtype=wp.vec3, device=device)
        dip.bind(px)
        b, g = (a.numpy() for a in dip.evaluate(pm))
        b_far, g_far = (a.numpy() for a in dip.far_part())
        pattern.append(dip.far_recomputed())
        b_near, g_near = (a.numpy() for a in near.compute(px, pm))
        # the field is the fresh near field plus the far part, as float32 sums
        np.testing.assert_array_equal(b, b_near + b_far)
        np.testing.assert_array_equal(g, g_near + g_far)
        if pattern[-1]:
            b0, g0 = (a.numpy() for a in ref.compute(px, pm))
            np.testing.assert_array_equal(b, b0)
            np.testing.assert_array_equal(g, g0)
            last = (b_far.copy(), g_far.copy(), dip.cells(), b_near.copy())
        elif call in (1, 2):
            np.testing.assert_array_equal(b_far, last[0])
            np.testing.assert_array_equal(g_far, last[1])
            assert not np.array_equal(b_near, last[3])  # the near field is fresh
        else:
            cached = last[2]
            x_cell = np.floor(x.astype(np.float32) * (np.float32(1.0) / np.float32(h))).astype(np.int64)
            known = {tuple(k) for k in cached["coord"]}
            moved = np.array([tuple(k) in known for k in x_cell])
            assert not moved[0] and moved[1:].all()
            old_cell = np.floor(x0.astype(np.float32) * (np.float32(1.0) / np.float32(h))).astype(np.int64)
            assert np.any(np.any(x_cell[1:] != old_cell[1:], axis=1))  # some crossed a cell face
            xl = x.copy()
            xl[0] = x0[0]  # the particle in the empty cell uses its old cell ...
            _, _, rows0 = _taylor_from_cells(cached, xl[:1], h, order)
            b_ref, g_ref, _ = _taylor_from_cells(cached, x[1:], h, order)
            scale_b, scale_g = np.abs(b_ref).max(), np.abs(g_ref).max()
            np.testing.assert_allclose(b_far[1:], b_ref, rtol=0, atol=FLOAT32_RTOL * scale_b)
            np.testing.assert_allclose(g_far[1:], g_ref, rtol=0, atol=FLOAT32_RTOL * scale_g)
            cells0 = {k: v[rows0] for k, v in cached.items()}  # ... with a Taylor step to its new position
            b_ref0, _, _ = _taylor_from_cells(dict(cells0, coord=x_cell[:1]), x[:1], h, order)
            np.testing.assert_allclose(b_far[:1], b_ref0, rtol=0, atol=FLOAT32_RTOL * scale_b)
    assert pattern == [True, False, False, True, False, False, True]


@pytest.mark.parametrize("mode, order", [("cells", 1), ("cells", 2), ("fft", 1), ("cells", 3), ("fft", 3)])
def test_far_every_keeps_capturable_honest(device, mode, order, monkeypatch):
    """Check ``capturable``: with a fixed domain, far_every = 3 reads nothing back.

    Every host read in this code goes through ``wp.array.numpy``; with it disabled, the
    capturable configurations must still bind and evaluate (recomputing and reusing calls);
    the FFT runs on the device (``warpmag.lattice_fft``) and is capturable too.
    """
    x, m, px, pm = _layer(200, 42, device)
    dom = (x.min(0) - 1e-3, x.max(0) + 1e-3)
    dip = DipoleInteractions(2.0e-3, far_field=mode, far_order=order, far_every=3, domain=dom, device=device)
    dip.reserve(len(x))
    assert dip.capturable

    def no_read(self):
        raise AssertionError("host read")

    monkeypatch.setattr(wp.array, "numpy", no_read)
    try:
        for _ in range(4):
            dip.bind(px)
            dip.evaluate(pm, want_grad=False)
            dip.evaluate(pm)
        host_free = True
    except AssertionError:
        host_free = False
    monkeypatch.undo()
    assert host_free == dip.capturable
    if host_free:
        ref = DipoleInteractions(2.0e-3, far_field=mode, far_order=order, domain=dom, device=device)
        # the 4th bind recomputed (3 mod 3 = 0): the same as far_every = 1
        np.testing.assert_array_equal(dip._field.numpy(), ref.compute(px, pm)[0].numpy())


# ------------------------------------------------------------------ scene keys and the stage

STAGE_SCENE = """
[simulation]
dt = 1e-6
[plate]
size = [0.02, 0.02]
[particles]
count = 0
[[particles.shapes]]
a = 0.3e-3
b = 0.1e-3
c = 0.1e-3
[physics]
gravity = false
plate = false
drag = false
contacts = false
[magnetics]
close_range = "point"
softening = false
sweeps = 2
far_field = "{far}"
{extra}
[[sources]]
type = "uniform"
B = [0.0, 0.0, 0.02]
"""


@pytest.mark.parametrize("text, key", [
    ("far_order = 4", "far_order"),
    ("far_order = 0", "far_order"),
    ('far_order = "2"', "far_order"),
    ("far_order = 1.5", "far_order"),
    ("far_every = 0", "far_every"),
    ("far_every = -2", "far_every"),
    ("far_every = 1.5", "far_every"),
    ('far_every = "every"', "far_every"),
    ("near_block = 0", "near_block"),
    ("near_block = 4", "near_block"),
    ("near_block = 1.5", "near_block"),
])
def test_scene_keys_reject_bad_values(text, key):
    """Reject a bad far_order / far_every / near_block with a message naming the key."""
    with pytest.raises(SceneError, match=f"magnetics.{key}"):
        parse_scene(STAGE_SCENE.format(far="cells", extra=text), path="<test>")


def test_scene_accepts_far_order_3():
    """Accept far_order = 3 in the scene."""
    scene = parse_scene(STAGE_SCENE.format(far="fft", extra="far_order = 3"), path="<test>")
    assert scene.magnetics.far_order == 3


@pytest.mark.parametrize("far, capturable", [("cells", True), ("fft", True)])
def test_stage_passes_far_order_and_far_every(device, far, capturable):
    """Build the stage's dipoles with the scene's far_order / far_every; recompute every k-th step.

    One bind per step, so with far_every = 3 the steps 0, 3, 6 recompute the far field (for every
    sweep and the final evaluation) and the others reuse it; the capture flag is unchanged.
    """
    rng = np.random.default_rng(42)
    n = 80
    pos = np.column_stack([rng.uniform(-4e-3, 4e-3, (n, 2)), rng.uniform(0.1e-3, 0.3e-3, n)])
    quat = np.tile([0, 0, 0, 1.0], (n, 1))
    axes = np.tile([0.3e-3, 0.1e-3, 0.1e-3], (n, 1))
    scene = parse_scene(STAGE_SCENE.format(far=far, extra="far_order = 2\nfar_every = 3"), path="<test>")
    assert scene.magnetics.far_order == 2 and scene.magnetics.far_every == 3
    sim = warpmag.Simulation.from_arrays(scene, pos, quat, axes, device=device)
    stage = next(s for s in sim.solver.stages if s.name == "magnetics")
    assert stage.dipoles.far_order == 2 and stage.dipoles.far_every == 3
    assert stage.dipoles.near_block == 1
    assert stage.capturable == capturable
    seen = []
    for _ in range(7):
        sim.step(1)
        seen.append(stage.dipoles.far_recomputed())
    assert seen == [True, False, False, True, False, False, True]
    default = parse_scene(STAGE_SCENE.format(far=far, extra=""), path="<test>")
    assert default.magnetics.far_order == 1 and default.magnetics.far_every == 1


def test_stage_passes_near_block(device):
    """The scene's near_block reaches the stage's dipoles (and with it the 5x5x5 near set)."""
    rng = np.random.default_rng(3)
    n = 80
    pos = np.column_stack([rng.uniform(-4e-3, 4e-3, (n, 2)), rng.uniform(0.1e-3, 0.3e-3, n)])
    quat = np.tile([0, 0, 0, 1.0], (n, 1))
    axes = np.tile([0.3e-3, 0.1e-3, 0.1e-3], (n, 1))
    counts = {}
    for block in (1, 2):
        scene = parse_scene(STAGE_SCENE.format(far="fft", extra=f"near_block = {block}\ncell_size = 1.0e-3"), path="<test>")
        sim = warpmag.Simulation.from_arrays(scene, pos, quat, axes, device=device)
        stage = next(s for s in sim.solver.stages if s.name == "magnetics")
        assert stage.dipoles.near_block == block
        assert stage.dipoles.cell_size == pytest.approx(1.0e-3)
        sim.step(1)
        counts[block] = stage.dipoles.neighbor_count.numpy().sum()
    assert counts[2] > counts[1]


def test_default_cell_keeps_the_near_block_extent():
    """cell_size = 0: 4 largest semi-axes for the 3x3x3 block, 12 / 5 for the 5x5x5 block."""
    pos = np.array([[0.0, 0.0, 0.2e-3], [1e-3, 0.0, 0.2e-3]])
    quat = np.tile([0, 0, 0, 1.0], (2, 1))
    axes = np.tile([0.3e-3, 0.1e-3, 0.1e-3], (2, 1))
    for block, cell in ((1, 1.2e-3), (2, 0.72e-3)):
        scene = parse_scene(STAGE_SCENE.format(far="none", extra=f"near_block = {block}"), path="<test>")
        sim = warpmag.Simulation.from_arrays(scene, pos, quat, axes, device="cpu")
        stage = next(s for s in sim.solver.stages if s.name == "magnetics")
        assert stage.dipoles.cell_size == pytest.approx(cell, rel=1e-6)
