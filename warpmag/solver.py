"""The time step: one kernel launch per enabled physics stage, in a fixed order.

``SolverSoftDEM.step(state, control)`` reads as a table of contents::

    clear_wrench            f = tau = 0
    stage.eval(...)         each enabled force stage adds its forces and torques, in the order
                            of warpmag.stages.STAGES:
                              magnetics   (keyframed sources set to the step's time; magnetize;
                                           field torque m x B and force grad(m.B))
                              contacts    (particle-particle)
                              colliders   (static capsules, cylinders, boxes; wires as capsules)
                              plate       (ellipsoid-plane contact, tapping)
    integrate_rigid         v, x, omega, q (quaternion renormalised)
    advance_clock           state.clock += 1 (only when something depends on time: tapping, keyframes)

The :class:`~warpmag.control.Control` (default: the solver's own, made from the scene) holds
what changes during the run: the applied field and its keyframes.

With ``[contact] mass_scaling`` the integrator is ``integrate_rigid_scaled`` and the contact
stages read the scaled masses (:class:`MassScaling`); without it neither is built.

A stage that a scene switches off is not built, so it costs nothing. Each stage gathers its own
particle's forces (thread i writes only particle i), so a run repeats bit for bit on one device.
On CUDA, ``advance`` captures a block of steps into a graph once and replays it.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .control import Control
from .kernels import integrate as kint
from .stages.mass_scaling import MassScaling, contact_masses  # noqa: F401  (re-exported: imported from here too)
from .model import Model
from .stages.plate import PlateStage  # noqa: F401  (re-exported)
from .stages import Stage, build_stages
from .state import State

__all__ = ["SolverSoftDEM", "PlateStage", "MassScaling", "contact_masses"]


class SolverSoftDEM:
    """Soft-particle molecular dynamics of rigid ellipsoids with a fixed time step ``dt`` [s].

    Args:
        model: the model.
        dt: time step [s].
        stages: the force stages (default: ``warpmag.stages.build_stages``, the scene's).
        control: the run's :class:`~warpmag.control.Control` (default: made from the scene,
            with ``dt``); :meth:`step` reads it unless given another.
    """

    def __init__(self, model: Model, dt: float, stages: list[Stage] | None = None, control: Control | None = None):
        self.model = model
        self.dt = float(dt)
        self.control = Control.from_model(model, self.dt) if control is None else control
        sim = model.scene.simulation
        drag = model.scene.physics.drag
        # per-step velocity factors exp(-rate dt)
        self.linear_damping = math.exp(-sim.linear_drag * self.dt) if drag else 1.0
        self.angular_damping = math.exp(-sim.angular_drag * self.dt) if drag else 1.0
        # the scaled integrator divides the drag rates by each particle's scale: rate x dt
        self.linear_rate_dt = sim.linear_drag * self.dt if drag else 0.0
        self.angular_rate_dt = sim.angular_drag * self.dt if drag else 0.0
        self.scaling = MassScaling(model) if model.scene.contact.mass_scaling and model.particle_count else None
        if stages is None:
            stages = build_stages(model, self.control)
        self.stages = stages
        self.uses_clock = any(getattr(s, "uses_clock", False) for s in stages)
        """Whether a stage reads ``state.clock`` (the control's keyframes are checked per step)."""
        for stage in stages:
            if hasattr(stage, "scaling"):
                stage.scaling = self.scaling
        self._graph = None
        self._graph_steps = 0
        self._sized = False
        self.sort_every = int(model.scene.simulation.sort_every)
        self._order = None
        self._sorted_at = -1

    def particle_order(self, state: State):
        """The :class:`~warpmag.reorder.ParticleOrder` that sorts ``state``'s particles (made on first use)."""
        if self._order is None or self._order.state is not state:
            from .reorder import ParticleOrder

            a_max = self.model.max_semi_axis
            holders = list(self.stages) + ([self.scaling] if self.scaling is not None else [])
            self._order = ParticleOrder(self.model, state, holders, 2.0 * a_max)
        return self._order

    def persistent_arrays(self, state: State | None = None) -> dict[str, np.ndarray]:
        """Host copies of the stages' own state (``"stage/name"`` -> array) for checkpoints, in
        memory order; with ``state`` and particles out of id order also ``solver/particle_order``
        (the id at each memory index), which :meth:`restore_order` applies on resume."""
        out = {}
        if state is not None:
            ids = state.particle_id.numpy()
            if not np.array_equal(ids, np.arange(len(ids))):
                out["solver/particle_order"] = ids.copy()
        for stage in self.stages:
            for key, arr in getattr(stage, "persistent_arrays", dict)().items():
                out[f"{stage.name}/{key}"] = arr.numpy().copy()
        if self.scaling is not None:
            out["solver/mass_scale"] = self.scaling.scale.numpy().copy()
        return out

    def restore_order(self, state: State, arrays: dict[str, np.ndarray]):
        """Put ``state`` (assigned in id order) and everything per particle into the memory
        order a checkpoint was written in (its ``solver/particle_order``; none: id order).
        Call before :meth:`restore_persistent`, whose arrays are in that memory order."""
        ids = arrays.get("solver/particle_order")
        if ids is not None:
            self.particle_order(state).permute(np.asarray(ids))
            self._graph = None

    def restore_persistent(self, arrays: dict[str, np.ndarray]):
        """Load what :meth:`persistent_arrays` saved (a missing entry keeps the fresh state)."""
        for stage in self.stages:
            for key, arr in getattr(stage, "persistent_arrays", dict)().items():
                src = arrays.get(f"{stage.name}/{key}")
                if src is not None:
                    expected = tuple(arr.shape) + tuple(getattr(arr.dtype, "_shape_", ()))  # vector dtypes add a dimension
                    if tuple(src.shape) != expected:
                        raise ValueError(f"checkpoint: {stage.name}/{key} has shape {src.shape}, expected {expected}")
                    arr.assign(wp.array(src, dtype=arr.dtype, device=arr.device))
        src = arrays.get("solver/mass_scale")
        if self.scaling is not None and src is not None:
            if tuple(src.shape) != tuple(self.scaling.scale.shape):
                raise ValueError(f"checkpoint: solver/mass_scale has shape {src.shape}, expected {tuple(self.scaling.scale.shape)}")
            self.scaling.scale.assign(wp.array(src, dtype=float, device=self.scaling.scale.device))
            self.scaling.apply(self.model)

    def step(self, state: State, control: Control | None = None):
        """Advance ``state`` by one time step (launches only; no host synchronisation).

        ``control``: what changes during the run (default: the solver's :attr:`control`); the
        step's time is ``state.clock * dt``, on the device."""
        model = self.model
        control = self.control if control is None else control
        n = model.particle_count
        if n:
            wp.launch(kint.clear_wrench, dim=n, inputs=[], outputs=[state.particle_f, state.particle_tau], device=model.device)
            for stage in self.stages:
                stage.eval(model, state, control)
            if self.scaling is not None:
                sc = self.scaling
                wp.launch(
                    kint.integrate_rigid_scaled,
                    dim=n,
                    inputs=[
                        model.particle_mass,
                        model.particle_inertia,
                        model.gravity,
                        self.linear_rate_dt,
                        self.angular_rate_dt,
                        self.dt,
                        sc.max_scale,
                        sc.target_ratio,
                        state.particle_f,
                        state.particle_tau,
                    ],
                    outputs=[state.particle_pos, state.particle_quat, state.particle_vel, state.particle_omega, sc.scale, sc.demand, sc.mass_eff, sc.inertia_eff],
                    device=model.device,
                )
            else:
                wp.launch(
                    kint.integrate_rigid,
                    dim=n,
                    inputs=[
                        model.particle_inv_mass,
                        model.particle_inertia,
                        model.gravity,
                        self.linear_damping,
                        self.angular_damping,
                        self.dt,
                        state.particle_f,
                        state.particle_tau,
                    ],
                    outputs=[state.particle_pos, state.particle_quat, state.particle_vel, state.particle_omega],
                    device=model.device,
                )
            if self.uses_clock or control.time_dependent:
                wp.launch(kint.advance_clock, dim=1, inputs=[], outputs=[state.clock], device=model.device)
        state.step += 1
        state.time = state.step * self.dt

    def check_capacity(self, state: State | None = None) -> bool:
        """Grow the stages' fixed-capacity lists that overflowed since the last check (a host
        synchronisation: one small read per stage). With ``state`` (before the first step) the
        lists are first sized to that state's needs. Returns True when a list was reallocated;
        a captured graph is then dropped and captured again on the next block."""
        grew = False
        for stage in self.stages:
            grow = getattr(stage, "grow_if_needed", None)
            if grow is not None and grow(self.model, state):
                grew = True
        if grew:
            self._graph = None
        return grew

    def advance(self, state: State, steps: int, graph_steps: int = 10):
        """Advance ``state`` by ``steps`` steps; on CUDA, in captured graphs of ``graph_steps`` steps.

        Before the first step the stages' lists are sized to the state; at the start of every
        later call, lists that overflowed in the previous call are grown (see
        :meth:`check_capacity`), so a pile denser than the defaults loses contacts for at most
        one block of steps, and nothing is ever written past a list's end.
        """
        if self.sort_every > 0 and self.model.particle_count > 1:
            # sort before every step whose index is a multiple of sort_every, however the
            # steps are split into calls and graphs (a resumed run sorts where the first did)
            while steps > 0:
                if state.step % self.sort_every == 0 and self._sorted_at != state.step:
                    self.particle_order(state).sort()
                    self._sorted_at = state.step
                chunk = min(steps, self.sort_every - state.step % self.sort_every)
                self._advance(state, chunk, graph_steps)
                steps -= chunk
            return
        self._advance(state, steps, graph_steps)

    def _advance(self, state: State, steps: int, graph_steps: int):
        device = self.model.device
        if self.model.particle_count:
            self.check_capacity(state if not self._sized else None)
            self._sized = True
        use_graph = device.is_cuda and self.model.particle_count > 0 and all(getattr(s, "capturable", True) for s in self.stages)
        if not use_graph:
            for _ in range(steps):
                self.step(state)
            return
        if self._graph is None and steps > graph_steps:
            # one step outside any capture first: every stage's buffers (hash grids, sort and
            # scan temporaries) are then allocated at their size before a graph records them
            self.step(state)
            steps -= 1
        full, rest = divmod(steps, graph_steps)
        if full:
            if self._graph is None or self._graph_steps != graph_steps or self._graph_state is not state:
                step0 = state.step
                with wp.ScopedCapture(device=device) as cap:
                    for _ in range(graph_steps):
                        self.step(state)
                state.step = step0  # the capture only recorded the launches
                self._graph, self._graph_steps, self._graph_state = cap.graph, graph_steps, state
            for _ in range(full):
                wp.capture_launch(self._graph)
            state.step += full * graph_steps
            state.time = state.step * self.dt
        for _ in range(rest):
            self.step(state)
