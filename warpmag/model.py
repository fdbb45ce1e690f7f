"""Model: what does not change during a run (shapes, masses, materials, plate, sources).

Built once from a :class:`~warpmag.scene.Scene` and the strewn shapes by :func:`build_model`;
per-particle data live on the simulation device as Warp arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from .kernels.contact_law import ContactMaterial
from .scene import Scene

__all__ = ["Model", "build_model", "ellipsoid_mass_properties", "contact_material"]


def ellipsoid_mass_properties(semi_axes: np.ndarray, density: float):
    """Volume [m^3], mass [kg] and body principal inertia (I_x, I_y, I_z) [kg m^2] of ellipsoids.

    V = 4/3 pi a b c, I_x = m (b^2 + c^2) / 5 and cyclic.
    """
    a, b, c = semi_axes[:, 0], semi_axes[:, 1], semi_axes[:, 2]
    vol = 4.0 / 3.0 * np.pi * a * b * c
    mass = density * vol
    inertia = np.stack([b * b + c * c, a * a + c * c, a * a + b * b], axis=1) * (mass[:, None] / 5.0)
    return vol, mass, inertia


def contact_material(scene: Scene) -> ContactMaterial:
    """The scene's contact law parameters as the device struct."""
    c = scene.contact
    m = ContactMaterial()
    m.e_star = c.youngs_modulus / (2.0 * (1.0 - c.poisson_ratio**2))
    ln_e = math.log(c.restitution)
    m.beta = ln_e / math.sqrt(ln_e * ln_e + math.pi * math.pi)
    m.mu_static = c.friction_static
    m.mu_dynamic = c.friction_dynamic
    m.v_eps = c.friction_velocity
    m.mu_rolling = c.rolling_friction
    m.dt = scene.simulation.dt
    return m


@dataclass
class Model:
    """Static simulation data. Arrays have shape (particle_count,) and live on ``device``."""

    scene: Scene
    device: wp.context.Device
    particle_count: int
    particle_axes: wp.array
    """Semi-axes (a, b, c), a >= b >= c along body x, y, z [m], dtype vec3."""
    particle_volume: wp.array
    """Volume [m^3], dtype float32."""
    particle_mass: wp.array
    """Mass [kg], dtype float32."""
    particle_inv_mass: wp.array
    """1 / mass [1/kg], dtype float32."""
    particle_inertia: wp.array
    """Body principal moments of inertia (I_x, I_y, I_z) [kg m^2], dtype vec3."""
    semi_axes_np: np.ndarray
    """Host copy of the semi-axes, float64 (N, 3)."""
    gravity: wp.vec3
    """Gravitational acceleration [m/s^2] (zero when physics.gravity is off)."""
    plate_z: float
    """Height of the plate's top surface [m]."""
    plate_half: wp.vec2
    """Half extents of the plate in x and y [m]."""
    material: ContactMaterial
    """Contact law parameters."""
    max_semi_axis: float = 0.0
    """The largest semi-axis of the run's particles [m]: it sizes the contact cells, the
    near-field cells and the far-field lattice's height. Resolved once, by :func:`build_model`;
    a distributed run's rank holds a subset of the particles and passes the whole run's value,
    so that every rank cuts space into the same cells as a single-rank run."""
    run_particle_count: int = 0
    """The run's particle count (``particle_count`` but on a distributed run's rank): which
    stages a step has depends on it (no particle-particle forces for a single particle), so
    every rank builds the stages of the whole run."""


def build_model(scene: Scene, semi_axes: np.ndarray, device, max_semi_axis: float | None = None, run_particle_count: int | None = None) -> Model:
    """Build the :class:`Model` for ``scene`` with the given per-particle semi-axes (N, 3).

    ``max_semi_axis``: the run's largest semi-axis [m] when these particles are part of a larger
    run (a distributed run's rank); default: the largest of ``semi_axes`` (0 without particles).
    ``run_particle_count``: that run's particle count; default: these particles' count.
    """
    device = wp.get_device(device)
    n = len(semi_axes)
    if max_semi_axis is None:
        max_semi_axis = float(np.max(np.asarray(semi_axes)[:, 0])) if n else 0.0
    vol, mass, inertia = ellipsoid_mass_properties(semi_axes, scene.particles.density)
    g = scene.simulation.gravity if scene.physics.gravity else (0.0, 0.0, 0.0)
    return Model(
        scene=scene,
        device=device,
        particle_count=n,
        particle_axes=wp.array(semi_axes, dtype=wp.vec3, device=device),
        particle_volume=wp.array(vol, dtype=wp.float32, device=device),
        particle_mass=wp.array(mass, dtype=wp.float32, device=device),
        particle_inv_mass=wp.array(1.0 / mass if n else mass, dtype=wp.float32, device=device),
        particle_inertia=wp.array(inertia, dtype=wp.vec3, device=device),
        semi_axes_np=np.asarray(semi_axes, dtype=np.float64),
        gravity=wp.vec3(*g),
        plate_z=float(scene.plate.z),
        plate_half=wp.vec2(scene.plate.size[0] / 2, scene.plate.size[1] / 2),
        material=contact_material(scene),
        max_semi_axis=float(max_semi_axis),
        run_particle_count=int(n if run_particle_count is None else run_particle_count),
    )
