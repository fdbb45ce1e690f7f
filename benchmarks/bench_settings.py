"""Which settings are worth their cost: final alignment and wall time of bar_magnet against the
time step, mass scaling, magnetization sweeps, far field, contact overlap measure and tapping.

Each row runs the same strewn filings (same seed) for the same simulated time and reports the
fidelity of the last frame and the wall time. Usage:

    python benchmarks/bench_settings.py --device cuda:0 --particles 6000 --time 0.05 [--json out.json]

With mass scaling the last column is the share of filings scaled at the end and their median scale.
"ovl p90" is the 90th percentile of the touching filings' overlaps at the end, in minor semi-axes
(``benchmarks/pile_overlaps.py``): what a step too long for the contacts shows first.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import warpmag

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pile_overlaps import touching_overlaps  # noqa: E402

ROWS = [
    ("default", {}),
    # time steps relative to the scene's ("x0.5": half of it)
    ("dt / 2", {"simulation.dt": "x0.5"}),
    ("dt x 2", {"simulation.dt": "x2"}),
    ("mass scaling", {"contact.mass_scaling": True}),
    ("mass scaling, ratio 0.8", {"contact.mass_scaling": True, "contact.mass_scale_ratio": 0.8}),
    ("mass scaling, dt x 2", {"contact.mass_scaling": True, "simulation.dt": "x2"}),
    ("sweeps 2, w 0.5", {"magnetics.sweeps": 2, "magnetics.relaxation": 0.5}),
    ("sweeps 1, w 1.0", {"magnetics.relaxation": 1.0}),
    ("far field cells", {"magnetics.far_field": "cells"}),
    ("far field cells, order 2, every 5", {"magnetics.far_field": "cells", "magnetics.far_order": 2, "magnetics.far_every": 5}),
    ("no dipoles", {"magnetics.dipole": False}),
    ("point dipoles", {"magnetics.close_range": "point"}),
    ("contact Perram-Wertheim", {"contact.method": "perram_wertheim"}),
    ("contact depth, 2+2 iterations", {"contact.pw_iter_max": 2, "contact.newton_iter_max": 2}),
    # tapping: the plate vibrates at 50 Hz for the first half of the row's time, then is still
    ("tapped, peak 2 g", {"tapping.amplitude": 2.0e-4, "tapping.stop": "half"}),
    ("tapped, peak 4 g", {"tapping.amplitude": 4.0e-4, "tapping.stop": "half"}),
]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device")
    p.add_argument("--scene", default="bar_magnet")
    p.add_argument("--particles", type=int, default=1500)
    p.add_argument("--time", type=float, default=0.015, help="simulated time of every row [s]")
    p.add_argument("-f", "--filter", default="", help="only rows whose name contains this")
    p.add_argument("--json")
    a = p.parse_args(argv)
    device = warpmag.resolve_device(a.device)
    out = []
    print(f"{'setting':32s} {'steps':>7s} {'wall s':>8s} {'ms/step':>8s} {'median':>7s} {'p90':>6s} {'chains':>6s} {'off':>4s} {'above':>6s} {'ovl p90':>7s} {'scaled':>7s}")
    dt0 = warpmag.load_scene(a.scene).simulation.dt  # "x2" and "x0.5" rows scale the scene's step
    for name, ov in ROWS:
        if a.filter not in name:
            continue
        ov = {k: 0.5 * a.time if v == "half" else float(v[1:]) * dt0 if isinstance(v, str) and v[:1] == "x" else v for k, v in ov.items()}
        scene = warpmag.load_scene(a.scene, overrides=ov or None)
        steps = int(round(a.time / scene.simulation.dt))
        sim = warpmag.Simulation(scene, particles=a.particles, device=device, seed=0)
        sim.step(5)
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        sim.step(steps - 5)
        wp.synchronize_device(device)
        wall = time.perf_counter() - t0
        fid = sim.fidelity()
        st = sim.state
        _, _, rel = touching_overlaps(st.positions.astype(np.float64), st.orientations.astype(np.float64), st.semi_axes.astype(np.float64))
        ovl = float(np.percentile(rel, 90)) if len(rel) else 0.0
        row = {"setting": name, "overrides": ov, "steps": steps, "wall_s": wall, "ms_per_step": wall / (steps - 5) * 1e3, "overlap_p90_c": ovl, **fid.as_dict()}
        scaled = ""  # with mass scaling: the share of filings scaled at the end, and their median scale
        if sim.solver.scaling is not None:
            sc = sim.solver.scaling.scale.numpy()
            up = sc > 1.01
            row["scaled_share"] = float(up.mean())
            row["scaled_median"] = float(np.median(sc[up])) if up.any() else 1.0
            scaled = f"{row['scaled_share']:.2f}/{row['scaled_median']:.1f}"
        out.append(row)
        print(f"{name:32s} {steps:7d} {wall:8.2f} {row['ms_per_step']:8.3f} {fid.median_angle_deg:7.2f} {fid.p90_angle_deg:6.2f} {fid.chain_contacts:6.2f} {fid.off_plate:4d} {fid.above_plate:6d} {ovl:7.3f} {scaled:>7s}", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"device": wp.get_device(device).name, "scene": a.scene, "particles": a.particles, "time": a.time, "rows": out}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
