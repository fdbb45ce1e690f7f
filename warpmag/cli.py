"""The ``warpmag`` command line: ``scenes``, ``run`` (and the writers that later stages add).

Bad input (an unknown scene, a wrong key in a scene file, an unknown device, an output folder
that already holds a run) gets a one-paragraph message and exit status 2, never a traceback;
nothing already written is touched.
"""

from __future__ import annotations

import argparse
import os
import sys
import tomllib
from pathlib import Path

EXIT_USAGE = 2
EXIT_FAILURE = 1


def _parse_override(text: str) -> tuple[str, object]:
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"-o '{text}': expected KEY=VALUE, e.g. -o simulation.dt=1e-6")
    key, value = text.split("=", 1)
    key = key.strip()
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value  # a bare word is a string
    return key, parsed


def create_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="warpmag", description="Iron filings on a plate over magnets, coils and wires, simulated with NVIDIA Warp.")
    p.add_argument("--version", action="store_true", help="print the version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    sub.add_parser("scenes", help="list the built-in scenes")
    sub.add_parser("bench", help="time the simulation step of the built-in scenes (see 'warpmag bench --help')", add_help=False)

    r = sub.add_parser("run", help="run a scene and write its trajectory (H5MD) and checkpoint")
    r.add_argument("scene", nargs="?", help="built-in scene name or path of a scene file (TOML)")
    r.add_argument("--particles", type=int, help="number of particles (default: the scene's)")
    r.add_argument("--steps", type=int, help="total number of time steps (default: the scene's)")
    r.add_argument("--frames", type=int, help="frames written after the initial one (default: the scene's)")
    r.add_argument("--seed", type=int, default=0, help="strewing seed (default 0)")
    r.add_argument("--device", help="cpu, cuda or cuda:K (default: the GPU when there is one, else the CPU)")
    r.add_argument("--out", help="output folder (default: out/<scene name>)")
    r.add_argument("--no-output", action="store_true", help="write nothing (for timing)")
    r.add_argument("--overwrite", action="store_true", help="replace a run already in the output folder")
    r.add_argument("--resume", action="store_true", help="continue the run in the output folder from its checkpoint")
    r.add_argument("-o", "--set", dest="overrides", action="append", default=[], type=_parse_override, metavar="KEY=VALUE", help="override a scene key, e.g. -o simulation.dt=1e-6 (repeatable)")
    r.add_argument("--no-render", action="store_true", help="do not render the final frame to final.png")
    r.add_argument("--no-usd", action="store_true", help="do not export the trajectory to trajectory.usdc")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--verbose", action="store_true", help="show Warp's kernel compilation messages")

    d = sub.add_parser("render", help="render frames of an H5MD trajectory to PNG (or an animation)")
    d.add_argument("trajectory", help="trajectory .h5 file written by 'warpmag run'")
    g = d.add_mutually_exclusive_group()
    g.add_argument("--frame", type=int, default=-1, help="frame index (negative counts from the end; default: the last)")
    g.add_argument("--all", action="store_true", help="render every frame (PNG sequence, or an animation with --out X.gif/.mp4)")
    d.add_argument("--camera", choices=["top", "oblique"], default="top", help="top-down photograph or oblique perspective view")
    d.add_argument("--width", type=int, default=1600)
    d.add_argument("--height", type=int, help="default: from the plate's aspect ratio (top) or 3/4 of the width")
    d.add_argument("--color", choices=["iron", "alignment", "field"], default="iron", help="plain iron, alignment of the long axis with B, or |B|")
    d.add_argument("--aa", type=int, default=2, help="supersampling factor per axis")
    d.add_argument("--no-shadows", action="store_true")
    d.add_argument("--shadows", dest="shadow_method", choices=["rays", "map"], default="rays", help="shadow and ambient-occlusion rays through a BVH, or a light-space depth map (faster, no ambient occlusion)")
    d.add_argument("--out", help="output .png (or folder for --all, or .gif/.mp4)")
    d.add_argument("--device", help="cpu, cuda or cuda:K")

    fg = sub.add_parser("figure", help="rendered filings beside the field lines of the same source, and the settling curve")
    fg.add_argument("trajectory", help="trajectory .h5 file written by 'warpmag run'")
    fg.add_argument("--out", help="output .png (default: next to the trajectory)")
    fg.add_argument("--frame", type=int, default=-1)
    fg.add_argument("--device", help="cpu, cuda or cuda:K")

    e = sub.add_parser("export", help="export an H5MD trajectory to USD for Blender, Houdini, Omniverse and usdview")
    e.add_argument("trajectory", help="trajectory .h5 file written by 'warpmag run'")
    e.add_argument("--usd", required=True, help="output .usd, .usdc (binary) or .usda (text)")
    e.add_argument("--fps", type=float, default=24.0, help="time codes per second of the stage")
    return p


def _error(msg: str, code: int = EXIT_USAGE) -> int:
    print(f"warpmag: error: {msg}", file=sys.stderr)
    return code


def cmd_scenes(args) -> int:
    from . import scenes
    from .scene import load_scene

    for name in scenes.scene_names():
        s = load_scene(name)
        print(f"{name:20s} {s.particles.count:>8,d} particles  {s.scene.description}")
    return 0


def cmd_run(args) -> int:
    import warp as wp

    if args.verbose:
        wp.config.log_level = wp.LOG_INFO
    from .scene import SceneError, load_scene
    from .simulation import DeviceError, Simulation, SimulationError, resolve_device

    try:
        device = resolve_device(args.device)
        for flag in ("particles", "steps", "frames"):
            v = getattr(args, flag)
            if v is not None and (v < 0 or (flag != "particles" and v == 0)):
                return _error(f"--{flag}: must be {'>= 0' if flag == 'particles' else '> 0'}, got {v}")
        if args.resume:
            if args.out is None and args.scene is None:
                return _error("--resume needs --out FOLDER or a scene name (whose default folder is out/<name>)")
            out = Path(args.out) if args.out else Path("out") / _scene_stem(args.scene)
            try:
                sim = Simulation.resume(out, device=device)
            except SimulationError as exc:  # no or unreadable checkpoint: bad input
                return _error(str(exc))
            if args.scene is not None and args.scene not in (sim.scene.name, sim.scene.path):
                scene_given = load_scene(args.scene)
                if scene_given.text != sim.scene.text:
                    return _error(f"--resume: the checkpoint in '{out}' is of scene '{sim.scene.name}', not '{args.scene}'")
        else:
            if args.scene is None:
                return _error("run: name a scene (see 'warpmag scenes') or a scene file")
            overrides = dict(args.overrides)
            scene = load_scene(args.scene, overrides=overrides or None)
            out = None if args.no_output else (Path(args.out) if args.out else Path("out") / scene.name)
            if out is not None:
                if out.exists() and not out.is_dir():
                    return _error(f"--out '{out}': exists and is not a folder")
                if (out / "trajectory.h5").exists() and not args.overwrite:
                    return _error(f"--out '{out}': already holds a run (trajectory.h5); use --resume to continue it, --overwrite to replace it, or another --out")
            sim = Simulation(scene, particles=args.particles, device=device, seed=args.seed)
        if args.resume:
            out = Path(args.out) if args.out else Path("out") / _scene_stem(args.scene)
        summary = sim.run(steps=args.steps, progress=not args.quiet, out_dir=None if args.no_output else out, frames=args.frames)
    except (SceneError, DeviceError) as exc:
        return _error(str(exc))
    except SimulationError as exc:
        return _error(str(exc), EXIT_FAILURE)
    except KeyboardInterrupt:
        return _error("interrupted; the frames written so far and the last checkpoint are kept (continue with --resume)", 130)
    where = f"; wrote {out}/trajectory.h5" if (out is not None and not args.no_output) else ""
    fid = sim.last_fidelity or (sim.fidelity() if args.no_output else None)
    if fid is not None:
        print(f"{sim.scene.name}: {fid.summary()}")
    if out is not None and not args.no_output:
        traj = out / "trajectory.h5"
        try:
            if not args.no_render:
                img = _render_file(traj, -1, "top", 1600, None, "iron", 2, True, device)
                from .render import save_png

                save_png(img, out / "final.png")
                where += f", {out}/final.png"
            if not args.no_usd:
                from .io_usd import export_usd

                export_usd(traj, out / "trajectory.usdc")
                where += f", {out}/trajectory.usdc"
        except Exception as exc:  # the run itself succeeded and its trajectory is kept
            print(f"warpmag: warning: writing the picture or USD failed: {exc}", file=sys.stderr)
    if summary.contact_overflow:
        print(
            f"warpmag: warning: {summary.contact_overflow:,d} contact candidates were dropped (a particle had more neighbours than "
            "its lists hold: a denser pile than the contact stage is sized for); its contacts were missed",
            file=sys.stderr,
        )
    print(
        f"{sim.scene.name}: {summary.particle_count:,d} particles, {summary.steps:,d} steps in {summary.wall_s:.1f} s "
        f"({summary.steps_per_s:,.0f} steps/s, {summary.particle_steps_per_s:.3g} particle-steps/s) on {summary.device}{where}"
    )
    return 0


def _render_file(traj, frame, camera, width, height, color, aa, shadows, device, shadow_method="rays"):
    """Render one frame of a trajectory with the scene stored in it."""
    import numpy as np

    from .io_usd import read_h5md_frame, read_h5md_scene
    from .render import Camera, color_by_alignment, color_by_magnitude, render_frame

    pos, quat, axes, _, _ = read_h5md_frame(traj, frame)
    rscene = read_h5md_scene(traj)
    bounds = rscene.bounds() if rscene is not None else (pos.min(0), pos.max(0))
    if camera == "top":
        cam = Camera.top_down(bounds, width=width, height=height)
    else:
        cam = Camera.oblique(bounds, width=width, height=height or (3 * width) // 4)
    colors = None
    if color != "iron":
        from .io_h5md import read_scene

        b = read_scene(traj).field.field(np.asarray(pos, dtype=np.float64))
        if color == "alignment":
            colors = color_by_alignment(quat, b)
        else:
            colors = color_by_magnitude(np.linalg.norm(b, axis=1), log=True)
    return render_frame(pos, quat, axes, rscene, cam, colors=colors, shadows=shadows, aa=aa, device=device, shadow_method="map" if shadow_method == "map" else "bvh")


def cmd_render(args) -> int:
    from .io_usd import h5md_frame_count
    from .simulation import DeviceError, resolve_device

    traj = Path(args.trajectory)
    if not traj.is_file():
        return _error(f"trajectory '{traj}': no such file")
    try:
        device = resolve_device(args.device)
        count = h5md_frame_count(traj)
    except DeviceError as exc:
        return _error(str(exc))
    except (OSError, KeyError) as exc:
        return _error(f"trajectory '{traj}': not an H5MD trajectory written by warpmag ({exc})")
    if args.width <= 0 or (args.height is not None and args.height <= 0) or args.aa <= 0:
        return _error("--width, --height and --aa must be positive")
    if count == 0:
        return _error(f"trajectory '{traj}': holds no frames")
    from .render import save_animation, save_png

    frames = list(range(count)) if args.all else [args.frame if args.frame >= 0 else count + args.frame]
    if any(f < 0 or f >= count for f in frames):
        return _error(f"--frame {args.frame}: the trajectory has {count} frames (0..{count - 1})")
    kw = dict(camera=args.camera, width=args.width, height=args.height, color=args.color, aa=args.aa, shadows=not args.no_shadows, device=device, shadow_method=args.shadow_method)
    if args.all:
        out = Path(args.out) if args.out else traj.with_name(traj.stem + "_frames")
        images = []
        for f in frames:
            img = _render_file(traj, f, **kw)
            if out.suffix.lower() in (".gif", ".mp4"):
                images.append(img)
            else:
                out.mkdir(parents=True, exist_ok=True)
                save_png(img, out / f"frame_{f:05d}.png")
        if images:
            try:
                save_animation(images, out)
            except ImportError as exc:
                return _error(str(exc))
        print(f"rendered {len(frames)} frames to {out}")
        return 0
    out = Path(args.out) if args.out else traj.with_name(f"{traj.stem}_{frames[0]:05d}.png")
    save_png(_render_file(traj, frames[0], **kw), out)
    print(f"rendered frame {frames[0]} to {out}")
    return 0


def cmd_figure(args) -> int:
    from .simulation import DeviceError, resolve_device

    traj = Path(args.trajectory)
    if not traj.is_file():
        return _error(f"trajectory '{traj}': no such file")
    try:
        device = resolve_device(args.device)
    except DeviceError as exc:
        return _error(str(exc))
    from .figures import comparison_figure

    out = Path(args.out) if args.out else traj.with_name(traj.stem + "_figure.png")
    try:
        comparison_figure(traj, out, frame=args.frame, device=device)
    except (OSError, KeyError) as exc:
        return _error(f"trajectory '{traj}': {exc}")
    print(f"wrote {out}")
    return 0


def cmd_export(args) -> int:
    traj = Path(args.trajectory)
    if not traj.is_file():
        return _error(f"trajectory '{traj}': no such file")
    usd = Path(args.usd)
    if usd.suffix.lower() not in (".usd", ".usdc", ".usda"):
        return _error(f"--usd '{usd}': the extension must be .usd, .usdc or .usda")
    if args.fps <= 0:
        return _error("--fps must be positive")
    from .io_usd import export_usd

    try:
        export_usd(traj, usd, fps=args.fps)
    except (OSError, KeyError) as exc:
        return _error(f"trajectory '{traj}': cannot be exported ({exc})")
    print(f"exported {traj} to {usd}")
    return 0


def _scene_stem(scene: str) -> str:
    p = Path(scene)
    return p.stem if p.suffix == ".toml" else scene


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:
        from .bench import main as bench_main

        return bench_main(argv[1:])
    parser = create_parser()
    args = parser.parse_args(argv)
    if args.version:
        from . import __version__

        print(f"warpmag {__version__}")
        return 0
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    if os.environ.get("WARPMAG_QUIET"):
        args.quiet = True if hasattr(args, "quiet") else None
    handler = {"scenes": cmd_scenes, "run": cmd_run, "render": cmd_render, "export": cmd_export, "figure": cmd_figure}[args.command]
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
