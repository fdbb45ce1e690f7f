"""Host side of the splat renderer: scene description, colouring helpers, ``Renderer``, image output.

Pipeline per frame (kernels in ``warpmag.render.splat``):

1. ``compute_splat_rects``: each ellipsoid's exact screen bounding rectangle and pixel count.
2. ``wp.utils.array_scan``: inclusive prefix sum of the counts (one thread per fragment next).
3. ``rasterize_splats``: each (particle, pixel) fragment casts its eye ray into the particle's
   unit-sphere space (paper eq. 7); hits ``wp.atomic_min`` a packed (depth bits, id) key.
4. ``shade_pixels``: per pixel, re-intersect the winning particle, intersect the scene solids
   (plate, magnets, coils, wires), take the nearest, trace shadow and ambient-occlusion rays
   through a ``wp.Bvh`` of the particles' boxes, and light it.
5. ``resolve_image``: box-filter the ``aa x aa`` supersamples and encode sRGB.

Colours passed in (``colors``, the helpers below) are display (sRGB) values in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from warpmag.drawing import RenderScene
from warpmag.rotation import quat_to_matrix

from . import splat
from .camera import Camera

IRON_COLOR = (0.42, 0.42, 0.44)
"""Default particle colour (sRGB): dark grey; the metallic shading darkens it further."""

PAPER_COLOR = (0.93, 0.91, 0.86)
"""Plate colour (sRGB): off-white paper."""

COPPER_COLOR = (0.98, 0.80, 0.72)
"""Coil and wire colour (sRGB), as a metallic specular tint."""

# (roughness, metallic, paper grain amplitude)
IRON_MATERIAL = (0.42, 0.75, 0.0)
PAPER_MATERIAL = (0.9, 0.0, 0.07)
MAGNET_MATERIAL = (0.55, 0.0, 0.0)
COPPER_MATERIAL = (0.35, 1.0, 0.0)

_VIRIDIS = np.array(
    [
        (0.267004, 0.004874, 0.329415),
        (0.282623, 0.140926, 0.457517),
        (0.253935, 0.265254, 0.529983),
        (0.206756, 0.371758, 0.553117),
        (0.163625, 0.471133, 0.558148),
        (0.127568, 0.566949, 0.550556),
        (0.134692, 0.658636, 0.517649),
        (0.266941, 0.748751, 0.440573),
        (0.477504, 0.821444, 0.318195),
        (0.741388, 0.873449, 0.149561),
        (0.993248, 0.906157, 0.143936),
    ]
)
_COOLWARM = np.array(
    [(0.230, 0.299, 0.754), (0.552, 0.690, 0.996), (0.866, 0.865, 0.865), (0.958, 0.604, 0.482), (0.706, 0.016, 0.150)]
)
COLORMAPS = {"viridis": _VIRIDIS, "coolwarm": _COOLWARM}


def colormap(values, name: str = "viridis") -> np.ndarray:
    """Map values in [0, 1] (clipped) to sRGB colours, shape (..., 3), by piecewise-linear stops."""
    stops = COLORMAPS[name]
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    x = np.linspace(0.0, 1.0, len(stops))
    return np.stack([np.interp(v, x, stops[:, k]) for k in range(3)], axis=-1)


def color_by_alignment(orientations, field_dirs, cmap: str = "viridis") -> np.ndarray:
    """Colour by |cos| of the angle between each long axis (body x) and the local field.

    Args:
        orientations: Quaternions (x, y, z, w), body to world, shape (N, 4).
        field_dirs: Field direction at each particle, shape (N, 3) or (3,); need not be unit.
        cmap: Colormap name (``colormap``); 0 = perpendicular, 1 = aligned.

    Returns:
        sRGB colours in [0, 1], shape (N, 3).
    """
    q = np.asarray(orientations, dtype=np.float64).reshape(-1, 4)
    axis = quat_to_matrix(q)[:, :, 0]  # the body x axis in world
    axis /= np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-300)
    f = np.broadcast_to(np.asarray(field_dirs, dtype=np.float64), axis.shape)
    f = f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-300)
    return colormap(np.abs(np.sum(axis * f, axis=-1)), cmap)


def color_by_magnitude(values, vmin: float | None = None, vmax: float | None = None, cmap: str = "viridis", log: bool = False):
    """Colour scalar values (for example |B| [T] at each particle) through a colormap.

    Args:
        values: Shape (N,).
        vmin, vmax: Range mapped to [0, 1]; default the data's min and max.
        cmap: Colormap name.
        log: Map log10(values) instead (values must be positive).

    Returns:
        sRGB colours in [0, 1], shape (N, 3).
    """
    v = np.asarray(values, dtype=np.float64)
    if log:
        v = np.log10(np.maximum(v, 1e-300))
        vmin = None if vmin is None else math.log10(vmin)
        vmax = None if vmax is None else math.log10(vmax)
    lo = float(np.min(v)) if vmin is None and v.size else (0.0 if vmin is None else vmin)
    hi = float(np.max(v)) if vmax is None and v.size else (1.0 if vmax is None else vmax)
    span = hi - lo if hi > lo else 1.0
    return colormap((v - lo) / span, cmap)


def srgb_to_linear(c) -> np.ndarray:
    """Inverse sRGB transfer function, elementwise."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


# --------------------------------------------------------------------------------------------
# Scene -> analytic primitives
# --------------------------------------------------------------------------------------------

_MATERIALS = {
    # Primitive.material: (colour (sRGB), (roughness, metallic, grain))
    "magnet": ((0.8, 0.8, 0.8), MAGNET_MATERIAL),
    "copper": (COPPER_COLOR, COPPER_MATERIAL),
}


def _lower(p) -> tuple[int, tuple]:
    """A ``warpmag.drawing.Primitive`` as the renderer's (kind, size): a box, a sphere, or a
    tube (outer radius, inner radius, half height) for cylinders (inner radius 0), tubes and tori
    (the torus's bounding tube)."""
    s = p.size
    if p.shape == "box":
        return splat.PRIM_BOX, s
    if p.shape == "sphere":
        return splat.PRIM_SPHERE, (s[0], 0.0, 0.0)
    if p.shape == "cylinder":
        return splat.PRIM_TUBE, (s[0], 0.0, s[1])
    if p.shape == "tube":
        return splat.PRIM_TUBE, s
    if p.shape == "torus":
        return splat.PRIM_TUBE, (s[0] + s[1], s[0] - s[1], s[1])
    raise ValueError(f"unknown primitive shape {p.shape!r}")


def scene_primitives(scene: RenderScene | None) -> dict[str, list]:
    """Lower a ``RenderScene`` (the plate and each source's ``primitives``) to the renderer's
    box / tube / sphere primitives (host lists).

    Returns a dict of equal-length lists: kind, center, quat (x, y, z, w), size, pole (world
    direction of the north pole or zero), color (sRGB), material.
    """
    out = {k: [] for k in ("kind", "center", "quat", "size", "pole", "color", "material")}

    def add(kind, center, quat, size, pole=(0.0, 0.0, 0.0), color=PAPER_COLOR, material=PAPER_MATERIAL):
        out["kind"].append(int(kind))
        out["center"].append(tuple(float(v) for v in center))
        q = np.asarray(quat, dtype=np.float64)
        out["quat"].append(tuple(float(v) for v in q / np.linalg.norm(q)))
        out["size"].append(tuple(float(v) for v in size))
        out["pole"].append(tuple(float(v) for v in pole))
        out["color"].append(tuple(float(v) for v in color))
        out["material"].append(tuple(float(v) for v in material))

    if scene is None:
        return out
    t = scene.plate_thickness
    add(
        splat.PRIM_BOX,
        (0.0, 0.0, scene.plate_z - 0.5 * t),
        (0.0, 0.0, 0.0, 1.0),
        (0.5 * scene.plate_size[0], 0.5 * scene.plate_size[1], 0.5 * t),
    )
    for _, p in scene.primitives():
        kind, size = _lower(p)
        color, material = _MATERIALS[p.material]
        add(kind, p.center, p.rotation, size, p.pole, color, material)
    return out


# --------------------------------------------------------------------------------------------
# Renderer
# --------------------------------------------------------------------------------------------


@dataclass
class Visibility:
    """Per-pixel visibility at the camera resolution.

    Attributes:
        ids: Winning particle id per pixel, -1 where none, shape (H, W), int32.
        depth: Hit distance along the unit ray [m], ``inf`` where none, shape (H, W), float32.
        fragments: Fragments (particle, pixel) pairs tested (0 for the BVH method).
        hits: Fragments that hit their ellipsoid.
    """

    ids: np.ndarray
    depth: np.ndarray
    fragments: int
    hits: int


def _as_warp(data, dtype, device, n_cols):
    if isinstance(data, wp.array):
        if data.device != wp.get_device(device):
            raise ValueError(f"array on {data.device}, renderer on {device}")
        return data
    arr = np.ascontiguousarray(np.asarray(data, dtype=np.float32).reshape(-1, n_cols))
    return wp.array(arr, dtype=dtype, device=device)


class Renderer:
    """Reusable splat renderer on one Warp device (keeps its buffers between frames).

    Args:
        device: Warp device (``"cpu"``, ``"cuda:0"``; default the current device).
    """

    def __init__(self, device=None):
        self.device = wp.get_device(device)
        self.last_stats: dict = {}
        self._buffers: dict = {}
        self._axes_key = None
        self._axes_value = (0.0, 0.0)
        self._prims_cache = None

    # ---- buffers -----------------------------------------------------------------------

    def _buffer(self, name, shape, dtype):
        buf = self._buffers.get(name)
        if buf is None or buf.shape != tuple(shape) or buf.dtype != dtype:
            buf = wp.empty(shape, dtype=dtype, device=self.device)
            self._buffers[name] = buf
        return buf

    def _light_camera(self, pos, axes, light_dir, texel: float, max_texels: int = 4096) -> Camera:
        """Orthographic camera looking along -``light_dir`` over the particles' bounding box.

        ``texel`` [m] is the wanted texel size (the main camera's sample footprint); the map is
        capped at ``max_texels`` per side (the texel then grows).
        """
        lo = self._buffer("aabb_lo", (1,), wp.vec3)
        hi = self._buffer("aabb_hi", (1,), wp.vec3)
        lo.fill_(wp.vec3(1.0e30))
        hi.fill_(wp.vec3(-1.0e30))
        wp.launch(splat.particle_bounds, dim=pos.shape[0], inputs=[pos, axes], outputs=[lo, hi], device=self.device)
        lo_np, hi_np = lo.numpy()[0].astype(np.float64), hi.numpy()[0].astype(np.float64)
        d = np.asarray(light_dir, dtype=np.float64)
        d = d / np.linalg.norm(d)
        forward = -d
        helper = np.array([0.0, 1.0, 0.0]) if abs(forward[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        right = np.cross(forward, helper)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        corners = np.array([[x, y, z] for x in (lo_np[0], hi_np[0]) for y in (lo_np[1], hi_np[1]) for z in (lo_np[2], hi_np[2])])
        u, v, w = corners @ right, corners @ up, corners @ forward
        pad = 2.0 * texel
        half_w = 0.5 * (u.max() - u.min()) + pad
        half_h = 0.5 * (v.max() - v.min()) + pad
        centre = right * 0.5 * (u.max() + u.min()) + up * 0.5 * (v.max() + v.min()) + forward * (w.min() - pad)
        t = max(texel, 2.0 * max(half_w, half_h) / max_texels)
        width = max(1, int(np.ceil(2.0 * half_w / t)))
        height = max(1, int(np.ceil(2.0 * half_h / t)))
        return Camera(
            position=tuple(centre), target=tuple(centre + forward), up=tuple(up),
            ortho_height=2.0 * half_h * (1.0 + 1e-9), width=width, height=height,
        )  # fmt: skip

    @staticmethod
    def _sample_footprint(camera: Camera, aa: int) -> float:
        """World size [m] of one supersample at the camera's target (orthographic: exact)."""
        _, half_h = camera.half_extents()
        if not camera.is_ortho:
            half_h *= float(np.linalg.norm(np.asarray(camera.target, float) - np.asarray(camera.position, float)))
        return 2.0 * half_h / (camera.height * aa)

    def _axes_stats(self, semi_axes, axes: wp.array) -> tuple[float, float]:
        """(smallest c, median a) [m] of the particles: the shadow-ray offset and the AO reach.

        Kept for the last device array seen (the array object itself is held, so its memory
        cannot be reused by another array that would then match), so a live simulation or a
        benchmark re-rendering the same particles does no per-frame host work: semi-axes do not
        change during a run. Host arrays are read directly.
        """
        if not isinstance(semi_axes, np.ndarray) and self._axes_key is axes:
            return self._axes_value
        a = np.asarray(semi_axes, dtype=np.float64).reshape(-1, 3) if isinstance(semi_axes, np.ndarray) else axes.numpy()
        value = (float(a[:, 2].min()), float(np.median(a[:, 0])))
        self._axes_key, self._axes_value = (None if isinstance(semi_axes, np.ndarray) else axes), value
        return value

    def _particles(self, positions, orientations, semi_axes):
        pos = _as_warp(positions, wp.vec3, self.device, 3)
        quat = _as_warp(orientations, wp.quat, self.device, 4)
        axes = _as_warp(semi_axes, wp.vec3, self.device, 3)
        if not (pos.shape[0] == quat.shape[0] == axes.shape[0]):
            raise ValueError(f"particle arrays disagree: {pos.shape[0]}, {quat.shape[0]}, {axes.shape[0]}")
        return pos, quat, axes

    def _prims(self, scene):
        key = repr(scene)
        if self._prims_cache is not None and self._prims_cache[0] == key:
            return self._prims_cache[1]
        host = scene_primitives(scene)
        p = splat.ScenePrims()
        n = len(host["kind"])
        dev = self.device
        p.kind = wp.array(np.asarray(host["kind"], np.int32).reshape(n), dtype=int, device=dev)
        p.center = wp.array(np.asarray(host["center"], np.float32).reshape(n, 3), dtype=wp.vec3, device=dev)
        p.quat = wp.array(np.asarray(host["quat"], np.float32).reshape(n, 4), dtype=wp.quat, device=dev)
        p.size = wp.array(np.asarray(host["size"], np.float32).reshape(n, 3), dtype=wp.vec3, device=dev)
        p.pole = wp.array(np.asarray(host["pole"], np.float32).reshape(n, 3), dtype=wp.vec3, device=dev)
        lin = srgb_to_linear(np.asarray(host["color"], np.float64).reshape(n, 3))
        p.color = wp.array(lin.astype(np.float32), dtype=wp.vec3, device=dev)
        p.material = wp.array(np.asarray(host["material"], np.float32).reshape(n, 3), dtype=wp.vec3, device=dev)
        p.count = n
        self._prims_cache = (key, p)
        return p

    # ---- passes ------------------------------------------------------------------------

    def build_bvh(self, pos, quat, axes) -> wp.Bvh:
        """A ``wp.Bvh`` over the particles' world AABBs (Warp arrays on this device)."""
        n = pos.shape[0]
        lower = self._buffer("aabb_lower", (n,), wp.vec3)
        upper = self._buffer("aabb_upper", (n,), wp.vec3)
        wp.launch(splat.compute_particle_aabbs, dim=n, inputs=[pos, quat, axes], outputs=[lower, upper], device=self.device)
        return wp.Bvh(lower, upper)

    def _visibility_keys(self, cam_params, pos, quat, axes, bounds="tight", method="splat", bvh=None, name="keys"):
        """Fill the packed visibility buffer ``name``; returns (keys, fragments, hits, bvh)."""
        n = pos.shape[0]
        keys = self._buffer(name, (cam_params.height, cam_params.width), wp.uint64)
        keys.fill_(int(splat.EMPTY_KEY))
        hits = self._buffer("hits", (1,), int)
        hits.zero_()
        fragments = 0
        if n == 0:
            return keys, 0, 0, bvh
        if method == "bvh":
            if bvh is None:
                bvh = self.build_bvh(pos, quat, axes)
            wp.launch(
                splat.raycast_bvh_primary,
                dim=(cam_params.height, cam_params.width),
                inputs=[cam_params, pos, quat, axes, bvh.id],
                outputs=[keys],
                device=self.device,
            )
            return keys, 0, -1, bvh
        if method != "splat":
            raise ValueError(f"method must be 'splat' or 'bvh', got {method!r}")
        if bounds not in ("tight", "square"):
            raise ValueError(f"bounds must be 'tight' or 'square', got {bounds!r}")
        rects = self._buffer(name + "_rects", (n,), wp.vec4i)
        counts = self._buffer(name + "_counts", (n,), int)
        offsets = self._buffer(name + "_offsets", (n,), int)
        wp.launch(
            splat.compute_splat_rects,
            dim=n,
            inputs=[cam_params, 1 if bounds == "square" else 0, pos, quat, axes],
            outputs=[rects, counts],
            device=self.device,
        )
        wp.utils.array_scan(counts, offsets, inclusive=True)
        fragments = int(offsets[n - 1 : n].numpy()[0])
        if fragments < 0:
            raise OverflowError("more than 2^31 fragments in one frame: lower the resolution or aa")
        if fragments > 0:
            wp.launch(
                splat.rasterize_splats,
                dim=fragments,
                inputs=[cam_params, pos, quat, axes, n, rects, offsets],
                outputs=[keys, hits],
                device=self.device,
            )
        return keys, fragments, int(hits.numpy()[0]), bvh

    def visibility_pass(
        self, positions, orientations, semi_axes, camera: Camera, bounds: str = "tight", method: str = "splat", aa: int = 1
    ) -> tuple[int, int]:
        """Run only the visibility pass (kept on the device); returns (fragments, fragment hits).

        For ``method="bvh"`` the BVH build is part of the pass and the counts are (0, -1).
        This is what ``benchmarks/bench_render.py`` times.
        """
        pos, quat, axes = self._particles(positions, orientations, semi_axes)
        _, fragments, hits, _ = self._visibility_keys(camera.params(max(int(aa), 1)), pos, quat, axes, bounds, method)
        return fragments, hits

    def splat_rects(self, positions, orientations, semi_axes, camera: Camera, bounds: str = "tight") -> np.ndarray:
        """Each particle's inclusive pixel rectangle (x0, y0, x1, y1), shape (N, 4), int32.

        Rows are counted from the top. An empty rectangle has x1 < x0 or y1 < y0.
        """
        pos, quat, axes = self._particles(positions, orientations, semi_axes)
        n = pos.shape[0]
        rects = self._buffer("rects", (n,), wp.vec4i)
        counts = self._buffer("counts", (n,), int)
        if n:
            wp.launch(
                splat.compute_splat_rects,
                dim=n,
                inputs=[camera.params(1), 1 if bounds == "square" else 0, pos, quat, axes],
                outputs=[rects, counts],
                device=self.device,
            )
        return rects.numpy().reshape(n, 4).copy()

    def visibility(self, positions, orientations, semi_axes, camera: Camera, bounds: str = "tight", method: str = "splat") -> Visibility:
        """Per-pixel nearest particle and its distance at the camera resolution (no shading).

        Args:
            positions, orientations, semi_axes: Particles, shapes (N, 3), (N, 4) xyzw, (N, 3).
            camera: The camera.
            bounds: ``"tight"`` (exact projected rectangles) or ``"square"`` (the paper's sprites).
            method: ``"splat"`` (this renderer) or ``"bvh"`` (per-pixel BVH ray cast baseline).
        """
        pos, quat, axes = self._particles(positions, orientations, semi_axes)
        cam = camera.params(1)
        keys, fragments, hits, _ = self._visibility_keys(cam, pos, quat, axes, bounds, method)
        ids = self._buffer("ids", keys.shape, int)
        depth = self._buffer("depth", keys.shape, float)
        wp.launch(splat.decode_visibility, dim=keys.shape, inputs=[keys], outputs=[ids, depth], device=self.device)
        d = depth.numpy().copy()
        d[d >= 1.0e29] = np.inf
        return Visibility(ids=ids.numpy().copy(), depth=d, fragments=fragments, hits=hits)

    def render(
        self,
        positions,
        orientations,
        semi_axes,
        scene: RenderScene | None,
        camera: Camera,
        colors=None,
        shadows: bool = True,
        aa: int = 2,
        ambient_occlusion: bool = True,
        method: str = "splat",
        bounds: str = "tight",
        light_dir=(-0.45, 0.55, 0.70),
        seed: int = 0,
        shadow_method: str = "bvh",
    ) -> np.ndarray:
        """Render one frame; returns an (H, W, 3) uint8 sRGB image (row 0 at the top).

        Args:
            positions: Particle centres [m], shape (N, 3) (NumPy or a Warp vec3 array on this device).
            orientations: Quaternions (x, y, z, w) body to world, shape (N, 4).
            semi_axes: (a, b, c) along body x, y, z [m], shape (N, 3).
            scene: Plate and sources, or ``None`` for particles alone.
            camera: The camera; the image has its width and height.
            colors: sRGB particle colours in [0, 1], shape (N, 3) or (3,); default ``IRON_COLOR``.
            shadows: Trace shadow rays (and ambient-occlusion rays) through a BVH of the particles.
            aa: Supersampling factor: render at aa x resolution and box-filter.
            ambient_occlusion: One AO ray per sample (needs ``shadows``).
            method: Primary visibility by ``"splat"`` or by the ``"bvh"`` baseline.
            bounds: ``"tight"`` or ``"square"`` splat rectangles.
            light_dir: Direction towards the distant light (world).
            seed: Seed of the light and AO jitter.
            shadow_method: ``"bvh"`` (shadow and AO rays through a BVH of the particles) or
                ``"map"`` (the particles splatted into a depth map seen from the light, at the
                samples' resolution; no ambient occlusion).
        """
        if shadow_method not in ("bvh", "map"):
            raise ValueError(f"shadow_method must be 'bvh' or 'map', got {shadow_method!r}")
        aa = max(int(aa), 1)
        pos, quat, axes = self._particles(positions, orientations, semi_axes)
        n = pos.shape[0]
        cam = camera.params(aa)
        use_map = bool(shadows) and shadow_method == "map" and n > 0  # no particles: no map to look up
        need_bvh = n > 0 and ((shadows and not use_map) or method == "bvh")
        bvh = self.build_bvh(pos, quat, axes) if need_bvh else None
        keys, fragments, hits, bvh = self._visibility_keys(cam, pos, quat, axes, bounds, method, bvh)

        if colors is None:
            colors = IRON_COLOR
        col = np.asarray(colors, dtype=np.float64)
        # one colour for all: a single entry (no per-particle host work or upload per frame)
        col = col.reshape(1, 3) if col.size == 3 else np.broadcast_to(col, (n, 3))
        col_w = wp.array(srgb_to_linear(col).astype(np.float32), dtype=wp.vec3, device=self.device)

        part = splat.ParticleParams()
        part.pos, part.quat, part.axes, part.color = pos, quat, axes, col_w
        part.count = n
        part.bvh = wp.uint64(bvh.id if (shadows and bvh is not None) else 0)

        c_min, a_typ = self._axes_stats(semi_axes, axes) if n else (0.0, 0.0)
        light = splat.LightParams()
        light.direction = tuple(float(v) for v in np.asarray(light_dir) / np.linalg.norm(light_dir))
        light.color = (2.3, 2.2, 2.05)
        light.sky = (0.30, 0.31, 0.34)
        light.ground = (0.10, 0.10, 0.10)
        light.background = (0.05, 0.055, 0.06)
        light.soft_angle = 0.06
        scale = max(scene.plate_size) if scene is not None else 1.0
        light.shadow_eps = float(0.01 * c_min) if n else 1.0e-6 * scale
        light.ao_distance = float(2.0 * a_typ) if (n and ambient_occlusion and shadows) else 0.0
        light.shadows = (2 if use_map else 1) if shadows else 0
        if use_map:
            light.ao_distance = 0.0
        if use_map:
            lc = self._light_camera(pos, axes, light.direction, self._sample_footprint(camera, aa))
            light_cam = lc.params(1)
            light_keys = self._visibility_keys(light_cam, pos, quat, axes, "tight", "splat", name="light_keys")[0]
        else:  # not read by the shading kernel
            light_cam = cam
            light_keys = self._buffer("light_keys_unused", (1, 1), wp.uint64)
        light.aa = aa
        light.seed = int(seed)

        prims = self._prims(scene)
        color = self._buffer("color", (cam.height, cam.width), wp.vec3)
        wp.launch(
            splat.shade_pixels,
            dim=(cam.height, cam.width),
            inputs=[cam, light, part, wp.vec3(*IRON_MATERIAL), prims, keys, light_cam, light_keys],
            outputs=[color],
            device=self.device,
        )
        image = self._buffer("image", (camera.height, camera.width, 3), wp.uint8)
        wp.launch(splat.resolve_image, dim=(camera.height, camera.width), inputs=[color, aa], outputs=[image], device=self.device)
        self.last_stats = {
            "particles": n,
            "fragments": fragments,
            "fragment_hits": hits,
            "samples": cam.width * cam.height,
        }
        return image.numpy().copy()


_RENDERERS: dict[str, Renderer] = {}


def render_frame(
    positions,
    orientations,
    semi_axes,
    scene: RenderScene | None,
    camera: Camera,
    colors=None,
    shadows: bool = True,
    aa: int = 2,
    device=None,
    **kwargs,
) -> np.ndarray:
    """Render one frame with a cached ``Renderer`` for ``device``; see ``Renderer.render``.

    Returns:
        sRGB image, shape (camera.height, camera.width, 3), uint8, row 0 at the top.
    """
    dev = wp.get_device(device)
    r = _RENDERERS.get(dev.alias)
    if r is None:
        r = _RENDERERS[dev.alias] = Renderer(dev)
    return r.render(positions, orientations, semi_axes, scene, camera, colors=colors, shadows=shadows, aa=aa, **kwargs)


def render_h5md_frame(h5_path, frame: int, camera: Camera | None = None, scene: RenderScene | None = None, **kwargs):
    """Render frame ``frame`` of an H5MD trajectory; the scene defaults to the file's own.

    ``camera`` defaults to ``Camera.top_down`` of the plate at 1024 px wide.
    """
    from warpmag.drawing import read_h5md_scene
    from warpmag.io.h5md import read_h5md_frame

    pos, quat, axes, _, _ = read_h5md_frame(h5_path, frame)
    if scene is None:
        scene = read_h5md_scene(h5_path)
    if camera is None:
        bounds = scene.bounds() if scene is not None else (pos.min(0), pos.max(0))
        camera = Camera.top_down(bounds, width=1024)
    return render_frame(pos, quat, axes, scene, camera, **kwargs)


def save_png(img: np.ndarray, path) -> None:
    """Write an (H, W, 3) uint8 image as PNG (Pillow)."""
    from PIL import Image

    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(Path(path), format="PNG")


def save_animation(frames, path, fps: float = 12.0) -> None:
    """Write frames (sequence of (H, W, 3) uint8) as an animated GIF, or MP4 if the path says so.

    GIF goes through Pillow. MP4 needs the optional ``imageio-ffmpeg`` package
    (``pip install warpmag[video]``); without it an ``ImportError`` says so.
    """
    path = Path(path)
    frames = [np.asarray(f, dtype=np.uint8) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError as err:
            raise ImportError("MP4 output needs imageio-ffmpeg (pip install warpmag[video]); write .gif instead") from err
        import imageio.v2 as imageio

        with imageio.get_writer(path, fps=fps, codec="libx264", quality=8) as writer:
            for f in frames:
                writer.append_data(f)
        return
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(round(1000.0 / fps)), loop=0)
