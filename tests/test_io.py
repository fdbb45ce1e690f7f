"""H5MD output, checkpoints and resume, determinism of whole runs."""

import h5py
import numpy as np
import pytest

import warpmag
from warpmag.io.h5md import load_checkpoint, read_trajectory

N = 60


def _sim(device, seed=0):
    scene = warpmag.load_scene("bar_magnet", overrides={"physics.magnetism": False})
    return warpmag.Simulation(scene, particles=N, device=device, seed=seed)


def test_h5md_layout_and_round_trip(device, tmp_path):
    """Write a short run and read back the H5MD 1.1 layout and the frames' values."""
    sim = _sim(device)
    sim.run(steps=40, progress=False, out_dir=tmp_path, frames=4)
    with h5py.File(tmp_path / "trajectory.h5", "r") as f:
        assert list(f["h5md"].attrs["version"]) == [1, 1]
        assert "name" in f["h5md/author"].attrs and f["h5md/creator"].attrs["name"] == "warpmag"
        box = f["particles/filings/box"]
        assert box.attrs["dimension"] == 3
        assert [b.decode() if isinstance(b, bytes) else b for b in box.attrs["boundary"]] == ["none"] * 3
        for name, k in (("position", 3), ("orientation", 4), ("moment", 3)):
            g = f["particles/filings"][name]
            assert g["value"].shape == (5, N, k)
            assert list(g["step"][:]) == [0, 10, 20, 30, 40]
            np.testing.assert_allclose(g["time"][:], np.array([0, 10, 20, 30, 40]) * sim.solver.dt)
        assert f["particles/filings/semi_axes"].shape == (N, 3)
        assert "[[sources]]" in f["parameters/scene"][()].decode()
    traj = read_trajectory(tmp_path / "trajectory.h5")
    st = sim.snapshot()
    np.testing.assert_array_equal(traj["position"][-1], st.positions)
    np.testing.assert_array_equal(traj["orientation"][-1], st.orientations)
    np.testing.assert_array_equal(traj["semi_axes"], st.semi_axes.astype(np.float32))
    snap, info, text = load_checkpoint(tmp_path / "checkpoint.h5")
    assert snap.step == 40 and info["seed"] == 0 and info["particles"] == N and text == sim.scene.text


def test_same_seed_same_trajectory(device):
    """Run the same scene and seed twice on one device: the states are bit-identical."""
    a, b = _sim(device, seed=9), _sim(device, seed=9)
    a.step(60)
    b.step(60)
    np.testing.assert_array_equal(a.snapshot().positions, b.snapshot().positions)
    np.testing.assert_array_equal(a.snapshot().orientations, b.snapshot().orientations)
    assert not np.array_equal(_sim(device, seed=10).snapshot().positions, a.snapshot().positions)


def test_resume_gives_the_uninterrupted_trajectory(device, tmp_path):
    """Stop a run half-way and resume it: its frames equal those of one uninterrupted run."""
    full = _sim(device)
    full.run(steps=60, progress=False, out_dir=tmp_path / "full", frames=6)
    part = _sim(device)
    part.run(steps=60, progress=False, out_dir=tmp_path / "part", frames=6, stop_at=30)
    assert read_trajectory(tmp_path / "part" / "trajectory.h5")["step"][-1] == 30
    res = warpmag.Simulation.resume(tmp_path / "part", device=device)
    res.run(progress=False, out_dir=tmp_path / "part")  # total steps and frames come from the checkpoint
    a = read_trajectory(tmp_path / "full" / "trajectory.h5")
    b = read_trajectory(tmp_path / "part" / "trajectory.h5")
    np.testing.assert_array_equal(a["step"], b["step"])
    for k in ("position", "orientation", "moment"):
        np.testing.assert_array_equal(a[k], b[k])


def test_resume_after_a_crash_rewrites_the_frames_past_the_checkpoint(device, tmp_path):
    """Resume from a checkpoint older than the last frame: later frames are replaced, not duplicated."""
    import shutil

    full = _sim(device)
    full.run(steps=40, progress=False, out_dir=tmp_path / "full", frames=4)
    out = tmp_path / "crash"
    _sim(device).run(steps=40, progress=False, out_dir=out, frames=4, stop_at=20)
    shutil.copy(out / "checkpoint.h5", tmp_path / "ckpt20.h5")
    warpmag.Simulation.resume(out, device=device).run(progress=False, out_dir=out, stop_at=30)
    # the run "crashed" after writing frame 30 but before its checkpoint: restore the old one
    shutil.copy(tmp_path / "ckpt20.h5", out / "checkpoint.h5")
    warpmag.Simulation.resume(out, device=device).run(progress=False, out_dir=out)
    a = read_trajectory(tmp_path / "full" / "trajectory.h5")
    b = read_trajectory(out / "trajectory.h5")
    assert list(b["step"]) == [0, 10, 20, 30, 40]
    np.testing.assert_array_equal(a["position"], b["position"])


def test_nonfinite_state_is_reported(device, tmp_path):
    """Stop with a clear error naming the step when the state turns non-finite."""
    sim = _sim(device)
    pos = sim.snapshot().positions
    pos[3, 0] = np.nan
    sim.wp_state.particle_pos.assign(pos)
    with pytest.raises(warpmag.SimulationError, match="non-finite positions"):
        sim.run(steps=5, progress=False, out_dir=tmp_path, frames=1)


def test_observables_are_written_per_frame(device, tmp_path):
    """Store the alignment metrics per frame in /observables, matching warpmag.metrics on the frames."""
    from warpmag.metrics import fidelity

    scene = warpmag.load_scene("bar_magnet")
    sim = warpmag.Simulation(scene, particles=N, device=device, seed=0)
    sim.run(steps=20, progress=False, out_dir=tmp_path, frames=2)
    traj = read_trajectory(tmp_path / "trajectory.h5")
    with h5py.File(tmp_path / "trajectory.h5", "r") as f:
        med = f["observables/alignment_median_deg/value"][:]
        steps = f["observables/alignment_median_deg/step"][:]
        on = f["observables/on_plate/value"][:]
    assert list(steps) == [0, 10, 20]
    for k in range(3):
        ref = fidelity(traj["position"][k], traj["orientation"][k], traj["semi_axes"], scene)
        assert med[k] == pytest.approx(ref.median_angle_deg, rel=1e-6) and on[k] == ref.on_plate
    # random initial orientations: the median angle of a random axis to any direction is 60 deg
    assert 40.0 < med[0] < 80.0


def test_alignment_angle_is_sign_agnostic_and_exact():
    """Measure 0 deg for a long axis along or against B and 90 deg across it."""
    from warpmag.metrics import alignment_angles

    s = np.sqrt(0.5)
    q = np.array([[0, 0, 0, 1.0], [0, 0, 1.0, 0], [0, 0, s, s], [0, s, 0, s]])  # x, -x, y, -z... long axes
    b = np.tile([1.0, 0.0, 0.0], (4, 1))
    np.testing.assert_allclose(alignment_angles(q, b), [0.0, 0.0, 90.0, 90.0], atol=1e-6)
    q30 = np.array([[0, 0, np.sin(np.pi / 12), np.cos(np.pi / 12)]])  # 30 deg about z
    np.testing.assert_allclose(alignment_angles(q30, b[:1]), [30.0], atol=1e-6)


def test_inplane_angle_ignores_the_field_tilt_out_of_the_plate():
    """A flat filing along the plate projection of a tilted field: 0 deg in the plane, the tilt in 3-D."""
    from warpmag.metrics import alignment_angles, inplane_angles

    tilt = np.radians([10.0, 25.0, 60.0])
    b = np.stack([np.cos(tilt), np.zeros(3), np.sin(tilt)], 1)  # B in the x-z plane, tilted up
    flat_x = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))  # long axis along +x, lying flat
    np.testing.assert_allclose(inplane_angles(flat_x, b), 0.0, atol=1e-6)
    np.testing.assert_allclose(alignment_angles(flat_x, b), np.degrees(tilt), atol=1e-6)
    q30 = np.array([[0, 0, np.sin(np.pi / 12), np.cos(np.pi / 12)]])  # flat, 30 deg about z
    np.testing.assert_allclose(inplane_angles(q30, b[1:2]), [30.0], atol=1e-6)


def test_read_scene_returns_the_run_scene_or_names_the_file(device, tmp_path):
    """The scene stored in /parameters/scene comes back as the scene that ran, with the run's
    overrides (for the metric, the figures and the renderer's plate); a file without it raises a
    SceneError that names the file."""
    from warpmag.io.h5md import read_scene
    from warpmag.drawing import read_h5md_scene

    over = {"particles.count": 7, "plate.size": [0.15, 0.09]}
    sim = warpmag.Simulation(warpmag.load_scene("bar_magnet", overrides=over), device=device)
    sim.run(steps=2, progress=False, out_dir=tmp_path, frames=1)
    scene = read_scene(tmp_path / "trajectory.h5")
    assert scene.name == "bar_magnet" and scene.particles.count == 7 and tuple(scene.plate.size) == (0.15, 0.09)
    assert read_h5md_scene(tmp_path / "trajectory.h5").plate_size == (0.15, 0.09)
    bare = tmp_path / "bare.h5"
    with h5py.File(bare, "w") as f:
        f["x"] = 1
    with pytest.raises(warpmag.SceneError, match="bare.h5.*parameters/scene"):
        read_scene(bare)


def test_metric_counts_each_filing_in_exactly_one_place():
    """On the plate, above it (risen past four long semi-axes), through it, off its outline, NaN;
    and of those on it, only where |B| >= 5 % of the median are the angles counted."""
    from warpmag.metrics import counted_filings, fidelity

    scene = warpmag.load_scene("four_wires")  # wires through the plate: |B| ~ 1/r
    z0, a = scene.plate.z, 0.4e-3
    hx = scene.plate.size[0] / 2
    wire = np.array(scene.sources[0].start[:2], float)
    # ten filings 5 mm from a wire and one 2 mm from it (all counted), then the positions that are
    # not on the plate
    on = np.column_stack([np.full(10, wire[0] + 5e-3), np.linspace(-0.01, 0.01, 10), np.full(10, z0 + 0.1e-3)])
    others = np.array([
        [wire[0] + 2e-3, wire[1], z0 + 0.1e-3],  # on, counted
        [0.0, 0.0, z0 + 4.5 * a],  # above: higher than four long semi-axes
        [0.0, 0.01, z0 - 1e-4],  # through the plate
        [hx + 1e-3, 0.0, z0 + 1e-4],  # off its outline
        [np.nan, 0.0, 0.0],  # non-finite
    ])  # fmt: skip
    pos = np.vstack([on, others])
    axes = np.tile([a, 0.1e-3, 0.1e-3], (len(pos), 1))
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (len(pos), 1))
    sel = counted_filings(pos, axes, scene)
    assert list(np.nonzero(sel.on)[0]) == list(range(11))
    assert list(np.nonzero(sel.below)[0]) == [12] and not sel.inside[[13, 14]].any() and sel.inside[:13].all()
    assert list(sel.index) == list(range(11))
    np.testing.assert_allclose(sel.field, scene.field.field(pos[:11]))
    # a filing where |B| < 5 % of the median is on the plate but not counted: the plate's centre,
    # where the four wires' fields cancel
    centre = np.vstack([pos[:11], [[0.0, 0.0, z0 + 0.1e-3]]])
    bn = np.linalg.norm(scene.field.field(centre), axis=1)
    assert bn[-1] < 0.05 * np.median(bn)
    sel2 = counted_filings(centre, axes[:12], scene)
    assert sel2.on.all() and list(sel2.index) == list(range(11))
    fi = fidelity(pos, quat, axes, scene)
    assert (fi.on_plate, fi.above_plate, fi.below_plate, fi.off_plate, fi.nonfinite, fi.counted) == (11, 1, 1, 1, 1, 11)


def test_resume_with_the_device_fft_far_field_every_3_steps(device, tmp_path):
    """Magnetism on, second-order FFT far field recomputed every 3 steps, stopped at step 40 (not a
    multiple of 3): the resumed frames equal the uninterrupted run's bit for bit (the far-field
    clock and its cache travel in the checkpoint, as do the orientations the under-relaxed moments
    were set at; without either the resumed frames differ)."""
    ov = {"magnetics.far_field": "fft", "magnetics.far_order": 2, "magnetics.far_every": 3}

    def sim():
        return warpmag.Simulation(warpmag.load_scene("bar_magnet", overrides=ov), particles=N, device=device, seed=3)

    full = sim()
    full.run(steps=60, progress=False, out_dir=tmp_path / "full", frames=6)
    part = sim()
    part.run(steps=60, progress=False, out_dir=tmp_path / "part", frames=6, stop_at=40)
    res = warpmag.Simulation.resume(tmp_path / "part", device=device)
    res.run(progress=False, out_dir=tmp_path / "part")
    a = read_trajectory(tmp_path / "full" / "trajectory.h5")
    b = read_trajectory(tmp_path / "part" / "trajectory.h5")
    np.testing.assert_array_equal(a["step"], b["step"])
    for k in ("position", "orientation", "moment"):
        np.testing.assert_array_equal(a[k], b[k])
    # the far field is in play: the moments differ from a run without it
    ov_none = dict(ov, **{"magnetics.far_field": "none"})
    other = warpmag.Simulation(warpmag.load_scene("bar_magnet", overrides=ov_none), particles=N, device=device, seed=3)
    other.step(60)
    assert not np.array_equal(other.snapshot().moments, res.snapshot().moments)


def _export_run(tmp_path):
    scene = warpmag.load_scene("bar_magnet")
    sim = warpmag.Simulation(scene, particles=N, device="cpu", seed=4)
    sim.run(steps=20, progress=False, out_dir=tmp_path, frames=2)
    return tmp_path / "trajectory.h5", read_trajectory(tmp_path / "trajectory.h5")


def test_gsd_export_reads_back_in_gsd_and_mdanalysis(tmp_path, capsys):
    """warpmag export --format gsd: the gsd package and MDAnalysis read every frame; positions,
    orientations (HOOMD order w, x, y, z), semi-axes and moments equal the H5MD frames."""
    gsd_hoomd = pytest.importorskip("gsd.hoomd")
    mda = pytest.importorskip("MDAnalysis")
    from warpmag.cli import main

    traj, ref = _export_run(tmp_path)
    out = tmp_path / "t.gsd"
    assert main(["export", str(traj), "--format", "gsd", "--out", str(out), "--quiet"]) == 0
    with gsd_hoomd.open(out) as g:
        assert len(g) == 3
        for k, fr in enumerate(g):
            assert fr.configuration.step == ref["step"][k] and fr.particles.types == ["filing"]
            np.testing.assert_array_equal(fr.particles.position, ref["position"][k])
            np.testing.assert_array_equal(fr.particles.orientation[:, 0], ref["orientation"][k][:, 3])
            np.testing.assert_array_equal(fr.particles.orientation[:, 1:], ref["orientation"][k][:, :3])
            np.testing.assert_array_equal(fr.log["particles/semi_axes"], ref["semi_axes"])
            np.testing.assert_array_equal(fr.log["particles/moment"], ref["moment"][k])
        assert g[0].particles.type_shapes[0]["type"] == "Ellipsoid"
    u = mda.Universe(str(out))
    assert u.trajectory.n_frames == 3 and u.atoms.n_atoms == N
    for k, ts in enumerate(u.trajectory):
        np.testing.assert_array_equal(u.atoms.positions, ref["position"][k])


def test_gsd_export_reads_back_in_ovito(tmp_path):
    """OVITO's GSD reader (the ``ovito`` module; not a test dependency: it installs 600 MB with
    its Qt libraries, so the test runs where it is installed) reads every frame: positions,
    orientations (its order x, y, z, w), and each filing's semi-axes as its Aspherical Shape."""
    import_file = pytest.importorskip("ovito.io").import_file
    from warpmag.cli import main

    traj, ref = _export_run(tmp_path)
    out = tmp_path / "t.gsd"
    assert main(["export", str(traj), "--format", "gsd", "--out", str(out), "--quiet"]) == 0
    pipeline = import_file(str(out))
    assert pipeline.source.num_frames == 3
    for k in range(3):
        d = pipeline.compute(k)
        np.testing.assert_array_equal(np.asarray(d.particles.positions), ref["position"][k])
        np.testing.assert_allclose(np.asarray(d.particles["Orientation"]), ref["orientation"][k], rtol=0, atol=1e-7)
        np.testing.assert_allclose(np.asarray(d.particles["Aspherical Shape"]), ref["semi_axes"], rtol=1e-7)


def test_vtk_export_reads_back_in_meshio(tmp_path):
    """warpmag export --format vtk: a .pvd of .vtu frames that meshio reads; the points,
    orientations and semi-axes equal the H5MD frames and the shape tensor's eigenvalues are the
    semi-axes, its eigenvectors the rotated body axes (for ParaView's Tensor Glyph)."""
    meshio = pytest.importorskip("meshio")
    from warpmag.cli import main

    traj, ref = _export_run(tmp_path)
    out = tmp_path / "t.pvd"
    assert main(["export", str(traj), "--out", str(out), "--quiet"]) == 0
    assert out.read_text().count("<DataSet ") == 3
    for k in range(3):
        m = meshio.read(tmp_path / "t_frames" / f"frame_{k:05d}.vtu")
        np.testing.assert_array_equal(m.points, ref["position"][k])
        np.testing.assert_array_equal(m.point_data["orientation"], ref["orientation"][k])
        np.testing.assert_array_equal(m.point_data["semi_axes"], ref["semi_axes"])
        t = m.point_data["shape_tensor"].reshape(N, 3, 3).astype(np.float64)
        ev = np.sort(np.linalg.eigvalsh(t), axis=1)[:, ::-1]
        np.testing.assert_allclose(ev, ref["semi_axes"], rtol=1e-5)
        from warpmag.strew import quat_rotate_np

        ex = quat_rotate_np(ref["orientation"][k].astype(np.float64), np.tile([1.0, 0, 0], (N, 1)))
        np.testing.assert_allclose(np.einsum("nij,nj->ni", t, ex), ex * ref["semi_axes"][:, :1], rtol=1e-4, atol=1e-9)



@pytest.fixture
def csv_format():
    """A format defined outside warpmag/io/, the way a new file there defines one: one ``Writer``
    subclass, nothing registered by hand (taken off the registry after the test)."""
    from warpmag.io import FORMATS, Writer

    class WriterCSV(Writer, format="csv", suffix=".csv"):
        """Positions, one row per particle and frame: frame, step, id, x, y, z [m]."""

        description = "spreadsheets"

        def __init__(self, path, header):
            super().__init__(path, header)
            self._fh = open(self.path, "w")
            self._fh.write("frame,step,id,x,y,z\n")

        def write_frame(self, frame):
            for i, (x, y, z) in enumerate(frame.positions.tolist()):
                self._fh.write(f"{frame.index},{frame.step},{i},{x!r},{y!r},{z!r}\n")

        def close(self):
            self._fh.close()

    yield WriterCSV
    FORMATS.pop("csv")


def test_a_new_writer_class_is_a_format_for_export_and_the_cli(tmp_path, csv_format, capsys, monkeypatch):
    """A ``Writer`` subclass registers itself: ``export`` picks it by name or by suffix, the
    CLI's ``export`` offers it in ``--format`` and by ``--out``'s extension, and the file holds
    every frame's positions exactly."""
    from warpmag.cli import main
    from warpmag.io import FORMATS, export, format_of

    assert FORMATS["csv"] is csv_format and format_of("a/b.CSV") == "csv"
    traj, ref = _export_run(tmp_path)

    def rows(path, frames):
        assert open(path).readline() == "frame,step,id,x,y,z\n"
        data = np.loadtxt(path, delimiter=",", skiprows=1)
        assert list(np.unique(data[:, 0])) == frames and len(data) == len(frames) * N
        return data

    out = export(traj, tmp_path / "api.csv", frames=[0, -1])
    rows(out, [0, 2])
    assert sorted(p.name for p in tmp_path.glob("api*")) == ["api.csv"]  # written whole, then renamed
    for path, argv in ((tmp_path / "by_suffix.csv", []), (tmp_path / "by_name.csv", ["--format", "csv"])):
        assert main(["export", str(traj), "--out", str(path), "--quiet", *argv]) == 0
        data = rows(path, [0, 1, 2])
        for k in range(3):
            mine = data[data[:, 0] == k]
            assert set(mine[:, 1]) == {ref["step"][k]} and list(mine[:, 2]) == list(range(N))
            np.testing.assert_array_equal(mine[:, 3:].astype(np.float32), ref["position"][k])
    capsys.readouterr()
    monkeypatch.setenv("COLUMNS", "1000")  # argparse's help on one line per option
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    usage = capsys.readouterr().out
    assert ",csv}" in usage and ".csv (csv)" in usage


def test_an_h5md_trajectory_exports_to_h5md(tmp_path):
    """The run's own writer is a format too: chosen frames of a trajectory copied into a new one,
    with its scene and settings."""
    from warpmag.io import export
    from warpmag.io.h5md import read_header, read_scene

    traj, ref = _export_run(tmp_path)
    copy = read_trajectory(export(traj, tmp_path / "copy.h5", frames=[0, 2]))
    assert list(copy["step"]) == [ref["step"][0], ref["step"][2]] and copy["scene"] == ref["scene"]
    for name in ("position", "orientation", "moment"):
        np.testing.assert_array_equal(copy[name], ref[name][[0, 2]])
    np.testing.assert_array_equal(copy["semi_axes"], ref["semi_axes"])
    assert read_header(tmp_path / "copy.h5").run_info["seed"] == 4 and read_scene(tmp_path / "copy.h5").name == "bar_magnet"
    with pytest.raises(ValueError, match="is the trajectory being exported"):
        export(traj, traj)


def test_the_io_package_loads_every_writer_and_no_optional_library(tmp_path):
    """``import warpmag.io`` imports each of its modules (so each writer is registered) and
    neither USD (``pxr``) nor ``gsd``; reading a frame needs neither."""
    import subprocess
    import sys
    from pathlib import Path

    path = tmp_path / "t.h5"
    with h5py.File(path, "w") as f:
        for name, k in (("position", 3), ("orientation", 4)):
            f[f"particles/filings/{name}/value"] = np.ones((1, 2, k), np.float32)
            f[f"particles/filings/{name}/step"] = [0]
            f[f"particles/filings/{name}/time"] = [0.0]
        f["particles/filings/semi_axes"] = np.ones((2, 3), np.float32)
    folder = Path(warpmag.__file__).parent / "io"
    public = sorted(p.stem for p in folder.glob("*.py") if not p.stem.startswith("_"))
    code = (
        "import sys, warpmag.io.h5md\n"
        f"assert warpmag.io.h5md.read_frame({str(path)!r}, 0).positions.shape == (2, 3)\n"
        "print(sorted(m.rpartition('.')[2] for m in sys.modules if m.startswith('warpmag.io.')))\n"
        "print(sorted(warpmag.io.FORMATS))\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('pxr', 'gsd')))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    modules, formats, optional = r.stdout.strip().splitlines()
    assert modules == str(public) and optional == "[]"
    assert {"h5md", "usd", "gsd", "vtk"} <= set(eval(formats))
