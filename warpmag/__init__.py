"""warpmag: iron filings on a plate over magnets, coils and wires, simulated with NVIDIA Warp.

Public API::

    scene = warpmag.load_scene("bar_magnet")          # or a path to a TOML scene file
    sim = warpmag.Simulation(scene, particles=None, device=None, seed=0)
    sim.run(steps, progress=True, out_dir="out/bar_magnet")
    snap = sim.snapshot()                              # numpy copies, in particle-id order
    snap.positions, snap.orientations, snap.semi_axes, snap.moments
    sim.state                                          # the device State (Warp arrays)

Units are SI; quaternions are (x, y, z, w), body to world; a particle's semi-axes (a, b, c),
a >= b >= c, lie along body x, y, z. ``import warpmag`` does not import USD, MPI or the renderer.
"""

__version__ = "0.1.0"

import os as _os

import warp as _wp

# Warp's start-up banner and per-module compile messages are noise for warpmag's users;
# WARPMAG_VERBOSE=1 (or `warpmag run --verbose`) brings them back.
if not _os.environ.get("WARPMAG_VERBOSE"):
    _wp.config.log_level = _wp.LOG_WARNING

from .control import Control  # noqa: E402
from .scene import Scene, SceneError, load_scene  # noqa: E402
from .simulation import DeviceError, Simulation, SimulationError, resolve_device  # noqa: E402

__all__ = ["Scene", "SceneError", "load_scene", "Control", "Simulation", "SimulationError", "DeviceError", "resolve_device", "__version__"]
