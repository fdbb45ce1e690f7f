"""Dipole interactions: speed vs error of near field only, cell far field (direct, FFT) and O(N^2).

Command: python benchmarks/bench_dipole.py --device cpu --n 2000 5000 [--json out.json]

For each N the particles form a plate-like layer (``warpmag.reference.samples.sample_plate_layer``: jittered
square lattice of pitch ``--spacing``, slab 0.2 pitch thick, moments along a smooth field). Each
method runs once untimed (JIT, allocation), then ``--repeat`` timed evaluations of
``DipoleInteractions.forces`` with per-stage device synchronisation. Errors are relative RMS of
B (= of H, since H = B/mu0) and of F against the float64 numpy O(N^2) sum, over at most
``--sample`` particles.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import warp as wp

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from benchmarks.dipole_layer import plate_layer, time_forces  # noqa: E402
from benchmarks.harness import rel_rms as _rel_rms  # noqa: E402
from warpmag.dipole import DipoleInteractions  # noqa: E402
from warpmag.reference.dipole_sums import dipole_fields_all_pairs  # noqa: E402

METHODS = (
    ("near only", dict(far_field="none")),
    ("cells direct", dict(far_field="cells")),
    ("cells direct, constant", dict(far_field="cells", far_assign="constant")),
    ("cells FFT", dict(far_field="fft")),
)


def bench_one(n, spacing, cell, repeat, sample, device, rng):
    layer = plate_layer(n, spacing, sample, device, rng)
    px, pm, targets, b_ref, f_ref = layer.px, layer.pm, layer.targets, layer.b_ref, layer.f_ref
    numpy_ms = 1e3 * layer.ref_seconds * n / len(targets)
    rows = []
    h = cell * spacing
    for name, kw in METHODS:
        dip = DipoleInteractions(h, device=device, profile=True, **kw)
        total, st, f, b = time_forces(dip, layer, repeat, device, far=kw["far_field"] != "none")
        rows.append(
            dict(
                n=n,
                method=name,
                total_ms=1e3 * total,
                grid_build_ms=st.get("grid_build", 0.0),
                bin_ms=st.get("bin", 0.0),
                near_ms=st.get("near", 0.0),
                cells_ms=st.get("cells", 0.0),
                far_ms=st.get("far", 0.0),
                assign_ms=st.get("assign", 0.0) + st.get("forces", 0.0),
                neighbors_mean=float(dip.neighbor_count.numpy().mean()),
                cell_count=len(dip.cells()["coord"]) if kw["far_field"] != "none" else None,
                err_B=_rel_rms(b.numpy()[targets].astype(np.float64), b_ref),
                err_F=_rel_rms(f.numpy()[targets].astype(np.float64), f_ref),
            )
        )
    dipole_fields_all_pairs(px, pm)  # JIT
    with harness.timer(device) as t:
        for _ in range(repeat):
            out = dipole_fields_all_pairs(px, pm)
    total = t.seconds / repeat
    rows.append(
        dict(
            n=n,
            method="O(N^2) Warp",
            total_ms=1e3 * total,
            neighbors_mean=float(n - 1),
            err_B=_rel_rms(out[0].numpy()[targets].astype(np.float64), b_ref),
            err_F=_rel_rms(out[2].numpy()[targets].astype(np.float64), f_ref),
        )
    )
    rows.append(
        dict(n=n, method="O(N^2) numpy f64", total_ms=numpy_ms, neighbors_mean=float(n - 1), err_B=0.0, err_F=0.0)
    )
    return rows


def _ms(v):
    return f"{v:.2f}" if isinstance(v, float) else ""


COLUMNS = [
    harness.Column("N", "n", "d"),
    harness.Column("method", "method"),
    harness.Column("total ms", "total_ms", ".2f"),
    harness.Column("grid", "grid_build_ms", _ms),
    harness.Column("bin", "bin_ms", _ms),
    harness.Column("near", "near_ms", _ms),
    harness.Column("cells", "cells_ms", _ms),
    harness.Column("far", "far_ms", _ms),
    harness.Column("|Omega|", "neighbors_mean", ".1f"),
    harness.Column("M", "cell_count", "d"),
    harness.Column("err B", "err_B", ".1e"),
    harness.Column("err F", "err_F", ".1e"),
]


def main(argv=None):
    p = harness.parser(__doc__)
    p.add_argument("--n", type=int, nargs="+", default=[2000, 5000])
    p.add_argument("--spacing", type=float, default=1.0e-3, help="lattice pitch of the layer [m]")
    p.add_argument("--cell", type=float, default=2.0, help="cell size h in units of the pitch")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--sample", type=int, default=2000, help="particles checked against the float64 sum")
    p.add_argument("--seed", type=int, default=42)
    args = p.parse_args(argv)
    args.device = harness.setup(args)
    rng = np.random.default_rng(args.seed)
    rows = []
    for n in args.n:
        rows += bench_one(n, args.spacing, args.cell, args.repeat, args.sample, args.device, rng)
    print(f"device {wp.get_device(args.device).name}, h = {args.cell} x {args.spacing} m")
    harness.print_table(rows, COLUMNS)
    harness.write_json(args.json, rows, harness.provenance(args.device, args, precision="float32 pairs, float64 sums; FFT float64 on host"))


if __name__ == "__main__":
    main()
