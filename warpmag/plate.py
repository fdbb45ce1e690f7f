"""The plate stage: contact of every particle with the plate's top surface, and tapping."""

from __future__ import annotations

import math

import warp as wp

from .kernels import plate as kplate
from .mass_scaling import contact_masses
from .model import Model
from .state import State

__all__ = ["PlateStage"]


class PlateStage:
    """Contact of every particle with the plate's top surface, tapped when the scene says so.

    Tapping (``[tapping] amplitude > 0``) vibrates the plate vertically; the plate's phase comes
    from the state's device step counter ``state.clock``, which this stage advances once per
    step, so captured graphs replay it correctly. Without tapping neither is launched.
    """

    name = "plate"
    capturable = True
    scaling = None
    """The solver's :class:`MassScaling` (``None``: the model's masses)."""

    def __init__(self, model: Model):
        tap = model.scene.tapping
        self.tapping = tap.amplitude > 0.0
        self.omega = 2.0 * math.pi * tap.frequency

    def eval(self, model: Model, state: State):
        tap = model.scene.tapping
        masses, track = contact_masses(model, self.scaling)
        wp.launch(
            kplate.eval_plate_contact,
            dim=model.particle_count,
            inputs=[
                model.particle_axes,
                *masses,
                model.plate_z,
                model.plate_half,
                model.material,
                state.clock,
                model.scene.simulation.dt,
                tap.amplitude if self.tapping else 0.0,
                self.omega,
                tap.start,
                tap.stop,
                state.particle_pos,
                state.particle_quat,
                state.particle_vel,
                state.particle_omega,
            ],
            outputs=[state.particle_f, state.particle_tau, *track],
            device=model.device,
        )
        if self.tapping:
            wp.launch(kplate.advance_clock, dim=1, inputs=[], outputs=[state.clock], device=model.device)
