"""USD output of filing trajectories (``UsdGeom.PointInstancer``): :class:`WriterUSD`, format ``usd``.

Stage layout (upAxis Z, metersPerUnit 1, one time code per written frame)::

    /World                         Xform, defaultPrim
      Filings                      PointInstancer: positions, orientations (time-sampled),
                                   scales = semi-axes, protoIndices, ids (authored once)
        Prototypes/Ellipsoid       Sphere radius 1 (scaled per instance into the ellipsoid)
      Plate                        Cube, paper material
      Sources/<type>_<i>           each source's ``primitives``: magnets (N/S halves), coils
                                   (torus / tube meshes), wires
      Looks/{Iron,Paper,MagnetNorth,MagnetSouth,Copper,Steel}   UsdPreviewSurface materials
      Camera                       top-down perspective camera (looks down -z, image up +y)
      Lights/{Sun,Dome}            DistantLight + DomeLight

Quaternions: Warp stores (x, y, z, w); USD's ``Gf.Quath`` is constructed real first,
``Gf.Quath(w, x, y, z)``. ``warp_quats_to_usd`` is the single place this conversion happens.

Memory: a ``.usdc`` layer written with ``Usd.Stage.CreateNew`` keeps every time sample in
memory until ``Save()``. Saving a crate layer appends the new samples to the file and the layer
then refers to them on disk, so ``WriterUSD`` saves every ``save_every`` frames (default 1):
measured on 200,000 particles x 40 frames (160 MB of samples), resident memory grew by 190 MB
with one save at the end and by 17 MB with a save per frame. ``.usda`` layers cannot do this
(text is rewritten whole), so they are saved only on ``close()``; use them for small exports.

USD itself (``pxr``, from usd-core) is imported when a stage is first written or a quaternion
converted (``_import_pxr``), not with this module: ``warpmag.io`` imports every writer to
register it, and reading or writing H5MD must not need USD.
"""

from __future__ import annotations

import math

import numpy as np

from warpmag.drawing import RenderScene
from warpmag.io.writer import Frame, Header, Writer
from warpmag.rotation import quat_rotate, quat_z_to

Gf = Sdf = Usd = UsdGeom = UsdLux = UsdShade = Vt = None
"""The ``pxr`` modules this file uses, set by :func:`_import_pxr`."""


def _import_pxr() -> None:
    """Import the ``pxr`` modules into this module's names (once; later calls cost a lookup)."""
    global Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt


# --------------------------------------------------------------------------------------------
# Conversions
# --------------------------------------------------------------------------------------------


def warp_quats_to_usd(orientations) -> Vt.QuathArray:
    """Convert Warp (x, y, z, w) quaternions, shape (N, 4), to a USD ``quath[]`` value.

    This is warpmag's only Warp -> USD quaternion conversion. ``Gf.Quath`` is *constructed*
    real first, ``Gf.Quath(w, x, y, z)``, but it *stores* its imaginary part first
    (``GfVec3h _imaginary; half _real``), so an (N, 4) half array in Warp's (x, y, z, w) order
    has exactly the memory layout of ``N`` ``Gf.Quath(w, x, y, z)``: it is handed to
    ``FromNumpy`` without reordering (reordering to (w, x, y, z) here would swap w and z).
    ``tests/test_usd.py`` checks this through ``Gf.Quath.GetReal()`` / ``GetImaginary()``.
    """
    _import_pxr()
    q = np.ascontiguousarray(np.asarray(orientations, dtype=np.float32).reshape(-1, 4).astype(np.float16))
    return Vt.QuathArray.FromNumpy(q)


def _gf_quat(q_xyzw) -> Gf.Quatf:
    """One Warp (x, y, z, w) quaternion as ``Gf.Quatf(w, x, y, z)`` for xformOp:orient."""
    x, y, z, w = (float(v) for v in q_xyzw)
    return Gf.Quatf(w, x, y, z)


# --------------------------------------------------------------------------------------------
# Stage building blocks
# --------------------------------------------------------------------------------------------

_MATERIALS = {
    # name: (diffuseColor, metallic, roughness)
    "Iron": ((0.30, 0.30, 0.32), 0.8, 0.4),
    "Paper": ((0.85, 0.82, 0.74), 0.0, 0.9),
    "MagnetNorth": ((0.62, 0.06, 0.05), 0.0, 0.55),
    "MagnetSouth": ((0.05, 0.12, 0.50), 0.0, 0.55),
    "Copper": ((0.95, 0.64, 0.54), 1.0, 0.35),
    "Steel": ((0.6, 0.6, 0.62), 0.9, 0.3),
}


def _define_materials(stage) -> dict[str, UsdShade.Material]:
    UsdGeom.Scope.Define(stage, "/World/Looks")
    out = {}
    for name, (color, metallic, roughness) in _MATERIALS.items():
        mat = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
        shader = UsdShade.Shader.Define(stage, f"/World/Looks/{name}/PreviewSurface")
        shader.CreateIdAttr("UsdPreviewSurface")
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*color))
        shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(float(metallic))
        shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(float(roughness))
        mat.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        out[name] = mat
    return out


def _bind(prim, material) -> None:
    UsdShade.MaterialBindingAPI.Apply(prim.GetPrim()).Bind(material)


def _xform(prim, translate=(0.0, 0.0, 0.0), orient=None, scale=None) -> None:
    api = UsdGeom.Xformable(prim)
    api.AddTranslateOp().Set(Gf.Vec3d(*(float(v) for v in translate)))
    if orient is not None:
        api.AddOrientOp().Set(_gf_quat(orient))
    if scale is not None:
        api.AddScaleOp().Set(Gf.Vec3f(*(float(v) for v in scale)))


def _torus_points(major: float, minor: float, nu: int = 48, nv: int = 12):
    u = np.linspace(0.0, 2 * np.pi, nu, endpoint=False)
    v = np.linspace(0.0, 2 * np.pi, nv, endpoint=False)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    r = major + minor * np.cos(vv)
    pts = np.stack([r * np.cos(uu), r * np.sin(uu), minor * np.sin(vv)], -1).reshape(-1, 3)
    faces = []
    for i in range(nu):
        for j in range(nv):
            a, b = i * nv + j, ((i + 1) % nu) * nv + j
            c, d = ((i + 1) % nu) * nv + (j + 1) % nv, i * nv + (j + 1) % nv
            faces.append((a, b, c, d))
    return pts, faces


def _tube_points(r_out: float, r_in: float, half_h: float, n: int = 64):
    """Closed hollow cylinder along z: outer wall, inner wall, two annular caps (quads)."""
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang)], -1)
    pts = []
    for r, z in ((r_out, -half_h), (r_out, half_h), (r_in, half_h), (r_in, -half_h)):
        pts.append(np.column_stack([r * ring, np.full(n, z)]))
    pts = np.concatenate(pts)
    faces = []
    for k in range(4):  # outer wall, top cap, inner wall, bottom cap (consistent winding)
        a0, b0 = k * n, ((k + 1) % 4) * n
        for i in range(n):
            j = (i + 1) % n
            faces.append((a0 + i, a0 + j, b0 + j, b0 + i))
    return pts, faces


def _mesh(stage, path, pts, faces):
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(pts, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for f in faces for i in f]))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    lo, hi = np.min(pts, 0), np.max(pts, 0)
    mesh.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())]))
    return mesh


def _unit_cube(stage, path, translate, orient, scale, material):
    cube = UsdGeom.Cube.Define(stage, path)
    cube.CreateSizeAttr(1.0)
    cube.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-0.5, -0.5, -0.5), Gf.Vec3f(0.5, 0.5, 0.5)]))
    _xform(cube, translate, orient, scale)
    _bind(cube, material)
    return cube


def _cylinder(stage, path, radius, height, translate, orient, material):
    cyl = UsdGeom.Cylinder.Define(stage, path)
    cyl.CreateAxisAttr(UsdGeom.Tokens.z)
    cyl.CreateRadiusAttr(float(radius))
    cyl.CreateHeightAttr(float(height))
    r, h = float(radius), 0.5 * float(height)
    cyl.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-r, -r, -h), Gf.Vec3f(r, r, h)]))
    _xform(cyl, translate, orient)
    _bind(cyl, material)
    return cyl


def _add_primitive(stage, path, p, mats) -> None:
    """One ``warpmag.drawing.Primitive`` at ``path``: a magnet's box or cylinder is split into its
    north and south halves (across the local axis closest to its pole), a magnet sphere is steel
    with a north arrow along its pole, conductors are copper."""
    if p.material != "magnet":
        if p.shape == "torus":
            mesh = _mesh(stage, path, *_torus_points(p.size[0], p.size[1]))
        elif p.shape == "tube":
            mesh = _mesh(stage, path, *_tube_points(*p.size))
        elif p.shape == "cylinder":
            _cylinder(stage, path, p.size[0], 2.0 * p.size[1], p.center, p.rotation, mats["Copper"])
            return
        elif p.shape == "box":
            _unit_cube(stage, path, p.center, p.rotation, 2.0 * np.asarray(p.size), mats["Copper"])
            return
        else:
            sphere = UsdGeom.Sphere.Define(stage, path)
            r = p.size[0]
            sphere.CreateRadiusAttr(r)
            sphere.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-r, -r, -r), Gf.Vec3f(r, r, r)]))
            _xform(sphere, p.center)
            _bind(sphere, mats["Copper"])
            return
        _xform(mesh, p.center, p.rotation)
        _bind(mesh, mats["Copper"])
        return
    xf = UsdGeom.Xform.Define(stage, path)
    pole = np.asarray(p.pole, dtype=np.float64)
    if p.shape == "sphere":
        r = p.size[0]
        _xform(xf, p.center, quat_z_to(pole) if np.linalg.norm(pole) > 0 else None)
        sphere = UsdGeom.Sphere.Define(stage, f"{path}/Body")
        sphere.CreateRadiusAttr(r)
        sphere.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-r, -r, -r), Gf.Vec3f(r, r, r)]))
        _bind(sphere, mats["Steel"])
        _cylinder(stage, f"{path}/NorthArrow", 0.25 * r, 1.2 * r, (0, 0, 0.9 * r), None, mats["MagnetNorth"])
        return
    _xform(xf, p.center, p.rotation)
    q = np.asarray(p.rotation, dtype=np.float64)
    local_pole = quat_rotate(q * np.array([-1.0, -1.0, -1.0, 1.0]) / np.linalg.norm(q), pole)
    if p.shape == "box":
        dims = 2.0 * np.asarray(p.size, dtype=np.float64)
        k = int(np.argmax(np.abs(local_pole)))
        sign = 1.0 if local_pole[k] >= 0 else -1.0
        half = dims.copy()
        half[k] *= 0.5
        for name, s in (("North", sign), ("South", -sign)):
            off = np.zeros(3)
            off[k] = 0.25 * dims[k] * s
            _unit_cube(stage, f"{path}/{name}", off, None, half, mats[f"Magnet{name}"])
    elif p.shape == "cylinder":
        h = 2.0 * p.size[1]
        sign = 1.0 if local_pole[2] >= 0 else -1.0
        for name, s in (("North", sign), ("South", -sign)):
            _cylinder(stage, f"{path}/{name}", p.size[0], 0.5 * h, (0, 0, 0.25 * h * s), None, mats[f"Magnet{name}"])
    else:
        raise ValueError(f"a magnet drawn as a {p.shape!r} is not supported in USD")


def _add_sources(stage, scene: RenderScene, mats) -> None:
    """Each source's primitives under /World/Sources/<type>_<i> (its parts as Part_<k> when it has several)."""
    UsdGeom.Xform.Define(stage, "/World/Sources")
    for i, src in enumerate(scene.sources):
        prims = src.primitives(scene.plate_size)
        if not prims:
            continue
        root = f"/World/Sources/{src.type_name}_{i}"
        if len(prims) == 1:
            _add_primitive(stage, root, prims[0], mats)
            continue
        UsdGeom.Xform.Define(stage, root)
        for k, p in enumerate(prims):
            _add_primitive(stage, f"{root}/Part_{k}", p, mats)


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


class WriterUSD(Writer, format="usd", suffix=(".usdc", ".usd", ".usda")):
    """Stream filing frames into a USD stage as time samples of a ``PointInstancer``, each
    frame at its index as time code.

    ``.usdc`` (and ``.usd``) files are written as binary crate and saved every ``save_every``
    frames so memory stays bounded; ``.usda`` is saved on ``close()``.

    Args:
        path: Output file; the extension picks the format.
        header: The semi-axes [m] (the per-instance scales of a unit sphere) and the scene, whose
            plate and sources are drawn as geometry (filings only without one).
        fps: Time codes per second (one time code per frame).
        save_every: Frames between saves of a crate layer.

    Example:
        >>> with WriterUSD("run.usdc", read_header("trajectory.h5")) as w:   # doctest: +SKIP
        ...     for frame in iter_frames("trajectory.h5"):
        ...         w.write_frame(frame)
    """

    description = "Blender, Houdini, Omniverse"

    def __init__(self, path, header: Header, fps: float = 24.0, save_every: int = 1):
        super().__init__(path, header)
        _import_pxr()
        scene = header.scene()
        scene = None if scene is None else RenderScene.from_scene(scene)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._crate = self.path.suffix.lower() != ".usda"
        self._save_every = max(int(save_every), 1)
        axes = np.asarray(header.semi_axes, dtype=np.float32).reshape(-1, 3)
        self._axes_max = float(axes.max()) if axes.size else 0.0
        self._frames = 0
        self._t_lo = math.inf
        self._t_hi = -math.inf
        self._closed = False

        stage = Usd.Stage.CreateNew(str(self.path))
        self.stage = stage
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(float(fps))
        stage.SetFramesPerSecond(float(fps))
        world = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(world.GetPrim())
        mats = _define_materials(stage)

        inst = UsdGeom.PointInstancer.Define(stage, "/World/Filings")
        UsdGeom.Scope.Define(stage, "/World/Filings/Prototypes")
        proto = UsdGeom.Sphere.Define(stage, "/World/Filings/Prototypes/Ellipsoid")
        proto.CreateRadiusAttr(1.0)
        proto.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-1, -1, -1), Gf.Vec3f(1, 1, 1)]))
        _bind(proto, mats["Iron"])
        inst.CreatePrototypesRel().SetTargets([proto.GetPath()])
        # constant per-instance data, authored once as defaults
        inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(axes)))
        inst.CreateProtoIndicesAttr(Vt.IntArray.FromNumpy(np.zeros(self.particle_count, np.int32)))
        inst.CreateIdsAttr(Vt.Int64Array.FromNumpy(np.arange(self.particle_count, dtype=np.int64)))
        self._positions = inst.CreatePositionsAttr()
        self._orientations = inst.CreateOrientationsAttr()
        self._extent = inst.CreateExtentAttr()
        prim = inst.GetPrim()
        self._step = prim.CreateAttribute("warpmag:step", Sdf.ValueTypeNames.Int64, custom=True)
        self._time = prim.CreateAttribute("warpmag:time", Sdf.ValueTypeNames.Double, custom=True)
        self.instancer = inst

        if scene is not None:
            t = scene.plate_thickness
            size = (scene.plate_size[0], scene.plate_size[1], t)
            _unit_cube(stage, "/World/Plate", (0.0, 0.0, scene.plate_z - 0.5 * t), None, size, mats["Paper"])
            _add_sources(stage, scene, mats)
        self._add_camera_and_lights(scene)
        if self._crate:
            stage.GetRootLayer().Save()

    def _add_camera_and_lights(self, scene: RenderScene | None) -> None:
        stage = self.stage
        sx, sy = scene.plate_size if scene is not None else (0.1, 0.1)
        z0 = scene.plate_z if scene is not None else 0.0
        cam = UsdGeom.Camera.Define(stage, "/World/Camera")
        # a USD camera looks down its local -z with local +y up: untransformed it is already the
        # top-down view (image x = world x, image up = world y)
        fov = math.radians(20.0)
        aperture = 20.955  # horizontal aperture; only its ratio to focalLength sets the view
        focal = 0.5 * aperture / math.tan(0.5 * fov)
        dist = 1.08 * 0.5 * max(sx, sy * 1.5) / math.tan(0.5 * fov)
        cam.CreateFocalLengthAttr(float(focal))
        cam.CreateHorizontalApertureAttr(float(aperture))
        cam.CreateVerticalApertureAttr(float(aperture / 1.5))
        cam.CreateClippingRangeAttr(Gf.Vec2f(0.01 * dist, 10.0 * dist))
        _xform(cam, (0.0, 0.0, z0 + dist))
        UsdGeom.Xform.Define(stage, "/World/Lights")
        sun = UsdLux.DistantLight.Define(stage, "/World/Lights/Sun")
        sun.CreateIntensityAttr(3.0)
        sun.CreateAngleAttr(2.0)
        # a DistantLight shines along its local -z: turn local +z towards the light
        _xform(sun, (0.0, 0.0, 0.0), quat_z_to((-0.45, 0.55, 0.70)))
        dome = UsdLux.DomeLight.Define(stage, "/World/Lights/Dome")
        dome.CreateIntensityAttr(0.4)

    def write_frame(self, frame: Frame) -> None:
        """Author one frame's time samples at time code ``frame.index``: positions,
        orientations, extent, and its step and time (``warpmag:step``, ``warpmag:time``)."""
        if self._closed:
            raise RuntimeError("WriterUSD is closed")
        pos = np.ascontiguousarray(np.asarray(frame.positions, dtype=np.float32).reshape(-1, 3))
        if pos.shape[0] != self.particle_count:
            raise ValueError(f"{pos.shape[0]} positions for {self.particle_count} particles")
        time_code = float(frame.index)
        tc = Usd.TimeCode(time_code)
        self._positions.Set(Vt.Vec3fArray.FromNumpy(pos), tc)
        self._orientations.Set(warp_quats_to_usd(frame.orientations), tc)
        if pos.shape[0]:
            lo = pos.min(0) - self._axes_max
            hi = pos.max(0) + self._axes_max
            self._extent.Set(Vt.Vec3fArray([Gf.Vec3f(*lo.tolist()), Gf.Vec3f(*hi.tolist())]), tc)
        self._step.Set(int(frame.step), tc)
        self._time.Set(float(frame.time), tc)
        self._t_lo = min(self._t_lo, time_code)
        self._t_hi = max(self._t_hi, time_code)
        self.stage.SetStartTimeCode(self._t_lo)
        self.stage.SetEndTimeCode(self._t_hi)
        self._frames += 1
        if self._crate and self._frames % self._save_every == 0:
            self.stage.GetRootLayer().Save()

    def close(self) -> None:
        """Save the stage and release it."""
        if self._closed:
            return
        self.stage.GetRootLayer().Save()
        self._closed = True
        self.stage = None
