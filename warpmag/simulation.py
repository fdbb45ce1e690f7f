"""The simulation driver: strew, build the model, step, and write frames and checkpoints."""

from __future__ import annotations

import json
import math
import time as _time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from .io_h5md import WriterH5MD, load_checkpoint, save_checkpoint
from .model import build_model
from .scene import Scene, SceneError, load_scene, parse_scene
from .solver import SolverSoftDEM
from .state import Snapshot, State
from .strew import strew as strew_particles

__all__ = ["Simulation", "SimulationError", "DeviceError", "resolve_device", "RunSummary"]


class SimulationError(RuntimeError):
    """The run went wrong (a non-finite state, an unusable output folder)."""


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

    Example:
        >>> import warpmag
        >>> sim = warpmag.Simulation("bar_magnet", particles=50, device="cpu", seed=1)
        >>> sim.run(5, progress=False).steps
        5
        >>> sim.state.positions.shape
        (50, 3)
    """

    def __init__(self, scene, particles: int | None = None, device=None, seed: int = 0, *, _initial: Snapshot | None = None):
        if not isinstance(scene, Scene):
            scene = load_scene(scene)
        if particles is not None and particles < 0:
            raise SceneError(f"particles: must be >= 0, got {particles}")
        self.scene = scene
        self.seed = int(seed)
        self.device = resolve_device(device)
        if _initial is None:
            n = scene.particles.count if particles is None else int(particles)
            pos, quat, axes = strew_particles(scene, n, self.seed)
            _initial = Snapshot(0, 0.0, pos, quat, np.zeros_like(pos), np.zeros_like(pos), np.zeros_like(pos), axes)
        n = len(_initial.positions)
        self.model = build_model(scene, _initial.semi_axes, self.device)
        self.wp_state = State(n, self.device)
        self.wp_state.assign(_initial.positions, _initial.orientations, _initial.velocities, _initial.angular_velocities, _initial.moments)
        self.solver = SolverSoftDEM(self.model, scene.simulation.dt)
        self.solver.restore_persistent(_initial.stage_arrays)
        self.wp_state.set_step(_initial.step, self.solver.dt)
        self._resume_info: dict | None = None
        """Run settings read from a checkpoint (total steps, frames) when resumed."""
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
    def resume(cls, out_dir, device=None) -> "Simulation":
        """Continue a run from ``out_dir/checkpoint.h5`` (scene, seed and state come from it)."""
        out_dir = Path(out_dir)
        ckpt = out_dir / "checkpoint.h5"
        if not ckpt.exists():
            raise SimulationError(f"--resume: no checkpoint in '{out_dir}' (expected {ckpt})")
        snap, info, text = load_checkpoint(ckpt)
        overrides = json.loads(info.get("scene_overrides", "{}"))
        scene = parse_scene(text, path=str(info.get("scene_path", ckpt)), overrides=overrides or None)
        sim = cls(scene, device=device, seed=int(info.get("seed", 0)), _initial=snap)
        sim._resume_info = info
        return sim

    # ----------------------------------------------------------------------------------------

    @property
    def particle_count(self) -> int:
        return self.model.particle_count

    @property
    def state(self) -> Snapshot:
        """Numpy copies of the current state (positions, orientations, semi_axes, moments, ...)."""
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
        state = self.wp_state
        start = state.step
        writer = None
        ckpt_every = self.scene.output.checkpoint_every
        run_info = self.run_info(total, nframes)
        if out_dir is not None:
            out_dir = Path(out_dir)
            traj = out_dir / "trajectory.h5"
            try:
                if info is not None and traj.exists():
                    writer = WriterH5MD(traj, self.model.semi_axes_np, self.scene.text, run_info, resume_step=start)
                else:
                    writer = WriterH5MD(traj, self.model.semi_axes_np, self.scene.text, run_info)
            except OSError as exc:
                raise SimulationError(f"output folder '{out_dir}': cannot write {traj.name}: {exc}") from None
            if writer.frame_count == 0:
                self._write(writer, out_dir, run_info, checkpoint=True)
        frames_written = 0
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=max((total if stop_at is None else min(total, stop_at)) - start, 0),
                unit="step",
                dynamic_ncols=True,
                desc=self.scene.name,
                mininterval=0.5,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]",
            )
        t0 = _time.perf_counter()
        end = total if stop_at is None else min(total, max(int(stop_at), start))
        try:
            while state.step < end:
                nxt = min(total, (state.step // interval + 1) * interval)
                block = nxt - state.step
                self.solver.advance(state, block)
                wp.synchronize_device(self.device)
                if bar is not None:
                    bar.update(block)
                    el = _time.perf_counter() - t0
                    rate = (state.step - start) / el if el > 0 else 0.0
                    bar.set_postfix_str(f"{rate:,.0f} steps/s, {rate * self.particle_count:.3g} particle-steps/s")
                if writer is not None:
                    k = state.step // interval
                    self._write(writer, out_dir, run_info, checkpoint=(k % ckpt_every == 0) or state.step >= end)
                    frames_written += 1
                else:
                    self._check_finite()
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
        wall = _time.perf_counter() - t0
        contacts = next((st for st in self.solver.stages if st.name == "contacts"), None)
        overflow = int(contacts.overflow.numpy()[0]) if contacts is not None else 0
        return RunSummary(state.step - start, wall, self.particle_count, frames_written, self.device, overflow)

    def _check_finite(self, snap: Snapshot | None = None) -> Snapshot:
        snap = snap or self.state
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

        snap = snap or self.state
        return fidelity(snap.positions, snap.orientations, snap.semi_axes, self.scene)

    def _write(self, writer: WriterH5MD, out_dir: Path, run_info: dict, checkpoint: bool):
        snap = self._check_finite()
        writer.write_frame(snap)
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
            snap.stage_arrays = self.solver.persistent_arrays()
            save_checkpoint(out_dir / "checkpoint.h5", snap, run_info, self.scene.text)
