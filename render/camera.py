"""Cameras for the splat renderer: perspective (vertical field of view) or orthographic.

Image convention: ``img[row, col]`` with row 0 at the **top**; image x (columns) runs along the
camera's right vector and image up along its up vector. A top-down camera looks down world -z
with image x = world +x and image up = world +y, so a photograph of the plate reads like a map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .splat import CameraParams


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if n == 0.0:
        raise ValueError("zero-length vector")
    return v / n


def _bounds(scene_bounds) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = (np.asarray(b, dtype=np.float64).reshape(3) for b in scene_bounds)
    return np.minimum(lo, hi), np.maximum(lo, hi)


@dataclass
class Camera:
    """A camera looking from ``position`` at ``target``.

    Exactly one of ``fov_deg`` (perspective, vertical field of view in degrees) and
    ``ortho_height`` (orthographic, image height in metres) is set.

    Attributes:
        position: Eye position [m], shape (3,).
        target: Point looked at [m], shape (3,).
        up: Approximate up direction (made orthogonal to the view direction).
        fov_deg: Vertical field of view [deg] of a perspective camera.
        ortho_height: Height of the view [m] of an orthographic camera.
        width: Image width [px].
        height: Image height [px].
    """

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov_deg: float | None = None
    ortho_height: float | None = None
    width: int = 640
    height: int = 480

    def __post_init__(self):
        if (self.fov_deg is None) == (self.ortho_height is None):
            raise ValueError("set exactly one of fov_deg (perspective) and ortho_height (orthographic)")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be at least 1x1, got {self.width}x{self.height}")
        if self.fov_deg is not None and not 0.0 < self.fov_deg < 180.0:
            raise ValueError(f"fov_deg must lie in (0, 180), got {self.fov_deg}")
        self.basis()  # validates position/target/up

    @property
    def is_ortho(self) -> bool:
        """True for an orthographic camera."""
        return self.ortho_height is not None

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the unit (right, up, forward) vectors in world, float64."""
        forward = _unit(np.asarray(self.target, float) - np.asarray(self.position, float))
        right = np.cross(forward, np.asarray(self.up, float))
        if np.linalg.norm(right) < 1.0e-9 * max(np.linalg.norm(self.up), 1.0e-30):
            raise ValueError("camera up vector is parallel to the viewing direction")
        right = _unit(right)
        up = np.cross(right, forward)
        return right, up, forward

    def half_extents(self) -> tuple[float, float]:
        """(half_w, half_h): tangents of the half fields of view, or half sizes [m] if orthographic."""
        aspect = self.width / self.height
        if self.is_ortho:
            half_h = 0.5 * float(self.ortho_height)
        else:
            half_h = math.tan(math.radians(float(self.fov_deg)) * 0.5)
        return half_h * aspect, half_h

    def params(self, scale: int = 1) -> CameraParams:
        """Warp struct of this camera for an image ``scale`` times larger in each direction."""
        right, up, forward = self.basis()
        half_w, half_h = self.half_extents()
        p = CameraParams()
        p.position = tuple(float(v) for v in self.position)
        p.right = tuple(float(v) for v in right)
        p.up = tuple(float(v) for v in up)
        p.forward = tuple(float(v) for v in forward)
        p.half_w = half_w
        p.half_h = half_h
        p.ortho = 1 if self.is_ortho else 0
        p.width = int(self.width) * int(scale)
        p.height = int(self.height) * int(scale)
        return p

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """Float64 rays through every pixel centre: origins and unit directions, shape (H, W, 3)."""
        right, up, forward = self.basis()
        half_w, half_h = self.half_extents()
        sx = 2.0 * (np.arange(self.width) + 0.5) / self.width - 1.0
        sy = 1.0 - 2.0 * (np.arange(self.height) + 0.5) / self.height
        sxg, syg = np.meshgrid(sx, sy)
        offs = sxg[..., None] * half_w * right + syg[..., None] * half_h * up
        pos = np.asarray(self.position, np.float64)
        if self.is_ortho:
            return pos + offs, np.broadcast_to(forward, offs.shape).copy()
        d = forward + offs
        return np.broadcast_to(pos, d.shape).copy(), d / np.linalg.norm(d, axis=-1, keepdims=True)

    @classmethod
    def top_down(
        cls,
        scene_bounds,
        width: int = 1024,
        height: int | None = None,
        ortho: bool = True,
        fov_deg: float = 8.0,
        margin: float = 0.04,
    ) -> "Camera":
        """Camera looking straight down -z at the box ``scene_bounds = (lo, hi)`` [m].

        Image x = world +x, image up = world +y. ``ortho=False`` gives a long-lens
        "photograph" (perspective with a narrow ``fov_deg``) from far enough away that the whole
        x-y extent plus ``margin`` (fraction of the extent) fits. ``height`` defaults to the
        aspect ratio of the bounds.
        """
        lo, hi = _bounds(scene_bounds)
        ext = np.maximum(hi - lo, 1.0e-12)
        wx, wy = ext[0] * (1.0 + 2.0 * margin), ext[1] * (1.0 + 2.0 * margin)
        if height is None:
            height = max(1, int(round(width * wy / wx)))
        view_h = max(wy, wx * height / width)
        centre = 0.5 * (lo + hi)
        if ortho:
            pos = (centre[0], centre[1], hi[2] + max(ext[2], 1.0e-3) + 0.1 * max(wx, wy))
            return cls(
                position=pos,
                target=(centre[0], centre[1], lo[2]),
                up=(0.0, 1.0, 0.0),
                ortho_height=view_h,
                width=width,
                height=height,
            )
        dist = 0.5 * view_h / math.tan(math.radians(fov_deg) * 0.5)
        pos = (centre[0], centre[1], hi[2] + dist)
        return cls(
            position=pos, target=(centre[0], centre[1], hi[2]), up=(0.0, 1.0, 0.0), fov_deg=fov_deg, width=width, height=height
        )

    @classmethod
    def oblique(
        cls,
        scene_bounds,
        width: int = 1024,
        height: int = 768,
        elevation_deg: float = 35.0,
        azimuth_deg: float = -90.0,
        fov_deg: float = 30.0,
        distance: float | None = None,
    ) -> "Camera":
        """Perspective camera looking at the centre of ``scene_bounds`` from above at an angle.

        ``azimuth_deg`` is the direction from the target to the eye in the x-y plane (-90 puts
        the eye on the -y side, so world +x stays image right); ``elevation_deg`` is its angle
        above the plane. ``distance`` defaults to one that fits the bounding sphere.
        """
        lo, hi = _bounds(scene_bounds)
        centre = 0.5 * (lo + hi)
        radius = 0.5 * float(np.linalg.norm(hi - lo))
        if distance is None:
            half = math.radians(fov_deg) * 0.5 * min(1.0, width / height)
            distance = 1.05 * radius / math.sin(half)
        el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
        eye = centre + distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        return cls(position=tuple(float(v) for v in eye), target=tuple(float(v) for v in centre), up=(0.0, 0.0, 1.0), fov_deg=fov_deg, width=width, height=height)
