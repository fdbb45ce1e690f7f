"""Do graph-captured steps give the same trajectory as steps launched one by one?

    python tools/graph_replay.py [--scene bar_magnet] [--particles 3000] [--steps 200]
        [--graph-steps 10] [--grid shared own] [-o KEY=VALUE ...] [--device cuda:0] [--json out.json]

For each neighbour-grid variant (``shared``: the contacts query the magnetic near field's hash
grid, one grid per step, the default; ``own``: each builds its own, two grids per step) it steps
three fresh runs of the same scene and seed: two through ``Simulation.step(graph_steps)`` (on
CUDA, captured graphs of ``--graph-steps`` steps) and one through ``Simulation.step(1)`` (every
step launched, no graph). After every block it compares the positions bit for bit and reports
the first step at which the launched run leaves the graph-captured one, the largest difference
at the end [m], and whether the two graph-captured runs repeat each other. On the CPU there are
no graphs, so all three runs must agree bit for bit (the smoke test checks that).
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np

if not __package__:  # run as a file: the repository root on the path, for benchmarks.harness
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402


def run_variant(scene_name: str, particles: int, steps: int, graph_steps: int, grid: str, overrides: dict, device: str, seed: int = 0) -> dict:
    import warpmag
    from warpmag.stages import neighbor_grids_shared

    with neighbor_grids_shared(grid == "shared"):
        scene = warpmag.load_scene(scene_name, overrides=overrides or None)
        sims = [warpmag.Simulation(scene, particles=particles, device=device, seed=seed) for _ in range(3)]
    graph_a, graph_b, launched = sims
    first = None
    done = 0
    while done < steps:
        block = min(graph_steps, steps - done)
        graph_a.step(block)
        graph_b.step(block)
        for _ in range(block):
            launched.step(1)
        done += block
        if first is None and not np.array_equal(graph_a.snapshot().positions, launched.snapshot().positions):
            first = done
    a, b, c = (s.snapshot() for s in sims)
    return {
        "grid": grid,
        "particles": graph_a.particle_count,
        "steps": steps,
        "graph_steps": graph_steps,
        "graphs_repeat": bool(np.array_equal(a.positions, b.positions) and np.array_equal(a.velocities, b.velocities)),
        "launched_equals_graphs": first is None,
        "first_different_block_end": first if first is not None else -1,
        "max_diff_m": float(np.abs(a.positions.astype(np.float64) - c.positions).max()),
    }


def _override(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` with VALUE in TOML (numbers, lists, booleans, strings); bare words as strings."""
    key, value = text.split("=", 1)
    try:
        return key.strip(), tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key.strip(), value


def main(argv=None):
    ap = harness.parser(__doc__)
    ap.add_argument("--scene", default="bar_magnet")
    ap.add_argument("--particles", type=int, default=3000)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--graph-steps", type=int, default=10)
    ap.add_argument("--grid", nargs="+", choices=["shared", "own"], default=["shared", "own"])
    ap.add_argument("-o", "--override", action="append", default=[], metavar="KEY=VALUE", help="scene override (repeatable)")
    args = ap.parse_args(argv)
    device = harness.setup(args)
    overrides = dict(_override(o) for o in args.override)
    rows = [run_variant(args.scene, args.particles, args.steps, args.graph_steps, g, overrides, device) for g in args.grid]
    harness.print_table(
        rows,
        [
            harness.Column("grid", "grid", "s"),
            harness.Column("N", "particles", "d"),
            harness.Column("steps", "steps", "d"),
            harness.Column("graphs repeat", "graphs_repeat", str),
            harness.Column("launched = graphs", "launched_equals_graphs", str),
            harness.Column("first diff (step)", "first_different_block_end", "d"),
            harness.Column("max diff [m]", "max_diff_m", ".3g"),
        ],
    )
    harness.write_json(args.json, rows, harness.provenance(device, args))


if __name__ == "__main__":
    main()
