"""The particle-particle contact stage: hash-grid neighbours and the contact-force kernel."""

from __future__ import annotations

import warp as wp

from .kernels import contact as kcontact
from .kernels import ellipsoid as kell

__all__ = ["ContactStage", "CONTACT_METHODS"]

CONTACT_METHODS = {"descent": kell.CONTACT_METHOD_DESCENT, "perram_wertheim": kell.CONTACT_METHOD_PW, "depth": kell.CONTACT_METHOD_DEPTH}


class ContactStage:
    """Soft-particle contacts between all pairs of touching ellipsoids.

    The hash grid's cells are 2 a_max wide (a_max the largest semi-axis), so the 3x3x3 cells
    around a particle hold every particle whose bounding sphere can touch its own; the grid is
    rebuilt every step (its cost is measured in benchmarks/bench_contacts.py).
    """

    name = "contacts"
    capturable = True

    def __init__(self, model):
        self.model = model
        n = model.particle_count
        dev = model.device
        self.a_max = float(model.semi_axes_np[:, 0].max()) if n else 0.0
        self.cell = 2.0 * self.a_max
        cfg = model.scene.contact
        self.method = CONTACT_METHODS[cfg.method]
        self.grid = wp.HashGrid(128, 128, 16, device=dev)
        self.contact_count = wp.zeros(n, dtype=wp.int32, device=dev)

    def eval(self, model, state):
        n = model.particle_count
        self.grid.build(state.particle_pos, self.cell)
        cfg = model.scene.contact
        wp.launch(
            kcontact.eval_contact_ellipsoid,
            dim=n,
            inputs=[
                self.grid.id,
                self.cell,
                model.particle_axes,
                model.particle_mass,
                model.particle_inertia,
                model.material,
                self.method,
                cfg.pw_iter_max,
                cfg.newton_iter_max,
                cfg.descent_iter_max,
                state.particle_pos,
                state.particle_quat,
                state.particle_vel,
                state.particle_omega,
            ],
            outputs=[state.particle_f, state.particle_tau, self.contact_count],
            device=model.device,
        )
