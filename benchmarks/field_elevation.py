"""How far a scene's applied field leaves the plate: |B| and its elevation over the strewn area.

    python benchmarks/field_elevation.py bar_magnet [my_scene.toml ...] [--points 20000]

Filings lying on the plate can follow only the field's part in the plate's plane; where B rises
out of the plate by an angle e, a flat filing's 3-D angle to B is at least e. Samples the strew
rectangle at the height of a resting filing (0.1 mm), and prints the median and 10th percentile
of |B| and the median and 90th percentile of the elevation asin(|B_z| / |B|) where |B| is at
least 5 % of its median (the fidelity metric's floor), and the same in the weak half (|B| under
10 mT).
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", help="built-in scene names or scene files")
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--height", type=float, default=0.1e-3, help="height above the plate [m]")
    args = ap.parse_args(argv)
    from warpmag.scene import load_scene

    print(f"{'scene':28s} {'|B| med [mT]':>12s} {'p10':>6s} {'elev med [deg]':>14s} {'p90':>6s} {'weak share':>10s} {'weak elev med':>13s}")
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
        weak_el = f"{np.median(el[weak]):13.1f}" if weak.any() else f"{'-':>13s}"
        print(
            f"{name[-28:]:28s} {np.median(bn) * 1e3:12.1f} {np.percentile(bn, 10) * 1e3:6.1f} {np.median(el):14.1f} "
            f"{np.percentile(el, 90):6.1f} {weak.mean():10.2f} {weak_el}"
        )


if __name__ == "__main__":
    main()
