"""H5MD 1.1 trajectories (the run's output: :class:`WriterH5MD`, format ``h5md``), their
readers (whole, one frame, frame by frame, the header), and the restart checkpoint.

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
the frame being written (a resumed run drops the frames past its checkpoint and writes them
again). The checkpoint (``checkpoint.h5``) holds the full state (velocities too) bit for bit,
each dataset and the header with a CRC-32; it is written to a temporary file, flushed to disk
and renamed into place, and the checkpoint before it is kept as ``checkpoint.prev.h5``, so a
crash, a full disk or a damaged file costs at most the steps since the previous checkpoint
(``load_latest_checkpoint``).
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

import h5py
import numpy as np

from ..state import Snapshot
from .writer import Frame, Header, Writer, scene_overrides

__all__ = [
    "WriterH5MD",
    "read_trajectory",
    "read_header",
    "read_frame",
    "iter_frames",
    "frame_indices",
    "read_h5md_frame",
    "h5md_frame_count",
    "read_scene",
    "save_checkpoint",
    "load_checkpoint",
    "load_latest_checkpoint",
    "CheckpointError",
    "TIME_SERIES",
]

TIME_SERIES = {"position": (3, "m"), "orientation": (4, ""), "moment": (3, "A m2")}


WRITE_MARGIN = 256 << 10
"""Bytes of head room a frame or checkpoint write wants beyond its data (HDF5 chunk indices,
heaps, the superblock). HDF5 does not survive a write that fails half-way (the file's recorded
end lies past its real end and it no longer opens), so each write first checks that the disk
and the file-size limit leave this much more than its data, and refuses cleanly otherwise."""


def ensure_room(file: Path, needed: int):
    """Raise ``OSError`` (ENOSPC or EFBIG) when writing ``needed`` more bytes into ``file``
    (existing or not) would not fit on its disk or under the process's file-size limit
    (``ulimit -f``), before anything is written."""
    import errno
    import resource

    file = Path(file)
    needed = int(needed) + WRITE_MARGIN
    try:
        st = os.statvfs(file.parent)
        free = st.f_bavail * st.f_frsize
    except OSError:
        free = None
    if free is not None and free < needed:
        raise OSError(errno.ENOSPC, f"No space left on device: {free:,d} bytes free where '{file.name}' needs about {needed:,d}")
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    size = file.stat().st_size if file.exists() else 0
    if soft != resource.RLIM_INFINITY and size + needed > soft:
        raise OSError(errno.EFBIG, f"File too large: '{file.name}' would pass the file-size limit of {soft:,d} bytes (ulimit -f)")


def _version() -> str:
    from .. import __version__

    return __version__


class WriterH5MD(Writer, format="h5md", suffix=(".h5", ".h5md")):
    """Appends frames to an H5MD 1.1 file (a run's ``trajectory.h5``).

    Args:
        path: the ``.h5`` file.
        header: its semi-axes (written once), scene text (``/parameters/scene``) and run
            settings (attributes of ``/parameters/run``).
        resume_step: when given, open the existing file and drop any frame after this step
            (frames written after the checkpoint that a resumed run will write again).
    """

    description = "warpmag's own trajectory"

    def __init__(self, path, header: Header, resume_step: int | None = None):
        super().__init__(path, header)
        semi_axes = header.semi_axes
        n = len(semi_axes)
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
        try:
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
            if header.scene_text is not None:
                par.create_dataset("scene", data=header.scene_text, dtype=h5py.string_dtype("utf-8"))
            run = par.create_group("run")
            for k, v in header.run_info.items():
                run.attrs[k] = v
            f.close()
        except BaseException:
            try:
                f.close()
            except Exception:
                pass
            tmp.unlink(missing_ok=True)  # no half-written file left behind
            raise
        os.replace(tmp, self.path)
        self.f = h5py.File(self.path, "r+")

    @property
    def frame_count(self) -> int:
        return int(self.f["particles/filings/position/step"].shape[0])

    def write_frame(self, frame: Frame):
        """Append one frame (after the last; ``frame.index`` is not used) and flush it to disk
        (``OSError`` before writing anything if it would not fit: ``ensure_room``)."""
        grp = self.f["particles/filings"]
        data = {"position": frame.positions, "orientation": frame.orientations, "moment": frame.moments}
        ensure_room(self.path, sum(np.asarray(a, dtype=np.float32).nbytes + 16 for a in data.values()) + 4096)
        for name, arr in data.items():
            g = grp[name]
            t = g["step"].shape[0]
            for ds in ("value", "step", "time"):
                g[ds].resize(t + 1, axis=0)
            g["value"][t] = arr
            g["step"][t] = frame.step
            g["time"][t] = frame.time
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


def h5md_frame_count(path) -> int:
    """Number of frames in an H5MD trajectory (length of ``/particles/filings/position/value``)."""
    with h5py.File(path, "r") as f:
        return int(f["particles/filings/position/value"].shape[0])


def _step_time(group, frame: int, name: str):
    ds = group[name]
    if ds.shape == ():  # H5MD fixed interval: value times frame plus optional offset
        return ds[()] * frame + ds.attrs.get("offset", 0)
    return ds[frame]


def _frame_index(group, frame: int, path) -> int:
    """``frame`` (negative counts from the end) as an index into the file's frames; IndexError outside them."""
    count = group["position/value"].shape[0]
    if not -count <= frame < count:
        raise IndexError(f"frame {frame} out of range for {count} frames in {path}")
    return frame % count


def _indices(group, frames, path) -> list[int]:
    if frames is None:
        return list(range(group["position/value"].shape[0]))
    return [_frame_index(group, int(k), path) for k in frames]


def _pose(group, k: int):
    """Positions, orientations (float32), step and time of frame ``k``."""
    pos = np.asarray(group["position/value"][k], dtype=np.float32)
    quat = np.asarray(group["orientation/value"][k], dtype=np.float32)
    return pos, quat, int(_step_time(group["position"], k, "step")), float(_step_time(group["position"], k, "time"))


def _read_frame(group, k: int) -> Frame:
    pos, quat, step, time = _pose(group, k)
    mom = np.asarray(group["moment/value"][k], dtype=np.float32) if "moment/value" in group else np.zeros_like(pos)
    return Frame(index=k, step=step, time=time, positions=pos, orientations=quat, moments=mom)


def _semi_axes(group) -> np.ndarray:
    node = group["semi_axes"]
    axes = node["value"][0] if isinstance(node, h5py.Group) else node[()]
    return np.asarray(axes, dtype=np.float32)


def read_h5md_frame(path, frame: int):
    """Read one frame of an H5MD filings trajectory.

    Args:
        path: H5MD file.
        frame: Frame index (negative counts from the end).

    Returns:
        (positions [m] (N, 3) float32, orientations (x, y, z, w) (N, 4) float32,
        semi_axes [m] (N, 3) float32, step (int), time [s] (float)).
    """
    with h5py.File(path, "r") as f:
        g = f["particles/filings"]
        pos, quat, step, time = _pose(g, _frame_index(g, frame, path))
        axes = _semi_axes(g)
    return pos, quat, axes, step, time


def read_frame(path, frame: int) -> Frame:
    """One frame of a trajectory as the :class:`Frame` writers take (negative counts from the end;
    moments zero in a file without them)."""
    with h5py.File(path, "r") as f:
        g = f["particles/filings"]
        return _read_frame(g, _frame_index(g, frame, path))


def frame_indices(path, frames=None) -> list[int]:
    """The indices of ``frames`` (default all; negative count from the end) in the trajectory;
    IndexError for one outside it."""
    with h5py.File(path, "r") as f:
        return _indices(f["particles/filings"], frames, path)


def iter_frames(path, frames=None):
    """The trajectory's frames in turn (``frames`` as in :func:`frame_indices`) as
    :class:`Frame`\\ s, the file opened once."""
    with h5py.File(path, "r") as f:
        g = f["particles/filings"]
        for k in _indices(g, frames, path):
            yield _read_frame(g, k)


def read_header(path) -> Header:
    """What a writer is opened with, from a trajectory: its semi-axes, scene text and run
    settings (``/parameters/run``), and the path as the source."""
    with h5py.File(path, "r") as f:
        axes = _semi_axes(f["particles/filings"])
        info = dict(f["parameters/run"].attrs) if "parameters/run" in f else {}
        return Header(semi_axes=axes, scene_text=_scene_text(f), run_info=info, source=path)


def _scene_text(f: h5py.File) -> str | None:
    """The TOML text in an open file's ``/parameters/scene`` (bytes or str, scalar or 0-d), or None."""
    if "parameters/scene" not in f:
        return None
    raw = f["parameters/scene"][()]
    if isinstance(raw, np.ndarray):
        raw = raw.item()
    if not isinstance(raw, bytes):
        return str(raw)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:  # a damaged file: the text's bytes changed
        raise ValueError(f"/parameters/scene is not UTF-8 text (damaged at byte {exc.start})") from None


def read_scene_text(path) -> str | None:
    """The scene's TOML text stored in a trajectory's ``/parameters/scene``, or None if absent."""
    with h5py.File(path, "r") as f:
        return _scene_text(f)


def read_scene_overrides(path) -> dict:
    """The run's ``-o`` overrides (``/parameters/run`` attribute ``scene_overrides``; {} if none)."""
    with h5py.File(path, "r") as f:
        return scene_overrides(f["parameters/run"].attrs if "parameters/run" in f else {})


def read_scene(path):
    """The ``Scene`` a trajectory was run with: ``/parameters/scene`` with the run's overrides
    (``read_scene_overrides``) applied; errors name the file."""
    from ..scene import SceneError, parse_scene

    text = read_scene_text(path)
    if text is None:
        raise SceneError(f"trajectory '{path}': no /parameters/scene to read the scene from")
    return parse_scene(text, path=str(path), overrides=read_scene_overrides(path) or None)


_CKPT_ARRAYS = ("positions", "orientations", "velocities", "angular_velocities", "moments", "semi_axes")

CHECKPOINT_NAME = "checkpoint.h5"
"""The newest checkpoint in a run's folder."""
PREVIOUS_CHECKPOINT_NAME = "checkpoint.prev.h5"
"""The checkpoint before it, kept in case the newest is lost or damaged (two restart files, as
long-running MD codes keep)."""


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: missing, truncated, not HDF5, or failing its checksums."""


def _crc(data) -> int:
    """CRC-32 of an array's or a string's bytes, with its dtype and shape (so a reshaped or
    retyped array does not pass as the same)."""
    if isinstance(data, bytes):
        return zlib.crc32(data)
    if isinstance(data, str):
        return zlib.crc32(data.encode("utf-8"))
    a = np.ascontiguousarray(np.asarray(data))
    head = f"{a.dtype.str}{a.shape}".encode()
    return zlib.crc32(a.tobytes(), zlib.crc32(head))


def _attrs_crc(attrs) -> int:
    """CRC-32 of a file's root attributes (step, time, run settings) in name order."""
    crc = 0
    for k in sorted(attrs):
        if k == "header_crc32":
            continue
        v = attrs[k]
        if isinstance(v, bytes):
            v = v.decode("utf-8")
        b = v.encode("utf-8") if isinstance(v, str) else (lambda a: a.dtype.str.encode() + a.tobytes())(np.asarray(v))
        crc = zlib.crc32(k.encode("utf-8") + b"=" + b, crc)
    return crc


def _fsync(path: Path):
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _fsync_dir(path: Path):
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def save_checkpoint(path, snap: Snapshot, run_info: dict, scene_text: str):
    """Write the full state so that a crash at any moment leaves a usable checkpoint.

    The file is written to ``<path>.tmp``, every dataset and the header attributes with a CRC-32
    (``crc32`` on each dataset, ``header_crc32`` on the root), flushed to disk (fsync), then the
    old checkpoint is renamed to ``checkpoint.prev.h5`` beside it and the new one into its place.
    A write that fails (a full disk) removes the temporary file and leaves both checkpoints as
    they were.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    size = sum(np.asarray(getattr(snap, k)).nbytes for k in _CKPT_ARRAYS) + sum(np.asarray(v).nbytes for v in snap.stage_arrays.values())
    ensure_room(tmp, size + len(scene_text.encode("utf-8")))
    try:
        with h5py.File(tmp, "w") as f:
            for k in _CKPT_ARRAYS:
                data = np.asarray(getattr(snap, k))
                f.create_dataset(k, data=data).attrs["crc32"] = np.uint32(_crc(data))
            for k, v in snap.stage_arrays.items():
                v = np.asarray(v)
                f.create_dataset("stages/" + k, data=v).attrs["crc32"] = np.uint32(_crc(v))
            f.attrs["step"] = np.int64(snap.step)
            f.attrs["time"] = np.float64(snap.time)
            f.create_dataset("scene", data=scene_text, dtype=h5py.string_dtype("utf-8")).attrs["crc32"] = np.uint32(_crc(scene_text))
            for k, v in run_info.items():
                f.attrs["run_" + k] = v
            f.attrs["header_crc32"] = np.uint32(_attrs_crc(f.attrs))
        _fsync(tmp)
        if path.exists():
            os.replace(path, path.with_name(PREVIOUS_CHECKPOINT_NAME))
        os.replace(tmp, path)
        _fsync_dir(path.parent)
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise


def load_checkpoint(path) -> tuple[Snapshot, dict, str]:
    """Read and verify a checkpoint: (snapshot, run_info, scene_text).

    Raises:
        CheckpointError: the file is missing, truncated, not HDF5, lacks a dataset, or a CRC-32
            does not match (checkpoints written before checksums were added are read unchecked).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint '{path}': no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        size = path.stat().st_size
        raise CheckpointError(f"checkpoint '{path}': not a readable HDF5 file ({size:,d} bytes; truncated or damaged: {_short(exc)})") from None
    try:
        with f:
            missing = [k for k in (*_CKPT_ARRAYS, "scene") if k not in f] + [f"attribute {k}" for k in ("step", "time") if k not in f.attrs]
            if missing:
                raise CheckpointError(f"checkpoint '{path}': lacks {', '.join(missing)}")
            arrays = {}
            checked = "header_crc32" in f.attrs

            def read(name, ds):
                data = ds[()]
                if "crc32" in ds.attrs and _crc(data) != int(ds.attrs["crc32"]):
                    raise CheckpointError(f"checkpoint '{path}': dataset '{name}' fails its CRC-32 check (damaged)")
                return data

            for k in _CKPT_ARRAYS:
                arrays[k] = read(k, f[k])
            stages = {}
            if "stages" in f:
                names = []
                f["stages"].visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
                for name in names:
                    stages[name] = read("stages/" + name, f["stages"][name])
            arrays["stage_arrays"] = stages
            if checked and _attrs_crc(f.attrs) != int(f.attrs["header_crc32"]):
                raise CheckpointError(f"checkpoint '{path}': its header attributes (step, time, run settings) fail their CRC-32 check (damaged)")
            step = int(f.attrs["step"])
            time = float(f.attrs["time"])
            raw = f["scene"][()]
            text = raw.decode("utf-8") if isinstance(raw, bytes) else str(raw)
            if "crc32" in f["scene"].attrs and _crc(text) != int(f["scene"].attrs["crc32"]):
                raise CheckpointError(f"checkpoint '{path}': dataset 'scene' fails its CRC-32 check (damaged)")
            info = {k[4:]: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items() if k.startswith("run_")}
    except CheckpointError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:  # HDF5 errors inside a damaged file
        raise CheckpointError(f"checkpoint '{path}': damaged ({_short(exc)})") from None
    n = len(arrays["positions"])
    bad = [k for k in _CKPT_ARRAYS if len(arrays[k]) != n]
    if bad:
        raise CheckpointError(f"checkpoint '{path}': {', '.join(bad)} do not have {n} rows like positions")
    return Snapshot(step=step, time=time, **arrays), info, text


def _short(exc: BaseException) -> str:
    """The first line of an exception's message (h5py's can run over several)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def load_latest_checkpoint(out_dir) -> tuple[Snapshot, dict, str, Path, str | None]:
    """The newest usable checkpoint in a run's folder: ``checkpoint.h5``, else ``checkpoint.prev.h5``.

    Returns:
        (snapshot, run_info, scene_text, path, problem): ``problem`` is ``None`` when the newest
        was used, otherwise why it was not (the caller warns).

    Raises:
        CheckpointError: neither is usable (the message gives both reasons).
    """
    out_dir = Path(out_dir)
    newest, prev = out_dir / CHECKPOINT_NAME, out_dir / PREVIOUS_CHECKPOINT_NAME
    try:
        snap, info, text = load_checkpoint(newest)
        return snap, info, text, newest, None
    except CheckpointError as exc:
        problem = str(exc)
    if not prev.exists():
        if not newest.exists():
            raise CheckpointError(f"--resume: no checkpoint in '{out_dir}' (expected {newest})")
        raise CheckpointError(f"{problem}; there is no earlier checkpoint ({prev.name}) to fall back on")
    try:
        snap, info, text = load_checkpoint(prev)
    except CheckpointError as exc2:
        raise CheckpointError(f"{problem}; the earlier one is unusable too: {exc2}") from None
    return snap, info, text, prev, problem
