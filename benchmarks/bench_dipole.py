"""Dipole interactions: speed vs error of near field only, cell far field (direct, FFT) and O(N^2).

Command: python benchmarks/bench_dipole.py --device cpu --n 2000 5000 [--json out.json]

For each N the particles form a plate-like layer (``warpmag.dipole.sample_plate_layer``: jittered
square lattice of pitch ``--spacing``, slab 0.2 pitch thick, moments along a smooth field). Each
method runs once untimed (JIT, allocation), then ``--repeat`` timed evaluations of
``DipoleInteractions.forces`` with per-stage device synchronisation. Errors are relative RMS of
B (= of H, since H = B/mu0) and of F against the float64 numpy O(N^2) sum, over at most
``--sample`` particles.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time

import numpy as np
import warp as wp

from warpmag.dipole import (
    DipoleInteractions,
    dipole_fields_all_pairs,
    dipole_fields_direct,
    dipole_forces_direct,
    sample_plate_layer,
)

METHODS = (
    ("near only", dict(far_field="none")),
    ("cells direct", dict(far_field="cells")),
    ("cells direct, constant", dict(far_field="cells", far_assign="constant")),
    ("cells FFT", dict(far_field="fft")),
)


def _rel_rms(a, b):
    return float(np.sqrt(np.sum((a - b) ** 2) / np.sum(b**2)))


def _git_commit():
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def bench_one(n, spacing, cell, repeat, sample, device, rng):
    x, m = sample_plate_layer(n, spacing, rng)
    x = x.astype(np.float32).astype(np.float64)
    m = m.astype(np.float32).astype(np.float64)
    px = wp.array(x, dtype=wp.vec3, device=device)
    pm = wp.array(m, dtype=wp.vec3, device=device)
    targets = np.sort(rng.choice(n, size=min(n, sample), replace=False))
    t0 = time.perf_counter()
    b_ref, _ = dipole_fields_direct(x, m, targets=targets)
    f_ref, _ = dipole_forces_direct(x, m, targets=targets)
    numpy_ms = 1e3 * (time.perf_counter() - t0) * n / len(targets)
    rows = []
    h = cell * spacing
    for name, kw in METHODS:
        dip = DipoleInteractions(h, device=device, profile=True, **kw)
        dip.forces(px, pm)  # JIT + allocation
        dip.stage_times.clear()
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        for _ in range(repeat):
            f, _ = dip.forces(px, pm)
        wp.synchronize_device(device)
        total = (time.perf_counter() - t0) / repeat
        st = {k: 1e3 * v / repeat for k, v in dip.stage_times.items()}
        b = dip._field if kw["far_field"] != "none" else dip._near_field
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
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(repeat):
        out = dipole_fields_all_pairs(px, pm)
    wp.synchronize_device(device)
    total = (time.perf_counter() - t0) / repeat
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


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--n", type=int, nargs="+", default=[2000, 5000])
    p.add_argument("--spacing", type=float, default=1.0e-3, help="lattice pitch of the layer [m]")
    p.add_argument("--cell", type=float, default=2.0, help="cell size h in units of the pitch")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--sample", type=int, default=2000, help="particles checked against the float64 sum")
    p.add_argument("--seed", type=int, default=42)
    p.add_argument("--json", default=None, help="write results to this file")
    args = p.parse_args(argv)
    wp.config.quiet = True
    wp.init()
    rng = np.random.default_rng(args.seed)
    rows = []
    for n in args.n:
        rows += bench_one(n, args.spacing, args.cell, args.repeat, args.sample, args.device, rng)
    hdr = (
        f"{'N':>7} {'method':24} {'total ms':>9} {'grid':>7} {'bin':>7} {'near':>8} {'cells':>7} {'far':>8} "
        f"{'|Omega|':>7} {'M':>6} {'err B':>8} {'err F':>8}"
    )
    print(f"device {wp.get_device(args.device).name}, h = {args.cell} x {args.spacing} m")
    print(hdr)
    for r in rows:
        def c(k):
            v = r.get(k)
            return f"{v:7.2f}" if isinstance(v, float) else f"{'':>7}"

        m_count = r.get("cell_count")
        print(
            f"{r['n']:>7} {r['method']:24} {r['total_ms']:9.2f} {c('grid_build_ms')} {c('bin_ms')} "
            f"{c('near_ms'):>8} {c('cells_ms')} {c('far_ms'):>8} {r['neighbors_mean']:7.1f} "
            f"{'' if m_count is None else m_count:>6} {r['err_B']:8.1e} {r['err_F']:8.1e}"
        )
    if args.json:
        meta = dict(
            warp=wp.config.version,
            device=wp.get_device(args.device).name,
            commit=_git_commit(),
            precision="float32 pairs, float64 sums; FFT float64 on host",
            args=vars(args),
        )
        with open(args.json, "w") as fh:
            json.dump(dict(meta=meta, rows=rows), fh, indent=2)


if __name__ == "__main__":
    main()
