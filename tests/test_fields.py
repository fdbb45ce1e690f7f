"""Field sources: float64 host formulas vs magpylib and closed forms; float32 device vs float64.

Relative error of a field is |B - B_ref| / |B_ref| per point (max over points); of a gradient,
the Frobenius norm |G - G_ref| / |G_ref|. Points exactly on a singular set (magnet surface,
wire, loop) are never used; points near them are.
"""

import magpylib as magpy
import magpylib.func as mpf
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from warpmag.fields import (
    MU_0,
    CuboidMagnet,
    CurrentLoop,
    CylinderMagnet,
    Dipole,
    MagnetizedSphere,
    Solenoid,
    Superposition,
    UniformField,
    Wire,
    source_from_config,
)

# magpylib uses CODATA mu0, warpmag 4π·1e-7 (5.5e-10 apart); both are float64 and otherwise
# agree to ~1e-13, so 1e-8 leaves room for conditioning near singular sets.
REF_TOL = 1.0e-8
# Central differences with step 1e-6 of the source size: truncation ~ (h/d)^2, rounding ~ 1e-16/h,
# both ≲ 1e-7 at points ≥ 1% of the size away from singular sets.
FD_TOL = 1.0e-5
# Symmetry/trace of an analytic float64 gradient: rounding only.
SYM_TOL = 1.0e-10
# Float32 device vs float64 host: measured max 3e-5 (worst at 3-4 source sizes, where the exact
# corner/end sums still cancel before the far-field quadrature takes over), ~1e-6 elsewhere.
DEVICE_TOL = 6.0e-5

AX = np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5])
ROT_AX = Rotation.align_vectors([AX], [[0.0, 0.0, 1.0]])[0]
CENTER = np.array([0.001, 0.002, -0.003])
QUAT = Rotation.from_euler("xyz", [0.3, -0.7, 1.1]).as_quat()  # scipy and Warp: (x, y, z, w)


def _rel(b, ref):
    return np.max(np.linalg.norm(b - ref, axis=-1) / np.linalg.norm(ref, axis=-1))


def _rel_g(g, ref):
    return np.max(np.linalg.norm(g - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2)))


def _pairs():
    """(warpmag source, magpylib reference callable, size) for each magpylib-covered source."""
    return {
        "cuboid": (
            CuboidMagnet(CENTER, [0.02, 0.01, 0.03], [0.3, -0.5, 1.1], QUAT),
            lambda p: mpf.cuboid_field(
                "B", p, [0.02, 0.01, 0.03], [0.3, -0.5, 1.1], positions=CENTER, orientations=Rotation.from_quat(QUAT)
            ),
            0.02,
        ),
        "cylinder": (
            CylinderMagnet(CENTER, AX, 0.02, 0.03, 1.2),
            lambda p: mpf.cylinder_field("B", p, [0.02, 0.03], [0, 0, 1.2], positions=CENTER, orientations=ROT_AX),
            0.02,
        ),
        "loop": (
            CurrentLoop(CENTER, AX, 0.01, 3.0),
            lambda p: mpf.circle_field("B", p, 0.02, 3.0, positions=CENTER, orientations=ROT_AX),
            0.01,
        ),
        "wire": (
            Wire(CENTER, [0.01, -0.02, 0.015], 3.0),
            lambda p: mpf.polyline_field("B", p, CENTER, [0.01, -0.02, 0.015], 3.0),
            0.03,
        ),
        "dipole": (
            Dipole(CENTER, [0.1, 0.2, -0.3]),
            lambda p: mpf.dipole_field("B", p, [0.1, 0.2, -0.3], positions=CENTER),
            0.01,
        ),
        "sphere": (
            MagnetizedSphere(CENTER, 0.02, [0.3, -0.5, 1.1]),
            lambda p: magpy.magnet.Sphere(polarization=[0.3, -0.5, 1.1], diameter=0.02, position=CENTER).getB(p),
            0.008,  # random points within 2.5 x 0.008 of the centre: 6 % of them inside
        ),
    }


def _random_points(rng, n, scale):
    return CENTER + rng.uniform(-2.5 * scale, 2.5 * scale, (n, 3))


def _near_singular_points():
    """Points close to (not on) each source's singular set, in each source's own placement."""
    pts = {}
    # cuboid: local frame points in face planes outside the magnet, on edge-line extensions, and
    # just off a face and an edge
    half = np.array([0.01, 0.005, 0.015])
    loc = np.array(
        [
            [0.02, 0.0, half[2]],  # face plane z = c, outside
            [half[0], -0.02, half[2]],  # extension of an edge line
            [0.3 * half[0], -0.2 * half[1], -half[2] * (1 + 1e-7)],  # just below the bottom face
            [half[0] * (1 - 1e-6), half[1] * 0.5, half[2] * 0.5],  # just inside a side face
            [-half[0] * 2, -half[1], -half[2] * 3],  # edge-plane intersection
        ]
    )
    pts["cuboid"] = CENTER + loc @ Rotation.from_quat(QUAT).as_matrix().T
    # cylinder: near the rim, inside and outside, just off the side wall and the end face
    r, h = 0.01, 0.015
    e1 = np.cross(AX, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    cyl = [(r * (1 + 1e-6), h * (1 + 1e-6)), (r * (1 - 1e-6), h * (1 + 1e-5)), (r * (1 + 1e-7), 0.3 * h),
           (0.5 * r, h * (1 + 1e-7)), (r * (1 + 1e-4), -h * (1 - 1e-4)), (1e-9, 2 * h)]  # fmt: skip
    pts["cylinder"] = np.array([CENTER + rho * e1 + z * AX for rho, z in cyl])
    # loop: on the axis, next to the axis, close to the wire
    a = 0.01
    lp = [(0.0, 0.003), (0.0, -0.02), (1e-9, 0.001), (a * (1 + 1e-5), 0.0), (a, a * 1e-5), (a * (1 - 1e-6), a * 1e-6)]
    pts["loop"] = np.array([CENTER + rho * e1 + z * AX for rho, z in lp])
    # wire: very close to its middle, near an end, and on its axis extension
    s, e = CENTER, np.array([0.01, -0.02, 0.015])
    u = (e - s) / np.linalg.norm(e - s)
    n1 = np.cross(u, [0.0, 0.0, 1.0])
    n1 /= np.linalg.norm(n1)
    pts["wire"] = np.array(
        [0.5 * (s + e) + 1e-7 * n1, 0.5 * (s + e) + 1e-5 * n1, e + 1e-6 * n1 + 1e-6 * u, s + 1e-4 * n1]
    )
    pts["dipole"] = CENTER + np.array([[1e-6, 0, 0], [0, 0, 1e-3], [1e-4, -2e-4, 3e-4]])
    # sphere (radius 0.01): just inside and just outside its surface, and at its centre
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.3, -0.4, 0.5], [-0.6, 0.2, 0.1]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    shell = [0.01 * (1 - 1e-6), 0.01 * (1 + 1e-6), 0.01 * (1 - 1e-4), 0.01 * (1 + 1e-4)]
    pts["sphere"] = np.vstack([CENTER + r * d for r in shell] + [CENTER[None]])
    return pts


@pytest.mark.parametrize("name", ["cuboid", "cylinder", "loop", "wire", "dipole", "sphere"])
def test_field_matches_magpylib_random_points(name):
    """Match magpylib's B at random points around each source."""
    rng = np.random.default_rng(42)
    src, ref_fn, size = _pairs()[name]
    p = _random_points(rng, 400, size)
    assert _rel(src.field(p), ref_fn(p)) < REF_TOL


@pytest.mark.parametrize("name", ["cuboid", "cylinder", "loop", "wire", "dipole", "sphere"])
def test_field_matches_magpylib_near_singular_sets(name):
    """Match magpylib on loop axes, close to wires, in cuboid edge planes and near cylinder rims."""
    src, ref_fn, _ = _pairs()[name]
    p = _near_singular_points()[name]
    b = src.field(p)
    assert np.all(np.isfinite(b))
    assert _rel(b, ref_fn(p)) < REF_TOL


LD = np.longdouble


def _cuboid_naive_ld(p_local, half, pol):
    """Textbook surface-charge corner sums (no stabilisation) in long double, unrotated cuboid."""
    b = np.zeros(3, dtype=LD)
    for axis, perm in ((0, (1, 2, 0)), (1, (2, 0, 1)), (2, (0, 1, 2))):
        perm = list(perm)
        x, y, z = np.asarray(p_local, dtype=LD)[perm]
        a, bb, c = np.asarray(half, dtype=LD)[perm]
        h = np.zeros(3, dtype=LD)
        for sig, z0 in ((1, c), (-1, -c)):
            w = z - z0
            for su, u in ((-1, x - a), (1, x + a)):
                for sv, v in ((-1, y - bb), (1, y + bb)):
                    s = sig * su * sv
                    r = np.sqrt(u * u + v * v + w * w)
                    with np.errstate(divide="ignore"):  # w = 0 in a face plane: atan(inf) = pi/2
                        h += s * np.array([-np.log(v + r), -np.log(u + r), np.arctan(u * v / (w * r))])
        b[perm] += LD(pol[axis]) * h / (4 * LD(np.pi))
    return b.astype(np.float64)


def _wire_naive_ld(p, start, end, current):
    """B = mu0 I / (4 pi d) (cos t1 - cos t2) e_phi in long double."""
    p, s, e = (np.asarray(v, dtype=LD) for v in (p, start, end))
    u = (e - s) / np.sqrt(np.sum((e - s) ** 2))
    r1, r2 = p - s, p - e
    cr = np.cross(u, r1)
    c1 = np.sum(r1 * u) / np.sqrt(np.sum(r1 * r1))
    c2 = np.sum(r2 * u) / np.sqrt(np.sum(r2 * r2))
    return (LD(1e-7) * LD(current) * (c1 - c2) * cr / np.sum(cr * cr)).astype(np.float64)


@pytest.mark.skipif(np.finfo(np.longdouble).eps > 1e-18, reason="needs an extended-precision long double")
def test_field_matches_extended_precision_where_magpylib_loses_digits():
    """Match long-double naive formulas just above a cuboid edge and just off a wire's axis extension."""
    half = np.array([0.01, 0.005, 0.015])
    pol = [0.3, -0.5, 1.1]
    cub = CuboidMagnet([0, 0, 0], 2 * half, pol)
    for p in ([half[0], 0.3 * half[1], half[2] * (1 + 1e-6)], [-half[0] * (1 + 1e-7), 0.2 * half[1], -half[2]]):
        ref = _cuboid_naive_ld(p, half, pol)  # rounding ~1e-19 * (size / 1e-9 m) ~ 1e-12
        assert _rel(cub.field(np.array([p])), ref[None]) < REF_TOL
    s, e = np.array([0.0, 0.0, 0.0]), np.array([0.01, -0.02, 0.015])
    u = (e - s) / np.linalg.norm(e - s)
    n1 = np.cross(u, [0.0, 0.0, 1.0])
    n1 /= np.linalg.norm(n1)
    w = Wire(s, e, 3.0)
    for p in (e + 0.01 * u + 1e-6 * n1, s - 0.02 * u + 1e-6 * n1):
        ref = _wire_naive_ld(p, s, e, 3.0)  # cos t1 - cos t2 cancels as (1e-6/0.02)^2: 1e-19 * 4e8 ~ 4e-11
        assert _rel(w.field(np.array([p])), ref[None]) < REF_TOL


def _fd_gradient(fn, p, h):
    g = np.zeros((p.shape[0], 3, 3))
    for j in range(3):
        d = np.zeros(3)
        d[j] = h
        g[:, :, j] = (fn(p + d) - fn(p - d)) / (2.0 * h)
    return g


def _all_sources():
    out = {k: v[0] for k, v in _pairs().items()}
    out["solenoid"] = Solenoid(CENTER, AX, 0.01, 0.03, 120, 2.0)
    return out


def _points_away_from_singular_sets(src, rng, n, size):
    """Random points at least 2% of ``size`` away from the source's surfaces/wires (by rejection)."""
    p = _random_points(rng, 4 * n, size)
    h = 0.02 * size
    keep = np.ones(len(p), dtype=bool)
    for j in range(3):
        for s in (-1.0, 1.0):
            d = np.zeros(3)
            d[j] = s * h
            # a point is kept when the field is smooth over a 2%-size neighbourhood
            keep &= np.linalg.norm(src.field(p + d) - src.field(p), axis=1) < 0.2 * np.linalg.norm(src.field(p), axis=1)
    return p[keep][:n]


@pytest.mark.parametrize("name", ["cuboid", "cylinder", "loop", "wire", "dipole"])
def test_gradient_matches_finite_difference_of_magpylib(name):
    """Match central differences of magpylib's field with the analytic gradient."""
    rng = np.random.default_rng(42)
    src, ref_fn, size = _pairs()[name]
    p = _points_away_from_singular_sets(src, rng, 200, size)
    g_ref = _fd_gradient(ref_fn, p, 1.0e-6 * size)
    assert _rel_g(src.gradient(p), g_ref) < FD_TOL


def test_sphere_field_inside_outside_and_gradient():
    """Check the magnetised sphere against magpylib on random points inside and outside (both
    present), its uniform interior 2/3 J, and its gradient against central differences of
    magpylib's field: zero inside, the dipole's outside."""
    rng = np.random.default_rng(42)
    src, ref_fn, size = _pairs()["sphere"]
    p = _random_points(rng, 400, size)
    r = np.linalg.norm(p - CENTER, axis=1)
    inside = r < src.radius
    assert 10 < inside.sum() < 390  # both sides are sampled
    assert _rel(src.field(p), ref_fn(p)) < REF_TOL
    np.testing.assert_allclose(src.field(p[inside]), np.broadcast_to(2.0 / 3.0 * src.polarization, (inside.sum(), 3)), rtol=1e-14)
    q = _points_away_from_singular_sets(src, rng, 300, size)
    qin = np.linalg.norm(q - CENTER, axis=1) < src.radius
    assert qin.sum() > 5 and (~qin).sum() > 100
    g = src.gradient(q)
    g_ref = _fd_gradient(ref_fn, q, 1.0e-6 * size)
    assert np.all(g[qin] == 0.0)
    assert np.abs(g_ref[qin]).max() < FD_TOL * np.linalg.norm(g_ref[~qin], axis=(1, 2)).min()
    assert _rel_g(g[~qin], g_ref[~qin]) < FD_TOL
    # outside, exactly a point dipole of moment J V / mu0
    dip = Dipole(CENTER, np.asarray(src.polarization) * (4.0 / 3.0 * np.pi * src.radius**3) / MU_0)
    np.testing.assert_allclose(src.gradient(q[~qin]), dip.gradient(q[~qin]), rtol=1e-12, atol=1e-12 * np.abs(g[~qin]).max())


def test_solenoid_gradient_matches_finite_difference():
    """Match central differences of the solenoid field with its end-loop gradient."""
    rng = np.random.default_rng(42)
    src = _all_sources()["solenoid"]
    p = _points_away_from_singular_sets(src, rng, 200, 0.03)
    assert _rel_g(src.gradient(p), _fd_gradient(src.field, p, 3.0e-8)) < FD_TOL


@pytest.mark.parametrize("name", ["cuboid", "cylinder", "loop", "solenoid", "dipole", "square"])
def test_gradient_symmetric_and_traceless_outside_sources(name):
    """Check curl B = 0 (symmetric G) and div B = 0 (traceless G) away from currents and surfaces."""
    rng = np.random.default_rng(42)
    if name == "square":  # a closed chain of wires conserves current, an open segment does not
        c = [np.array(v) for v in ([0, 0, 0], [0.02, 0, 0], [0.02, 0.03, 0.005], [0, 0.03, 0.005])]
        src = Superposition([Wire(c[i], c[(i + 1) % 4], 2.0) for i in range(4)])
        size = 0.03
    else:
        src = _all_sources()[name]
        size = 0.03
    p = _points_away_from_singular_sets(src, rng, 300, size)
    g = src.gradient(p)
    scale = np.linalg.norm(g, axis=(1, 2))
    asym = np.linalg.norm(g - np.transpose(g, (0, 2, 1)), axis=(1, 2)) / scale
    trace = np.abs(np.trace(g, axis1=1, axis2=2)) / scale
    assert asym.max() < SYM_TOL
    assert trace.max() < SYM_TOL


def test_superposition_is_linear():
    """Check that a superposition's B and G are the sums of its sources' (and scale with current)."""
    rng = np.random.default_rng(42)
    srcs = list(_all_sources().values()) + [UniformField([1e-3, -2e-3, 5e-4])]
    p = _random_points(rng, 200, 0.03)
    b, g = Superposition(srcs).field_and_gradient(p)
    b_sum = sum(s.field(p) for s in srcs)
    g_sum = sum(s.gradient(p) for s in srcs)
    np.testing.assert_allclose(b, b_sum, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(g, g_sum, rtol=1e-12, atol=1e-12)
    loop2 = CurrentLoop(CENTER, AX, 0.01, -7.5)
    np.testing.assert_allclose(loop2.field(p), -2.5 * _all_sources()["loop"].field(p), rtol=1e-12)


def test_solenoid_far_field_is_dipole():
    """Check the far field of a solenoid against a dipole of moment N I pi R^2."""
    rng = np.random.default_rng(42)
    r, length, turns, cur = 0.01, 0.03, 150, 1.7
    sol = Solenoid(CENTER, AX, r, length, turns, cur)
    dip = Dipole(CENTER, turns * cur * np.pi * r * r * AX)
    d = rng.normal(size=(100, 3))
    dist = 300.0 * length
    p = CENTER + dist * d / np.linalg.norm(d, axis=1, keepdims=True)
    # next multipole (octupole) is ~ (size / dist)^2 ~ 1e-5 relative; rounding is ~1e-16 (r/size)^3 ~ 3e-9
    assert _rel(sol.field(p), dip.field(p)) < 3.0e-5


def test_solenoid_matches_on_axis_closed_form():
    """Match B_z = mu0 n I / 2 (cos t1 - cos t2) on the solenoid axis, inside and outside."""
    r, length, turns, cur = 0.01, 0.05, 200, 0.8
    sol = Solenoid(CENTER, AX, r, length, turns, cur)
    z = np.linspace(-0.1, 0.1, 41)
    b_ref = 0.5 * MU_0 * turns / length * cur * (
        (z + length / 2) / np.hypot(z + length / 2, r) - (z - length / 2) / np.hypot(z - length / 2, r)
    )
    b = sol.field(CENTER + z[:, None] * AX)
    np.testing.assert_allclose(b, b_ref[:, None] * AX[None, :], rtol=1e-12, atol=1e-15)


def test_solenoid_matches_stack_of_loops():
    """Match a stack of loops, converging as 1/turns^2 away from the windings."""
    rng = np.random.default_rng(42)
    r, length, cur = 0.01, 0.04, 1.0
    d = rng.normal(size=(200, 3))
    p = CENTER + 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True)  # on a sphere well outside
    p = np.vstack([p, CENTER + rng.uniform(-0.3, 0.3, (50, 1)) * length * AX])  # and on the inner axis
    errs = []
    for turns in (20, 40):
        sol = Solenoid(CENTER, AX, r, length, turns, cur)
        zs = (np.arange(turns) + 0.5) / turns * length - length / 2
        stack = Superposition([CurrentLoop(CENTER + z * AX, AX, r, cur) for z in zs])
        errs.append(_rel(stack.field(p), sol.field(p)))
    # midpoint rule: error ~ (L/turns)^2 f'' / 24; halving the spacing quarters it
    assert errs[1] < 2e-3
    assert 3.0 < errs[0] / errs[1] < 5.0


def test_long_wire_limit():
    """Match mu0 I / (2 pi r) next to the middle of a long straight wire, circling right-handed."""
    cur, length, dist = 2.5, 100.0, 0.001
    w = Wire([0.0, 0.0, -length / 2], [0.0, 0.0, length / 2], cur)
    phi = np.linspace(0.0, 2 * np.pi, 13)
    p = dist * np.stack([np.cos(phi), np.sin(phi), 0 * phi], axis=1)
    ref = MU_0 * cur / (2 * np.pi * dist) * np.stack([-np.sin(phi), np.cos(phi), 0 * phi], axis=1)
    # finite length correction: 1 - cos(theta) ~ 2 (dist / length)^2 = 2e-10
    np.testing.assert_allclose(w.field(p), ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_loop_on_axis_closed_form():
    """Match B = mu0 I R^2 / (2 (R^2 + z^2)^1.5) along +normal on the loop axis."""
    r, cur = 0.02, 3.0
    loop = CurrentLoop(CENTER, AX, r, cur)
    z = np.linspace(-0.2, 0.2, 21)
    ref = MU_0 * cur * r * r / (2 * (r * r + z * z) ** 1.5)
    np.testing.assert_allclose(loop.field(CENTER + z[:, None] * AX), ref[:, None] * AX, rtol=1e-13)


def _device_cases():
    srcs = _all_sources()
    srcs["uniform"] = UniformField([1e-3, -2e-3, 5e-4])
    return srcs


def _float32_resolvable(src, p, size):
    """Points where moving by ~5 float32 ulps of the coordinates changes B and G by < 1e-5.

    Closer to a surface, edge or wire than that, the rounding of the position itself (not the
    formulas) sets the float32 error, and on the other side of a surface B jumps.
    """
    b, g = src.field_and_gradient(p)
    gs = np.maximum(np.linalg.norm(g, axis=(1, 2)), np.linalg.norm(b, axis=1) / size)
    h = 3.0e-7 * np.maximum(np.abs(p).max(axis=1), size)
    keep = np.linalg.norm(b, axis=1) > 0.0
    for j in range(3):
        for sgn in (-1.0, 1.0):
            d = np.zeros_like(p)
            d[:, j] = sgn * h
            b2, g2 = src.field_and_gradient(p + d)
            keep &= np.linalg.norm(b2 - b, axis=1) < 1e-5 * np.linalg.norm(b, axis=1)
            keep &= np.linalg.norm(g2 - g, axis=(1, 2)) < 1e-5 * gs
    return keep


@pytest.mark.parametrize("name", ["cuboid", "cylinder", "loop", "solenoid", "wire", "dipole", "uniform", "sphere"])
def test_device_matches_float64_reference(device, name):
    """Match the float64 host B and G with the float32 device superposition, near and far."""
    rng = np.random.default_rng(42)
    src = _device_cases()[name]
    size = 0.03
    d = rng.normal(size=(300, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dist = size * np.exp(rng.uniform(np.log(0.2), np.log(20.0), (300, 1)))  # 0.2 to 20 sizes
    near = _near_singular_points().get(name, np.zeros((0, 3)))
    p = np.vstack([CENTER + d * dist, near])
    b_ref, g_ref = src.field_and_gradient(p)
    b, g = Superposition([src]).to_device(device).evaluate(p)
    if name == "uniform":
        np.testing.assert_allclose(b, b_ref, rtol=DEVICE_TOL)
        assert np.all(g == 0.0)
        return
    ok = _float32_resolvable(src, p, size)
    assert ok[:300].mean() > 0.9  # the random points are nearly all resolvable
    assert _rel(b[ok], b_ref[ok]) < DEVICE_TOL
    g_scale = np.maximum(np.linalg.norm(g_ref, axis=(1, 2)), np.linalg.norm(b_ref, axis=1) / size)
    assert np.max(np.linalg.norm(g - g_ref, axis=(1, 2))[ok] / g_scale[ok]) < DEVICE_TOL


def test_device_superposition_and_empty(device):
    """Sum all source kinds on the device, and return exact zeros for an empty superposition."""
    rng = np.random.default_rng(42)
    srcs = list(_device_cases().values())
    p = _random_points(rng, 200, 0.03)
    b_ref, g_ref = Superposition(srcs).field_and_gradient(p)
    b, g = Superposition(srcs).to_device(device).evaluate(p)
    scale_b = np.linalg.norm(b_ref, axis=1).max()
    # sum of float32 terms: error relative to the largest term, not to a possibly cancelling sum
    assert np.max(np.linalg.norm(b - b_ref, axis=1)) < DEVICE_TOL * scale_b * len(srcs)
    b0, g0 = Superposition([]).to_device(device).evaluate(p)
    assert np.all(b0 == 0.0) and np.all(g0 == 0.0)


def test_field_kernel_specialised_to_the_scene_kinds(device):
    """The field kernel of a superposition holds its own source kinds only: it agrees with the
    kernel of every kind, and a kernel built without a kind gives that kind no field."""
    import warp as wp

    from warpmag.kernels.fields import ALL_KINDS, KIND_CUBOID, KIND_WIRE, eval_field_points, field_points_kernel

    rng = np.random.default_rng(7)
    cases = _device_cases()
    p = _random_points(rng, 200, 0.03)
    pts = wp.array(p.astype(np.float32), dtype=wp.vec3, device=device)

    def run(kernel, dev):
        b = wp.zeros(len(p), dtype=wp.vec3, device=device)
        g = wp.zeros(len(p), dtype=wp.mat33, device=device)
        wp.launch(kernel, dim=len(p), inputs=[dev.source_kind, dev.source_data, dev.source_count, pts], outputs=[b, g], device=device)
        return b.numpy(), g.numpy()

    mix = Superposition([cases["cuboid"], cases["wire"]]).to_device(device)
    assert mix.kernel is field_points_kernel((KIND_WIRE, KIND_CUBOID))
    assert field_points_kernel(ALL_KINDS) is eval_field_points
    b_s, g_s = run(mix.kernel, mix)
    b_a, g_a = run(eval_field_points, mix)
    # the same float32 formulas: equal to rounding (the compiler may contract differently)
    np.testing.assert_allclose(b_s, b_a, rtol=1e-6, atol=1e-6 * np.abs(b_a).max())
    np.testing.assert_allclose(g_s, g_a, rtol=1e-6, atol=1e-6 * np.abs(g_a).max())
    assert np.abs(b_a).max() > 0
    b_w, g_w = run(field_points_kernel((KIND_WIRE,)), Superposition([cases["cuboid"]]).to_device(device))
    assert np.all(b_w == 0.0) and np.all(g_w == 0.0)


def test_source_from_config_builds_each_kind():
    """Build every kind from a dict and reject unknown or missing keys."""
    rng = np.random.default_rng(42)
    p = _random_points(rng, 20, 0.03)
    cases = {
        "cuboid": (CuboidMagnet, {"center": [0, 0, 0], "dimensions": [0.01, 0.02, 0.03], "polarization": [0, 0, 1.0]}),
        "cylinder": (CylinderMagnet, {"center": [0, 0, 0], "axis": [0, 0, 1], "diameter": 0.01, "height": 0.02, "polarization": 1.2}),
        "loop": (CurrentLoop, {"center": [0, 0, 0], "normal": [0, 1, 0], "radius": 0.01, "current": 2.0}),
        "solenoid": (Solenoid, {"center": [0, 0, 0], "axis": [1, 0, 0], "radius": 0.01, "length": 0.05, "turns": 100, "current": 1.0}),
        "wire": (Wire, {"start": [0, 0, -1], "end": [0, 0, 1], "current": 5.0}),
        "dipole": (Dipole, {"center": [0, 0, 0.1], "moment": [0, 0, 1.0]}),
        "uniform": (UniformField, {"B": [0, 0, 0.01]}),
        "sphere": (MagnetizedSphere, {"center": [0, 0, -0.01], "diameter": 0.01, "polarization": [0, 0, 1.2]}),
    }  # fmt: skip
    for kind, (cls, params) in cases.items():
        src = source_from_config(kind, params)
        assert isinstance(src, cls)
        np.testing.assert_array_equal(src.field(p), cls(**params).field(p))
    with pytest.raises(ValueError):
        source_from_config("loop", {"center": [0, 0, 0], "normal": [0, 0, 1], "radius": 0.01})
    with pytest.raises(ValueError):
        source_from_config("wire", {"start": [0, 0, 0], "end": [0, 0, 1], "current": 1.0, "diameter": 0.1})
    with pytest.raises(ValueError):
        source_from_config("toroid", {})


SPHERE_SCENE = """
[plate]
size = [0.02, 0.02]

[particles]
count = 40
shapes = [{ a = 0.4e-3, b = 0.1e-3, c = 0.1e-3 }]

[output]
frames = 1

[[sources]]
type = "sphere"
center = [0.0, 0.0, -0.006]
diameter = 0.008
polarization = [0.0, 0.0, 1.2]
"""


def test_sphere_scene_validates_runs_renders_and_exports(tmp_path):
    """A scene with a magnetised sphere: validated (and its bad keys reported), the filings are
    magnetised by its field, its trajectory renders with the sphere drawn and exports to USD."""
    from pxr import Usd, UsdGeom

    from warpmag import Simulation
    from warpmag.drawing import read_h5md_scene
    from warpmag.io import export
    from warpmag.render import scene_primitives, splat
    from warpmag.render.frames import render_trajectory_frame
    from warpmag.scene import SceneError, parse_scene

    scene = parse_scene(SPHERE_SCENE)
    (src,) = scene.field.sources()
    assert isinstance(src, MagnetizedSphere) and src.radius == 0.004
    for bad, key in (("diameter = 0.008", "diameter = -0.008"), ("diameter = 0.008", "diameter = 0.008\nradius = 0.004")):
        with pytest.raises(SceneError, match=r"sources\[0\]\.(diameter|radius)"):
            parse_scene(SPHERE_SCENE.replace(bad, key))
    sim = Simulation(scene, device="cpu", seed=0)
    sim.run(steps=3, progress=False, out_dir=tmp_path, frames=1)
    pos, mom = sim.snapshot().positions.astype(np.float64), sim.snapshot().moments.astype(np.float64)
    b = src.field(pos)
    # soft iron in the sphere's field: every moment leans along the local field
    cos = np.sum(mom * b, axis=1) / (np.linalg.norm(mom, axis=1) * np.linalg.norm(b, axis=1))
    assert np.all(cos > 0.0)
    traj = tmp_path / "trajectory.h5"
    rscene = read_h5md_scene(traj)
    prims = scene_primitives(rscene)
    k = prims["kind"].index(splat.PRIM_SPHERE)
    assert prims["size"][k][0] == pytest.approx(0.004) and prims["pole"][k] == (0.0, 0.0, 1.0)
    img = render_trajectory_frame(traj, -1, "oblique", 64, None, "alignment", 1, False, "cpu")
    assert img.shape == (48, 64, 3) and img.std() > 0
    stage = Usd.Stage.Open(str(export(traj, tmp_path / "t.usda")))
    body = stage.GetPrimAtPath("/World/Sources/sphere_0/Body")
    assert body.IsA(UsdGeom.Sphere) and UsdGeom.Sphere(body).GetRadiusAttr().Get() == pytest.approx(0.004)
    assert stage.GetPrimAtPath("/World/Sources/sphere_0/NorthArrow").IsValid()
