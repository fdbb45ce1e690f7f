"""What the renderer and the USD exporter draw besides the filings: the plate and the sources.

Each field source says how it is drawn (``warpmag.fields.Source.primitives``) as a few simple
solids, :class:`Primitive`; ``warpmag.render`` lowers them to its ray-cast primitives and
``warpmag.io.usd`` to USD prims, both without knowing any source type. A :class:`RenderScene`
is built from a validated :class:`warpmag.scene.Scene` (its plate and ``scene.field``), never
from raw TOML.

Conventions: metres; quaternions Warp's ``(x, y, z, w)``, local to world; the axis of a
cylinder, tube or torus is its local +z.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .primitives import MATERIALS, SHAPES, Primitive

__all__ = ["Primitive", "RenderScene", "read_h5md_scene", "SHAPES", "MATERIALS"]


@dataclass
class RenderScene:
    """What is drawn besides the particles.

    Attributes:
        plate_z: Height of the plate's top surface [m].
        plate_size: Full (x, y) extent of the plate [m], centred on the origin.
        plate_thickness: Plate thickness [m]; the plate occupies [plate_z - thickness, plate_z].
        sources: Field sources (``warpmag.fields.Source`` objects, e.g. ``scene.field.sources()``);
            each draws itself through ``primitives(plate_size)``.
    """

    plate_z: float = 0.0
    plate_size: tuple[float, float] = (0.1, 0.1)
    plate_thickness: float = 1.0e-3
    sources: list = field(default_factory=list)

    @classmethod
    def from_scene(cls, scene) -> "RenderScene":
        """The plate and sources of a validated :class:`warpmag.scene.Scene`."""
        return cls(
            plate_z=float(scene.plate.z),
            plate_size=tuple(float(v) for v in scene.plate.size),
            plate_thickness=float(scene.plate.thickness),
            sources=scene.field.sources(),
        )

    def primitives(self) -> list[tuple[int, Primitive]]:
        """(index of the source, primitive) for every solid the sources are drawn with, in order."""
        out = []
        for i, src in enumerate(self.sources):
            out.extend((i, p) for p in src.primitives(self.plate_size))
        return out

    def bounds(self, include_sources: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned (lo, hi) [m] of the plate (and optionally of the drawn sources)."""
        hx, hy = 0.5 * self.plate_size[0], 0.5 * self.plate_size[1]
        lo = np.array([-hx, -hy, self.plate_z - self.plate_thickness])
        hi = np.array([hx, hy, self.plate_z + self.plate_thickness])
        if include_sources:
            for _, p in self.primitives():
                ext = p.half_extent()
                lo = np.minimum(lo, np.asarray(p.center) - ext)
                hi = np.maximum(hi, np.asarray(p.center) + ext)
        return lo, hi


def read_h5md_scene(path) -> RenderScene | None:
    """The :class:`RenderScene` of a trajectory's stored scene (``/parameters/scene`` with the
    run's overrides, validated), or ``None`` if the file stores none.

    Raises:
        SceneError: the stored scene does not validate (the message names the file).
    """
    from .io.h5md import read_scene, read_scene_text

    if read_scene_text(path) is None:
        return None
    return RenderScene.from_scene(read_scene(path))
