"""Time-dependent sources (``keyframes``), the Control that carries them, and the stage table.

Keyframes are interpolated on the device from the state's step counter ``state.clock``
(``kernels.fields.animate_source_records``); the reference is a float64 interpolation on the
host (``np.interp`` of the keyed values, the sources rebuilt from them).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import warp as wp

import warpmag
from warpmag.control import Control
from warpmag.fields import SOURCE_STRIDE
from warpmag.scene import SceneError, parse_scene

# the device interpolates each record in float64 and rounds it to float32 once; the host rounds
# its own float64 record once: they can differ by the last float32 bit
RECORD_RTOL = 2.0e-7
# float32 field formulas against the float64 host ones, 5 mm and more from the magnet
FIELD_RTOL = 1.0e-4

DT = 1.0e-3
SCENE = """
[simulation]
dt = 1.0e-3

[[sources]]
type = "cuboid"
center = [-0.01, 0.0, -0.01]
dimensions = [0.02, 0.01, 0.01]
polarization = [0.4, 0.0, 0.0]
keyframes = [
    { t = 0.002, center = [-0.01, 0.0, -0.01], polarization = [0.4, 0.0, 0.0] },
    { t = 0.005, center = [0.02, 0.005, -0.012], polarization = [0.4, 0.1, 0.0] },
    { t = 0.0065, center = [0.03, -0.004, -0.01], polarization = [-0.2, 0.0, 0.1] },
]

[[sources]]
type = "loop"
center = [0.0, 0.0, -0.02]
normal = [0.0, 0.0, 1.0]
radius = 0.01
current = 3.0

[[sources]]
type = "solenoid"
center = [0.0, 0.03, -0.01]
axis = [1.0, 0.0, 0.0]
radius = 0.008
length = 0.03
turns = 100
current = 2.0
keyframes = [{ t = 0.0, current = 2.0 }, { t = 0.004, current = -2.0 }]
"""


def _scene(text=SCENE):
    return parse_scene(text)


def _host_reference(t: float) -> dict:
    """The keyed values at ``t`` by np.interp over the keyframes written above (float64)."""
    tc = [0.002, 0.005, 0.0065]
    centers = np.array([[-0.01, 0.0, -0.01], [0.02, 0.005, -0.012], [0.03, -0.004, -0.01]])
    pols = np.array([[0.4, 0.0, 0.0], [0.4, 0.1, 0.0], [-0.2, 0.0, 0.1]])
    return {
        "center": np.array([np.interp(t, tc, centers[:, k]) for k in range(3)]),
        "polarization": np.array([np.interp(t, tc, pols[:, k]) for k in range(3)]),
        "current": float(np.interp(t, [0.0, 0.004], [2.0, -2.0])),
    }


@pytest.mark.parametrize("step", [0, 1, 2, 3, 4, 5, 6, 7, 9])
def test_device_keyframes_equal_host_interpolation(device, step):
    """At steps before, on, between and after the keyframes the device records are the host's
    float64 interpolation, rounded to float32; the static source's record is untouched."""
    scene = _scene()
    sup = scene.field
    field = sup.to_device(device)
    control = Control(field, DT)
    assert control.time_dependent and field.keyframes.source_count == 2
    static_kinds, static_data = sup.pack()
    clock = wp.array([step], dtype=wp.int32, device=device)
    control.apply_field(clock)
    data = field.source_data.numpy().reshape(-1, SOURCE_STRIDE)
    t = step * DT
    ref = _host_reference(t)
    host = sup.at_time(t)
    cub, loop, sol = host.sources()
    np.testing.assert_allclose(cub.center, ref["center"], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(cub.polarization, ref["polarization"], rtol=1e-12, atol=1e-15)
    assert sol.current == pytest.approx(ref["current"], rel=1e-12, abs=1e-15)
    _, host_data = host.pack()
    host_data = host_data.reshape(-1, SOURCE_STRIDE)
    np.testing.assert_allclose(data, host_data, rtol=RECORD_RTOL, atol=1e-12)
    # the cuboid's centre and polarization slots (record_layout: center, rotation, half, polarization)
    np.testing.assert_allclose(data[0, 0:3], ref["center"], rtol=RECORD_RTOL, atol=1e-9)
    np.testing.assert_allclose(data[0, 10:13], ref["polarization"], rtol=RECORD_RTOL, atol=1e-9)
    # the loop has no keyframes: its record is the static pack's, bit for bit
    assert np.array_equal(data[1], static_data.reshape(-1, SOURCE_STRIDE)[1])
    # and the field of the rewritten records is the host field at time t
    pts = np.array([[0.0, 0.0, 0.0], [0.01, 0.01, 0.002], [-0.02, 0.02, 0.001]])
    b_dev, _ = field.evaluate(pts)
    b_host = host.field(pts)
    np.testing.assert_allclose(b_dev, b_host, rtol=FIELD_RTOL, atol=FIELD_RTOL * np.abs(b_host).max())


def test_keyframes_hold_outside_their_times():
    """Before the first keyframe the first one's values, after the last the last's."""
    sup = _scene().field
    cub = sup.tracks[0]
    np.testing.assert_array_equal(cub.values_at(0.0)["center"], [-0.01, 0.0, -0.01])
    np.testing.assert_array_equal(cub.values_at(1.0)["center"], [0.03, -0.004, -0.01])
    assert sup.tracks[2].values_at(0.002)["current"] == pytest.approx(0.0, abs=1e-12)


def test_magnet_drawn_moves_the_field_as_scheduled(device):
    """A small run of magnet_drawn: the field at the filings is that of the magnet at its
    keyframed position at two times (at rest at its start, then halfway), and they differ."""
    scene = warpmag.load_scene("magnet_drawn")
    sim = warpmag.Simulation(scene, particles=12, device=device, seed=3)
    mag = next(s for s in sim.solver.stages if s.name == "magnetics")
    assert sim.solver.control.time_dependent
    dt = scene.simulation.dt
    track = scene.field.tracks[0]
    t_start, t_end = track.times
    seen = []
    for stop in (int(round(t_start / dt)) - 200, int(round(0.5 * (t_start + t_end) / dt))):
        sim.step(stop - sim.wp_state.step)
        assert sim.wp_state.step == stop
        assert int(sim.wp_state.clock.numpy()[0]) == stop  # the device counter followed the steps
        # b_ext was evaluated in the last step, at clock = stop - 1
        t = (stop - 1) * dt
        pos = sim.wp_state.particle_pos.numpy().astype(np.float64)
        b_dev = mag.b_ext.numpy().astype(np.float64)
        b_host = scene.field.at_time(t).field(pos)
        scale = np.linalg.norm(b_host, axis=1).max()
        np.testing.assert_allclose(b_dev, b_host, rtol=FIELD_RTOL, atol=FIELD_RTOL * scale)
        seen.append((t, pos, b_dev))
    (t0, pos0, b0), (t1, pos1, b1) = seen
    center0 = scene.field.at_time(t0).sources()[0].center
    center1 = scene.field.at_time(t1).sources()[0].center
    np.testing.assert_allclose(center0, track.values["center"][0], atol=1e-15)
    c_a, c_b = track.values["center"]
    np.testing.assert_allclose(center1, c_a + (t1 - t_start) / (t_end - t_start) * (c_b - c_a), atol=1e-15)
    assert 0.009 < center1[0] - center0[0] < 0.011  # halfway along its 20 mm
    # halfway, the field at the filings is not the field of the magnet where it started
    b_unmoved = scene.field.at_time(t0).field(pos1)
    moved = np.linalg.norm(b1 - b_unmoved, axis=1) / np.linalg.norm(b_unmoved, axis=1)
    assert np.median(moved) > 0.05, moved


def test_scene_without_keyframes_has_a_static_control(device):
    """No keyframes, no tapping: no keyframe arrays, no clock kernel (the device counter stays)."""
    scene = warpmag.load_scene("bar_magnet", overrides={"strew.x": [-0.033, -0.027], "strew.y": [-0.003, 0.003]})
    sim = warpmag.Simulation(scene, particles=6, device=device, seed=0)
    assert sim.solver.control.field.keyframes is None and not sim.solver.control.time_dependent
    assert not sim.solver.uses_clock
    sim.step(5)
    assert sim.wp_state.step == 5 and int(sim.wp_state.clock.numpy()[0]) == 0


def test_tapping_advances_the_clock(device):
    """The plate reads the clock when it taps: the solver then advances it once per step."""
    scene = warpmag.load_scene("bar_magnet", overrides={"strew.x": [-0.033, -0.027], "strew.y": [-0.003, 0.003], "tapping.amplitude": 1e-6})
    sim = warpmag.Simulation(scene, particles=6, device=device, seed=0)
    assert sim.solver.uses_clock
    sim.step(4)
    assert int(sim.wp_state.clock.numpy()[0]) == 4


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------

BASE = """
[[sources]]
type = "cuboid"
center = [0.0, 0.0, -0.01]
dimensions = [0.02, 0.01, 0.01]
polarization = [0.4, 0.0, 0.0]
keyframes = KF
"""


def _error(kf: str, text: str = BASE) -> str:
    with pytest.raises(SceneError) as exc:
        parse_scene(text.replace("KF", kf), path="kf.toml")
    return str(exc.value)


def test_keyframe_times_out_of_order():
    msg = _error("[{t = 0.02, center = [0.0, 0.0, -0.01]}, {t = 0.01, center = [0.01, 0.0, -0.01]}]")
    assert "1 error" in msg and "sources[0].keyframes" in msg
    assert "keyframes[1].t = 0.01 is not after keyframes[0].t = 0.02" in msg


def test_keyframe_unknown_key():
    msg = _error("[{t = 0.0, center = [0.0, 0.0, -0.01]}, {t = 0.01, dimensions = [0.01, 0.01, 0.01]}]")
    assert "1 error" in msg
    assert "sources[0].keyframes[1].dimensions': unknown key; allowed keys here: t, center, polarization" in msg


def test_keyframe_wrong_length():
    msg = _error("[{t = 0.0, center = [0.0, 0.0, -0.01]}, {t = 0.01, center = [0.01, 0.0, -0.01, 1.0]}]")
    assert "1 error" in msg and "sources[0].keyframes[1].center" in msg and "at most 3 items" in msg


@pytest.mark.parametrize(
    "kf, expected",
    [
        ("[{t = 0.0, center = [0.0, 0.0, -0.01]}]", "give at least two keyframes (got 1)"),
        ("[{t = 0.0}, {t = 0.01}]", "keyframes[0] gives no key to change besides t; allowed keys: center, polarization"),
        ("[{t = 0.0, center = [0.0, 0.0, -0.01]}, {t = 0.01, polarization = [0.1, 0.0, 0.0]}]", "keyframes[0] gives center, keyframes[1] gives polarization"),
        ("[{t = -0.01, center = [0.0, 0.0, -0.01]}, {t = 0.01, center = [0.0, 0.0, -0.01]}]", "sources[0].keyframes[0].t"),
    ],
)
def test_keyframe_other_errors(kf, expected):
    msg = _error(kf)
    assert "1 error" in msg and expected in msg, msg


def test_wire_keyframes_change_only_the_current():
    """A wire is also a capsule collider: its ends are not keyframed, its current is."""
    text = """
[[sources]]
type = "wire"
start = [0.0, 0.0, -0.05]
end = [0.0, 0.0, 0.05]
current = 5.0
keyframes = KF
"""
    ok = parse_scene(text.replace("KF", "[{t = 0.0, current = 5.0}, {t = 0.01, current = -5.0}]"))
    assert ok.field.tracks[0].keys == ("current",)
    msg = _error("[{t = 0.0, start = [0.0, 0.0, -0.05]}, {t = 0.01, start = [0.01, 0.0, -0.05]}]", text)
    assert "keyframes[0].start': unknown key; allowed keys here: t, current" in msg


# --------------------------------------------------------------------------------------------
# stages
# --------------------------------------------------------------------------------------------


def test_stages_follow_the_table_and_the_protocol(device):
    from warpmag.stages import STAGES, Stage, build_stages

    scene = warpmag.load_scene("four_wires", overrides={"strew.x": [-0.0215, -0.0185], "strew.y": [-0.0215, -0.0185]})
    sim = warpmag.Simulation(scene, particles=4, device=device, seed=0)
    names = [s.name for s in sim.solver.stages]
    assert names == [n for n, _ in STAGES if n in names] == ["magnetics", "contacts", "colliders", "plate"]
    for s in sim.solver.stages:
        assert isinstance(s, Stage), s.name
    # a builder that leaves its stage out
    table = [(n, (lambda m, c: None) if n == "contacts" else b) for n, b in STAGES]
    assert [s.name for s in build_stages(sim.model, sim.solver.control, table)] == ["magnetics", "colliders", "plate"]
    off = warpmag.load_scene("four_wires", overrides={"physics.plate": False, "physics.magnetism": False})
    sim_off = warpmag.Simulation(off, particles=4, device=device, seed=0)
    assert [s.name for s in sim_off.solver.stages] == ["contacts", "colliders"]


def test_step_reads_no_scene(device):
    """Everything the stages read of the scene was resolved when they were built: a step runs
    on a model whose scene is gone and gives the same state as with it."""
    over = {"strew.x": [-0.033, -0.027], "strew.y": [-0.003, 0.003], "strew.height": [0.03e-3, 0.3e-3], "tapping.amplitude": 1e-6}
    scene = warpmag.load_scene("bar_magnet", overrides={**over, "contact.mass_scaling": True})
    runs = []
    for drop in (False, True):
        sim = warpmag.Simulation(scene, particles=8, device=device, seed=0)
        solver = sim.solver
        solver.check_capacity(sim.wp_state)
        if drop:
            solver.model = dataclasses.replace(solver.model, scene=None)
        for _ in range(3):
            solver.step(sim.wp_state)
        runs.append(sim.wp_state.particle_pos.numpy().copy())
    assert np.array_equal(runs[0], runs[1])


def test_old_import_paths():
    from warpmag import solver, stages
    from warpmag.stages import contacts, magnetics, mass_scaling, plate

    assert solver.PlateStage is plate.PlateStage is stages.PlateStage
    assert solver.MassScaling is mass_scaling.MassScaling
    assert stages.ContactStage is contacts.ContactStage and stages.MagneticStage is magnetics.MagneticStage
