"""What the analysis tools (and benchmarks/bench_settings.py) share: one frame of a trajectory,
the solenoid bores of a scene, and the overlaps of touching filings.

Imported as ``from tools.analysis import ...``; the scripts of tools/ put the repository root on
the path when they run as files.
"""

from __future__ import annotations

import numpy as np


def read_frame(trajectory, frame: int = -1):
    """``(scene, positions, orientations, semi_axes, step)`` of one frame of an H5MD trajectory,
    the arrays in float64 (``frame`` -1: the last)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no greeting, no module-load lines
    from warpmag.io.h5md import read_h5md_frame, read_scene

    scene = read_scene(trajectory)
    p, q, h, step, _ = read_h5md_frame(trajectory, frame)
    return scene, p.astype(np.float64), q.astype(np.float64), h.astype(np.float64), step


def bore_mask(pos: np.ndarray, sources) -> np.ndarray:
    """True where a point lies within a solenoid's cylinder (radius, length)."""
    from warpmag.fields import Solenoid

    inside = np.zeros(len(pos), bool)
    for s in sources:
        if isinstance(s, Solenoid):
            rel = pos - s.center
            z = rel @ s.axis
            rho = np.linalg.norm(rel - z[:, None] * s.axis[None, :], axis=1)
            inside |= (np.abs(z) <= 0.5 * s.length) & (rho <= s.radius)
    return inside


def touching_overlaps(p, q, h, device="cpu"):
    """Pairs (i, j) of touching ellipsoids and their penetration depth in minor semi-axes c of the
    thinner one (float64 positions ``p``, quaternions ``q``, semi-axes ``h``)."""
    from scipy.spatial import cKDTree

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
