"""One rank's share of a distributed run: its particles (owned and ghosts) as a Model, State and solver.

A rank's particles travel between steps as *records*: host arrays keyed by field name, one row
per particle, in global id order. The fields are what the solver declares per particle and
keeps from one step to the next: the state (``state/pos`` ... ``state/moment``), each stage's
``particle_arrays()`` and ``particle_index_arrays()`` (``"stage/key"``; index lists travel as
global ids, -1 for none) and the mass scaling's arrays (``scaling/...``), plus ``axes`` (the
semi-axes, from which the model's masses and inertias are rebuilt) and ``id``.

:class:`LocalProblem` builds a single-rank solver over the records, steps it and reads the
records back. Its particles are in global id order, so every neighbour loop visits a particle's
partners in the order a single-rank run of all the particles visits them (the hash grids have
the same cells on every rank: ``Model.max_semi_axis`` is the run's), and the step's arithmetic
per owned particle is the single-rank run's, bit for bit.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..model import build_model
from ..solver import SolverSoftDEM
from ..state import State

__all__ = ["LocalProblem", "STATE_FIELDS", "concat_records", "take_records"]

STATE_FIELDS = {"state/pos": "particle_pos", "state/quat": "particle_quat", "state/vel": "particle_vel", "state/omega": "particle_omega", "state/moment": "particle_moment"}


def take_records(records: dict, rows) -> dict:
    """The rows ``rows`` (indices or a mask) of every field."""
    return {k: v[rows] for k, v in records.items()}


def concat_records(parts: list[dict]) -> dict:
    """Several record sets as one, sorted by id (empty sets are skipped)."""
    parts = [p for p in parts if p and len(p["id"])]
    if not parts:
        return {}
    keys = parts[0].keys()
    out = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    order = np.argsort(out["id"], kind="stable")
    return {k: v[order] for k, v in out.items()}


class LocalProblem:
    """A solver over one rank's particles.

    Args:
        scene: the run's scene.
        records: the particles (see the module docstring), sorted by id.
        device: Warp device.
        max_semi_axis: the whole run's largest semi-axis [m].
        run_count: the whole run's particle count.
        step: the step the particles are at.
        magnetics_calls: the magnetics stage's call counter (its ``update_every`` pattern).
    """

    def __init__(self, scene, records: dict, device, max_semi_axis: float, run_count: int, step: int, magnetics_calls: int = 0):
        self.scene = scene
        self.ids = np.asarray(records["id"], dtype=np.int64)
        n = len(self.ids)
        self.count = n
        self.model = build_model(scene, records["axes"], device, max_semi_axis=max_semi_axis, run_particle_count=run_count)
        self.state = State(n, device)
        self.solver = SolverSoftDEM(self.model, scene.simulation.dt)
        self.fields, self.index_fields = particle_fields(self.state, self.solver)
        self.axes = np.asarray(records["axes"], dtype=np.float64)
        self._sized = False
        self._global_index: dict[str, np.ndarray] = {}
        """Index lists as global ids where they name particles not held here (a checkpoint's,
        restored on the rank that owns the particle; ``records`` returns them until a step)."""
        self.reload(records, step, magnetics_calls)

    def holds(self, ids: np.ndarray) -> bool:
        """Whether this problem holds exactly the particles ``ids`` (sorted), so that
        :meth:`reload` can take their records."""
        return len(ids) == self.count and np.array_equal(self.ids, ids)

    def reload(self, records: dict, step: int, magnetics_calls: int = 0):
        """Put ``records`` of the same particles into the arrays (a step on particles held
        last step too: no new model, state or stages, and the far field's lattice is kept)."""
        for name, arr in self.fields.items():
            src = records.get(name)
            if src is None:
                continue  # a field this rank's stages have and the sender's did not (fresh state)
            if name in self.index_fields:
                src = self.to_local(src)
            arr.assign(wp.array(np.ascontiguousarray(src), dtype=arr.dtype, device=arr.device))
        self.state.set_step(step, self.solver.dt)
        mag = self.stage("magnetics")
        if mag is not None:
            mag._calls = int(magnetics_calls)

    @classmethod
    def from_snapshot(cls, scene, snap, rows: np.ndarray, device, max_semi_axis: float, run_count: int) -> "LocalProblem":
        """The particles ``rows`` (global ids, sorted) of a snapshot, with the stages' state of a
        checkpoint (``snap.stage_arrays``, all particles in id order) restored as a single-rank
        run restores it."""
        rows = np.asarray(rows, dtype=np.int64)
        recs = {
            "id": rows,
            "axes": snap.semi_axes[rows],
            "state/pos": snap.positions[rows],
            "state/quat": snap.orientations[rows],
            "state/vel": snap.velocities[rows],
            "state/omega": snap.angular_velocities[rows],
            "state/moment": snap.moments[rows],
        }
        prob = cls(scene, {k: _state_dtype(k, v) for k, v in recs.items()}, device, max_semi_axis, run_count, snap.step)
        arrays = {}
        stage_arrays = snap.stage_arrays or {}
        order = stage_arrays.get("solver/particle_order")
        for key, full in stage_arrays.items():
            if key == "solver/particle_order":
                continue  # a sorted single-rank run's memory order: the arrays below are in it
            a = np.asarray(full)[_memory_rows(stage_arrays, rows)]
            if key in prob.index_fields:
                if order is not None:  # memory indices of that run -> ids
                    a = np.where(a >= 0, np.asarray(order)[np.clip(a, 0, len(order) - 1)], -1)
                # partners on other ranks have no local index; the records keep their ids
                prob._global_index[key] = np.asarray(a, dtype=np.int64)
                a = prob.to_local(a)
            arrays[key] = a
        prob.solver.restore_persistent(arrays)
        mag = prob.stage("magnetics")
        if mag is not None:
            mag._calls = int(snap.step)
        return prob

    def stage(self, name: str):
        return next((s for s in self.solver.stages if s.name == name), None)

    def to_local(self, ids: np.ndarray) -> np.ndarray:
        """Global ids (-1: none) as this problem's indices (-1 where the id is not here)."""
        ids = np.asarray(ids)
        if len(self.ids) == 0:
            return np.full(ids.shape, -1, dtype=np.int32)
        pos = np.clip(np.searchsorted(self.ids, ids), 0, len(self.ids) - 1)
        return np.where((ids >= 0) & (self.ids[pos] == ids), pos, -1).astype(np.int32)

    def to_global(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx)
        if len(self.ids) == 0:
            return np.full(idx.shape, -1, dtype=np.int64)
        return np.where(idx >= 0, self.ids[np.clip(idx, 0, len(self.ids) - 1)], -1).astype(np.int64)

    def step(self):
        """One step of every local particle. The contact lists are sized to the state before the
        problem's first step and, later, grown where a step overflowed them: the single-rank
        run's policy (``SolverSoftDEM.advance``), whose dropped candidates are counted and
        reported; sizing them before every step cost a grid build and a candidate pass a step."""
        if self.count == 0:
            self.state.step += 1
            return
        self._global_index = {}
        self.solver.check_capacity(None if self._sized else self.state)
        self._sized = True
        self.solver.step(self.state)

    def dropped_candidates(self) -> int:
        """Contact candidates this problem's steps dropped because a list was full."""
        con = self.stage("contacts")
        return con.dropped_candidates() if con is not None and self.count else 0

    def records(self, rows=None) -> dict:
        """The particles ``rows`` (a mask or indices; default all) as records."""
        rows = slice(None) if rows is None else rows
        out = {"id": self.ids[rows], "axes": self.axes[rows]}
        for name, arr in self.fields.items():
            if name in self._global_index:
                out[name] = self._global_index[name][rows].copy()
                continue
            a = arr.numpy()[rows]
            out[name] = self.to_global(a) if name in self.index_fields else a.copy()
        return out

    def magnetics_calls(self) -> int:
        mag = self.stage("magnetics")
        return 0 if mag is None else int(mag._calls)

    def costs(self) -> np.ndarray:
        """Per-particle work of the last step: 1 + contact candidates + near-field partners."""
        c = np.ones(self.count)
        con = self.stage("contacts")
        if con is not None and self.count:
            c += con._neighbor_count.numpy()
        mag = self.stage("magnetics")
        if mag is not None and mag.dipoles is not None and mag.dipoles.neighbor_count is not None and self.count:
            c += mag.dipoles.neighbor_count.numpy()[: self.count]
        return c


def particle_fields(state: State, solver: SolverSoftDEM) -> tuple[dict[str, wp.array], set[str]]:
    """Every per-particle array a step carries to the next (name -> array), and which of them
    are lists of particle indices."""
    fields = {name: getattr(state, attr) for name, attr in STATE_FIELDS.items()}
    index = set()
    holders = [(s.name, s) for s in solver.stages] + ([("scaling", solver.scaling)] if solver.scaling is not None else [])
    for name, h in holders:
        for key, arr in getattr(h, "particle_arrays", dict)().items():
            fields[f"{name}/{key}"] = arr
        for key, arr in getattr(h, "particle_index_arrays", dict)().items():
            fields[f"{name}/{key}"] = arr
            index.add(f"{name}/{key}")
    return fields, index


PERSISTENT_FIELDS = {"solver/mass_scale": "scaling/scale"}
"""Checkpoint keys (``SolverSoftDEM.persistent_arrays``) whose record field has another name."""


def _state_dtype(key: str, v: np.ndarray) -> np.ndarray:
    return np.asarray(v, dtype=np.int64 if key == "id" else np.float64)


def _memory_rows(stage_arrays: dict, rows: np.ndarray) -> np.ndarray:
    """Rows of a checkpoint's stage arrays that hold the particles ``rows`` (ids): the ids
    themselves, unless a sorted single-rank run wrote them in its memory order."""
    order = stage_arrays.get("solver/particle_order")
    if order is None:
        return rows
    inverse = np.empty(len(order), dtype=np.int64)
    inverse[np.asarray(order)] = np.arange(len(order))
    return inverse[rows]
