"""Overlaps of the touching filings in a trajectory's last frame, near the scene's wires and away from them.

    python tools/pile_overlaps.py out/four_wires/trajectory.h5 [--frame K] [--near 3e-3] [--far 6e-3] [--json out.json]

Every pair whose bounding spheres meet is measured with ``warpmag.geometry.ellipsoid_overlap``
(the true penetration depth); a depth is given in minor semi-axes c of the thinner filing. Pairs
are split by the distance of their midpoint from the nearest wire's axis where it meets the plate
(a scene without wires reports every pair as "far"). Prints median / p90 / max near and the p90 /
max far, the figures of docs/performance-history.md (2026-12-14, "What throws the filings off")
and docs/performance.md ("Selective mass scaling and the time step").
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

if not __package__:  # run as a file: the repository root on the path, for benchmarks.harness and tools.analysis
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from tools.analysis import read_frame, touching_overlaps  # noqa: E402


def main(argv=None):
    ap = harness.parser(__doc__)
    ap.add_argument("trajectory")
    ap.add_argument("--frame", type=int, default=-1, help="frame index (default: the last)")
    ap.add_argument("--near", type=float, default=3e-3, help="'near a wire' radius [m]")
    ap.add_argument("--far", type=float, default=6e-3, help="'far from the wires' radius [m]")
    args = ap.parse_args(argv)
    args.device = harness.setup(args)

    scene, p, q, h, step = read_frame(args.trajectory, args.frame)
    i, j, rel = touching_overlaps(p, q, h, device=args.device)
    wires = []
    for s in scene.sources:
        if s.type == "wire":
            a, b = np.asarray(s.start, float), np.asarray(s.end, float)
            if abs(b[2] - a[2]) > 0:
                u = (scene.plate.z - a[2]) / (b[2] - a[2])
                wires.append(a[:2] + u * (b[:2] - a[:2]))
    mid = 0.5 * (p[i, :2] + p[j, :2])
    if wires:
        dist = np.min(np.linalg.norm(mid[:, None, :] - np.asarray(wires)[None], axis=2), axis=1)
    else:
        dist = np.full(len(mid), np.inf)
    near, far = dist < args.near, dist > args.far
    print(f"step {step}: {len(i)} touching pairs, {near.sum()} within {args.near * 1e3:g} mm of a wire")
    rows = []
    if near.any():
        print(f"near: median {np.median(rel[near]):.3f}  p90 {np.percentile(rel[near], 90):.3f}  max {rel[near].max():.2f} [c]")
        rows.append({"where": "near", "pairs": int(near.sum()), "median_c": float(np.median(rel[near])), "p90_c": float(np.percentile(rel[near], 90)), "max_c": float(rel[near].max())})
    if far.any():
        print(f"far:  p90 {np.percentile(rel[far], 90):.4f}  max {rel[far].max():.3f} [c]")
        rows.append({"where": "far", "pairs": int(far.sum()), "median_c": float(np.median(rel[far])), "p90_c": float(np.percentile(rel[far], 90)), "max_c": float(rel[far].max())})
    meta = harness.provenance(args.device, args, trajectory=str(args.trajectory), step=int(step), touching_pairs=int(len(i)))
    harness.write_json(args.json, rows, meta)


if __name__ == "__main__":
    main()
