"""Write a variant of the two_solenoids scene with other coils or another card (the tuning runs of docs/performance.md).

    python tools/solenoid_variant.py --radius 0.015 --length 0.06 --gap 0.03 --turns 600 \\
        --current 6 --plate 0.24 0.12 --out ts_variant.toml

Takes scenes/two_solenoids.toml (or ``--base``), keeps everything before its first ``[[sources]]``
entry and replaces the coils and their windings: two coaxial solenoids on the x axis, ``--gap``
apart end to end, their axis ``--axis-z`` from the card's top, each wound as seven solid slabs
(``--shell`` thick radially, the winding's length plus the shell long) every 30 degrees over the
half above the card, centred on the current sheet's radius as in the shipped scene. ``--plate``
sets the card's size and strews over it up to 5 mm from its edges. The variant keeps the base's
comments above the sources; its own header says what it is.
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path


def set_key(text: str, table: str, key: str, value: str) -> str:
    """Replace ``key = ...`` (up to a comment) inside ``[table]`` of a TOML text; the key must be there."""
    start = text.index(f"[{table}]\n")
    end = text.find("\n[", start + 1)
    end = len(text) if end < 0 else end
    section, n = re.subn(rf"(?m)^{key} = [^#\n]*?(\s*(#|$))", rf"{key} = {value}\g<1>", text[start:end], count=1)
    if n != 1:
        raise SystemExit(f"{key} not found in [{table}]")
    return text[:start] + section + text[end:]


def windings(xc: float, radius: float, length: float, shell: float, zc: float) -> list[str]:
    """Seven box colliders about one coil: local x along the axis, y tangential, z radial."""
    width = 2.0 * radius * math.sin(math.radians(15.0)) + 0.0005  # covers 30 degrees, slabs overlap slightly
    out = []
    for k in range(7):
        theta = math.radians(30.0 * k)  # from +y over the top (+z) to -y
        half = -(0.5 * math.pi - theta) / 2.0  # rotation about x taking local z (radial) to the slab's normal
        out.append(
            "[[colliders]]\ntype = \"box\"\n"
            f"center = [{xc:.5f}, {radius * math.cos(theta):.6f}, {zc + radius * math.sin(theta):.6f}]\n"
            f"dimensions = [{length + shell:.4f}, {width:.4f}, {shell}]\n"
            f"rotation = [{math.sin(half):.6f}, 0.0, 0.0, {math.cos(half):.6f}]\n"
        )
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default=str(Path(__file__).resolve().parents[1] / "scenes" / "two_solenoids.toml"))
    ap.add_argument("--radius", type=float, default=0.015, help="the current sheet's radius [m]")
    ap.add_argument("--length", type=float, default=0.06, help="each coil's length [m]")
    ap.add_argument("--gap", type=float, default=0.03, help="between the coils' facing ends [m]")
    ap.add_argument("--turns", type=int, default=600)
    ap.add_argument("--current", type=float, default=6.0, help="[A]")
    ap.add_argument("--shell", type=float, default=0.0035, help="the windings' radial thickness [m]")
    ap.add_argument("--axis-z", type=float, default=-0.0005, help="the coils' axis height [m]")
    ap.add_argument("--plate", type=float, nargs=2, metavar=("X", "Y"), help="the card's size [m]")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    text = Path(args.base).read_text()
    head = text[: text.index("[[sources]]")]
    # drop a comment block sitting right above the first source (it describes the base's coils)
    head = re.sub(r"(\n#[^\n]*)+\n*$", "\n", head.rstrip() + "\n")
    if args.plate:
        px, py = args.plate
        head = set_key(head, "plate", "size", f"[{px}, {py}]")
        head = set_key(head, "strew", "x", f"[{-(px / 2 - 0.005):.4f}, {px / 2 - 0.005:.4f}]")
        head = set_key(head, "strew", "y", f"[{-(py / 2 - 0.005):.4f}, {py / 2 - 0.005:.4f}]")
    xc = 0.5 * (args.gap + args.length)
    plate = f", card {args.plate[0]} x {args.plate[1]} m" if args.plate else ""
    blocks = [
        f"# Variant written by tools/solenoid_variant.py: coils of radius {args.radius} m, length {args.length} m,\n"
        f"# {args.gap} m apart, {args.turns} turns at {args.current} A{plate}.\n"
    ]
    for sign in (-1.0, 1.0):
        blocks.append(
            "[[sources]]\ntype = \"solenoid\"\n"
            f"center = [{sign * xc:.5f}, 0.0, {args.axis_z}]\naxis = [1.0, 0.0, 0.0]\n"
            f"radius = {args.radius}\nlength = {args.length}\nturns = {args.turns}\ncurrent = {args.current}\n"
        )
    for sign in (-1.0, 1.0):
        blocks += windings(sign * xc, args.radius, args.length, args.shell, args.axis_z)
    Path(args.out).write_text(head + "\n" + "\n".join(blocks))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
