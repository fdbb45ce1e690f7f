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
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--verbose", action="store_true", help="show Warp's kernel compilation messages")
    return p


def _error(msg: str, code: int = EXIT_USAGE) -> int:
    print(f"warpmag: error: {msg}", file=sys.stderr)
    return code


def cmd_scenes(args) -> int:
    from . import scenes
    from .scene import load_scene

    for name in scenes.scene_names():
        s = load_scene(name)
        print(f"{name:16s} {s.particles.count:>8,d} particles  {s.scene.description}")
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
    print(
        f"{sim.scene.name}: {summary.particle_count:,d} particles, {summary.steps:,d} steps in {summary.wall_s:.1f} s "
        f"({summary.steps_per_s:,.0f} steps/s, {summary.particle_steps_per_s:.3g} particle-steps/s) on {summary.device}{where}"
    )
    return 0


def _scene_stem(scene: str) -> str:
    p = Path(scene)
    return p.stem if p.suffix == ".toml" else scene


def main(argv: list[str] | None = None) -> int:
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
    handler = {"scenes": cmd_scenes, "run": cmd_run}[args.command]
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
