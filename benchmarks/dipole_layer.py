"""The plate layer on which bench_dipole.py and bench_far_field.py time the dipole interactions.

``plate_layer``: ``warpmag.reference.samples.sample_plate_layer`` (jittered square lattice, slab 0.2 pitch
thick, moments along a smooth field) rounded to float32, on the device, with the float64 O(N^2)
field and force at a sample of the particles. ``time_forces``: ``DipoleInteractions.forces``
after one untimed call (JIT, allocation), with its per-stage times.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from benchmarks import harness


@dataclass
class Layer:
    x: np.ndarray  # positions [m], float32 values in float64
    m: np.ndarray  # moments [A m^2], likewise
    px: wp.array
    pm: wp.array
    targets: np.ndarray  # sampled particles
    b_ref: np.ndarray  # float64 O(N^2) field at the targets
    f_ref: np.ndarray  # and force
    ref_seconds: float  # host time of the two reference sums


def plate_layer(n: int, spacing: float, sample: int, device, rng: np.random.Generator) -> Layer:
    from warpmag.reference.dipole_sums import dipole_fields_direct, dipole_forces_direct
    from warpmag.reference.samples import sample_plate_layer

    x, m = sample_plate_layer(n, spacing, rng)
    x = x.astype(np.float32).astype(np.float64)
    m = m.astype(np.float32).astype(np.float64)
    px = wp.array(x, dtype=wp.vec3, device=device)
    pm = wp.array(m, dtype=wp.vec3, device=device)
    targets = np.sort(rng.choice(n, size=min(n, sample), replace=False))
    t0 = time.perf_counter()
    b_ref, _ = dipole_fields_direct(x, m, targets=targets)
    f_ref, _ = dipole_forces_direct(x, m, targets=targets)
    return Layer(x, m, px, pm, targets, b_ref, f_ref, time.perf_counter() - t0)


def time_forces(dip, layer: Layer, repeat: int, device, far: bool):
    """``(seconds per call, {stage: ms per call}, forces, total field)`` of ``dip.forces`` on the
    layer (``far``: the interactions have a far field, whose sum with the near one is the field)."""
    dip.forces(layer.px, layer.pm)  # JIT + allocation
    dip.stage_times.clear()
    with harness.timer(device) as t:
        for _ in range(repeat):
            f, _ = dip.forces(layer.px, layer.pm)
    b = dip._field if far else dip._near_field
    return t.seconds / repeat, {k: 1e3 * v / repeat for k, v in dip.stage_times.items()}, f, b
