"""Magnetics stage: mutual induction, pair forces, needle oscillation, gradients, balance, energy."""

import numpy as np
import pytest
import warp as wp

import warpmag
from warpmag.fields import Dipole, Wire, quat_to_matrix
from warpmag.particles import demag_factors, saturated_direction
from warpmag.scene import parse_scene

MU0 = 4.0e-7 * np.pi  # [T m/A]
K = 1.0e-7  # mu0 / (4 pi) [T m/A]
MS = 1.7e6  # [A/m]
CHI = 1000.0

# float32 pair maths and moments (eps32 = 1.2e-7, a few roundings per term, a few sweeps)
FLOAT32_RTOL = 2.0e-5
# float32 device field sources (docs/design/magnetics.md: DEVICE_TOL 6e-5) and a float32 moment
SOURCE_RTOL = 1.0e-4
# Period tolerance: amplitude 0.05 rad lengthens the period by ~theta0^2/16 = 1.6e-4; the
# splitting integrator's phase error is (w dt)^2 / 24 = 4e-5 at 200 steps a period; the
# zero-crossing interpolation error is of the same order. 1e-3 covers these with a 2x margin.
PERIOD_RTOL = 1.0e-3
# Energy of the close saturated pair at dt = 5e-7 s: the first-order (symplectic Euler) error
# was measured at 1.5 % of the peak kinetic energy (and scales with dt). With the pre-fix
# softened gradient the pair gained ~4x the peak kinetic energy. 5 % separates the two.
PAIR_ENERGY_RTOL = 0.05

# two close saturated iron needles from scenes/bar_magnet.toml (0.3 mm apart, long axes ~50 deg
# from the line of centres), where the pre-fix stage created energy and spun them up
PAIR_POS = [[-0.013186338357627392, 0.009750953875482082, 0.00030874466756358743], [-0.013129755854606628, 0.010027618147432804, 0.00040486513171344995]]
PAIR_QUAT = [[0.1504569947719574, -0.14408214390277863, -0.42279163002967834, -0.8819581866264343], [0.3216615617275238, -0.8122826814651489, -0.4485424757003784, 0.18852154910564423]]
PAIR_AXES = [[0.0005654923794484513, 7.74764513190741e-05, 6.021689688373976e-05], [0.0005568114763636984, 8.508342753593818e-05, 6.500052071399314e-05]]

SCENE = """
[simulation]
dt = {dt}
[plate]
size = [0.05, 0.05]
[particles]
count = 0
magnetization = "{model}"
saturation_magnetization = {ms}
susceptibility = {chi}
[[particles.shapes]]
a = 0.5e-3
b = 0.1e-3
c = 0.1e-3
[physics]
gravity = false
plate = false
drag = false
contacts = false
magnetism = {magnetism}
[magnetics]
dipole = {dipole}
close_range = "point"  # these tests check the point-dipole model against its closed forms
sweeps = {sweeps}
relaxation = {relaxation}
softening = {softening}
far_field = "{far_field}"
cell_size = {cell_size}
{sources}
"""


def _uniform(b):
    return f'[[sources]]\ntype = "uniform"\nB = [{float(b[0])!r}, {float(b[1])!r}, {float(b[2])!r}]\n'


def _scene(sources, dt=1e-6, model="soft", sweeps=2, relaxation=1.0, softening=True, dipole=True, magnetism=True, far_field="none", cell_size=0.02):
    text = SCENE.format(
        dt=dt,
        model=model,
        ms=MS,
        chi=CHI,
        sweeps=sweeps,
        relaxation=relaxation,
        softening=str(softening).lower(),
        dipole=str(dipole).lower(),
        magnetism=str(magnetism).lower(),
        far_field=far_field,
        cell_size=cell_size,
        sources=sources,
    )
    return parse_scene(text, path="<test>")


def _sim(scene, pos, quat, axes, device):
    return warpmag.Simulation.from_arrays(scene, np.asarray(pos, float), np.asarray(quat, float), np.asarray(axes, float), device=device)


def _stage(sim):
    return next(s for s in sim.solver.stages if s.name == "magnetics")


def _eval_stage(sim, moments=None):
    """One stage evaluation from the given start moments; returns (m, f, tau) in float64."""
    st = sim.wp_state
    n = sim.particle_count
    st.particle_moment.assign(np.zeros((n, 3), np.float32) if moments is None else np.asarray(moments, np.float32))
    st.particle_f.zero_()
    st.particle_tau.zero_()
    _stage(sim).eval(sim.model, st)
    return (a.numpy().astype(np.float64) for a in (st.particle_moment, st.particle_f, st.particle_tau))


# -------------------------------------------------------------------------- float64 references


def _tensor(r):
    """Dipole coupling T [T m/(A m^2)]: B = T m for a dipole at offset r."""
    d = np.linalg.norm(r)
    n = r / d
    return K / d**3 * (3.0 * np.outer(n, n) - np.eye(3))


def _dip_field(m, r):
    return _tensor(r) @ m


def _linear_system(pos, quat, axes, b_ext):
    """(A, c) of the soft model below saturation, m = A m + c (3N), m_i = V C_i (B_ext + sum_j T_ij m_j)/mu0."""
    n = len(pos)
    a = np.zeros((3 * n, 3 * n))
    c = np.zeros(3 * n)
    for i in range(n):
        rot = quat_to_matrix(quat[i])
        vol = 4.0 / 3.0 * np.pi * np.prod(axes[i])
        ci = vol / MU0 * rot @ np.diag(1.0 / (demag_factors(axes[i]) + 1.0 / CHI)) @ rot.T
        c[3 * i : 3 * i + 3] = ci @ b_ext
        for j in range(n):
            if j != i:
                a[3 * i : 3 * i + 3, 3 * j : 3 * j + 3] = ci @ _tensor(pos[i] - pos[j])
    return a, c


def _soften(r, r_min):
    d = np.linalg.norm(r)
    return r * (r_min / d) if d < r_min else r


def _moment_ref(b, quat, axes, model):
    """Float64 moment [A m^2] in flux density b [T]: saturated model, or soft = minimiser over |M| <= Ms."""
    rot = quat_to_matrix(quat)
    hb = rot.T @ b / MU0
    nd = demag_factors(axes)
    vol = 4.0 / 3.0 * np.pi * np.prod(axes)
    mb = hb / (nd + 1.0 / CHI)
    if model == "saturated" or np.linalg.norm(mb) > MS:
        mb = MS * saturated_direction(hb / MS, nd)
    return vol * rot @ mb


def _converged_moments(pos, quat, axes, b_ext, model, m0=None, iters=150):
    """Coupled moments with softened pair fields by damped Jacobi (float64)."""
    n = len(pos)
    r_eq = np.cbrt(np.prod(axes, axis=1))
    m = np.zeros((n, 3)) if m0 is None else m0.copy()
    for _ in range(iters):
        b = np.tile(np.asarray(b_ext, float), (n, 1))
        for i in range(n):
            for j in range(n):
                if j != i:
                    b[i] += _dip_field(m[j], _soften(pos[i] - pos[j], r_eq[i] + r_eq[j]))
        m = 0.5 * m + 0.5 * np.array([_moment_ref(b[i], quat[i], axes[i], model) for i in range(n)])
    return m


def _magnetic_energy(pos, quat, axes, m, b_ext, model):
    """Total magnetic energy [J]: self (demag [+ 1/chi]) + Zeeman + softened pair energies (pairs once)."""
    n = len(pos)
    r_eq = np.cbrt(np.prod(axes, axis=1))
    e = 0.0
    for i in range(n):
        rot = quat_to_matrix(quat[i])
        vol = 4.0 / 3.0 * np.pi * np.prod(axes[i])
        mb = rot.T @ m[i] / vol
        shift = 1.0 / CHI if model == "soft" else 0.0
        e += 0.5 * MU0 * vol * np.sum((demag_factors(axes[i]) + shift) * mb**2) - m[i] @ b_ext
        for j in range(i + 1, n):
            e -= m[i] @ _dip_field(m[j], _soften(pos[i] - pos[j], r_eq[i] + r_eq[j]))
    return e


def _rot_z(theta):
    return np.array([0.0, 0.0, np.sin(theta / 2), np.cos(theta / 2)])


# -------------------------------------------------------------------------- mutual induction


@pytest.mark.parametrize("shape", ["sphere", "needle"])
def test_jacobi_sweeps_converge_to_dense_coupled_solution(device, shape):
    """Match the stage's k-sweep moments to the float64 Jacobi iterates and the dense 3N solve."""
    rng = np.random.default_rng(42)
    n = 5
    if shape == "sphere":
        axes = np.full((n, 3), 0.2e-3)
        pitch = 0.5e-3  # 2.5 radii: softening (2 radii) inactive
    else:
        axes = np.tile([0.5e-3, 0.1e-3, 0.1e-3], (n, 1))
        pitch = 1.3e-3  # end to end, 0.3 mm gaps
    pos = np.zeros((n, 3))
    pos[:, 0] = pitch * np.arange(n)
    pos[:, 1:] = rng.uniform(-0.02, 0.02, (n, 2)) * pitch
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    b_ext = np.array([2.0e-4, 0.3e-4, 0.0])  # weak: far below saturation
    pos32 = pos.astype(np.float32).astype(np.float64)
    a, c = _linear_system(pos32, quat, axes, b_ext)
    exact = np.linalg.solve(np.eye(3 * n) - a, c)
    rho = np.max(np.abs(np.linalg.eigvals(a)))
    assert rho < 1.0
    assert np.linalg.norm(exact.reshape(n, 3), axis=1).max() < 0.1 * MS * 4.0 / 3.0 * np.pi * np.prod(axes[0])
    errors = []
    for k in (1, 2, 4, 8):
        sim = _sim(_scene(_uniform(b_ext), sweeps=k), pos, quat, axes, device)
        m, _, _ = _eval_stage(sim)
        it = np.zeros(3 * n)
        for _ in range(k):
            it = a @ it + c
        np.testing.assert_allclose(m.ravel(), it, rtol=0, atol=FLOAT32_RTOL * np.abs(it).max())
        errors.append(np.linalg.norm(m.ravel() - exact) / np.linalg.norm(exact))
    # geometric convergence at the Jacobi matrix's spectral radius: e_k <~ rho^k
    for k, e in zip((1, 2, 4, 8), errors):
        assert e <= 1.5 * rho**k + 1e-5
    assert errors[-1] < errors[0]


def test_under_relaxation_converges_where_jacobi_diverges(device):
    """Show a triangle of side-by-side needles where w = 1 diverges and w = 0.5 converges."""
    axes = np.tile([0.5e-3, 0.1e-3, 0.1e-3], (3, 1))
    vol = 4.0 / 3.0 * np.pi * np.prod(axes[0])
    cx = 1.0 / (demag_factors(axes[0])[0] + 1.0 / CHI)
    g = 0.75  # |x-x coupling| of one pair: vol cx / (4 pi d^3)
    d = np.cbrt(vol * cx / (4.0 * np.pi * g))
    ang = np.array([0.0, 2.0, 4.0]) * np.pi / 3.0
    pos = np.column_stack([np.zeros(3), d / np.sqrt(3) * np.cos(ang), d / np.sqrt(3) * np.sin(ang)])
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    b_ext = np.array([1.0e-5, 0.0, 0.0])
    a, c = _linear_system(pos.astype(np.float32).astype(np.float64), quat, axes, b_ext)
    lam = np.linalg.eigvals(a).real
    assert lam.min() < -1.0 and lam.max() < 1.0  # plain Jacobi diverges, the system itself is fine
    exact = np.linalg.solve(np.eye(9) - a, c)
    err = {}
    for w in (1.0, 0.5):
        sim = _sim(_scene(_uniform(b_ext), sweeps=12, relaxation=w, softening=False), pos, quat, axes, device)
        m, _, _ = _eval_stage(sim)
        err[w] = np.linalg.norm(m.ravel() - exact) / np.linalg.norm(exact)
    # spectral radius of (1-w) I + w A: w=1 -> |lam_min| = 1.5, w=0.5 -> 0.875 (12 sweeps: 0.2)
    assert err[1.0] > 1.0
    assert err[0.5] < 0.3


def test_sphere_pair_attracts_along_field_and_repels_side_by_side(device):
    """Compare pair forces with the two-dipole formulas at the converged moments."""
    r_s = 0.2e-3
    axes = np.full((2, 3), r_s)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
    b = 1.0e-3
    dist = 0.6e-3
    for offset, sign, coef in (([dist, 0, 0], -1.0, 6.0), ([0, dist, 0], 1.0, 3.0)):
        pos = np.array([[0.0, 0.0, 0.0], offset])
        sim = _sim(_scene(_uniform([b, 0.0, 0.0]), sweeps=30), pos, quat, axes, device)
        m, f, tau = _eval_stage(sim)
        a, c = _linear_system(pos, quat, axes, np.array([b, 0.0, 0.0]))
        exact = np.linalg.solve(np.eye(6) - a, c).reshape(2, 3)
        np.testing.assert_allclose(m, exact, rtol=FLOAT32_RTOL, atol=FLOAT32_RTOL * np.abs(exact).max())
        mm = exact[0, 0]
        n = (pos[1] - pos[0]) / dist  # force on particle 1 along n: F = sign * coef k m^2 / r^4
        expected = sign * coef * K * mm * mm / dist**4
        np.testing.assert_allclose(f[1] @ n, expected, rtol=FLOAT32_RTOL * 10)
        np.testing.assert_allclose(f[0], -f[1], rtol=0, atol=FLOAT32_RTOL * abs(expected))
        # moments along the (uniform) total field: no torque on spheres
        assert np.abs(tau).max() <= FLOAT32_RTOL * mm * b


# -------------------------------------------------------------------------- single needle


def _needle_period(axes, b, model, density=7870.0):
    """Small-angle period [s] of an iron needle (semi-axes ``axes``, spinning about body z) in a
    uniform field b [T] along its long axis, from the torque stiffness kappa of its model."""
    h = b / MU0
    vol = 4.0 / 3.0 * np.pi * np.prod(axes)
    nd = demag_factors(axes)
    if model == "soft":
        # E(theta) = -(mu0 V/2) sum_k C_k H_k^2, H_body = H (cos, -sin, 0): kappa = mu0 V H^2 (C_x - C_y)
        cx, cy = 1.0 / (nd[0] + 1.0 / CHI), 1.0 / (nd[1] + 1.0 / CHI)
        kappa = MU0 * vol * h * h * (cx - cy)
        assert cx * h < MS  # linear regime, cap inactive
    else:
        # E(theta) = min_phi mu0 V Ms^2 [-hr cos(phi + theta) + (N_x cos^2 + N_y sin^2)/2], hr = H/Ms:
        # phi = -hr theta/(hr + dN), E = E0 + theta^2/2 mu0 V Ms^2 hr dN/(hr + dN)
        hr, dn = h / MS, nd[1] - nd[0]
        kappa = MU0 * vol * MS**2 * hr * dn / (hr + dn)
    inertia_z = density * vol * (axes[0] ** 2 + axes[1] ** 2) / 5.0
    return 2.0 * np.pi * np.sqrt(inertia_z / kappa)


@pytest.mark.parametrize("model", ["soft", "saturated"])
def test_needle_oscillates_about_field_with_analytic_period(device, model):
    """Measure the small-angle period of a needle in a uniform field against 2 pi sqrt(I/kappa)."""
    axes = np.array([[0.5e-3, 0.1e-3, 0.1e-3]])
    b = 5.0e-3  # H = 4 kA/m: the soft needle's M ~ 1.4e5 A/m < Ms (linear regime, cap inactive)
    period = _needle_period(axes[0], b, model)
    dt = period / 200.0
    theta0 = 0.05
    sim = _sim(_scene(_uniform([b, 0.0, 0.0]), dt=dt, model=model, sweeps=1), [[0.0, 0.0, 0.0]], [_rot_z(theta0)], axes, device)
    assert sim.solver.stages[0].dipoles is None  # one particle: no dipole interactions
    angles = []
    for _ in range(500):
        sim.step(1)
        q = sim.wp_state.particle_quat.numpy()[0].astype(np.float64)
        angles.append(2.0 * np.arctan2(q[2], q[3]))
    ang = np.array(angles)
    t = dt * np.arange(1, len(ang) + 1)
    down = np.nonzero((ang[:-1] > 0) & (ang[1:] <= 0))[0]
    cross = t[down] + dt * ang[down] / (ang[down] - ang[down + 1])
    assert len(cross) >= 2
    measured = np.diff(cross).mean()
    np.testing.assert_allclose(measured, period, rtol=PERIOD_RTOL)
    assert np.abs(ang).max() <= theta0 * 1.001  # no energy gain: amplitude does not grow


@pytest.mark.parametrize("model", ["soft", "saturated"])
def test_under_relaxed_moment_follows_the_needle_without_pumping_energy(device, model):
    """An under-relaxed moment (w = 0.3, one sweep) must not turn the needle's oscillation into a
    growing one: the stored moment rotates with the needle, so only the field's change in the
    needle's frame lags. (Relaxing the world-frame moment, as before, lags the restoring torque by
    tau = dt (1 - w) / w; at 40 steps a period its amplitude grew ~3x a period.)"""
    axes = np.array([[0.5e-3, 0.1e-3, 0.1e-3]])
    b = 5.0e-3
    dt = _needle_period(axes[0], b, model) / 40.0
    theta0 = 0.05
    sim = _sim(_scene(_uniform([b, 0.0, 0.0]), dt=dt, model=model, sweeps=1, relaxation=0.3), [[0.0, 0.0, 0.0]], [_rot_z(theta0)], axes, device)
    m0 = np.zeros((1, 3), np.float32)
    m0[0] = _moment_ref(np.array([b, 0.0, 0.0]), np.array(_rot_z(theta0)), axes[0], model)
    sim.wp_state.particle_moment.assign(m0)  # start from the moment at rest (a fresh state: no carry)
    angles = []
    for _ in range(400):  # ten periods
        sim.step(1)
        q = sim.wp_state.particle_quat.numpy()[0].astype(np.float64)
        angles.append(2.0 * np.arctan2(q[2], q[3]))
    ang = np.array(angles)
    assert np.abs(ang).max() <= theta0 * 1.001  # no energy gain
    # it still swings through the field direction twice a period (the lag of the transverse
    # moment damps it: the soft needle keeps a quarter of its amplitude after ten periods)
    assert np.count_nonzero(np.sign(ang[:-1]) != np.sign(ang[1:])) >= 19


def test_saturated_soft_needle_torque_is_minus_energy_derivative(device):
    """Check tau_z = -dE/dtheta for a soft needle driven past Ms (the consistent cap)."""
    axes = np.array([[0.5e-3, 0.12e-3, 0.08e-3]])
    b = np.array([0.3, 0.2, 0.1])  # saturates the needle
    theta = 0.7
    q = _rot_z(theta)
    sim = _sim(_scene(_uniform(b), model="soft", sweeps=1), [[0.0, 0.0, 0.0]], [q], axes, device)
    m, _, tau = _eval_stage(sim)
    m_ref = _moment_ref(b, q, axes[0], "soft")
    vol = 4.0 / 3.0 * np.pi * np.prod(axes[0])
    assert np.linalg.norm(m_ref) == pytest.approx(MS * vol)

    def energy(th):
        qq = _rot_z(th)
        return _magnetic_energy(np.zeros((1, 3)), [qq], axes, _moment_ref(b, qq, axes[0], "soft")[None], b, "soft")

    step = 1e-5
    de = (energy(theta + step) - energy(theta - step)) / (2 * step)
    np.testing.assert_allclose(m[0], m_ref, rtol=0, atol=1e-5 * np.linalg.norm(m_ref))
    np.testing.assert_allclose(tau[0, 2], -de, rtol=1e-4)
    # the radial cap (linear moment scaled onto |M| = Ms) would give a different torque here
    rot = quat_to_matrix(q)
    mb = (rot.T @ b / MU0) / (demag_factors(axes[0]) + 1.0 / CHI)
    m_cap = vol * MS * rot @ (mb / np.linalg.norm(mb))
    assert abs(np.cross(m_cap, b)[2] + de) > 1e-2 * abs(de)


# -------------------------------------------------------------------------- gradients, balance


@pytest.mark.parametrize("kind", ["dipole", "wire"])
def test_sphere_force_is_gradient_of_m_dot_b(device, kind):
    """Compare F = G^T m on a soft sphere with finite differences of m . B of the analytic source."""
    r_s = 0.3e-3
    x0 = np.array([1.0e-3, 2.0e-3, 4.0e-3])
    if kind == "dipole":
        src, text = Dipole([0, 0, 0], [0, 0, 2e-3]), '[[sources]]\ntype = "dipole"\ncenter = [0.0, 0.0, 0.0]\nmoment = [0.0, 0.0, 2e-3]\n'
    else:
        src, text = Wire([0, -0.02, 0], [0, 0.02, 0], 5.0), '[[sources]]\ntype = "wire"\nstart = [0.0, -0.02, 0.0]\nend = [0.0, 0.02, 0.0]\ncurrent = 5.0\n'
    sim = _sim(_scene(text, sweeps=1), [x0], [[0, 0, 0, 1.0]], [[r_s] * 3], device)
    m, f, tau = _eval_stage(sim)
    b0 = src.field(x0[None])[0]
    chi_eff = 1.0 / (1.0 / 3.0 + 1.0 / CHI)
    vol = 4.0 / 3.0 * np.pi * r_s**3
    np.testing.assert_allclose(m[0], vol * chi_eff * b0 / MU0, rtol=SOURCE_RTOL)
    step = 1e-6
    fd = np.array([(src.field((x0 + e)[None])[0] - src.field((x0 - e)[None])[0]) @ m[0] / (2 * step) for e in np.eye(3) * step])
    np.testing.assert_allclose(f[0], fd, rtol=0, atol=SOURCE_RTOL * np.linalg.norm(fd))
    assert np.linalg.norm(tau[0]) <= SOURCE_RTOL * np.linalg.norm(m[0]) * np.linalg.norm(b0)


@pytest.mark.parametrize("scale", [3.0, 0.8])
def test_isolated_pair_balances_torque_and_force(device, scale):
    """Check F_1 = -F_2 and tau_1 + tau_2 + r_1 x F_1 + r_2 x F_2 = 0 (far, and inside the softened core)."""
    pos = np.array(PAIR_POS)
    c = pos.mean(0)
    pos = c + (pos - c) * scale  # scale 0.8: closer than R_1 + R_2 (softened)
    axes = np.array(PAIR_AXES)
    r_eq = np.cbrt(np.prod(axes, axis=1))
    assert (np.linalg.norm(pos[1] - pos[0]) < r_eq.sum()) == (scale < 1.0)
    sim = _sim(_scene(_uniform([0.0, 0.0, 0.0]), model="saturated", sweeps=3), pos, PAIR_QUAT, axes, device)
    m, f, tau = _eval_stage(sim)
    p32 = sim.wp_state.particle_pos.numpy().astype(np.float64)
    r = p32 - p32.mean(0)
    lever = np.linalg.norm(r[0]) * np.linalg.norm(f[0])
    np.testing.assert_allclose(f[0], -f[1], rtol=0, atol=FLOAT32_RTOL * np.linalg.norm(f[0]))
    total = tau.sum(0) + np.cross(r, f).sum(0)
    assert np.linalg.norm(total) <= FLOAT32_RTOL * max(lever, np.abs(tau).max())
    # and F is minus the gradient of the softened pair energy at the stage's moments
    step = 1e-9

    def u(x0):
        pp = p32.copy()
        pp[0] = x0
        return -m[0] @ _dip_field(m[1], _soften(pp[0] - pp[1], r_eq.sum()))

    fd = -np.array([(u(p32[0] + e) - u(p32[0] - e)) / (2 * step) for e in np.eye(3) * step])
    np.testing.assert_allclose(f[0], fd, rtol=0, atol=1e-4 * np.linalg.norm(fd))


def test_close_saturated_pair_energy_does_not_grow(device):
    """Run the close needle pair through its softened core and bound the total energy error."""
    pos = np.array(PAIR_POS)
    axes = np.array(PAIR_AXES)
    quat = np.array(PAIR_QUAT)
    b_ext = np.array([-6.2e-3, -2.2e-3, -3.0e-3])  # the magnet's field at the pair [T]
    sim = _sim(_scene(_uniform(b_ext), dt=5e-7, model="saturated", sweeps=2), pos, quat, axes, device)
    mass = sim.model.particle_mass.numpy().astype(np.float64)
    inertia = sim.model.particle_inertia.numpy().astype(np.float64)

    def total(m0):
        s = sim.snapshot()
        kin = 0.5 * np.sum(mass[:, None] * s.velocities**2)
        for j in range(2):
            wb = quat_to_matrix(s.orientations[j]).T @ s.angular_velocities[j]
            kin += 0.5 * np.sum(inertia[j] * wb**2)
        m = _converged_moments(s.positions, s.orientations, axes, b_ext, "saturated", m0=m0, iters=60)
        return kin, _magnetic_energy(s.positions, s.orientations, axes, m, b_ext, "saturated"), m

    k0, u0, m = total(None)
    e0 = k0 + u0
    kins, errs, dists = [], [], []
    for _ in range(8):
        sim.step(20)
        k, u, m = total(m)
        kins.append(k)
        errs.append(k + u - e0)
        dists.append(np.linalg.norm(np.diff(sim.snapshot().positions, axis=0)))
    r_min = np.cbrt(np.prod(axes, axis=1)).sum()
    assert min(dists) < r_min  # the pair went through the softened core
    assert np.abs(errs).max() < PAIR_ENERGY_RTOL * max(kins)
    assert stable_dt_ok(sim)


def stable_dt_ok(sim):
    """The stage's stable time step estimate is finite and above the test's dt."""
    dt_s = _stage(sim).stable_time_step(sim.model, sim.wp_state)
    return np.isfinite(dt_s) and dt_s > sim.solver.dt


# -------------------------------------------------------------------------- switches, capture


def test_switches_build_no_dipoles_or_no_stage(device):
    """Build no DipoleInteractions with magnetics.dipole = false and no stage without magnetism."""
    pos = [[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]]
    quat = [[0, 0, 0, 1.0]] * 2
    axes = [[0.5e-3, 0.1e-3, 0.1e-3]] * 2
    b = np.array([0.0, 0.0, 0.01])
    sim = _sim(_scene(_uniform(b), dipole=False), pos, quat, axes, device)
    stage = _stage(sim)
    assert stage.dipoles is None and stage.capturable
    m, f, tau = _eval_stage(sim)
    # each needle alone in the uniform field: single-particle moment, no force
    for i in range(2):
        np.testing.assert_allclose(m[i], _moment_ref(b, quat[i], np.array(axes[i]), "soft"), rtol=FLOAT32_RTOL, atol=1e-12)
    assert np.abs(f).max() == 0.0
    sim = _sim(_scene(_uniform(b), magnetism=False), pos, quat, axes, device)
    assert all(s.name != "magnetics" for s in sim.solver.stages)


@pytest.mark.parametrize("far_field, capturable", [("none", True), ("cells", True), ("fft", True)])
def test_stage_is_capturable_and_matches_direct_sum(device, far_field, capturable):
    """Check the capture flag per far-field mode and the stage field against the float64 direct sum.

    Every mode is capturable on the fixed plate domain (the "fft" far field runs on the device)."""
    from warpmag.reference.dipole_sums import dipole_fields_direct

    rng = np.random.default_rng(42)
    n = 60
    pos = np.column_stack([rng.uniform(-4e-3, 4e-3, (n, 2)), rng.uniform(0.1e-3, 0.4e-3, n)])
    pos[-1] = [0.0, 0.0, 0.05]  # far above the plate domain: near field only, left out of the far field
    quat = np.tile([0, 0, 0, 1.0], (n, 1))
    axes = np.full((n, 3), 0.1e-3)
    # cell 0.4 mm (4 a) on an 8 mm patch: most pairs are far-field pairs
    scene = _scene(_uniform([0.0, 0.0, 0.02]), far_field=far_field, softening=False, cell_size=0.0)
    sim = _sim(scene, pos, quat, axes, device)
    stage = _stage(sim)
    assert stage.capturable == capturable
    m, f, _ = _eval_stage(sim)
    b_dip = stage.dipoles._field.numpy() if far_field != "none" else stage.dipoles._near_field.numpy()
    p32 = sim.wp_state.particle_pos.numpy().astype(np.float64)
    ref, _ = dipole_fields_direct(p32, m)
    inside = np.arange(n - 1)
    err = np.linalg.norm(b_dip[inside] - ref[inside]) / np.linalg.norm(ref[inside])
    assert err < (0.3 if far_field == "none" else 0.03)
    # the escaped particle: no neighbours within its block, so no field at all
    assert np.abs(b_dip[-1]).max() == 0.0
