"""What the benchmark driver (``warpmag bench``) and the scaling cases (``warpmag bench --scaling``)
share: the provenance of a result, a scene grown to N filings at its own density, and the time
of each stage run alone."""

from __future__ import annotations

import datetime
import platform
import subprocess
import time
from pathlib import Path

import warp as wp


def _provenance(device: str) -> dict:
    """Where a result came from: commit (of the checkout the package runs from), Warp, device,
    Python, precision and date (UTC); ``warpmag bench`` adds its command line."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).parent).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        commit = ""
    return {
        "commit": commit,
        "warp": wp.config.version,
        "device": wp.get_device(device).name,
        "python": platform.python_version(),
        "precision": "float32 (rotation float64)",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def scaled_scene(name: str, particles: int, overrides: dict | None = None):
    """Scene ``name`` with its plate and strewing region scaled by sqrt(particles / count), so
    that ``particles`` filings lie at the scene's own density (per area of plate): the
    large-N cases (``bar_magnet_1e6``) are the shipped scene grown, and the same call with
    fewer particles gives a small plate at the same density (tests of the large cases)."""
    from .scene import load_scene

    s0 = load_scene(name)
    k = (particles / s0.particles.count) ** 0.5
    ov = dict(overrides or {})
    ov.setdefault("plate.size", [s0.plate.size[0] * k, s0.plate.size[1] * k])
    if s0.strew.x:
        ov.setdefault("strew.x", [s0.strew.x[0] * k, s0.strew.x[1] * k])
    if s0.strew.y:
        ov.setdefault("strew.y", [s0.strew.y[0] * k, s0.strew.y[1] * k])
    return load_scene(name, overrides=ov)


def stage_times(sim, reps: int) -> dict[str, float]:
    """ms per call of each stage run alone ``reps`` times on the simulation's current state."""
    device = sim.device
    out = {}
    for stage in sim.solver.stages:
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        for _ in range(reps):
            stage.eval(sim.model, sim.wp_state)
        wp.synchronize_device(device)
        out[stage.name] = (time.perf_counter() - t0) / reps * 1e3
    return out
