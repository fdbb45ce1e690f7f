"""H5MD 1.1 trajectory output and the restart checkpoint.

Trajectory layout (``trajectory.h5``)::

    /h5md                      attrs version = [1, 1]; groups author (name), creator (name, version)
    /particles/filings/box     attrs dimension = 3, boundary = ["none", "none", "none"]
    /particles/filings/position     {value (T, N, 3) float32 [m], step (T,), time (T,) [s]}
    /particles/filings/orientation  {value (T, N, 4) float32, quaternion (x, y, z, w), body to world}
    /particles/filings/moment       {value (T, N, 3) float32 [A m^2]}
    /particles/filings/semi_axes    (N, 3) float32 [m], fixed
    /parameters/scene          the scene's TOML text
    /parameters/run            attrs seed, particles, dt, device, ...
    /observables/<name>        {value (T,), step (T,), time (T,)}: alignment_median_deg,
                               alignment_p90_deg, alignment_inplane_median_deg,
                               alignment_inplane_p90_deg, chain_contacts, on_plate, off_plate, above_plate, below_plate

Frames are appended as the run goes and the file is flushed after each, so a crash loses at most
the frame being written. The checkpoint (``checkpoint.h5``) holds the full state (velocities
too) bit for bit; it is written to a temporary file and renamed over the old one, so a crash
while writing never leaves a broken checkpoint.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from .state import Snapshot

__all__ = ["WriterH5MD", "read_trajectory", "save_checkpoint", "load_checkpoint", "TIME_SERIES"]

TIME_SERIES = {"position": (3, "m"), "orientation": (4, ""), "moment": (3, "A m2")}


def _version() -> str:
    from . import __version__

    return __version__


class WriterH5MD:
    """Appends frames to an H5MD 1.1 file.

    Args:
        path: the ``.h5`` file.
        semi_axes: (N, 3) semi-axes, written once.
        scene_text: the scene's TOML source, stored in ``/parameters/scene``.
        run_info: scalar settings stored as attributes of ``/parameters/run``.
        resume_step: when given, open the existing file and drop any frame after this step
            (frames written after the checkpoint that a resumed run will write again).
    """

    def __init__(self, path, semi_axes: np.ndarray, scene_text: str, run_info: dict, resume_step: int | None = None):
        self.path = Path(path)
        n = len(semi_axes)
        self.particle_count = n
        if resume_step is not None:
            self.f = h5py.File(self.path, "r+")
            grp = self.f["particles/filings"]
            steps = grp["position/step"][:]
            keep = int(np.searchsorted(steps, resume_step, side="right"))
            for name in TIME_SERIES:
                for ds in ("value", "step", "time"):
                    grp[name][ds].resize(keep, axis=0)
            for g in self.f.get("observables", {}).values():
                k = int(np.searchsorted(g["step"][:], resume_step, side="right"))
                for ds in ("value", "step", "time"):
                    g[ds].resize(k, axis=0)
            self.f.flush()
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(self.path.name + ".partial")
        f = h5py.File(tmp, "w")
        h5 = f.create_group("h5md")
        h5.attrs["version"] = np.array([1, 1], dtype=np.int32)
        h5.create_group("author").attrs["name"] = os.environ.get("USER", "warpmag user") or "warpmag user"
        cr = h5.create_group("creator")
        cr.attrs["name"] = "warpmag"
        cr.attrs["version"] = _version()
        grp = f.create_group("particles/filings")
        box = grp.create_group("box")
        box.attrs["dimension"] = np.int32(3)
        box.attrs["boundary"] = np.array([b"none", b"none", b"none"], dtype="S4")
        chunk_n = max(1, min(n, 1 << 18))
        for name, (k, unit) in TIME_SERIES.items():
            g = grp.create_group(name)
            v = g.create_dataset("value", shape=(0, n, k), maxshape=(None, n, k), dtype=np.float32, chunks=(1, chunk_n, k))
            if unit:
                v.attrs["unit"] = unit
            g.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(256,))
            t = g.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(256,))
            t.attrs["unit"] = "s"
        sa = grp.create_dataset("semi_axes", data=np.asarray(semi_axes, dtype=np.float32))
        sa.attrs["unit"] = "m"
        par = f.create_group("parameters")
        par.create_dataset("scene", data=scene_text, dtype=h5py.string_dtype("utf-8"))
        run = par.create_group("run")
        for k, v in run_info.items():
            run.attrs[k] = v
        f.close()
        os.replace(tmp, self.path)
        self.f = h5py.File(self.path, "r+")

    @property
    def frame_count(self) -> int:
        return int(self.f["particles/filings/position/step"].shape[0])

    def write_frame(self, snap: Snapshot):
        """Append one frame and flush it to disk."""
        grp = self.f["particles/filings"]
        data = {"position": snap.positions, "orientation": snap.orientations, "moment": snap.moments}
        for name, arr in data.items():
            g = grp[name]
            t = g["step"].shape[0]
            for ds in ("value", "step", "time"):
                g[ds].resize(t + 1, axis=0)
            g["value"][t] = arr
            g["step"][t] = snap.step
            g["time"][t] = snap.time
        self.f.flush()

    def write_observables(self, step: int, time: float, values: dict):
        """Append scalar observables (H5MD ``/observables/<name>/{value, step, time}``) and flush."""
        obs = self.f.require_group("observables")
        for name, v in values.items():
            if name not in obs:
                g = obs.create_group(name)
                g.create_dataset("value", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(256,))
                g.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(256,))
                g.create_dataset("time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(256,))
            g = obs[name]
            t = g["step"].shape[0]
            for ds in ("value", "step", "time"):
                g[ds].resize(t + 1, axis=0)
            g["value"][t] = float(v)
            g["step"][t] = step
            g["time"][t] = time
        self.f.flush()

    def close(self):
        if self.f is not None:
            self.f.close()
            self.f = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_trajectory(path) -> dict:
    """Read a whole trajectory into numpy: keys position, orientation, moment (T, N, k), step, time, semi_axes, scene."""
    with h5py.File(path, "r") as f:
        grp = f["particles/filings"]
        out = {name: grp[name]["value"][:] for name in TIME_SERIES}
        out["step"] = grp["position/step"][:]
        out["time"] = grp["position/time"][:]
        out["semi_axes"] = grp["semi_axes"][:]
        out["scene"] = _scene_text(f)
    return out


def _scene_text(f: h5py.File) -> str | None:
    """The TOML text in an open file's ``/parameters/scene`` (bytes or str, scalar or 0-d), or None."""
    if "parameters/scene" not in f:
        return None
    raw = f["parameters/scene"][()]
    if isinstance(raw, np.ndarray):
        raw = raw.item()
    return raw.decode("utf-8") if isinstance(raw, bytes) else str(raw)


def read_scene_text(path) -> str | None:
    """The scene's TOML text stored in a trajectory's ``/parameters/scene``, or None if absent."""
    with h5py.File(path, "r") as f:
        return _scene_text(f)


def read_scene_overrides(path) -> dict:
    """The run's ``-o`` overrides (``/parameters/run`` attribute ``scene_overrides``; {} if none)."""
    import json

    with h5py.File(path, "r") as f:
        raw = f["parameters/run"].attrs.get("scene_overrides", "{}") if "parameters/run" in f else "{}"
    return json.loads(raw.decode("utf-8") if isinstance(raw, bytes) else str(raw))


def read_scene(path):
    """The ``Scene`` a trajectory was run with: ``/parameters/scene`` with the run's overrides
    (``read_scene_overrides``) applied; errors name the file."""
    from .scene import SceneError, parse_scene

    text = read_scene_text(path)
    if text is None:
        raise SceneError(f"trajectory '{path}': no /parameters/scene to read the scene from")
    return parse_scene(text, path=str(path), overrides=read_scene_overrides(path) or None)


_CKPT_ARRAYS = ("positions", "orientations", "velocities", "angular_velocities", "moments", "semi_axes")


def save_checkpoint(path, snap: Snapshot, run_info: dict, scene_text: str):
    """Write the full state atomically (temporary file, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(tmp, "w") as f:
        for k in _CKPT_ARRAYS:
            f.create_dataset(k, data=getattr(snap, k))
        for k, v in snap.stage_arrays.items():
            f.create_dataset("stages/" + k, data=v)
        f.attrs["step"] = np.int64(snap.step)
        f.attrs["time"] = np.float64(snap.time)
        f.create_dataset("scene", data=scene_text, dtype=h5py.string_dtype("utf-8"))
        for k, v in run_info.items():
            f.attrs["run_" + k] = v
    os.replace(tmp, path)


def load_checkpoint(path) -> tuple[Snapshot, dict, str]:
    """Read a checkpoint: (snapshot, run_info, scene_text)."""
    with h5py.File(path, "r") as f:
        arrays = {k: f[k][:] for k in _CKPT_ARRAYS}
        stages = {}
        if "stages" in f:
            f["stages"].visititems(lambda name, obj: stages.__setitem__(name, obj[:]) if isinstance(obj, h5py.Dataset) else None)
        arrays["stage_arrays"] = stages
        step = int(f.attrs["step"])
        time = float(f.attrs["time"])
        raw = f["scene"][()]
        text = raw.decode("utf-8") if isinstance(raw, bytes) else raw
        info = {k[4:]: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items() if k.startswith("run_")}
    return Snapshot(step=step, time=time, **arrays), info, text
