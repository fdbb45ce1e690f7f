"""Where a frame's alignment comes from: the run's fidelity metric binned by |B| and by solenoid bore.

    python tools/binned_alignment.py out/two_solenoids/trajectory.h5 [--frame K] [--json out.json]

Takes the filings the metric counts (``warpmag.metrics.fidelity``: on the plate, over it, where
|B| is not negligible) and splits them into those over the plate inside a solenoid's bore (within
any solenoid source's radius of its axis and half its length of its centre; scenes without
solenoids have none) and those outside it, binned by |B|. Prints count, median and p90 of the
angle to the field per bin and how many lie over 15 degrees (the p90 goal), and over the whole
plate how many filings are inside the bores and above the plate there (risen, or piled more
than four major semi-axes high), and the share of 3 mm squares of the strewn area with no filing
lying on the plate. The tables of docs/performance.md ("two_solenoids at full
size") come from it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

if not __package__:  # run as a file: the repository root on the path, for benchmarks.harness and tools.analysis
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from tools.analysis import bore_mask, read_frame  # noqa: E402

BINS_MT = (0.0, 0.5, 1.0, 2.0, 5.0, 20.0, np.inf)


def main(argv=None):
    ap = harness.parser(__doc__, device=False)
    ap.add_argument("trajectory")
    ap.add_argument("--frame", type=int, default=-1, help="frame index (default: the last)")
    args = ap.parse_args(argv)

    from warpmag.metrics import alignment_angles, counted_filings, fidelity

    scene, pos, quat, axes, step = read_frame(args.trajectory, args.frame)
    fi = fidelity(pos, quat, axes, scene)
    print(f"step {step}: {fi.summary()}")

    sel = counted_filings(pos, axes, scene)  # the metric's own selection
    idx, b = sel.index, sel.field
    bn = np.linalg.norm(b, axis=1)
    ang = alignment_angles(quat[idx], b)
    over = sel.inside & ~sel.below
    on = sel.on
    z0 = scene.plate.z
    bore = bore_mask(pos, scene.field.sources())
    in_bore = bore[idx]

    rows = [("inside the bores", in_bore)]
    for lo, hi in zip(BINS_MT[:-1], BINS_MT[1:]):
        label = f"outside, |B| {lo:g}-{hi:g} mT" if np.isfinite(hi) else f"outside, |B| > {lo:g} mT"
        rows.append((label, ~in_bore & (bn * 1e3 >= lo) & (bn * 1e3 < hi)))
    rows.append(("all outside", ~in_bore))
    rows.append(("all counted", np.ones(len(idx), bool)))
    print("| where | filings | median [deg] | p90 [deg] | over 15 deg (share of all counted) |\n| --- | ---: | ---: | ---: | ---: |")
    out = []
    for label, sel in rows:
        if sel.any():
            bad = int((ang[sel] > 15.0).sum())
            print(f"| {label} | {int(sel.sum()):,} | {np.median(ang[sel]):.1f} | {np.percentile(ang[sel], 90):.1f} | {bad:,} ({bad / len(ang):.1%}) |")
            out.append({"where": label, "filings": int(sel.sum()), "median_deg": float(np.median(ang[sel])), "p90_deg": float(np.percentile(ang[sel], 90)), "over_15_deg": bad, "over_15_share": bad / len(ang)})
    # bare glass: the share of 3 mm squares of the strewn area with no filing lying on the plate
    # (the poles' and windings' pull clears the ground around them)
    ex = np.arange(scene.strew.x[0], scene.strew.x[1] + 1e-9, 3e-3)
    ey = np.arange(scene.strew.y[0], scene.strew.y[1] + 1e-9, 3e-3)
    cells, _, _ = np.histogram2d(pos[on, 0], pos[on, 1], bins=[ex, ey])
    print(f"empty 3 mm cells of the strewn area: {(cells == 0).mean():.1%}")
    bores = {}
    if bore.any():
        zb = pos[over & bore, 2] - z0
        print(
            f"over the plate inside the bores: {int((over & bore).sum()):,} filings, {int((over & bore & ~on).sum()):,} above the"
            f" plate (height median {np.median(zb) * 1e3 if zb.size else float('nan'):.2f} mm, max {zb.max() * 1e3 if zb.size else float('nan'):.2f} mm)"
        )
        bores = {"over_plate": int((over & bore).sum()), "above_plate": int((over & bore & ~on).sum()),
                 "height_median_mm": float(np.median(zb) * 1e3) if zb.size else None, "height_max_mm": float(zb.max() * 1e3) if zb.size else None}  # fmt: skip
    meta = harness.provenance(None, args, trajectory=str(args.trajectory), step=int(step))
    harness.write_json(args.json, out, meta, fidelity=fi.as_dict(), empty_cell_share=float((cells == 0).mean()), bores=bores)


if __name__ == "__main__":
    main()
