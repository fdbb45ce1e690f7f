"""Which settings are worth their cost: final alignment and wall time of bar_magnet against the
time step, mass scaling, magnetization sweeps, far field, contact overlap measure and tapping.

Each row runs the same strewn filings (same seed) for the same simulated time and reports the
fidelity of the last frame and the wall time. Usage:

    python benchmarks/bench_settings.py --device cuda:0 --particles 6000 --time 0.05 [--json out.json]

With mass scaling the last column is the share of filings scaled at the end and their median scale.
"ovl p90" is the 90th percentile of the touching filings' overlaps at the end, in minor semi-axes
(``tools/pile_overlaps.py``): what a step too long for the contacts shows first.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
import warpmag  # noqa: E402
from benchmarks import harness  # noqa: E402
from tools.analysis import touching_overlaps  # noqa: E402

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


COLUMNS = [
    harness.Column("setting", "setting", width=32),
    harness.Column("steps", "steps", "d", width=7),
    harness.Column("wall s", "wall_s", ".2f", width=8),
    harness.Column("ms/step", "ms_per_step", ".3f", width=8),
    harness.Column("median", "median_angle_deg", ".2f", width=7),
    harness.Column("p90", "p90_angle_deg", ".2f", width=6),
    harness.Column("chains", "chain_contacts", ".2f", width=6),
    harness.Column("off", "off_plate", "d", width=4),
    harness.Column("above", "above_plate", "d", width=6),
    harness.Column("ovl p90", "overlap_p90_c", ".3f", width=7),
    harness.Column("scaled", lambda r: f"{r['scaled_share']:.2f}/{r['scaled_median']:.1f}" if "scaled_share" in r else "", width=7, align="right"),
]


def main(argv=None) -> int:
    p = harness.parser(__doc__, device=None)
    p.add_argument("--scene", default="bar_magnet")
    p.add_argument("--particles", type=int, default=1500)
    p.add_argument("--time", type=float, default=0.015, help="simulated time of every row [s]")
    p.add_argument("-f", "--filter", default="", help="only rows whose name contains this")
    a = p.parse_args(argv)
    harness.setup(a)
    device = warpmag.resolve_device(a.device)
    out = []
    table = harness.Table(COLUMNS)  # each row printed as it is measured
    dt0 = warpmag.load_scene(a.scene).simulation.dt  # "x2" and "x0.5" rows scale the scene's step
    for name, ov in ROWS:
        if a.filter not in name:
            continue
        ov = {k: 0.5 * a.time if v == "half" else float(v[1:]) * dt0 if isinstance(v, str) and v[:1] == "x" else v for k, v in ov.items()}
        scene = warpmag.load_scene(a.scene, overrides=ov or None)
        steps = int(round(a.time / scene.simulation.dt))
        sim = warpmag.Simulation(scene, particles=a.particles, device=device, seed=0)
        sim.step(5)
        with harness.timer(device) as t:
            sim.step(steps - 5)
        wall = t.seconds
        fid = sim.fidelity()
        st = sim.snapshot()
        _, _, rel = touching_overlaps(st.positions.astype(np.float64), st.orientations.astype(np.float64), st.semi_axes.astype(np.float64))
        ovl = float(np.percentile(rel, 90)) if len(rel) else 0.0
        row = {"setting": name, "overrides": ov, "steps": steps, "wall_s": wall, "ms_per_step": wall / (steps - 5) * 1e3, "overlap_p90_c": ovl, **fid.as_dict()}
        if sim.solver.scaling is not None:  # with mass scaling: the share of filings scaled at the end, and their median scale
            sc = sim.solver.scaling.scale.numpy()
            up = sc > 1.01
            row["scaled_share"] = float(up.mean())
            row["scaled_median"] = float(np.median(sc[up])) if up.any() else 1.0
        out.append(row)
        table.row(row)
    harness.write_json(a.json, out, harness.provenance(device, a, scene=a.scene, particles=a.particles, time=a.time))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
