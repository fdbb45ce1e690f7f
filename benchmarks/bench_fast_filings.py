"""Filings shot off: how many exceed a speed during a run, the fastest one, and the final fidelity.

Command: python benchmarks/bench_fast_filings.py --device cpu --particles 1500 --steps 3000 [-o KEY=VALUE ...]

Runs a built-in scene (default bar_magnet) from its strewing (seed 0), reads the velocities every
20 steps and counts the particles that ever exceeded ``--speed`` [m/s] (falling and snapping
into chains stays below ~2 m/s in the scenes). This is how the ejections that the smeared
magnetic charges removed were counted (docs/performance.md).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import warpmag


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="bar_magnet")
    p.add_argument("--device", default="cpu")
    p.add_argument("--particles", type=int, default=1500)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--speed", type=float, default=1.0, help="threshold [m/s]")
    p.add_argument("-o", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    a = p.parse_args(argv)
    ov = {}
    for kv in a.overrides:
        k, v = kv.split("=", 1)
        try:
            ov[k] = float(v)
        except ValueError:
            ov[k] = v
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
    print(
        f"{a.scene} {ov or ''}: {int(fast.sum())} particles above {a.speed:g} m/s, fastest {vmax:.3g} m/s, "
        f"off the plate {f.off_plate}, median {f.median_angle_deg:.2f} deg, p90 {f.p90_angle_deg:.2f} deg, "
        f"wall {time.perf_counter() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
