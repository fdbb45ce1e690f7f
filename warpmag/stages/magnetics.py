"""The magnetics stage of a step: applied field, magnetization sweeps, dipole fields, forces.

Per step::

    sources       <- keyframes at t = clock dt                (one kernel; only with keyframes)
    B_ext, G_ext  <- sources at the particle centres         (one kernel, all sources)
    repeat sweeps (every ``update_every`` steps):
        B_dip, G_dip <- other particles' dipoles              (near field + optional far field;
                                                               the far part fresh every ``far_every`` steps)
        m_i <- (1 - w) m_i + w m(H_i)                         (soft or saturated model)
    B_dip, G_dip  <- with the final moments
    f += G^T m, tau += m x B

A scene without dipole interactions skips the particle fields entirely; a scene without
sources or with ``physics.magnetism = false`` has no magnetics stage at all.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import magnetic_forces as kmag
from ..particles import demag_factors

__all__ = ["MagneticStage", "build_magnetic_stage", "magnetic_domain"]


class MagneticStage:
    """Magnetization and magnetic forces for a :class:`~warpmag.model.Model`.

    Args:
        model: The model (particles, plate, scene).
        control: The run's :class:`~warpmag.control.Control` (its applied field), the one
            ``eval`` reads when it is given none.
        config: The scene's ``[magnetics]`` section (read here, at build time, not in ``eval``).

    Attributes:
        capturable: True when ``eval`` launches kernels only (no host read or copy), so the
            solver may capture it in a CUDA graph: with dipoles off, or with the near field and
            any far field on the fixed plate domain and ``update_every = 1`` (a graph would
            freeze the update pattern of its captured steps); the ``"fft"`` far field runs on the
            device (``warpmag.lattice_fft``). ``far_every`` keeps it: the far field's
            every-k-steps pattern is counted on the device (one ``bind`` per step).
        dipoles: The :class:`~warpmag.dipole.DipoleInteractions` (``None`` without dipoles).
        domain: ``(lo, hi)`` [m] of the fixed far-field lattice (see :func:`magnetic_domain`).
    """

    name = "magnetics"
    uses_clock = False
    """The applied field's time dependence is the control's (``Control.time_dependent``)."""

    def __init__(self, model, control, config):
        from ..dipole import DipoleInteractions

        self.model = model
        self.control = control
        self.config = config
        p = model.scene.particles
        self.saturation_magnetization = float(p.saturation_magnetization)
        self.susceptibility = float(p.susceptibility)
        self.relaxation = float(config.relaxation)
        self.sweeps = int(config.sweeps)
        self.update_every = int(config.update_every)
        n = model.particle_count
        dev = model.device
        axes = model.semi_axes_np
        self.demag = wp.array(demag_factors(axes), dtype=wp.vec3, device=dev)
        self.b_ext = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.g_ext = wp.zeros(n, dtype=wp.mat33, device=dev)
        r_eq = np.cbrt(np.prod(axes, axis=1)) if n else np.zeros(0)  # equivalent-sphere radius [m]
        self.radius = wp.array(r_eq, dtype=float, device=dev)
        self._rate_sq = wp.zeros(n, dtype=float, device=dev)
        # the orientation each stored moment was set at (zero: not yet set; update_moments)
        self.moment_quat = wp.zeros(n, dtype=wp.quat, device=dev)
        self.use_dip = bool(config.dipole) and model.run_particle_count > 1
        self.model_kind = kmag.MODEL_SATURATED if p.magnetization == "saturated" else kmag.MODEL_SOFT
        self.domain = None
        if self.use_dip:
            # default: 4 largest semi-axes for the 3x3x3 block, and cells that keep the block's
            # extent (2 k + 1) h the same for a wider one
            cell = config.cell_size or 4.0 * model.max_semi_axis * 3.0 / (2 * config.near_block + 1)
            self.domain = magnetic_domain(model, cell)
            self.dipoles = DipoleInteractions(
                cell_size=cell,
                far_field=config.far_field,
                far_order=config.far_order,
                far_every=config.far_every,
                near_block=config.near_block,
                device=dev,
                domain=self.domain,
            )
            self.charges = config.close_range == "charges"
            if self.charges:
                self.offsets = wp.zeros(n, dtype=wp.vec3, device=dev)
                self.dipoles.charge_offsets = self.offsets
                # charges smeared over CHARGE_SMEAR x the minor semi-axis (kernels/dipole_charges.py)
                from ..kernels import dipole_charges as kdc

                rho = float(kdc.CHARGE_SMEAR) * model.semi_axes_np.min(axis=1)
                self.smear = wp.array(rho.astype(np.float32), dtype=float, device=dev)
                self.dipoles.charge_smear = self.smear
            elif config.softening:
                self.dipoles.softening_radius = self.radius
            self.dipoles.reserve(n)
            self._b_dip, self._g_dip = self.dipoles._field, self.dipoles._grad
        else:
            self.dipoles = None
            self.charges = False
            self._b_dip = wp.zeros(max(n, 1), dtype=wp.vec3, device=dev)
            self._g_dip = wp.zeros(max(n, 1), dtype=wp.mat33, device=dev)
        self.capturable = (not self.use_dip) or (self.dipoles.capturable and config.update_every == 1)
        self._calls = 0

    @property
    def field(self):
        """The applied field of the stage's own control (``DeviceField``)."""
        return self.control.field

    def _sweep(self, model, state, b_dip):
        wp.launch(
            kmag.update_moments,
            dim=model.particle_count,
            inputs=[
                model.particle_axes,
                self.demag,
                self.saturation_magnetization,
                self.susceptibility,
                self.model_kind,
                self.relaxation,
                state.particle_quat,
                self.b_ext,
                b_dip,
                int(self.use_dip),
            ],
            outputs=[state.particle_moment, self.moment_quat],
            device=model.device,
        )

    def persistent_arrays(self) -> dict:
        """State a resumed run needs to repeat bit for bit: the orientations the moments were set
        at (``moment_quat``) and, with ``far_every > 1``, the far field's device clock and the
        cache of its last recomputation (``DipoleInteractions``)."""
        out = {"moment_quat": self.moment_quat}
        if self.dipoles is not None:
            out.update(self.dipoles.persistent_arrays())
        return out

    def particle_arrays(self) -> dict:
        """Arrays whose first axis is the particle and that outlive a step (permuted when the
        particles are sorted); the rest (applied field, offsets, dipole fields) are recomputed
        from the state before each use."""
        out = {"demag": self.demag, "radius": self.radius, "moment_quat": self.moment_quat}
        if self.charges:
            out["smear"] = self.smear
        if self.dipoles is not None:
            out.update(self.dipoles.particle_arrays())
        return out

    def particle_index_arrays(self) -> dict:
        """None: the stage keeps no lists of particle indices."""
        return {}

    def eval(self, model, state, control=None):
        """Add the magnetic forces and torques to ``state.particle_f`` / ``particle_tau``.

        ``control`` (default: the stage's own) gives the applied field; its keyframed sources
        are first set to the step on ``state.clock`` (``Control.apply_field``; nothing for a
        static field). Updates ``state.particle_moment`` (``sweeps`` Jacobi sweeps every
        ``update_every`` calls). Launches only: the hash grid and cell sort are built once per
        call, on the step's positions, and reused by every sweep.
        """
        n = model.particle_count
        dev = model.device
        control = self.control if control is None else control
        field = control.field
        control.apply_field(state.clock)
        wp.launch(
            field.kernel,
            dim=n,
            inputs=[field.source_kind, field.source_data, field.source_count, state.particle_pos],
            outputs=[self.b_ext, self.g_ext],
            device=dev,
        )
        if self.use_dip:
            self.dipoles.bind(state.particle_pos)
        if self._calls % self.update_every == 0:
            for _ in range(self.sweeps if self.use_dip else 1):
                if self.charges:
                    self._update_offsets(model, state)
                b_dip = self.dipoles.evaluate(state.particle_moment, want_grad=False)[0] if self.use_dip else self._b_dip
                self._sweep(model, state, b_dip)
        self._calls += 1
        if self.charges:
            self._update_offsets(model, state)
            self._charge_wrench(model, state)
            return
        if self.use_dip:
            self._b_dip, self._g_dip = self.dipoles.evaluate(state.particle_moment, want_grad=True)
        wp.launch(
            kmag.apply_field_wrench,
            dim=n,
            inputs=[state.particle_moment, self.b_ext, self.g_ext, self._b_dip, self._g_dip, int(self.use_dip)],
            outputs=[state.particle_f, state.particle_tau],
            device=dev,
        )

    def _update_offsets(self, model, state):
        from ..kernels import dipole_charges as kdc

        wp.launch(
            kdc.compute_charge_offsets,
            dim=model.particle_count,
            inputs=[model.particle_axes, state.particle_quat, state.particle_moment],
            outputs=[self.offsets],
            device=model.device,
        )

    def _charge_wrench(self, model, state):
        """Near pairs by the charge model, external and far field on the centred moment."""
        from ..kernels import near_field as knf

        d = self.dipoles
        use_far = d.far_field != "none"
        if use_far:
            self._b_dip, self._g_dip = d.evaluate(state.particle_moment, want_grad=True)
        else:
            self._b_dip, self._g_dip = d._near_field, d._near_grad
        p = d.evaluator_params(
            knf.ChargeWrenchParams,
            moment=state.particle_moment,
            offset=self.offsets,
            smear=self.smear,
            field_ext=self.b_ext,
            grad_ext=self.g_ext,
            field_all=self._b_dip,
            grad_all=self._g_dip,
            field_near=d._near_field,
            grad_near=d._near_grad,
            use_far=int(use_far),
            particle_f=state.particle_f,
            particle_tau=state.particle_tau,
        )
        wp.launch(
            knf.near_field_charge_wrench,
            dim=model.particle_count,
            inputs=[d._grid.id, d.query_radius, d._inv_h, d.near_block, knf.NEAR_RULE_BLOCK, 0.0, state.particle_pos, p],
            device=model.device,
        )

    def stable_time_step(self, model, state) -> float:
        """Estimate of the largest stable time step [s] of the magnetic forces of the last ``eval``.

        1 / max_i w_i with w_i^2 = max(|m||B| / I_min, |m||G|_F / (M R)) per particle
        (``kernels.magnetic_forces.compute_magnetic_rates``): half the symplectic limit w dt < 2.
        Reads one array back to the host, so call it between steps (e.g. once per frame), not
        inside a captured graph. ``inf`` when no particle feels a field.
        """
        n = model.particle_count
        if n == 0:
            return float("inf")
        wp.launch(
            kmag.compute_magnetic_rates,
            dim=n,
            inputs=[
                model.particle_mass,
                model.particle_inertia,
                self.radius,
                state.particle_moment,
                self.b_ext,
                self.g_ext,
                self._b_dip,
                self._g_dip,
                int(self.use_dip),
            ],
            outputs=[self._rate_sq],
            device=model.device,
        )
        w2 = float(np.max(self._rate_sq.numpy()))
        return 1.0 / np.sqrt(w2) if w2 > 0.0 else float("inf")


def magnetic_domain(model, cell_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Fixed box [m] of the far-field lattice: the plate's extent, and a height bound above it.

    x, y: the plate, [-size/2, size/2]; z: one cell below the plate's top surface up to the top
    of the strewing range plus two largest semi-axes and one cell (filings settle on the plate;
    a pile higher than that, or a particle off the plate, keeps its exact near field and is left
    out of the far field). Returns ``(lo, hi)``.
    """
    scene = model.scene
    a_max = model.max_semi_axis
    hx, hy = (0.5 * float(s) for s in scene.plate.size)
    z0 = float(scene.plate.z)
    top = z0 + float(scene.strew.height[1]) + 2.0 * a_max + cell_size
    return np.array([-hx, -hy, z0 - cell_size]), np.array([hx, hy, top])


def build_magnetic_stage(model, control=None) -> MagneticStage | None:
    """The stage for ``model``'s scene, or ``None`` when the scene has no magnetism to model.

    ``control``: the run's :class:`~warpmag.control.Control` (default: one made from the scene,
    with its time step)."""
    scene = model.scene
    if not scene.physics.magnetism or not scene.sources or model.particle_count == 0:
        return None
    if control is None:
        from ..control import Control

        control = Control.from_model(model, scene.simulation.dt)
    return MagneticStage(model, control, scene.magnetics)
