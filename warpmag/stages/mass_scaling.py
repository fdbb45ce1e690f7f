"""Selective mass scaling (``[contact] mass_scaling``): the scaled inertias the contact stages read.

Used by the solver (which builds it and integrates with it) and by every contact stage (which
read its masses and raise its demand); it lives apart from both so neither imports the other.
"""

from __future__ import annotations

import warp as wp

from ..kernels import integrate as kint
from ..model import Model

__all__ = ["MassScaling", "contact_masses"]


class MassScaling:
    """Selective mass scaling: per-particle inertia scales for contacts stiffer than the step.

    The contact stages read ``mass_eff`` and ``inertia_eff`` (the model's mass and inertia times
    ``scale``) instead of the model's, and raise ``demand`` to the scale each particle's stiffest
    contact needs; ``kernels.integrate.integrate_rigid_scaled`` moves the particles with the
    scaled inertia and sets the next step's scale (see its module docstring). ``scale`` is saved
    in checkpoints.
    """

    def __init__(self, model: Model):
        n = model.particle_count
        dev = model.device
        self.max_scale = float(model.scene.contact.max_mass_scale)
        self.target_ratio = float(model.scene.contact.mass_scale_ratio)
        self.scale = wp.full(n, 1.0, dtype=float, device=dev)
        self.demand = wp.zeros(n, dtype=float, device=dev)
        self.mass_eff = wp.clone(model.particle_mass)
        self.inertia_eff = wp.clone(model.particle_inertia)

    def particle_arrays(self) -> dict:
        """Arrays whose first axis is the particle (permuted when the particles are sorted)."""
        return {"scale": self.scale, "demand": self.demand, "mass_eff": self.mass_eff, "inertia_eff": self.inertia_eff}

    def apply(self, model: Model):
        """Recompute the scaled mass and inertia from ``scale`` (after a restore)."""
        if model.particle_count:
            wp.launch(
                kint.apply_mass_scale,
                dim=model.particle_count,
                inputs=[model.particle_mass, model.particle_inertia, self.scale],
                outputs=[self.mass_eff, self.inertia_eff],
                device=model.device,
            )


def contact_masses(model: Model, scaling: MassScaling | None) -> list:
    """The contact kernels' (mass, inertia) and trailing (track_scale, mass_scale, scale_demand)
    arguments: the model's masses and no tracking without scaling (the two arrays are then
    placeholders the kernels never touch)."""
    if scaling is None:
        return [model.particle_mass, model.particle_inertia], [False, model.particle_mass, model.particle_mass]
    return [scaling.mass_eff, scaling.inertia_eff], [True, scaling.scale, scaling.demand]
