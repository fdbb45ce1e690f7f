"""Test data: particle layers for the dipole tests and benchmarks."""

from __future__ import annotations

import numpy as np


def sample_plate_layer(
    particle_count: int, spacing: float, rng: np.random.Generator, moment: float = 1.0e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Plate-like test layer: jittered square lattice in a thin slab, moments along a smooth field.

    Particles sit on a square lattice of pitch ``spacing`` [m] in x, y, jittered by up to
    +-0.3 spacing (so no two are closer than 0.4 spacing in plane), with z uniform in
    [0, 0.2 spacing]. Moments [A·m²] have magnitude ``moment`` +-20 % and follow a smoothly
    tilting direction (up to ~35 degrees from +z), plus 5 % isotropic noise: the state of
    filings magnetised by a smooth external field.

    Returns:
        ``(positions (N, 3) [m], moments (N, 3) [A·m²])``, float64.
    """
    n = int(particle_count)
    k = int(np.ceil(np.sqrt(n)))
    ij = np.stack(np.meshgrid(np.arange(k), np.arange(k), indexing="ij"), -1).reshape(-1, 2)[:n].astype(np.float64)
    xy = (ij + 0.5 + rng.uniform(-0.3, 0.3, (n, 2))) * spacing
    x = np.column_stack([xy, rng.uniform(0.0, 0.2 * spacing, n)])
    size = k * spacing
    tilt = 0.6 * np.sin(2.0 * np.pi * x[:, 0] / size) * np.cos(np.pi * x[:, 1] / size)
    azim = np.pi * x[:, 1] / size
    u = np.column_stack([np.sin(tilt) * np.cos(azim), np.sin(tilt) * np.sin(azim), np.cos(tilt)])
    m = moment * (u * rng.uniform(0.8, 1.2, n)[:, None] + 0.05 * rng.normal(size=(n, 3)))
    return x, m
