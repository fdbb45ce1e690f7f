"""The simple solids a field source is drawn as (``warpmag.fields.Source.primitives``).

The renderer (``warpmag.render``) and the USD exporter (``warpmag.io.usd``) each lower a
:class:`Primitive` to their own geometry, knowing no source type; ``warpmag.drawing`` gathers
a scene's plate and primitives. Conventions: metres; quaternions Warp's ``(x, y, z, w)``, local
to world; the axis of a cylinder, tube or torus is its local +z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rotation import quat_rotate

__all__ = ["Primitive", "SHAPES", "MATERIALS"]

SHAPES = ("box", "cylinder", "tube", "torus", "sphere")
"""The solids a source can be drawn with; ``Primitive.size`` per shape:

* ``box``: half edge lengths (hx, hy, hz);
* ``cylinder``: (radius, half height), solid, along local z;
* ``tube``: (outer radius, inner radius, half height), a hollow cylinder along local z;
* ``torus``: (major radius, minor radius) about local z;
* ``sphere``: (radius,).
"""

MATERIALS = ("magnet", "copper")
"""What a primitive is made of: a permanent magnet (drawn with its poles where ``pole`` is set)
or a conductor."""


@dataclass(frozen=True)
class Primitive:
    """One solid of a source's drawing.

    Attributes:
        shape: One of :data:`SHAPES`.
        center: Centre [m], (3,).
        rotation: Quaternion (x, y, z, w), local to world (normalised by the consumers).
        size: Dimensions [m] as :data:`SHAPES` lists them.
        material: One of :data:`MATERIALS`.
        pole: World direction of the magnet's north pole (unit), or zeros for none.
    """

    shape: str
    center: tuple
    rotation: tuple = (0.0, 0.0, 0.0, 1.0)
    size: tuple = ()
    material: str = "magnet"
    pole: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ValueError(f"unknown primitive shape {self.shape!r}; expected one of {SHAPES}")
        if self.material not in MATERIALS:
            raise ValueError(f"unknown primitive material {self.material!r}; expected one of {MATERIALS}")
        for name in ("center", "rotation", "size", "pole"):
            object.__setattr__(self, name, tuple(float(v) for v in np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)))

    def half_extent(self) -> np.ndarray:
        """World axis-aligned half extent [m] about ``center``."""
        q = np.asarray(self.rotation, dtype=np.float64)
        q = q / np.linalg.norm(q)
        rot = np.stack([quat_rotate(q, e) for e in np.eye(3)], axis=1)
        s = self.size
        if self.shape == "box":
            return np.abs(rot) @ np.asarray(s, dtype=np.float64)
        if self.shape == "sphere":
            return np.full(3, s[0])
        if self.shape == "cylinder":
            radius, half_h = s[0], s[1]
        elif self.shape == "tube":
            radius, half_h = s[0], s[2]
        else:  # torus
            radius, half_h = s[0] + s[1], s[1]
        axis = rot[:, 2]
        return half_h * np.abs(axis) + radius * np.sqrt(np.maximum(1.0 - axis * axis, 0.0))
