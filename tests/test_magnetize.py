"""Single-particle magnetisation: saturated (energy minimum on the sphere) and linear soft iron."""

import numpy as np
import pytest
from scipy.optimize import brentq, minimize
from scipy.spatial.transform import Rotation

from warpmag.particles import demag_factors, magnetize, moments_reference, saturated_direction, saturated_energy

# Brute force: 200k Fibonacci directions (spacing ~5e-3 rad) polished by BFGS to |grad| ~1e-12;
# the polished minimum is good to ~1e-10 in energy and ~1e-6 rad in direction (flat minima).
ENERGY_TOL = 1.0e-10
ANGLE_TOL_HOST = 1.0e-5
# Device float32: rotation and secular solve each round at ~1e-7; measured angle error < 2e-6
# except near the hard case, where |u| is set by sqrt(1 - |u_other|^2) (conditioning 1/|u_min|).
ANGLE_TOL_DEVICE = 2.0e-5
# Device moments relative to Ms V (float32 volume, rotations, divisions).
MOMENT_TOL_DEVICE = 2.0e-6

MS = 1.7e6  # [A/m], iron
RNG_SEED = 42


def _fibonacci_sphere(n):
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5.0**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_DIRS = _fibonacci_sphere(200_000)


def _brute_force(h, n):
    """Global minimiser of -h·u + 1/2 sum N u^2: dense search, then a local BFGS polish."""
    e = -(_DIRS @ h) + 0.5 * (_DIRS * _DIRS) @ n
    u0 = _DIRS[np.argmin(e)]
    e1 = np.cross(u0, [1.0, 0.0, 0.0] if abs(u0[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u0, e1)

    def u_of(x):
        v = u0 + x[0] * e1 + x[1] * e2
        return v / np.linalg.norm(v)

    res = minimize(lambda x: saturated_energy(u_of(x), h, n), np.zeros(2), method="BFGS", options={"gtol": 1e-13})
    return u_of(res.x)


def _angle(u, v):
    return np.arctan2(np.linalg.norm(np.cross(u, v)), np.dot(u, v))


def _random_cases(rng, count):
    """(h = H_body / Ms, N) pairs: random shapes, weak to strong fields."""
    cases = []
    for _ in range(count):
        n = demag_factors(rng.uniform(0.05, 1.0, 3))
        h = rng.normal(size=3) * 10.0 ** rng.uniform(-3, 1)  # |h| from ~1e-3 N to 10 (saturating)
        cases.append((h, n))
    return cases


def _hard_cases():
    """Needle (100:10:1 ... ) with h exactly perpendicular to the long axis and |h| below the gap."""
    n = demag_factors([1.0, 0.1, 0.05])
    cases = [(np.array([0.0, 0.5 * (n[1] - n[0]), 0.0]), n), (np.array([0.0, 0.3 * (n[1] - n[0]), 0.2 * (n[2] - n[0])]), n)]
    n2 = demag_factors([1.0, 0.3, 0.3])  # prolate spheroid: tie between y and z
    cases.append((np.array([0.0, 0.4 * (n2[1] - n2[0]), -0.3 * (n2[1] - n2[0])]), n2))
    return cases


def test_saturated_host_is_global_minimum():
    """Match brute force over 200k directions for random, weak, strong and hard-case fields."""
    rng = np.random.default_rng(RNG_SEED)
    for h, n in _random_cases(rng, 20) + _hard_cases():
        u = saturated_direction(h, n)
        ub = _brute_force(h, n)
        assert abs(np.linalg.norm(u) - 1.0) < 1e-14
        assert saturated_energy(u, h, n) <= saturated_energy(ub, h, n) + ENERGY_TOL
        if h[np.argmin(n)] != 0.0:  # hard case: +-u are both global minima, compared below
            assert _angle(u, ub) < ANGLE_TOL_HOST


def test_saturated_hard_case_closed_form():
    """Match u = ((D - D_min)^+ h) + t e_min with |u| = 1 when h has no easy-axis component."""
    for h, n in _hard_cases():
        u = saturated_direction(h, n)
        d = n - n.min()
        k = int(np.argmin(n))
        u_ref = np.where(d > 0.0, h / np.where(d > 0.0, d, 1.0), 0.0)
        u_ref[k] = np.sqrt(1.0 - u_ref @ u_ref)
        np.testing.assert_allclose(u, u_ref, atol=1e-14)


def test_saturated_finds_global_not_local_minimum():
    """Find the global minimum where local descent from the other easy-axis end gets stuck."""
    n = demag_factors([1.0, 0.1, 0.1])
    gap = n[1] - n[0]
    h = np.array([-0.05 * gap, 0.4 * gap, 0.0])  # both +x and -x are local minima; -x is lower
    u_local = np.array([1.0, 0.0, 0.0])
    for _ in range(20000):  # projected gradient descent from +x
        grad = -h + n * u_local
        u_local = u_local - 0.5 * (grad - (grad @ u_local) * u_local)
        u_local /= np.linalg.norm(u_local)
    u = saturated_direction(h, n)
    assert u_local[0] > 0.0 and u[0] < 0.0
    assert saturated_energy(u, h, n) < saturated_energy(u_local, h, n) - 0.05 * gap
    assert _angle(u, _brute_force(h, n)) < ANGLE_TOL_HOST


def test_saturated_device_matches_brute_force(device):
    """Match brute force with the float32 device model in random orientations."""
    rng = np.random.default_rng(RNG_SEED)
    cases = _random_cases(rng, 12) + _hard_cases()
    q = Rotation.random(len(cases), random_state=7)
    h_body = np.array([h for h, _ in cases]) * MS
    demag = np.array([n for _, n in cases])
    semi = np.full((len(cases), 3), 1e-4)  # only the volume uses the semi-axes when demag is given
    h_world = q.apply(h_body)
    m = magnetize(h_world, q.as_quat(), semi, MS, 1.0, "saturated", device=device, demag_np=demag)
    vol = 4.0 / 3.0 * np.pi * 1e-12
    u_dev = q.inv().apply(m) / (MS * vol)
    np.testing.assert_allclose(np.linalg.norm(u_dev, axis=1), 1.0, atol=MOMENT_TOL_DEVICE)
    for i, (h, n) in enumerate(cases):
        ub = _brute_force(h, n)
        ud = u_dev[i].copy()
        if h[np.argmin(n)] == 0.0:
            # hard case: after the float32 rotation h has a ~1e-8 easy-axis part whose sign picks
            # one of the two (otherwise equal) minima; compare up to that sign
            k = np.argmin(n)
            ub[k], ud[k] = abs(ub[k]), abs(ud[k])
        assert _angle(ud, ub) < ANGLE_TOL_DEVICE


def test_sphere_in_uniform_field_both_models(device):
    """Match M = 3 chi/(chi + 3) H (linear) and M = Ms H/|H| (saturated) for a sphere."""
    rng = np.random.default_rng(RNG_SEED)
    count = 16
    q = Rotation.random(count, random_state=3)
    semi = np.full((count, 3), 2e-4)
    vol = 4.0 / 3.0 * np.pi * 2e-4**3
    chi = 50.0
    h = rng.normal(size=(count, 3)) * 1e3  # weak: |M| = 3 chi/(chi + 3) |H| < Ms
    m_lin = magnetize(h, q.as_quat(), semi, MS, chi, "linear", device=device)
    np.testing.assert_allclose(m_lin, vol * 3 * chi / (chi + 3) * h, rtol=MOMENT_TOL_DEVICE, atol=MOMENT_TOL_DEVICE * MS * vol)
    m_sat = magnetize(h, q.as_quat(), semi, MS, chi, "saturated", device=device)
    ref = MS * vol * h / np.linalg.norm(h, axis=1, keepdims=True)
    np.testing.assert_allclose(m_sat, ref, atol=MOMENT_TOL_DEVICE * MS * vol)


def _prolate_factors(m):
    na = (m / np.sqrt(m * m - 1.0) * np.arccosh(m) - 1.0) / (m * m - 1.0)
    return np.array([na, 0.5 * (1.0 - na), 0.5 * (1.0 - na)])


def test_prolate_linear_closed_form_and_cap(device):
    """Match M_k = H_k / (N_k + 1/chi) per body axis (Osborne N), and the Ms cap, in random orientations."""
    rng = np.random.default_rng(RNG_SEED)
    count = 24
    q = Rotation.random(count, random_state=5)
    aspect = 4.0
    semi = np.tile([aspect * 1e-4, 1e-4, 1e-4], (count, 1))
    vol = 4.0 / 3.0 * np.pi * aspect * 1e-12
    n = _prolate_factors(aspect)
    chi = 200.0
    h_body = rng.normal(size=(count, 3)) * 10.0 ** rng.uniform(2, 7, (count, 1))  # up to deep saturation
    mb = h_body / (n + 1.0 / chi)
    over = np.linalg.norm(mb, axis=1) > MS
    mb[over] *= MS / np.linalg.norm(mb[over], axis=1, keepdims=True)
    assert over.any() and (~over).any()
    m = magnetize(q.apply(h_body), q.as_quat(), semi, MS, chi, "linear", device=device)
    ref = vol * q.apply(mb)
    scale = np.linalg.norm(ref, axis=1, keepdims=True)
    assert np.max(np.linalg.norm(m - ref, axis=1, keepdims=True) / scale) < MOMENT_TOL_DEVICE * 5
    np.testing.assert_allclose(moments_reference(q.apply(h_body), q.as_quat(), semi, MS, chi, "linear"), ref, rtol=1e-9)


def test_prolate_saturated_stationarity_angle(device):
    """Match the angle from h sin(theta - phi) = (N_b - N_a)/2 sin(2 phi) for a spheroid at an angle."""
    rng = np.random.default_rng(RNG_SEED)
    aspect = 5.0
    n = _prolate_factors(aspect)
    gap = n[1] - n[0]
    semi = np.array([aspect, 1.0, 1.0]) * 1e-4
    cases, phis = [], []
    for theta in (0.3, 0.8, 1.2, 1.5):
        for hmag in (0.2 * gap, gap, 5.0 * gap):
            # E(phi) = -h cos(theta - phi) + 1/2 (N_a cos^2 phi + N_b sin^2 phi); minimum in [0, theta]
            f = lambda p, hm=hmag, th=theta: -hm * np.sin(th - p) + 0.5 * gap * np.sin(2 * p)  # noqa: E731
            phis.append(brentq(f, 0.0, theta, xtol=1e-15) if f(theta) > 0 else theta)
            cases.append(hmag * np.array([np.cos(theta), np.sin(theta), 0.0]))
    count = len(cases)
    q = Rotation.random(count, random_state=11)
    h_world = q.apply(np.array(cases) * MS)
    m = magnetize(h_world, q.as_quat(), np.tile(semi, (count, 1)), MS, 1.0, "saturated", device=device)
    u = q.inv().apply(m)
    phi_dev = np.arctan2(u[:, 1], u[:, 0])
    np.testing.assert_allclose(phi_dev, phis, atol=ANGLE_TOL_DEVICE)
    for h, phi in zip(cases, phis):
        u_host = saturated_direction(h, n)
        assert abs(np.arctan2(u_host[1], u_host[0]) - phi) < 1e-12


def test_magnetize_rejects_unknown_model():
    """Reject a model name that is neither saturated nor linear."""
    with pytest.raises(ValueError):
        magnetize(np.zeros((1, 3)), [[0, 0, 0, 1.0]], [[1e-4, 1e-4, 1e-4]], MS, 1.0, "hysteretic", device="cpu")
