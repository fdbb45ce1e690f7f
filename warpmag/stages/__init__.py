"""The solver's stages: what a stage is (:class:`Stage`) and which stages a step has (:data:`STAGES`).

A stage adds its forces and torques to the state in ``eval(model, state, control)``, launching
kernels only. It reads its configuration from the scene once, when it is built (nothing in
``eval`` reads ``model.scene``), and what changes during a run from the
:class:`~warpmag.control.Control`. The step runs the stages in the order of :data:`STAGES`;
each entry's builder returns the stage, or ``None`` when the scene leaves it out (a physics
switched off, no sources, no colliders, a single particle), so a left-out stage costs nothing.

One module of this package per stage, each with its builder: ``magnetics``
(:class:`~warpmag.stages.magnetics.MagneticStage`), ``contacts``
(:class:`~warpmag.stages.contacts.ContactStage`), ``colliders``
(:class:`~warpmag.stages.colliders.ColliderStage`), ``plate``
(:class:`~warpmag.stages.plate.PlateStage`); ``mass_scaling`` holds the selective mass scaling
the contact stages and the integrator share. The engines the stages drive and that also serve on
their own live beside the package: ``warpmag.dipole`` (near and far field) and
``warpmag.lattice_fft`` (the far field's FFT).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Protocol, runtime_checkable

import warp as wp

from .colliders import ColliderStage, build_collider_stage
from .contacts import ContactStage, build_contact_stage
from ..control import Control
from .magnetics import MagneticStage, build_magnetic_stage
from ..model import Model
from .plate import PlateStage, build_plate_stage
from ..state import State

__all__ = ["Stage", "STAGES", "build_stages", "neighbor_grids_shared", "MagneticStage", "ContactStage", "ColliderStage", "PlateStage"]


@runtime_checkable
class Stage(Protocol):
    """One force stage of the step.

    Attributes:
        name: the stage's name (its key in :data:`STAGES`, checkpoints and particle records).
        capturable: True when ``eval`` only launches kernels (no host read or copy), so the
            solver may capture it in a CUDA graph.
        uses_clock: True when ``eval`` reads the state's device step counter ``state.clock``
            (then the solver advances it once per step).
    """

    name: str
    capturable: bool
    uses_clock: bool

    def eval(self, model: Model, state: State, control: Control | None = None) -> None:
        """Add this stage's forces and torques to ``state.particle_f`` / ``particle_tau``."""

    def persistent_arrays(self) -> dict[str, wp.array]:
        """The stage's own state that a resumed run needs to repeat bit for bit (by name)."""

    def particle_arrays(self) -> dict[str, wp.array]:
        """Arrays whose first axis is the particle and that outlive a step (permuted when the
        particles are sorted, carried with them between a distributed run's ranks)."""

    def particle_index_arrays(self) -> dict[str, wp.array]:
        """Per-particle lists of particle indices (renamed when the particles are sorted)."""


STAGES: list[tuple[str, Callable[[Model, Control], Stage | None]]] = [
    ("magnetics", build_magnetic_stage),  # magnetize; field torque m x B and force grad(m.B)
    ("contacts", build_contact_stage),  # particle-particle
    ("colliders", build_collider_stage),  # static capsules, cylinders, boxes; wires as capsules
    ("plate", build_plate_stage),  # ellipsoid-plane contact, tapping
]
"""The step's stages in order: ``(name, builder)``, ``builder(model, control)`` -> stage or ``None``."""


def build_stages(model: Model, control: Control, table=None) -> list[Stage]:
    """The stages of ``model``'s scene, in the order of ``table`` (default :data:`STAGES`)."""
    stages = []
    for name, builder in STAGES if table is None else table:
        stage = builder(model, control)
        if stage is None:
            continue
        if stage.name != name:
            raise ValueError(f"stage table: the builder of {name!r} returned the stage {stage.name!r}")
        stages.append(stage)
    _share_neighbor_grid(stages)
    return stages


SHARE_NEIGHBOR_GRID = True
"""One hash grid per step: the contacts query the magnetic near field's grid (read when the
stages are built; :func:`neighbor_grids_shared` switches it for a block, as
``warpmag bench --grids own`` and ``tools/graph_replay.py --grid own`` do to compare with a grid
per stage)."""


@contextmanager
def neighbor_grids_shared(shared: bool):
    """Build stages with (``True``) or without the shared neighbour grid inside the block."""
    global SHARE_NEIGHBOR_GRID
    saved, SHARE_NEIGHBOR_GRID = SHARE_NEIGHBOR_GRID, bool(shared)
    try:
        yield
    finally:
        SHARE_NEIGHBOR_GRID = saved


def _share_neighbor_grid(stages: list[Stage]) -> None:
    """Let the contact stage query the magnetic near field's hash grid (built in the magnetic
    stage's ``eval``, which runs first, over the same positions) instead of building its own:
    one neighbour structure per step where a step has both."""
    by_name = {s.name: s for s in stages}
    mag, con = by_name.get("magnetics"), by_name.get("contacts")
    if not SHARE_NEIGHBOR_GRID or mag is None or con is None or getattr(mag, "dipoles", None) is None:
        return
    if [s.name for s in stages].index("magnetics") > [s.name for s in stages].index("contacts"):
        raise ValueError("stage table: the contacts share the magnetic stage's grid, so magnetics must come first")
    con.share_grid(mag.dipoles)
