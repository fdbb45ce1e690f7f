"""The magnetic pull on a filing in two_solenoids' coils, in units of its weight.

    python benchmarks/bore_lift.py [--raise 0.0005]

A filing aligned with the field and carrying moment m is pulled with F = m grad|B| (m near
saturation, as in the bores: the median moment there at the end of the full-size run, 1.56e-5
A m^2). Prints F_z / W at heights above the card's top at points of the left coil's bore (its
centre, off the axis, near its ends), F_x / W along the axis at its end, and the in-plane pull
toward the windings across the bore; W is the weight of a median filing (semi-axes 0.45, 0.08,
0.065 mm). ``--raise`` lifts both coils (the card's top is 0.5 mm above their axis as shipped;
0.0005 puts the axis in the card's top). The figures of docs/performance.md ("The moments' lag
made the bores' filings tumble", "two_solenoids: the coils' current, the card's height and
friction") come from it.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--raise", dest="dz", type=float, default=0.0, help="lift the coils by this much [m]")
    ap.add_argument("--moment", type=float, default=1.56e-5, help="the filing's moment [A m^2]")
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.quiet = True
    from warpmag.fields import Solenoid, Superposition
    from warpmag.scene import load_scene

    scene = load_scene("two_solenoids")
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
    for dx, y in ((0.0, 0.0), (0.0, 0.012), (-0.010, 0.0), (0.010, 0.0), (-0.010, 0.012)):
        vals = [pull([xc + dx, y, z0 + h]) for h in heights]
        print(f"| {(xc + dx) * 1e3:.0f}, {y * 1e3:.0f} | {vals[0][0] * 1e3:.0f} | " + " | ".join(f"{v[1][2]:+.2f}" for v in vals) + " |")
    end = xc - 0.5 * sol[0].length
    bmag, f = pull([end, 0.0, z0 + 0.06e-3])
    print(f"along the axis at the coil's end (x = {end * 1e3:.0f} mm): |B| {bmag * 1e3:.0f} mT, F_x / W {abs(f[0]):.0f}")
    for y in (0.0, 0.006, 0.012):
        bmag, f = pull([xc, y, z0 + 0.06e-3])
        print(f"across the bore at the card, y = {y * 1e3:.0f} mm: |B| {bmag * 1e3:.1f} mT, F_y / W {f[1]:+.1f}")


if __name__ == "__main__":
    main()
