"""The charge-pair close-range model inside the simulation's magnetics stage."""

import numpy as np
import pytest

import warpmag
from warpmag.reference.magnets import charge_pair_field_np, charge_pair_force_torque_np, charge_pair_offset_np
from warpmag.scene import parse_scene

MU0 = 4e-7 * np.pi
# float32 positions and moments, float32 pair terms formed without cancellation (the pair force in
# float64 beyond 25 charge half-lengths; kernels/dipole_charges.py, measured max 1.4e-5 per pair):
# relative agreement with the float64 numpy model to a few float32 ulps of the inputs
RTOL = 2e-5

TEXT = """
[simulation]
dt = 1e-6
[plate]
size = [0.05, 0.05]
[particles]
count = 0
magnetization = "soft"
[[particles.shapes]]
a = 0.5e-3
b = 0.1e-3
c = 0.08e-3
[physics]
gravity = false
plate = false
drag = false
contacts = false
[magnetics]
close_range = "charges"
sweeps = {sweeps}
relaxation = 1.0
cell_size = 0.004
[[sources]]
type = "uniform"
B = [0.01, 0.004, 0.002]
"""


def _pair_sim(device, sweeps=3):
    scene = parse_scene(TEXT.format(sweeps=sweeps))
    rng = np.random.default_rng(5)
    q = rng.normal(size=(2, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    axes = np.array([[0.5e-3, 0.1e-3, 0.08e-3], [0.4e-3, 0.12e-3, 0.07e-3]])
    pos = np.array([[0.0, 0.0, 0.0], [0.6e-3, 0.35e-3, 0.1e-3]])
    return warpmag.Simulation.from_arrays(scene, pos, q, axes, device=device)


def _eval(sim):
    st = sim.wp_state
    st.particle_f.zero_()
    st.particle_tau.zero_()
    stage = next(s for s in sim.solver.stages if s.name == "magnetics")
    stage.eval(sim.model, st)
    return st.particle_f.numpy().astype(np.float64), st.particle_tau.numpy().astype(np.float64), st.particle_moment.numpy().astype(np.float64)


def test_charge_model_forces_match_float64_reference(device):
    """Compute the pair's force and torque by the stage and by the float64 numpy charge model."""
    sim = _pair_sim(device)
    f, t, m = _eval(sim)
    st = sim.snapshot()
    pos, q, axes = st.positions.astype(np.float64), st.orientations.astype(np.float64), st.semi_axes
    d = np.array([charge_pair_offset_np(m[k], q[k], axes[k]) for k in range(2)])
    r = pos[0] - pos[1]
    f0, t0 = charge_pair_force_torque_np(r, m[0], d[0], m[1], d[1])
    b_ext = np.array([0.01, 0.004, 0.002])
    t0 = t0 + np.cross(m[0], b_ext)  # uniform field: torque only
    np.testing.assert_allclose(f[0], f0, rtol=RTOL, atol=RTOL * np.abs(f0).max())
    np.testing.assert_allclose(t[0], t0, rtol=RTOL, atol=RTOL * np.abs(t0).max())
    # Newton's third law and the angular momentum balance of the pair (about the origin)
    np.testing.assert_allclose(f[0], -f[1], rtol=0, atol=RTOL * np.abs(f0).max())
    total = t[0] + t[1] - np.cross(m[0], b_ext) - np.cross(m[1], b_ext) + np.cross(pos[0], f[0]) + np.cross(pos[1], f[1])
    assert np.linalg.norm(total) < 1e-4 * np.linalg.norm(t0 - np.cross(m[0], b_ext)) + 1e-30


def test_charge_model_sweeps_use_the_charge_field(device):
    """Converge the coupled magnetization with the charge-pair field of the partner (float64 fixed point)."""
    from warpmag.kernels.magnetic_forces import MU_0  # noqa: F401  (the stage's constant)
    from warpmag.particles import demag_factors

    sim = _pair_sim(device, sweeps=8)
    _, _, m = _eval(sim)
    st = sim.snapshot()
    pos, q, axes = st.positions.astype(np.float64), st.orientations.astype(np.float64), st.semi_axes
    b_ext = np.array([0.01, 0.004, 0.002])
    nd = demag_factors(axes)
    vol = 4 / 3 * np.pi * np.prod(axes, axis=1)
    from warpmag.strew import quat_rotate_np

    def soft(h, k):
        qi = q[k]
        hb = quat_rotate_np((qi * [-1, -1, -1, 1])[None], h[None])[0]
        mb = hb / (nd[k] + 1.0 / 1000.0)
        return vol[k] * quat_rotate_np(qi[None], mb[None])[0]

    mm = np.zeros((2, 3))
    for _ in range(60):  # Jacobi to convergence in float64 (below saturation here)
        d = [charge_pair_offset_np(mm[k], q[k], axes[k]) if np.any(mm[k]) else np.zeros(3) for k in range(2)]
        new = np.zeros_like(mm)
        for k in range(2):
            o = 1 - k
            b = b_ext + (charge_pair_field_np(mm[o], d[o], pos[k] - pos[o]) if np.any(mm[o]) else 0.0)
            new[k] = soft(b / MU0, k)
        mm = new
    assert np.linalg.norm(mm[0] - soft(b_ext / MU0, 0)) > 1e-3 * np.linalg.norm(mm[0])  # coupling matters
    np.testing.assert_allclose(m, mm, rtol=1e-4, atol=1e-4 * np.abs(mm).max())


@pytest.mark.parametrize("model", ["point", "charges"])
def test_touching_side_by_side_needles_force_is_bounded(device, model):
    """Side by side at contact, the charge model's force is far below the point dipole's (1/r^4) value."""
    text = TEXT.format(sweeps=1).replace('close_range = "charges"', f'close_range = "{model}"\nsoftening = false')
    scene = parse_scene(text)
    axes = np.array([[0.5e-3, 0.1e-3, 0.1e-3]] * 2)
    q = np.array([[0, 0, 0, 1.0]] * 2)
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.2e-3, 0.0]])  # touching side by side
    sim = warpmag.Simulation.from_arrays(scene, pos, q, axes, device=device)
    st = sim.wp_state
    m = np.array([[1e-6, 0, 0]] * 2)
    st.particle_moment.assign(m.astype(np.float32))
    stage = next(s for s in sim.solver.stages if s.name == "magnetics")
    stage.update_every = 10**9  # keep the given moments (resolved from the scene when the stage was built)
    stage._calls = 1
    st.particle_f.zero_()
    stage.eval(sim.model, st)
    f = np.linalg.norm(st.particle_f.numpy()[0])
    point = 3 * 1e-7 * 1e-12 / (0.2e-3) ** 4  # parallel side by side: 3 k m^2 / r^4 (repulsive)
    if model == "point":
        np.testing.assert_allclose(f, point, rtol=1e-3)
    else:
        # charges at +-l (l^2 = 3/5 (a^2 - b^2) for this spheroid) are far apart compared to r:
        # measured ~1/20 of the point force; the true force (docs/design/close_range.md) is ~1/26
        assert f < 0.1 * point


def test_dense_patch_at_a_pole_ejects_no_filing(device):
    """400 filings strewn densely over the bar magnet's pole: none is shot off (smeared charges).

    With point charges, charges sitting near the surface of touching filings met within
    micrometres and the near-singular attraction overpowered the contact: filings left at up to
    7e3 m/s and 60 of 400 ended off the plate (measured). Falling and snapping into chains gives
    at most ~2 m/s here.
    """
    import warpmag

    scene = warpmag.load_scene("bar_magnet", overrides={"strew.x": [0.024, 0.036], "strew.y": [-0.006, 0.006]})
    sim = warpmag.Simulation(scene, particles=400, device=device, seed=0)
    vmax = 0.0
    for _ in range(100):
        sim.step(20)
        vmax = max(vmax, float(np.linalg.norm(sim.wp_state.particle_vel.numpy(), axis=1).max()))
    fid = sim.fidelity()
    assert vmax < 5.0, vmax
    assert fid.off_plate == 0 and fid.below_plate == 0 and fid.nonfinite == 0
