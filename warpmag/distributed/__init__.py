"""Distributed runs: ``mpiexec -n K warpmag run SCENE`` splits the plate's columns over K ranks.

See :mod:`warpmag.distributed.simulation` for one step's data flow and docs/distributed.md for
use and measurements.
"""

from .decomposition import Decomposition, DecompositionError
from .mpi import DistributedError, world
from .simulation import DistributedRunSummary, DistributedSimulation

__all__ = ["Decomposition", "DecompositionError", "DistributedError", "DistributedRunSummary", "DistributedSimulation", "world"]
