"""The warpmag command line: exit codes, messages, output protection and resume."""

import os
import subprocess
import sys

import h5py
import numpy as np

from warpmag.cli import main
from warpmag.io_h5md import read_trajectory


def _run(args, capsys):
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_scenes_lists_the_builtins(capsys):
    """List the built-in scenes with their particle counts."""
    code, out, _ = _run(["scenes"], capsys)
    assert code == 0 and "bar_magnet" in out and "6,000" in out and "four_wires" in out


def test_unknown_scene_and_device_exit_nonzero(capsys, tmp_path):
    """Exit 2 with a one-line message for an unknown scene or device, without writing anything."""
    code, _, err = _run(["run", "no_such_scene", "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and "no_such_scene" in err and "Traceback" not in err
    code, _, err = _run(["run", "bar_magnet", "--device", "tpu", "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and "device 'tpu'" in err and "cpu" in err
    assert not (tmp_path / "x").exists()


def test_bad_scene_file_exit_nonzero(capsys, tmp_path):
    """Exit 2 naming the file and key for a scene file with a wrong key."""
    p = tmp_path / "s.toml"
    p.write_text("[particles]\ncountt = 3\n")
    code, _, err = _run(["run", str(p), "--device", "cpu", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and str(p) in err and "particles.countt" in err
    code, _, err = _run(["run", "bar_magnet", "-o", "simulation.dt=-1", "--device", "cpu", "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "simulation.dt" in err


def test_existing_run_is_not_overwritten(capsys, tmp_path):
    """Refuse to write over a run already in the output folder, leaving it untouched."""
    out = tmp_path / "o"
    args = ["run", "bar_magnet", "--particles", "20", "--steps", "10", "--frames", "2", "--device", "cpu", "--out", str(out), "--quiet", "-o", "physics.magnetism=false"]
    code, stdout, _ = _run(args, capsys)
    assert code == 0 and "20 particles, 10 steps" in stdout
    before = (out / "trajectory.h5").read_bytes()
    code, _, err = _run(args, capsys)
    assert code == 2 and "already holds a run" in err
    assert (out / "trajectory.h5").read_bytes() == before
    code, _, err = _run(["run", "--resume", "--out", str(tmp_path / "empty"), "--device", "cpu"], capsys)
    assert code == 2 and "no checkpoint" in err


def test_console_script_runs_and_resumes(tmp_path):
    """Run the installed console script for part of a run, resume it, and get every frame."""
    env = dict(os.environ, WARPMAG_QUIET="1")
    exe = [sys.executable, "-m", "warpmag"]
    out = tmp_path / "run"
    common = ["--device", "cpu", "--out", str(out)]
    r = subprocess.run(exe + ["run", "bar_magnet", "--particles", "30", "--steps", "20", "--frames", "4", "-o", "physics.magnetism=false", "-o", "simulation.steps=20"] + common, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(exe + ["run", "--resume"] + common, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    traj = read_trajectory(out / "trajectory.h5")
    assert list(traj["step"]) == [0, 5, 10, 15, 20]
    assert traj["position"].shape == (5, 30, 3) and np.all(np.isfinite(traj["position"]))
    with h5py.File(out / "trajectory.h5") as f:
        assert f["parameters/run"].attrs["particles"] == 30
