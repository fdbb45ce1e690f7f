"""The Python API's names: ``Simulation.state`` is the device State, ``Simulation.snapshot()``
its numpy copies; the Snapshot names read off ``sim.state`` before 0.2 still answer, with a
``DeprecationWarning``, until 0.3."""

from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import warp as wp

import warpmag
from warpmag.state import STATE_DEPRECATION, Snapshot, State

from test_distributed import MPIEXEC, _env, needs_mpi

ARRAYS = ("positions", "orientations", "velocities", "angular_velocities", "moments", "semi_axes")
DEVICE = {"positions": "particle_pos", "orientations": "particle_quat", "velocities": "particle_vel", "angular_velocities": "particle_omega", "moments": "particle_moment"}


@pytest.fixture(scope="module")
def sim():
    """A stepped run whose particles were sorted (memory order is not id order): strewn, then
    numbered in a random order (strewing numbers them along the sort's own curve)."""
    from warpmag.strew import strew

    scene = warpmag.load_scene("bar_magnet", overrides={"simulation.sort_every": 2})
    pos, quat, axes = strew(scene, 60, 3)
    perm = np.random.default_rng(3).permutation(60)
    s = warpmag.Simulation.from_arrays(scene, pos[perm], quat[perm], axes[perm], device="cpu")
    s.step(4)
    ids = s.wp_state.particle_id.numpy()
    assert not np.array_equal(ids, np.arange(len(ids))), "the particles were not reordered"
    return s


def test_state_is_the_device_state(sim):
    st = sim.state
    assert isinstance(st, State)
    assert st is sim.wp_state  # the old name is an alias, no warning
    for name in (*DEVICE.values(), "particle_id", "particle_f", "particle_tau"):
        assert isinstance(getattr(st, name), wp.array), name
    assert st.particle_pos.shape == (60,) and st.particle_pos.dtype == wp.vec3
    assert st.step == 4 and st.time == pytest.approx(4 * sim.scene.simulation.dt)
    with pytest.raises(AttributeError):
        st.no_such_field  # noqa: B018


def test_snapshot_is_the_numpy_copy_in_id_order(sim):
    snap = sim.snapshot()
    assert isinstance(snap, Snapshot)
    assert snap.step == 4 and snap.time == sim.state.time
    old = sim.wp_state.snapshot(sim.model.semi_axes_np)  # what Simulation.state returned before 0.2
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(snap, name), getattr(old, name), err_msg=name)
    ids = sim.wp_state.particle_id.numpy()
    for name, dev in DEVICE.items():
        np.testing.assert_array_equal(getattr(snap, name)[ids], getattr(sim.state, dev).numpy(), err_msg=name)
    np.testing.assert_array_equal(snap.semi_axes, sim.model.semi_axes_np)
    assert snap.stage_arrays == {}
    assert snap.positions is not sim.snapshot().positions  # a fresh copy each call


@pytest.mark.parametrize("name", [*ARRAYS, "stage_arrays"])
def test_snapshot_names_on_state_warn(sim, name):
    want = getattr(sim.snapshot(), name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        got = getattr(sim.state, name)
        assert len(caught) == 1
        got_again = getattr(sim.state, name)
        assert len(caught) == 2  # once per access
    for w in caught:
        assert w.category is DeprecationWarning and str(w.message) == STATE_DEPRECATION
        assert w.filename == __file__  # points at the caller's line
    if name == "stage_arrays":
        assert got == want == {}
    else:
        assert isinstance(got, np.ndarray)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(got_again, want)


def test_step_and_time_do_not_warn(sim):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert sim.state.step == sim.snapshot().step
        assert sim.state.time == sim.snapshot().time
        sim.wp_state.particle_pos  # noqa: B018


def test_old_usage_keeps_working():
    """``st = sim.state; st.positions ...`` as the 0.1 examples wrote it."""
    sim = warpmag.Simulation("bar_magnet", particles=20, device="cpu", seed=1)
    sim.run(3, progress=False)
    with pytest.warns(DeprecationWarning, match=r"Simulation\.snapshot\(\)"):
        st = sim.state
        pos, axes = st.positions, st.semi_axes
    snap = sim.snapshot()
    np.testing.assert_array_equal(pos, snap.positions)
    np.testing.assert_array_equal(axes, snap.semi_axes)
    assert st.step == snap.step == 3


def test_a_state_without_a_simulation_has_no_snapshot_names():
    st = State(3, "cpu")
    with pytest.raises(AttributeError):
        st.positions  # noqa: B018


SCRIPT = """
import warnings
import numpy as np
import warp as wp
wp.config.quiet = True
from warpmag.distributed import DistributedSimulation, world
from warpmag.state import State
comm = world()
sim = DistributedSimulation("bar_magnet", particles=40, device="cpu", seed=2, comm=comm)
sim.step(2)
assert isinstance(sim.state, State) and sim.state is sim.wp_state
assert sim.state.particle_count < 40 or comm.Get_size() == 1  # this rank's particles only
snap = sim.snapshot()  # collective: the whole state on every rank
assert snap.positions.shape == (40, 3) and snap.step == 2
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    pos = sim.state.positions  # collective too, as before 0.2
assert len(caught) == 1 and caught[0].category is DeprecationWarning
np.testing.assert_array_equal(pos, snap.positions)
if comm.Get_rank() == 0:
    print("ok", comm.Get_size())
"""


@needs_mpi
def test_distributed_state_and_snapshot(tmp_path):
    script = tmp_path / "api.py"
    script.write_text(SCRIPT)
    r = subprocess.run([MPIEXEC, "-n", "2", sys.executable, str(script)], capture_output=True, text=True, timeout=600, env=_env(), cwd=Path(__file__).parent.parent)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert "ok 2" in r.stdout
