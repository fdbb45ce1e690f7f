"""Tapping: the plate vibrates vertically; a resting filing follows it or leaves it at A w^2 = g."""

import numpy as np
import pytest

import warpmag
from helpers import make_scene

AXES = np.array([0.5e-3, 0.2e-3, 0.1e-3])


def _sim(device, accel_over_g, freq=40.0):
    w = 2 * np.pi * freq
    amp = accel_over_g * 9.81 / w**2
    scene = make_scene(dt=5e-6, lin=0.0, ang=200.0, drag=True, extra=f"\n[tapping]\namplitude = {amp!r}\nfrequency = {freq!r}\nstart = 0.0\n")
    # at rest on the plate (c down) before the vibration's first cycle
    return warpmag.Simulation.from_arrays(scene, [[0.0, 0.0, AXES[2] - 1.5e-8]], [[0, 0, 0, 1]], [AXES], device=device), amp, w


@pytest.mark.parametrize("accel_over_g", [0.5, 3.0])
def test_filing_follows_or_leaves_a_vibrating_plate(device, accel_over_g):
    """Keep contact below A w^2 = g (the plate never pulls away faster than gravity) and jump above it."""
    sim, amp, w = _sim(device, accel_over_g)
    gaps = []
    dt = 5e-6
    for _ in range(250):  # 250 x 20 steps = 25 ms: one cycle at 40 Hz
        sim.step(20)
        st = sim.snapshot()
        t = st.step * dt
        z_plate = amp * (1.0 - np.cos(w * t))
        gaps.append(float(st.positions[0, 2]) - AXES[2] - z_plate)
    gaps = np.array(gaps)
    if accel_over_g < 1.0:
        # in contact throughout: the gap stays within the Hertz overlap scale (~1e-8 m)
        assert np.all(np.abs(gaps) < 2e-7), gaps.max()
        # and the filing really moved with the plate (amplitude >> overlap)
        assert amp > 1e-5
    else:
        # thrown: free flight above the plate by far more than the contact overlap
        assert gaps.max() > 0.05 * amp, (gaps.max(), amp)


def test_no_tapping_costs_nothing(device):
    """Leave the device clock alone and the plate still when the amplitude is zero."""
    sim = warpmag.Simulation.from_arrays(make_scene(), [[0.0, 0.0, 1e-3]], [[0, 0, 0, 1]], [AXES], device=device)
    plate = next(s for s in sim.solver.stages if s.name == "plate")
    assert plate.tapping is False
    sim.step(3)
    assert int(sim.wp_state.clock.numpy()[0]) == 0  # the device clock is not even advanced


def test_tapping_clock_survives_resume(device, tmp_path):
    """Resume a tapped run: the plate's phase continues, so the trajectory equals the uninterrupted one."""
    sim, amp, _ = _sim(device, 3.0)
    scene = sim.scene
    a = warpmag.Simulation.from_arrays(scene, [[0.0, 0.0, AXES[2]]], [[0, 0, 0, 1]], [AXES], device=device)
    a.run(steps=400, progress=False, out_dir=tmp_path / "a", frames=4)
    b = warpmag.Simulation.from_arrays(scene, [[0.0, 0.0, AXES[2]]], [[0, 0, 0, 1]], [AXES], device=device)
    b.run(steps=400, progress=False, out_dir=tmp_path / "b", frames=4, stop_at=200)
    c = warpmag.Simulation.resume(tmp_path / "b", device=device)
    c.run(progress=False, out_dir=tmp_path / "b")
    np.testing.assert_array_equal(a.snapshot().positions, c.snapshot().positions)
