"""The ``warpmag`` command line: ``scenes``, ``run``, ``render``, ``figure``, ``export``, ``bench``.

Bad input (an unknown scene, a wrong key in a scene file, an unknown device, an output folder
that already holds a run, a damaged checkpoint, a file that is not a trajectory, a run larger
than the device's memory) gets a one-paragraph message naming the file, key or value and what
is allowed, and exit status 2, never a traceback; nothing already written is touched and nothing
half-written is left. So does an output write that fails (a full disk): the frames and
checkpoints written before it are kept. Exit status 1: the run itself failed (a non-finite
state), or an internal error, which prints one line and the path of the full report.
"""

from __future__ import annotations

import argparse
import os
import sys
import tomllib
from pathlib import Path

EXIT_USAGE = 2
EXIT_FAILURE = 1
EXIT_INTERRUPTED = 130

_DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"
_driver_missing = False
"""Set when Warp's start-up reported that it could not load the CUDA driver (the line is kept
back; a command that asks for a GPU says it in its error)."""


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
    r.add_argument("--particles", type=int, help="number of particles, 1 or more (default: the scene's)")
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
    r.add_argument("--dry-run", action="store_true", help="print the run's estimated memory (and what the device has) and stop")
    r.add_argument("--no-memory-check", action="store_true", help="run even when the memory estimate exceeds what the device has free")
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
    d.add_argument("--quiet", action="store_true", help="no progress bar")

    fg = sub.add_parser("figure", help="rendered filings beside the field lines of the same source, and the settling curve")
    fg.add_argument("trajectory", help="trajectory .h5 file written by 'warpmag run'")
    fg.add_argument("--out", help="output .png (default: next to the trajectory)")
    fg.add_argument("--frame", type=int, default=-1)
    fg.add_argument("--device", help="cpu, cuda or cuda:K")
    fg.add_argument("--quiet", action="store_true", help="no progress bar")

    from .io import FORMATS  # the registered writers (warpmag/io/)

    readers = ", ".join(f"{name} ({cls.description})" for name, cls in FORMATS.items())
    e = sub.add_parser("export", help=f"export an H5MD trajectory to another format: {readers}")
    e.add_argument("trajectory", help="trajectory .h5 file written by 'warpmag run'")
    e.add_argument("--usd", help="output .usd, .usdc (binary) or .usda (text) (the same as --format usd --out FILE)")
    e.add_argument("--format", choices=list(FORMATS), help="output format (default: from --out's extension)")
    suffixes = ", ".join(f"{'/'.join(cls.suffixes)} ({name})" for name, cls in FORMATS.items())
    e.add_argument("--out", help=f"output file, its extension naming the format: {suffixes}")
    e.add_argument("--fps", type=float, default=24.0, help="USD: time codes per second of the stage")
    e.add_argument("--quiet", action="store_true", help="no progress bar")

    v = sub.add_parser("view", help="interactive viewer in the browser (a local web server; works on a run in progress)")
    v.add_argument("trajectory", help="run folder (holding trajectory.h5) or trajectory .h5 file written by 'warpmag run'")
    v.add_argument("--port", type=int, default=8765, help="port to listen on (default 8765; 0 picks a free one)")
    v.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    v.add_argument("--no-browser", action="store_true", help="do not open the page in the default browser")
    return p


def _error(msg: str, code: int = EXIT_USAGE) -> int:
    print(f"warpmag: error: {msg}", file=sys.stderr)
    return code


def _warn(msg: str):
    print(f"warpmag: warning: {msg}", file=sys.stderr)


def _init_warp(verbose: bool = False):
    """Start Warp with its CUDA-driver warning held back (on a machine without a GPU every command
    would otherwise open with it); anything else it prints goes through."""
    global _driver_missing
    import tempfile

    import warp as wp

    if not verbose:
        wp.config.log_level = wp.LOG_WARNING
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real stderr (an embedding host): start Warp as it is
        wp.init()
        return
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        text = tmp.read().decode("utf-8", "replace")
    kept = []
    for line in text.splitlines():
        if _DRIVER_WARNING in line:
            _driver_missing = True
        else:
            kept.append(line)
    if kept:
        print("\n".join(kept), file=sys.stderr)


def _resolve_device(name):
    """``resolve_device`` whose error, when Warp found no CUDA driver, says so."""
    from .simulation import DeviceError, resolve_device

    try:
        return resolve_device(name)
    except DeviceError as exc:
        if _driver_missing and str(name).strip().lower().startswith("cuda"):
            raise DeviceError(f"{exc}; Warp could not load the NVIDIA CUDA driver (libcuda.so)") from None
        raise


def cmd_scenes(args) -> int:
    from . import scenes
    from .scene import load_scene

    for name in scenes.scene_names():
        s = load_scene(name)
        print(f"{name:20s} {s.particles.count:>8,d} particles  {s.scene.description}")
    return 0


def _last_frame_step(traj: Path) -> int | None:
    """The step of a trajectory's last frame, or None if it cannot be read."""
    import h5py

    try:
        with h5py.File(traj, "r") as f:
            steps = f["particles/filings/position/step"]
            return int(steps[-1]) if steps.shape[0] else None
    except (OSError, KeyError, ValueError, IndexError):
        return None


def _run_folder_out(args, scene_name: str | None) -> Path:
    return Path(args.out) if args.out else Path("out") / _scene_stem(args.scene if scene_name is None else scene_name)


def cmd_run(args) -> int:
    import warp as wp

    _init_warp(args.verbose)
    if args.verbose:
        wp.config.log_level = wp.LOG_INFO
    from .resources import ResourceError, check_memory, estimate_memory, available_memory, format_bytes
    from .scene import SceneError, load_scene
    from .simulation import DeviceError, OutputError, Simulation, SimulationError
    from .distributed import mpi as _mpi

    try:
        comm = _mpi.world()  # mpiexec -n K (K > 1): the plate split over K ranks
    except _mpi.DistributedError as exc:
        return _error(str(exc))
    if comm is not None:
        import functools

        from .distributed.decomposition import DecompositionError
        from .distributed.simulation import DistributedSimulation

        if comm.Get_rank() != 0:  # rank 0 speaks for all; a failing rank names itself (mpi.abort)
            sys.stdout = open(os.devnull, "w")
            sys.stderr = open(os.devnull, "w")
            args.quiet = True
        resume_run = functools.partial(DistributedSimulation.resume, comm=comm)
        Simulation = functools.partial(DistributedSimulation, comm=comm)  # noqa: N806
        input_errors = (DecompositionError, _mpi.DistributedError)
    else:
        resume_run = Simulation.resume
        input_errors = ()

    for flag in ("particles", "steps", "frames"):
        v = getattr(args, flag)
        if v is not None and v <= 0:
            what = "a run needs at least one particle" if flag == "particles" else "a run needs at least one"
            return _error(f"--{flag} {v}: must be 1 or more ({what})")
    if args.resume and args.dry_run:
        return _error("--dry-run: estimates a new run; it cannot be combined with --resume")
    created: list[Path] = []  # folders this command made (removed again if the run leaves nothing in them)
    out = None
    try:
        device = _resolve_device(args.device) if comm is None else _mpi.select_device(args.device, comm)
        if args.resume:
            if args.out is None and args.scene is None:
                return _error("--resume needs --out FOLDER or a scene name (whose default folder is out/<name>)")
            out = _run_folder_out(args, None)
            try:
                sim = resume_run(out, device=device, check_memory=not args.no_memory_check)
            except SimulationError as exc:  # no or unreadable checkpoint: bad input
                keep = ""
                if (out / "trajectory.h5").exists() and "checkpoint" in str(exc):
                    keep = f"; the frames in {out / 'trajectory.h5'} are kept, but a run goes on only from a checkpoint: start it again with --overwrite (or another --out)"
                return _error(f"{exc}{keep}")
            if args.scene is not None and args.scene not in (sim.scene.name, sim.scene.path):
                scene_given = load_scene(args.scene)
                if scene_given.text != sim.scene.text:
                    return _error(f"--resume: the checkpoint in '{out}' is of scene '{sim.scene.name}', not '{args.scene}'")
            info = sim._resume_info or {}
            total = int(args.steps if args.steps is not None else info.get("total_steps", sim.scene.simulation.steps))
            step = sim.wp_state.step
            if sim.resume_warning:
                last = _last_frame_step(out / "trajectory.h5")
                redo = f"; steps {step:,d} to {last:,d} ({last - step:,d} steps) are run again" if last is not None and last > step else ""
                _warn(sim.resume_warning + redo)
            if step >= total:
                print(f"{sim.scene.name}: the run in '{out}' is complete (step {step:,d} of {total:,d}); nothing to do")
                return 0
        else:
            if args.scene is None:
                return _error("run: name a scene (see 'warpmag scenes') or a scene file")
            overrides = dict(args.overrides)
            scene = load_scene(args.scene, overrides=overrides or None)
            n = scene.particles.count if args.particles is None else args.particles
            if n == 0:
                where = "-o particles.count" if "particles.count" in overrides else f"scene '{scene.path or scene.name}'"
                return _error(f"{where}: particles.count = 0; a run needs at least one particle (set --particles N, N >= 1)")
            out = None if args.no_output else (Path(args.out) if args.out else Path("out") / scene.name)
            if out is not None:
                if out.exists() and not out.is_dir():
                    return _error(f"--out '{out}': exists and is not a folder")
                if (out / "trajectory.h5").exists() and not args.overwrite:
                    return _error(f"--out '{out}': already holds a run (trajectory.h5); use --resume to continue it, --overwrite to replace it, or another --out")
            est = estimate_memory(scene, n, device, render=out is not None and not args.no_render)
            if args.dry_run:
                have, src = available_memory(device)
                print(f"{scene.name}: {n:,d} particles on {device}: about {format_bytes(est.total if device == 'cpu' else est.device_total)} needed, {format_bytes(have)} free ({src})")
                print("\n".join(est.lines()))
                try:
                    check_memory(scene, n, device, estimate=est)
                except ResourceError as exc:
                    return _error(str(exc))
                print("it fits; nothing was run (drop --dry-run to run it)")
                return 0
            if not args.no_memory_check and comm is None:  # (a rank holds a share: the whole run's estimate does not apply)
                check_memory(scene, n, device, estimate=est)
            if out is not None:
                missing = [p for p in [out, *out.parents] if not p.exists()]
                try:
                    out.mkdir(parents=True, exist_ok=True)
                except OSError as exc:
                    return _error(f"--out '{out}': cannot create the folder ({exc.strerror or exc})")
                created = missing
                if args.overwrite:
                    from .io.h5md import CHECKPOINT_NAME, PREVIOUS_CHECKPOINT_NAME

                    for name in (CHECKPOINT_NAME, PREVIOUS_CHECKPOINT_NAME):
                        (out / name).unlink(missing_ok=True)
                    if (out / "trajectory.h5").exists():
                        (out / "trajectory.h5").unlink()
            sim = Simulation(scene, particles=n, device=device, seed=args.seed, check_memory=False)
        summary = sim.run(steps=args.steps, progress=not args.quiet, out_dir=None if args.no_output else out, frames=args.frames)
    except (SceneError, DeviceError, ResourceError, OutputError, *input_errors) as exc:
        _remove_empty(created)
        return _error(str(exc))
    except SimulationError as exc:
        _remove_empty(created)
        return _error(str(exc), EXIT_FAILURE)
    except KeyboardInterrupt:
        _remove_empty(created)
        return _error("interrupted; the frames written so far and the last checkpoint are kept (continue with --resume)", EXIT_INTERRUPTED)
    where = f"; wrote {out}/trajectory.h5" if (out is not None and not args.no_output) else ""
    fid = sim.last_fidelity or (sim.fidelity() if args.no_output else None)
    if fid is not None:
        print(f"{sim.scene.name}: {fid.summary()}")
    if out is not None and not args.no_output and (comm is None or comm.Get_rank() == 0):
        traj = out / "trajectory.h5"
        for name, wanted in (("final.png", not args.no_render), ("trajectory.usdc", not args.no_usd)):
            if not wanted:
                continue
            target = out / name
            tmp = target.with_name(target.name + ".partial" + target.suffix)
            try:
                if name == "final.png":
                    from .render import save_png

                    save_png(_render_file(traj, -1, "top", 1600, None, "iron", 2, True, device), tmp)
                else:
                    from .io import export

                    export(traj, tmp, format="usd", progress=not args.quiet)
                os.replace(tmp, target)
                where += f", {target}"
            except KeyboardInterrupt:
                tmp.unlink(missing_ok=True)
                return _error(f"interrupted while writing {target}; the run itself is complete in {traj}", EXIT_INTERRUPTED)
            except Exception as exc:  # the run itself succeeded and its trajectory is kept
                tmp.unlink(missing_ok=True)
                _warn(f"writing {target} failed: {type(exc).__name__}: {_first_line(exc)}; the run itself is complete in {traj}")
    if summary.contact_overflow:
        _warn(
            f"{summary.contact_overflow:,d} contact candidates were dropped (a particle had more neighbours than "
            "its lists hold: a denser pile than the contact stage is sized for); its contacts were missed"
        )
    print(
        f"{sim.scene.name}: {summary.particle_count:,d} particles, {summary.steps:,d} steps in {summary.wall_s:.1f} s "
        f"({summary.steps_per_s:,.0f} steps/s, {summary.particle_steps_per_s:.3g} particle-steps/s) on {summary.device}{where}"
    )
    for line in getattr(summary, "lines", list)():
        print(f"{sim.scene.name}: {line}")
    return 0


def _remove_empty(folders: list[Path]):
    """Remove the folders this command created, innermost first, where nothing was left in them."""
    for p in folders:
        try:
            p.rmdir()
        except OSError:
            break


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


def _render_file(traj, frame, camera, width, height, color, aa, shadows, device, shadow_method="rays"):
    """Render one frame of a trajectory with the scene stored in it (``warpmag.render.frames``)."""
    from .render.frames import render_trajectory_frame

    return render_trajectory_frame(traj, frame, camera, width, height, color, aa, shadows, device, shadow_method)


class _BadTrajectory(Exception):
    """A file given as a trajectory that is not one (the message says what it is)."""


def _check_trajectory(path: Path) -> int:
    """The frame count of a warpmag H5MD trajectory; :class:`_BadTrajectory` naming the file and
    what it is otherwise (missing, a folder, not HDF5, truncated, a checkpoint, another HDF5 file)."""
    import h5py

    if not path.exists():
        raise _BadTrajectory(f"trajectory '{path}': no such file")
    if path.is_dir():
        hint = f"; did you mean '{path / 'trajectory.h5'}'?" if (path / "trajectory.h5").exists() else ""
        raise _BadTrajectory(f"trajectory '{path}': is a folder, not an H5MD file{hint}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        size = path.stat().st_size
        raise _BadTrajectory(f"trajectory '{path}': not a readable HDF5 file ({size:,d} bytes; truncated, damaged or another format: {_first_line(exc)})") from None
    try:
        with f:
            if "particles/filings/position/value" in f:
                ds = f["particles/filings/position/value"]
                if "particles/filings/orientation/value" not in f or "particles/filings/semi_axes" not in f:
                    raise _BadTrajectory(f"trajectory '{path}': lacks /particles/filings/orientation or semi_axes (not written by warpmag)")
                return int(ds.shape[0])
            if "positions" in f and "step" in f.attrs:
                beside = path.with_name("trajectory.h5")
                raise _BadTrajectory(f"'{path}' is a warpmag checkpoint (restart file for 'warpmag run --resume'), not a trajectory; give the trajectory beside it: '{beside}'")
            raise _BadTrajectory(f"trajectory '{path}': an HDF5 file but not an H5MD trajectory written by warpmag (no /particles/filings/position)")
    except _BadTrajectory:
        raise
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise _BadTrajectory(f"trajectory '{path}': damaged ({_first_line(exc)})") from None


def _progress(iterable, total: int, desc: str, quiet: bool, unit: str = "frame"):
    if quiet or os.environ.get("WARPMAG_QUIET"):
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, dynamic_ncols=True, mininterval=0.5)


def cmd_render(args) -> int:
    from .scene import SceneError
    from .simulation import DeviceError

    traj = Path(args.trajectory)
    try:
        count = _check_trajectory(traj)
    except _BadTrajectory as exc:
        return _error(str(exc))
    if args.width <= 0 or (args.height is not None and args.height <= 0) or args.aa <= 0:
        return _error(f"--width {args.width}, --height {args.height}, --aa {args.aa}: each must be a positive integer")
    if count == 0:
        return _error(f"trajectory '{traj}': holds no frames")
    frames = list(range(count)) if args.all else [args.frame if args.frame >= 0 else count + args.frame]
    if any(f < 0 or f >= count for f in frames):
        return _error(f"--frame {args.frame}: the trajectory has {count} frames (0..{count - 1}, or -1..-{count} from the end)")
    if args.all:
        out = Path(args.out) if args.out else traj.with_name(traj.stem + "_frames")
        animation = out.suffix.lower() in (".gif", ".mp4")
        if out.suffix and not animation:
            return _error(f"--out '{out}': with --all, give a folder (for PNG frames), a .gif or an .mp4")
        if out.suffix.lower() == ".mp4":
            try:
                import imageio_ffmpeg  # noqa: F401
            except ImportError:
                return _error(f"--out '{out}': MP4 output needs imageio-ffmpeg (pip install 'warpmag[video]'); write a .gif instead")
    else:
        out = Path(args.out) if args.out else traj.with_name(f"{traj.stem}_{frames[0]:05d}.png")
        if out.suffix.lower() != ".png":
            return _error(f"--out '{out}': a single frame is written as PNG (.png); use --all for an animation")
    if out.exists() and out.is_dir() != (args.all and not out.suffix):
        return _error(f"--out '{out}': exists and is {'a folder' if out.is_dir() else 'a file'}")
    try:
        _init_warp()
        device = _resolve_device(args.device)
    except DeviceError as exc:
        return _error(str(exc))
    from .render import save_animation, save_png

    kw = dict(camera=args.camera, width=args.width, height=args.height, color=args.color, aa=args.aa, shadows=not args.no_shadows, device=device, shadow_method=args.shadow_method)
    try:
        if args.all:
            images = []
            for f in _progress(frames, len(frames), f"rendering {traj.name}", args.quiet):
                img = _render_file(traj, f, **kw)
                if animation:
                    images.append(img)
                else:
                    out.mkdir(parents=True, exist_ok=True)
                    _save_atomic(lambda p, img=img: save_png(img, p), out / f"frame_{f:05d}.png")
            if images:
                _save_atomic(lambda p: save_animation(images, p), out)
            print(f"rendered {len(frames)} frames to {out}")
            return 0
        img = _render_file(traj, frames[0], **kw)
        _save_atomic(lambda p: save_png(img, p), out)
    except SceneError as exc:
        return _error(str(exc))
    except OSError as exc:
        if getattr(exc, "filename", None) and Path(exc.filename).resolve() != traj.resolve():
            return _error(f"--out '{out}': writing '{exc.filename}' failed: {exc.strerror or _first_line(exc)}")
        return _error(f"trajectory '{traj}': a frame cannot be read (damaged: {_first_line(exc)})")
    except (KeyError, ValueError, RuntimeError, TypeError, IndexError) as exc:  # HDF5 data or metadata of a damaged file
        return _error(f"trajectory '{traj}': damaged ({_first_line(exc)})")
    print(f"rendered frame {frames[0]} to {out}")
    return 0


def _save_atomic(write, path: Path):
    """Call ``write(tmp)`` for a temporary name beside ``path`` and rename it into place, so an
    interruption leaves no half-written file (the temporary one is removed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial" + path.suffix)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def cmd_figure(args) -> int:
    from .scene import SceneError
    from .simulation import DeviceError

    traj = Path(args.trajectory)
    try:
        count = _check_trajectory(traj)
    except _BadTrajectory as exc:
        return _error(str(exc))
    if count == 0:
        return _error(f"trajectory '{traj}': holds no frames")
    if not -count <= args.frame < count:
        return _error(f"--frame {args.frame}: the trajectory has {count} frames (0..{count - 1}, or -1..-{count} from the end)")
    out = Path(args.out) if args.out else traj.with_name(traj.stem + "_figure.png")
    if out.suffix.lower() != ".png":
        return _error(f"--out '{out}': the figure is written as PNG (.png)")
    try:
        _init_warp()
        device = _resolve_device(args.device)
    except DeviceError as exc:
        return _error(str(exc))
    from .figures import comparison_figure

    try:
        _save_atomic(lambda p: comparison_figure(traj, p, frame=args.frame, device=device, progress=not (args.quiet or os.environ.get("WARPMAG_QUIET"))), out)
    except SceneError as exc:
        return _error(str(exc))
    except (OSError, KeyError) as exc:
        return _error(f"trajectory '{traj}': {_first_line(exc)}")
    print(f"wrote {out}")
    return 0


def cmd_export(args) -> int:
    traj = Path(args.trajectory)
    if args.usd and (args.out or args.format not in (None, "usd")):
        return _error("--usd FILE is the same as --format usd --out FILE; give one of them")
    from .io import FORMATS, UnknownFormat, export, writer_class

    out = Path(args.usd or args.out) if (args.usd or args.out) else None
    if out is None:
        return _error(f"export: give --out FILE (with --format {', '.join(FORMATS)}, or an extension that says which) or --usd FILE")
    fmt = "usd" if args.usd else args.format
    try:
        writer = writer_class(fmt, out)
    except UnknownFormat as exc:  # (the extension names no format, or not --format's)
        return _error(f"{'--usd' if args.usd else '--out'} {exc}" + ("; or pass --format" if fmt is None else ""))
    if args.fps <= 0:
        return _error(f"--fps {args.fps}: must be positive")
    try:
        _check_trajectory(traj)
    except _BadTrajectory as exc:
        return _error(str(exc))
    quiet = args.quiet or bool(os.environ.get("WARPMAG_QUIET"))
    options = {k: v for k, v in {"fps": args.fps}.items() if k in writer.options()}  # (USD's --fps)
    try:
        export(traj, out, format=writer.format, progress=not quiet, **options)
    except ImportError as exc:
        return _error(f"--format {writer.format}: {exc}")
    except (OSError, KeyError, ValueError) as exc:  # ValueError: --out is the trajectory, or its scene does not validate
        return _error(f"trajectory '{traj}': cannot be exported to '{out}' ({_first_line(exc)})")
    print(f"exported {traj} to {out}")
    return 0


def cmd_view(args) -> int:
    """``warpmag view``: serve the trajectory to the browser viewer until Ctrl-C (warpmag.viewer)."""
    from .viewer.frames import ViewerError
    from .viewer.server import serve

    try:
        return serve(args.trajectory, host=args.host, port=args.port, open_browser=not args.no_browser)
    except ViewerError as exc:
        return _error(str(exc))


def _scene_stem(scene: str) -> str:
    p = Path(scene)
    return p.stem if p.suffix == ".toml" else scene


def cmd_bench(argv: list[str]) -> int:
    """``warpmag bench``: the driver in ``warpmag.bench`` (which scales its cases down on the CPU
    and says so), after Warp's quiet start and a check of ``--device`` with one clear message."""
    from .simulation import DeviceError

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--device")
    known, _ = pre.parse_known_args(argv)
    if "-h" not in argv and "--help" not in argv:
        try:
            _init_warp()
            _resolve_device(known.device)
        except DeviceError as exc:
            return _error(str(exc))
    from .bench import main as bench_main

    return bench_main(argv)


def _crash_report(argv: list[str]) -> Path | None:
    """Write the current exception's full traceback with the command and versions to a file
    (``$TMPDIR/warpmag-error-*.txt``); return its path (None if it cannot be written)."""
    import platform
    import tempfile
    import time
    import traceback

    try:
        from . import __version__

        fd, name = tempfile.mkstemp(prefix=time.strftime("warpmag-error-%Y%m%d-%H%M%S-"), suffix=".txt")
        with os.fdopen(fd, "w") as fh:
            fh.write(f"warpmag {__version__}, Python {platform.python_version()}, {platform.platform()}\n")
            fh.write("command: warpmag " + " ".join(argv) + "\n\n")
            fh.write(traceback.format_exc())
        return Path(name)
    except OSError:
        return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return _main(argv)
    except KeyboardInterrupt:
        return _error("interrupted", EXIT_INTERRUPTED)
    except Exception as exc:  # an internal error: one line here, the traceback in a file
        path = _crash_report(argv)
        where = f"; the full report is in {path}" if path else ""
        print(f"warpmag: internal error: {type(exc).__name__}: {_first_line(exc)}{where} (please attach it to a bug report)", file=sys.stderr)
        return EXIT_FAILURE


def _main(argv: list[str]) -> int:
    if argv[:1] == ["bench"]:
        return cmd_bench(argv[1:])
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
    handler = {"scenes": cmd_scenes, "run": cmd_run, "render": cmd_render, "export": cmd_export, "figure": cmd_figure, "view": cmd_view}[args.command]
    return handler(args)


if __name__ == "__main__":
    sys.exit(main())
