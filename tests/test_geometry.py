"""Ellipsoid-ellipsoid contact geometry against independent float64 references (numpy/scipy).

References, all float64 and written here without the code under test:

* signed depth: global minimum over unit n of phi(n) = h_A(n) + h_B(n) - n.r by scipy BFGS from
  many starts (penetration depth when overlapping, minus the distance when separated);
* distance of separated pairs: min |p - q| over both surfaces by scipy from several starts;
* separation: Perram-Wertheim max_l F(l) > 1 by bounded Brent (a criterion independent of the
  algebraic quartic test under test);
* descent contact point: min of G_B over the surface of A by scipy from several starts.

Inputs are rounded to float32 before the reference sees them, so both sides see one geometry.
"""

import numpy as np
import pytest
import warp as wp
from scipy.optimize import minimize, minimize_scalar
from scipy.spatial.transform import Rotation

from warpmag.geometry import ellipsoid_overlap, ellipsoid_separated
from warpmag.kernels import ellipsoid as ke

# Depth: the brief's accuracy target, 1e-3 relative wherever depth > 1e-4 of the minor axis
# (float64 final evaluation makes this reachable; float32 alone would leave ~2 % at 1e-4).
DEPTH_RTOL = 1.0e-3
DEPTH_FLOOR = 1.0e-4  # [minor axes] below this only an absolute bound applies
DEPTH_ATOL = 1.0e-7  # [minor axes] absolute error allowed below the floor (float32 inputs/outputs)
# Normal: the brief's 0.5 degree.
NORMAL_TOL_DEG = 0.5
# Classification must agree except within this gap of touching [minor axes].
GAP_EXCLUSION = 1.0e-6
# Outputs are float32: ~1e-6 relative on lengths of order the bodies' size.
F32_RTOL = 2.0e-6

SHAPES = {
    "needle": (20.0, 1.0, 1.0),
    "disc": (10.0, 10.0, 1.0),
    "sphere": (1.0, 1.0, 1.0),
    "generic": (3.0, 2.0, 1.0),
    "big": (10.0, 6.0, 3.0),  # with "small": 10:1 size ratio
    "small": (1.0, 0.6, 0.3),
}


# ----------------------------------------------------------------------------- references


def _f32(*arrays):
    return [np.asarray(a, dtype=np.float32) for a in arrays]


def ref_axes_matrix(q, h):
    """M = R diag(h) in float64 (scipy quaternions are (x, y, z, w) like Warp's)."""
    return Rotation.from_quat(np.asarray(q, dtype=np.float64)).as_matrix() @ np.diag(np.asarray(h, dtype=np.float64))


def ref_phi(m, r, ma, mb):
    m = m / np.linalg.norm(m)
    return np.linalg.norm(ma.T @ m) + np.linalg.norm(mb.T @ m) - m @ r


def ref_signed_depth(ca, qa, ha, cb, qb, hb, n_random=8, seed=0):
    """Global min of phi over unit n from many starts: (signed depth, normal)."""
    ma = ref_axes_matrix(qa, ha)
    mb = ref_axes_matrix(qb, hb)
    r = np.asarray(cb, np.float64) - np.asarray(ca, np.float64)
    starts = [ma[:, k] for k in range(3)] + [mb[:, k] for k in range(3)]
    starts += [np.cross(ma[:, i], mb[:, j]) for i in range(3) for j in range(3)]
    if np.linalg.norm(r) > 0:
        starts.append(r)
    starts += list(np.random.default_rng(seed).normal(size=(n_random, 3)))
    best = (np.inf, None)
    for s in starts:
        if np.linalg.norm(s) < 1e-9:
            continue
        s = s / np.linalg.norm(s)
        s = s if s @ r >= 0 else -s
        res = minimize(
            lambda v: ref_phi(v, r, ma, mb) + (v @ v - 1.0) ** 2, s, method="BFGS", options={"gtol": 1e-11}
        )
        val = ref_phi(res.x, r, ma, mb)
        if val < best[0]:
            best = (val, res.x / np.linalg.norm(res.x))
    return best


def ref_surface(c, m, u):
    return np.asarray(c, np.float64) + m @ (u / np.linalg.norm(u))


def ref_distance(ca, qa, ha, cb, qb, hb, n0):
    """min |p - q| over the two surfaces, several starts around the seed direction n0."""
    ma = ref_axes_matrix(qa, ha)
    mb = ref_axes_matrix(qb, hb)
    best = np.inf
    rng = np.random.default_rng(1)
    for k in range(4):
        d = n0 + (0.3 * rng.normal(size=3) if k else 0.0)
        u0 = ma.T @ d
        v0 = -mb.T @ d
        res = minimize(
            lambda x: np.sum((ref_surface(ca, ma, x[:3]) - ref_surface(cb, mb, x[3:])) ** 2)
            + (x[:3] @ x[:3] - 1) ** 2
            + (x[3:] @ x[3:] - 1) ** 2,
            np.concatenate([u0 / np.linalg.norm(u0), v0 / np.linalg.norm(v0)]),
            method="BFGS",
            options={"gtol": 1e-14},
        )
        best = min(best, np.linalg.norm(ref_surface(ca, ma, res.x[:3]) - ref_surface(cb, mb, res.x[3:])))
    return best


def ref_pw(ca, qa, ha, cb, qb, hb):
    """Perram-Wertheim max_l F(l), F = l(1-l) r^T [(1-l) A^-1 + l B^-1]^-1 r: (F, lambda)."""
    ma = ref_axes_matrix(qa, ha)
    mb = ref_axes_matrix(qb, hb)
    r = np.asarray(cb, np.float64) - np.asarray(ca, np.float64)
    ai = ma @ ma.T
    bi = mb @ mb.T

    def f(lam):
        return lam * (1 - lam) * r @ np.linalg.solve((1 - lam) * ai + lam * bi, r)

    res = minimize_scalar(lambda x: -f(x), bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-12})
    return f(res.x), res.x


def random_quat(rng, n):
    return Rotation.random(n, random_state=rng.integers(1 << 31)).as_quat()


def touching_pairs(rng, shape_a, shape_b, n, gaps):
    """Pairs that touch with normal n_k, then shifted along n_k by gaps[k] (negative: overlap).

    With c_b = c_a + s_A(n) + s_B(n) + g n (s the support offsets, s = M M^T n / |M^T n|) the
    points of A and B with normals n and -n are g n apart and their tangent planes are parallel,
    so for g >= 0 the distance is exactly g; for g < 0 the bodies overlap.
    """
    ha = np.tile(np.asarray(SHAPES[shape_a], np.float64), (n, 1))
    hb = np.tile(np.asarray(SHAPES[shape_b], np.float64), (n, 1))
    qa = random_quat(rng, n)
    qb = random_quat(rng, n)
    nn = rng.normal(size=(n, 3))
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    ca = rng.uniform(-1.0, 1.0, size=(n, 3))
    cb = np.empty_like(ca)
    for k in range(n):
        ma = ref_axes_matrix(qa[k], ha[k])
        mb = ref_axes_matrix(qb[k], hb[k])
        s_a = ma @ (ma.T @ nn[k]) / np.linalg.norm(ma.T @ nn[k])
        s_b = mb @ (mb.T @ nn[k]) / np.linalg.norm(mb.T @ nn[k])
        cb[k] = ca[k] + s_a + s_b + gaps[k] * nn[k]
    return (*_f32(ca, qa, ha, cb, qb, hb), nn)


def angle_deg(u, v):
    """Angle between vectors [deg], float64 and atan2-based (arccos loses ~0.03 deg near 0 in float32)."""
    u = np.asarray(u, np.float64)
    v = np.broadcast_to(np.asarray(v, np.float64), u.shape)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1)))


def check_depth_against_reference(res, pairs, sigma, label):
    """Assert depth (DEPTH_RTOL above DEPTH_FLOOR) and normal (NORMAL_TOL_DEG) agree with ref_signed_depth."""
    ca, qa, ha, cb, qb, hb = pairs
    for k in range(len(ca)):
        d_ref, n_ref = ref_signed_depth(ca[k], qa[k], ha[k], cb[k], qb[k], hb[k], seed=k)
        assert d_ref > 0.0, f"{label}[{k}]: test pair is not overlapping"
        tol = max(DEPTH_RTOL * d_ref, DEPTH_ATOL * sigma)
        assert abs(res.depth[k] - d_ref) <= tol, f"{label}[{k}]: depth {res.depth[k]} vs ref {d_ref}"
        if d_ref > DEPTH_FLOOR * sigma:
            assert angle_deg(res.normal[k], n_ref) <= NORMAL_TOL_DEG, f"{label}[{k}]: normal {res.normal[k]} vs {n_ref}"


# ----------------------------------------------------------------------------- helpers' kernels


@wp.kernel
def _segment_kernel(
    p1: wp.array[wp.vec3], q1: wp.array[wp.vec3], p2: wp.array[wp.vec3], q2: wp.array[wp.vec3], out: wp.array[float]
):
    i = wp.tid()
    c1, c2 = ke.segment_closest_points(p1[i], q1[i], p2[i], q2[i])
    out[i] = wp.length(c1 - c2)


@wp.kernel
def _capsule_kernel(
    ca: wp.array[wp.vec3],
    qa: wp.array[wp.quat],
    ha: wp.array[wp.vec3],
    cb: wp.array[wp.vec3],
    qb: wp.array[wp.quat],
    hb: wp.array[wp.vec3],
    out: wp.array[float],
):
    i = wp.tid()
    gap, sa, sb = ke.capsule_gap(ca[i], qa[i], ha[i], cb[i], qb[i], hb[i])
    out[i] = gap


@wp.kernel
def _pw_kernel(
    ca: wp.array[wp.vec3],
    qa: wp.array[wp.quat],
    ha: wp.array[wp.vec3],
    cb: wp.array[wp.vec3],
    qb: wp.array[wp.quat],
    hb: wp.array[wp.vec3],
    lam0: wp.array[float],
    f_out: wp.array[float],
    lam_out: wp.array[float],
    iters_out: wp.array[int],
):
    i = wp.tid()
    f, lam, n, it = ke.perram_wertheim(ca[i], qa[i], ha[i], cb[i], qb[i], hb[i], lam0[i], 50)
    f_out[i] = f
    lam_out[i] = lam
    iters_out[i] = it


def _wp(device, *arrays):
    dtypes = {3: wp.vec3, 4: wp.quat}
    return [wp.array(a, dtype=dtypes[a.shape[1]], device=device) for a in arrays]


# ----------------------------------------------------------------------------- tests


def test_segment_closest_points_match_bruteforce(device):
    """Match segment-segment distances (general, parallel, degenerate) with a dense float64 search."""
    rng = np.random.default_rng(42)
    n = 40
    p1, q1, p2 = (rng.normal(size=(n, 3)) for _ in range(3))
    q2 = p2 + rng.normal(size=(n, 3))
    q2[:10] = p2[:10] + 0.7 * (q1[:10] - p1[:10])  # exactly parallel
    q2[10:15] = p2[10:15] - 1.3 * (q1[10:15] - p1[10:15])  # anti-parallel
    q1[15:18] = p1[15:18]  # first segment a point
    p1, q1, p2, q2 = _f32(p1, q1, p2, q2)
    out = wp.zeros(n, dtype=float, device=device)
    wp.launch(_segment_kernel, dim=n, inputs=_wp(device, p1, q1, p2, q2), outputs=[out], device=device)
    s = np.linspace(0.0, 1.0, 2001)
    for k in range(n):
        a = p1[k] + s[:, None] * (q1[k] - p1[k]).astype(np.float64)
        b = p2[k] + s[:, None] * (q2[k] - p2[k]).astype(np.float64)
        # exact min over t for each sampled s, then refine around the best s
        d2 = b[-1] - b[0]
        t = np.clip(((a - b[0]) @ d2) / max(d2 @ d2, 1e-30), 0, 1)
        dist = np.linalg.norm(a - (b[0] + t[:, None] * d2), axis=1)
        ref = dist.min()
        # the grid in s is 5e-4 fine: the grid minimum overestimates by at most ~|d1| * 5e-4
        grid_err = np.linalg.norm(q1[k] - p1[k]) * 5e-4
        assert ref - grid_err - 1e-5 <= out.numpy()[k] <= ref + 1e-5, f"segment pair {k}"


def test_capsule_prefilter_contains_ellipsoid(device):
    """Reject by capsule only pairs that the float64 reference finds separated, and bound the gap by the distance."""
    rng = np.random.default_rng(42)
    cases = [("needle", "needle"), ("disc", "generic"), ("generic", "generic"), ("big", "small")]
    ca, qa, ha, cb, qb, hb = [], [], [], [], [], []
    for sa, sb in cases:
        pairs = touching_pairs(rng, sa, sb, 10, rng.uniform(-0.3, 1.0, size=10))
        for lst, arr in zip((ca, qa, ha, cb, qb, hb), pairs[:6]):
            lst.append(arr)
    pairs = [np.concatenate(x) for x in (ca, qa, ha, cb, qb, hb)]
    out = wp.zeros(len(pairs[0]), dtype=float, device=device)
    wp.launch(_capsule_kernel, dim=len(out), inputs=_wp(device, *pairs), outputs=[out], device=device)
    gap = out.numpy()
    for k in range(len(gap)):
        d_ref, _ = ref_signed_depth(*(p[k] for p in pairs), n_random=2, seed=k)
        # containment: the capsule gap never exceeds the true distance max(-d_ref, 0), so an
        # overlapping pair is never rejected (float32 slack on lengths ~20 minor axes)
        assert gap[k] <= max(-d_ref, 0.0) + F32_RTOL * 20.0, f"pair {k}: gap {gap[k]} vs depth {d_ref}"


def test_separation_matches_pw_reference(device):
    """Classify random pairs of all shapes like the float64 Perram-Wertheim criterion F > 1."""
    rng = np.random.default_rng(42)
    names = list(SHAPES)
    n = 300
    ha = np.array([SHAPES[names[k % len(names)]] for k in range(n)])
    hb = np.array([SHAPES[names[(k // len(names)) % len(names)]] for k in range(n)])
    qa = random_quat(rng, n)
    qb = random_quat(rng, n)
    ca = rng.uniform(-1, 1, size=(n, 3))
    cb = ca + rng.normal(size=(n, 3)) * (ha[:, :1] + hb[:, :1]) * 0.3
    pairs = _f32(ca, qa, ha, cb, qb, hb)
    sep = ellipsoid_separated(*pairs, device=device)
    sep_noprefilter = ellipsoid_separated(*pairs, device=device, prefilter=False)
    checked = 0
    for k in range(n):
        f, _ = ref_pw(*(p[k] for p in pairs))
        # near touching, F - 1 ~ 2 gap / size: skip pairs within GAP_EXCLUSION of touching
        if abs(np.sqrt(f) - 1.0) < GAP_EXCLUSION:
            continue
        checked += 1
        assert sep[k] == (f > 1.0), f"pair {k}: F = {f}"
        assert sep_noprefilter[k] == (f > 1.0), f"pair {k} (algebraic test alone): F = {f}"
    assert checked > 0.9 * n
    assert 0.2 * n < np.count_nonzero(sep) < 0.8 * n  # both classes well represented


@pytest.mark.parametrize(
    "shape_a, shape_b",
    [("needle", "needle"), ("disc", "disc"), ("sphere", "sphere"), ("needle", "disc"), ("big", "small")],
)
def test_separation_gap_1e_6(device, shape_a, shape_b):
    """Classify pairs a few 1e-6 minor axes from touching like the float64 reference signed gap."""
    rng = np.random.default_rng(42)
    n = 24
    nominal = np.tile([3e-6, -3e-6, 1e-5, -1e-5], n // 4)
    *pairs, nn = touching_pairs(rng, shape_a, shape_b, n, nominal)
    sep = ellipsoid_separated(*pairs, device=device, prefilter=False)
    res = ellipsoid_overlap(*pairs, device=device)
    checked = 0
    for k in range(n):
        # the float32 rounding of the centres moves the gap: measure it on the rounded pair
        ma = ref_axes_matrix(pairs[1][k], pairs[2][k])
        mb = ref_axes_matrix(pairs[4][k], pairs[5][k])
        r = pairs[3][k].astype(np.float64) - pairs[0][k]
        g = -minimize(lambda v: ref_phi(v, r, ma, mb), nn[k], method="BFGS", options={"gtol": 1e-13}).fun
        if abs(g) < GAP_EXCLUSION:
            continue
        checked += 1
        assert sep[k] == (g > 0.0), f"pair {k}: reference gap {g:.3e}"
        assert res.separated[k] == (g > 0.0), f"pair {k} (full narrow phase): reference gap {g:.3e}"
    assert checked >= n // 2


@pytest.mark.parametrize("method", ["depth", "perram_wertheim", "descent"])
def test_spheres_depth_exact(device, method):
    """Give r_a + r_b - |r| for overlapping spheres, concentric included, with every method."""
    rng = np.random.default_rng(42)
    n = 30
    ra = rng.uniform(0.5, 2.0, n)
    rb = ra * rng.choice([1.0, 0.1, 3.0], n)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dist = (ra + rb) * rng.uniform(0.0, 0.999, n)
    dist[:3] = 0.0  # concentric
    ca = rng.uniform(-1, 1, (n, 3))
    cb = ca + dist[:, None] * dirs
    ha = np.repeat(ra[:, None], 3, axis=1)
    hb = np.repeat(rb[:, None], 3, axis=1)
    pairs = _f32(ca, random_quat(rng, n), ha, cb, random_quat(rng, n), hb)
    res = ellipsoid_overlap(*pairs, device=device, method=method)
    r = np.linalg.norm(pairs[3].astype(np.float64) - pairs[0], axis=1)
    expected = pairs[2][:, 0].astype(np.float64) + pairs[5][:, 0] - r
    assert not res.separated.any()
    np.testing.assert_allclose(res.depth, expected, rtol=F32_RTOL, atol=F32_RTOL * (ra + rb).max())
    np.testing.assert_allclose(np.linalg.norm(res.normal, axis=1), 1.0, atol=1e-6)
    # away from concentric the normal is along r
    assert np.all(angle_deg(res.normal[3:], (pairs[3] - pairs[0])[3:]) < 1e-2)
    # contact points: p_a - p_b = depth * n, both on their spheres
    np.testing.assert_allclose(res.point_a - res.point_b, res.depth[:, None] * res.normal, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(res.point_a - pairs[0], axis=1), pairs[2][:, 0], rtol=1e-5)


def test_spheres_separated_distance(device):
    """Give |r| - r_a - r_b and the closest points for separated spheres."""
    rng = np.random.default_rng(42)
    n = 20
    ra = rng.uniform(0.5, 2.0, n)
    rb = rng.uniform(0.5, 2.0, n)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ca = rng.uniform(-1, 1, (n, 3))
    cb = ca + ((ra + rb) * rng.uniform(1.001, 3.0, n))[:, None] * dirs
    pairs = _f32(ca, random_quat(rng, n), np.repeat(ra[:, None], 3, 1), cb, random_quat(rng, n), np.repeat(rb[:, None], 3, 1))
    res = ellipsoid_overlap(*pairs, device=device)
    r = pairs[3].astype(np.float64) - pairs[0]
    expected = np.linalg.norm(r, axis=1) - pairs[2][:, 0] - pairs[5][:, 0]
    assert res.separated.all()
    np.testing.assert_allclose(res.depth, 0.0)
    np.testing.assert_allclose(res.distance, expected, rtol=F32_RTOL, atol=1e-5)
    np.testing.assert_allclose(res.point_b - res.point_a, res.distance[:, None] * res.normal, atol=1e-5)


@pytest.mark.parametrize(
    "shape_a, shape_b",
    [("needle", "needle"), ("disc", "disc"), ("needle", "disc"), ("generic", "sphere"), ("big", "small"), ("small", "big")],
)
def test_depth_matches_reference(device, shape_a, shape_b):
    """Match the multi-start float64 penetration depth and normal, from 1e-4 to 0.5 minor axes deep."""
    rng = np.random.default_rng(42)
    n = 12
    sigma = min(min(SHAPES[shape_a]), min(SHAPES[shape_b]))
    overlap = -sigma * np.exp(rng.uniform(np.log(2e-4), np.log(0.5), n))
    *pairs, nn = touching_pairs(rng, shape_a, shape_b, n, overlap)
    res = ellipsoid_overlap(*pairs, device=device, method="depth")
    assert not res.separated.any()
    check_depth_against_reference(res, pairs, sigma, f"{shape_a}-{shape_b}")
    # common-normal points: p_a - p_b = depth n
    np.testing.assert_allclose(res.point_a - res.point_b, res.depth[:, None] * res.normal, atol=2e-6 * 40)


@pytest.mark.parametrize("shape_a, shape_b", [("small", "needle"), ("disc", "small"), ("needle", "big")])
def test_deep_overlap_matches_reference(device, shape_a, shape_b):
    """Find the global minimum (not a local one) for overlaps of 0.5 to 1.5 minor axes."""
    rng = np.random.default_rng(42)
    n = 8
    sigma = min(min(SHAPES[shape_a]), min(SHAPES[shape_b]))
    *pairs, nn = touching_pairs(rng, shape_a, shape_b, n, -sigma * rng.uniform(0.5, 1.5, n))
    res = ellipsoid_overlap(*pairs, device=device)
    check_depth_against_reference(res, pairs, sigma, f"{shape_a}-{shape_b} deep")


def test_needles_parallel_and_crossed(device):
    """Give 2b - d for parallel needles side by side and 2c - d for crossed needles and stacked discs."""
    n = 4
    d = np.array([1.9, 1.5, 1.0, 1.999])
    q_id = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    q_z90 = np.tile(Rotation.from_euler("z", 90, degrees=True).as_quat(), (n, 1))
    needle = np.tile(SHAPES["needle"], (n, 1))
    disc = np.tile(SHAPES["disc"], (n, 1))
    cb = np.zeros((n, 3))
    cb[:, 1] = d  # parallel needles, offset along y
    res = ellipsoid_overlap(*_f32(np.zeros((n, 3)), q_id, needle, cb, q_id, needle), device=device)
    np.testing.assert_allclose(res.depth, 2.0 - d, rtol=DEPTH_RTOL)
    assert np.all(angle_deg(res.normal, np.array([0.0, 1.0, 0.0])) < NORMAL_TOL_DEG)
    cb = np.zeros((n, 3))
    cb[:, 2] = d  # crossed needles, offset along z
    res = ellipsoid_overlap(*_f32(np.zeros((n, 3)), q_id, needle, cb, q_z90, needle), device=device)
    np.testing.assert_allclose(res.depth, 2.0 - d, rtol=DEPTH_RTOL)
    assert np.all(angle_deg(res.normal, np.array([0.0, 0.0, 1.0])) < NORMAL_TOL_DEG)
    res = ellipsoid_overlap(*_f32(np.zeros((n, 3)), q_id, disc, cb, q_z90, disc), device=device)
    np.testing.assert_allclose(res.depth, 2.0 - d, rtol=DEPTH_RTOL)
    assert np.all(angle_deg(res.normal, np.array([0.0, 0.0, 1.0])) < NORMAL_TOL_DEG)


@pytest.mark.parametrize("method", ["depth", "perram_wertheim", "descent"])
def test_concentric_finite_depth_and_normal(device, method):
    """Return a finite depth and a unit normal for concentric pairs; the depth method matches the reference."""
    rng = np.random.default_rng(42)
    names = ["needle", "disc", "generic", "big"]
    n = len(names)
    ha = np.array([SHAPES[s] for s in names])
    hb = np.array([SHAPES[s] for s in ["generic", "needle", "generic", "small"]])
    ca = rng.uniform(-1, 1, (n, 3))
    pairs = _f32(ca, random_quat(rng, n), ha, ca, random_quat(rng, n), hb)
    res = ellipsoid_overlap(*pairs, device=device, method=method)
    assert np.all(np.isfinite(res.depth)) and np.all(res.depth > 0.0)
    np.testing.assert_allclose(np.linalg.norm(res.normal, axis=1), 1.0, atol=1e-6)
    if method == "depth":
        for k in range(n):
            d_ref, n_ref = ref_signed_depth(*(p[k] for p in pairs), seed=k)
            assert abs(res.depth[k] - d_ref) <= DEPTH_RTOL * d_ref
            # concentric: n and -n are equivalent
            assert min(angle_deg(res.normal[k], n_ref), angle_deg(res.normal[k], -n_ref)) <= NORMAL_TOL_DEG


def test_concentric_identical_depth_is_twice_minor_axis(device):
    """Give depth 2c along the minor axis for two identical concentric ellipsoids."""
    rng = np.random.default_rng(42)
    n = 6
    h = np.array([SHAPES[s] for s in ["needle", "disc", "generic", "big", "small", "generic"]])
    q = random_quat(rng, n)
    c = rng.uniform(-1, 1, (n, 3))
    pairs = _f32(c, q, h, c, q, h)
    res = ellipsoid_overlap(*pairs, device=device)
    np.testing.assert_allclose(res.depth, 2.0 * h[:, 2], rtol=F32_RTOL)
    # the normal realises the depth: 2 h(n) = 2c (any direction of the minor plane when b = c)
    for k in range(n):
        m = ref_axes_matrix(pairs[1][k], pairs[2][k])
        assert abs(2.0 * np.linalg.norm(m.T @ res.normal[k]) - 2.0 * h[k, 2]) <= F32_RTOL * h[k, 0]


@pytest.mark.parametrize("shape_a, shape_b", [("needle", "disc"), ("big", "small")])
def test_separated_distance_matches_reference(device, shape_a, shape_b):
    """Match the float64 surface-to-surface distance and the closest points of separated pairs."""
    rng = np.random.default_rng(42)
    n = 8
    sigma = min(min(SHAPES[shape_a]), min(SHAPES[shape_b]))
    gaps = sigma * np.exp(rng.uniform(np.log(1e-3), np.log(2.0), n))
    *pairs, nn = touching_pairs(rng, shape_a, shape_b, n, gaps)
    res = ellipsoid_overlap(*pairs, device=device)
    assert res.separated.all()
    for k in range(n):
        d_ref = ref_distance(*(p[k] for p in pairs), nn[k])
        assert abs(res.distance[k] - d_ref) <= DEPTH_RTOL * d_ref, f"pair {k}: {res.distance[k]} vs {d_ref}"
    np.testing.assert_allclose(res.point_b - res.point_a, res.distance[:, None] * res.normal, atol=1e-5)


@pytest.mark.parametrize("method", ["depth", "perram_wertheim", "descent"])
def test_swap_symmetry(device, method):
    """Keep the depth and flip the normal when A and B are swapped."""
    rng = np.random.default_rng(42)
    pairs = []
    for sa, sb in [("needle", "disc"), ("big", "small"), ("generic", "generic")]:
        p = touching_pairs(rng, sa, sb, 5, -np.exp(rng.uniform(np.log(1e-3), np.log(0.5), 5)) * 0.3)
        pairs.append(p[:6])
    ca, qa, ha, cb, qb, hb = (np.concatenate(x) for x in zip(*pairs))
    ab = ellipsoid_overlap(ca, qa, ha, cb, qb, hb, device=device, method=method)
    ba = ellipsoid_overlap(cb, qb, hb, ca, qa, ha, device=device, method=method)
    # depth: same problem in another frame, float32 round-off of lengths ~20 minor axes; the descent
    # stops on a 1e-4 angle criterion, which moves its depth by up to ~1e-4 of the body size
    rtol = 1e-4 if method == "descent" else 1e-5
    np.testing.assert_allclose(ab.depth, ba.depth, rtol=rtol, atol=rtol * 20 * 0.3)
    assert np.all(angle_deg(ab.normal, -ba.normal) < NORMAL_TOL_DEG)


def test_rigid_motion_invariance(device):
    """Keep the depth and rotate the normal and points with a common rotation and translation."""
    rng = np.random.default_rng(42)
    pairs = []
    for sa, sb in [("needle", "needle"), ("disc", "small"), ("generic", "big")]:
        pairs.append(touching_pairs(rng, sa, sb, 5, -np.exp(rng.uniform(np.log(1e-3), np.log(0.5), 5)) * 0.3)[:6])
    ca, qa, ha, cb, qb, hb = (np.concatenate(x) for x in zip(*pairs))
    rot = Rotation.random(random_state=7)
    t = np.array([0.3, -0.2, 0.5])
    res0 = ellipsoid_overlap(ca, qa, ha, cb, qb, hb, device=device)
    ca1, cb1 = rot.apply(ca) + t, rot.apply(cb) + t
    qa1 = (rot * Rotation.from_quat(qa)).as_quat()
    qb1 = (rot * Rotation.from_quat(qb)).as_quat()
    res1 = ellipsoid_overlap(*_f32(ca1, qa1, ha, cb1, qb1, hb), device=device)
    # float32 rounding of the moved inputs perturbs the geometry by ~6e-8 of ~20 minor axes
    np.testing.assert_allclose(res1.depth, res0.depth, rtol=1e-4, atol=1e-5)
    assert np.all(angle_deg(res1.normal, rot.apply(res0.normal)) < NORMAL_TOL_DEG)
    np.testing.assert_allclose(res1.point_a, rot.apply(res0.point_a) + t, atol=1e-4)


def test_perram_wertheim_matches_reference_and_warm_start(device):
    """Match the float64 Perram-Wertheim maximum and maximiser; a warm start converges in fewer iterations."""
    rng = np.random.default_rng(42)
    pairs = []
    for sa, sb in [("needle", "needle"), ("disc", "needle"), ("big", "small"), ("sphere", "generic")]:
        pairs.append(touching_pairs(rng, sa, sb, 8, rng.uniform(-0.5, 0.5, 8))[:6])
    pairs = [np.concatenate(x) for x in zip(*pairs)]
    n = len(pairs[0])
    ref = np.array([ref_pw(*(p[k] for p in pairs)) for k in range(n)])
    outs = [wp.zeros(n, dtype=float, device=device), wp.zeros(n, dtype=float, device=device), wp.zeros(n, dtype=int, device=device)]
    cold = wp.full(n, -1.0, dtype=float, device=device)
    wp.launch(_pw_kernel, dim=n, inputs=[*_wp(device, *pairs), cold], outputs=outs, device=device)
    f, lam, it_cold = (o.numpy().copy() for o in outs)
    # F: float32 3x3 solves with condition up to (a/c)^2 = 400 -> ~1e-5 relative
    np.testing.assert_allclose(f, ref[:, 0], rtol=2e-5)
    # lambda: F is flat at its maximum, lambda is known to ~sqrt(float32 eps)
    np.testing.assert_allclose(lam, ref[:, 1], atol=2e-3)
    warm = wp.array((ref[:, 1] + 1e-5).astype(np.float32), dtype=float, device=device)
    wp.launch(_pw_kernel, dim=n, inputs=[*_wp(device, *pairs), warm], outputs=outs, device=device)
    f_w, lam_w, it_warm = (o.numpy().copy() for o in outs)
    np.testing.assert_allclose(f_w, ref[:, 0], rtol=2e-5)
    np.testing.assert_allclose(lam_w, ref[:, 1], atol=2e-3)
    assert it_warm.mean() < it_cold.mean()


def test_descent_finds_deepest_points(device):
    """Walk to the points of A (of B) that minimise G_B (G_A) on its surface, and report their distance."""
    rng = np.random.default_rng(42)
    pairs = []
    for sa, sb in [("generic", "generic"), ("needle", "disc"), ("sphere", "generic"), ("disc", "small")]:
        pairs.append(touching_pairs(rng, sa, sb, 4, -np.exp(rng.uniform(np.log(1e-3), np.log(0.3), 4)))[:6])
    ca, qa, ha, cb, qb, hb = (np.concatenate(x) for x in zip(*pairs))
    res = ellipsoid_overlap(ca, qa, ha, cb, qb, hb, device=device, method="descent", descent_iter_max=500)

    def deepest(c_self, q_self, h_self, c_other, q_other, h_other):
        m = ref_axes_matrix(q_self, h_self)
        moi = np.linalg.inv(ref_axes_matrix(q_other, h_other))

        def g_other(u):
            z = moi @ (ref_surface(c_self, m, u) - c_other)
            return z @ z - 1.0 + (u @ u - 1.0) ** 2

        starts = [m.T @ (c_other - c_self), *m.T, *(-m.T)]
        best = min((minimize(g_other, s, method="BFGS", options={"gtol": 1e-12}) for s in starts), key=lambda o: o.fun)
        return ref_surface(c_self, m, best.x)

    for k in range(len(ca)):
        p_ref = deepest(ca[k], qa[k], ha[k], cb[k], qb[k], hb[k])
        q_ref = deepest(cb[k], qb[k], hb[k], ca[k], qa[k], ha[k])
        # the walk stops at sin(angle) < 1e-4 between the gradients; near a flat minimum of G
        # that leaves ~1e-3 of the body size along the surface
        scale = max(np.max(ha[k]), np.max(hb[k]))
        assert np.linalg.norm(res.point_a[k] - p_ref) <= 2e-3 * scale, f"pair {k}: point on A"
        assert np.linalg.norm(res.point_b[k] - q_ref) <= 2e-3 * scale, f"pair {k}: point on B"
        assert abs(res.depth[k] - np.linalg.norm(p_ref - q_ref)) <= 4e-3 * scale, f"pair {k}: depth"


def test_cheap_measures_converge_to_depth_for_small_overlaps(device):
    """Bring the Perram-Wertheim depth and the descent points' normal separation to the true depth at small overlap."""
    rng = np.random.default_rng(42)
    *pairs, nn = touching_pairs(rng, "generic", "disc", 10, -np.full(10, 1e-3))
    true = ellipsoid_overlap(*pairs, device=device, method="depth")
    pw = ellipsoid_overlap(*pairs, device=device, method="perram_wertheim")
    # exact to first order in the depth: relative deviation O(depth / curvature radius) ~ 1e-3
    np.testing.assert_allclose(pw.depth, true.depth, rtol=5e-3)
    # phi at any normal bounds its minimum from above
    assert np.all(pw.depth >= true.depth * (1 - 1e-5))
    de = ellipsoid_overlap(*pairs, device=device, method="descent")
    # the paper's |q_a - q_b| carries a tangential offset that does not vanish with the depth
    # (docs/design/contacts.md); its component along the normal does converge
    proj = np.sum((de.point_a - de.point_b) * de.normal, axis=1)
    np.testing.assert_allclose(proj, true.depth, rtol=0.02)
    assert np.all(de.depth >= proj * (1 - 1e-5))


def test_invalid_input_rejected():
    """Reject unsorted semi-axes, wrong shapes and unknown methods."""
    q = [0.0, 0.0, 0.0, 1.0]
    with pytest.raises(ValueError):
        ellipsoid_overlap([0, 0, 0], q, [1, 2, 3], [1, 0, 0], q, [1, 1, 1], device="cpu")
    with pytest.raises(ValueError):
        ellipsoid_overlap([[0, 0]], q, [1, 1, 1], [1, 0, 0], q, [1, 1, 1], device="cpu")
    with pytest.raises(ValueError):
        ellipsoid_overlap([0, 0, 0], q, [1, 1, 1], [1, 0, 0], q, [1, 1, 1], device="cpu", method="x")
