"""GSD output (HOOMD schema) for OVITO, HOOMD-blue and MDAnalysis: :class:`WriterGSD`, format ``gsd``.

One GSD frame per trajectory frame, with ``configuration/step``, a box around the plate,
``particles/position``, ``particles/orientation`` in HOOMD's order (w, x, y, z; warpmag stores
x, y, z, w), one particle type ``filing`` whose ``type_shapes`` entry is the ellipsoid of the
mean semi-axes, and per particle ``log/particles/semi_axes`` (a, b, c) [m], the same as
``log/particles/Aspherical Shape`` (OVITO reads a log entry of that name as its per-particle
shape, so each filing is drawn at its own size), and ``log/particles/moment`` [A m^2].

Lengths stay in metres as in the H5MD file (GSD has no unit field), so positions, semi-axes and
moments compare one to one with ``trajectory.h5``. The ``gsd`` package is imported when a file
is opened.
"""

from __future__ import annotations

import numpy as np

from ..drawing import RenderScene
from .writer import Frame, Header, Writer

__all__ = ["WriterGSD", "quat_xyzw_to_wxyz"]


def quat_xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) -> (w, x, y, z) (HOOMD's and OVITO's order)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def _box(header: Header, pos) -> list[float]:
    """A box (Lx, Ly, Lz, 0, 0, 0) around the plate (or, without a scene, the filings) [m]."""
    scene = header.scene()
    if scene is not None:
        lo, hi = (np.asarray(v, dtype=np.float64) for v in RenderScene.from_scene(scene).bounds())
    else:
        lo, hi = pos.min(0), pos.max(0)
    ext = np.maximum(hi - lo, 1e-6) * 1.1
    return [float(ext[0]), float(ext[1]), float(ext[2]), 0.0, 0.0, 0.0]


class WriterGSD(Writer, format="gsd", suffix=".gsd"):
    """Appends one GSD frame per frame (see the module docstring); the box is set from the
    scene, or from the first frame's filings."""

    description = "OVITO, HOOMD-blue, MDAnalysis"

    def __init__(self, path, header: Header):
        super().__init__(path, header)
        try:
            import gsd.hoomd
        except ImportError as err:
            raise ImportError("GSD output needs the gsd package (pip install gsd)") from err
        self._hoomd = gsd.hoomd
        self._axes = np.asarray(header.semi_axes, dtype=np.float32)
        self._mean = self._axes.mean(0) if len(self._axes) else np.zeros(3)
        self._box = None
        self._traj = gsd.hoomd.open(self.path, mode="w")

    def write_frame(self, frame: Frame) -> None:
        pos = frame.positions
        if self._box is None:
            self._box = _box(self.header, pos)
        mean = self._mean
        fr = self._hoomd.Frame()
        fr.configuration.step = int(frame.step)
        fr.configuration.dimensions = 3
        fr.configuration.box = self._box
        fr.particles.N = len(pos)
        fr.particles.types = ["filing"]
        fr.particles.typeid = np.zeros(len(pos), dtype=np.uint32)
        fr.particles.type_shapes = [{"type": "Ellipsoid", "a": float(mean[0]), "b": float(mean[1]), "c": float(mean[2])}]
        fr.particles.position = np.asarray(pos, dtype=np.float32)
        fr.particles.orientation = quat_xyzw_to_wxyz(frame.orientations).astype(np.float32)
        fr.log["particles/semi_axes"] = self._axes
        # the same under OVITO's name: its GSD reader then draws each filing at its own size
        fr.log["particles/Aspherical Shape"] = fr.log["particles/semi_axes"]
        fr.log["particles/moment"] = np.asarray(frame.moments, dtype=np.float32)
        self._traj.append(fr)

    def close(self) -> None:
        if self._traj is not None:
            self._traj.close()
            self._traj = None
