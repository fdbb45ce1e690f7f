"""Scene files: TOML, validated on load into a :class:`Scene`.

A scene names the field sources, the plate, the particle population (count, shapes, material),
the strewing region, the contact law, the physics switches, the time step and the output. Every
length is in metres, every time in seconds, fields in tesla (see ``docs/user-guide.md`` for every
key with its unit and default).

Validation is strict: an unknown key, a value of the wrong type, a non-positive length or an
unknown source type raises :class:`SceneError`, whose message names the file, the key and what is
allowed. Nothing is built or run before the whole file has passed.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

__all__ = ["Scene", "SceneError", "load_scene", "parse_scene", "apply_overrides"]


class SceneError(ValueError):
    """A scene file could not be read or failed validation (the message says where and why)."""


from .fields import SOURCE_CLASSES
from .schema import FiniteFloat, LengthSpec, NonNegFloat, PositiveFloat, Quat, Range, Vec3
from .schema import Strict as _Strict
from .schema import nonzero as _nonzero

# --------------------------------------------------------------------------------------------
# Colliders: solid obstacles the particles touch with the same contact law as the plate.
# --------------------------------------------------------------------------------------------


class CapsuleCollider(_Strict):
    """A capsule (a wire or rod): the points within ``radius`` of the segment start-end."""

    type: Literal["capsule"]
    """Type tag."""
    start: Vec3
    """Start point [m]."""
    end: Vec3
    """End point [m]."""
    radius: PositiveFloat
    """Radius [m]."""


class CylinderCollider(_Strict):
    """A solid finite cylinder with flat ends."""

    type: Literal["cylinder"]
    """Type tag."""
    center: Vec3
    """Centre [m]."""
    axis: Vec3
    """Axis direction (any length; normalised on load)."""
    radius: PositiveFloat
    """Radius [m]."""
    height: PositiveFloat
    """Height along the axis [m]."""

    _axis = field_validator("axis")(lambda cls, v: _nonzero(v, "axis"))


class BoxCollider(_Strict):
    """A solid box (e.g. a magnet lying on the plate)."""

    type: Literal["box"]
    """Type tag."""
    center: Vec3
    """Centre [m]."""
    dimensions: tuple[PositiveFloat, PositiveFloat, PositiveFloat]
    """Full edge lengths along the box's local x, y, z [m]."""
    rotation: Quat | None = None
    """Orientation, a unit quaternion (x, y, z, w; norm 1 to 1e-3), local to world; none is the identity."""


Collider = Annotated[Union[CapsuleCollider, CylinderCollider, BoxCollider], Field(discriminator="type")]
COLLIDER_TYPES = ("capsule", "cylinder", "box")

# Field sources: each source class of warpmag.fields declares its own table (``Schema``) and
# registers itself in SOURCE_CLASSES, so a new source needs no line here.
Source = Annotated[Union[tuple(cls.Schema for cls in SOURCE_CLASSES.values())], Field(discriminator="type")]
SOURCE_TYPES = tuple(SOURCE_CLASSES)

# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


class SceneInfo(_Strict):
    name: str = ""
    """Scene name (default: the file name without .toml); also the default output folder out/<name>."""
    description: str = ""
    """One line shown by `warpmag scenes`."""


class SimulationSection(_Strict):
    dt: PositiveFloat = 2.0e-5
    """Time step [s]."""
    steps: Annotated[int, Field(gt=0)] = 10000
    """Number of time steps of a full run."""
    gravity: Vec3 = (0.0, 0.0, -9.81)
    """Gravitational acceleration [m/s^2]."""
    linear_drag: NonNegFloat = 0.0
    """Linear velocity damping rate [1/s] (air drag and settling): v *= exp(-rate dt)."""
    angular_drag: NonNegFloat = 0.0
    """Angular velocity damping rate [1/s]."""
    sort_every: Annotated[int, Field(ge=0)] = 0
    """Sort the particles in memory along a Z-order curve of the plate's cells every this many
    steps (0: never). Neighbours in space are then neighbours in memory, which speeds up the
    neighbour loops; strewn filings are numbered along the same curve, so sorting pays where they
    travel far during a run. A sorted run is deterministic but not bit-identical to an unsorted
    one (the sums over neighbours run in another order). Output is in particle-id order either way."""


class PlateSection(_Strict):
    z: FiniteFloat = 0.0
    """Height of the plate's top surface [m]."""
    size: tuple[PositiveFloat, PositiveFloat] = (0.1, 0.1)
    """Full extent in x and y [m], centred on the origin; particles beyond the edge fall off."""
    thickness: PositiveFloat = 1.0e-3
    """Plate thickness [m] (drawn; the contact is with the top surface)."""


class TappingSection(_Strict):
    """Gentle tapping: the plate vibrates vertically, z = z0 + A (1 - cos(2 pi f (t - start))), during [start, stop].

    Filings leave the plate when the peak acceleration A (2 pi f)^2 exceeds g: that is the
    gentle tap that frees them from friction so the field can line them up.
    """

    amplitude: NonNegFloat = 0.0
    """Vibration amplitude A [m]; 0 switches tapping off (and costs nothing)."""
    frequency: PositiveFloat = 50.0
    """Vibration frequency f [Hz]."""
    start: NonNegFloat = 0.0
    """Time the vibration starts [s]."""
    stop: NonNegFloat = 0.0
    """Time it stops [s]; 0 means never (until the end of the run)."""


class ShapeSpec(_Strict):
    """One particle species: each semi-axis a fixed length or a [min, max] range (uniform)."""

    weight: PositiveFloat = 1.0
    """Relative share of the population."""
    a: LengthSpec
    """Longest semi-axis [m] (along body x); after drawing, each particle's axes are sorted a >= b >= c."""
    b: LengthSpec
    """Middle semi-axis [m]."""
    c: LengthSpec
    """Shortest semi-axis [m]."""

    @field_validator("a", "b", "c")
    @classmethod
    def _range(cls, v):
        if isinstance(v, tuple) and v[0] > v[1]:
            raise ValueError(f"range [min, max] needs min <= max, got {list(v)}")
        return v


class ParticlesSection(_Strict):
    count: Annotated[int, Field(ge=0)] = 1000
    """Number of filings (`warpmag run --particles` overrides it)."""
    density: PositiveFloat = 7870.0
    """Mass density [kg/m^3] (iron: 7870)."""
    saturation_magnetization: PositiveFloat = 1.7e6
    """Saturation magnetization Ms [A/m] (iron: 1.7e6)."""
    susceptibility: PositiveFloat = 1000.0
    """Intrinsic (initial) susceptibility chi of the material [-] (soft iron: 1e2 .. 1e4)."""
    magnetization: Literal["soft", "saturated"] = "soft"
    """Magnetization model: linear soft iron capped at Ms, or the saturated single domain."""
    shapes: list[ShapeSpec] = Field(default_factory=lambda: [ShapeSpec(a=0.5e-3, b=0.1e-3, c=0.1e-3)], min_length=1)


class StrewSection(_Strict):
    x: Range | None = None
    """Range of particle centres in x [m]; default: the plate's extent less the largest semi-axis."""
    y: Range | None = None
    """Range of particle centres in y [m]; default: the plate's extent less the largest semi-axis."""
    height: Range = (0.5e-3, 2.0e-3)
    """Range of centre heights above the plate's top surface [m]."""
    max_rounds: Annotated[int, Field(gt=0)] = 200
    """Rounds of redrawing overlapping particles before strewing gives up."""

    @field_validator("x", "y", "height")
    @classmethod
    def _ordered(cls, v):
        if v is not None and v[0] > v[1]:
            raise ValueError(f"range [min, max] needs min <= max, got {list(v)}")
        return v


class ContactSection(_Strict):
    youngs_modulus: PositiveFloat = 1.0e8
    """Young's modulus E [Pa]. Soft-particle DEM runs at reduced stiffness (iron is 2e11) to
    allow a practical time step; overlaps stay well under 1% of the particle size."""
    poisson_ratio: Annotated[float, Field(ge=0.0, lt=0.5)] = 0.29
    """Poisson's ratio [-]; E* = E / (2 (1 - nu^2)) for two bodies of the same material."""
    restitution: Annotated[float, Field(gt=0.0, le=1.0)] = 0.3
    """Normal coefficient of restitution [-] (sets the Hertz damping)."""
    friction_static: NonNegFloat = 0.5
    """Static Coulomb friction coefficient [-] (the peak at low slip)."""
    friction_dynamic: NonNegFloat = 0.4
    """Dynamic Coulomb friction coefficient [-] (sliding)."""
    friction_velocity: PositiveFloat = 1.0e-4
    """Regularisation speed of Coulomb friction [m/s]."""
    rolling_friction: NonNegFloat = 0.0
    """Rolling resistance coefficient [-] (torque mu_r R F_n against rolling)."""
    method: Literal["depth", "perram_wertheim", "descent"] = "depth"
    """Overlap measure of particle-particle contacts: the true penetration depth along the common
    normal, the Perram-Wertheim contact function, or the paper's steepest-descent walk."""
    pw_iter_max: Annotated[int, Field(gt=0)] = 8
    """Iteration cap of the Perram-Wertheim Newton iteration (also the seed of "depth")."""
    newton_iter_max: Annotated[int, Field(gt=0)] = 4
    """Iteration cap of the common-normal Newton refinement of "depth"."""
    descent_iter_max: Annotated[int, Field(gt=0)] = 200
    """Step cap of the paper's steepest-descent walk ("descent")."""
    mass_scaling: bool = False
    """Selective mass scaling: a filing whose contacts are stiffer than the time step resolves
    (dense piles held by strong magnetic forces) moves with its inertia scaled up, just enough to
    bring its stiffest contact to ``mass_scale_ratio``; gravity and drag keep the true mass, so
    equilibria and drag-limited drift are unchanged, and the scaled filings' transients are
    slower. Off: such contacts are softened by the step's stiffness cap instead."""
    max_mass_scale: Annotated[float, Field(ge=1.0)] = 100.0
    """Largest inertia scale of ``mass_scaling`` [-]."""
    mass_scale_ratio: Annotated[float, Field(gt=0.0)] = 2.0
    """The ratio S_n / k_max (Hertz stiffness over the step's cap) at which ``mass_scaling`` holds a
    filing's stiffest contact [-]: contacts below it are not scaled. Under 1 every contact keeps
    its full Hertz stiffness; above 1 fewer filings are scaled (their dynamics stay the true
    ones), and contacts up to this ratio are softened by the cap instead (four_wires: 27 % of the
    filings scaled at 2 against 51 % at 0.8, no filing lost with either; docs/performance.md)."""

    @model_validator(mode="after")
    def _mu(self):
        if self.friction_dynamic > self.friction_static:
            raise ValueError("friction_dynamic must not exceed friction_static")
        return self


class PhysicsSection(_Strict):
    gravity: bool = True
    """Gravity (simulation.gravity)."""
    plate: bool = True
    """Contact with the plate's top surface."""
    contacts: bool = True
    """Particle-particle contacts (soft-particle DEM with exact ellipsoid overlaps)."""
    wire_colliders: bool = True
    """Treat each wire source as a solid capsule of its ``radius`` (the wires pierce the plate)."""
    drag: bool = True
    """Linear and angular settling drag (simulation.linear_drag, angular_drag)."""
    magnetism: bool = True
    """Magnetize the particles in the sources' field; torque m x B and force grad(m.B)."""


class MagneticsSection(_Strict):
    dipole: bool = True
    """Particle-particle dipole fields (the filings magnetize each other and chain up)."""
    far_field: Literal["none", "cells", "fft"] = "none"
    """Field of the particles beyond the 27 cells around each particle: none, the paper's
    per-cell virtual dipoles summed directly ("cells"), or the same by FFT convolution on the
    device ("fft"; the choice for large plates: O(P log P) in the lattice size P)."""
    far_order: Literal[1, 2, 3] = 1
    """Order of the cell far field: 1, the paper's one dipole per cell with a first-order Taylor
    step to the particles; 2 adds each cell's first moment sum m (x - x_cell) [A m^3] and a
    second-order Taylor step: in a plate layer 1.8x smaller field and 3x smaller force errors,
    for 1.4x (fft) to 2.2x (cells) the step time in bar_magnet (docs/design/dipole.md). 3 adds
    the second moment sum m (x - x_cell)(x - x_cell) [A m^4] and a third-order Taylor step:
    plate layer, N = 5000, cell 2 pitches, relative RMS error of B / F 0.0122 / 0.0107 (1),
    0.0066 / 0.0027 (2), 0.0015 / 0.0023 (3): B 4.5x better than at 2, F only 1.2x; far-field
    time per evaluation on one CPU thread 34 / 62 / 150 ms ("cells") and 1.5 / 3.1 / 6.3 ms
    ("fft", timed with the host FFT that preceded the device one, which on one CPU thread costs
    1.25-3x that), total with the near field 6.6 / 8.0 / 11.1 ms (docs/design/dipole.md).
    No effect with far_field = "none"."""
    far_every: Annotated[int, Field(gt=0)] = 1
    """Recompute the far field every this many steps and reuse it in between: each particle takes
    the stored far field of its current cell with a fresh Taylor step to its position; the near
    field is exact every step. 1 recomputes it on every evaluation. In bar_magnet, once the
    moments had built up, 10 changed the dipole field by 4e-4 to 6e-4 (relative RMS) against a
    fresh far field, the first steps after strewing by up to 2e-2 (docs/design/dipole.md)."""
    near_block: Literal[1, 2, 3] = 1
    """Half-width of the near block in cells: the near field is the exact sum over the
    (2 near_block + 1)^3 cells around a particle's cell, the far field covers the cells beyond.
    1 is the paper's 3 x 3 x 3 block. 2 keeps the far cells better separated: plate layer of
    20,000, third-order fft far field, 2-pitch cells in the 5 x 5 x 5 block against 5-pitch cells in
    the 3 x 3 x 3 block, 0.45x the near pairs and field / force errors 1.45e-4 / 2.1e-4 against
    9.5e-4 / 5.4e-4 (development CPU; docs/design/dipole.md)."""
    cell_size: NonNegFloat = 0.0
    """Cell edge of the near-field grid [m]; 0 picks 4 x the largest semi-axis x 3 / (2 near_block + 1)
    (the near block spans the same 12 semi-axes whatever its width)."""
    close_range: Literal["charges", "point"] = "charges"
    """Near-field model: each filing as a pair of magnetic charges along its moment (finite, and
    close to the true force between touching magnetized ellipsoids), or the paper's point dipole."""
    softening: bool = True
    """Point model only: bound the point-dipole field between close pairs: a pair closer than the sum of their
    equivalent-sphere radii (abc)^(1/3) feels the field at that distance."""
    sweeps: Annotated[int, Field(gt=0)] = 2
    """Jacobi sweeps of magnetization and near field per update (mutual induction)."""
    relaxation: Annotated[float, Field(gt=0.0, le=1.0)] = 1.0
    """Under-relaxation w of each sweep: m <- (1 - w) R m + w m(H), R carrying the stored moment with the
    filing's rotation since it was set (so the lag never delays the restoring torque)."""
    update_every: Annotated[int, Field(gt=0)] = 1
    """Recompute the magnetization every this many steps (forces are evaluated every step)."""


class OutputSection(_Strict):
    frames: Annotated[int, Field(gt=0)] = 100
    """Frames written after the initial one, evenly spaced over the run."""
    checkpoint_every: Annotated[int, Field(gt=0)] = 10
    """Write the restart checkpoint every this many frames (and at the end)."""
    observables: bool = True
    """Store the fidelity metrics (alignment with B, chains, lost particles) per frame in H5MD /observables."""


class Scene(_Strict):
    """A validated scene. ``text`` is the TOML source and ``path`` where it came from."""

    scene: SceneInfo = SceneInfo()
    simulation: SimulationSection = SimulationSection()
    plate: PlateSection = PlateSection()
    particles: ParticlesSection = ParticlesSection()
    strew: StrewSection = StrewSection()
    contact: ContactSection = ContactSection()
    physics: PhysicsSection = PhysicsSection()
    tapping: TappingSection = TappingSection()
    magnetics: MagneticsSection = MagneticsSection()
    output: OutputSection = OutputSection()
    sources: list[Source] = Field(default_factory=list)
    colliders: list[Collider] = Field(default_factory=list)
    """Solid obstacles; wires are added as capsule colliders when ``physics.wire_colliders`` is on."""

    # provenance, not part of the file
    text: str = Field(default="", exclude=True)
    path: str = Field(default="<string>", exclude=True)
    overrides: dict = Field(default_factory=dict, exclude=True)
    """Dotted-key overrides applied on top of ``text`` (kept so a resumed run rebuilds the same scene)."""

    @property
    def name(self) -> str:
        return self.scene.name or Path(self.path).stem

    @property
    def plate_z(self) -> float:
        """Height of the plate's top surface [m]."""
        return self.plate.z

    @property
    def field(self):
        """The scene's applied field: the superposition of its sources (``warpmag.fields``)."""
        from . import fields

        tracks = {}
        for i, s in enumerate(self.sources):
            frames = getattr(s, "keyframes", None)
            if frames:
                cls = SOURCE_CLASSES[s.type]
                tracks[i] = fields.KeyframeTrack(cls, s.model_dump(exclude={"type", "keyframes"}), [f.model_dump() for f in frames])
        return fields.Superposition([SOURCE_CLASSES[s.type].from_schema(s) for s in self.sources], tracks)

    @model_validator(mode="after")
    def _check(self):
        for name in ("x", "y"):
            r = getattr(self.strew, name)
            half = self.plate.size[0 if name == "x" else 1] / 2
            if r is not None and (r[0] < -half or r[1] > half):
                raise ValueError(f"strew.{name} {list(r)} lies outside the plate (half-extent {half} m)")
        if self.strew.height[0] <= 0.0:
            raise ValueError("strew.height must lie above the plate (min > 0)")
        return self


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The pydantic model that holds the key at ``loc`` (for listing the allowed keys)."""
    model: Any = Scene
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        if model is Scene and part in ("sources", "colliders"):
            return None
        field = getattr(model, "model_fields", {}).get(part)
        if field is None:
            return None
        ann = field.annotation
        args = getattr(ann, "__args__", ())
        cand = [a for a in (ann, *args) if isinstance(a, type) and issubclass(a, BaseModel)]
        if not cand:
            return None
        model = cand[0]
    return model


def _format_errors(err: ValidationError, path: str, data: dict) -> str:
    lines = []
    seen = set()
    for e in err.errors():
        loc = tuple(e["loc"])
        # drop pydantic's union-member tags such as 'cuboid' after a list index of sources
        clean = []
        for i, p in enumerate(loc):
            if i > 0 and loc[0] in ("sources", "colliders") and isinstance(loc[i - 1], int) and p in SOURCE_TYPES + COLLIDER_TYPES:
                continue
            clean.append(p)
        # pydantic names the members of a union (constrained-float, tuple[...]) in the location
        union_member = [p for p in clean if isinstance(p, str) and ("[" in p or p.startswith("constrained"))]
        clean = [p for p in clean if p not in union_member]
        key = ".".join(f"[{p}]" if isinstance(p, int) else str(p) for p in clean).replace(".[", "[")
        if union_member:
            if key in seen:
                continue
            e = dict(e, type="length_spec", msg="expected a positive length [m] or a [min, max] range of positive lengths")
        if not key:
            key = "<top level>"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            allowed = None
            if clean and clean[0] in ("sources", "colliders") and len(clean) >= 3:
                src = _lookup(data, clean[:2])
                t = src.get("type") if isinstance(src, dict) else None
                cls = _source_class(t) if clean[0] == "sources" else _collider_class(t)
                if clean[0] == "sources" and len(clean) >= 5 and clean[2] == "keyframes" and cls is not None:
                    cls = SOURCE_CLASSES[t].Keyframe  # a key of one keyframe
                if cls is not None:
                    allowed = [k for k in cls.model_fields]
            else:
                model = _model_at(tuple(clean))
                if model is not None:
                    allowed = [k for k, f in model.model_fields.items() if not f.exclude]
            msg = "unknown key" + (f"; allowed keys here: {', '.join(allowed)}" if allowed else "")
        elif e["type"] in ("union_tag_invalid", "union_tag_not_found"):
            kinds = COLLIDER_TYPES if clean and clean[0] == "colliders" else SOURCE_TYPES
            what = "collider" if kinds is COLLIDER_TYPES else "source"
            msg = f"unknown or missing {what} type; allowed types: {', '.join(kinds)}"
        elif "input" in e and e["type"] not in ("missing",):
            inp = e["input"]
            if not isinstance(inp, dict):
                msg = f"{msg} (got {inp!r})"
        seen.add(key)
        lines.append(f"  key '{key}': {msg}")
    n = len(lines)
    return f"scene file '{path}': {n} error{'s' if n > 1 else ''}:\n" + "\n".join(lines)


def _source_class(t):
    cls = SOURCE_CLASSES.get(t) if isinstance(t, str) else None
    return None if cls is None else cls.Schema


def _collider_class(t):
    return {"capsule": CapsuleCollider, "cylinder": CylinderCollider, "box": BoxCollider}.get(t)


def _lookup(data, loc):
    cur = data
    for p in loc:
        try:
            cur = cur[p]
        except (KeyError, IndexError, TypeError):
            return None
    return cur


def parse_scene(text: str, path: str = "<string>", overrides: dict | None = None) -> Scene:
    """Parse and validate TOML ``text``; ``overrides`` maps dotted keys to values (applied first)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"scene file '{path}': not valid TOML: {exc}") from None
    if overrides:
        data = apply_overrides(data, overrides, path)
    try:
        scene = Scene.model_validate(data)
    except ValidationError as exc:
        raise SceneError(_format_errors(exc, path, data)) from None
    return scene.model_copy(update={"text": text, "path": path, "overrides": dict(overrides or {})})


def apply_overrides(data: dict, overrides: dict, path: str = "<string>") -> dict:
    """Return a copy of ``data`` with dotted-key ``overrides`` set (e.g. ``simulation.dt``).

    An integer part indexes an array of tables, counted from 0 in file order: ``sources.1.current``
    (or ``sources[1].current``, as error messages write it) is the second ``[[sources]]`` entry's
    current, ``particles.shapes.0.a`` the first shape's ``a``.
    """
    import copy

    data = copy.deepcopy(data)
    for key, value in overrides.items():
        parts = key.replace("]", "").replace("[", ".").split(".")
        cur = data
        for depth, p in enumerate(parts):
            last = depth == len(parts) - 1
            where = ".".join(parts[:depth]) or "the scene"
            if isinstance(cur, list):
                if not p.lstrip("-").isdigit():
                    raise SceneError(f"scene file '{path}': override '{key}': '{where}' is an array of tables: index it by number, e.g. '{where}.0'")
                k = int(p)
                if not 0 <= k < len(cur):
                    raise SceneError(f"scene file '{path}': override '{key}': '{where}' has {len(cur)} entries (indices 0 to {len(cur) - 1})")
                if last:
                    cur[k] = value
                    break
                if not isinstance(cur[k], dict):
                    raise SceneError(f"scene file '{path}': override '{key}': '{where}.{p}' is not a table")
                cur = cur[k]
                continue
            if last:
                cur[p] = value
                break
            nxt = cur.get(p)
            if nxt is None:
                nxt = {}
                cur[p] = nxt
            if not isinstance(nxt, (dict, list)):
                raise SceneError(f"scene file '{path}': override '{key}': '{p}' is not a table")
            cur = nxt
    return data


def load_scene(name_or_path: str | Path, overrides: dict | None = None) -> Scene:
    """Load a built-in scene by name (``bar_magnet``) or a scene file by path, and validate it.

    Args:
        name_or_path: a built-in scene name (see ``warpmag scenes``) or the path of a TOML file.
        overrides: dotted keys to set before validation, e.g. ``{"particles.count": 500}``.

    Raises:
        SceneError: the file is missing, is not TOML, or fails validation.
    """
    from warpmag import scenes as builtin

    name = str(name_or_path)
    p = Path(name)
    if p.suffix != ".toml" and not p.is_file() and name in builtin.scene_names():
        res = builtin.scene_path(name)
        return parse_scene(res.read_text(encoding="utf-8"), path=f"{name} (built-in)", overrides=overrides)
    if not p.exists():
        known = ", ".join(builtin.scene_names())
        raise SceneError(f"scene file '{name}': no such file, and not a built-in scene (built-in: {known})")
    if p.is_dir():
        raise SceneError(f"scene file '{name}': is a directory, expected a .toml file")
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"scene file '{name}': cannot be read: {exc}") from None
    return parse_scene(text, path=str(p), overrides=overrides)


_SECTION_DOCS = {
    "scene": "Name and description shown by `warpmag scenes`.",
    "simulation": "Time step, run length, gravity and settling drag.",
    "plate": "The plate the filings lie on (its top surface is the contact plane).",
    "particles": "The filings: how many, what they are made of, how they are magnetized.",
    "particles.shapes": "Species (an array of tables `[[particles.shapes]]`); a semi-axis is a length or a `[min, max]` range.",
    "strew": "Where the filings are strewn at the start (uniform in the box, random orientations, no overlaps).",
    "contact": "The contact law of every contact (particle-particle, plate, colliders).",
    "physics": "Switches: a physics a scene turns off is not built and costs nothing.",
    "tapping": "Vertical vibration of the plate, how the real experiment helps filings overcome friction.",
    "magnetics": "Particle-particle magnetic interactions and the magnetization update.",
    "output": "Frames, checkpoints and observables.",
    "sources": "Field sources (an array of tables `[[sources]]`), selected by `type`.",
    "colliders": "Solid obstacles (an array of tables `[[colliders]]`), selected by `type`.",
}


def _type_name(ann) -> str:
    if "Keyframe" in str(ann):
        return "array of tables or none"
    if ann == LengthSpec:
        return "length or [min, max]"
    if ann == (Range | None):
        return "[min, max] or none"
    s = str(ann).replace("typing.", "").replace("Annotated[", "").replace("<class '", "").replace("'>", "")
    s = s.replace("NoneType", "none")
    if "Literal" in s:
        return "one of " + ", ".join(f"`{a!s}`" if not isinstance(a, str) else f'`"{a}"`' for a in getattr(ann, "__args__", ()))
    if ann is bool:
        return "bool"
    if ann is int or "int," in s and "Gt" in s:
        return "int"
    if "tuple[" in s:
        n = s.count("float") or s.count("int")
        return f"array of {n} numbers" if "|" not in s or "none" in s else "number or [min, max]"
    if "float" in s and "tuple" not in s:
        return "number"
    if s.startswith("str") or ann is str:
        return "string"
    return s


def scene_reference() -> str:
    """Markdown reference of every scene key with its type, default and meaning (docs/scene-format.md)."""
    out = [
        "# Scene format reference",
        "",
        "Generated from `warpmag/scene.py` by `python -m warpmag.scene > docs/scene-format.md`; a test keeps it current.",
        "Units are SI: metres, seconds, kilograms, tesla, A/m. Every key is optional unless marked *required*.",
        "",
    ]

    def table(title, model, key):
        out.append(f"## `{title}`")
        out.append("")
        if key in _SECTION_DOCS:
            out.append(_SECTION_DOCS[key])
            out.append("")
        out.append("| key | type | default | meaning |")
        out.append("| --- | --- | --- | --- |")
        for name, f in model.model_fields.items():
            if f.exclude or name == "shapes":
                continue
            if f.is_required():
                default = "*required*"
            else:
                d = f.get_default(call_default_factory=True)
                default = f"`{list(d) if isinstance(d, tuple) else d}`" if d is not None else "none"
            if name == "type":
                default = "*required*"
            doc = (f.description or "").replace("\n", " ").replace("|", "\\|")
            doc = " ".join(doc.split())
            out.append(f"| `{name}` | {_type_name(f.annotation)} | {default} | {doc} |")
        out.append("")

    for key, model in [
        ("scene", SceneInfo),
        ("simulation", SimulationSection),
        ("plate", PlateSection),
        ("particles", ParticlesSection),
        ("particles.shapes", ShapeSpec),
        ("strew", StrewSection),
        ("contact", ContactSection),
        ("physics", PhysicsSection),
        ("tapping", TappingSection),
        ("magnetics", MagneticsSection),
        ("output", OutputSection),
    ]:
        table(f"[{key}]" if key != "particles.shapes" else "[[particles.shapes]]", model, key)
    for k, (t, source_cls) in enumerate(SOURCE_CLASSES.items()):
        cls = source_cls.Schema
        table(f'[[sources]] type = "{t}"', cls, "sources" if k == 0 else "")
        out.insert(len(out) - len(cls.model_fields) - 3, (cls.__doc__ or "").strip() + "\n")
    for cls in (CapsuleCollider, CylinderCollider, BoxCollider):
        t = cls.model_fields["type"].annotation.__args__[0]
        table(f'[[colliders]] type = "{t}"', cls, "colliders" if t == "capsule" else "")
    return "\n".join(out)


if __name__ == "__main__":
    # run as `python -m warpmag.scene`, this file is a second module beside the imported
    # warpmag.scene; print the imported one's reference (pydantic reads the key docstrings from
    # the source of the module a class was defined in)
    from warpmag.scene import scene_reference as _reference

    print(_reference())
