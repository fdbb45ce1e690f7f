"""The magnetic pull on a filing in two_solenoids' coils, in units of its weight.

    python tools/bore_lift.py [--scene FILE] [--raise 0.0005] [--json out.json]

A filing aligned with the field and carrying moment m is pulled with F = m grad|B| (m near
saturation, as in the bores: the median moment there at the end of the full-size run, 1.56e-5
A m^2). Prints F_z / W at heights above the card's top at points of the left coil's bore (its
centre, 12 mm off the axis, 10 mm along it either way: near the ends of a 30 mm coil), F_x / W
along the axis at its end, the in-plane pull toward the windings across the bore, |B| on the
axis at the strewn area's ends, and |B| over the strewn area outside the bores (a 0.5 mm grid at
a lying filing's centre): its median and the share under 0.5 and 1 mT. W is the weight of a
median filing (semi-axes 0.45, 0.08, 0.065 mm). ``--raise`` lifts both coils (the card's top is
0.5 mm above their axis as shipped; 0.0005 puts the axis in the card's top).

The figures of docs/performance-history.md (2026-12-14, "The moments' lag made the bores' filings tumble",
"two_solenoids: the coils' current, the card's height and friction") come from it with the
scene's 30 mm coils, shipped until 2026-12-15 (``python tools/solenoid_variant.py --length
0.03 --gap 0.04 --turns 400 --plate 0.2 0.12 --out ts30.toml``, then ``--scene ts30.toml``);
the default is the shipped scene.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

if not __package__:  # run as a file: the repository root on the path, for benchmarks.harness and tools.analysis
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from tools.analysis import bore_mask  # noqa: E402


def main(argv=None):
    ap = harness.parser(__doc__, device=False)
    ap.add_argument("--scene", default="two_solenoids", help="a scene name or TOML file with solenoids")
    ap.add_argument("--raise", dest="dz", type=float, default=0.0, help="lift the coils by this much [m]")
    ap.add_argument("--moment", type=float, default=1.56e-5, help="the filing's moment [A m^2]")
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    from warpmag.fields import Solenoid, Superposition
    from warpmag.scene import load_scene

    scene = load_scene(args.scene)
    sol = [s for s in scene.sources if s.type == "solenoid"]
    field = Superposition([Solenoid(np.add(s.center, [0.0, 0.0, args.dz]), s.axis, s.radius, s.length, s.turns, s.current) for s in sol])
    z0 = scene.plate.z
    weight = scene.particles.density * 9.81 * 4.0 / 3.0 * np.pi * 0.45e-3 * 0.08e-3 * 0.065e-3

    def pull(p):
        b, g = field.field_and_gradient(np.atleast_2d(p))
        u = b[0] / np.linalg.norm(b[0])
        return np.linalg.norm(b[0]), args.moment * (g[0].T @ u) / weight

    heights = (0.06e-3, 0.3e-3, 0.6e-3, 1.0e-3, 2.0e-3, 5.0e-3)
    xc = sol[0].center[0]
    print(f"coils' axis {(sol[0].center[2] + args.dz - z0) * 1e3:+.2f} mm from the card's top; W = {weight:.3g} N")
    print("| point (x, y) [mm] | \\|B\\| [mT] | " + " | ".join(f"F_z / W at {h * 1e3:g} mm" for h in heights) + " |")
    print("| --- | ---: | " + " | ".join("---:" for _ in heights) + " |")
    rows = []
    for dx, y in ((0.0, 0.0), (0.0, 0.012), (-0.010, 0.0), (0.010, 0.0), (-0.010, 0.012)):
        vals = [pull([xc + dx, y, z0 + h]) for h in heights]
        print(f"| {(xc + dx) * 1e3:.0f}, {y * 1e3:.0f} | {vals[0][0] * 1e3:.0f} | " + " | ".join(f"{v[1][2]:+.2f}" for v in vals) + " |")
        rows.append({"x_mm": (xc + dx) * 1e3, "y_mm": y * 1e3, "B_mT": vals[0][0] * 1e3, "Fz_over_W": {f"{h * 1e3:g} mm": float(v[1][2]) for h, v in zip(heights, vals)}})
    end = xc - 0.5 * sol[0].length
    bmag, f = pull([end, 0.0, z0 + 0.06e-3])
    print(f"along the axis at the coil's end (x = {end * 1e3:.0f} mm): |B| {bmag * 1e3:.0f} mT, F_x / W {abs(f[0]):.0f}")
    axis_end = {"x_mm": end * 1e3, "B_mT": bmag * 1e3, "Fx_over_W": float(abs(f[0]))}
    across = []
    for y in (0.0, 0.006, 0.012):
        bmag, f = pull([xc, y, z0 + 0.06e-3])
        print(f"across the bore at the card, y = {y * 1e3:.0f} mm: |B| {bmag * 1e3:.1f} mT, F_y / W {f[1]:+.1f}")
        across.append({"y_mm": y * 1e3, "B_mT": bmag * 1e3, "Fy_over_W": float(f[1])})

    (x0, x1), (y0, y1) = scene.strew.x, scene.strew.y
    ends = np.linalg.norm(field.field(np.array([[x0, 0.0, z0 + 0.06e-3], [x1, 0.0, z0 + 0.06e-3]])), axis=1) * 1e3
    print(f"on the axis at the strewn area's ends (x = {x0 * 1e3:.0f}, {x1 * 1e3:.0f} mm): |B| {ends[0]:.1f}, {ends[1]:.1f} mT")
    gx, gy = np.meshgrid(np.arange(x0, x1 + 1e-9, 5e-4), np.arange(y0, y1 + 1e-9, 5e-4))
    grid = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z0 + 0.06e-3)])
    outside = ~bore_mask(grid, field.sources())
    bg = np.linalg.norm(field.field(grid[outside]), axis=1) * 1e3
    print(f"strewn area outside the bores ({outside.mean():.1%} of it): |B| median {np.median(bg):.2f} mT, under 0.5 mT {np.mean(bg < 0.5):.1%}, under 1 mT {np.mean(bg < 1.0):.1%}")
    outside_stats = {"share": float(outside.mean()), "B_median_mT": float(np.median(bg)), "under_0.5mT": float(np.mean(bg < 0.5)), "under_1mT": float(np.mean(bg < 1.0))}
    meta = harness.provenance(None, args, weight_N=float(weight), axis_from_card_mm=(sol[0].center[2] + args.dz - z0) * 1e3)
    harness.write_json(args.json, rows, meta, axis_end=axis_end, across_bore=across, strew_ends_B_mT=[float(e) for e in ends], outside_bores=outside_stats)


if __name__ == "__main__":
    main()
