"""The plate stage: contact of every particle with the plate's top surface, and tapping."""

from __future__ import annotations

import math

import warp as wp

from ..kernels import plate as kplate
from .mass_scaling import contact_masses
from ..model import Model
from ..state import State

__all__ = ["PlateStage", "build_plate_stage"]


class PlateStage:
    """Contact of every particle with the plate's top surface, tapped when the scene says so.

    Tapping (``[tapping] amplitude > 0``) vibrates the plate vertically; the plate's phase comes
    from the state's device step counter ``state.clock`` (advanced once per step by the solver
    when a stage ``uses_clock``, as this one does with tapping), so captured graphs replay it
    correctly. The scene's tapping and time step are read once, here.
    """

    name = "plate"
    capturable = True
    scaling = None
    """The solver's :class:`MassScaling` (``None``: the model's masses)."""

    def __init__(self, model: Model):
        tap = model.scene.tapping
        self.tapping = tap.amplitude > 0.0
        self.uses_clock = self.tapping
        self.omega = 2.0 * math.pi * tap.frequency
        self.amplitude = float(tap.amplitude) if self.tapping else 0.0
        self.start = float(tap.start)
        self.stop = float(tap.stop)
        self.dt = float(model.scene.simulation.dt)

    def persistent_arrays(self) -> dict:
        """None: the plate's motion is a function of the step."""
        return {}

    def particle_arrays(self) -> dict:
        """None."""
        return {}

    def particle_index_arrays(self) -> dict:
        """None."""
        return {}

    def eval(self, model: Model, state: State, control=None):
        """Add the plate's contact forces and torques (``control`` is not read)."""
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
                self.dt,
                self.amplitude,
                self.omega,
                self.start,
                self.stop,
                state.particle_pos,
                state.particle_quat,
                state.particle_vel,
                state.particle_omega,
            ],
            outputs=[state.particle_f, state.particle_tau, *track],
            device=model.device,
        )


def build_plate_stage(model: Model, control=None) -> PlateStage | None:
    """The plate stage, or ``None`` when the scene switches the plate off."""
    return PlateStage(model) if model.scene.physics.plate else None
