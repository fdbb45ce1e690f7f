"""Overlaps of the touching filings in a trajectory's last frame, near the scene's wires and away from them.

    python benchmarks/pile_overlaps.py out/four_wires/trajectory.h5 [--frame K] [--near 3e-3] [--far 6e-3]

Every pair whose bounding spheres meet is measured with ``warpmag.geometry.ellipsoid_overlap``
(the true penetration depth); a depth is given in minor semi-axes c of the thinner filing. Pairs
are split by the distance of their midpoint from the nearest wire's axis where it meets the plate
(a scene without wires reports every pair as "far"). Prints median / p90 / max near and the p90 /
max far, the figures of docs/performance.md ("What throws the filings off", "Selective mass
scaling").
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy.spatial import cKDTree


def touching_overlaps(p, q, h, device="cpu"):
    """Pairs (i, j) of touching ellipsoids and their penetration depth in minor semi-axes c of the
    thinner one (float64 positions ``p``, quaternions ``q``, semi-axes ``h``)."""
    from warpmag.geometry import ellipsoid_overlap

    pairs = np.array(sorted(cKDTree(p).query_pairs(2.0 * h[:, 0].max())), dtype=np.int64).reshape(-1, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    keep = np.linalg.norm(p[i] - p[j], axis=1) < h[i, 0] + h[j, 0]
    i, j = i[keep], j[keep]
    c = ellipsoid_overlap(p[i], q[i], h[i], p[j], q[j], h[j], device=device, closest_points=False)
    depth = np.asarray(c.depth)
    touch = ~np.asarray(c.separated) & (depth > 0)
    i, j, depth = i[touch], j[touch], depth[touch]
    return i, j, depth / np.minimum(h[i, 2], h[j, 2])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trajectory")
    ap.add_argument("--frame", type=int, default=-1, help="frame index (default: the last)")
    ap.add_argument("--near", type=float, default=3e-3, help="'near a wire' radius [m]")
    ap.add_argument("--far", type=float, default=6e-3, help="'far from the wires' radius [m]")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    from warpmag.io_h5md import read_scene
    from warpmag.io_usd import read_h5md_frame

    scene = read_scene(args.trajectory)
    p, q, h, step, _ = read_h5md_frame(args.trajectory, args.frame)
    p, q, h = p.astype(np.float64), q.astype(np.float64), h.astype(np.float64)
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
    if near.any():
        print(f"near: median {np.median(rel[near]):.3f}  p90 {np.percentile(rel[near], 90):.3f}  max {rel[near].max():.2f} [c]")
    if far.any():
        print(f"far:  p90 {np.percentile(rel[far], 90):.4f}  max {rel[far].max():.3f} [c]")


if __name__ == "__main__":
    main()
