"""What the browser viewer shows, read from an H5MD trajectory and encoded for the page.

* ``Trajectory``: one warpmag trajectory, re-opened read-only for every request so that a run
  still being written shows its new frames. Files are opened **without HDF5 file locking**: a
  running ``warpmag run`` holds the file open for writing, and a locking reader (as
  ``warpmag.io.h5md.read_h5md_frame`` is) is refused with "unable to lock file" until the run
  ends. The writer flushes after every frame, so a frame counted in all three time series
  (position, orientation, step) is complete on disk.
* ``encode_frame``: one frame as compact binary (the layout is in ``FRAME_MAGIC``'s note).
* ``field_lines``: field lines of the applied field in the plate's plane, traced by RK4.

Errors a user can cause (a missing, truncated or foreign file; a frame index out of range) are
``ViewerError`` with one message naming the file and the value; the server sends it to the page
and stays up.
"""

from __future__ import annotations

import json
import math
import os
import threading
import tomllib
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

__all__ = [
    "FRAME_MAGIC",
    "FrameData",
    "Trajectory",
    "ViewerError",
    "FrameRangeError",
    "TrajectoryUnavailable",
    "decode_frame",
    "encode_frame",
    "field_lines",
    "resolve_trajectory",
]

_FILINGS = "particles/filings"

FRAME_MAGIC = b"WMV1"
"""First 4 bytes of a frame. Layout (little endian)::

    0   4 bytes   b"WMV1"
    4   uint32    L: length of the JSON header in bytes (a multiple of 4, space padded)
    8   L bytes   JSON header: frame, frames, step, time, count, field_range, bounds, metric, and
                  sections {name: {offset, dtype ("f32" | "f16"), components}}
    ... sections, each at a 4-byte aligned offset from the start of the buffer:
        position     f32 x 3   centres [m]
        orientation  f16 or f32 x 4   quaternions (x, y, z, w), body to world
        alignment    f16 x 1   angle [deg] between the long axis and B (3-D, ``metrics.alignment_angles``)
        inplane      f16 x 1   the same in the plate's plane (``metrics.inplane_angles``)
        field        f32 x 1   |B| [T] of the applied field at the centre
"""


class ViewerError(ValueError):
    """Bad input the viewer reports in one message (a file, a key or a value named)."""


class FrameRangeError(ViewerError):
    """A frame index outside the trajectory."""


class TrajectoryUnavailable(ViewerError):
    """The trajectory cannot be read now (missing, truncated, damaged or not a warpmag file)."""


def resolve_trajectory(path) -> Path:
    """The trajectory file of ``path``: the file itself, or ``trajectory.h5`` in a run folder."""
    p = Path(path)
    if p.is_dir():
        t = p / "trajectory.h5"
        if not t.exists():
            raise TrajectoryUnavailable(f"run folder '{p}': holds no trajectory.h5 (give a folder written by 'warpmag run' or a trajectory .h5 file)")
        return t
    if not p.exists():
        raise TrajectoryUnavailable(f"trajectory '{p}': no such file or folder")
    return p


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


@dataclass
class FrameData:
    """One frame as read from the file (float32 arrays)."""

    index: int
    step: int
    time: float
    positions: np.ndarray  # (N, 3) [m]
    orientations: np.ndarray  # (N, 4) (x, y, z, w)


class Trajectory:
    """A warpmag H5MD trajectory, read for the viewer (thread safe; every call re-opens the file).

    Args:
        path: the trajectory file or a run folder holding ``trajectory.h5``.
    """

    def __init__(self, path):
        self.path = resolve_trajectory(path)
        self._lock = threading.Lock()
        self._scene_cache = None  # (file key, Scene, RenderScene, text)
        self._frame_cache: OrderedDict = OrderedDict()
        self._lines_cache = None

    # ---- opening --------------------------------------------------------------------------

    def _open(self) -> h5py.File:
        p = self.path
        if not p.exists():
            raise TrajectoryUnavailable(f"trajectory '{p}': no such file (was it moved or deleted?)")
        try:
            return h5py.File(p, "r", locking=False)
        except OSError as exc:
            size = p.stat().st_size if p.exists() else 0
            raise TrajectoryUnavailable(
                f"trajectory '{p}': not a readable HDF5 file ({size:,d} bytes; truncated, damaged or another format: {_first_line(exc)})"
            ) from None

    def _key(self):
        """Identity of the file's current contents (changes when frames are appended)."""
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return (st.st_ino, st.st_size, st.st_mtime_ns)

    def _group(self, f: h5py.File):
        if f"{_FILINGS}/position/value" not in f:
            if "positions" in f and "step" in f.attrs:
                raise TrajectoryUnavailable(f"'{self.path}' is a warpmag checkpoint, not a trajectory; give the trajectory.h5 beside it")
            raise TrajectoryUnavailable(f"trajectory '{self.path}': an HDF5 file but not an H5MD trajectory written by warpmag (no /{_FILINGS}/position)")
        g = f[_FILINGS]
        for name in ("orientation/value", "semi_axes"):
            if name not in g:
                raise TrajectoryUnavailable(f"trajectory '{self.path}': lacks /{_FILINGS}/{name} (not written by warpmag)")
        return g

    def _guard(self, fn):
        """Run ``fn(file)`` on a freshly opened file; HDF5 errors become one ``TrajectoryUnavailable``."""
        f = self._open()
        try:
            with f:
                return fn(f)
        except ViewerError:
            raise
        except (OSError, KeyError, ValueError, RuntimeError, TypeError, IndexError) as exc:
            raise TrajectoryUnavailable(f"trajectory '{self.path}': cannot be read ({_first_line(exc)}; damaged, or being written: try again)") from None

    @staticmethod
    def _count(g) -> int:
        """Frames complete in every time series (a run being written may have resized one already)."""
        n = [g["position/value"].shape[0], g["orientation/value"].shape[0]]
        for name in ("position/step", "position/time"):
            if name in g and g[name].shape != ():
                n.append(g[name].shape[0])
        return int(min(n))

    # ---- reading --------------------------------------------------------------------------

    def frame_count(self) -> int:
        return self._guard(lambda f: self._count(self._group(f)))

    def info(self) -> dict:
        """Frame and particle counts (what the page polls)."""

        def read(f):
            g = self._group(f)
            return {"frames": self._count(g), "particles": int(g["position/value"].shape[1])}

        return self._guard(read)

    def semi_axes(self) -> np.ndarray:
        def read(f):
            node = self._group(f)["semi_axes"]
            axes = node["value"][0] if isinstance(node, h5py.Group) else node[()]
            return np.ascontiguousarray(axes, dtype=np.float32).reshape(-1, 3)

        return self._guard(read)

    def check_index(self, frame: int, count: int) -> int:
        if not -count <= frame < count:
            if count == 0:
                raise FrameRangeError(f"frame {frame}: trajectory '{self.path}' holds no frames yet")
            raise FrameRangeError(f"frame {frame}: out of range, trajectory '{self.path}' has {count} frames (0..{count - 1})")
        return frame % count

    def read_frame(self, frame: int) -> FrameData:
        def read(f):
            g = self._group(f)
            k = self.check_index(frame, self._count(g))
            pos = np.asarray(g["position/value"][k], dtype=np.float32)
            quat = np.asarray(g["orientation/value"][k], dtype=np.float32)
            step = int(_series_value(g["position"], "step", k))
            time = float(_series_value(g["position"], "time", k))
            return FrameData(k, step, time, pos, quat)

        return self._guard(read)

    def observables(self, step: int) -> dict:
        """The run's stored fidelity observables at ``step`` (empty where not stored)."""

        def read(f):
            out = {}
            obs = f.get("observables")
            if obs is None:
                return out
            for name in ("alignment_median_deg", "alignment_p90_deg", "alignment_inplane_median_deg", "alignment_inplane_p90_deg"):
                if name in obs and "step" in obs[name]:
                    steps = obs[name]["step"][:]
                    hit = np.nonzero(steps == step)[0]
                    if hit.size:
                        out[name] = float(obs[name]["value"][int(hit[-1])])
            return out

        return self._guard(read)

    def scene(self):
        """(``Scene``, ``RenderScene``, scene TOML text) of the run: ``/parameters/scene`` with the
        run's ``-o`` overrides. ``TrajectoryUnavailable`` if absent or invalid."""
        key = self._key()
        with self._lock:
            if self._scene_cache is not None and self._scene_cache[0] == key:
                return self._scene_cache[1:]

        def read(f):
            if "parameters/scene" not in f:
                raise TrajectoryUnavailable(f"trajectory '{self.path}': no /parameters/scene (not written by 'warpmag run'): the viewer needs the scene to draw the plate and sources")
            raw = f["parameters/scene"][()]
            raw = raw.item() if isinstance(raw, np.ndarray) else raw
            try:
                text = raw.decode("utf-8") if isinstance(raw, bytes) else str(raw)
            except UnicodeDecodeError as exc:
                raise TrajectoryUnavailable(f"trajectory '{self.path}': /parameters/scene is not UTF-8 text (damaged at byte {exc.start})") from None
            over = f["parameters/run"].attrs.get("scene_overrides", "{}") if "parameters/run" in f else "{}"
            over = json.loads(over.decode("utf-8") if isinstance(over, bytes) else str(over))
            return text, over

        text, overrides = self._guard(read)
        from warpmag.scene import SceneError, parse_scene

        try:
            scene = parse_scene(text, path=str(self.path), overrides=overrides or None)
            rscene = _render_scene(scene, text, overrides, str(self.path))
        except (SceneError, tomllib.TOMLDecodeError, ValueError) as exc:
            raise TrajectoryUnavailable(f"trajectory '{self.path}': its stored scene is not valid ({_first_line(exc)})") from None
        with self._lock:
            self._scene_cache = (key, scene, rscene, text)
        return scene, rscene, text

    # ---- encoded products (cached) --------------------------------------------------------

    def encoded_frame(self, frame: int, quat_dtype: str = "f16") -> bytes:
        """``encode_frame`` of frame ``frame``; the last few are cached while the file is unchanged."""
        count = self.frame_count()
        k = self.check_index(frame, count)
        key = (k, quat_dtype, self._key())
        with self._lock:
            hit = self._frame_cache.get(key)
            if hit is not None:
                self._frame_cache.move_to_end(key)
                return hit
        scene, _, _ = self.scene()
        data = encode_frame(self.read_frame(k), scene, count, self.semi_axes(), quat_dtype, self.observables)
        with self._lock:
            self._frame_cache[key] = data
            while len(self._frame_cache) > 6:
                self._frame_cache.popitem(last=False)
        return data

    def field_lines(self) -> dict:
        """``field_lines`` of the run's scene, computed once."""
        with self._lock:
            if self._lines_cache is not None:
                return self._lines_cache
        scene, _, _ = self.scene()
        axes = self.semi_axes()
        lift = float(np.median(axes[:, 2])) if axes.size else 0.0
        lines = field_lines(scene, z=scene.plate.z + lift)
        with self._lock:
            self._lines_cache = lines
        return lines


def _render_scene(scene, text: str, overrides: dict, path: str):
    """The offline renderer's ``RenderScene`` of a scene (what ``warpmag render`` draws)."""
    try:
        from warpmag.drawing import RenderScene
    except ImportError:  # the renderer's own RenderScene, built from the TOML tables
        from warpmag.render.renderer import RenderScene
        from warpmag.scene import apply_overrides

        return RenderScene.from_dict(apply_overrides(tomllib.loads(text), overrides, path=path))
    return RenderScene.from_scene(scene)


def _series_value(group, name: str, frame: int):
    """A time series' step or time at ``frame`` (H5MD: a dataset, or a fixed interval scalar)."""
    ds = group[name]
    if ds.shape == ():
        return ds[()] * frame + ds.attrs.get("offset", 0)
    return ds[frame]


# --------------------------------------------------------------------------------------------
# Binary frames
# --------------------------------------------------------------------------------------------


def _metric(fr: FrameData, scene, observables, semi_axes) -> dict:
    """Median / p90 alignment of the frame: the run's stored observables at this step, else the
    same statistics computed here with ``warpmag.metrics`` (``counted_filings``, the angles)."""
    stored = observables(fr.step) if observables is not None else {}
    if "alignment_median_deg" in stored and "alignment_p90_deg" in stored:
        return {
            "median_deg": stored["alignment_median_deg"],
            "p90_deg": stored["alignment_p90_deg"],
            "median_inplane_deg": stored.get("alignment_inplane_median_deg"),
            "p90_inplane_deg": stored.get("alignment_inplane_p90_deg"),
            "source": "observables",
        }
    return {**_computed_metric(fr, scene, semi_axes), "source": "computed"}


def _computed_metric(fr: FrameData, scene, semi_axes) -> dict:
    from warpmag.metrics import alignment_angles, counted_filings, inplane_angles

    out = {"median_deg": None, "p90_deg": None, "median_inplane_deg": None, "p90_inplane_deg": None}
    if not len(scene.sources):
        return out
    pos = np.asarray(fr.positions, np.float64)
    quat = np.asarray(fr.orientations, np.float64)
    finite = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(quat), axis=1)
    sel = counted_filings(np.where(finite[:, None], pos, np.nan), semi_axes, scene)
    if sel.index.size:
        ang = alignment_angles(quat[sel.index], sel.field)
        out["median_deg"], out["p90_deg"] = float(np.median(ang)), float(np.percentile(ang, 90))
        keep = np.linalg.norm(sel.field[:, :2], axis=1) >= sel.floor
        if keep.any():
            ip = inplane_angles(quat[sel.index][keep], sel.field[keep])
            out["median_inplane_deg"], out["p90_inplane_deg"] = float(np.median(ip)), float(np.percentile(ip, 90))
    return out


def colour_values(positions, orientations, scene) -> dict[str, np.ndarray]:
    """Per-filing colour values: ``alignment`` and ``inplane`` angles [deg] (``warpmag.metrics``)
    and ``field`` |B| [T], from the scene's applied field at each centre (float64)."""
    from warpmag.metrics import alignment_angles, inplane_angles

    pos = np.asarray(positions, np.float64)
    quat = np.asarray(orientations, np.float64)
    n = len(pos)
    if n == 0:
        z = np.zeros(0)
        return {"alignment": z, "inplane": z, "field": z}
    finite = np.all(np.isfinite(pos), axis=1)
    b = np.full((n, 3), np.nan)
    if finite.any():
        b[finite] = scene.field.field(pos[finite])
    with np.errstate(invalid="ignore"):
        return {"alignment": alignment_angles(quat, b), "inplane": inplane_angles(quat, b), "field": np.linalg.norm(b, axis=1)}


def encode_frame(fr: FrameData, scene, count: int, semi_axes, quat_dtype: str = "f16", observables=None) -> bytes:
    """One frame as the binary layout of ``FRAME_MAGIC``.

    ``quat_dtype`` is ``"f16"`` (8 bytes a filing; quaternion components to 5e-4, about 0.06
    degrees) or ``"f32"``. The |B| range in the header is that of the finite values, which is
    what ``warpmag render --color field`` maps through the colormap (log10).
    """
    if quat_dtype not in ("f16", "f32"):
        raise ViewerError(f"quat={quat_dtype!r}: allowed f16, f32")
    n = len(fr.positions)
    vals = colour_values(fr.positions, fr.orientations, scene)
    bmag = vals["field"]
    ok = np.isfinite(bmag) & (bmag > 0)
    rng = [float(bmag[ok].min()), float(bmag[ok].max())] if ok.any() else [1.0, 1.0]
    parts = [
        ("position", np.ascontiguousarray(fr.positions, np.float32), "f32", 3),
        ("orientation", np.ascontiguousarray(fr.orientations, np.float16 if quat_dtype == "f16" else np.float32), quat_dtype, 4),
        ("alignment", vals["alignment"].astype(np.float16), "f16", 1),
        ("inplane", vals["inplane"].astype(np.float16), "f16", 1),
        ("field", bmag.astype(np.float32), "f32", 1),
    ]
    header = {
        "frame": fr.index,
        "frames": int(count),
        "step": fr.step,
        "time": fr.time,
        "count": n,
        "field_range": rng,
        "bounds": _bounds(fr.positions),
        "metric": _metric(fr, scene, observables, semi_axes),
        "sections": {},
    }

    def dump(h):
        text = json.dumps(h, allow_nan=False, default=_json_default).encode("utf-8")
        return text + b" " * (-len(text) % 4)

    # offsets depend on the header's length, which depends on the offsets: iterate to a fixed point
    head = b""
    for _ in range(4):
        off = 8 + len(head)
        for name, arr, dt, comp in parts:
            off += -off % 4
            header["sections"][name] = {"offset": off, "dtype": dt, "components": comp}
            off += arr.nbytes
        new = dump(header)
        if len(new) == len(head):
            break
        head = new
    head = dump(header)
    out = bytearray(FRAME_MAGIC + np.uint32(len(head)).tobytes() + head)
    for name, arr, _, _ in parts:
        out += b"\0" * (header["sections"][name]["offset"] - len(out))
        out += arr.tobytes()
    return bytes(out)


def _bounds(pos) -> list | None:
    """(lo, hi) of the finite centres [m], or None when there are none."""
    p = np.asarray(pos, np.float64)
    ok = np.all(np.isfinite(p), axis=1)
    if not ok.any():
        return None
    return [p[ok].min(0).tolist(), p[ok].max(0).tolist()]


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    raise TypeError(f"not JSON: {type(v).__name__}")


def decode_frame(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """Inverse of ``encode_frame`` (for tests and tools): (header, arrays by section name)."""
    if data[:4] != FRAME_MAGIC:
        raise ValueError(f"not a viewer frame (magic {data[:4]!r})")
    hlen = int(np.frombuffer(data[4:8], np.uint32)[0])
    header = json.loads(data[8 : 8 + hlen].decode("utf-8"))
    n = header["count"]
    arrays = {}
    for name, s in header["sections"].items():
        dt = np.float16 if s["dtype"] == "f16" else np.float32
        size = n * s["components"] * np.dtype(dt).itemsize
        a = np.frombuffer(data[s["offset"] : s["offset"] + size], dt)
        arrays[name] = a.reshape(n, s["components"]) if s["components"] > 1 else a
    return header, arrays


# --------------------------------------------------------------------------------------------
# Field lines
# --------------------------------------------------------------------------------------------


def field_lines(scene, z: float | None = None, seeds_across: int = 18, steps: int = 400, max_lines: int = 160) -> dict:
    """Field lines of the scene's applied field in the plate's plane at height ``z``.

    The in-plane part of B is followed (unit direction, so the step is arc length) by RK4 from
    seeds on a grid over the plate, forwards and backwards, all seeds at once; a line stops at
    the plate's edge, where the in-plane field vanishes, or when it closes on its seed. Lines
    are kept longest first, and one that runs mostly through cells already crossed by kept
    lines is dropped, so the lines spread evenly.

    Returns ``{"z": z, "lines": [[x0, y0, x1, y1, ...], ...]}`` (metres, rounded to 0.1 um).
    """
    plate = scene.plate
    z = float(plate.z if z is None else z)
    hx, hy = 0.5 * plate.size[0], 0.5 * plate.size[1]
    field = scene.field
    if not len(field):
        return {"z": z, "lines": []}
    nx = max(2, int(round(seeds_across * (hx / max(hx, hy)))))
    ny = max(2, int(round(seeds_across * (hy / max(hx, hy)))))
    gx = (np.arange(nx) + 0.5) / nx * 2 * hx - hx
    gy = (np.arange(ny) + 0.5) / ny * 2 * hy - hy
    seeds = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
    h = 2.0 * max(hx, hy) / 250.0  # [m] arc length of a step

    def direction(p, sign):
        pts = np.concatenate([p, np.full((len(p), 1), z)], axis=1)
        b = field.field(pts)[:, :2]
        nb = np.linalg.norm(b, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = sign[:, None] * b / nb
        return d, nb[:, 0]

    b0 = direction(seeds, np.ones(len(seeds)))[1]
    floor = 1e-4 * float(np.median(b0[np.isfinite(b0)])) if np.isfinite(b0).any() else 0.0
    start = np.concatenate([seeds, seeds])
    sign = np.concatenate([np.ones(len(seeds)), -np.ones(len(seeds))])
    p = start.copy()
    alive = np.concatenate([b0, b0])
    alive = np.isfinite(alive) & (alive > floor)
    track = np.full((steps + 1, len(p), 2), np.nan)
    track[0] = p
    for i in range(steps):
        idx = np.nonzero(alive)[0]
        if idx.size == 0:
            break
        q, s = p[idx], sign[idx]
        k1, n1 = direction(q, s)
        k2, _ = direction(q + 0.5 * h * k1, s)
        k3, _ = direction(q + 0.5 * h * k2, s)
        k4, _ = direction(q + h * k3, s)
        new = q + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        ok = np.all(np.isfinite(new), axis=1) & (n1 > floor) & (np.abs(new[:, 0]) <= hx) & (np.abs(new[:, 1]) <= hy)
        closed = (i > 8) & (np.linalg.norm(new - start[idx], axis=1) < h)
        p[idx] = new
        track[i + 1, idx[ok]] = new[ok]
        alive[idx[~ok | closed]] = False
    # join each seed's backward and forward halves into one strip
    lines = []
    ns = len(seeds)
    for j in range(ns):
        fwd = track[:, j][np.all(np.isfinite(track[:, j]), axis=1)]
        bwd = track[:, ns + j][np.all(np.isfinite(track[:, ns + j]), axis=1)]
        pts = np.concatenate([bwd[::-1], fwd[1:]]) if len(bwd) else fwd
        if len(pts) >= 3:
            lines.append(pts)
    lines.sort(key=len, reverse=True)
    cell = 0.5 * min(2 * hx / nx, 2 * hy / ny)
    taken: set = set()
    kept = []
    for pts in lines:
        cells = {(int(math.floor(x / cell)), int(math.floor(y / cell))) for x, y in pts}
        if len(cells & taken) > 0.5 * len(cells):
            continue
        taken |= cells
        kept.append(pts)
        if len(kept) >= max_lines:
            break
    return {"z": z, "lines": [np.round(pts.reshape(-1), 7).tolist() for pts in kept]}
