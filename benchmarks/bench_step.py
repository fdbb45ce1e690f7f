"""Time the whole simulation step of the built-in scenes (all physics the scenes enable).

Usage: python benchmarks/bench_step.py [--device cuda:0] [-f REGEX] [--scale 0.05] [--steps K] [--json out.json]

The cases (``warpmag.bench.CASES``: scene, particle count, steps) and their measurement
(``warpmag.bench.run_case``: one untimed block of up to 10 steps for the JIT, then the timed steps
bracketed by ``wp.synchronize_device``, then each stage alone on the same state) are those of
``warpmag bench``; this script gives them the harness's table, JSON and provenance. The scaling
cases (``--scaling``: settled layers at 1e4 .. 1e7, with their own options) and ``--format json``
are ``warpmag bench``'s: with either, this script hands its command line to it unchanged.
"""

from __future__ import annotations

import re
import sys
from dataclasses import asdict
from pathlib import Path

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402


def main(argv=None) -> int:
    import warp as wp

    from warpmag.bench import CASES, run_case
    from warpmag.bench import main as warpmag_bench

    args = sys.argv[1:] if argv is None else list(argv)
    if "--scaling" in args or any(a == "--format" or a.startswith("--format=") for a in args):
        return warpmag_bench(args)
    p = harness.parser(__doc__, device=None, output_alias=True)
    p.add_argument("-f", "--filter", default=".*", help="regular expression on case names")
    p.add_argument("--steps", type=int, help="override each case's step count")
    p.add_argument("--scale", type=float, help="multiply each case's particle count (default 1 on a GPU, 0.02 on the CPU)")
    a = p.parse_args(args)
    device = harness.setup(a)
    scale = a.scale
    if scale is None:
        scale = 1.0 if wp.get_device(device).is_cuda else 0.02
        if scale != 1.0:
            print("bench_step: on the CPU the cases run at 2 % of their particle counts (--scale 1 for full size)", file=sys.stderr)
    rows = []
    for case, n, steps in CASES:
        if re.search(a.filter, case):
            rows.append(asdict(run_case(case, case, max(2, int(n * scale)), a.steps or steps, device)))
    stages = list(dict.fromkeys(k for r in rows for k in r["stages_ms"]))
    cols = [
        harness.Column("case", "case"),
        harness.Column("N", "particles", "d"),
        harness.Column("steps", "steps", "d"),
        harness.Column("ms/step", "step_ms", ".3f"),
        harness.Column("particle-steps/s", "particle_steps_per_s", ".3g"),
        harness.Column("jit s", "jit_s", ".1f"),
        *(harness.Column(f"{s} ms", lambda r, s=s: r["stages_ms"].get(s), ".3f") for s in stages),
    ]
    print(f"device {wp.get_device(device).name} ({device})")
    harness.print_table(rows, cols)
    harness.write_json(a.json, rows, harness.provenance(device, a, scale=scale, precision="float32 (rotation float64)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
