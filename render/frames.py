"""One frame of a trajectory file as an image: the frame renderer of ``warpmag render``, ``warpmag
run`` (final.png) and ``warpmag figure``."""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .renderer import color_by_alignment, color_by_magnitude, render_frame


def render_trajectory_frame(traj, frame, camera="top", width=1024, height=None, color="iron", aa=2, shadows=True, device=None, shadow_method="rays"):
    """Render frame ``frame`` of H5MD trajectory ``traj`` with the scene stored in it.

    Args:
        traj: H5MD trajectory written by warpmag.
        frame: Frame index (negative counts from the end).
        camera: ``"top"`` (``Camera.top_down``) or ``"oblique"`` (``Camera.oblique``) of the plate.
        width, height: Image size [px]; ``height`` ``None`` keeps the camera's default aspect.
        color: ``"iron"``, ``"alignment"`` (|cos| of long axis and field) or ``"field"`` (log |B|).
        aa: Supersamples per pixel side.
        shadows: Cast shadows.
        device: Warp device.
        shadow_method: ``"map"`` (light-space depth map) or ``"rays"`` (BVH shadow rays).

    Returns:
        sRGB image (H, W, 3) uint8.

    Raises:
        SceneError: the trajectory's stored scene does not validate.
    """
    from warpmag.drawing import read_h5md_scene
    from warpmag.io.h5md import read_h5md_frame, read_scene

    pos, quat, axes, _, _ = read_h5md_frame(traj, frame)
    rscene = read_h5md_scene(traj)
    bounds = rscene.bounds() if rscene is not None else (pos.min(0), pos.max(0))
    if camera == "top":
        cam = Camera.top_down(bounds, width=width, height=height)
    else:
        cam = Camera.oblique(bounds, width=width, height=height or (3 * width) // 4)
    colors = None
    if color != "iron":
        b = read_scene(traj).field.field(np.asarray(pos, dtype=np.float64))
        if color == "alignment":
            colors = color_by_alignment(quat, b)
        else:
            colors = color_by_magnitude(np.linalg.norm(b, axis=1), log=True)
    return render_frame(pos, quat, axes, rscene, cam, colors=colors, shadows=shadows, aa=aa, device=device, shadow_method="map" if shadow_method == "map" else "bvh")
