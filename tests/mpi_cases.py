"""Cases of tests/test_distributed.py: run under ``mpiexec -n K`` (a distributed run) or alone
(the single-rank reference), and write the final state to an .npz file.

usage: [mpiexec -n K] python tests/mpi_cases.py CASE OUT.npz [--stop-at S --run-dir D] [--resume D]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import warp as wp

wp.config.quiet = True

from warpmag.bench import scaled_scene  # noqa: E402
from warpmag.bench_scaling import settled_layer  # noqa: E402
from warpmag.distributed import DistributedSimulation, world  # noqa: E402
from warpmag.simulation import Simulation  # noqa: E402
from warpmag.state import Snapshot  # noqa: E402

STEPS = {"far_fft": 40, "far_cells": 30, "far_empty": 30, "layer": 80, "wires": 60, "drift": 80, "boundary": 40, "empty_rank": 40, "corner": 60, "crowd": 60, "scaled_tapped": 60}


def case(name: str):
    """(scene, initial snapshot) of a case."""
    over = {}
    if name == "scaled_tapped":  # selective mass scaling, tapping, two sweeps
        over = {"contact.mass_scaling": True, "tapping.amplitude": 2e-5, "tapping.frequency": 2000.0, "tapping.stop": 1.0, "magnetics.sweeps": 2}
    if name == "far_fft":  # the device FFT far field, third order, as scenes may set it
        over = {"magnetics.far_field": "fft", "magnetics.far_order": 3}
    if name in ("far_cells", "far_empty"):  # the direct far field of the cells, second order
        over = {"magnetics.far_field": "cells", "magnetics.far_order": 2}
    if name.startswith("dbg_"):
        _, ff, order, cr = name.split("_")
        over = {"magnetics.far_field": ff, "magnetics.far_order": int(order), "magnetics.close_range": cr}
    if name == "wires":
        scene = scaled_scene("four_wires", 300)
        from warpmag.strew import strew

        pos, quat, axes = strew(scene, 300, 5)
        pos[:, 2] = scene.plate.z + axes[:, 2] + 1e-5  # on the plate, so that contacts start at once
        return scene, snapshot(pos, quat, axes)
    scene = scaled_scene("bar_magnet", 400, over)
    pos, quat, axes = settled_layer(scene, 400, seed=2)
    vel = np.zeros_like(pos)
    if name == "drift":  # the plate turns a quarter in the run: every particle crosses cuts
        omega = 0.5 * np.pi / (STEPS[name] * scene.simulation.dt)
        vel = np.stack([-omega * pos[:, 1], omega * pos[:, 0], np.zeros(len(pos))], 1)
    if name == "boundary":  # centres exactly on column boundaries (x = k h)
        from warpmag.distributed.decomposition import Decomposition
        from warpmag.distributed.local import LocalProblem
        from warpmag.distributed.simulation import ghost_columns

        probe = LocalProblem.from_snapshot(scene, snapshot(pos, quat, axes), np.arange(2), "cpu", float(axes[:, 0].max()), len(pos))
        h, _ = ghost_columns(probe)
        k = np.round(pos[::7, 0] / h)
        pos[::7, 0] = np.float32(k * h)
        assert Decomposition is not None
    rng = np.random.default_rng(4)
    if name in ("empty_rank", "far_empty"):  # a tower of 40 filings in one column: the other ranks hold none
        pos, quat, axes, vel = pos[:40], quat[:40], axes[:40], vel[:40]
        h = 4.0 * float(axes[:, 0].max())  # the near-field cell: the tower stands in the middle of one
        pos[:, 0] = 0.5 * h + 0.1 * h * rng.uniform(-1.0, 1.0, 40)
        pos[:, 1] = 0.5 * h
        pos[:, 2] = scene.plate.z + np.cumsum(1.98 * axes[:, 2]) - 0.98 * axes[:, 2]
    if name in ("corner", "crowd"):  # a pile where the cuts of four ranks meet (the plate's centre)
        r = 3.0 * float(axes[:, 0].max())
        pos[:, :2] = rng.uniform(-r, r, (len(pos), 2))
        pos[:, 2] = scene.plate.z + axes[:, 2] + rng.uniform(0.0, 6.0 * float(axes[:, 2].max()), len(pos))
    if name == "crowd":  # the pile thrown together: more candidates than the lists sized at the start hold
        vel[:, :2] = -0.5 * pos[:, :2] / (STEPS[name] * scene.simulation.dt)
    return scene, snapshot(pos, quat, axes, vel)


def snapshot(pos, quat, axes, vel=None):
    z = np.zeros_like(pos)
    return Snapshot(0, 0.0, pos, quat, z if vel is None else vel, z, z, axes)


def save(path, snap, extra=None):
    np.savez(path, pos=snap.positions, quat=snap.orientations, vel=snap.velocities, omega=snap.angular_velocities, mom=snap.moments, **(extra or {}))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("case")
    p.add_argument("out")
    p.add_argument("--stop-at", type=int)
    p.add_argument("--run-dir")
    p.add_argument("--resume")
    p.add_argument("--balance-every", type=int, default=5)
    p.add_argument("--no-refresh", action="store_true", help="every step through the full exchange")
    p.add_argument("--skin", type=int, default=1, help="ghost skin in columns")
    a = p.parse_args()
    comm = world()
    steps = STEPS[a.case]
    if a.resume:
        sim = Simulation.resume(a.resume, device="cpu") if comm is None else DistributedSimulation.resume(a.resume, comm=comm, device="cpu")
        sim.run(progress=False, out_dir=a.resume)
    else:
        scene, snap = case(a.case)
        if comm is None:
            sim = Simulation(scene, device="cpu", _initial=snap)
        else:
            sim = DistributedSimulation(scene, device="cpu", comm=comm, _initial=snap, balance_every=a.balance_every, balance_threshold=1.0, refresh_ghosts=not a.no_refresh, ghost_skin=a.skin)
        if a.run_dir:
            sim.run(steps, progress=False, out_dir=a.run_dir, frames=4, stop_at=a.stop_at)
        else:
            sim.step(steps)
    extra = {}
    if comm is not None:
        counts = comm.gather(len(sim._records["id"]) if sim._records else 0, root=0)
        first = comm.gather(sim.initial_owned, root=0)
        paths = comm.gather((sim.exchanges, sim.refreshes, sim.migrations), root=0)
        dropped = sim._dropped_candidates()  # collective
        extra = {"owned": np.asarray(counts or [0]), "initial_owned": np.asarray(first or [0]), "rebalances": np.asarray(sim.rebalances), "paths": np.asarray(paths or [(0, 0, 0)]), "dropped": np.asarray(dropped)}
    else:
        con = next((s for s in sim.solver.stages if s.name == "contacts"), None)
        mag = next((s for s in sim.solver.stages if s.name == "magnetics"), None)
        extra = {
            "touching": np.asarray(int(con.contact_count.numpy().sum()) if con is not None else 0),
            "near": np.asarray(int(mag.dipoles.neighbor_count.numpy().sum()) if mag is not None and mag.dipoles is not None else 0),
            "dropped": np.asarray(sim._dropped_candidates()),
        }
    snap = sim.snapshot()
    if comm is None or comm.Get_rank() == 0:
        save(a.out, snap, extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
