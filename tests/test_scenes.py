"""Every built-in scene runs to its end (its full step count) at a reduced particle count."""

import numpy as np
import pytest

import warpmag
from warpmag import scenes

PARTICLES = 40


@pytest.mark.parametrize("name", scenes.scene_names())
def test_scene_runs_to_its_end(device, name):
    """Run the scene's full step count with 40 filings: finite, none under the plate, aligned better than at the start."""
    scene = warpmag.load_scene(name)
    sim = warpmag.Simulation(scene, particles=PARTICLES, device=device, seed=1)
    start = sim.fidelity()
    total = scene.simulation.steps
    sim.run(progress=False, stop_at=int(0.9 * total))  # the scene's own step count, no output
    late = sim.fidelity()
    sim.run(progress=False)
    assert sim.wp_state.step == total
    st = sim.snapshot()
    for arr in (st.positions, st.orientations, st.velocities, st.angular_velocities, st.moments):
        assert np.all(np.isfinite(arr))
    end = sim.fidelity()
    assert end.below_plate == 0 and end.nonfinite == 0
    assert end.on_plate + end.above_plate + end.off_plate == PARTICLES
    # the filings turned toward the field: the median angle fell well below its random start (~60 deg)
    assert start.median_angle_deg > 40.0
    assert end.median_angle_deg < 0.5 * start.median_angle_deg, (start.median_angle_deg, end.median_angle_deg)
    # and the picture has settled: over the last tenth of the run the median angle moves < 2 deg
    # (filings where the field gradient's pull beats friction, near a pole or a wire, may still
    # slide toward it at the drag-limited speed, as real ones do, but stay aligned while they do)
    assert abs(end.median_angle_deg - late.median_angle_deg) < 2.0, (late.median_angle_deg, end.median_angle_deg)
