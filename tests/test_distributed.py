"""Distributed runs (warpmag.distributed): K MPI ranks repeat the single-rank trajectory bit for bit.

The runs are ``mpiexec -n K python tests/mpi_cases.py CASE`` (PyPI's MPICH, which starts more
ranks than there are cores); the single-rank reference is the same script without mpiexec.
"""

from __future__ import annotations

import os
import shutil
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

HERE = Path(__file__).parent
MPIEXEC = shutil.which("mpiexec", path=str(Path(sys.executable).parent)) or shutil.which("mpiexec")


def _mpi_works() -> str | None:
    if MPIEXEC is None:
        return "no mpiexec (pip install 'warpmag[mpi]' brings MPICH's)"
    try:
        r = subprocess.run([MPIEXEC, "-n", "2", sys.executable, "-c", "from mpi4py import MPI; assert MPI.COMM_WORLD.size == 2"], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"mpiexec does not start: {exc}"
    return None if r.returncode == 0 else f"mpiexec -n 2 with mpi4py fails: {r.stderr.decode()[-300:]}"


REASON = _mpi_works()
needs_mpi = pytest.mark.skipif(REASON is not None, reason=str(REASON))
FIELDS = ("pos", "quat", "vel", "omega", "mom")


def _env():
    env = dict(os.environ)
    env.setdefault("WARP_CACHE_PATH", str(HERE.parent / ".warp_cache"))
    env["PYTHONPATH"] = str(HERE.parent) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def run_case(case: str, out: Path, ranks: int = 1, *args) -> dict:
    cmd = [sys.executable, str(HERE / "mpi_cases.py"), case, str(out), *map(str, args)]
    if ranks > 1:
        cmd = [MPIEXEC, "-n", str(ranks), *cmd]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=_env())
    assert r.returncode == 0, f"{' '.join(cmd)}\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}"
    return dict(np.load(out)) if out.suffix == ".npz" and out.exists() else {}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Single-rank results of each case, computed once."""
    cache = {}
    root = tmp_path_factory.mktemp("reference")

    def get(case: str) -> dict:
        if case not in cache:
            cache[case] = run_case(case, root / f"{case}.npz")
        return cache[case]

    return get


def assert_same(ref: dict, got: dict, what: str):
    for k in FIELDS:
        assert ref[k].shape == got[k].shape, f"{what}: {k} shape"
        if not np.array_equal(ref[k], got[k]):
            d = np.abs(ref[k] - got[k]).max()
            bad = int(np.count_nonzero(np.any(ref[k] != got[k], axis=1)))
            pytest.fail(f"{what}: {k} differs from the single-rank run at {bad} particles (max |diff| {d:.3g})")


@needs_mpi
@pytest.mark.parametrize(
    "case, ranks",
    [
        ("layer", 2),  # chains touching tip to tip: contacts and the charge-pair near field
        ("layer", 3),
        ("wires", 3),  # four_wires: wire colliders
        ("scaled_tapped", 2),  # mass scaling, a tapped plate, two magnetization sweeps
        ("boundary", 3),  # centres exactly on column boundaries
        ("corner", 4),  # a pile where four ranks' parts meet
        ("far_fft", 3),  # the device FFT far field at third order: the lattice's cells gathered
        ("far_cells", 2),  # the direct far field of the cells at second order
    ],
)
def test_ranks_repeat_single_rank_run(reference, tmp_path, case, ranks):
    ref = reference(case)
    assert ref["touching"] > 0 and ref["near"] > 0, f"{case}: the reference has no contacts or no near field to test"
    got = run_case(case, tmp_path / "k.npz", ranks)
    assert got["owned"].sum() == len(ref["pos"])
    assert_same(ref, got, f"{case} on {ranks} ranks")


@needs_mpi
def test_migration_conserves_particles(reference, tmp_path):
    """The plate's particles start as if turning a quarter about its centre: most cross cuts; none is
    lost or duplicated (the run checks the count every step), the partition follows, and the
    trajectory is still the single-rank one."""
    ref = reference("drift")
    got = run_case("drift", tmp_path / "k.npz", 3)
    assert_same(ref, got, "drift on 3 ranks")
    assert got["owned"].sum() == len(ref["pos"])
    assert not np.array_equal(got["owned"], got["initial_owned"])
    assert got["rebalances"] >= 1
    from mpi_cases import case

    _, snap = case("drift")
    a0 = np.arctan2(snap.positions[:, 1], snap.positions[:, 0])
    a1 = np.arctan2(ref["pos"][:, 1], ref["pos"][:, 0])
    turned = np.degrees(np.angle(np.exp(1j * (a1 - a0))))
    # each flies along the tangent of a quarter turn: arctan(pi / 2) = 57.5 degrees about the centre
    assert np.median(turned) > 50.0


@needs_mpi
def test_ghost_refresh_steps_repeat_the_full_exchange(reference, tmp_path):
    """Steps on which every rank holds what it needs only refresh the ghosts in place
    (warpmag/distributed/ghosts.py), and particles entering another rank's rectangle change owner
    by a flag: the settled layer takes that path on most steps; on the drifting plate (particles
    cross cuts every step) a skin of one column turns most full exchanges into refreshes with
    changes of owner; every variant repeats the single-rank run."""
    from mpi_cases import STEPS

    ref = reference("layer")
    on = run_case("layer", tmp_path / "on.npz", 3, "--balance-every", "0")
    off = run_case("layer", tmp_path / "off.npz", 3, "--balance-every", "0", "--no-refresh")
    assert_same(ref, on, "layer on 3 ranks, ghosts refreshed")
    assert_same(ref, off, "layer on 3 ranks, every step exchanged")
    assert (on["paths"] == on["paths"][0]).all() and (off["paths"] == off["paths"][0]).all()  # the ranks agree
    (ex_on, rf_on, _), (ex_off, rf_off, _) = on["paths"][0], off["paths"][0]
    assert (ex_off, rf_off) == (STEPS["layer"], 0)
    assert ex_on + rf_on == STEPS["layer"] and rf_on >= 0.75 * STEPS["layer"], on["paths"]
    drift = {}
    for skin in (0, 1):
        drift[skin] = run_case("drift", tmp_path / f"drift{skin}.npz", 3, "--balance-every", "0", "--skin", str(skin))
        assert_same(reference("drift"), drift[skin], f"drift on 3 ranks, skin {skin}")
    (ex0, _, _), (ex1, rf1, mig1) = drift[0]["paths"][0], drift[1]["paths"][0]
    assert ex0 >= 0.5 * STEPS["drift"] and ex1 <= 0.25 * STEPS["drift"], (drift[0]["paths"], drift[1]["paths"])
    assert mig1 >= 0.5 * rf1, drift[1]["paths"]  # most refreshed steps moved owners


@needs_mpi
def test_full_contact_lists_are_counted_on_every_rank(reference, tmp_path):
    """A pile thrown together finds more contact candidates than the lists sized at its start
    hold: as in a single-rank run, a rank's lists grow after the step that overflowed them, and
    the candidates dropped meanwhile are counted over all ranks (the run's summary reports them);
    no particle is lost."""
    ref = reference("crowd")
    assert ref["dropped"] > 0  # the case overflows the single-rank run's lists too
    got = run_case("crowd", tmp_path / "k.npz", 4)
    assert got["owned"].sum() == len(ref["pos"])
    assert got["dropped"] > 0


@needs_mpi
def test_ranks_without_particles(reference, tmp_path):
    ref = reference("empty_rank")
    assert ref["touching"] > 0
    got = run_case("empty_rank", tmp_path / "k.npz", 3)
    assert sorted(got["initial_owned"].tolist())[:2] == [0, 0]  # two ranks start empty
    assert_same(ref, got, "a tower in one column on 3 ranks")
    # with a far field, the empty ranks take part in every evaluation's cell exchange
    ref, got = reference("far_empty"), run_case("far_empty", tmp_path / "f.npz", 3)
    assert sorted(got["initial_owned"].tolist())[:2] == [0, 0]
    assert_same(ref, got, "a tower in one column on 3 ranks, with the far field")


@needs_mpi
def test_checkpoint_of_three_ranks_resumed_by_two(tmp_path):
    """A run stopped half way by 3 ranks and resumed by 2 writes the uninterrupted
    single-rank run's trajectory, frame by frame, bit for bit."""
    full, split = tmp_path / "full", tmp_path / "split"
    run_case("layer", tmp_path / "a.npz", 1, "--run-dir", full)
    run_case("layer", tmp_path / "b.npz", 3, "--run-dir", split, "--stop-at", 40)
    with h5py.File(split / "trajectory.h5") as f:
        assert f["particles/filings/position/step"][-1] == 40
    run_case("layer", tmp_path / "c.npz", 2, "--resume", split)
    with h5py.File(full / "trajectory.h5") as a, h5py.File(split / "trajectory.h5") as b:
        for key in ("position", "orientation", "moment"):
            va, vb = a[f"particles/filings/{key}/value"][:], b[f"particles/filings/{key}/value"][:]
            assert va.shape == vb.shape and va.shape[0] == 5, key
            assert np.array_equal(va, vb), f"{key}: the resumed 2-rank run differs from the single-rank run"
        assert np.array_equal(a["particles/filings/position/step"][:], b["particles/filings/position/step"][:])


@needs_mpi
def test_cli_run_on_ranks(tmp_path):
    """``mpiexec -n 2 warpmag run``: one trajectory (the single-rank run's), rank 0's summary only."""
    exe = [sys.executable, "-m", "warpmag"]
    common = ["run", "bar_magnet", "--particles", "120", "--steps", "20", "--frames", "2", "--device", "cpu", "--no-usd", "--no-render", "--quiet"]
    r1 = subprocess.run([*exe, *common, "--out", str(tmp_path / "k1")], capture_output=True, text=True, env=_env(), timeout=300)
    r2 = subprocess.run([MPIEXEC, "-n", "2", *exe, *common, "--out", str(tmp_path / "k2")], capture_output=True, text=True, env=_env(), timeout=300)
    assert r1.returncode == 0 and r2.returncode == 0, r2.stderr
    assert r2.stdout.count("120 particles, 20 steps") == 1  # from rank 0 alone
    assert "2 ranks: exchange" in r2.stdout
    m = re.search(r"(\d+) of 20 steps refreshed only the ghosts \((\d+) of them moved owners\), (\d+) went through the full exchange", r2.stdout)
    assert m and int(m[1]) + int(m[3]) == 20 and int(m[3]) >= 1, r2.stdout  # the first step is always a full exchange
    with h5py.File(tmp_path / "k1/trajectory.h5") as a, h5py.File(tmp_path / "k2/trajectory.h5") as b:
        assert np.array_equal(a["particles/filings/position/value"][:], b["particles/filings/position/value"][:])
        assert np.array_equal(a["particles/filings/moment/value"][:], b["particles/filings/moment/value"][:])


@needs_mpi
def test_cli_errors_on_ranks(tmp_path):
    """More ranks than the plate has columns, a far field reused over steps, a forced
    CUDA-aware MPI that is not: one message each, from rank 0, exit 2."""
    exe = [sys.executable, "-m", "warpmag", "run", "bar_magnet", "--steps", "2", "--device", "cpu", "--no-output", "--quiet"]
    small = ["-o", "plate.size=[0.002, 0.002]", "-o", "strew.x=[-0.0009, 0.0009]", "-o", "strew.y=[-0.0009, 0.0009]", "--particles", "5"]
    cases = [
        (5, small, {}, "2 x 2 = 4 columns"),  # 1.2 mm columns: the 2 mm plate has 4
        (3, ["-o", "magnetics.far_field=fft", "-o", "magnetics.far_every=4", "--particles", "20"], {}, "far_every"),
        (3, ["--particles", "20"], {"WARPMAG_MPI_CUDA_AWARE": "1"}, "WARPMAG_MPI_CUDA_AWARE=1"),
    ]
    for ranks, extra, env, word in cases:
        r = subprocess.run([MPIEXEC, "-n", str(ranks), *exe, *extra], capture_output=True, text=True, env={**_env(), **env}, timeout=300)
        assert r.returncode == 2, (extra, r.stdout, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.startswith("warpmag:")]
        assert len(lines) == 1 and word in lines[0], (extra, r.stderr)
        assert "Traceback" not in r.stderr


def test_no_mpi_library_is_one_message(tmp_path):
    """Started as if by a launcher, with an MPI library that cannot be loaded: one message."""
    env = {**_env(), "PMI_SIZE": "2", "PMI_RANK": "0", "MPI4PY_LIBMPI": str(tmp_path / "libmpi-missing.so")}
    r = subprocess.run([sys.executable, "-m", "warpmag", "run", "bar_magnet", "--particles", "5", "--steps", "1", "--no-output", "--device", "cpu"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "cannot load an MPI library" in r.stderr and "Traceback" not in r.stderr


@needs_mpi
def test_device_buffer_path(tmp_path):
    """The device-buffer exchange (a CUDA-aware MPI's path) on host memory behind a fake
    ``__cuda_array_interface__``, as mpi4py's own tests do: the same records arrive."""
    script = tmp_path / "cai.py"
    script.write_text(
        "import numpy as np\n"
        "from mpi4py import MPI\n"
        "from warpmag.distributed.exchange import RecordLayout, exchange\n"
        "class FakeDevice:\n"
        "    def __init__(self, a):\n"
        "        self.a = a\n"
        "        self.__cuda_array_interface__ = {'shape': a.shape, 'typestr': '|u1', 'data': (a.ctypes.data, False), 'version': 3, 'strides': None}\n"
        "comm = MPI.COMM_WORLD\n"
        "r, k = comm.rank, comm.size\n"
        "rng = np.random.default_rng(r)\n"
        "def recs(d, n):\n"
        "    ids = np.arange(n, dtype=np.int64) + 1000 * r + 100 * d\n"
        "    return {'id': ids, 'axes': rng.random((n, 3)), 'state/pos': rng.random((n, 3)).astype(np.float32), 'h': rng.integers(-1, 9, (n, 4)).astype(np.int64), 'owned': rng.random(n) > 0.5}\n"
        "sends = [recs(d, (r + d) % 3) for d in range(k)]\n"
        "layout = RecordLayout(recs(0, 1))\n"
        "host = exchange(comm, sends, layout)\n"
        "dev = exchange(comm, sends, layout, device_buffers=True, to_device=FakeDevice)\n"
        "ok = all(set(a) == set(b) and all(np.array_equal(a[f], b[f]) for f in a) for a, b in zip(host, dev))\n"
        "want = [comm.sendrecv(sends[d], dest=d, source=d) if d != r else sends[r] for d in range(k)]\n"
        "ok = ok and all((len(w['id']) == 0 and h == {}) or all(np.array_equal(w[f], h[f]) for f in w) for w, h in zip(want, host))\n"
        "assert comm.allreduce(ok, op=MPI.LAND), 'exchange mismatch'\n"
    )
    r = subprocess.run([MPIEXEC, "-n", "3", sys.executable, str(script)], capture_output=True, text=True, env=_env(), timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]


def test_bisection_balances_a_skewed_population():
    from warpmag.distributed.decomposition import Decomposition, DecompositionError, bisect

    rng = np.random.default_rng(0)
    w = np.zeros((40, 30), dtype=np.int64)
    pts = np.clip(rng.normal([10, 8], [6, 4], (20000, 2)).astype(int), 0, [39, 29])  # a pile near one corner
    np.add.at(w, (pts[:, 0], pts[:, 1]), 1)
    for k in (2, 3, 4, 7, 8):
        rects = bisect(w, k)
        cover = np.zeros(w.shape, dtype=int)
        for x0, x1, y0, y1 in rects:
            assert x1 > x0 and y1 > y0
            cover[x0:x1, y0:y1] += 1
        assert np.all(cover == 1), f"{k} parts do not tile the plate"
        dec = Decomposition(1.0, (0, 0), w.shape, rects, 1)
        uniform = Decomposition(1.0, (0, 0), w.shape, bisect(np.ones_like(w), k), 1)
        # cuts fall between columns, and a row of columns through the pile holds up to 7 % of it:
        # within 20 % of even, and far better than equal areas
        assert dec.imbalance(w) < 1.2 and uniform.imbalance(w) - 1.0 > 3.0 * (dec.imbalance(w) - 1.0), (k, dec.imbalance(w), uniform.imbalance(w))
    with pytest.raises(DecompositionError, match="columns"):
        bisect(np.ones((2, 2)), 5)


def test_ghost_width_follows_the_scene():
    """Ghost columns: (sweeps + 1) near blocks with dipoles; contacts alone reach one column."""
    from warpmag.bench import scaled_scene
    from warpmag.distributed.local import LocalProblem
    from warpmag.distributed.simulation import ghost_columns
    from warpmag.state import Snapshot

    def probe(over):
        scene = scaled_scene("bar_magnet", 100, over)
        axes = np.tile([3e-4, 5e-5, 5e-5], (2, 1))
        pos = np.array([[0.0, 0.0, 1e-4], [1e-3, 0.0, 1e-4]])
        q = np.tile([0.0, 0.0, 0.0, 1.0], (2, 1))
        z = np.zeros_like(pos)
        return ghost_columns(LocalProblem.from_snapshot(scene, Snapshot(0, 0.0, pos, q, z, z, z, axes), np.arange(2), "cpu", 3e-4, 2))

    cell, g = probe({"magnetics.sweeps": 1})
    assert np.isclose(cell, 4 * 3e-4) and g == 2
    assert probe({"magnetics.sweeps": 3})[1] == 4
    assert probe({"magnetics.sweeps": 1, "magnetics.near_block": 2})[1] == 4
    cell, g = probe({"physics.magnetism": False})
    assert np.isclose(cell, 2 * 3e-4) and g == 2  # contact reach 2 a_max = one column, and one more for rounding


def test_the_device_membership_test_agrees_with_the_host():
    """The ghost refresh is taken only where no rank needs a particle it does not hold: the device
    test (kernels/exchange.py) must count exactly the particles the host's rule counts (needed by a
    rank whose skin did not reach them at the exchange; now in another rank's rectangle), binning
    positions as the host does (centres exactly on cuts, far off the plate, not finite)."""
    import warp as wp

    from warpmag.distributed.decomposition import Decomposition
    from warpmag.kernels.exchange import count_membership_changes

    rng = np.random.default_rng(3)
    dec = Decomposition.for_plate((0.05, 0.035), 0.05 / 23, 5, 2, skin=1).rebalanced(rng.integers(1, 20, (23, 17)))
    n = 4000
    then = np.zeros((n, 3), dtype=np.float32)
    then[:, :2] = rng.uniform(-0.027, 0.027, (n, 2))
    k = rng.integers(-12, 12, n // 3)
    then[: n // 3, 0] = (k * np.float32(dec.cell)).astype(np.float32)  # exactly on column edges
    now = then.copy()
    now[:, :2] += rng.normal(0.0, 1.2 * dec.cell, (n, 2)).astype(np.float32)  # moves of about a column
    now[n // 3 : n // 3 + 20, :2] = [[1e30, -1e30]] * 20
    rank = 2
    c_then, c_now = dec.columns(then), dec.columns(now)
    mine = np.nonzero(dec.owners(c_then) == rank)[0]
    held = np.stack([dec.holds(r, c_then) for r in range(dec.ranks)], 1)
    needed = np.stack([dec.needs(r, c_now) for r in range(dec.ranks)], 1)
    want_missing = int(np.any(needed[mine] & ~held[mine], axis=1).sum())
    want_moved = int((dec.owners(c_now[mine]) != rank).sum())
    assert want_missing > 10 and want_moved > want_missing  # the case tests both counts

    def counts(pos):
        out = wp.zeros(2, dtype=wp.int32, device="cpu")
        wp.launch(count_membership_changes, dim=len(mine), device="cpu",
                  inputs=[wp.array(pos, dtype=wp.vec3, device="cpu"), wp.array(mine.astype(np.int32), dtype=wp.int32, device="cpu"),
                          wp.array(c_then.astype(np.int32), dtype=wp.int32, device="cpu"), wp.array(dec.rects.astype(np.int32), dtype=wp.int32, device="cpu"),
                          dec.ghost_cells, dec.ghost_cells + dec.skin, rank, float(np.float32(1.0) / np.float32(dec.cell)),
                          int(dec.origin[0]), int(dec.origin[1]), int(dec.shape[0]), int(dec.shape[1]), out])
        return out.numpy().tolist()

    assert counts(now) == [want_missing, want_moved]
    assert counts(then) == [0, 0]
    bad = then.copy()
    bad[mine[:5], 0] = np.nan
    assert counts(bad)[0] == 5
