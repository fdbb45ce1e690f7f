"""Filings shot off: how many exceed a speed during a run, the fastest one, and the final fidelity.

Command: python benchmarks/bench_fast_filings.py --device cpu --particles 1500 --steps 3000 [-o KEY=VALUE ...] [--json out.json]

Runs a built-in scene (default bar_magnet) from its strewing (seed 0), reads the velocities every
20 steps and counts the particles that ever exceeded ``--speed`` [m/s] (falling and snapping
into chains stays below ~2 m/s in the scenes). This is how the ejections that the smeared
magnetic charges removed were counted (docs/performance.md).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
import warpmag  # noqa: E402
from benchmarks import harness  # noqa: E402

COLUMNS = [
    harness.Column("scene", "scene"),
    harness.Column("overrides", lambda r: str(r["overrides"] or "")),
    harness.Column("particles", "particles", "d"),
    harness.Column("steps", "steps", "d"),
    harness.Column("above speed", "fast", "d"),
    harness.Column("fastest m/s", "vmax_m_per_s", ".3g"),
    harness.Column("off plate", "off_plate", "d"),
    harness.Column("median deg", "median_angle_deg", ".2f"),
    harness.Column("p90 deg", "p90_angle_deg", ".2f"),
    harness.Column("wall s", "wall_s", ".0f"),
]


def main(argv=None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--scene", default="bar_magnet")
    p.add_argument("--particles", type=int, default=1500)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--speed", type=float, default=1.0, help="threshold [m/s]")
    p.add_argument("-o", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    a = p.parse_args(argv)
    a.device = harness.setup(a)
    ov = harness.parse_overrides(a.overrides)
    scene = warpmag.load_scene(a.scene, overrides=ov or None)
    sim = warpmag.Simulation(scene, particles=a.particles, device=a.device, seed=0)
    fast = np.zeros(a.particles, dtype=bool)
    vmax = 0.0
    t0 = time.perf_counter()
    for _ in range(a.steps // 20):
        sim.step(20)
        v = np.linalg.norm(sim.wp_state.particle_vel.numpy(), axis=1)
        fast |= v > a.speed
        vmax = max(vmax, float(v.max()))
    f = sim.fidelity()
    row = {"scene": a.scene, "overrides": ov, "particles": a.particles, "steps": a.steps, "speed_m_per_s": a.speed, "fast": int(fast.sum()),
           "vmax_m_per_s": vmax, **f.as_dict(), "wall_s": time.perf_counter() - t0}  # fmt: skip
    print(f"particles that ever exceeded {a.speed:g} m/s (velocities read every 20 steps):")
    harness.print_table([row], COLUMNS)
    harness.write_json(a.json, [row], harness.provenance(a.device, a))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
