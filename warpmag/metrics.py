"""Illustration fidelity: how well the filings show the field lines.

* **Alignment**: for each particle, the angle between its long axis (body x) and the applied
  field's direction at its centre, sign-agnostic (0 to 90 degrees), summarised by the median and
  90th percentile over the particles on the plate where |B| is not negligible (at least
  ``field_floor`` times the median |B| of the particles on the plate).
* **In-plane alignment**: the same angle with the long axis and the field both projected onto
  the plate, what a photograph from above shows (a filing lying flat cannot follow a field
  tilted out of the plate, and the 3-D angle counts that tilt against it).
* **Chains**: the mean number of touching neighbours per particle that lie along the field,
  i.e. whose centre-to-centre direction is within ``chain_cone_deg`` of the field direction at
  the pair's midpoint. Touching is decided by the exact ellipsoid test of ``warpmag.geometry``
  with a small tolerance (the soft contact's overlaps are tiny, settled neighbours sit within it).
* **Accounting**: particles under the plate, off it (beyond its edge or fallen), above it (on
  colliders or tall piles, higher than 4 long semi-axes), non-finite.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from .rotation import quat_rotate as quat_rotate_np

__all__ = ["Counted", "Fidelity", "alignment_angles", "counted_filings", "fidelity", "inplane_angles"]


@dataclass
class Fidelity:
    median_angle_deg: float
    p90_angle_deg: float
    counted: int
    """Particles on the plate in a non-negligible field (the angle statistics' population)."""
    chain_contacts: float
    """Mean touching neighbours along the field per particle on the plate."""
    on_plate: int
    below_plate: int
    """Particles under the plate's top surface within its extent (through the plate)."""
    off_plate: int
    nonfinite: int
    above_plate: int = 0
    """Particles over the plate but higher than 4 long semi-axes above it: resting on a collider
    (the coils' windings, a wire), in a tall pile, or in flight."""
    median_inplane_deg: float = float("nan")
    """Median angle between the long axis and B both projected onto the plate: what a top view
    shows. A filing lying flat in a field tilted out of the plate by e has a 3-D angle of at
    least e however well it follows the field lines."""
    p90_inplane_deg: float = float("nan")

    def as_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        return (
            f"alignment with B: median {self.median_angle_deg:.1f} deg, 90th percentile {self.p90_angle_deg:.1f} deg "
            f"({self.counted:,d} particles; in the plate's plane {self.median_inplane_deg:.1f} / {self.p90_inplane_deg:.1f} deg); "
            f"{self.chain_contacts:.2f} contacts per particle along B; "
            f"{self.on_plate:,d} on the plate, {self.above_plate:,d} above it, {self.off_plate:,d} off it, {self.below_plate:,d} below it"
        )


def alignment_angles(orientations: np.ndarray, field: np.ndarray) -> np.ndarray:
    """Angle [deg] between each long axis (body x) and the field direction, in [0, 90]."""
    q = np.asarray(orientations, dtype=np.float64)
    ex = quat_rotate_np(q, np.broadcast_to([1.0, 0.0, 0.0], (len(q), 3)))
    b = np.asarray(field, dtype=np.float64)
    bn = np.linalg.norm(b, axis=1)
    c = np.abs(np.einsum("ij,ij->i", ex, b)) / np.maximum(bn * np.linalg.norm(ex, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


def inplane_angles(orientations: np.ndarray, field: np.ndarray) -> np.ndarray:
    """Angle [deg] in [0, 90] between the long axis and the field, both projected onto the plate (x-y)."""
    q = np.asarray(orientations, dtype=np.float64)
    ex = quat_rotate_np(q, np.broadcast_to([1.0, 0.0, 0.0], (len(q), 3)))[:, :2]
    b = np.asarray(field, dtype=np.float64)[:, :2]
    c = np.abs(np.einsum("ij,ij->i", ex, b)) / np.maximum(np.linalg.norm(ex, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


@dataclass
class Counted:
    """Which filings of a frame the fidelity metric counts, and the field there (``counted_filings``)."""

    inside: np.ndarray  # (n,) bool: finite and within the plate's outline
    below: np.ndarray  # (n,) bool: inside and under the plate's top (through it)
    on: np.ndarray  # (n,) bool: inside, lying on the plate (centre below four major semi-axes)
    index: np.ndarray  # indices of the ``on`` filings whose |B| is not negligible: the counted ones
    field: np.ndarray  # (len(index), 3) external B at them [T]
    on_index: np.ndarray  # indices of all ``on`` filings (in order)
    floor: float  # the |B| below which a filing is not counted [T]


def counted_filings(positions, semi_axes, scene, field_floor: float = 0.05, time: float | None = None) -> Counted:
    """The metric's selection: filings on the plate (not through it, not risen or piled more than four
    major semi-axes above it) where |B| >= ``field_floor`` times the median |B| over them (the
    field at ``time`` [s] for a scene with keyframes; ``None``: the scene's static field)."""
    pos = np.asarray(positions, dtype=np.float64)
    axes = np.asarray(semi_axes, dtype=np.float64)
    finite = np.all(np.isfinite(pos), axis=1)
    hx, hy = scene.plate.size[0] / 2, scene.plate.size[1] / 2
    z0 = scene.plate.z
    with np.errstate(invalid="ignore"):
        inside = finite & (np.abs(pos[:, 0]) <= hx) & (np.abs(pos[:, 1]) <= hy)
        below = inside & (pos[:, 2] < z0)  # through the plate (past its edge they just fall: "off")
        on = inside & ~below & (pos[:, 2] < z0 + 4.0 * axes[:, 0])
    on_index = np.nonzero(on)[0]
    b = _field_at(scene, time).field(pos[on_index]) if on_index.size else np.zeros((0, 3))
    bn = np.linalg.norm(b, axis=1)
    median = float(np.median(bn)) if on_index.size else 0.0
    floor = field_floor * median
    keep = bn >= floor if median > 0 else np.zeros(on_index.size, bool)
    return Counted(inside, below, on, on_index[keep], b[keep], on_index, floor)


def _field_at(scene, time: float | None):
    """The scene's applied field (``warpmag.fields.Superposition``), as it is at ``time`` [s] when given."""
    return scene.field if time is None else scene.field.at_time(time)


def fidelity(positions, orientations, semi_axes, scene, field_floor: float = 0.05, chain_cone_deg: float = 30.0, touch_tol: float = 0.02, time: float | None = None) -> Fidelity:
    """Fidelity metrics of one frame (numpy inputs; the field comes from ``scene.field``, at
    ``time`` [s] when given: sources with keyframes move or change).

    ``touch_tol`` inflates each ellipsoid by this fraction of its minor axis for the touching
    test, so resting neighbours whose contact overlap is sub-micrometre count as touching.
    """
    pos = np.asarray(positions, dtype=np.float64)
    quat = np.asarray(orientations, dtype=np.float64)
    axes = np.asarray(semi_axes, dtype=np.float64)
    finite = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(quat), axis=1)
    sel = counted_filings(np.where(finite[:, None], pos, np.nan), axes, scene, field_floor, time)
    median = p90 = median_ip = p90_ip = float("nan")
    chain = 0.0
    counted = int(sel.index.size)
    if counted:
        ang = alignment_angles(quat[sel.index], sel.field)
        median = float(np.median(ang))
        p90 = float(np.percentile(ang, 90))
        # in-plane: where the plate's share of B is itself not negligible
        keep_ip = np.linalg.norm(sel.field[:, :2], axis=1) >= sel.floor
        if keep_ip.any():
            ang_ip = inplane_angles(quat[sel.index][keep_ip], sel.field[keep_ip])
            median_ip = float(np.median(ang_ip))
            p90_ip = float(np.percentile(ang_ip, 90))
    if sel.on_index.size:
        chain = _chain_contacts(pos[sel.on_index], quat[sel.on_index], axes[sel.on_index], scene, chain_cone_deg, touch_tol, time)
    above = sel.inside & ~sel.below & ~sel.on
    return Fidelity(
        median, p90, counted, chain, int(sel.on.sum()), int(sel.below.sum()), int((finite & ~sel.inside).sum()), int((~finite).sum()),
        int(above.sum()), median_ip, p90_ip,
    )  # fmt: skip


def _chain_contacts(pos, quat, axes, scene, cone_deg, touch_tol, time=None) -> float:
    from .geometry import ellipsoid_separated

    n = len(pos)
    if n < 2:
        return 0.0
    pairs = cKDTree(pos).query_pairs(2.0 * float(axes[:, 0].max()) * (1 + touch_tol), output_type="ndarray")
    if len(pairs) == 0:
        return 0.0
    i, j = pairs[:, 0], pairs[:, 1]
    d = np.linalg.norm(pos[i] - pos[j], axis=1)
    near = d < (axes[i, 0] + axes[j, 0]) * (1 + touch_tol)
    i, j = i[near], j[near]
    if i.size == 0:
        return 0.0
    grow = 1.0 + touch_tol * (axes[:, 2:3] / axes)  # inflate every axis by touch_tol of the minor axis
    sep = ellipsoid_separated(pos[i], quat[i], axes[i] * grow[i], pos[j], quat[j], axes[j] * grow[j], device="cpu")
    i, j = i[~sep], j[~sep]
    if i.size == 0:
        return 0.0
    r = pos[j] - pos[i]
    b = _field_at(scene, time).field(0.5 * (pos[i] + pos[j]))
    c = np.abs(np.einsum("ij,ij->i", r, b)) / np.maximum(np.linalg.norm(r, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    along = c >= np.cos(np.radians(cone_deg))
    return 2.0 * float(along.sum()) / n
