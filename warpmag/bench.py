"""Benchmark driver: build a scene, run one untimed warm-up block (JIT), time steps and stages.

Definitions are data: each case names a scene, a particle count and a number of steps. Timing is
bracketed by ``wp.synchronize_device``; per-stage times come from running each stage's launches
alone on the same state (so they sum to about the step time).
"""

from __future__ import annotations

import json
import re
import shlex
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import warp as wp

from .bench_common import _provenance, scaled_scene, stage_times  # noqa: F401 (the driver's helpers, also imported from here)

CASES = [
    ("bar_magnet", 6000, 200),
    ("two_solenoids", 30000, 200),
    ("four_wires", 100000, 100),
    ("bar_magnet_1e6", 1000000, 20),
]


@dataclass
class BenchResult:
    case: str
    scene: str
    particles: int
    steps: int
    device: str
    device_name: str
    jit_s: float
    step_ms: float
    steps_per_s: float
    particle_steps_per_s: float
    stages_ms: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)


def run_case(case: str, scene_name: str, particles: int, steps: int, device: str, seed: int = 0, overrides: dict | None = None, order: str = "strewn") -> BenchResult:
    """Time one case; ``scene_name`` may carry a suffix (``bar_magnet_1e6``) that only renames the case.
    ``order``: the particles as strewing numbers them (``"strewn"``: along a Z-order curve) or
    in a random order (``"shuffled"``: memory order unrelated to place)."""
    from .scene import load_scene
    from .simulation import Simulation
    from .strew import strew

    base = re.sub(r"_1e\d+$", "", scene_name)
    scene = scaled_scene(base, particles, overrides) if particles > load_scene(base).particles.count else load_scene(base, overrides=overrides or None)
    if order == "strewn":
        sim = Simulation(scene, particles=particles, device=device, seed=seed)
    elif order == "shuffled":
        pos, quat, axes = strew(scene, particles, seed)
        perm = np.random.default_rng(seed).permutation(len(pos))
        sim = Simulation.from_arrays(scene, pos[perm], quat[perm], axes[perm], device=device)
    else:
        raise ValueError(f"bench: order must be 'strewn' or 'shuffled' for a scene case, got {order!r}")
    t0 = time.perf_counter()
    sim.step(min(10, steps))
    wp.synchronize_device(device)
    jit = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.step(steps)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t0
    stages = stage_times(sim, max(1, min(steps, 20)))
    n = sim.particle_count
    return BenchResult(case, base, n, steps, device, wp.get_device(device).name, jit, wall / steps * 1e3, steps / wall, steps / wall * n, stages, _provenance(device))


def main(argv=None) -> int:
    import argparse

    from .simulation import resolve_device

    p = argparse.ArgumentParser(prog="warpmag bench", description="time the simulation step of the built-in scenes")
    p.add_argument("-f", "--filter", default=".*", help="regular expression on case names")
    p.add_argument("--device")
    p.add_argument("--steps", type=int, help="override each case's step count")
    p.add_argument("--scale", type=float, help="multiply each case's particle count (default 1 on a GPU, 0.02 on the CPU)")
    p.add_argument("--scaling", action="store_true", help="the scaling cases instead: settled layers of bar_magnet's filings at --sizes")
    p.add_argument("--sizes", type=float, nargs="+", help="particle counts of the scaling cases (default 1e4 1e5 1e6 1e7 on a GPU, 1e3 1e4 on the CPU)")
    p.add_argument("--density", type=float, default=1.0, help="scaling cases: rows of chains per width, times the scene's density")
    p.add_argument("--order", choices=["zorder", "shuffled", "rows", "strewn"],
                   help="particle order in memory: scene cases strewn (default: along a Z-order curve, as strewing numbers them) or shuffled (random); "
                        "scaling cases zorder (default, as strewn), shuffled or rows (row by row)")
    p.add_argument("--sort-every", type=int, default=0, help="scaling cases: sort the particles in memory every K steps (0: never)")
    p.add_argument("--from-run", metavar="TRAJECTORY", help="scaling cases: tile the resting filings of this run's last frame (a settled layer) instead of laying chains")
    p.add_argument("--grids", choices=["shared", "own"], default="shared", help="contacts query the magnetic near field's hash grid (shared, as a run does) or build their own (own: two grids per step, for comparison)")
    p.add_argument("--format", choices=["human", "json"], default="human")
    p.add_argument("--output", "--json", dest="output", help="also write the JSON results here")
    a = p.parse_args(argv)
    command = "warpmag bench " + shlex.join(sys.argv[1:] if argv is None else argv)  # in every result's provenance
    device = resolve_device(a.device)
    on_cpu = not wp.get_device(device).is_cuda
    from .stages import neighbor_grids_shared

    with neighbor_grids_shared(a.grids == "shared"):
        return _bench(a, device, on_cpu, command)


def _bench(a, device: str, on_cpu: bool, command: str) -> int:
    """The cases ``main`` parsed (``a``), timed on ``device``."""
    if a.order == "rows" and not a.scaling:
        print("warpmag bench: --order rows lays the scaling cases' chains row by row (with --scaling); a scene case is strewn or shuffled", file=sys.stderr)
        return 2
    if a.scaling:
        from .bench_scaling import SIZES, print_table, run_scaling_case

        sizes = [int(v) for v in a.sizes] if a.sizes else ([1000, 10000] if on_cpu else SIZES)
        if on_cpu and not a.sizes:
            print("warpmag bench: on the CPU the scaling cases run at 1e3 and 1e4 filings (--sizes to choose)", file=sys.stderr)
        results = []
        for n in sizes:
            results.append(run_scaling_case(n, device, steps=a.steps or (5 if on_cpu else 50), density=a.density, order="zorder" if a.order in (None, "strewn") else a.order, sort_every=a.sort_every, from_run=a.from_run))
            results[-1]["provenance"]["command"] = command
            if a.output:  # written after every case: a later case that runs out of memory keeps the earlier ones
                with open(a.output, "w") as f:
                    json.dump(results, f, indent=1)
        if a.format == "json":
            print(json.dumps(results, indent=1))
        else:
            print_table(results)
        return 0
    scale = a.scale
    if scale is None:
        scale = 0.02 if on_cpu else 1.0
        if on_cpu:
            print("warpmag bench: on the CPU the cases run at 2 % of their particle counts (--scale 1 for full size)", file=sys.stderr)
    from tqdm import tqdm

    cases = [c for c in CASES if re.search(a.filter, c[0])]
    results = []
    for case, n, steps in tqdm(cases, desc="bench", unit="case", disable=a.format != "human" or len(cases) < 2, leave=False):
        r = run_case(case, case, max(2, int(n * scale)), a.steps or steps, device, order="strewn" if a.order in (None, "zorder") else a.order)
        r.provenance["command"] = command
        results.append(r)
        if a.format == "human":
            st = ", ".join(f"{k} {v:.3f}" for k, v in r.stages_ms.items())
            tqdm.write(f"{r.case:16s} N={r.particles:>8d} {r.step_ms:9.3f} ms/step  {r.particle_steps_per_s:9.3g} particle-steps/s  jit {r.jit_s:5.1f} s  [{st}] ms  on {r.device_name}")
    data = [asdict(r) for r in results]
    if a.format == "json":
        print(json.dumps(data, indent=1))
    if a.output:
        with open(a.output, "w") as f:
            json.dump(data, f, indent=1)
    return 0
