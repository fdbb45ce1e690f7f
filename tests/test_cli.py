"""The warpmag command line: exit codes, messages, output protection and resume."""

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np

from warpmag.cli import main
from warpmag.io.h5md import read_trajectory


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


# --- faults and bad input (issue 23): one message, exit 2, nothing left half-written -----------

SMALL = ["--particles", "20", "--steps", "12", "--frames", "3", "--device", "cpu", "--quiet", "-o", "physics.magnetism=false"]


def _small_run(capsys, out, *extra):
    code, stdout, err = _run(["run", "bar_magnet", *SMALL, "--out", str(out), "--no-render", "--no-usd", *extra], capsys)
    assert code == 0, err
    return stdout


def _stopped_run(out, stop_at=8):
    """The run of _small_run (with a checkpoint every frame) stopped at ``stop_at``, as a crash would."""
    import warpmag

    scene = warpmag.load_scene("bar_magnet", overrides={"physics.magnetism": False, "output.checkpoint_every": 1})
    warpmag.Simulation(scene, particles=20, device="cpu").run(steps=12, progress=False, out_dir=out, frames=3, stop_at=stop_at)


def test_zero_particles_is_refused_before_anything_is_written(capsys, tmp_path):
    """--particles 0 and particles.count = 0: one message naming the value, exit 2, no folder."""
    out = tmp_path / "x"
    code, _, err = _run(["run", "bar_magnet", "--particles", "0", "--steps", "10", "--out", str(out), "--device", "cpu"], capsys)
    assert code == 2 and "--particles 0" in err and "1 or more" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    code, _, err = _run(["run", "bar_magnet", "-o", "particles.count=0", "--steps", "10", "--out", str(out), "--device", "cpu"], capsys)
    assert code == 2 and "particles.count = 0" in err
    assert not out.exists()


def test_a_run_too_large_for_memory_is_refused_with_the_estimate(capsys, tmp_path):
    """-o particles.count=1e9 on the CPU: refused before strewing, naming the estimate and what the
    machine has; --dry-run prints the estimate's parts (exit 0 when it fits, 2 when it does not)."""
    out = tmp_path / "big"
    code, _, err = _run(["run", "bar_magnet", "-o", "particles.count=1e9", "--steps", "10", "--out", str(out), "--device", "cpu"], capsys)
    assert code == 2 and "1,000,000,000 particles" in err and "TiB" in err and "this machine has" in err
    assert not out.exists()
    code, stdout, err = _run(["run", "bar_magnet", "--particles", "500", "--dry-run", "--device", "cpu", "--out", str(out)], capsys)
    assert code == 0 and "500 particles on cpu" in stdout and "contact lists" in stdout and "it fits" in stdout
    assert not out.exists()
    code, stdout, err = _run(["run", "bar_magnet", "-o", "particles.count=1e9", "--dry-run", "--device", "cpu"], capsys)
    assert code == 2 and "contact lists" in stdout and "needs about" in err


def test_resume_from_a_damaged_checkpoint(capsys, tmp_path):
    """Truncated, empty and random-bytes checkpoint.h5: the run falls back to checkpoint.prev.h5 with
    a warning saying how many steps are redone, and ends where an undamaged run ends; with both
    damaged it stops with one message (exit 2) and leaves the trajectory untouched."""
    ref = tmp_path / "ref"
    _small_run(capsys, ref, "-o", "output.checkpoint_every=1")
    full = read_trajectory(ref / "trajectory.h5")
    for damage in ("truncate", "empty", "random"):
        out = tmp_path / damage
        _stopped_run(out)  # frames at 0, 4, 8; checkpoints at 4 (prev) and 8
        ck = out / "checkpoint.h5"
        if damage == "truncate":
            os.truncate(ck, 1000)
        elif damage == "empty":
            ck.write_bytes(b"")
        else:
            ck.write_bytes(np.random.default_rng(1).bytes(5000))
        code, stdout, err = _run(["run", "--resume", "--out", str(out), "--device", "cpu", "--quiet", "--no-render", "--no-usd"], capsys)
        assert code == 0, err
        assert "checkpoint.prev.h5' at step 4" in err and "steps 4 to 8 (4 steps) are run again" in err and "Traceback" not in err
        got = read_trajectory(out / "trajectory.h5")
        assert list(got["step"]) == [0, 4, 8, 12]
        np.testing.assert_array_equal(got["position"], full["position"])
        assert (out / "checkpoint.h5.damaged").exists()  # set aside, not rotated over the good one
    out = tmp_path / "both"
    _stopped_run(out)
    os.truncate(out / "checkpoint.h5", 1000)
    os.truncate(out / "checkpoint.prev.h5", 1000)
    before = (out / "trajectory.h5").read_bytes()
    code, _, err = _run(["run", "--resume", "--out", str(out), "--device", "cpu", "--quiet"], capsys)
    assert code == 2 and "checkpoint.prev.h5" in err and "truncated" in err and "--overwrite" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert (out / "trajectory.h5").read_bytes() == before


def test_resuming_a_finished_run_does_nothing(capsys, tmp_path):
    """--resume on a complete run says so, exits 0 and writes nothing (no picture, no USD)."""
    out = tmp_path / "done"
    _small_run(capsys, out)
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    code, stdout, _ = _run(["run", "--resume", "--out", str(out), "--device", "cpu"], capsys)
    assert code == 0 and "complete (step 12 of 12); nothing to do" in stdout
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


def test_files_that_are_not_trajectories_get_one_message(capsys, tmp_path):
    """figure / render / export on a checkpoint, a folder, a truncated or a non-HDF5 file: one
    message naming the file and what to give instead, exit 2, nothing written."""
    out = tmp_path / "r"
    _small_run(capsys, out)
    (tmp_path / "junk.h5").write_bytes(b"not hdf5 at all")
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes((out / "trajectory.h5").read_bytes()[:3000])
    cases = [
        (["figure", str(out / "checkpoint.h5")], "is a warpmag checkpoint"),
        (["render", str(out / "checkpoint.h5")], "give the trajectory beside it"),
        (["export", str(out / "checkpoint.h5"), "--usd", str(tmp_path / "x.usdc")], "is a warpmag checkpoint"),
        (["render", str(out)], "is a folder"),
        (["render", str(tmp_path / "junk.h5")], "not a readable HDF5 file"),
        (["figure", str(trunc)], "truncated"),
        (["render", str(tmp_path / "nope.h5")], "no such file"),
    ]
    for argv, words in cases:
        code, _, err = _run(argv, capsys)
        assert code == 2 and words in err and "Traceback" not in err, (argv, err)
        assert len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.h5", "r", "trunc.h5"]


def test_render_options_are_checked_before_rendering(capsys, tmp_path, monkeypatch):
    """An .mp4 without imageio-ffmpeg, a single frame to a non-PNG name, a bad frame index: refused
    before any frame is rendered."""
    import warpmag.cli as cli

    out = tmp_path / "r"
    _small_run(capsys, out)
    calls = []
    monkeypatch.setattr(cli, "_render_file", lambda *a, **k: calls.append(a))
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails as when it is not installed
    code, _, err = _run(["render", str(out / "trajectory.h5"), "--all", "--out", str(tmp_path / "a.mp4")], capsys)
    assert code == 2 and "imageio-ffmpeg" in err and ".gif" in err
    code, _, err = _run(["render", str(out / "trajectory.h5"), "--out", str(tmp_path / "a.jpg")], capsys)
    assert code == 2 and "a.jpg" in err and ".png" in err
    code, _, err = _run(["render", str(out / "trajectory.h5"), "--frame", "9"], capsys)
    assert code == 2 and "--frame 9" in err and "4 frames" in err
    assert calls == [] and not (tmp_path / "a.mp4").exists()


def test_render_all_and_export_write_whole_files_only(capsys, tmp_path, monkeypatch):
    """An interruption while writing an animation or an export leaves no partial file."""
    import warpmag.render as wrender

    out = tmp_path / "r"
    _small_run(capsys, out)

    def boom(images, path):
        Path(path).write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(wrender, "save_animation", boom)
    code, _, err = _run(["render", str(out / "trajectory.h5"), "--all", "--width", "64", "--aa", "1", "--out", str(tmp_path / "a.gif")], capsys)
    assert code == 130 and "interrupted" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]


def test_internal_errors_print_one_line_and_the_report_path(capsys, tmp_path, monkeypatch):
    """An unexpected exception: one line with the exception and the path of the full traceback, exit 1."""
    import warpmag.cli as cli

    def broken(args):
        raise ZeroDivisionError("deliberately broken")

    monkeypatch.setattr(cli, "cmd_scenes", broken)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)
    code, _, err = _run(["scenes"], capsys)
    assert code == 1 and "internal error: ZeroDivisionError: deliberately broken" in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err
    report = next(tmp_path.glob("warpmag-error-*.txt"))
    assert str(report) in lines[0] and "Traceback" in report.read_text() and "in broken" in report.read_text()


def test_no_cuda_driver_warning_on_a_cpu_run(tmp_path):
    """The console script run with --device cpu prints nothing from Warp about the CUDA driver
    (on a machine without one, Warp prints it at start-up: held back; asking for cuda says it)."""
    env = dict(os.environ, WARPMAG_QUIET="1")
    r = subprocess.run([sys.executable, "-m", "warpmag", "run", "bar_magnet", *SMALL, "--out", str(tmp_path / "o"), "--no-render", "--no-usd"], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "CUDA driver" not in r.stderr and "CUDA driver" not in r.stdout
    r = subprocess.run([sys.executable, "-m", "warpmag", "render", str(tmp_path / "o" / "trajectory.h5"), "--device", "cpu", "--width", "64", "--aa", "1", "--out", str(tmp_path / "f.png")], env=env, capture_output=True, text=True)
    assert r.returncode == 0 and "CUDA driver" not in r.stderr, r.stderr


def test_resumed_progress_bar_counts_from_the_checkpoint(tmp_path, capsys):
    """The progress bar of a run resumed at step 8 of 12 starts at 8/12, not 0/4."""
    import warpmag

    scene = warpmag.load_scene("bar_magnet", overrides={"physics.magnetism": False})
    warpmag.Simulation(scene, particles=20, device="cpu").run(steps=12, progress=False, out_dir=tmp_path, frames=3, stop_at=8)
    capsys.readouterr()
    warpmag.Simulation.resume(tmp_path, device="cpu").run(progress=True, out_dir=tmp_path)
    err = capsys.readouterr().err
    assert "12/12" in err and " 8/12" in err and "0/4" not in err and "4/4" not in err


def test_bench_with_an_unknown_device_is_one_message(capsys, monkeypatch):
    """warpmag bench --device tpu: exit 2 naming the device, before the driver runs."""
    import warpmag.bench as bench

    seen = []
    monkeypatch.setattr(bench, "main", lambda argv: seen.append(list(argv)) or 0)
    code, _, err = _run(["bench", "--device", "tpu"], capsys)
    assert code == 2 and "device 'tpu'" in err and "cpu" in err and seen == []
    code, _, _ = _run(["bench", "--device", "cpu", "-f", "x"], capsys)
    assert code == 0 and seen == [["--device", "cpu", "-f", "x"]]
