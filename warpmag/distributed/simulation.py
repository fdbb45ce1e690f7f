"""A run split over MPI ranks: each rank steps the particles of its part of the plate.

Per step, on every rank::

    membership           does a rank need a particle it does not hold (one that came within its
                         ghost width from beyond the skin since the last full exchange)? did a
                         particle enter another rank's rectangle? (a device test, one all-reduce)
    no:  ghost refresh   the ghosts' rows from their owners, packed and unpacked on the device
                         (``warpmag.distributed.ghosts``); where particles changed rectangles,
                         their new owners hold them already and take them over (a flag)
    yes: exchange        every particle's records go to its owner and, as a ghost, to every rank
                         whose ghost columns and skin hold it (one all-to-all through the host;
                         migration is the same message), and the local problem is rebuilt or
                         reloaded: owned + ghosts in id order as a single-rank Model, State, solver
    step                 the solver's step over them (forces of ghosts are computed and dropped:
                         no reverse communication, as LAMMPS's GPU path with ``newton off``)

The ghost width in columns comes from the scene (``ghost_columns``): the contact reach and the
near field's (sweeps + 1) blocks, because a sweep's moment at a particle needs its block's
moments of the sweep before. Each particle's forces are summed in the order a single-rank run
sums them (:mod:`warpmag.distributed.local`), so a K-rank run repeats the single-rank trajectory
bit for bit on one kind of device, for every K and every decomposition (on CUDA: the single-rank
run launched step by step, not in captured graphs; docs/distributed.md); the load balancer
(recursive coordinate bisection of the measured per-column cost every ``balance_every`` steps)
therefore changes the speed only.

Frames and checkpoints are gathered to rank 0 and written as a single-rank run writes them (the
same H5MD layout, the same checkpoint keys, in id order), so a checkpoint resumes with any rank
count, or without MPI.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io.h5md import CheckpointError, load_latest_checkpoint
from ..scene import Scene, SceneError, load_scene
from ..simulation import RunSummary, Simulation, SimulationError
from ..state import Snapshot
from ..strew import strew as strew_particles
from .decomposition import Decomposition
from .local import PERSISTENT_FIELDS, STATE_FIELDS, LocalProblem, concat_records, take_records
from .exchange import RecordLayout, exchange
from .ghosts import GhostPlan
from .far_field import CellExchange
from .mpi import DistributedError, abort, select_device, use_device_buffers

__all__ = ["DistributedSimulation", "DistributedRunSummary", "ghost_columns"]


@dataclass
class DistributedRunSummary(RunSummary):
    ranks: int = 1
    comm_s: float = 0.0
    """Seconds the slowest rank spent in the particle exchange."""
    compute_s: float = 0.0
    """Seconds the slowest rank spent building and stepping its particles."""
    ghost_fraction: float = 0.0
    """Ghosts / (owned + ghosts), summed over ranks and steps."""
    imbalance: list = field(default_factory=list)
    """(step, max/mean of the ranks' measured cost) at each balance check."""
    rebalances: int = 0
    exchanged_steps: int = 0
    """Steps of the run through the full exchange (the others only refreshed the ghosts)."""
    owner_changes: int = 0
    """Refreshed steps on which particles changed owner (a flag, no exchange)."""

    def lines(self) -> list[str]:
        imb = [v for _, v in self.imbalance]
        out = [
            f"{self.ranks} ranks: exchange {self.comm_s:.2f} s, compute {self.compute_s:.2f} s (slowest rank), "
            f"ghosts {100 * self.ghost_fraction:.1f} % of the particles held",
            f"{self.steps - self.exchanged_steps} of {self.steps} steps refreshed only the ghosts "
            f"({self.owner_changes} of them moved owners), {self.exchanged_steps} went through the full exchange",
        ]
        if imb:
            out.append(f"load imbalance (max/mean cost) {imb[0]:.2f} at the start, {imb[-1]:.2f} at the end, {self.rebalances} re-partitions")
        return out


def ghost_columns(problem: LocalProblem) -> tuple[float, int]:
    """(column edge [m], ghost width in columns) of a scene, from a built local problem.

    With dipole fields the columns are the near-field cells (so that each far-field cell lies
    in one rank), and a particle's step reads the moments of the (sweeps + 1) near blocks
    around it; contacts reach two largest semi-axes. Without either, one column of the contact
    cell (nothing reaches further than the particle itself).
    """
    model = problem.model
    a_max = model.max_semi_axis
    mag = problem.stage("magnetics")
    contacts = problem.stage("contacts")
    if mag is not None and mag.dipoles is not None:
        cell = float(mag.dipoles.cell_size)
        reach = (mag.config.sweeps + 1) * mag.dipoles.near_block
    else:
        cell = 2.0 * a_max if a_max > 0 else max(model.scene.plate.size) / 8.0
        reach = 1
    if contacts is not None:
        reach = max(reach, int(np.floor(2.0 * a_max / cell)) + 1)
    return cell, int(reach)


class DistributedSimulation(Simulation):
    """A :class:`~warpmag.simulation.Simulation` whose particles are split over the ranks of ``comm``.

    Every rank constructs it with the same arguments (``mpiexec -n K warpmag run`` does);
    ``run`` and ``snapshot()`` are collective: ``snapshot()`` gathers the whole state on
    every rank; ``state`` is this rank's local device state (its owned and ghost particles).

    Args:
        comm: the MPI communicator (``warpmag.distributed.world()``).
        balance_every: steps between load checks (0: never re-partition).
        balance_threshold: re-partition when max/mean of the ranks' cost exceeds it.
        refresh_ghosts: on steps where every rank holds the particles it needs, refresh only the
            ghosts in place (the same trajectory; False: every step through the full exchange).
        ghost_skin: columns beyond the ghost width whose particles a full exchange sends too, so
            that particles may move about this far before a step needs the full exchange again.
        Other arguments as :class:`~warpmag.simulation.Simulation`.
    """

    def __init__(self, scene, particles: int | None = None, device=None, seed: int = 0, *, comm, check_memory: bool = True,
                 balance_every: int = 100, balance_threshold: float = 1.05, refresh_ghosts: bool = True, ghost_skin: int = 1,
                 _initial: Snapshot | None = None):
        if not isinstance(scene, Scene):
            scene = load_scene(scene)
        if particles is not None and particles < 0:
            raise SceneError(f"particles: must be >= 0, got {particles}")
        self.comm = comm
        self.rank = comm.Get_rank()
        self.ranks = comm.Get_size()
        self.scene = scene
        self.seed = int(seed)
        self.device = select_device(device, comm)
        _check_supported(scene)
        if _initial is None:
            n = scene.particles.count if particles is None else int(particles)
            pos, quat, axes = strew_particles(scene, n, self.seed)  # the same on every rank (same seed)
            _initial = Snapshot(0, 0.0, pos, quat, np.zeros_like(pos), np.zeros_like(pos), np.zeros_like(pos), axes)
        self._count = len(_initial.positions)
        self._axes = np.asarray(_initial.semi_axes, dtype=np.float64)
        self.max_semi_axis = float(self._axes[:, 0].max()) if self._count else 0.0
        self.balance_every = int(balance_every)
        self.balance_threshold = float(balance_threshold)
        # the scene's columns and ghost width, from a local problem of the first particles
        probe = LocalProblem.from_snapshot(scene, _initial, np.arange(min(2, self._count)), self.device, self.max_semi_axis, self._count)
        self.column, ghost = ghost_columns(probe)
        self._persistent_keys = list(probe.solver.persistent_arrays().keys())
        example = probe.records()
        example["owned"] = np.zeros(len(example["id"]), dtype=bool)
        self._layout = RecordLayout(example)
        self.device_buffers = use_device_buffers(self.device)
        """Whether MPI reads and writes device buffers (a CUDA-aware MPI), else host buffers."""
        if ghost_skin < 0:
            raise SceneError(f"ghost_skin: must be >= 0 columns, got {ghost_skin}")
        self.decomposition = Decomposition.for_plate(scene.plate.size, self.column, self.ranks, ghost, skin=int(ghost_skin))
        cols = self.decomposition.columns(_initial.positions)
        self.decomposition = self.decomposition.rebalanced(self.decomposition.histogram(cols).round().astype(np.int64))
        mag = probe.stage("magnetics")
        self._cells = None
        """The far field's cell exchange (``warpmag.distributed.far_field``), with a far field."""
        if mag is not None and mag.dipoles is not None and mag.dipoles.far_field != "none":
            self._cells = CellExchange(comm, self.decomposition.owner_map(), self.decomposition.origin)
        owners = self.decomposition.owners(cols)
        rows = np.nonzero(owners == self.rank)[0]
        self.initial_owned = len(rows)
        """Particles this rank owned at the start."""
        self._problem = LocalProblem.from_snapshot(scene, _initial, rows, self.device, self.max_semi_axis, self._count)
        self._owned = np.ones(len(rows), dtype=bool)
        """Which of the local problem's particles this rank owns (the others are ghosts)."""
        self._records_cache = None
        self._mag_calls = self._problem.magnetics_calls()
        self.refresh_ghosts = bool(refresh_ghosts)
        """Whether steps on which every rank holds what it needs only refresh the ghosts
        (``warpmag.distributed.ghosts``) instead of going through the full exchange."""
        self._plan: GhostPlan | None = None
        self._dropped = 0
        """Contact candidates dropped by the local problems this rank has replaced."""
        self._resume_info = None
        self.resume_warning = None
        self._damaged_checkpoint = None
        self.last_fidelity = None
        self.comm_s = 0.0
        self.compute_s = 0.0
        self._held = [0, 0]  # owned, ghost particle-steps
        self.imbalance: list[tuple[int, float]] = []
        self.rebalances = 0
        self.reloads = 0
        """Full exchanges whose particles were those of the step before (the local problem reused)."""
        self.exchanges = 0
        """Steps through the full exchange."""
        self.refreshes = 0
        """Steps that only refreshed the ghosts."""
        self.migrations = 0
        """Refreshed steps on which particles changed owner (a flag, no exchange)."""
        self.comm_bytes = 0
        """Bytes of particle rows this rank sent and received (both paths; a full exchange counts
        every row it sends and receives, its own particles' included: they go through the host too)."""

    # ------------------------------------------------------------------ construction

    @classmethod
    def resume(cls, out_dir, comm=None, device=None, check_memory: bool = True, **kw) -> "DistributedSimulation":
        """Continue a run (single-rank or distributed, any rank count) from ``out_dir``'s checkpoint."""
        out_dir = Path(out_dir)
        loaded, error = None, None
        if comm.Get_rank() == 0:
            try:
                loaded = load_latest_checkpoint(out_dir)
            except CheckpointError as exc:
                error = str(exc)
        loaded, error = comm.bcast((loaded, error), root=0)
        if error is not None:
            raise SimulationError(error)
        sim = cls._from_checkpoint(out_dir, loaded, comm=comm, device=device, check_memory=check_memory, **kw)
        if comm.Get_rank() != 0:
            sim._damaged_checkpoint = None  # rank 0 sets it aside
        return sim

    # ------------------------------------------------------------------ what Simulation reads

    @property
    def particle_count(self) -> int:
        return self._count

    @property
    def model(self):
        """This rank's local model (its owned and ghost particles)."""
        return self._problem.model

    @property
    def solver(self):
        return self._problem.solver

    @property
    def wp_state(self):
        """This rank's local device state (its ``step`` is the run's)."""
        return self._problem.state

    @property
    def _writes_output(self) -> bool:
        return self.rank == 0

    def snapshot(self) -> Snapshot:
        """The whole state, gathered on every rank (collective: call it on every rank).

        ``state`` (and ``wp_state``) is this rank's local device state."""
        snap = self._gather(with_stages=False)
        return self.comm.bcast(snap, root=0)

    def _semi_axes(self) -> np.ndarray:
        return self._axes

    def step(self, steps: int = 1):
        self._advance(steps)

    def run_info(self, total_steps: int, frames: int) -> dict:
        info = super().run_info(total_steps, frames)
        info["ranks"] = self.ranks
        return info

    # ------------------------------------------------------------------ the step

    def _advance(self, steps: int):
        for _ in range(int(steps)):
            self._one_step()

    def _one_step(self):
        t0 = _time.perf_counter()
        plan = self._plan
        if plan is not None:
            try:
                changes = np.array(plan.changes(), dtype=np.int64)
            except Exception as exc:  # one rank's failure must not leave the others waiting
                abort(self.comm, f"{type(exc).__name__}: {exc}")
            missing, moved = self.comm.allreduce(changes)
            if missing == 0:
                self._refresh_step(plan, t0, moved > 0)
                return
        self._exchange_step(t0)

    def _refresh_step(self, plan: GhostPlan, t0: float, owners_changed: bool):
        """A step on which every rank holds what it needs: the ghosts' values are refreshed in
        place (``warpmag.distributed.ghosts``); where particles entered other ranks' rectangles,
        their ownership follows (a flag), and nothing else moves."""
        try:
            plan.refresh()
            if owners_changed:
                self._owned = plan.follow_owners()
                self.migrations += 1
            t1 = _time.perf_counter()
            self._step_local(self._problem)
        except Exception as exc:
            abort(self.comm, f"{type(exc).__name__}: {exc}")
        self.refreshes += 1
        self.comm_bytes += plan.bytes_per_refresh
        self._account(t0, t1, _time.perf_counter())

    def _exchange_step(self, t0: float):
        """A step through the full exchange: every held particle's records through the host."""
        comm, dec = self.comm, self.decomposition
        rec = self._records
        n_own = len(rec["id"]) if rec else 0
        if n_own:
            cols = dec.columns(rec["state/pos"])
            owners = dec.owners(cols)
        sends = []
        for d in range(self.ranks):
            if not n_own:
                sends.append({})
                continue
            mine = owners == d
            mask = mine | dec.holds(d, cols)
            part = take_records(rec, mask)
            part["owned"] = mine[mask]
            sends.append(part)
        received = exchange(comm, sends, self._layout, self.device_buffers, self.device)
        self.comm_bytes += self._layout.row_bytes * sum(len(p["id"]) for p in sends if p) + self._layout.row_bytes * sum(len(p["id"]) for p in received if p)
        t1 = _time.perf_counter()
        try:
            local = concat_records(received)
            owned = local.pop("owned") if local else np.zeros(0, dtype=bool)
            if not local:
                local = {"id": np.zeros(0, dtype=np.int64), "axes": np.zeros((0, 3)), "state/pos": np.zeros((0, 3), np.float32)}
            step = self._step_index()
            if self._problem.count and self._problem.holds(local["id"]):
                prob = self._problem  # the same particles as last step: new values only
                prob.reload(local, step, self._mag_calls)
                self.reloads += 1
            else:
                self._dropped += self._problem.dropped_candidates()
                prob = LocalProblem(self.scene, local, self.device, self.max_semi_axis, self._count, step, self._mag_calls)
            self._problem, self._owned = prob, owned
            self._step_local(prob)
            self._plan = GhostPlan(comm, prob, local["state/pos"], owned, dec, self.device_buffers) if self.refresh_ghosts else None
        except Exception as exc:  # one rank's failure must not leave the others waiting
            abort(comm, f"{type(exc).__name__}: {exc}")
        self.exchanges += 1
        self._account(t0, t1, _time.perf_counter())
        total = comm.allreduce(int(owned.sum()))
        if total != self._count:
            raise DistributedError(f"step {self._step_index()}: {total} particles on the ranks, the run has {self._count} (a particle was lost or duplicated)")

    def _step_local(self, prob: LocalProblem):
        """The solver's step over this rank's particles (and its part in the far field's exchange)."""
        self._records_cache = None
        if self._cells is not None:
            self._cells.owner = self.decomposition.owner_map()
            mag = prob.stage("magnetics")
            if prob.count:
                mag.dipoles.cell_exchange = self._cells
            else:  # no particles here: take part in each of the step's far-field evaluations
                cfg = self.scene.magnetics
                self._cells.take_part((cfg.sweeps if self._mag_calls % cfg.update_every == 0 else 0) + 1)
        prob.step()
        self._mag_calls = prob.magnetics_calls() if prob.count else self._mag_calls + 1

    def _account(self, t0: float, t1: float, t2: float):
        self.comm_s += t1 - t0
        self.compute_s += t2 - t1
        n_own = int(self._owned.sum())
        self._held[0] += n_own
        self._held[1] += len(self._owned) - n_own
        if self.balance_every > 0 and self._step_index() % self.balance_every == 0:
            self._balance()

    @property
    def _records(self) -> dict:
        """This rank's owned particles as records (host, id order; read from the device when asked)."""
        if self._records_cache is None:
            prob = self._problem
            self._records_cache = prob.records(self._owned) if prob.count else {}
        return self._records_cache

    def _step_index(self) -> int:
        return int(self._problem.state.step)

    def _balance(self):
        """Re-partition by the last step's measured cost when max/mean exceeds the threshold."""
        dec = self.decomposition
        rec = self._records
        local = np.zeros(dec.shape, dtype=np.int64)
        if rec and len(rec["id"]):
            cost = np.rint(self._problem.costs()[self._owned]).astype(np.int64)
            np.add.at(local, tuple(dec.columns(rec["state/pos"]).T), cost)
        hist = np.zeros_like(local)
        from mpi4py import MPI

        self.comm.Allreduce(local, hist, op=MPI.SUM)
        imb = dec.imbalance(hist)
        self.imbalance.append((self._step_index(), imb))
        if imb > self.balance_threshold:
            new = dec.rebalanced(hist)
            if not np.array_equal(new.rects, dec.rects):
                self.decomposition = new
                self.rebalances += 1
                self._plan = None  # the next step goes through the full exchange

    # ------------------------------------------------------------------ gathering and writing

    def _gather(self, with_stages: bool) -> Snapshot | None:
        """The whole state on rank 0 (None elsewhere), in id order; with ``with_stages`` also the
        checkpoint's stage arrays, under the single-rank run's keys."""
        rec = self._records or {}
        names = list(STATE_FIELDS) + ([PERSISTENT_FIELDS.get(k, k) for k in self._persistent_keys] if with_stages else [])
        part = {k: rec[k] for k in ["id", *names] if k in rec}
        parts = self.comm.gather(part, root=0)
        if self.rank != 0:
            return None
        allrec = concat_records(parts)
        n = self._count
        if len(allrec.get("id", [])) != n or not np.array_equal(allrec["id"], np.arange(n)):
            raise DistributedError(f"gathered {len(allrec.get('id', []))} particles, the run has {n}")
        f64 = lambda k: np.asarray(allrec[k], dtype=np.float64)  # noqa: E731
        snap = Snapshot(self._step_index(), self._step_index() * self.scene.simulation.dt, f64("state/pos"), f64("state/quat"), f64("state/vel"), f64("state/omega"), f64("state/moment"), self._axes.copy())
        if with_stages:
            snap.stage_arrays = {k: allrec[PERSISTENT_FIELDS.get(k, k)].astype(_persistent_dtype(allrec[PERSISTENT_FIELDS.get(k, k)])) for k in self._persistent_keys}
        return snap

    def _first_frame_due(self, writer) -> bool:
        due = writer is not None and writer.frame_count == 0
        return bool(self.comm.bcast(due, root=0))

    def _raise_shared(self, error):
        error = self.comm.bcast(error, root=0)
        if error is not None:
            raise error

    def _frame(self, writer, out_dir, run_info: dict, checkpoint: bool) -> bool:
        snap = self._gather(with_stages=checkpoint and out_dir is not None)
        error = None
        if self.rank == 0:
            try:
                if writer is None:
                    self._check_finite(snap)
                else:
                    self._write_safely(writer, out_dir, run_info, checkpoint, snap)
            except SimulationError as exc:
                error = exc
        self._raise_shared(error)
        return writer is not None

    def fidelity(self, snap: Snapshot | None = None):
        return super().fidelity(snap if snap is not None else self.snapshot())

    def _dropped_candidates(self) -> int:
        """Contact candidates dropped on every rank over the run (collective)."""
        return int(self.comm.allreduce(self._dropped + self._problem.dropped_candidates()))

    def run(self, *args, **kw) -> DistributedRunSummary:
        ex0, mig0 = self.exchanges, self.migrations
        s = super().run(*args, **kw)
        comm = self.comm
        held = np.array(self._held, dtype=np.float64)
        tot = np.zeros(2)
        from mpi4py import MPI

        comm.Allreduce(held, tot, op=MPI.SUM)
        return DistributedRunSummary(
            s.steps, s.wall_s, s.particle_count, s.frames_written, f"{self.ranks} ranks on {self.device}", s.contact_overflow,
            ranks=self.ranks,
            comm_s=comm.allreduce(self.comm_s, op=MPI.MAX),
            compute_s=comm.allreduce(self.compute_s, op=MPI.MAX),
            ghost_fraction=float(tot[1] / max(tot.sum(), 1.0)),
            imbalance=list(self.imbalance),
            rebalances=self.rebalances,
            exchanged_steps=self.exchanges - ex0,
            owner_changes=self.migrations - mig0,
        )


def _persistent_dtype(a: np.ndarray):
    return np.int32 if np.issubdtype(a.dtype, np.integer) else a.dtype


def _check_supported(scene: Scene):
    """What a distributed run cannot do yet: one clear message."""
    mag = scene.magnetics
    if scene.simulation.sort_every:
        raise SceneError(
            f"simulation.sort_every = {scene.simulation.sort_every}: a distributed run keeps each rank's particles in id order "
            "(which is what makes it repeat the single-rank run); set simulation.sort_every = 0"
        )
    if mag.dipole and mag.far_field != "none" and mag.far_every > 1:
        raise SceneError(
            f"magnetics.far_every = {mag.far_every}: a distributed run recomputes the far field at every evaluation "
            "(its cache of the last one is not shared between ranks); set magnetics.far_every = 1"
        )
