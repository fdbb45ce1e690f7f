"""The magnetics stage of a step: applied field, magnetization sweeps, dipole fields, forces.

Per step::

    B_ext, G_ext  <- sources at the particle centres         (one kernel, all sources)
    repeat sweeps (every ``update_every`` steps):
        B_dip, G_dip <- other particles' dipoles              (near field + optional far field)
        m_i <- (1 - w) m_i + w m(H_i)                         (soft or saturated model)
    B_dip, G_dip  <- with the final moments
    f += G^T m, tau += m x B

A scene without dipole interactions skips the particle fields entirely; a scene without
sources or with ``physics.magnetism = false`` has no magnetics stage at all.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .kernels import fields as kfields
from .kernels import magnetic_forces as kmag
from .particles import demag_factors

__all__ = ["MagneticStage"]


class MagneticStage:
    """Magnetization and magnetic forces for a :class:`~warpmag.model.Model`."""

    name = "magnetics"

    def __init__(self, model, device_field, config):
        from .dipole import DipoleInteractions

        self.model = model
        self.field = device_field
        self.config = config
        n = model.particle_count
        dev = model.device
        self.demag = wp.array(demag_factors(model.semi_axes_np), dtype=wp.vec3, device=dev)
        self.b_ext = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.g_ext = wp.zeros(n, dtype=wp.mat33, device=dev)
        self.use_dip = bool(config.dipole) and n > 1
        self.model_kind = kmag.MODEL_SATURATED if model.scene.particles.magnetization == "saturated" else kmag.MODEL_SOFT
        if self.use_dip:
            cell = config.cell_size or 4.0 * float(model.semi_axes_np[:, 0].max())
            self.dipoles = DipoleInteractions(cell_size=cell, far_field=config.far_field, device=dev)
            if config.softening:
                r_eq = np.cbrt(np.prod(model.semi_axes_np, axis=1))  # equivalent-sphere radius
                self.dipoles.softening_radius = wp.array(r_eq, dtype=float, device=dev)
        else:
            self.dipoles = None
            self._zero3 = wp.zeros(max(n, 1), dtype=wp.vec3, device=dev)
            self._zero33 = wp.zeros(max(n, 1), dtype=wp.mat33, device=dev)
        # the dipole pass reads the particles' bounding box back to the host each call
        self.capturable = not self.use_dip
        self._calls = 0

    def _particle_fields(self, state):
        if self.dipoles is None:
            return self._zero3, self._zero33
        return self.dipoles.compute(state.particle_pos, state.particle_moment)

    def eval(self, model, state):
        n = model.particle_count
        dev = model.device
        p = model.scene.particles
        cfg = self.config
        wp.launch(
            kfields.eval_field_points,
            dim=n,
            inputs=[self.field.source_kind, self.field.source_data, self.field.source_count, state.particle_pos],
            outputs=[self.b_ext, self.g_ext],
            device=dev,
        )
        if self._calls % cfg.update_every == 0:
            sweeps = cfg.sweeps if self.use_dip else 1
            for _ in range(sweeps):
                b_dip, _ = self._particle_fields(state)
                wp.launch(
                    kmag.update_moments,
                    dim=n,
                    inputs=[
                        model.particle_axes,
                        self.demag,
                        p.saturation_magnetization,
                        p.susceptibility,
                        self.model_kind,
                        cfg.relaxation,
                        state.particle_quat,
                        self.b_ext,
                        b_dip,
                        int(self.use_dip),
                    ],
                    outputs=[state.particle_moment],
                    device=dev,
                )
        self._calls += 1
        b_dip, g_dip = self._particle_fields(state)
        wp.launch(
            kmag.apply_field_wrench,
            dim=n,
            inputs=[state.particle_moment, self.b_ext, self.g_ext, b_dip, g_dip, int(self.use_dip)],
            outputs=[state.particle_f, state.particle_tau],
            device=dev,
        )


def build_magnetic_stage(model) -> MagneticStage | None:
    """The stage for ``model``'s scene, or ``None`` when the scene has no magnetism to model."""
    scene = model.scene
    if not scene.physics.magnetism or not scene.sources or model.particle_count == 0:
        return None
    return MagneticStage(model, scene.field.to_device(model.device), scene.magnetics)


def total_moment(moments: np.ndarray) -> np.ndarray:
    """Sum of the moments in float64 [A m^2]."""
    return np.asarray(moments, dtype=np.float64).sum(axis=0)
