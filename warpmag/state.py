"""State: what changes every step, as Warp arrays on the simulation device.

Shapes are (particle_count,). Orientation quaternions are (x, y, z, w), body to world.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import warp as wp

__all__ = ["State", "Snapshot"]

STATE_DEPRECATION = "Simulation.state is the device State since 0.2; use Simulation.snapshot() for numpy copies"

_SNAPSHOT_ONLY = frozenset(("positions", "orientations", "velocities", "angular_velocities", "moments", "semi_axes", "stage_arrays"))
"""The :class:`Snapshot` fields a :class:`State` lacks (``step`` and ``time`` are on both)."""


@dataclass
class Snapshot:
    """Numpy copies of a state at one step (what writers and users read)."""

    step: int
    time: float
    positions: np.ndarray
    """Centres [m], (N, 3)."""
    orientations: np.ndarray
    """Quaternions (x, y, z, w), body to world, (N, 4)."""
    velocities: np.ndarray
    """Linear velocities [m/s], (N, 3)."""
    angular_velocities: np.ndarray
    """World-frame angular velocities [rad/s], (N, 3)."""
    moments: np.ndarray
    """Magnetic moments [A m^2], (N, 3)."""
    semi_axes: np.ndarray
    """Semi-axes (a, b, c) [m], (N, 3)."""
    stage_arrays: dict = field(default_factory=dict)
    """The solver stages' own state (``"stage/name"`` -> array), filled only for checkpoints."""


class State:
    """Time-varying per-particle arrays, plus the step counter and time."""

    def __init__(self, particle_count: int, device):
        self.device = wp.get_device(device)
        n = particle_count
        self.particle_count = n
        z3 = lambda: wp.zeros(n, dtype=wp.vec3, device=self.device)  # noqa: E731
        self.particle_pos = z3()
        """Centre positions [m], dtype vec3."""
        self.particle_quat = wp.zeros(n, dtype=wp.quat, device=self.device)
        """Orientations (x, y, z, w), body to world, dtype quat."""
        self.particle_vel = z3()
        """Linear velocities [m/s], dtype vec3."""
        self.particle_omega = z3()
        """World-frame angular velocities [rad/s], dtype vec3."""
        self.particle_moment = z3()
        """Magnetic moments [A m^2], dtype vec3."""
        self.particle_f = z3()
        """Force accumulator [N], dtype vec3."""
        self.particle_tau = z3()
        """Torque accumulator about the centre [N m], dtype vec3."""
        self.particle_id = wp.array(np.arange(n, dtype=np.int32), dtype=wp.int32, device=self.device)
        """Each particle's id (its index in frames and checkpoints), int32: the memory order
        changes when the particles are sorted (``warpmag.reorder``), the ids travel with them."""
        self.clock = wp.zeros(1, dtype=wp.int32, device=self.device)
        """The step counter on the device, for time-dependent kernels inside captured graphs."""
        self.step = 0
        self.time = 0.0
        self._snapshot_source = None
        """Until 0.3: a weak reference to the owning simulation's ``snapshot`` method, which
        answers the deprecated ``Snapshot`` names (``state.positions``, ...); set by
        ``Simulation.state``."""

    def __getattr__(self, name):
        # reached only for names a State lacks: the Snapshot fields that Simulation.state had
        # before it became the device state, answered from the owner's snapshot with a warning
        if name in _SNAPSHOT_ONLY:
            source = self.__dict__.get("_snapshot_source")
            snapshot = source() if source is not None else None
            if snapshot is not None:
                warnings.warn(STATE_DEPRECATION, DeprecationWarning, stacklevel=2)
                return getattr(snapshot(), name)
        raise AttributeError(f"'{type(self).__name__}' object has no attribute '{name}'")

    def set_step(self, step: int, dt: float):
        """Set the host and device step counters (a new or resumed run)."""
        self.step = int(step)
        self.time = self.step * dt
        self.clock.assign(wp.array([self.step], dtype=wp.int32, device=self.device))

    def assign(self, positions, orientations, velocities=None, angular_velocities=None, moments=None):
        """Copy host arrays into the state (missing ones are zeroed)."""
        n = self.particle_count

        def put(dst, src, k):
            a = np.zeros((n, k)) if src is None else np.asarray(src, dtype=np.float64).reshape(n, k)
            dst.assign(wp.array(a, dtype=dst.dtype, device=self.device))

        put(self.particle_pos, positions, 3)
        put(self.particle_quat, orientations, 4)
        put(self.particle_vel, velocities, 3)
        put(self.particle_omega, angular_velocities, 3)
        put(self.particle_moment, moments, 3)
        self.particle_id.assign(np.arange(n, dtype=np.int32))

    def in_id_order(self, a: np.ndarray, ids: np.ndarray | None = None) -> np.ndarray:
        """A host copy of a per-particle array in memory order, rearranged into id order."""
        ids = self.particle_id.numpy() if ids is None else ids
        if np.array_equal(ids, np.arange(len(ids))):
            return a.copy()
        out = np.empty_like(a)
        out[ids] = a
        return out

    def snapshot(self, semi_axes: np.ndarray) -> Snapshot:
        """Numpy copies of the state in particle-id order (one device-to-host copy per array).

        ``semi_axes`` is the model's host copy, which stays in id order."""
        ids = self.particle_id.numpy()
        return Snapshot(
            step=self.step,
            time=self.time,
            positions=self.in_id_order(self.particle_pos.numpy(), ids),
            orientations=self.in_id_order(self.particle_quat.numpy(), ids),
            velocities=self.in_id_order(self.particle_vel.numpy(), ids),
            angular_velocities=self.in_id_order(self.particle_omega.numpy(), ids),
            moments=self.in_id_order(self.particle_moment.numpy(), ids),
            semi_axes=semi_axes.copy(),
        )
