"""How far a scene's applied field leaves the plate: |B| and its elevation over the strewn area.

    python tools/field_elevation.py bar_magnet [my_scene.toml ...] [--points 20000] [--json out.json]

Filings lying on the plate can follow only the field's part in the plate's plane; where B rises
out of the plate by an angle e, a flat filing's 3-D angle to B is at least e. Samples the strew
rectangle at the height of a resting filing (0.1 mm), and prints the median and 10th percentile
of |B| and the median and 90th percentile of the elevation asin(|B_z| / |B|) where |B| is at
least 5 % of its median (the fidelity metric's floor), and the same in the weak half (|B| under
10 mT).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

if not __package__:  # run as a file: the repository root on the path, for benchmarks.harness
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402


def main(argv=None):
    ap = harness.parser(__doc__, device=False)
    ap.add_argument("scenes", nargs="+", help="built-in scene names or scene files")
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--height", type=float, default=0.1e-3, help="height above the plate [m]")
    args = ap.parse_args(argv)
    from warpmag.scene import load_scene

    rows = []
    for name in args.scenes:
        sc = load_scene(name)
        rng = np.random.default_rng(0)
        n = args.points
        pts = np.stack([rng.uniform(*sc.strew.x, n), rng.uniform(*sc.strew.y, n), np.full(n, sc.plate.z + args.height)], 1)
        b = sc.field.field(pts)
        bn = np.linalg.norm(b, axis=1)
        keep = bn >= 0.05 * np.median(bn)
        el = np.degrees(np.arcsin(np.clip(np.abs(b[keep, 2]) / bn[keep], 0.0, 1.0)))
        weak = (bn < 10e-3)[keep]
        rows.append({"scene": name, "B_median_mT": float(np.median(bn) * 1e3), "B_p10_mT": float(np.percentile(bn, 10) * 1e3), "elevation_median_deg": float(np.median(el)),
                     "elevation_p90_deg": float(np.percentile(el, 90)), "weak_share": float(weak.mean()), "weak_elevation_median_deg": float(np.median(el[weak])) if weak.any() else None})  # fmt: skip
    cols = [
        harness.Column("scene", lambda r: r["scene"][-28:]),
        harness.Column("|B| med [mT]", "B_median_mT", ".1f"),
        harness.Column("p10", "B_p10_mT", ".1f"),
        harness.Column("elev med [deg]", "elevation_median_deg", ".1f"),
        harness.Column("p90", "elevation_p90_deg", ".1f"),
        harness.Column("weak share", "weak_share", ".2f"),
        harness.Column("weak elev med", "weak_elevation_median_deg", ".1f", missing="-"),
    ]
    harness.print_table(rows, cols)
    harness.write_json(args.json, rows, harness.provenance(None, args))


if __name__ == "__main__":
    main()
