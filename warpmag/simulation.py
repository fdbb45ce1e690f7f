"""The simulation driver: strew, build the model, step, and write frames and checkpoints."""

from __future__ import annotations

import json
import math
import os
import time as _time
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from .io.h5md import CHECKPOINT_NAME, CheckpointError, WriterH5MD, load_latest_checkpoint, save_checkpoint
from .io.writer import Frame, Header
from .model import build_model
from .scene import Scene, SceneError, load_scene, parse_scene
from .solver import SolverSoftDEM
from .state import Snapshot, State
from .strew import strew as strew_particles

__all__ = ["Simulation", "SimulationError", "OutputError", "DeviceError", "resolve_device", "RunSummary"]


class SimulationError(RuntimeError):
    """The run went wrong (a non-finite state, an unusable output folder)."""


class OutputError(SimulationError):
    """Writing the run's output failed (a full disk, a folder that cannot be written): the
    frames and checkpoints written before are kept."""


class DeviceError(ValueError):
    """An unknown or unavailable Warp device was asked for."""


def resolve_device(name: str | None) -> str:
    """Map ``None`` / ``cpu`` / ``cuda`` / ``cuda:K`` to an available Warp device name.

    ``None`` picks the first GPU when there is one, else the CPU.
    """
    wp.init()
    cuda = [d.alias for d in wp.get_cuda_devices()] if wp.is_cuda_available() else []
    if name is None:
        return cuda[0] if cuda else "cpu"
    name = str(name).strip().lower()
    if name == "cpu":
        return "cpu"
    if name == "cuda":
        if not cuda:
            raise DeviceError("device 'cuda': no CUDA device is available on this machine (use --device cpu)")
        return cuda[0]
    if name in cuda:
        return name
    allowed = ", ".join(["cpu"] + (["cuda"] + cuda if cuda else []))
    raise DeviceError(f"device '{name}': unknown or unavailable; allowed here: {allowed}")


@dataclass
class RunSummary:
    steps: int
    wall_s: float
    particle_count: int
    frames_written: int
    device: str
    contact_overflow: int = 0
    """Contact candidates dropped over the run because a particle's lists were full (0 normally;
    a non-zero count means contacts were missed: a pile denser than the lists are sized for)."""

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def particle_steps_per_s(self) -> float:
        return self.steps_per_s * self.particle_count


class Simulation:
    """A scene's particles on one device, ready to run.

    Args:
        scene: a :class:`~warpmag.scene.Scene`, a built-in scene name or a scene file path.
        particles: particle count (default: the scene's ``particles.count``).
        device: ``"cpu"``, ``"cuda"``, ``"cuda:K"`` or ``None`` (the GPU when there is one).
        seed: strewing seed; the same scene, seed and device give the same trajectory.
        check_memory: refuse (``warpmag.resources.ResourceError``) before allocating anything
            when the run's estimated memory exceeds what the device has free
            (``warpmag.resources.estimate_memory``).

    Example:
        >>> import warpmag
        >>> sim = warpmag.Simulation("bar_magnet", particles=50, device="cpu", seed=1)
        >>> sim.run(5, progress=False).steps
        5
        >>> sim.snapshot().positions.shape
        (50, 3)
    """

    def __init__(self, scene, particles: int | None = None, device=None, seed: int = 0, *, check_memory: bool = True, _initial: Snapshot | None = None):
        if not isinstance(scene, Scene):
            scene = load_scene(scene)
        if particles is not None and particles < 0:
            raise SceneError(f"particles: must be >= 0, got {particles}")
        self.scene = scene
        self.seed = int(seed)
        self.device = resolve_device(device)
        if check_memory:
            from .resources import check_memory as _check_memory

            count = len(_initial.positions) if _initial is not None else (scene.particles.count if particles is None else int(particles))
            _check_memory(scene, count, self.device)
        if _initial is None:
            n = scene.particles.count if particles is None else int(particles)
            pos, quat, axes = strew_particles(scene, n, self.seed)
            _initial = Snapshot(0, 0.0, pos, quat, np.zeros_like(pos), np.zeros_like(pos), np.zeros_like(pos), axes)
        n = len(_initial.positions)
        self.model = build_model(scene, _initial.semi_axes, self.device)
        self.wp_state = State(n, self.device)
        """The device state, also :attr:`state` (the name before 0.2, kept)."""
        self.wp_state.assign(_initial.positions, _initial.orientations, _initial.velocities, _initial.angular_velocities, _initial.moments)
        self.solver = SolverSoftDEM(self.model, scene.simulation.dt)
        self.solver.restore_order(self.wp_state, _initial.stage_arrays)
        self.solver.restore_persistent(_initial.stage_arrays)
        self.wp_state.set_step(_initial.step, self.solver.dt)
        self._resume_info: dict | None = None
        """Run settings read from a checkpoint (total steps, frames) when resumed."""
        self.resume_warning: str | None = None
        """When resumed from the previous checkpoint because the newest was unusable: why."""
        self._damaged_checkpoint: Path | None = None
        """That unusable newest checkpoint: set aside (``checkpoint.h5.damaged``) when the run
        goes on, so that the next checkpoint does not rotate it over the good previous one."""
        self.last_fidelity = None
        """The fidelity of the last frame written (``warpmag.metrics.Fidelity``), if any."""

    @classmethod
    def from_arrays(cls, scene, positions, orientations, semi_axes, device=None, velocities=None, angular_velocities=None):
        """A simulation of given particles (no strewing): semi-axes are sorted per row to a >= b >= c."""
        if not isinstance(scene, Scene):
            scene = load_scene(scene)
        axes = np.asarray(semi_axes, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.diff(axes, axis=1) <= 0):
            raise SceneError("semi_axes: each row must be sorted a >= b >= c (the long axis is body x)")
        pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
        z = np.zeros_like(pos)
        snap = Snapshot(
            0,
            0.0,
            pos,
            np.asarray(orientations, dtype=np.float64).reshape(-1, 4),
            z if velocities is None else np.asarray(velocities, dtype=np.float64).reshape(-1, 3),
            z if angular_velocities is None else np.asarray(angular_velocities, dtype=np.float64).reshape(-1, 3),
            z,
            axes,
        )
        return cls(scene, device=device, _initial=snap)

    @classmethod
    def resume(cls, out_dir, device=None, check_memory: bool = True) -> "Simulation":
        """Continue a run from ``out_dir/checkpoint.h5`` (scene, seed and state come from it).

        A newest checkpoint that is missing, truncated or fails its checksums gives way to the
        previous one (``checkpoint.prev.h5``); ``resume_warning`` then says why and from which
        step the run goes on. Neither usable: :class:`SimulationError`.
        """
        out_dir = Path(out_dir)
        try:
            loaded = load_latest_checkpoint(out_dir)
        except CheckpointError as exc:
            raise SimulationError(str(exc)) from None
        return cls._from_checkpoint(out_dir, loaded, device=device, check_memory=check_memory)

    @classmethod
    def _from_checkpoint(cls, out_dir: Path, loaded: tuple, **kwargs) -> "Simulation":
        """The run of a loaded checkpoint (``load_latest_checkpoint``'s tuple); ``kwargs`` go to
        the constructor with the checkpoint's scene, seed and state."""
        snap, info, text, ckpt, problem = loaded
        try:
            overrides = json.loads(info.get("scene_overrides", "{}"))
            scene = parse_scene(text, path=str(info.get("scene_path", ckpt)), overrides=overrides or None)
        except (ValueError, TypeError) as exc:  # SceneError is a ValueError
            raise SimulationError(f"checkpoint '{ckpt}': its scene cannot be rebuilt: {exc}") from None
        try:
            sim = cls(scene, seed=int(info.get("seed", 0)), _initial=snap, **kwargs)
        except ValueError as exc:  # stage arrays of the wrong shape (solver.restore_persistent)
            if isinstance(exc, (SceneError, DeviceError)):
                raise
            raise SimulationError(f"checkpoint '{ckpt}': {exc}") from None
        sim._resume_info = info
        if problem is not None:
            sim.resume_warning = f"{problem}; resuming from the previous checkpoint '{ckpt}' at step {snap.step:,d}"
            damaged = out_dir / CHECKPOINT_NAME
            sim._damaged_checkpoint = damaged if damaged.exists() else None
        return sim

    # ----------------------------------------------------------------------------------------

    @property
    def particle_count(self) -> int:
        return self.model.particle_count

    @property
    def state(self) -> State:
        """The device state (Warp arrays: ``particle_pos``, ``particle_quat``, ...), the one the
        solver steps; :meth:`snapshot` gives numpy copies. ``wp_state`` is the same object.

        Until 0.3 it also answers the :class:`~warpmag.state.Snapshot` names it answered before
        0.2 (``sim.state.positions``, ``.orientations``, ``.velocities``, ``.angular_velocities``,
        ``.moments``, ``.semi_axes``, ``.stage_arrays``) from :meth:`snapshot`, with a
        ``DeprecationWarning``."""
        state = self.wp_state
        state._snapshot_source = weakref.WeakMethod(self.snapshot)
        return state

    def snapshot(self) -> Snapshot:
        """Numpy copies of the current state (positions, orientations, semi_axes, moments, ...),
        in particle-id order: one device-to-host copy per array."""
        return self.wp_state.snapshot(self.model.semi_axes_np)

    def step(self, steps: int = 1):
        """Advance by ``steps`` steps without output."""
        self.solver.advance(self.wp_state, steps)

    def run_info(self, total_steps: int, frames: int) -> dict:
        return {
            "seed": self.seed,
            "particles": self.particle_count,
            "dt": self.solver.dt,
            "total_steps": int(total_steps),
            "frames": int(frames),
            "device": self.device,
            "scene_name": self.scene.name,
            "scene_path": self.scene.path,
            "scene_overrides": json.dumps(self.scene.overrides),
            "warp_version": wp.config.version,
        }

    def run(self, steps: int | None = None, progress: bool = True, out_dir=None, frames: int | None = None, stop_at: int | None = None) -> RunSummary:
        """Run to step ``steps`` (a total count: a resumed run continues to it).

        Args:
            steps: the run's total step count (default: the scene's ``simulation.steps``).
            progress: show a progress bar with steps/s and particle-steps/s.
            out_dir: folder for ``trajectory.h5`` (H5MD) and ``checkpoint.h5``; ``None`` writes nothing.
            frames: frames after the initial one (default: the scene's ``output.frames``).
            stop_at: stop early at this step (rounded up to the next frame), leaving a checkpoint
                there; the frame schedule still follows ``steps`` so ``resume`` continues it.
        """
        info = self._resume_info
        total = int(steps if steps is not None else (info["total_steps"] if info else self.scene.simulation.steps))
        nframes = int(frames if frames is not None else (info["frames"] if info else self.scene.output.frames))
        interval = max(1, math.ceil(total / max(nframes, 1)))
        start = self.wp_state.step
        writer = None
        ckpt_every = self.scene.output.checkpoint_every
        run_info = self.run_info(total, nframes)
        end = total if stop_at is None else min(total, max(int(stop_at), start))
        fresh = False  # a new trajectory file that no checkpoint refers to yet (removed if the run fails)
        if out_dir is not None:
            out_dir = Path(out_dir)
            traj = out_dir / "trajectory.h5"
            if self.particle_count == 0:
                raise SimulationError(f"output folder '{out_dir}': a run with no particles has nothing to write (particles.count must be >= 1)")
        open_error = None
        if out_dir is not None and self._writes_output:
            try:
                if self._damaged_checkpoint is not None and self._damaged_checkpoint.exists():
                    os.replace(self._damaged_checkpoint, self._damaged_checkpoint.with_name(self._damaged_checkpoint.name + ".damaged"))
                    self._damaged_checkpoint = None
                if info is not None and traj.exists():
                    writer = WriterH5MD(traj, Header(self._semi_axes(), self.scene.text, run_info), resume_step=start)
                else:
                    writer = WriterH5MD(traj, Header(self._semi_axes(), self.scene.text, run_info))
                    fresh = True
            except (OSError, KeyError, ValueError) as exc:  # KeyError, ValueError: a damaged trajectory's layout
                what = "cannot open" if info is not None and traj.exists() else "cannot write"
                open_error = OutputError(f"output folder '{out_dir}': {what} {traj.name}: {_first_line(exc)}")
        self._raise_shared(open_error)
        frames_written = 0
        bar = None
        if progress and self._writes_output:
            from tqdm import tqdm

            # a resumed run's bar counts from the checkpoint's step
            bar = tqdm(
                total=end,
                initial=min(start, end),
                unit="step",
                dynamic_ncols=True,
                desc=self.scene.name,
                mininterval=0.5,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]",
            )
        t0 = _time.perf_counter()
        done = False
        try:
            if out_dir is not None and self._first_frame_due(writer):
                self._frame(writer, out_dir, run_info, checkpoint=True)
                fresh = False
            while self.wp_state.step < end:
                step = self.wp_state.step
                nxt = min(total, (step // interval + 1) * interval)
                block = nxt - step
                self._advance(block)
                step = self.wp_state.step
                if bar is not None:
                    bar.update(block)
                    el = _time.perf_counter() - t0
                    rate = (step - start) / el if el > 0 else 0.0
                    bar.set_postfix_str(f"{rate:,.0f} steps/s, {rate * self.particle_count:.3g} particle-steps/s")
                k = step // interval
                if self._frame(writer, out_dir, run_info, checkpoint=(k % ckpt_every == 0) or step >= end):
                    frames_written += 1
            done = True
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                try:
                    writer.close()
                except OSError as exc:
                    if done:
                        raise OutputError(f"output folder '{out_dir}': closing {traj.name} failed: {_first_line(exc)}") from None
            if fresh and not done:
                # nothing refers to this file yet (no checkpoint was written): leave no half run
                try:
                    traj.unlink()
                except OSError:
                    pass
        wall = _time.perf_counter() - t0
        return RunSummary(self.wp_state.step - start, wall, self.particle_count, frames_written, self.device, self._dropped_candidates())

    # the run's seams: a distributed run (``warpmag.distributed``) steps, gathers and writes in these

    _writes_output = True
    """Whether this process writes the trajectory and shows the progress (a distributed run's rank 0)."""

    def _semi_axes(self) -> np.ndarray:
        """All particles' semi-axes (N, 3) in id order, for the trajectory."""
        return self.model.semi_axes_np

    def _advance(self, steps: int):
        """Advance by ``steps`` steps and wait for the device."""
        self.solver.advance(self.wp_state, steps)
        wp.synchronize_device(self.device)

    def _first_frame_due(self, writer) -> bool:
        """Whether the run's initial frame is still to be written (a new trajectory)."""
        return writer is not None and writer.frame_count == 0

    def _frame(self, writer, out_dir, run_info: dict, checkpoint: bool) -> bool:
        """At a frame's step: write it (and a checkpoint) when there is a writer, else only check
        the state. Returns whether a frame was written."""
        if writer is None:
            self._check_finite()
            return False
        self._write_safely(writer, out_dir, run_info, checkpoint)
        return True

    def _raise_shared(self, error: Exception | None):
        """Raise ``error`` if there is one (a distributed run raises the writer's error on every rank)."""
        if error is not None:
            raise error

    def _dropped_candidates(self) -> int:
        contacts = next((st for st in self.solver.stages if st.name == "contacts"), None)
        return contacts.dropped_candidates() if contacts is not None else 0

    def _write_safely(self, writer: WriterH5MD, out_dir: Path, run_info: dict, checkpoint: bool, snap: Snapshot | None = None):
        """:meth:`_write`, with a failed write (a full disk, a file-size limit) reported as an
        :class:`OutputError` that says what is kept."""
        try:
            self._write(writer, out_dir, run_info, checkpoint, snap)
        except OSError as exc:
            step = self.wp_state.step
            raise OutputError(
                f"output folder '{out_dir}': writing step {step:,d} failed: {_first_line(exc)}; the frames and checkpoint written "
                "before it are kept: free space (or lift the limit) and continue with --resume"
            ) from None
        except RuntimeError as exc:  # HDF5 failing inside a write (the room check passed, then the disk filled)
            if isinstance(exc, SimulationError):
                raise
            raise OutputError(
                f"output folder '{out_dir}': writing step {self.wp_state.step:,d} failed inside HDF5: {_first_line(exc)}; "
                "the checkpoints are kept, the trajectory may be damaged"
            ) from None

    def _check_finite(self, snap: Snapshot | None = None) -> Snapshot:
        snap = snap or self.snapshot()
        for name in ("positions", "orientations", "velocities", "angular_velocities", "moments"):
            a = getattr(snap, name)
            if not np.all(np.isfinite(a)):
                bad = int(np.nonzero(~np.all(np.isfinite(a.reshape(len(a), -1)), axis=1))[0][0])
                raise SimulationError(f"step {snap.step}: non-finite {name} (first at particle {bad}); the time step may be too large")
        return snap

    def fidelity(self, snap: Snapshot | None = None):
        """Illustration fidelity of the current (or given) state; ``None`` without sources."""
        if not self.scene.sources or self.particle_count == 0:
            return None
        from .metrics import fidelity

        snap = snap or self.snapshot()
        return fidelity(snap.positions, snap.orientations, snap.semi_axes, self.scene, time=snap.time)

    def _write(self, writer: WriterH5MD, out_dir: Path, run_info: dict, checkpoint: bool, snap: Snapshot | None = None):
        """Write the current state (or ``snap``, gathered with its ``stage_arrays`` for a
        checkpoint) as a frame, its observables and, with ``checkpoint``, a checkpoint."""
        snap = self._check_finite(snap)
        writer.write_frame(Frame.from_snapshot(snap, writer.frame_count))
        if self.scene.output.observables:
            fid = self.fidelity(snap)
            if fid is not None:
                self.last_fidelity = fid
                writer.write_observables(
                    snap.step,
                    snap.time,
                    {
                        "alignment_median_deg": fid.median_angle_deg,
                        "alignment_p90_deg": fid.p90_angle_deg,
                        "alignment_inplane_median_deg": fid.median_inplane_deg,
                        "alignment_inplane_p90_deg": fid.p90_inplane_deg,
                        "chain_contacts": fid.chain_contacts,
                        "on_plate": fid.on_plate,
                        "off_plate": fid.off_plate,
                        "above_plate": fid.above_plate,
                        "below_plate": fid.below_plate,
                    },
                )
        if checkpoint:
            if not snap.stage_arrays:
                snap.stage_arrays = self.solver.persistent_arrays(self.wp_state)
            save_checkpoint(out_dir / "checkpoint.h5", snap, run_info, self.scene.text)


def _first_line(exc: BaseException) -> str:
    """An OS or HDF5 error in one line (h5py's messages can run over several)."""
    lines = str(exc).strip().splitlines()
    text = lines[0] if lines else type(exc).__name__
    errno = getattr(exc, "errno", None)
    if errno and os.strerror(errno) not in text:
        text += f" ({os.strerror(errno)})"
    return text
