"""Markdown rows of docs/performance.md's step tables from a benchmark run's JSON.

    python tools/perf_table.py step.json [scaling.json ...] [--kernels] [--no-header]

Reads the JSON of the whole-step benchmark in the harness's layout (``{"meta": provenance,
"rows": [...]}``, what ``benchmarks/bench_step.py --json`` writes) or the list of rows that
``warpmag bench --output`` writes (each row with its own ``provenance``; files written before
its date and command were added, 2026-12-22, hold neither), and prints the rows of the matching table
of docs/performance.md:

* scene cases (rows with ``case`` and ``stages_ms``): "The whole step per scene", one row per
  case: date, device, commit, case, particles, ms / step, particle-steps / s, the magnetics,
  contacts (+ colliders) and plate stages, and the paper's step against it (Klein & Ertl, at the
  scenes' full size only);
* scaling cases (``warpmag bench --scaling``: rows with ``n``, ``stages_ms`` and ``kernels``):
  "The step at 1e4-1e7", one row per case: N (and its sort interval), ms / step,
  particle-steps / s, the three stages, and the goal at 1e6 and 1e7 with the ratio to it;
  ``--kernels`` prints each case's kernels instead (ms, launches, per-particle bytes, the floor
  those bytes take at the run's copy bandwidth, and the efficiency floor / ms).

Under each table, one provenance line per file from its ``meta``: date, device, Warp, commit,
command. Nothing is measured here: the figures are the JSON's, formatted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

if not __package__:  # run as a file: the repository root on the path, for benchmarks.harness
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402

# the paper's step (Klein & Ertl) for the scenes at the paper's size: (text, ms, particles, prefix of the ratio)
PAPER = {
    "bar_magnet": ("600 ms / step on four Pentium 4 PCs", 600.0, 6000, ""),
    "two_solenoids": ("< 500 ms / step on eight PCs", 500.0, 30000, "> "),
}
# the goals of the whole step at N filings: (ms, as docs/performance.md states them)
GOALS = {1_000_000: (2.0, "2 ms (contacts 1.0, magnetics 0.8)"), 10_000_000: (25.0, "25 ms")}
NOT_RECORDED = "not recorded"


def load(path) -> tuple[dict, list[dict]]:
    """(meta, rows) of a JSON file in the harness's layout or ``warpmag bench``'s list of rows."""
    data = json.loads(Path(path).read_text())
    if isinstance(data, dict) and isinstance(data.get("rows"), list):
        return dict(data.get("meta") or {}), list(data["rows"])
    if isinstance(data, list) and all(isinstance(r, dict) for r in data):
        meta = dict(data[0].get("provenance") or {}) if data else {}
        return meta, data
    raise ValueError(f"{path}: neither {{'meta': ..., 'rows': [...]}} nor a list of rows")


def kind(row: dict) -> str | None:
    """"scaling", "scene" or None (a row of another benchmark)."""
    if "stages_ms" not in row:
        return None
    if "n" in row and "kernels" in row:
        return "scaling"
    if "case" in row:
        return "scene"
    return None


# ------------------------------------------------------------------ formats


def ms(v) -> str:
    """A time in ms with four significant digits or three decimals (0.031, 5.249, 16.41, 402.3)."""
    v = float(v)
    return f"{v:.1f}" if abs(v) >= 100 else f"{v:.2f}" if abs(v) >= 10 else f"{v:.3f}"


def sci(v) -> str:
    """1.92e7, as the tables write rates."""
    mant, exp = f"{float(v):.2e}".split("e")
    return f"{mant}e{int(exp)}"


def short(commit) -> str:
    return str(commit)[:7] if commit else NOT_RECORDED


def stage(name):
    return lambda r: (r.get("stages_ms") or {}).get(name)


def contacts_cell(r) -> str | None:
    st = r.get("stages_ms") or {}
    if st.get("contacts") is None:
        return None
    text = ms(st["contacts"])
    if st.get("colliders") is not None:
        text += f" (+ colliders {ms(st['colliders'])})"
    return text


def paper_cell(r) -> str:
    p = PAPER.get(r.get("case"))
    if p is None:
        return "(no figure in the paper)"
    text, paper_ms, count, prefix = p
    if r.get("particles") != count:
        return f"(the paper's figure is for {count:,d} particles)"
    return f"{text} ({prefix}{paper_ms / float(r['step_ms']):.0f}x)"


def case_n(r) -> str:
    text = f"{int(r['n']):,d}"
    if r.get("sort_every"):
        text += f", sorted every {int(r['sort_every'])} steps"
    if r.get("order") not in (None, "shuffled"):
        text += f", laid {r['order']}" if r["order"] != "rows" else ", laid row by row"
    if r.get("density") not in (None, 1, 1.0):
        text += f", density {r['density']:g}"
    return text


def goal_cell(r) -> str:
    g = GOALS.get(int(r["n"]))
    if g is None:
        return ""
    goal_ms, text = g
    ratio = float(r["step_ms"]) / goal_ms
    verdict = "**met**" if ratio <= 1.0 else f"**not met, {ratio:.2g}x**"
    out = f"{text}: {verdict}"
    b = r.get("array_bytes_per_particle")
    if int(r["n"]) >= 10_000_000 and b is not None:
        out += f"; fits ({b:,.0f} B of arrays per filing, {b * int(r['n']) / 1e9:.0f} GB)"
    return out


def scene_columns(meta_of) -> list[harness.Column]:
    return [
        harness.Column("date", lambda r: (meta_of(r).get("date") or NOT_RECORDED)[:10]),
        harness.Column("device", lambda r: r.get("device_name") or meta_of(r).get("device") or NOT_RECORDED),
        harness.Column("commit", lambda r: short(meta_of(r).get("commit") or (r.get("provenance") or {}).get("commit"))),
        harness.Column("case", "case"),
        harness.Column("particles", "particles", lambda v: f"{int(v):,d}"),
        harness.Column("ms / step", "step_ms", ms),
        harness.Column("particle-steps / s", "particle_steps_per_s", sci),
        harness.Column("magnetics ms", stage("magnetics"), ms),
        harness.Column("contacts ms", contacts_cell, align="right"),
        harness.Column("plate ms", stage("plate"), ms),
        harness.Column("paper (Klein & Ertl)", paper_cell),
    ]


SCALING_COLUMNS = [
    harness.Column("N", case_n, align="right"),
    harness.Column("ms / step", "step_ms", ms),
    harness.Column("particle-steps / s", "particle_steps_per_s", sci),
    harness.Column("magnetics ms", stage("magnetics"), ms),
    harness.Column("contacts ms", stage("contacts"), ms),
    harness.Column("plate ms", stage("plate"), ms),
    harness.Column("goal", goal_cell),
]

KERNEL_COLUMNS = [
    harness.Column("kernel", "kernel"),
    harness.Column("launches / step", "launches_per_step", "d"),
    harness.Column("ms", "ms", ms),
    harness.Column("per-particle bytes (1-D)", "dense_bytes_per_particle", ".0f"),
    harness.Column("floor ms", "floor_ms", ms),
    harness.Column("efficiency", "efficiency", lambda v: f"{100.0 * v:.1f} %"),
]


# ------------------------------------------------------------------ markdown


def markdown(rows: list[dict], columns: list[harness.Column], header: bool = True) -> list[str]:
    """The rows as markdown table lines (the columns' cells as the harness formats them)."""
    out = []
    if header:
        out.append("| " + " | ".join(c.title for c in columns) + " |")
        out.append("| " + " | ".join("---:" if c.right else "---" for c in columns) + " |")
    for r in rows:
        out.append("| " + " | ".join(c.cell(r).replace("|", "\\|") for c in columns) + " |")
    return out


def provenance_line(name: str, meta: dict, rows: list[dict]) -> str:
    """``name``: date, device (Warp), commit, command, from the file's meta."""
    first = rows[0] if rows else {}
    date = (meta.get("date") or "")[:10] or f"date {NOT_RECORDED}"
    device = meta.get("device") or first.get("device_name") or first.get("device") or f"device {NOT_RECORDED}"
    if meta.get("warp"):
        device += f" (Warp {meta['warp']})"
    commit = f"commit {short(meta.get('commit'))}" + (" with uncommitted changes" if meta.get("dirty") else "")
    command = f"`{meta['command']}`" if meta.get("command") else f"command {NOT_RECORDED}"
    return f"Provenance of `{name}`: {date}, {device}, {commit}, {command}."


def kernel_rows(r: dict) -> list[dict]:
    rows = [dict(v, kernel=f"`{k}`") for k, v in (r.get("kernels") or {}).items()]
    rows.sort(key=lambda k: -k.get("ms", -math.inf))
    rows += [{"kernel": f"{k} (built-in)", "ms": v} for k, v in sorted((r.get("builtin_kernels_ms") or {}).items(), key=lambda kv: -kv[1])]
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("json", nargs="+", help="benchmark JSON files (bench_step.py --json, warpmag bench [--scaling] --output)")
    ap.add_argument("--kernels", action="store_true", help="the scaling cases' kernels instead of the step tables")
    ap.add_argument("--no-header", dest="header", action="store_false", help="the rows only, without the table's header")
    args = ap.parse_args(argv)

    files = []  # (name, meta, scene rows, scaling rows)
    for path in args.json:
        try:
            meta, rows = load(path)
        except (OSError, ValueError) as e:
            print(f"perf_table: {e}", file=sys.stderr)
            return 2
        scenes = [r for r in rows if kind(r) == "scene"]
        scaling = [r for r in rows if kind(r) == "scaling"]
        if not scenes and not scaling:
            print(f"perf_table: {path}: no rows of the step benchmark (scene or scaling cases)", file=sys.stderr)
            return 2
        files.append((Path(path).name, meta, scenes, scaling))

    blocks = []
    if args.kernels:
        for name, meta, _, scaling in files:
            for r in scaling:
                bw = r.get("copy_bandwidth_GBps")
                title = f"N = {case_n(r)}" + (f" (copy bandwidth {bw:.0f} GB/s)" if bw else "")
                blocks.append([title, "", *markdown(kernel_rows(r), KERNEL_COLUMNS, args.header)])
            if scaling:
                blocks.append([provenance_line(name, meta, scaling)])
        if not blocks:
            print("perf_table: --kernels needs the scaling cases' JSON (warpmag bench --scaling --output)", file=sys.stderr)
            return 2
    else:
        metas = {}
        scene_rows = []
        for name, meta, scenes, _ in files:
            for r in scenes:
                metas[id(r)] = meta
            scene_rows += scenes
        if scene_rows:
            cols = scene_columns(lambda r: metas.get(id(r), {}))
            blocks.append([*markdown(scene_rows, cols, args.header), "", *(provenance_line(n, m, s) for n, m, s, _ in files if s)])
        scaling_rows = [r for *_, sc in files for r in sc]
        if scaling_rows:
            blocks.append([*markdown(scaling_rows, SCALING_COLUMNS, args.header), "", *(provenance_line(n, m, sc) for n, m, _, sc in files if sc)])
    print("\n\n".join("\n".join(b) for b in blocks))
    return 0


if __name__ == "__main__":
    sys.exit(main())
