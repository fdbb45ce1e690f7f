"""The static colliders' stage: capsules, cylinders and boxes (and the scene's wires as capsules)
against every particle, one thread per particle."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import colliders as kcol
from ..rotation import quat_z_to as _quat_z_to
from .mass_scaling import contact_masses

__all__ = ["ColliderStage", "collider_arrays", "build_collider_stage"]


def collider_arrays(scene) -> dict[str, np.ndarray]:
    """The scene's static colliders (and its wires, when ``physics.wire_colliders``) as flat arrays.

    Returns:
        dict with ``kind`` (int32 (K,): COLLIDER_CAPSULE / CYLINDER / BOX), ``center`` (K, 3) [m],
        ``quat`` (K, 4) (x, y, z, w) body to world, ``size`` (K, 3) [m] (capsule: half-length,
        radius, 0 along body z; cylinder: half-height, radius, 0 along body z; box: half extents).
        K = 0 when the scene has none.
    """
    kinds, centers, quats, sizes = [], [], [], []

    def capsule(start, end, radius):
        p0, p1 = np.asarray(start, float), np.asarray(end, float)
        kinds.append(int(kcol.COLLIDER_CAPSULE))
        centers.append(0.5 * (p0 + p1))
        quats.append(_quat_z_to(p1 - p0))
        sizes.append([0.5 * np.linalg.norm(p1 - p0), radius, 0.0])

    for c in scene.colliders:
        if c.type == "capsule":
            capsule(c.start, c.end, c.radius)
        elif c.type == "cylinder":
            kinds.append(int(kcol.COLLIDER_CYLINDER))
            centers.append(np.asarray(c.center, float))
            quats.append(_quat_z_to(np.asarray(c.axis, float)))
            sizes.append([0.5 * c.height, c.radius, 0.0])
        else:
            kinds.append(int(kcol.COLLIDER_BOX))
            centers.append(np.asarray(c.center, float))
            q = np.array([0.0, 0.0, 0.0, 1.0]) if c.rotation is None else np.asarray(c.rotation, float)
            quats.append(q / np.linalg.norm(q))
            sizes.append(0.5 * np.asarray(c.dimensions, float))
    if scene.physics.wire_colliders:
        for s in scene.sources:
            if s.type == "wire":
                capsule(s.start, s.end, s.radius)
    k = len(kinds)
    return {
        "kind": np.asarray(kinds, dtype=np.int32).reshape(k),
        "center": np.asarray(centers, dtype=np.float64).reshape(k, 3),
        "quat": np.asarray(quats, dtype=np.float64).reshape(k, 4),
        "size": np.asarray(sizes, dtype=np.float64).reshape(k, 3),
    }


class ColliderStage:
    """Contacts of every particle with the scene's static colliders (capsules, cylinders, boxes).

    One thread per particle loops over the K colliders (a bounding-sphere test first) and adds
    the contact law's force and torque: deterministic, no atomics. Built only when K > 0 (see
    :func:`build_collider_stage`), so a scene without colliders pays nothing.

    Attributes:
        collider_count: K.
        contact_count: collider contacts per particle after the last ``eval``, int32 (N,).
    """

    name = "colliders"
    capturable = True
    uses_clock = False
    scaling = None
    """The solver's ``MassScaling`` (``None``: the model's masses)."""

    def __init__(self, model, arrays: dict[str, np.ndarray]):
        dev = model.device
        self.collider_count = int(len(arrays["kind"]))
        self.kind = wp.array(arrays["kind"], dtype=wp.int32, device=dev)
        self.center = wp.array(arrays["center"], dtype=wp.vec3, device=dev)
        self.quat = wp.array(arrays["quat"], dtype=wp.quat, device=dev)
        self.size = wp.array(arrays["size"], dtype=wp.vec3, device=dev)
        self.contact_count = wp.zeros(model.particle_count, dtype=wp.int32, device=dev)

    def persistent_arrays(self) -> dict[str, wp.array]:
        """None: the colliders keep no state from step to step."""
        return {}

    def particle_arrays(self) -> dict[str, wp.array]:
        """Arrays whose first axis is the particle (permuted when the particles are sorted)."""
        return {"contact_count": self.contact_count}

    def particle_index_arrays(self) -> dict[str, wp.array]:
        """None: no lists of particle indices."""
        return {}

    def eval(self, model, state, control=None):
        masses, track = contact_masses(model, self.scaling)
        wp.launch(
            kcol.eval_collider_contact,
            dim=model.particle_count,
            inputs=[
                self.collider_count,
                self.kind,
                self.center,
                self.quat,
                self.size,
                model.particle_axes,
                *masses,
                model.material,
                state.particle_pos,
                state.particle_quat,
                state.particle_vel,
                state.particle_omega,
            ],
            outputs=[state.particle_f, state.particle_tau, self.contact_count, *track],
            device=model.device,
        )


def build_collider_stage(model, control=None) -> ColliderStage | None:
    """The collider stage of ``model``'s scene, or ``None`` when it has no colliders (and no wire
    colliders) or no particles."""
    arrays = collider_arrays(model.scene)
    if len(arrays["kind"]) == 0 or model.particle_count == 0:
        return None
    return ColliderStage(model, arrays)
