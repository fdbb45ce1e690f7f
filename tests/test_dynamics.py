"""Rigid-body dynamics: free fall, resting on the plate, free rotation of an asymmetric top."""

import numpy as np
import pytest

import warpmag
from warpmag.model import ellipsoid_mass_properties
from warpmag.strew import quat_rotate_np

from helpers import make_scene

AXES = np.array([0.5e-3, 0.2e-3, 0.1e-3])


def _quat_axis_down(k: int) -> np.ndarray:
    """Orientation (x, y, z, w) that points body axis k along world z."""
    s = np.sqrt(0.5)
    return [np.array([0.0, -s, 0.0, s]), np.array([s, 0.0, 0.0, s]), np.array([0.0, 0.0, 0.0, 1.0])][k]


def test_free_fall_matches_symplectic_euler(device):
    """Fall freely: z_n = z_0 + v0 n dt + g dt^2 n (n + 1) / 2 exactly for symplectic Euler."""
    scene = make_scene(dt=1e-4, plate=False)
    sim = warpmag.Simulation.from_arrays(scene, [[0.0, 0.0, 0.1]], [[0, 0, 0, 1]], [AXES], device=device, velocities=[[0.01, 0.0, 0.2]])
    n = 500
    sim.step(n)
    st = sim.snapshot()
    dt, g = 1e-4, -9.81
    z_ref = 0.1 + 0.2 * n * dt + g * dt * dt * n * (n + 1) / 2
    x_ref = 0.01 * n * dt
    # float32 positions: n additions of ~1e-5 m increments accumulate <= n ulp(0.1) ~ 4e-6 m
    np.testing.assert_allclose(st.positions[0], [x_ref, 0.0, z_ref], rtol=0, atol=5e-6)
    np.testing.assert_allclose(st.velocities[0], [0.01, 0.0, 0.2 + g * n * dt], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("axis_down", [0, 1, 2])
def test_ellipsoid_comes_to_rest_on_plate(device, axis_down):
    """Drop an ellipsoid with each of its axes down; it rests at a_k minus the Hertz overlap."""
    scene = make_scene(dt=5e-6, lin=200.0, ang=200.0, drag=True)
    q = _quat_axis_down(axis_down)
    # check the orientation really points axis k along z
    ek = np.eye(3)[axis_down]
    assert abs(abs(quat_rotate_np(q[None], ek[None])[0, 2]) - 1.0) < 1e-12
    h = AXES[axis_down]
    sim = warpmag.Simulation.from_arrays(scene, [[0.001, -0.002, h + 50e-6]], [q], [AXES], device=device)
    sim.step(5000)
    z_before = float(sim.snapshot().positions[0, 2])
    sim.step(1000)
    st = sim.snapshot()
    # analytic rest overlap: m g = 4/3 E* sqrt(R) delta^(3/2), R = Gaussian curvature radius at the pole
    _, mass, _ = ellipsoid_mass_properties(AXES[None], scene.particles.density)
    e_star = scene.contact.youngs_modulus / (2 * (1 - scene.contact.poisson_ratio**2))
    others = np.delete(AXES, axis_down)
    r_pole = others[0] * others[1] / h
    delta = (mass[0] * 9.81 / (4.0 / 3.0 * e_star * np.sqrt(r_pole))) ** (2.0 / 3.0)
    z = float(st.positions[0, 2])
    # 5% of the overlap: the float32 height near 1e-4 m resolves 1e-11 m, far below delta ~ 1e-8 m
    assert abs(z - (h - delta)) < 0.05 * delta, (z, h - delta, delta)
    # at rest: the centre no longer moves (two float32 ulps over the last 1000 steps). The stored
    # velocity can stay at a few um/s, because at rest v dt is below half an ulp of z, so the
    # quantised height cannot relax the last force residual; it moves nothing.
    assert abs(z - z_before) <= 2 * np.spacing(np.float32(z)), (z, z_before)
    assert np.linalg.norm(st.velocities[0]) < 1e-5
    # the orientation did not change (axis still down) and the quaternion is unit
    assert abs(np.linalg.norm(st.orientations[0]) - 1.0) < 1e-6
    assert abs(abs(quat_rotate_np(st.orientations[0][None].astype(np.float64), ek[None])[0, 2]) - 1.0) < 1e-5


def test_free_asymmetric_top_conserves_energy_and_momentum(device):
    """Spin an asymmetric top for 1e4 steps: energy and world angular momentum conserved to 1e-5."""
    scene = make_scene(dt=1e-4, gravity=False, plate=False)
    axes = np.array([3e-3, 2e-3, 1e-3])
    rng = np.random.default_rng(7)
    q0 = rng.normal(size=4)
    q0 /= np.linalg.norm(q0)
    _, mass, inertia = ellipsoid_mass_properties(axes[None], scene.particles.density)
    inertia = inertia[0]
    w_body = np.array([8.0, 1.5, 2.0])  # near the minor-inertia axis: stable, but all three terms matter
    w_world = quat_rotate_np(q0[None], w_body[None])[0]
    sim = warpmag.Simulation.from_arrays(scene, [[0, 0, 0]], [q0], [axes], device=device, angular_velocities=[w_world])

    def invariants():
        st = sim.snapshot()
        q = st.orientations[0].astype(np.float64)
        w = st.angular_velocities[0].astype(np.float64)
        wb = quat_rotate_np((q * [-1, -1, -1, 1])[None], w[None])[0]
        energy = 0.5 * np.dot(inertia * wb, wb)
        l_world = quat_rotate_np(q[None], (inertia * wb)[None])[0]
        return energy, l_world, np.linalg.norm(q)

    e0, l0, _ = invariants()
    worst_e = worst_l = worst_q = 0.0
    for _ in range(20):
        sim.step(500)
        e, l, qn = invariants()
        worst_e = max(worst_e, abs(e - e0) / e0)
        worst_l = max(worst_l, np.linalg.norm(l - l0) / np.linalg.norm(l0))
        worst_q = max(worst_q, abs(qn - 1.0))
    # the body really tumbled (angular velocity in the world frame is not constant)
    assert np.linalg.norm(sim.snapshot().angular_velocities[0] - w_world) > 0.1 * np.linalg.norm(w_world)
    assert worst_e < 1e-5, worst_e
    assert worst_l < 1e-5, worst_l
    assert worst_q < 1e-6, worst_q


def test_torque_free_symmetric_top_precesses_at_analytic_rate(device):
    """Spin a prolate spheroid off-axis: body-frame omega precesses at (I1 - I3)/I1 * w3 about the symmetry axis."""
    scene = make_scene(dt=2e-5, gravity=False, plate=False)
    axes = np.array([2e-3, 1e-3, 1e-3])  # symmetric about body x
    _, _, inertia = ellipsoid_mass_properties(axes[None], scene.particles.density)
    i_sym, i_perp = inertia[0, 0], inertia[0, 1]
    w_body = np.array([20.0, 3.0, 0.0])
    sim = warpmag.Simulation.from_arrays(scene, [[0, 0, 0]], [[0, 0, 0, 1]], [axes], device=device, angular_velocities=[w_body])
    n = 2000
    sim.step(n)
    st = sim.snapshot()
    q = st.orientations[0].astype(np.float64)
    wb = quat_rotate_np((q * [-1, -1, -1, 1])[None], st.angular_velocities[0][None].astype(np.float64))[0]
    # Euler's equations: the transverse body components rotate at Omega = (I_sym - I_perp)/I_perp * w_sym
    omega_p = (i_sym - i_perp) / i_perp * w_body[0]
    angle = np.arctan2(wb[2], wb[1])
    expected = np.angle(np.exp(1j * omega_p * n * 2e-5))
    # splitting error O((w dt)^2) per unit time: a few 1e-4 rad over this run
    assert abs(np.angle(np.exp(1j * (angle - expected)))) < 2e-3, (angle, expected)
    assert abs(wb[0] - w_body[0]) < 1e-4 * w_body[0]
