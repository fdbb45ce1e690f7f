"""Warp ray-cast ellipsoid splat renderer (``import warpmag.render``; never imported by ``import warpmag``)."""

from .camera import Camera
from .renderer import (
    IRON_COLOR,
    Renderer,
    RenderScene,
    Visibility,
    color_by_alignment,
    color_by_magnitude,
    colormap,
    render_frame,
    render_h5md_frame,
    save_animation,
    save_png,
    scene_primitives,
)

__all__ = [
    "IRON_COLOR",
    "Camera",
    "RenderScene",
    "Renderer",
    "Visibility",
    "color_by_alignment",
    "color_by_magnitude",
    "colormap",
    "render_frame",
    "render_h5md_frame",
    "save_animation",
    "save_png",
    "scene_primitives",
]
