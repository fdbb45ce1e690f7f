"""Runs that survive faults: damaged checkpoints, kill -9 at random moments, a full disk.

Every resumed run here must equal the uninterrupted one bit for bit (frames and steps).
"""

import os
import signal
import subprocess
import sys
import textwrap
import time

import h5py
import numpy as np
import pytest

import warpmag
from warpmag.io.h5md import CheckpointError, load_checkpoint, load_latest_checkpoint, read_trajectory

N = 40
STEPS, FRAMES = 60, 30
OVERRIDES = {"physics.magnetism": False, "output.checkpoint_every": 1}


def _scene(**extra):
    return warpmag.load_scene("bar_magnet", overrides={**OVERRIDES, **extra})


def _run(out, stop_at=None, **extra):
    sim = warpmag.Simulation(_scene(**extra), particles=N, device="cpu", seed=2)
    sim.run(steps=STEPS, progress=False, out_dir=out, frames=FRAMES, stop_at=stop_at)
    return sim


def _assert_same_run(a_dir, b_dir):
    a = read_trajectory(a_dir / "trajectory.h5")
    b = read_trajectory(b_dir / "trajectory.h5")
    np.testing.assert_array_equal(a["step"], b["step"])
    for k in ("position", "orientation", "moment"):
        np.testing.assert_array_equal(a[k], b[k])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "ref"
    t0 = time.perf_counter()
    _run(out)
    return out, time.perf_counter() - t0


def _flip_byte_in(path, dataset):
    """Flip one bit inside a dataset's stored bytes (found from its file offset)."""
    with h5py.File(path, "r") as f:
        off = f[dataset].id.get_offset()
        size = f[dataset].id.get_storage_size()
    assert off is not None and size > 8
    with open(path, "r+b") as fh:
        fh.seek(off + size // 2)
        b = fh.read(1)
        fh.seek(off + size // 2)
        fh.write(bytes([b[0] ^ 0x10]))


def test_checkpoints_alternate_and_carry_checksums(tmp_path):
    """Two checkpoints are kept (newest and previous, one frame apart); a bit flipped in the
    positions' bytes, in the stage arrays or in the step attribute fails the CRC-32 check."""
    _run(tmp_path, stop_at=20)
    new, _, _ = load_checkpoint(tmp_path / "checkpoint.h5")
    prev, _, _ = load_checkpoint(tmp_path / "checkpoint.prev.h5")
    assert (new.step, prev.step) == (20, 18)
    assert not list(tmp_path.glob("*.tmp"))
    for dataset in ("positions", "stages/contacts/history_normal"):
        bad = tmp_path / f"bad_{dataset.replace('/', '_')}.h5"
        bad.write_bytes((tmp_path / "checkpoint.h5").read_bytes())
        _flip_byte_in(bad, dataset)
        with pytest.raises(CheckpointError, match=f"'{dataset}' fails its CRC-32"):
            load_checkpoint(bad)
    bad = tmp_path / "bad_step.h5"
    bad.write_bytes((tmp_path / "checkpoint.h5").read_bytes())
    with h5py.File(bad, "r+") as f:
        f.attrs["step"] = np.int64(22)  # a changed header, as a flipped bit there would give
    with pytest.raises(CheckpointError, match="header attributes"):
        load_checkpoint(bad)


def test_a_bit_flipped_newest_checkpoint_falls_back_and_resumes_exactly(tmp_path, reference):
    """A flipped bit in checkpoint.h5: resume takes checkpoint.prev.h5 (saying why) and the
    finished trajectory equals the uninterrupted run's."""
    ref, _ = reference
    out = tmp_path / "run"
    _run(out, stop_at=30)
    _flip_byte_in(out / "checkpoint.h5", "velocities")
    sim = warpmag.Simulation.resume(out, device="cpu")
    assert sim.wp_state.step == 28 and "velocities' fails its CRC-32" in sim.resume_warning and "at step 28" in sim.resume_warning
    sim.run(progress=False, out_dir=out)
    _assert_same_run(ref, out)
    assert load_latest_checkpoint(out)[0].step == STEPS


def test_a_truncated_trajectory_on_resume_is_one_clear_error(tmp_path, capsys):
    """--resume with trajectory.h5 cut short: exit 2 naming the file; the checkpoints are untouched."""
    from warpmag.cli import main

    out = tmp_path / "run"
    _run(out, stop_at=20)
    os.truncate(out / "trajectory.h5", 2000)
    before = (out / "checkpoint.h5").read_bytes()
    code = main(["run", "--resume", "--out", str(out), "--device", "cpu", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "cannot open trajectory.h5" in err and "Traceback" not in err
    assert (out / "checkpoint.h5").read_bytes() == before


def test_bit_flipped_trajectories_never_reach_the_user_as_a_traceback(tmp_path, capsys):
    """trajectory.h5 with bytes flipped at spread offsets (headers, metadata, frame data): the
    readers (``render``, ``export``, ``figure``) either succeed (a flip inside frame data is not
    detectable: H5MD frames carry no checksum) or exit 2 with one message; never a traceback,
    never a half-written output."""
    from warpmag.cli import main

    out = tmp_path / "run"
    _run(out)
    clean = (out / "trajectory.h5").read_bytes()
    rng = np.random.default_rng(5)
    offsets = sorted({int(v) for v in np.linspace(0, len(clean) - 1, 12)} | {int(v) for v in rng.integers(0, len(clean), 12)})
    codes = []
    for k, off in enumerate(offsets):
        bad = bytearray(clean)
        bad[off] ^= 0xFF
        traj = tmp_path / f"flip{k}.h5"
        traj.write_bytes(bytes(bad))
        for cmd in (["render", str(traj), "--out", str(tmp_path / f"f{k}.png"), "--width", "64"], ["export", str(traj), "--format", "vtk", "--out", str(tmp_path / f"f{k}.pvd"), "--quiet"]):
            code = main(cmd)
            err = capsys.readouterr().err
            assert code in (0, 2), (off, cmd[0], code, err)
            assert "Traceback" not in err
            if code == 2:
                assert err.strip().count("\n") == 0 and "flip" in err  # one line, naming the file
                assert not any(p.name.startswith(f"f{k}.") for p in tmp_path.iterdir() if p.suffix in (".png", ".pvd"))
            codes.append(code)
    assert 2 in codes  # some flips hit the file's structure and were reported


_CHILD = textwrap.dedent(
    """
    import sys, signal, resource
    import warpmag
    out, limit = sys.argv[1], int(sys.argv[2])
    if limit:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    scene = warpmag.load_scene("bar_magnet", overrides={OVERRIDES!r})
    sim = warpmag.Simulation(scene, particles={N}, device="cpu", seed=2)
    try:
        sim.run(steps={STEPS}, progress=False, out_dir=out, frames={FRAMES})
    except warpmag.SimulationError as exc:
        print(exc, file=sys.stderr)
        sys.exit(2)
    """
).format(OVERRIDES=OVERRIDES, N=N, STEPS=STEPS, FRAMES=FRAMES)


def _child(out, limit=0):
    env = dict(os.environ, WARPMAG_QUIET="1")
    return subprocess.Popen([sys.executable, "-c", _CHILD, str(out), str(limit)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_kill_9_at_random_moments_then_resume_is_exact(tmp_path, reference):
    """Five runs killed with SIGKILL at random moments after their first checkpoint (inside steps,
    frame writes or checkpoint rotations): each resumed run equals the uninterrupted one bit for bit."""
    ref, wall = reference
    rng = np.random.default_rng(23)
    interrupted = 0
    for trial in range(5):
        out = tmp_path / f"kill{trial}"
        p = _child(out)
        while not (out / "checkpoint.h5").exists() and p.poll() is None:
            time.sleep(0.005)
        time.sleep(rng.uniform(0.0, 0.9 * wall))
        p.send_signal(signal.SIGKILL)
        p.communicate()
        last = load_latest_checkpoint(out)[0].step
        interrupted += last < STEPS
        sim = warpmag.Simulation.resume(out, device="cpu")
        if sim.wp_state.step < STEPS:
            sim.run(progress=False, out_dir=out)
        _assert_same_run(ref, out)
        assert not list(out.glob("*.partial")) and not list(out.glob("*.tmp"))
    assert interrupted >= 1  # the kills landed mid-run (else nothing was tested)


def test_full_disk_stops_cleanly_and_resume_works_once_space_is_back(tmp_path, reference):
    """A file-size limit (ulimit -f) that the trajectory reaches half-way: the run stops with one
    clear error, the frames before are intact and readable, and once the limit is gone the
    resumed run equals the uninterrupted one."""
    from warpmag.io.h5md import WRITE_MARGIN

    ref, _ = reference
    full = (ref / "trajectory.h5").stat().st_size
    out = tmp_path / "full"
    # the trajectory's size at a few frames (it starts with its header and chunk indices)
    _run(tmp_path / "probe", stop_at=4)
    start = (tmp_path / "probe" / "trajectory.h5").stat().st_size
    limit = WRITE_MARGIN + (start + full) // 2
    p = _child(out, limit)
    _, err = p.communicate()
    assert p.returncode == 2 and "File too large" in err and "kept" in err and "Traceback" not in err
    traj = read_trajectory(out / "trajectory.h5")
    last = int(traj["step"][-1])
    assert 0 < last < STEPS
    a = read_trajectory(ref / "trajectory.h5")
    k = len(traj["step"])
    np.testing.assert_array_equal(traj["position"], a["position"][:k])
    assert load_latest_checkpoint(out)[0].step == last
    sim = warpmag.Simulation.resume(out, device="cpu")
    sim.run(progress=False, out_dir=out)
    _assert_same_run(ref, out)


def test_checkpoint_write_on_a_full_filesystem_keeps_the_old_ones(tmp_path):
    """A checkpoint that does not fit on its disk: OSError before writing, no temporary file left,
    the earlier checkpoints unchanged (a tiny tmpfs where one can be mounted, else skipped)."""
    from warpmag.io.h5md import save_checkpoint

    mnt = tmp_path / "mnt"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=320k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        sim = warpmag.Simulation(_scene(), particles=N, device="cpu", seed=2)
        snap = sim.snapshot()
        info = sim.run_info(STEPS, FRAMES)
        save_checkpoint(mnt / "checkpoint.h5", snap, info, sim.scene.text)
        before = (mnt / "checkpoint.h5").read_bytes()
        (mnt / "filler").write_bytes(b"\0" * (os.statvfs(mnt).f_bavail * os.statvfs(mnt).f_frsize - 8192))
        with pytest.raises(OSError, match="No space left"):
            save_checkpoint(mnt / "checkpoint.h5", snap, info, sim.scene.text)
        assert sorted(p.name for p in mnt.iterdir()) == ["checkpoint.h5", "filler"]
        assert (mnt / "checkpoint.h5").read_bytes() == before
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
