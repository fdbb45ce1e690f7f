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

from warpmag.geometry import ellipsoid_overlap, ellipsoid_separated, ellipsoid_separation_filter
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



def shape_pairs(rng, n: int) -> list:
    """``n`` pairs of the SHAPES (each combination in turn), random orientations, centres within
    a fraction of their bounding radii: touching, overlapping and separate ones (float32)."""
    names = list(SHAPES)
    ha = np.array([SHAPES[names[k % len(names)]] for k in range(n)])
    hb = np.array([SHAPES[names[(k // len(names)) % len(names)]] for k in range(n)])
    ca = rng.uniform(-1, 1, size=(n, 3))
    cb = ca + rng.normal(size=(n, 3)) * (ha[:, :1] + hb[:, :1]) * 0.3
    return _f32(ca, random_quat(rng, n), ha, cb, random_quat(rng, n), hb)


def needle_layer_pairs(rng, nx: int = 20, ny: int = 60) -> list:
    """The candidate pairs of a flat layer of nx x ny 5:1 needles 0.995 of touching apart, turned
    +-10 degrees, 1e3 minor axes from the origin (float32)."""
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    pos = np.stack([(ix.ravel() + 0.5 * (iy.ravel() % 2)) * 10 * 0.995, iy.ravel() * 2 * 0.995, np.ones(nx * ny)], 1) + 1000.0
    ang = np.radians(rng.uniform(-10, 10, nx * ny))
    quat = np.stack([np.zeros_like(ang), np.zeros_like(ang), np.sin(ang / 2), np.cos(ang / 2)], 1)
    i, j = np.triu_indices(nx * ny, 1)
    close = np.linalg.norm(pos[i] - pos[j], axis=1) < 10.0
    i, j = i[close], j[close]
    needle = np.tile([5.0, 1.0, 1.0], (len(i), 1))
    return _f32(pos[i], quat[i], needle, pos[j], quat[j], needle)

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


# ----------------------------------------------------------------------------- near-touching pairs
#
# A held-out set of near-touching pairs: random shapes (needles up to 20:1, discs, spheres,
# triaxial blobs, sizes over 10:1), random orientations, plus aligned and slightly tilted pairs
# (parallel needles side by side, stacked discs, tips on faces, contact normals along body axes:
# the capsule prefilter is tight to the ellipsoid there), centres near the origin and 1,000 minor
# axes from it (a scene's positions). Each pair is placed at a prescribed signed depth by
# bisection on its separation along the contact normal, with a float64 reference depth
# (Riemannian Newton on phi in float64, independent of the code under test; checked against the
# multi-start scipy reference above), then rounded to float32 and measured again: the reference
# depth is that of the float32 pair the kernels see.

# Classification must agree with the reference beyond this signed depth [minor axes]: the float64
# Sturm chain is measured exact down to 1e-7 (docs/design/contacts.md); every pair of the set
# farther than this from touching is checked.
NEAR_EXCLUSION = 1.0e-7
# Below 1e-5 minor axes the depth is held to an absolute bound [minor axes]: measured max 3.8e-10
# (the float32 Newton normal's error enters phi to second order); a 2e-9 error at a depth of
# 1e-5 changes the Hertz force (~depth^1.5) by 3e-4 of itself and by < 1e-8 of the force of a
# typical contact (median depth 0.018 minor axes in a settled pile).
NEAR_DEPTH_ATOL = 2.0e-9
EPS32 = 2.0**-24


def _ref64_mats(q, h):
    return Rotation.from_quat(np.asarray(q, np.float64)).as_matrix() * np.asarray(h, np.float64)[:, None, :]


def _ref64_support(m, n):
    w = np.einsum("kji,kj->ki", m, n)
    e = np.linalg.norm(w, axis=1)
    return e, np.einsum("kij,kj->ki", m, w) / e[:, None]


def ref64_local_depth(ma, mb, r, n0, iters=30):
    """Float64 local minimum of phi(n) = h_A(n) + h_B(n) - n.r from n0 (Riemannian Newton), batched.

    Near touching the minimum next to the contact normal is the global one (the depth is far
    below the curvature radii). Returns (phi_min, n).
    """
    n = n0 / np.linalg.norm(n0, axis=1, keepdims=True)
    sa_full = np.einsum("kij,klj->kil", ma, ma)
    sb_full = np.einsum("kij,klj->kil", mb, mb)
    for _ in range(iters):
        ea, sa = _ref64_support(ma, n)
        eb, sb = _ref64_support(mb, n)
        g = sa + sb - r
        hess = (sa_full - np.einsum("ki,kj->kij", sa, sa)) / ea[:, None, None] + (sb_full - np.einsum("ki,kj->kij", sb, sb)) / eb[:, None, None]
        t1 = np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
        t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
        basis = np.stack([t1, np.cross(n, t1)], axis=2)
        gt = np.einsum("kia,ki->ka", basis, g)
        ht = np.einsum("kia,kij,kjb->kab", basis, hess, basis) - np.sum(n * g, axis=1)[:, None, None] * np.eye(2)
        step = np.einsum("kia,ka->ki", basis, -np.linalg.solve(ht, gt[:, :, None])[:, :, 0])
        sl = np.linalg.norm(step, axis=1, keepdims=True)
        n = n + step * np.minimum(1.0, 0.3 / np.maximum(sl, 1e-300))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    ea, _ = _ref64_support(ma, n)
    eb, _ = _ref64_support(mb, n)
    return ea + eb - np.sum(n * r, axis=1), n


def _random_shapes(rng, k):
    kind = rng.integers(5, size=k)
    a = np.ones(k)
    b = np.ones(k)
    sel = kind == 0  # needles 5:1 to 20:1
    a[sel], b[sel] = rng.uniform(5, 20, sel.sum()), rng.uniform(1, 1.5, sel.sum())
    sel = kind == 1  # discs
    a[sel] = rng.uniform(5, 10, sel.sum())
    b[sel] = a[sel] * rng.uniform(0.8, 1.0, sel.sum())
    sel = kind >= 3  # triaxial
    b[sel] = rng.uniform(1, 3, sel.sum())
    a[sel] = b[sel] * rng.uniform(1, 3, sel.sum())
    scale = np.where(rng.uniform(size=k) < 0.3, rng.uniform(0.3, 3.0, k), 1.0)  # kind 2: spheres
    return np.stack([a, b, np.ones(k)], axis=1) * scale[:, None]


def near_touching_set(rng, depths, offset=1.0, aligned=False):
    """Float32 pairs placed at signed depths ``depths`` [minor axes] (negative: gap), their float64
    reference depths [length] and normals, sigma (the smaller minor semi-axis)."""
    k = len(depths)
    if aligned:
        table = [((20, 1, 1), (20, 1, 1)), ((10, 10, 1), (10, 10, 1)), ((1, 1, 1), (10, 10, 1)), ((10, 10, 1), (20, 1, 1)), ((5, 1, 1), (1, 1, 1))]
        pick = rng.integers(len(table), size=k)
        ha = np.array([table[p][0] for p in pick], np.float64)
        hb = np.array([table[p][1] for p in pick], np.float64)
        base = Rotation.random(k, random_state=rng.integers(1 << 31))
        tilt = Rotation.from_rotvec(rng.normal(size=(k, 3)) * 10 ** rng.uniform(-6, -1, (k, 1)))
        qa, qb = base.as_quat(), (base * tilt).as_quat()
        axis = rng.integers(3, size=k)
        n = base.as_matrix()[np.arange(k), :, axis] * rng.choice([-1.0, 1.0], (k, 1))
    else:
        ha, hb = _random_shapes(rng, k), _random_shapes(rng, k)
        qa, qb = random_quat(rng, k), random_quat(rng, k)
        n = rng.normal(size=(k, 3))
        n /= np.linalg.norm(n, axis=1, keepdims=True)
    ha, qa, hb, qb = (x.astype(np.float32) for x in (ha, qa, hb, qb))
    ca = rng.uniform(-offset, offset, (k, 3)).astype(np.float32)
    sigma = np.minimum(ha.min(axis=1), hb.min(axis=1)).astype(np.float64)
    ma, mb = _ref64_mats(qa, ha), _ref64_mats(qb, hb)
    touch = _ref64_support(ma, n)[1] + _ref64_support(mb, n)[1]
    target = np.asarray(depths, np.float64) * sigma
    # bisection on t (c_b = c_a + touch + t n): the reference depth falls as t grows
    lo = -np.abs(target) * 2.0 - 1e-9 * sigma
    hi = np.abs(target) * 2.0 + 1e-9 * sigma
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        d, _ = ref64_local_depth(ma, mb, touch + mid[:, None] * n, n, iters=8)
        deeper = d > target
        lo, hi = np.where(deeper, mid, lo), np.where(deeper, hi, mid)
    cb = (ca.astype(np.float64) + touch + (0.5 * (lo + hi))[:, None] * n).astype(np.float32)
    ref, n_ref = ref64_local_depth(ma, mb, cb.astype(np.float64) - ca, n)
    return [ca, qa, ha, cb, qb, hb], ref, n_ref, sigma


def _held_out(seed, depths, n_per=40):
    """The held-out set at each signed depth: random and aligned pairs, near the origin and 1e3 minor axes from it."""
    rng = np.random.default_rng(seed)
    parts = [near_touching_set(rng, np.full(n_per, d), offset=off, aligned=al) for d in depths for off in (1.0, 1000.0) for al in (False, True)]
    pairs = [np.concatenate([p[0][k] for p in parts]) for k in range(6)]
    return pairs, np.concatenate([p[1] for p in parts]), np.concatenate([p[3] for p in parts]), np.concatenate([np.full(len(p[1]), d) for p, d in zip(parts, np.repeat(depths, 4))])


@wp.kernel
def _raw_depth_kernel(
    ca: wp.array[wp.vec3],
    qa: wp.array[wp.quat],
    ha: wp.array[wp.vec3],
    cb: wp.array[wp.vec3],
    qb: wp.array[wp.quat],
    hb: wp.array[wp.vec3],
    out: wp.array[float],
):
    """Signed depth of the default measure before the clamp at 0 (Perram-Wertheim 8 + Newton 4)."""
    i = wp.tid()
    f, lam, seed, k = ke.perram_wertheim(ca[i], qa[i], ha[i], cb[i], qb[i], hb[i], -1.0, 8)
    d, n, pa, pb, it, deep = ke.penetration_depth(ca[i], qa[i], ha[i], cb[i], qb[i], hb[i], seed, 4, True)
    out[i] = d


def test_near_touching_reference_agrees_with_multistart_reference():
    """The batched float64 Newton reference equals the multi-start scipy reference on near-touching pairs."""
    pairs, ref, n_ref, sigma = near_touching_set(np.random.default_rng(3), np.array([1e-4, 1e-5, -1e-5, 1e-3] * 2))
    for k in range(len(ref)):
        d_scipy, _ = ref_signed_depth(*(p[k] for p in pairs), n_random=2, seed=k)
        assert abs(d_scipy - ref[k]) <= 1e-10 * sigma[k], (k, d_scipy, ref[k])
    # the placement hit the prescribed depths up to the float32 rounding of c_b (~6e-8 |c_b|)
    np.testing.assert_allclose(ref / sigma, [1e-4, 1e-5, -1e-5, 1e-3] * 2, atol=1e-5)


@pytest.mark.parametrize("limits", [(8, 4), (30, 20)], ids=["simulation", "host"])
def test_near_touching_depth_relative_error(device, limits):
    """Hold the depth to 1e-3 relative at 1e-4 and 1e-5 minor axes deep and to NEAR_DEPTH_ATOL below, on the held-out set."""
    pairs, ref, sigma, target = _held_out(19, [1e-4, 1e-5, 3e-6, 1e-6])
    pw, nt = limits
    res = ellipsoid_overlap(*pairs, device=device, pw_iter_max=pw, newton_iter_max=nt, closest_points=False)
    rel_depth = ref / sigma
    deep = rel_depth >= 0.5e-5
    assert deep.sum() > 200 and (target <= 3e-6).sum() > 200
    rel = np.abs(res.depth[deep] - ref[deep]) / ref[deep]
    assert rel.max() <= DEPTH_RTOL, f"max relative depth error {rel.max():.2e}"
    shallow = (rel_depth > NEAR_EXCLUSION) & ~deep
    err = np.abs(res.depth[shallow] - ref[shallow]) / sigma[shallow]
    assert err.max() <= NEAR_DEPTH_ATOL, f"max absolute depth error {err.max():.2e} minor axes"


def test_near_touching_classification_matches_reference_and_depth(device):
    """Classify the held-out set like the float64 reference beyond NEAR_EXCLUSION, with every
    test (prefilter, filter, float64 chain, full narrow phase), and keep depth and verdict consistent."""
    pairs, ref, sigma, target = _held_out(23, [1e-4, 1e-5, 1e-6, -1e-6, -1e-5, -1e-4])
    checked = np.abs(ref) > NEAR_EXCLUSION * sigma
    assert checked.sum() > 0.9 * len(ref)
    truth = ref < 0.0
    verdicts = {
        "mixed": ellipsoid_separated(*pairs, device=device),
        "float64": ellipsoid_separated(*pairs, device=device, precision="float64"),
        "mixed, no prefilter": ellipsoid_separated(*pairs, device=device, prefilter=False),
        "narrow phase": ellipsoid_overlap(*pairs, device=device, pw_iter_max=8, newton_iter_max=4).separated,
    }
    for name, sep in verdicts.items():
        wrong = checked & (sep != truth)
        assert not wrong.any(), f"{name}: {wrong.sum()} misclassified, depths/sigma {ref[wrong] / sigma[wrong]}"
    # the verdict and the signed depth the measure computes agree to NEAR_EXCLUSION on every pair
    raw = wp.zeros(len(ref), dtype=float, device=device)
    wp.launch(_raw_depth_kernel, dim=len(ref), inputs=_wp(device, *pairs), outputs=[raw], device=device)
    raw = raw.numpy() / sigma
    sep = verdicts["mixed"]
    assert np.all(raw[sep] < NEAR_EXCLUSION) and np.all(raw[~sep] > -NEAR_EXCLUSION)


def _capsule_gap64(pairs):
    """Float64 gap of the enclosing capsules (segment distance by golden section, exact inner step)."""
    ca, qa, ha, cb, qb, hb = (np.asarray(x, np.float64) for x in pairs)
    ua = Rotation.from_quat(qa).as_matrix()[:, :, 0] * (ha[:, 0] - ha[:, 1])[:, None]
    ub = Rotation.from_quat(qb).as_matrix()[:, :, 0] * (hb[:, 0] - hb[:, 1])[:, None]
    p1, d1, p2, d2 = ca - ua, 2 * ua, cb - ub, 2 * ub

    def dist(s):
        a = p1 + s[:, None] * d1
        t = np.clip(np.sum((a - p2) * d2, 1) / np.maximum(np.sum(d2 * d2, 1), 1e-300), 0.0, 1.0)
        return np.linalg.norm(a - p2 - t[:, None] * d2, axis=1)

    lo, hi = np.zeros(len(ca)), np.ones(len(ca))
    g = (np.sqrt(5.0) - 1.0) / 2.0
    for _ in range(120):  # the distance is convex in s
        m1, m2 = hi - g * (hi - lo), lo + g * (hi - lo)
        left = dist(m1) < dist(m2)
        hi, lo = np.where(left, m2, hi), np.where(left, lo, m1)
    d = np.minimum.reduce([dist(0.5 * (lo + hi)), dist(np.zeros(len(ca))), dist(np.ones(len(ca)))])
    return d - ha[:, 1] - hb[:, 1]


def test_capsule_gap_bound_holds(device):
    """The capsule gap is a lower bound on the float64 capsule gap (rounding bound included) on the
    held-out set, random pairs and nearly parallel needles; the rounding it covers is measured."""
    pairs, ref, sigma, target = _held_out(29, [1e-4, 1e-5, -1e-5, -1e-4], n_per=30)
    # nearly parallel needles side by side, tilted 1e-5..1e-2 rad, 1e-5..1e-4 minor axes deep: the
    # parallel branch of the segment distance once overestimated their gap by half the divergence
    rng = np.random.default_rng(31)
    k = 200
    base = Rotation.random(k, random_state=5)
    qa = base.as_quat()
    qb = (base * Rotation.from_rotvec(rng.normal(size=(k, 3)) * 10 ** rng.uniform(-5, -2, (k, 1)))).as_quat()
    side = base.as_matrix()[:, :, 1]
    ca = rng.uniform(-1, 1, (k, 3))
    needle = np.tile(SHAPES["needle"], (k, 1))
    cb = ca + side * (2.0 - 10 ** rng.uniform(-5, -4, k))[:, None]
    par = _f32(ca, qa, needle, cb, qb, needle)
    par_ref, _ = ref64_local_depth(_ref64_mats(par[1], par[2]), _ref64_mats(par[4], par[5]), par[3].astype(np.float64) - par[0], side)
    allp = [np.concatenate([a, b]) for a, b in zip(pairs, par)]
    out = wp.zeros(len(allp[0]), dtype=float, device=device)
    wp.launch(_capsule_kernel, dim=len(out), inputs=_wp(device, *allp), outputs=[out], device=device)
    gap = out.numpy().astype(np.float64)
    g64 = _capsule_gap64(allp)
    scale = EPS32 * (np.linalg.norm(allp[3].astype(np.float64) - allp[0], axis=1) + allp[2][:, 0] + allp[5][:, 0])
    assert np.all(gap <= g64), f"gap above the float64 gap by {np.max((gap - g64) / scale):.1f} eps32 L"
    # the float32 gap before the bound is within 4 eps32 L of float64 (measured 2.6): the bound of
    # 16 holds with a margin, and is not so loose that it passes separated pairs on for nothing
    raw = gap + float(ke.CAPSULE_GAP_ULPS) * scale
    assert np.max(np.abs(raw - g64) / scale) < 4.0
    # the nearly parallel pairs overlap by 1e-5 to ~1e-2 minor axes, and none is rejected
    assert np.all(par_ref > 0.9e-5) and np.median(par_ref) < 1e-3
    assert not ellipsoid_separated(*par, device=device).any()


@wp.kernel
def _certificate_parts(
    ca: wp.array[wp.vec3],
    qa: wp.array[wp.quat],
    ha: wp.array[wp.vec3],
    cb: wp.array[wp.vec3],
    qb: wp.array[wp.quat],
    hb: wp.array[wp.vec3],
    p_out: wp.array[wp.vec3],
    m_out: wp.array[wp.vec3],
    values_out: wp.array[wp.vec3],
    sigma_out: wp.array[float],
):
    """The filter's trial point and normal (local frame) and its float32 G_A, G_B and phi there."""
    i = wp.tid()
    rab, r, da, db, sigma = ke.pair_local_frame(ca[i], qa[i], ha[i], cb[i], qb[i], hb[i])
    f, lam, y, k = ke.perram_wertheim_local(rab, r, da, db, -1.0, ke.FILTER_PW_ITERS)
    p = (1.0 - lam) * wp.cw_mul(wp.cw_mul(da, da), y)
    m = wp.normalize(y)
    za = wp.cw_div(p, da)
    zb = wp.cw_div(wp.transpose(rab) * (p - r), db)
    phi = wp.length(wp.cw_mul(da, m)) + wp.length(wp.cw_mul(db, wp.transpose(rab) * m)) - wp.dot(m, r)
    p_out[i] = p
    m_out[i] = m
    values_out[i] = wp.vec3(wp.dot(za, za), wp.dot(zb, zb), phi)
    sigma_out[i] = sigma


def test_separation_filter_margins_hold(device):
    """The filter's float32 G_A, G_B and phi stay within a quarter of their margin of float64 on the held-out set."""
    pairs, ref, sigma, target = _held_out(37, [1e-3, 1e-5, -1e-5, -1e-3], n_per=30)
    n = len(ref)
    outs = [wp.zeros(n, dtype=wp.vec3, device=device) for _ in range(3)] + [wp.zeros(n, dtype=float, device=device)]
    wp.launch(_certificate_parts, dim=n, inputs=_wp(device, *pairs), outputs=outs, device=device)
    p, m, vals, sg = (o.numpy().astype(np.float64) for o in outs)
    ca, qa, ha, cb, qb, hb = (x.astype(np.float64) for x in pairs)
    ra, rb = Rotation.from_quat(qa).as_matrix(), Rotation.from_quat(qb).as_matrix()
    rab = np.einsum("kji,kjl->kil", ra, rb)
    r = np.einsum("kji,kj->ki", ra, cb - ca) / sg[:, None]
    da, db = ha / sg[:, None], hb / sg[:, None]
    ga = np.sum((p / da) ** 2, axis=1)
    gb = np.sum((np.einsum("kji,kj->ki", rab, p - r) / db) ** 2, axis=1)
    phi = np.linalg.norm(da * m, axis=1) + np.linalg.norm(db * np.einsum("kji,kj->ki", rab, m), axis=1) - np.sum(m * r, axis=1)
    tol = float(ke.FILTER_ULPS) * EPS32 * (np.linalg.norm(r, axis=1) + da.max(1) + db.max(1))
    # margins as the filter applies them: 2 tol / c on G (|G| ~ 1 where it decides), tol on phi
    assert np.max(np.abs(vals[:, 0] - ga) * np.sqrt(np.minimum(ga, 1.0)) / (2 * tol / da.min(1))) < 0.25
    assert np.max(np.abs(vals[:, 1] - gb) * np.sqrt(np.minimum(gb, 1.0)) / (2 * tol / db.min(1))) < 0.25
    assert np.max(np.abs(vals[:, 2] - phi) / tol) < 0.25


def test_separation_filter_matches_float64(device):
    """The float32 filter decides only as the float64 test does, on random pairs, a settled layer's
    candidates and the held-out near-touching set; deferral counted."""
    rng = np.random.default_rng(43)
    random_pairs = shape_pairs(rng, 600)
    # a flat layer of 5:1 needles 0.995 of touching apart, turned +-10 deg (bench_contacts' layer),
    # 1e3 minor axes from the origin: every pair within the bounding spheres
    layer = needle_layer_pairs(rng, 12, 40)
    near, ref, sigma, target = _held_out(41, [1e-4, 1e-5, 1e-6, -1e-6, -1e-5, -1e-4], n_per=20)
    deferred = {}
    for name, pairs in (("random", random_pairs), ("layer", layer), ("near", near)):
        verdict = ellipsoid_separation_filter(*pairs, device=device)
        s64 = ellipsoid_separated(*pairs, device=device, precision="float64")
        decided = verdict >= 0
        assert np.all((verdict[decided] == 1) == s64[decided]), name
        np.testing.assert_array_equal(ellipsoid_separated(*pairs, device=device), s64)
        # of the pairs past the capsule prefilter, the share the float64 chain still decides
        gap = wp.zeros(len(s64), dtype=float, device=device)
        wp.launch(_capsule_kernel, dim=len(s64), inputs=_wp(device, *pairs), outputs=[gap], device=device)
        deferred[name] = np.count_nonzero(~decided) / np.count_nonzero(gap.numpy() <= 0.0)
        if name == "layer":
            assert 0.05 * len(s64) < np.count_nonzero(~s64) < 0.5 * len(s64)  # both classes present
    # the clear cases are decided in float32, the near-touching deferred (bench_precision.py on
    # larger sets of the same kinds: 0.24 %, 0.16 % and 85 %)
    assert deferred["random"] < 0.02 and deferred["layer"] < 0.02 and deferred["near"] > 0.5, deferred
