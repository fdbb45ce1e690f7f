"""Every benchmark and tool runs, at a tiny size, on the CPU: none rots unnoticed.

Each script of benchmarks/ and tools/ runs in a subprocess, as a file, from a temporary working
directory (as ``python benchmarks/<name>.py ...``), at a size that takes seconds. The test asserts
that it exits 0, prints the harness's table, and writes the harness's JSON (``{"meta": provenance,
"rows": [...]}``) with the expected keys: timings finite and positive, errors finite. Tools that
need an input get a tiny synthetic one (a few-step trajectory, a JSON file, a fake ptxas, a fake
wheel bundle). What cannot run here (benchmarks/gpu_session.sh needs nvidia-smi and a GPU) is
checked for the paths it calls. Nothing here is timed: the sizes only keep the file's run short.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))  # for the unit tests of benchmarks.harness and tools.*

META_KEYS = ("commit", "dirty", "warp", "python", "numpy", "date", "command")


@dataclass
class Smoke:
    """One script at a tiny size and what its JSON must hold."""

    script: str
    args: list = field(default_factory=list)
    positive: tuple = ()  # keys finite and > 0 in every row
    finite: tuple = ()  # keys finite in every row
    min_rows: int = 1
    sections: tuple = ()  # top-level keys besides meta and rows
    json_flag: str = "--json"
    needs: str | None = None  # name of a fixture that makes the input; "{input}" in args is replaced
    device_meta: bool = True  # meta names the device
    table: bool = True  # prints the harness's table (the markdown and line reports of some tools do not)

    @property
    def id(self) -> str:
        name = Path(self.script).stem
        return name + ("-" + self.args[0] if self.args and not self.args[0].startswith("-") and name == "bench_far_field" else "")


SMOKE = [
    Smoke("benchmarks/bench_distributed.py", ["--ranks", "1", "2", "--n", "150", "--steps", "2", "--balance-every", "1"],
          positive=("ms_per_step", "compute_ms", "exchange_ms"), min_rows=2),
    Smoke("benchmarks/bench_distributed.py", ["--from-run", "{input}", "--ranks", "2", "3"],
          positive=("rcb_imbalance", "uniform_imbalance"), min_rows=2, needs="touching_trajectory"),
    Smoke("benchmarks/bench_step.py", ["--device", "cpu", "-f", "^bar_magnet$|four_wires", "--scale", "0.002", "--steps", "3"],
          positive=("step_ms", "steps_per_s", "particle_steps_per_s", "jit_s"), min_rows=2, json_flag="--output"),
    Smoke("benchmarks/bench_fields.py", ["--n", "200", "--repeats", "1"], positive=("time_ms", "ns_per_item"), finite=("err_med", "err_max"), min_rows=9),
    Smoke("benchmarks/bench_dipole.py", ["--n", "200", "--repeat", "1", "--sample", "40"], positive=("total_ms", "neighbors_mean"), finite=("err_B", "err_F"), min_rows=6),
    Smoke("benchmarks/bench_far_field.py", ["speed", "--n", "200", "--repeat", "1", "--sample", "40", "--methods", "near only", "cells, order 2", "fft, order 1"],
          positive=("total_ms", "near_ms", "neighbors_mean", "err_B", "err_F"), min_rows=3),
    Smoke("benchmarks/bench_far_field.py", ["every", "--particles", "30", "--k", "2", "--windows", "0", "--width", "2"],
          positive=("ms_per_step",), finite=("err_B_mean", "err_F_max")),
    Smoke("benchmarks/bench_far_field.py", ["diagnose", "--n", "150", "--sample", "8"], positive=("err_B", "err_F"), min_rows=12),
    Smoke("benchmarks/bench_magnetics.py", ["--n", "150", "--far", "none", "cells", "--repeat", "1", "--sample", "40"],
          positive=("ext_ms", "bind_ms", "sweeps_ms", "final_ms", "forces_ms", "stage_ms", "err_B", "err_F"), min_rows=2),
    Smoke("benchmarks/bench_contacts.py", ["--n", "60", "--spread", "1", "--repeat", "1"],
          positive=("grid_build_us", "broad_only_us", "kernel_depth_us", "kernel_perram_wertheim_us", "kernel_descent_us", "kernel_depth_onekernel_us", "candidates_per_particle"),
          finite=("descent_depth_err_p95", "unordered_force_mismatch_max")),
    Smoke("benchmarks/bench_overlap.py", ["--device", "cpu", "--n", "12", "--n-sep", "6", "--repeat", "1"], positive=("ns_per_pair",), min_rows=6 * 16,
          sections=("separation_precision",)),
    Smoke("benchmarks/bench_pile.py", ["--n", "30", "--steps", "10", "--repeat", "1"], positive=("stage_us", "stage_us_per_particle", "layers"), min_rows=2),
    Smoke("benchmarks/bench_render.py", ["--particles", "150", "--width", "48", "--frames", "1", "--aa", "1"], positive=("ms",), min_rows=8, json_flag="--output"),
    Smoke("benchmarks/bench_settings.py", ["--device", "cpu", "--particles", "15", "--time", "5e-5", "-f", "default"], positive=("wall_s", "ms_per_step", "steps"),
          finite=("median_angle_deg", "overlap_p90_c")),
    Smoke("benchmarks/bench_fast_filings.py", ["--particles", "15", "--steps", "40"], positive=("vmax_m_per_s", "wall_s"), finite=("median_angle_deg",)),
    Smoke("benchmarks/bench_close_range.py", ["--random", "2", "--pairs", "64", "--repeat", "1", "--aspects", "5"], positive=("seconds_per_pair",), min_rows=4,
          sections=("aspects", "float32_cancellation", "reference_max_change", "seconds_per_pair")),
    Smoke("benchmarks/bench_precision.py", ["--n", "32", "--n-time", "64", "--repeat", "1"], positive=("pairs", "ns_float64", "ns_filtered"), finite=("deferred",),
          min_rows=3, sections=("depth", "charges", "charge_timing")),
    Smoke("benchmarks/gpu_probe.py", ["--device", "cpu", "--n", "30", "--steps", "1"], positive=("step_ms", "build_s")),
    Smoke("tools/oblique_field.py", ["--particles", "5", "--steps", "10", "--fields", "5"], positive=("B_mT", "filing_elevation_median_deg"), finite=("median_angle_deg",)),
    Smoke("tools/field_elevation.py", ["bar_magnet", "--points", "400"], positive=("B_median_mT", "B_p10_mT", "elevation_median_deg"), device_meta=False),
    Smoke("tools/bore_lift.py", [], positive=("B_mT",), min_rows=5, sections=("axis_end", "across_bore", "outside_bores"), device_meta=False, table=False),
    Smoke("tools/binned_alignment.py", ["{input}"], positive=("filings", "median_deg", "p90_deg"), min_rows=2, sections=("fidelity", "empty_cell_share"),
          needs="solenoid_trajectory", device_meta=False, table=False),
    Smoke("tools/pile_overlaps.py", ["{input}", "--frame", "0"], positive=("pairs", "median_c", "p90_c", "max_c"), min_rows=2, needs="touching_trajectory", table=False),
    Smoke("tools/ptxas_resources.py", ["--ptxas", "{input}", "--modules", "plate", "integrate"], positive=("registers", "warps_per_sm"), min_rows=2, sections=("notes",),
          needs="fake_ptxas", device_meta=False),
]

# scripts that the smoke runs above do not start, and how they are covered instead
COVERED_OTHERWISE = {
    "benchmarks/harness.py": "the harness: test_harness_*",
    "benchmarks/dipole_layer.py": "module: used by bench_dipole and bench_far_field above",
    "benchmarks/__init__.py": "package marker",
    "benchmarks/gpu_session.sh": "needs nvidia-smi and a GPU: test_gpu_session_calls_existing_scripts",
    "tools/__init__.py": "package marker",
    "tools/analysis.py": "module: used by binned_alignment, bore_lift, pile_overlaps and bench_settings above",
    "tools/kernel_resources.py": "CUDA-only module: test_kernel_resources_off_cuda",
    "tools/plot_speed_error.py": "writes a PNG: test_plot_speed_error",
    "tools/solenoid_variant.py": "writes a scene file: test_solenoid_variant",
    "tools/device_resplit.sh": "splits a wheel bundle: test_device_resplit",
    "tools/import_graph.py": "writes docs/import-graph.svg: tests/test_layering.py::test_import_graph_picture",
    "tools/graph_replay.py": "compares runs bit for bit: test_graph_replay_on_the_cpu_is_bit_exact",
    "tools/viewer_load_time.py": "needs headless Chromium and a large run: tests/test_viewer.py drives the same page and its load path",
}


def _run(cmd, cwd, timeout=300):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert r.returncode == 0, f"{' '.join(map(str, cmd))} exited {r.returncode}\n--- stdout\n{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}"
    return r


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


# ------------------------------------------------------------------ synthetic inputs


@pytest.fixture(scope="module")
def solenoid_trajectory(tmp_path_factory):
    """A few steps of two_solenoids (40 filings): an H5MD trajectory with filings in the bores."""
    import warpmag

    out = tmp_path_factory.mktemp("solenoids")
    sim = warpmag.Simulation(warpmag.load_scene("two_solenoids"), particles=40, device="cpu", seed=0)
    sim.run(steps=2, progress=False, out_dir=out, frames=1)
    return out / "trajectory.h5"


@pytest.fixture(scope="module")
def touching_trajectory(tmp_path_factory):
    """four_wires with two pairs of needles overlapping tip to tip (by 0.05 mm), one pair 2.5 mm
    from the rod at (-0.02, -0.02), one far from every rod; frame 0 holds them as placed."""
    import warpmag

    a, b, c = 0.3e-3, 0.05e-3, 0.04e-3
    pos = [[-0.0225, -0.02, c], [-0.0225 + 0.55e-3, -0.02, c], [0.0, 0.01, c], [0.55e-3, 0.01, c]]
    quat = [[0.0, 0.0, 0.0, 1.0]] * 4
    out = tmp_path_factory.mktemp("touching")
    sim = warpmag.Simulation.from_arrays(warpmag.load_scene("four_wires"), pos, quat, [[a, b, c]] * 4, device="cpu")
    sim.run(steps=1, progress=False, out_dir=out, frames=1)
    return out / "trajectory.h5"


@pytest.fixture(scope="module")
def fake_ptxas(tmp_path_factory):
    """A stand-in for NVIDIA's ptxas: ``--version``, and 32 registers, no spills for every entry."""
    path = tmp_path_factory.mktemp("ptxas") / "ptxas"
    path.write_text(
        "#!/usr/bin/env bash\n"
        'if [ "$1" = "--version" ]; then echo "Cuda compilation tools, release 13.4, V13.4.92"; exit 0; fi\n'
        'f=""; for a in "$@"; do case $a in *.ptx) f=$a;; esac; done\n'
        "for e in $(grep -o '\\.entry [A-Za-z0-9_]*' \"$f\" | awk '{print $2}'); do\n"
        "  echo \"ptxas info    : Compiling entry function '$e' for 'sm_90'\"\n"
        '  echo "ptxas info    : Function properties for $e"\n'
        '  echo "    0 bytes stack frame, 0 bytes spill stores, 0 bytes spill loads"\n'
        '  echo "ptxas info    : Used 32 registers, used 0 barriers, 0 bytes smem, 400 bytes cmem[0]"\n'
        "done\n"
    )
    path.chmod(0o755)
    return path


# ------------------------------------------------------------------ every script at a tiny size


@pytest.mark.parametrize("case", SMOKE, ids=[c.id for c in SMOKE])
def test_script_runs_at_tiny_size(case, tmp_path, request):
    args = list(case.args)
    if case.needs:
        inp = str(request.getfixturevalue(case.needs))
        args = [inp if a == "{input}" else a for a in args]
    out = tmp_path / "out.json"
    r = _run([sys.executable, str(ROOT / case.script), *args, case.json_flag, str(out)], cwd=tmp_path)
    assert not case.table or re.search(r"^-+( +-+)+$", r.stdout, re.M), f"no table in the output of {case.script}:\n{r.stdout[-2000:]}"
    data = json.loads(out.read_text())
    assert set(data) >= {"meta", "rows", *case.sections}, sorted(data)
    meta = data["meta"]
    for k in META_KEYS:
        assert k in meta, f"meta lacks {k}"
    assert meta["warp"] and meta["python"] and meta["date"]
    if case.device_meta:
        assert meta["device"] and meta["alias"] == "cpu"
    rows = data["rows"]
    assert len(rows) >= case.min_rows, f"{len(rows)} rows"
    for row in rows:
        for k in case.positive:
            assert _finite(row.get(k)) and row[k] > 0, f"row {row.get('case', row)}: {k} = {row.get(k)!r}"
        for k in case.finite:
            assert _finite(row.get(k)), f"row {row.get('case', row)}: {k} = {row.get(k)!r}"


def test_every_script_is_covered():
    """A new script in benchmarks/ or tools/ needs a smoke case (or a reason) here."""
    scripts = {str(p.relative_to(ROOT)) for d in ("benchmarks", "tools") for p in (ROOT / d).iterdir() if p.suffix in (".py", ".sh")}
    covered = {c.script for c in SMOKE} | set(COVERED_OTHERWISE)
    assert scripts - covered == set(), "scripts without a smoke test"
    assert covered - scripts == set(), "smoke cases of scripts that are gone"


def test_module_form_runs(tmp_path):
    """``python -m tools.field_elevation`` from the repository root works as the file form does."""
    out = tmp_path / "fe.json"
    _run([sys.executable, "-m", "tools.field_elevation", "bar_magnet", "--points", "200", "--json", str(out)], cwd=ROOT)
    assert json.loads(out.read_text())["rows"][0]["scene"] == "bar_magnet"


def test_graph_replay_on_the_cpu_is_bit_exact(tmp_path):
    """tools/graph_replay.py on the CPU (no graphs): the block-stepped runs repeat each other and
    equal the run stepped one by one, bit for bit, with the near field's grid shared or not."""
    out = tmp_path / "gr.json"
    args = ["--particles", "40", "--steps", "6", "--graph-steps", "3", "--json", str(out)]
    args += ["-o", "strew.x=[-0.0315, -0.0285]", "-o", "strew.y=[-0.0015, 0.0015]"]
    r = _run([sys.executable, str(ROOT / "tools/graph_replay.py"), *args], cwd=tmp_path)
    assert "launched = graphs" in r.stdout
    rows = json.loads(out.read_text())["rows"]
    assert [row["grid"] for row in rows] == ["shared", "own"]
    for row in rows:
        assert row["particles"] == 40 and row["graphs_repeat"] and row["launched_equals_graphs"]
        assert row["max_diff_m"] == 0.0 and row["first_different_block_end"] == -1


# ------------------------------------------------------------------ tools that write files


def test_solenoid_variant(tmp_path):
    import warpmag

    out = tmp_path / "variant.toml"
    _run([sys.executable, str(ROOT / "tools/solenoid_variant.py"), "--length", "0.03", "--gap", "0.04", "--turns", "400", "--plate", "0.2", "0.12", "--out", str(out)], cwd=tmp_path)
    scene = warpmag.load_scene(str(out))
    sol = [s for s in scene.sources if s.type == "solenoid"]
    assert len(sol) == 2 and all(s.length == 0.03 and s.turns == 400 for s in sol)
    assert abs(sol[1].center[0] - sol[0].center[0]) == pytest.approx(0.04 + 0.03)
    assert sum(c.type == "box" for c in scene.colliders) == 14
    assert tuple(scene.plate.size) == (0.2, 0.12)


def test_plot_speed_error(tmp_path):
    rows = [
        {"n": 200, "method": m, "near_block": b, "cell": h, "total_ms": t, "err_B": e, "err_F": 2 * e}
        for m, t0, e0 in (("near only", 1.0, 0.1), ("fft, order 1", 3.0, 0.01), ("fft, order 3", 6.0, 0.002))
        for b in (1, 2)
        for h, t, e in ((2.0, t0 * b, e0 / b), (4.0, 2 * t0 * b, e0 / (2 * b)))
    ]
    src = tmp_path / "ff.json"
    src.write_text(json.dumps({"meta": {"device": "CPU"}, "rows": rows}))
    png = tmp_path / "ff.png"
    r = _run([sys.executable, str(ROOT / "tools/plot_speed_error.py"), str(src), "--out", str(png)], cwd=tmp_path)
    assert "wrote" in r.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_device_resplit(tmp_path):
    """Parts of 60 MB (here a few bytes) re-cut into 46 MB parts: one part, the bytes in order,
    the last bundle's install script and manifest beside it."""
    (tmp_path / "tools").mkdir()
    shutil.copy(ROOT / "tools/device_resplit.sh", tmp_path / "tools")
    dev = tmp_path / ".device"
    for k, (name, data) in enumerate((("part0", b"first-"), ("part1", b"second-"), ("part2", b"third"))):
        d = dev / f"p{1 + k // 2}"
        d.mkdir(parents=True, exist_ok=True)
        (d / name).write_bytes(data)
    (dev / "p2/install").write_text("#!/bin/sh\n")
    (dev / "p2/manifest").write_text("wheels\n")
    _run(["bash", str(tmp_path / "tools/device_resplit.sh")], cwd=tmp_path)
    q = sorted(p.name for p in dev.glob("q*"))
    assert q == ["q1"]
    assert (dev / "q1/part0").read_bytes() == b"first-second-third"
    assert (dev / "q1/install").exists() and (dev / "q1/manifest").read_text() == "wheels\n"


# ------------------------------------------------------------------ what needs a GPU


def test_gpu_session_calls_existing_scripts():
    """benchmarks/gpu_session.sh parses, and every script and test file it calls exists."""
    sh = ROOT / "benchmarks/gpu_session.sh"
    subprocess.run(["bash", "-n", str(sh)], check=True)
    text = sh.read_text()
    called = set(re.findall(r"\b((?:benchmarks|tools|tests)/[\w./-]+\.(?:py|sh))", text))
    assert {"benchmarks/gpu_probe.py", "benchmarks/bench_contacts.py", "tools/binned_alignment.py"} <= called
    missing = sorted(p for p in called if not (ROOT / p).exists())
    assert missing == [], missing


class _Parsed(Exception):
    pass


def _gpu_session_calls():
    """(script, argv) of every ``python3 benchmarks|tools/X.py ...`` line of gpu_session.sh, with
    the shell's variables replaced by their defaults (or a placeholder)."""
    import shlex

    calls = []
    for line in (ROOT / "benchmarks/gpu_session.sh").read_text().splitlines():
        m = re.search(r"python3 ((?:benchmarks|tools)/\w+\.py)(.*?)(?:\s+2>&1.*|\s+\|.*)?$", line)
        if m and not line.lstrip().startswith("#"):
            args = re.sub(r"\$\{(\w+):-([^}]*)\}", r"\2", m.group(2))
            args = re.sub(r"\$\{?(\w+)\}?", lambda v: "cuda:0" if v.group(1) == "dev" else "X", args)
            calls.append((m.group(1), shlex.split(args)))
    return calls


@pytest.mark.parametrize("script,argv", _gpu_session_calls(), ids=lambda v: v if isinstance(v, str) else None)
def test_gpu_session_command_lines_parse(script, argv, monkeypatch):
    """Each command line gpu_session.sh runs on the GPU is accepted by the script's parser (parsed
    only: the run stops right after ``parse_args``)."""
    import argparse
    import importlib

    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        raise _Parsed(original(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    mod = importlib.import_module(script[:-3].replace("/", "."))
    with pytest.raises(_Parsed) as got:
        mod.main(argv)
    parsed = got.value.args[0]
    if "--json" in argv or "--output" in argv:
        assert parsed.json.endswith(".json")


def test_references_to_scripts_exist():
    """Every benchmarks/ or tools/ script that the docs, README, scene comments or the scripts name exists."""
    files = [ROOT / "README.md", *(ROOT / "docs").rglob("*.md"), *(ROOT / "scenes").glob("*.toml"), *(ROOT / "benchmarks").iterdir(), *(ROOT / "tools").iterdir()]
    missing = []
    for f in files:
        if f.suffix not in (".md", ".toml", ".py", ".sh"):
            continue
        for ref in set(re.findall(r"(?<![\w/.])((?:benchmarks|tools)/[a-z0-9_]+\.(?:py|sh))", f.read_text(errors="replace"))):  # NAME.py: a placeholder
            if not (ROOT / ref).exists():
                missing.append(f"{f.relative_to(ROOT)}: {ref}")
    assert missing == [], missing


def test_kernel_resources_off_cuda():
    """The CUDA register report is empty on the CPU (bench_contacts only calls it on CUDA)."""
    from tools.kernel_resources import format_resources, kernel_resources
    from warpmag.kernels import plate

    assert kernel_resources([plate.eval_plate_contact], "cpu") == []
    text = format_resources([{"kernel": "k", "registers": 40, "local_bytes": 0, "max_threads": 1024}])
    assert text.splitlines()[1] == "k | 40 | 0 | 1024"


def test_ptxas_parsing():
    from tools.ptxas_resources import parse_ptxas, warps_per_sm

    text = (
        "ptxas info    : Compiling entry function 'k_cuda_kernel_forward' for 'sm_90'\n"
        "ptxas info    : Function properties for k_cuda_kernel_forward\n"
        "    24 bytes stack frame, 8 bytes spill stores, 12 bytes spill loads\n"
        "ptxas info    : Used 96 registers, used 1 barriers, 512 bytes smem, 400 bytes cmem[0]\n"
    )
    e = parse_ptxas(text)["k_cuda_kernel_forward"]
    assert (e["registers"], e["stack_frame"], e["spill_stores"], e["spill_loads"], e["smem"], e["barriers"]) == (96, 24, 8, 12, 512, 1)
    assert warps_per_sm(32) == 64 and warps_per_sm(96) == 16 and warps_per_sm(255) == 8


# ------------------------------------------------------------------ the harness


def test_harness_time_call_counts_calls():
    from benchmarks import harness

    harness.setup(device="cpu")
    for stat in ("mean", "median", "min"):
        calls = []
        sec = harness.time_call(lambda: calls.append(1), "cpu", repeat=4, warmup=2, stat=stat)
        assert len(calls) == 6 and math.isfinite(sec) and sec >= 0.0
    with pytest.raises(ValueError):
        harness.time_call(lambda: None, "cpu", repeat=1, stat="max")
    for events in (False, True):  # CUDA events fall back to the host clock off CUDA
        with harness.timer("cpu", cuda_events=events) as t:
            pass
        assert not t.events and math.isfinite(t.seconds) and t.seconds >= 0.0


def test_harness_table_and_json(tmp_path):
    from benchmarks import harness

    rows = [{"case": "a", "n": 5, "ms": 1.25}, {"case": "bb", "n": 12, "ms": None}]
    cols = [harness.Column("case", "case"), harness.Column("N", "n", "d"), harness.Column("ms", "ms", ".1f", missing="-")]
    assert harness.format_table(rows, cols).splitlines() == ["case   N   ms", "----  --  ---", "a      5  1.2", "bb    12    -"]
    path = tmp_path / "x.json"
    meta = harness.provenance("cpu", None, precision="float32")
    harness.write_json(path, [{"v": np.float32(0.5), "k": np.int64(3)}], meta, extra={"w": np.arange(2)})
    data = json.loads(path.read_text())
    assert data["rows"] == [{"v": 0.5, "k": 3}] and data["extra"] == {"w": [0, 1]}
    assert data["meta"]["precision"] == "float32" and data["meta"]["alias"] == "cpu"
    assert harness.write_json(None, [], meta) is None
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    if head.returncode == 0:
        assert data["meta"]["commit"] == head.stdout.strip()


def test_harness_helpers():
    from benchmarks import harness

    assert harness.parse_overrides(["a.b=2", "c=fft"]) == {"a.b": 2.0, "c": "fft"}
    assert harness.rel_rms([1.0, 2.0], [1.0, 1.0]) == pytest.approx(math.sqrt(0.5))
    p = harness.parser("Title line.\n\nmore", output_alias=True)
    a = p.parse_args(["--output", "o.json"])
    assert (a.json, a.device, a.cuda_events) == ("o.json", "cpu", False)
    assert not hasattr(harness.parser("t", device=False).parse_args([]), "device")


# ------------------------------------------------------------------ tools/perf_table.py

COVERED_OTHERWISE["tools/perf_table.py"] = "formats a benchmark's JSON: test_perf_table_prints_rows_and_provenance"


def test_perf_table_prints_rows_and_provenance(tmp_path, capsys):
    """tools/perf_table.py turns the step benchmark's JSON (the harness's layout, and warpmag bench's
    list of rows) into the markdown rows of docs/performance.md's step tables, with each file's
    provenance (date, device, commit, command)."""
    from tools.perf_table import main

    meta = {"commit": "0123456789abcdef0123456789abcdef01234567", "dirty": False, "device": "NVIDIA H100 80GB HBM3", "alias": "cuda:0",
            "warp": "1.19.0", "date": "2026-12-22T06:50:00+00:00", "command": "bench_step.py --device cuda:0 --steps 100 --json step.json"}
    rows = [
        {"case": "bar_magnet", "scene": "bar_magnet", "particles": 6000, "steps": 100, "device_name": "NVIDIA H100 80GB HBM3", "step_ms": 0.823,
         "particle_steps_per_s": 7.29e6, "stages_ms": {"magnetics": 0.297, "contacts": 0.201, "plate": 0.031}},
        {"case": "four_wires", "scene": "four_wires", "particles": 100000, "steps": 100, "device_name": "NVIDIA H100 80GB HBM3", "step_ms": 5.249,
         "particle_steps_per_s": 1.91e7, "stages_ms": {"magnetics": 5.835, "contacts": 0.389, "colliders": 0.031, "plate": 0.042}},
    ]
    step = tmp_path / "step.json"
    step.write_text(json.dumps({"meta": meta, "rows": rows}))
    assert main([str(step)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "| date | device | commit | case | particles | ms / step | particle-steps / s | magnetics ms | contacts ms | plate ms | paper (Klein & Ertl) |"
    assert out[1] == "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |"
    assert out[2] == "| 2026-12-22 | NVIDIA H100 80GB HBM3 | 0123456 | bar_magnet | 6,000 | 0.823 | 7.29e6 | 0.297 | 0.201 | 0.031 | 600 ms / step on four Pentium 4 PCs (729x) |"
    assert out[3] == "| 2026-12-22 | NVIDIA H100 80GB HBM3 | 0123456 | four_wires | 100,000 | 5.249 | 1.91e7 | 5.835 | 0.389 (+ colliders 0.031) | 0.042 | (no figure in the paper) |"
    assert out[-1] == ("Provenance of `step.json`: 2026-12-22, NVIDIA H100 80GB HBM3 (Warp 1.19.0), commit 0123456, "
                       "`bench_step.py --device cuda:0 --steps 100 --json step.json`.")

    # warpmag bench --scaling --output: a list of rows, each with its own provenance (no date, no command)
    prov = {"commit": "2ee6cf8", "warp": "1.19.0", "device": "NVIDIA H100 80GB HBM3"}
    kernels = {"near_field_charge_wrench": {"launches_per_step": 1, "bytes_per_particle": 300.0, "dense_bytes_per_particle": 208.0, "ms": 2.16, "floor_ms": 0.069, "efficiency": 0.032}}
    scaling = [
        {"n": n, "scene": "bar_magnet", "density": 1.0, "order": "shuffled", "sort_every": k, "device": "NVIDIA H100 80GB HBM3", "step_ms": t,
         "particle_steps_per_s": ps, "stages_ms": {"magnetics": m, "contacts": c, "plate": p}, "array_bytes_per_particle": 1924.0,
         "copy_bandwidth_GBps": 3000.0, "kernels": kernels, "builtin_kernels_ms": {}, "provenance": prov}
        for n, k, t, ps, m, c, p in [(1_000_000, 100, 8.99, 1.11e8, 2.31, 2.14, 0.065), (10_000_000, 0, 402.3, 2.49e7, 164.1, 32.7, 0.53)]
    ]
    sc = tmp_path / "scaling.json"
    sc.write_text(json.dumps(scaling))
    assert main([str(sc), "--no-header"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "| 1,000,000, sorted every 100 steps | 8.990 | 1.11e8 | 2.310 | 2.140 | 0.065 | 2 ms (contacts 1.0, magnetics 0.8): **not met, 4.5x** |"
    assert out[1] == "| 10,000,000 | 402.3 | 2.49e7 | 164.1 | 32.70 | 0.530 | 25 ms: **not met, 16x**; fits (1,924 B of arrays per filing, 19 GB) |"
    assert out[-1] == "Provenance of `scaling.json`: date not recorded, NVIDIA H100 80GB HBM3 (Warp 1.19.0), commit 2ee6cf8, command not recorded."
    assert main([str(sc), "--kernels"]) == 0
    out = capsys.readouterr().out
    assert "N = 1,000,000, sorted every 100 steps (copy bandwidth 3000 GB/s)" in out and "| `near_field_charge_wrench` | 1 | 2.160 | 208 | 0.069 | 3.2 % |" in out

    # a JSON of another benchmark: one message, exit 2; the file form runs from any directory
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"meta": meta, "rows": [{"n": 5, "time_ms": 1.0}]}))
    assert main([str(other)]) == 2
    assert "no rows of the step benchmark" in capsys.readouterr().err
    r = _run([sys.executable, str(ROOT / "tools/perf_table.py"), str(step)], cwd=tmp_path)
    assert "| bar_magnet | 6,000 | 0.823 |" in r.stdout and "commit 0123456" in r.stdout
