"""Contact stage: Hertz restitution, elastic bounces, deep overlaps, piles, colliders, pair balance, determinism."""

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

import warp as wp

import warpmag
from warpmag.stages.colliders import ColliderStage
from warpmag.stages.contacts import ContactStage
from warpmag.kernels import colliders as kcol
from warpmag.model import ellipsoid_mass_properties
from warpmag.reference.contacts import use_one_kernel_contacts
from warpmag.scene import parse_scene
from warpmag.strew import quat_rotate_np

SCENE = """
[simulation]
dt = {dt}
gravity = {gravity}
linear_drag = {drag}
angular_drag = {drag}
[plate]
size = [0.05, 0.05]
[particles]
count = {count}
{shapes}
[strew]
x = [-{half}, {half}]
y = [-{half}, {half}]
height = [{h0}, {h1}]
[contact]
restitution = {e}
friction_static = {mu}
friction_dynamic = {mu}
rolling_friction = {mu_r}
[physics]
magnetism = false
plate = {plate}
drag = {use_drag}
{extra}
"""

SHAPE = "[[particles.shapes]]\na = {a}\nb = {b}\nc = {c}\n"


def make_scene(dt=5e-6, gravity=(0.0, 0.0, 0.0), drag=0.0, e=0.3, mu=0.0, mu_r=0.0, plate=False, count=0, shapes=None, half=2e-3, h=(1e-4, 1e-3), extra=""):
    """A scene text with the contact-relevant switches as keywords."""
    shapes = shapes or [(0.5e-3, 0.1e-3, 0.1e-3)]
    text = SCENE.format(
        dt=dt,
        gravity=list(gravity),
        drag=drag,
        use_drag=str(drag > 0).lower(),
        e=e,
        mu=mu,
        mu_r=mu_r,
        plate=str(plate).lower(),
        count=count,
        shapes="".join(SHAPE.format(**{k: list(v) if isinstance(v, tuple) else v for k, v in zip("abc", s)}) for s in shapes),
        half=half,
        h0=h[0],
        h1=h[1],
        extra=extra,
    )
    return parse_scene(text, path="<test_contacts>")


def kinetic_energy(sim) -> float:
    """Translational plus rotational kinetic energy [J], float64."""
    st = sim.snapshot()
    _, m, inertia = ellipsoid_mass_properties(st.semi_axes, sim.scene.particles.density)
    v = st.velocities.astype(np.float64)
    q = st.orientations.astype(np.float64)
    wb = quat_rotate_np(q * [-1, -1, -1, 1], st.angular_velocities.astype(np.float64))
    return float(np.sum(0.5 * m * np.sum(v * v, 1)) + np.sum(0.5 * inertia * wb * wb))


def stage_wrench(sim, name):
    """Force and torque of one stage alone on the current state, float64 copies."""
    ws = sim.wp_state
    ws.particle_f.zero_()
    ws.particle_tau.zero_()
    stage = next(s for s in sim.solver.stages if s.name == name)
    stage.eval(sim.model, ws)
    return ws.particle_f.numpy().astype(np.float64).copy(), ws.particle_tau.numpy().astype(np.float64).copy()


# ---------------------------------------------------------------------------------------------
# Hertz law verification
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("e", [0.3, 0.8])
def test_sphere_head_on_restitution(device, e):
    """Collide two spheres head-on: the rebound speed ratio equals the scene's restitution."""
    r, v0, dt = 1.0e-3, 0.05, 1.0e-6
    scene = make_scene(dt=dt, e=e, shapes=[(r, r, r)])
    sim = warpmag.Simulation.from_arrays(
        scene, [[-r - 1e-6, 0, 0], [r + 1e-6, 0, 0]], [[0, 0, 0, 1]] * 2, [[r, r, r]] * 2, device=device, velocities=[[v0, 0, 0], [-v0, 0, 0]]
    )
    # Hertz contact time t_c = 2.87 (m*^2 / (R* E*^2 v))^(1/5) (elastic; damping lengthens it)
    _, m, _ = ellipsoid_mass_properties(np.array([[r, r, r]]), scene.particles.density)
    e_star = scene.contact.youngs_modulus / (2 * (1 - scene.contact.poisson_ratio**2))
    t_c = 2.87 * ((0.5 * m[0]) ** 2 / (0.5 * r * e_star**2 * 2 * v0)) ** 0.2
    sim.step(int(3 * t_c / dt))
    st = sim.snapshot()
    assert stage_wrench(sim, "contacts")[0].any() == False  # noqa: E712 (separated again)
    e_meas = (st.velocities[1, 0] - st.velocities[0, 0]) / (2 * v0)
    # t_c / dt ~ 110 steps: symplectic Euler's error over the contact is O((pi dt / t_c)^2) ~ 1e-3,
    # the contact's start and end fall within one step (impulse error ~ F(v dt) dt, negligible);
    # 1% covers both with margin (the law itself gives e exactly, see kernels/contact_law.py)
    RESTITUTION_TOL = 0.01
    assert t_c / dt > 80
    assert abs(e_meas - e) < RESTITUTION_TOL * e, (e_meas, e)
    # head-on: no spin, momentum conserved to float32 rounding
    assert np.abs(st.angular_velocities).max() < 1e-6
    assert abs(st.velocities[0, 0] + st.velocities[1, 0]) < 1e-6 * v0


def test_ellipsoids_elastic_bounce_conserves_kinetic_energy(device):
    """Bounce two tumbling ellipsoids off-centre with e = 1 and no friction: kinetic energy returns to 1e-3."""
    rng = np.random.default_rng(42)
    axes = np.array([[0.4e-3, 0.2e-3, 0.1e-3], [0.3e-3, 0.25e-3, 0.12e-3]])
    scene = make_scene(dt=5e-7, e=1.0, mu=0.0)
    q = rng.normal(size=(2, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pos = [[-0.45e-3, 0.05e-3, 0.02e-3], [0.45e-3, -0.05e-3, 0.0]]
    sim = warpmag.Simulation.from_arrays(
        scene, pos, q, axes, device=device, velocities=[[0.2, 0, 0], [-0.2, 0.04, 0]], angular_velocities=[[0, 0, 100.0], [80.0, 0, 0]]
    )
    assert not stage_wrench(sim, "contacts")[0].any()  # start apart: no stored elastic energy
    ke0 = kinetic_energy(sim)
    touched = False
    for _ in range(200):
        sim.step(50)
        f, _ = stage_wrench(sim, "contacts")
        touched = touched or f.any()
        if touched and not f.any():
            break
    assert touched and not stage_wrench(sim, "contacts")[0].any()
    # the force is -U'(depth) grad(depth) (envelope theorem) applied at the common-normal points,
    # with R* kept from the contact's first step (kernels/contact.py): a conservative force, so
    # only the integrator's error remains.
    ELASTIC_KE_TOL = 1.0e-3
    assert abs(kinetic_energy(sim) - ke0) < ELASTIC_KE_TOL * ke0, (kinetic_energy(sim), ke0)


@pytest.mark.parametrize("kind", ["needles", "discs", "crossed"])
def test_deep_overlap_pushes_apart_without_explosion(device, kind):
    """Start two bodies overlapping by half the minor axis: they separate with at most the stored Hertz energy."""
    if kind == "discs":
        axes = np.array([0.3e-3, 0.3e-3, 0.05e-3])
    else:
        axes = np.array([0.5e-3, 0.05e-3, 0.05e-3])
    c = axes[2]
    q1 = [0, 0, 0, 1]
    q2 = [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)] if kind == "crossed" else q1
    scene = make_scene(dt=2e-6, e=0.5, mu=0.3)
    pos = [[0, 0, 0], [0, 0, 2 * c - 0.5 * c]]
    sim = warpmag.Simulation.from_arrays(scene, pos, [q1, q2], [axes] * 2, device=device)
    # analytic stored energy (no stiffness limit, which only lowers it): U = 8/15 E* sqrt(R*) delta^(5/2),
    # R* = R/2 with R = a b / c the Gaussian curvature radius at the c-poles (also for crossed bodies)
    e_star = scene.contact.youngs_modulus / (2 * (1 - scene.contact.poisson_ratio**2))
    delta = 0.5 * c
    u0 = 8.0 / 15.0 * e_star * np.sqrt(0.5 * axes[0] * axes[1] / axes[2]) * delta**2.5
    _, m, _ = ellipsoid_mass_properties(axes[None], scene.particles.density)
    vmax = 0.0
    for _ in range(100):
        sim.step(20)
        vmax = max(vmax, float(np.linalg.norm(sim.snapshot().velocities, axis=1).max()))
        if not stage_wrench(sim, "contacts")[0].any():
            break
    assert not stage_wrench(sim, "contacts")[0].any(), "still overlapping"
    # energy bound: kinetic energy never exceeds what was stored (damping and friction only remove it)
    ENERGY_BOUND_SLACK = 1.02  # float32 rounding and the O((omega dt)^2) error of the explicit step
    assert kinetic_energy(sim) <= ENERGY_BOUND_SLACK * u0, (kinetic_energy(sim), u0)
    assert vmax <= np.sqrt(2 * ENERGY_BOUND_SLACK * u0 / m[0]), (vmax, np.sqrt(2 * u0 / m[0]))
    assert sim.snapshot().positions[1, 2] - sim.snapshot().positions[0, 2] > pos[1][2]  # pushed apart along z


def test_concentric_centres_give_finite_force(device):
    """Put two ellipsoids on the same centre: the contact force and torque are finite and bounded."""
    axes = np.array([[0.5e-3, 0.1e-3, 0.08e-3], [0.3e-3, 0.2e-3, 0.1e-3]])
    scene = make_scene()
    s = np.sqrt(0.5)
    sim = warpmag.Simulation.from_arrays(scene, [[0, 0, 0], [0, 0, 0]], [[0, 0, 0, 1], [s, 0, 0, s]], axes, device=device)
    f, t = stage_wrench(sim, "contacts")
    assert np.all(np.isfinite(f)) and np.all(np.isfinite(t))
    assert np.linalg.norm(f[0]) > 0  # it does push
    # bound: depth <= a_1 + a_2, R* <= max Gaussian radius a^2 / c, at rest (no damping)
    e_star = scene.contact.youngs_modulus / (2 * (1 - scene.contact.poisson_ratio**2))
    f_max = 4.0 / 3.0 * e_star * np.sqrt((axes[:, 0] ** 2 / axes[:, 2]).max()) * axes[:, 0].sum() ** 1.5
    assert np.linalg.norm(f[0]) <= f_max
    np.testing.assert_array_equal(f[0], -f[1])
    # a few steps later the pair is still finite
    sim.step(20)
    assert np.all(np.isfinite(sim.snapshot().positions)) and np.all(np.isfinite(sim.snapshot().velocities))


# ---------------------------------------------------------------------------------------------
# Piles
# ---------------------------------------------------------------------------------------------


def _pile(device, count, steps):
    """Drop a mixed pile (5:1 and 20:1 needles, discs, blobs) onto the plate; return the sim and its energy trace."""
    # discs with a slightly above b: warpmag.strew's segment distance misses overlaps with a
    # zero-length capsule segment (a == b), which would strew overlapping needle-disc pairs
    shapes = [((0.3e-3, 0.5e-3), (0.06e-3, 0.1e-3), (0.06e-3, 0.1e-3)), (0.8e-3, 0.04e-3, 0.04e-3), (0.25e-3, 0.24e-3, 0.05e-3), (0.2e-3, 0.15e-3, 0.1e-3)]
    half = 1.6e-3 * np.sqrt(count / 100)
    scene = make_scene(dt=5e-6, gravity=(0, 0, -9.81), drag=5.0, e=0.3, mu=0.4, plate=True, count=count, shapes=shapes, half=half, h=(0.1e-3, 2.0e-3))
    sim = warpmag.Simulation(scene, device=device, seed=3)
    _, m, _ = ellipsoid_mass_properties(sim.model.semi_axes_np, scene.particles.density)

    def energy():
        return kinetic_energy(sim) + float(np.sum(m * 9.81 * (sim.snapshot().positions[:, 2].astype(np.float64) - scene.plate.z)))

    trace = [energy()]
    for _ in range(steps // 100):
        sim.step(100)
        trace.append(energy())
    return sim, np.array(trace)


def _check_pile(sim, trace):
    st = sim.snapshot()
    axes = st.semi_axes
    # lowest point of each ellipsoid: z - |M^T e_z|
    ez_body = quat_rotate_np(st.orientations.astype(np.float64) * [-1, -1, -1, 1], np.array([[0.0, 0.0, 1.0]]))
    low = st.positions[:, 2] - np.linalg.norm(axes * ez_body, axis=1)
    # the plate's Hertz overlap under a pile a few particles deep is ~1e-3 c; 0.05 c means "not below"
    BELOW_PLATE_TOL = 0.05 * axes[:, 2].min()
    assert low.min() > sim.scene.plate.z - BELOW_PLATE_TOL, low.min()
    # no energy gain: kinetic + potential never exceeds the start (at rest, no overlaps) by more
    # than float32 rounding of the positions (~1e-7 relative to the potential energy)
    ENERGY_GAIN_TOL = 1.0e-6
    assert trace.max() <= trace[0] * (1 + ENERGY_GAIN_TOL), (trace.max(), trace[0])
    assert trace[-1] < 0.7 * trace[0]  # it did fall (from up to 2 mm) onto the plate
    assert np.all(np.isfinite(st.velocities)) and np.linalg.norm(st.velocities, axis=1).max() < 0.3  # free-fall speed from 2 mm is 0.2 m/s


def _bounce_pair(device):
    rng = np.random.default_rng(42)
    axes = np.array([[0.4e-3, 0.2e-3, 0.1e-3], [0.3e-3, 0.25e-3, 0.12e-3]])
    q = rng.normal(size=(2, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pos = [[-0.45e-3, 0.05e-3, 0.02e-3], [0.45e-3, -0.05e-3, 0.0]]
    return warpmag.Simulation.from_arrays(
        make_scene(dt=5e-7, e=1.0, mu=0.0), pos, q, axes, device=device,
        velocities=[[0.2, 0, 0], [-0.2, 0.04, 0]], angular_velocities=[[0, 0, 100.0], [80.0, 0, 0]],
    )  # fmt: skip


def test_contact_radius_is_kept_per_contact_and_survives_resume(device, tmp_path):
    """R* is stored at first touch and kept; a checkpoint taken mid-contact resumes bit for bit."""
    import h5py

    from warpmag.io.h5md import read_trajectory

    probe = _bounce_pair(device)
    stage = probe.solver.stages[0]
    while not stage.contact_count.numpy().any():
        probe.step(10)
    start = probe.wp_state.step
    r_first = stage.history_radius.numpy()[:, 0].copy()
    assert list(stage.history_partner.numpy()[:, 0]) == [1, 0] and r_first[0] == r_first[1] > 0.0
    while stage.contact_count.numpy().any():
        probe.step(10)
        if stage.contact_count.numpy().any():
            # the stored R* is the first step's, although the contact points have moved
            assert np.array_equal(stage.history_radius.numpy()[:, 0], r_first)
    end = probe.wp_state.step
    assert end - start >= 40
    total, every = end + 20, 10
    stop = ((start + end) // 2) // every * every
    full = _bounce_pair(device)
    full.run(total, progress=False, out_dir=tmp_path / "full", frames=total // every)
    part = _bounce_pair(device)
    part.run(total, progress=False, out_dir=tmp_path / "part", frames=total // every, stop_at=stop)
    with h5py.File(tmp_path / "part" / "checkpoint.h5", "r") as f:
        assert list(f["stages/contacts/history_partner"][:, 0]) == [1, 0]  # mid-contact
    import shutil

    shutil.copytree(tmp_path / "part", tmp_path / "amnesia")
    warpmag.Simulation.resume(tmp_path / "part", device=device).run(progress=False, out_dir=tmp_path / "part")
    a = read_trajectory(tmp_path / "full" / "trajectory.h5")
    b = read_trajectory(tmp_path / "part" / "trajectory.h5")
    np.testing.assert_array_equal(a["position"], b["position"])
    # without the stored contact the resumed run recomputes R* and departs from the original
    with h5py.File(tmp_path / "amnesia" / "checkpoint.h5", "a") as f:
        del f["stages"]
    warpmag.Simulation.resume(tmp_path / "amnesia", device=device).run(progress=False, out_dir=tmp_path / "amnesia")
    c = read_trajectory(tmp_path / "amnesia" / "trajectory.h5")
    assert not np.array_equal(a["position"][-1], c["position"][-1])


def test_dense_pile_settles_without_energy_gain(device):
    """Drop 300 mixed shapes (needles 5:1 and 20:1, discs) onto the plate: none falls through, energy never rises."""
    sim, trace = _pile(device, 300, 4000)
    _check_pile(sim, trace)
    # a real pile, many contacts: that the drop was dense, not a physics result. The count is
    # chaotic in the force details (94 with R* kept per contact, 114 with R* following the
    # contact points, same strewing), hence the margin.
    assert sim.solver.stages[0].contact_count.numpy().sum() > 60


def test_dense_pile_2000_settles_without_energy_gain(device):
    """Drop 2000 mixed shapes onto the plate: none falls through, energy never rises (about 20 s
    on one CPU thread: in the suite, the issue's named hard case)."""
    sim, trace = _pile(device, 2000, 4000)
    _check_pile(sim, trace)


# ---------------------------------------------------------------------------------------------
# Colliders
# ---------------------------------------------------------------------------------------------


def _rot(q):
    return Rotation.from_quat(q).as_matrix()


def _support_gap_ref(nrm, c, re, h, kind, ck, rk, size):
    """phi(n) = h_E(n) + h_K(-n) - n.(c_K - c_E) in float64 for rows of n."""
    nrm = np.atleast_2d(nrm)
    nrm = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
    he = np.linalg.norm((nrm @ re) * h, axis=1)
    ub = -(nrm @ rk)
    if kind == 0:
        hk = size[0] * np.abs(ub[:, 2]) + size[1]
    elif kind == 1:
        hk = size[0] * np.abs(ub[:, 2]) + size[1] * np.hypot(ub[:, 0], ub[:, 1])
    else:
        hk = np.abs(ub) @ size
    return he + hk - nrm @ (ck - c)


def _depth_ref(c, q, h, kind, ck, qk, size):
    """Global min of phi over the sphere: 6000 Fibonacci directions, then Nelder-Mead from the best 6."""
    re, rk = _rot(q), _rot(qk)
    m = 6000
    i = np.arange(m) + 0.5
    th, ph = np.arccos(1 - 2 * i / m), np.pi * (1 + 5**0.5) * i
    dirs = np.stack([np.cos(ph) * np.sin(th), np.sin(ph) * np.sin(th), np.cos(th)], 1)
    f = _support_gap_ref(dirs, c, re, h, kind, ck, rk, size)

    def unit(x):
        return np.array([np.sin(x[0]) * np.cos(x[1]), np.sin(x[0]) * np.sin(x[1]), np.cos(x[0])])

    best, best_n = np.inf, None
    for k in np.argsort(f)[:6]:
        x0 = [np.arccos(np.clip(dirs[k, 2], -1, 1)), np.arctan2(dirs[k, 1], dirs[k, 0])]
        r = minimize(lambda x: _support_gap_ref(unit(x), c, re, h, kind, ck, rk, size)[0], x0, method="Nelder-Mead", options=dict(xatol=1e-11, fatol=1e-18, maxiter=3000))
        if r.fun < best:
            best, best_n = r.fun, unit(r.x)
    return best, best_n


def _closest_on_collider(kind, size, y):
    if kind == 0:
        p = np.array([0, 0, np.clip(y[2], -size[0], size[0])])
        return p + size[1] * (y - p) / np.linalg.norm(y - p)
    if kind == 1:
        rho = np.hypot(y[0], y[1])
        rr = min(rho, size[1])
        return np.array([y[0] / rho * rr, y[1] / rho * rr, np.clip(y[2], -size[0], size[0])])
    return np.clip(y, -size, size)


@pytest.mark.parametrize("kind", [0, 1, 2], ids=["capsule", "cylinder", "box"])
def test_collider_depth_matches_float64_reference(device, kind):
    """Random poses near faces, sides, edges, rims, caps and vertices: depth and normal match a float64 minimisation."""
    rng = np.random.default_rng(42)
    shapes = np.array([[5e-4, 1e-4, 1e-4], [3e-4, 3e-4, 0.6e-4], [4e-4, 1.5e-4, 0.8e-4]])
    cases = []
    while len(cases) < 30:
        h = shapes[len(cases) % 3]
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        qk = rng.normal(size=4)
        qk /= np.linalg.norm(qk)
        size = {0: [rng.uniform(3e-4, 2e-3), rng.uniform(1e-4, 1e-3), 0.0], 1: [rng.uniform(3e-4, 2e-3), rng.uniform(3e-4, 2e-3), 0.0]}.get(kind, rng.uniform(3e-4, 2e-3, 3))
        size = np.asarray(size)
        ck = rng.uniform(-1e-2, 1e-2, 3)
        y = rng.normal(size=3) * size.max() * 1.5
        p = _closest_on_collider(kind, size, y)
        if np.linalg.norm(y - p) < 1e-5:
            continue
        nw = _rot(qk) @ ((y - p) / np.linalg.norm(y - p))
        delta = (rng.uniform(0.02, 0.8) if len(cases) % 4 else rng.uniform(-0.1, 0.0)) * h[2]  # overlaps and near misses
        c = ck + _rot(qk) @ p + nw * (np.linalg.norm(h * (_rot(q).T @ nw)) - delta)
        cases.append((c, q, h, kind, ck, qk, size))
    arr = lambda k, dt: wp.array(np.array([cc[k] for cc in cases]), dtype=dt, device=device)  # noqa: E731
    depth = wp.zeros(len(cases), dtype=float, device=device)
    normal = wp.zeros(len(cases), dtype=wp.vec3, device=device)
    kinds = wp.array(np.full(len(cases), kind, dtype=np.int32), dtype=wp.int32, device=device)
    wp.launch(kcol.eval_collider_depth, dim=len(cases), inputs=[arr(0, wp.vec3), arr(1, wp.quat), arr(2, wp.vec3), kinds, arr(4, wp.vec3), arr(5, wp.quat), arr(6, wp.vec3)], outputs=[depth, normal], device=device)
    d, n = depth.numpy(), normal.numpy()
    # float32 inputs (centres to ~1e-9 m at 1 cm, i.e. 1e-5 c) and the reference's own tolerance
    DEPTH_TOL = 5.0e-5  # [c]
    NORMAL_TOL_DEG = 0.2  # the normal is less well conditioned than the depth (phi is stationary)
    overlapping = 0
    for cc, dk, nk in zip(cases, d, n):
        dr, nr = _depth_ref(*cc)
        if dr > DEPTH_TOL * cc[2][2]:
            overlapping += 1
            assert abs(dk - dr) < DEPTH_TOL * cc[2][2], (dk / cc[2][2], dr / cc[2][2])
            assert np.degrees(np.arccos(np.clip(nk @ nr, -1, 1))) < NORMAL_TOL_DEG
        elif dr < -DEPTH_TOL * cc[2][2]:
            assert dk <= 0.0, (dk, dr)
    assert overlapping >= 10


def _needle_rest_check(sim, axes, scene, coord, surface):
    """Compare the settled centre coordinate with the analytic Hertz rest position."""
    sim.step(5000)
    before = float(sim.snapshot().positions[0, coord])
    sim.step(1000)
    x = float(sim.snapshot().positions[0, coord])
    _, mass, _ = ellipsoid_mass_properties(axes[None], scene.particles.density)
    e_star = scene.contact.youngs_modulus / (2 * (1 - scene.contact.poisson_ratio**2))
    r_pole = axes[0] * axes[1] / axes[2]  # Gaussian curvature radius at the c-pole; flat collider side
    delta = (mass[0] * 9.81 / (4.0 / 3.0 * e_star * np.sqrt(r_pole))) ** (2.0 / 3.0)
    # 5% of the overlap (~1e-8 m); float32 coordinates near 1e-3 m resolve 1e-10 m
    REST_TOL = 0.05
    assert abs(abs(x - surface) - (axes[2] - delta)) < REST_TOL * delta, (x, surface, delta)
    assert abs(x - before) < 0.01 * delta


def test_needle_rests_against_capsule(device):
    """Let gravity (along -x) press a needle against a vertical capsule: it rests at r + c minus the Hertz overlap."""
    axes = np.array([0.5e-3, 0.1e-3, 0.05e-3])
    r = 0.4e-3
    extra = f'[[colliders]]\ntype = "capsule"\nstart = [0.0, 0.0, -3e-3]\nend = [0.0, 0.0, 3e-3]\nradius = {r}\n'
    scene = make_scene(dt=5e-6, gravity=(-9.81, 0, 0), drag=200.0, extra=extra)
    # long axis along z (tangent to the capsule), minor axis c along x (toward the capsule)
    # columns are the body axes in world: long axis x along the capsule (z), minor axis c along -x
    q = Rotation.from_matrix(np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])).as_quat()
    assert abs(abs(quat_rotate_np(np.asarray(q)[None], np.array([[0.0, 0.0, 1.0]]))[0, 0]) - 1) < 1e-12
    sim = warpmag.Simulation.from_arrays(scene, [[r + axes[2] + 20e-6, 0.0, 0.0]], [q], [axes], device=device)
    assert any(isinstance(st, ColliderStage) for st in sim.solver.stages)
    _needle_rest_check(sim, axes, scene, 0, r)


def test_needle_rests_on_box(device):
    """Drop a needle flat onto a box rotated about z: it rests at the top face plus c minus the Hertz overlap."""
    axes = np.array([0.5e-3, 0.1e-3, 0.05e-3])
    rot = Rotation.from_euler("z", 30, degrees=True).as_quat()
    extra = f'[[colliders]]\ntype = "box"\ncenter = [0.0, 0.0, -1e-3]\ndimensions = [4e-3, 3e-3, 2e-3]\nrotation = {[float(v) for v in rot]}\n'
    scene = make_scene(dt=5e-6, gravity=(0, 0, -9.81), drag=200.0, extra=extra)
    sim = warpmag.Simulation.from_arrays(scene, [[0.3e-3, -0.2e-3, axes[2] + 20e-6]], [[0, 0, 0, 1]], [axes], device=device)
    _needle_rest_check(sim, axes, scene, 2, 0.0)


def test_collider_stage_only_when_needed(device):
    """Build no collider stage without colliders or wires, and one capsule per wire when wire_colliders is on."""
    wire = '[[sources]]\ntype = "wire"\nstart = [0.0, 0.0, -0.01]\nend = [0.0, 0.0, 0.01]\ncurrent = 1.0\nradius = 5e-4\n'
    axes = [[0.5e-3, 0.1e-3, 0.1e-3]]
    plain = warpmag.Simulation.from_arrays(make_scene(), [[0, 0, 0]], [[0, 0, 0, 1]], axes, device=device)
    assert not any(isinstance(s, ColliderStage) for s in plain.solver.stages)
    off = make_scene(extra="wire_colliders = false\n" + wire)
    assert not any(isinstance(s, ColliderStage) for s in warpmag.Simulation.from_arrays(off, [[0, 0, 0]], [[0, 0, 0, 1]], axes, device=device).solver.stages)
    on = warpmag.Simulation.from_arrays(make_scene(extra=wire), [[0.5e-3 + 0.1e-3 - 1e-6, 0, 0]], [[0, 0, 0, 1]], [[0.5e-3, 0.1e-3, 0.1e-3]], device=device)
    stage = next(s for s in on.solver.stages if isinstance(s, ColliderStage))
    assert stage.collider_count == 1
    f, _ = stage_wrench(on, "colliders")
    assert f[0, 0] > 0  # the wire (radius 0.5 mm at the origin) pushes the needle's tip along +x


# ---------------------------------------------------------------------------------------------
# Pair balance and determinism
# ---------------------------------------------------------------------------------------------


def test_pair_forces_antisymmetric_and_torques_balanced(device):
    """Evaluate 40 isolated moving pairs: F_ij = -F_ji exactly and tau_i + tau_j + (x_i - x_j) x F_ij = 0."""
    rng = np.random.default_rng(42)
    npair = 40
    axes = np.sort(rng.uniform([0.2e-3, 0.05e-3, 0.04e-3], [0.6e-3, 0.15e-3, 0.1e-3], size=(2 * npair, 3)))[:, ::-1]
    q = rng.normal(size=(2 * npair, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    pos = np.zeros((2 * npair, 3))
    pos[0::2, 0] = np.arange(npair) * 3e-3  # pairs 3 mm apart: no cross talk
    d = rng.normal(size=(npair, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pos[1::2] = pos[0::2] + d * 0.12e-3 * rng.uniform(0.5, 1.5, (npair, 1))
    vel = rng.normal(size=(2 * npair, 3)) * 0.02
    omega = rng.normal(size=(2 * npair, 3)) * 200.0
    scene = make_scene(e=0.3, mu=0.5, mu_r=0.1)
    sim = warpmag.Simulation.from_arrays(scene, pos, q, axes, device=device, velocities=vel, angular_velocities=omega)
    f, t = stage_wrench(sim, "contacts")
    st = sim.snapshot()
    touching = np.linalg.norm(f[0::2], axis=1) > 0
    assert touching.sum() >= 20
    # canonical pair order: both threads compute the same bits
    np.testing.assert_array_equal(f[0::2], -f[1::2])
    x = st.positions.astype(np.float64)
    resid = t[0::2] + t[1::2] + np.cross(x[0::2] - x[1::2], f[0::2])
    scale = np.linalg.norm(x[0::2] - x[1::2], axis=1) * np.linalg.norm(f[0::2], axis=1) + np.linalg.norm(t[0::2], axis=1)
    # float32 cross products of lever arms ~1e-4 m with forces: a few ulps of |r| |F|
    TORQUE_BALANCE_TOL = 1.0e-6
    assert np.all(np.abs(resid).max(axis=1) <= TORQUE_BALANCE_TOL * scale + 1e-30)


def test_runs_repeat_bit_for_bit(device):
    """Run the same small pile twice: every position and velocity is identical."""

    def run():
        sim, _ = _pile(device, 60, 300)
        st = sim.snapshot()
        return st.positions, st.orientations, st.velocities, st.angular_velocities

    for a, b in zip(run(), run()):
        np.testing.assert_array_equal(a, b)


def test_hash_grid_dims_cover_the_plate_and_do_not_change_the_forces(device):
    """The contact grid spans the plate (no aliasing); an aliased grid gives the same forces."""
    from warpmag.stages.contacts import hash_grid_dims

    assert hash_grid_dims((0.1, 0.07), 1e-3)[:2] == (102, 72)
    nx, ny, nz = hash_grid_dims((2.0, 2.0), 1e-4)  # 4e8 cells wanted: capped, still square
    assert nx * ny * nz <= 1 << 23 and abs(nx - ny) <= 1
    # a touching monolayer: needles 0.25 x 0.05 mm at 0.995 of the contact spacing, jittered
    rng = np.random.default_rng(3)
    ix, iy = np.meshgrid(np.arange(8), np.arange(20), indexing="ij")
    pos = np.stack([ix.ravel() * 0.4975e-3 + 0.25e-3 * (iy.ravel() % 2), iy.ravel() * 0.0995e-3, np.full(ix.size, 0.05e-3)], 1)
    ang = np.radians(rng.uniform(-10, 10, ix.size))
    quat = np.stack([0 * ang, 0 * ang, np.sin(ang / 2), np.cos(ang / 2)], 1)
    sim = warpmag.Simulation.from_arrays(make_scene(), pos, quat, np.tile([0.25e-3, 0.05e-3, 0.05e-3], (ix.size, 1)), device=device)
    stage = sim.solver.stages[0]
    f_fit, t_fit = stage_wrench(sim, "contacts")
    assert stage.grid_dims == hash_grid_dims(sim.scene.plate.size, stage.cell)
    stage._own_grid = wp.HashGrid(4, 4, 4, device=sim.device)  # every cell aliased many times
    f_alias, t_alias = stage_wrench(sim, "contacts")
    assert np.abs(f_fit).max() > 0
    # same pairs, summed in another order: equal to float32 rounding of the sums
    np.testing.assert_allclose(f_alias, f_fit, rtol=1e-5, atol=1e-6 * np.abs(f_fit).max())
    np.testing.assert_allclose(t_alias, t_fit, rtol=1e-5, atol=1e-6 * np.abs(t_fit).max())


def test_two_pass_pairs_equal_the_one_kernel_gather(device):
    """The two-pass kernels (each pair once, then a gather) give the one-kernel forces bit for bit, every step of a pile."""
    sims = []
    for reference in (False, True):
        sim, _ = _pile(device, 150, 0)
        if reference:
            use_one_kernel_contacts(sim.solver.stages[0])
        sims.append(sim)
    for _ in range(6):
        for sim in sims:
            sim.step(500)
        a, b = sims[0].snapshot(), sims[1].snapshot()
        np.testing.assert_array_equal(a.positions, b.positions)
        np.testing.assert_array_equal(a.angular_velocities, b.angular_velocities)
    st = sims[0].solver.stages[0]
    assert st.contact_count.numpy().sum() > 10 and int(st.overflow.numpy()[0]) == 0
    np.testing.assert_array_equal(st.contact_count.numpy(), sims[1].solver.stages[0].contact_count.numpy())
    np.testing.assert_array_equal(st.history_radius.numpy(), sims[1].solver.stages[0].history_radius.numpy())


def test_deep_pairs_second_pass_equals_the_one_kernel_gather(device):
    """Pairs deeper than DEEP_OVERLAP go to the multi-start pass; forces equal the one-kernel reference bit for bit."""
    # needles 0.25 x 0.05 mm, rows 0.09 mm apart, turned +-15 degrees: many tips sink deep into the next row
    rng = np.random.default_rng(11)
    ix, iy = np.meshgrid(np.arange(6), np.arange(12), indexing="ij")
    pos = np.stack([ix.ravel() * 0.49e-3 + 0.25e-3 * (iy.ravel() % 2), iy.ravel() * 0.09e-3, np.full(ix.size, 0.05e-3)], 1)
    ang = np.radians(rng.uniform(-15, 15, ix.size))
    quat = np.stack([0 * ang, 0 * ang, np.sin(ang / 2), np.cos(ang / 2)], 1)
    axes = np.tile([0.25e-3, 0.05e-3, 0.05e-3], (ix.size, 1))
    sim = warpmag.Simulation.from_arrays(make_scene(), pos, quat, axes, device=device)
    stage = sim.solver.stages[0]
    f_pairs, t_pairs = stage_wrench(sim, "contacts")
    deep = int(stage._deep_total.numpy()[0])
    touching = int(stage.contact_count.numpy().sum()) // 2
    assert 0 < deep < touching, (deep, touching)  # both passes have work
    # the same step again from the same (warm) contact lists, by the pipeline and by the reference
    saved = {k: a.numpy().copy() for k, a in stage.persistent_arrays().items()}
    f_warm, t_warm = stage_wrench(sim, "contacts")
    use_one_kernel_contacts(stage)
    for k, a in stage.persistent_arrays().items():
        a.assign(saved[k])
    f_ref, t_ref = stage_wrench(sim, "contacts")
    np.testing.assert_array_equal(f_warm, f_ref)
    np.testing.assert_array_equal(t_warm, t_ref)
    # the warm start (stored normals seed the depth's Newton, no Perram-Wertheim solve) finds the
    # cold start's minima: forces equal to the Newton tolerance (1e-6 rad on the normal; the
    # force's components are differences of that size relative to its magnitude; measured 4e-5
    # of the largest force in this deep-overlap layer)
    scale = np.abs(f_pairs).max()
    np.testing.assert_allclose(f_warm, f_pairs, rtol=0, atol=1e-4 * scale)
    assert not np.array_equal(f_warm, f_pairs)  # the warm path did run


def _staggered_layer():
    ix, iy = np.meshgrid(np.arange(6), np.arange(10), indexing="ij")
    pos = np.stack([ix.ravel() * 0.4975e-3 + 0.25e-3 * (iy.ravel() % 2), iy.ravel() * 0.0995e-3, np.full(ix.size, 0.05e-3)], 1)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (ix.size, 1))
    axes = np.tile([0.25e-3, 0.05e-3, 0.05e-3], (ix.size, 1))
    return pos, quat, axes


def test_short_contact_lists_grow_before_the_first_step(device, monkeypatch):
    """Lists too short for the state are grown before any step uses them: nothing dropped, and the
    trajectory equals the one with long lists bit for bit (capacity never changes the physics)."""
    pos, quat, axes = _staggered_layer()
    runs = {}
    for slots in (32, 2):
        monkeypatch.setattr(ContactStage, "neighbor_slots", slots)
        monkeypatch.setattr(ContactStage, "pair_slots", max(1, slots // 2))
        sim = warpmag.Simulation.from_arrays(make_scene(), pos, quat, axes, device=device)
        summary = sim.run(steps=20, progress=False)
        runs[slots] = (sim, summary)
    stage32, stage2 = runs[32][0].solver.stages[0], runs[2][0].solver.stages[0]
    assert runs[32][1].contact_overflow == 0 and runs[2][1].contact_overflow == 0
    assert stage32.growth_log == [] and stage2.growth_log  # the short lists grew, the long ones did not
    assert stage2.neighbor_slots > 2 and stage2.neighbor_slots >= stage2._neighbor_count.numpy().max()
    assert stage2.pair_slots >= stage2._owned_count.numpy().max() > 1
    a, b = runs[32][0].snapshot(), runs[2][0].snapshot()
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.angular_velocities, b.angular_velocities)


def test_lists_overflowing_during_a_run_are_counted_and_grown(device, monkeypatch):
    """A state that outgrows the lists between host checks: the dropped candidates are counted
    (the run summary reports them), nothing is written past a list, and the lists grow at the
    next check, after which none are dropped."""
    monkeypatch.setattr(ContactStage, "neighbor_slots", 8)  # the layer needs 6
    pos, quat, axes = _staggered_layer()
    sim = warpmag.Simulation.from_arrays(make_scene(), pos, quat, axes, device=device)
    stage = sim.solver.stages[0]
    sim.step(1)  # sized to this layer
    slots0 = stage.neighbor_slots
    # squeeze the layer to 30 % in y: particles now have more neighbours than the lists hold
    st = sim.wp_state
    p = st.particle_pos.numpy()
    p[:, 1] *= 0.3
    st.particle_pos.assign(p)
    stage.eval(sim.model, st)  # one step's contacts, between host checks
    dropped = int(stage.overflow.numpy().sum())
    assert dropped > 0
    assert stage._neighbor_count.numpy().max() == slots0  # filled to capacity, not past it
    sim.step(1)  # the check at the start of this block grows the lists
    assert stage.neighbor_slots > slots0 and stage.dropped == dropped
    assert stage._neighbor_count.numpy().max() < stage.neighbor_slots
    assert int(stage.overflow.numpy().sum()) == 0
    assert sim.run(steps=sim.wp_state.step + 2, progress=False).contact_overflow == dropped


def test_contact_lists_refuse_an_impossible_capacity(device, monkeypatch):
    """Particles strewn on top of each other need more candidates than any pile: a clear error
    naming the capacity instead of lists grown without bound."""
    n = 40
    pos = np.zeros((n, 3)) + [0.0, 0.0, 0.05e-3]
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    axes = np.tile([0.25e-3, 0.05e-3, 0.05e-3], (n, 1))
    monkeypatch.setattr(ContactStage, "max_slots", 16)
    sim = warpmag.Simulation.from_arrays(make_scene(), pos, quat, axes, device=device)
    with pytest.raises(ValueError, match="more than 16 contact candidates"):
        sim.step(1)


def test_list_capacity_refuses_int32_overflow():
    """n x slots list entries past the int32 index range are refused with the numbers, before allocation."""
    from warpmag.stages.contacts import check_list_capacity

    check_list_capacity(10_000_000, 32)  # the 1e7 case at the default sizes fits
    with pytest.raises(ValueError, match="exceeds the int32 index range"):
        check_list_capacity(100_000_000, 32)


def test_contacts_share_the_magnetic_near_fields_grid(device):
    """With the magnetic near field on, the contacts query its hash grid (one grid per step):
    the same candidates, touching pairs and forces as on the stage's own grid (the sums of a
    particle with three or more partners may run in another order: float32 rounding)."""
    overrides = {"strew.x": [-0.0315, -0.0285], "strew.y": [-0.0015, 0.0015], "strew.height": [0.03e-3, 0.4e-3]}
    sim = warpmag.Simulation(warpmag.load_scene("bar_magnet", overrides=overrides), particles=200, device=device, seed=0)
    stages = {s.name: s for s in sim.solver.stages}
    con, mag = stages["contacts"], stages["magnetics"]
    assert con.grid_source is mag.dipoles and con._own_grid is None  # no grid of its own
    assert con.grid is mag.dipoles.grid and mag.dipoles.cell_size > 1.5 * con.cell  # coarser cells
    sim.step(80)
    ws = sim.wp_state

    def lists():
        cnt = con._neighbor_count.numpy()
        nb = con._neighbor.numpy()
        return [sorted(nb[i, : cnt[i]]) for i in range(len(cnt))], con.contact_count.numpy().copy()

    con.build_grid(ws)  # the shared grid over the current positions, as the step's magnetics builds it
    f_sh, t_sh = stage_wrench(sim, "contacts")
    nb_sh, touch_sh = lists()
    con.grid_source, con._own_grid = None, wp.HashGrid(*con.grid_dims, device=sim.device)
    f_own, t_own = stage_wrench(sim, "contacts")
    nb_own, touch_own = lists()
    assert nb_sh == nb_own
    np.testing.assert_array_equal(touch_sh, touch_own)
    assert touch_own.sum() > 20 and max(len(v) for v in nb_own) >= 3  # a pile, not a few pairs
    np.testing.assert_allclose(f_sh, f_own, rtol=1e-5, atol=1e-6 * np.abs(f_own).max())
    np.testing.assert_allclose(t_sh, t_own, rtol=1e-5, atol=1e-6 * np.abs(t_own).max())
