"""How far a filing lying on the plate stands up into a field that leaves the plate.

    python tools/oblique_field.py [--scene bar_magnet] [--fields 2 3 5 10 20] [--elevation 20]
        [--particles 60] [--steps 4000] [--device cpu] [--json out.json]

Runs the scene's filings (shapes, material, contact law, drag, time step) in a uniform field of
each strength [mT] rising out of the plate at ``--elevation`` degrees, strewn sparsely over the
scene's strewn area (60 filings over 94 x 64 mm in bar_magnet: each alone, no chains), and prints
the median elevation of the filings' long axes and the metric's median / p90 angle to the field.
An isolated filing tilts up until the field's torque on it balances gravity's about its lower
tip, so it lags the field's elevation by an angle that grows with its length and falls as |B|^2
grows; docs/performance.md ("Fine filings") sets these against the filings of the full scene,
which chains hold flat.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

if not __package__:  # run as a file: the repository root on the path, for benchmarks.harness
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402


def main(argv=None):
    ap = harness.parser(__doc__)
    ap.add_argument("--scene", default="bar_magnet", help="built-in scene name or scene file")
    ap.add_argument("--fields", type=float, nargs="+", default=[2.0, 3.0, 5.0, 10.0, 20.0], help="|B| [mT]")
    ap.add_argument("--elevation", type=float, default=20.0, help="the field's angle out of the plate [deg]")
    ap.add_argument("--particles", type=int, default=60)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    args.device = harness.setup(args)

    import warpmag
    from warpmag.strew import quat_rotate_np

    el = math.radians(args.elevation)
    rows = []
    for bmt in args.fields:
        b = bmt * 1e-3
        src = [{"type": "uniform", "B": [b * math.cos(el), 0.0, b * math.sin(el)]}]
        scene = warpmag.load_scene(args.scene, overrides={"sources": src, "colliders": [], "simulation.steps": args.steps})
        sim = warpmag.Simulation(scene, particles=args.particles, device=args.device, seed=args.seed)
        sim.run(progress=False)
        fi = sim.fidelity()
        ex = quat_rotate_np(sim.snapshot().orientations.astype(np.float64), np.broadcast_to([1.0, 0.0, 0.0], (args.particles, 3)))
        fel = np.degrees(np.arcsin(np.clip(np.abs(ex[:, 2]), 0.0, 1.0)))
        rows.append({"B_mT": bmt, "field_elevation_deg": args.elevation, "filing_elevation_median_deg": float(np.median(fel)), **fi.as_dict()})
    cols = [
        harness.Column("|B| [mT]", "B_mT", ".1f"),
        harness.Column("elevation [deg]", "field_elevation_deg", ".1f"),
        harness.Column("filing elevation median", "filing_elevation_median_deg", ".1f"),
        harness.Column("angle median / p90 [deg]", lambda r: f"{r['median_angle_deg']:.1f} / {r['p90_angle_deg']:.1f}", align="right"),
        harness.Column("on the plate", "on_plate", "d"),
    ]
    harness.print_table(rows, cols)
    harness.write_json(args.json, rows, harness.provenance(args.device, args))


if __name__ == "__main__":
    main()
