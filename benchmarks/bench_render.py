"""Benchmark the splat renderer: ms per frame and fragments per frame.

Command: python benchmarks/bench_render.py --device cpu --particles 2000 20000 --width 640 [--json out.json]

A settled-looking monolayer: N needles lying on the plate of the bar-magnet scene, turned along
the field lines of two poles at x = +-0.03 m with some scatter, seen by the top-down camera.
Cases (each timed over --frames frames after one untimed warm-up frame):

* ``vis_splat_tight`` / ``vis_splat_square``: the visibility pass alone (rectangles, prefix
  sum, fragment kernel) with exact projected bounds or the paper's square sprites;
* ``vis_bvh``: the baseline a Warp user would write: per-pixel ``wp.bvh_query_ray`` over a
  ``wp.Bvh`` of the particles' boxes with the exact ellipsoid test (BVH build included);
* ``frame_*``: complete frames (visibility, shading, resolve, copy to host) with and without
  shadows and supersampling.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import warp as wp

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from warpmag.fields import CuboidMagnet  # noqa: E402
from warpmag.render import Camera, Renderer, RenderScene  # noqa: E402


def monolayer(n: int, rng: np.random.Generator):
    """N filings lying flat on the plate, aligned with a two-pole field plus scatter."""
    a = rng.uniform(0.3e-3, 0.6e-3, n)
    b = rng.uniform(0.06e-3, 0.1e-3, n)
    c = np.minimum(rng.uniform(0.05e-3, 0.08e-3, n), b)
    x = rng.uniform(-0.055, 0.055, n)
    y = rng.uniform(-0.035, 0.035, n)
    # in-plane field of a +pole at x = 0.03 and a -pole at x = -0.03
    field = np.zeros((n, 2))
    for xp, sign in ((0.03, 1.0), (-0.03, -1.0)):
        d = np.stack([x - xp, y], 1)
        field += sign * d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-4) ** 3
    theta = np.arctan2(field[:, 1], field[:, 0]) + rng.normal(0.0, 0.15, n)
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(theta / 2), np.cos(theta / 2)], 1)
    pos = np.stack([x, y, c], 1)
    return pos.astype(np.float32), quat.astype(np.float32), np.stack([a, b, c], 1).astype(np.float32)


def _time(fn, frames: int, device) -> float:
    return 1e3 * harness.time_call(fn, device, repeat=frames, warmup=1)  # warm-up: JIT and buffer allocation


def run(device: str, counts: list[int], width: int, frames: int, aa: int, height: int | None = None) -> list[dict]:
    """Time every case for every particle count; returns one row per (N, case)."""
    scene = RenderScene(
        plate_z=0.0,
        plate_size=(0.12, 0.08),
        plate_thickness=1e-3,
        sources=[CuboidMagnet([0, 0, -0.008], [0.06, 0.012, 0.01], [0.38, 0, 0])],
    )
    camera = Camera.top_down(scene.bounds(), width=width, height=height)
    renderer = Renderer(device)
    rows = []
    for n in counts:
        pos, quat, axes = monolayer(n, np.random.default_rng(42))
        # particle data stays on the device, as it does when the simulation hands over its State
        pos, quat, axes = (wp.array(v, dtype=t, device=device) for v, t in ((pos, wp.vec3), (quat, wp.quat), (axes, wp.vec3)))
        cases = {}
        for bounds in ("tight", "square"):
            frag = renderer.visibility_pass(pos, quat, axes, camera, bounds=bounds, aa=aa)
            ms = _time(lambda b=bounds: renderer.visibility_pass(pos, quat, axes, camera, bounds=b, aa=aa), frames, device)
            cases[f"vis_splat_{bounds}"] = {"ms": ms, "fragments": frag[0], "fragment_hits": frag[1]}
        ms = _time(lambda: renderer.visibility_pass(pos, quat, axes, camera, method="bvh", aa=aa), frames, device)
        cases["vis_bvh"] = {"ms": ms}
        ms = _time(lambda: renderer.build_bvh(pos, quat, axes), frames, device)
        cases["bvh_build"] = {"ms": ms}
        for shadows in (False, True):
            for a in sorted({1, aa}):
                name = f"frame_shadows{int(shadows)}_aa{a}"
                fn = lambda s=shadows, a=a: renderer.render(pos, quat, axes, scene, camera, shadows=s, aa=a)  # noqa: E731
                cases[name] = {"ms": _time(fn, frames, device)}
        for a in sorted({1, aa}):
            fn = lambda a=a: renderer.render(pos, quat, axes, scene, camera, shadows=True, aa=a, shadow_method="map")  # noqa: E731
            cases[f"frame_mapshadows_aa{a}"] = {"ms": _time(fn, frames, device)}
        fn = lambda: renderer.render(pos, quat, axes, scene, camera, shadows=True, aa=aa, method="bvh")  # noqa: E731
        cases[f"frame_bvh_shadows1_aa{aa}"] = {"ms": _time(fn, frames, device)}
        for name, res in cases.items():
            rows.append({"particles": n, "case": name, **res})
    return rows


COLUMNS = [
    harness.Column("N", "particles", "d"),
    harness.Column("case", "case"),
    harness.Column("ms/frame", "ms", ".2f"),
    harness.Column("fragments", "fragments", "d"),
    harness.Column("hits", "fragment_hits", "d"),
]


def main(argv=None):
    parser = harness.parser(__doc__, output_alias=True)
    parser.add_argument("--particles", type=int, nargs="+", default=[2000, 20000])
    parser.add_argument("--width", type=int, default=640, help="image width [px]")
    parser.add_argument("--height", type=int, default=None, help="image height [px]; default: the plate's aspect")
    parser.add_argument("--aa", type=int, default=2, help="supersampling factor of the AA cases")
    parser.add_argument("--frames", type=int, default=3, help="timed frames per case")
    args = parser.parse_args(argv)
    args.device = harness.setup(args)
    device = wp.get_device(args.device)
    rows = run(args.device, args.particles, args.width, args.frames, args.aa, args.height)
    camera = Camera.top_down(RenderScene(plate_size=(0.12, 0.08)).bounds(), width=args.width, height=args.height)
    print(f"device {device.name} ({device.alias}), image {camera.width}x{camera.height}, aa {args.aa} for vis_* cases")
    harness.print_table(rows, COLUMNS)
    harness.write_json(args.json, rows, harness.provenance(device, args, image=[camera.width, camera.height], aa=args.aa, frames=args.frames))


if __name__ == "__main__":
    main()
