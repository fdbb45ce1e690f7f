"""Distributed runs: strong and weak scaling over MPI ranks, exchange time, ghosts, load balance.

    python benchmarks/bench_distributed.py --device cpu --ranks 1 2 4 --n 2000 --steps 20
    python benchmarks/bench_distributed.py --weak --n 1000 ...        # n filings per rank
    python benchmarks/bench_distributed.py --far fft ...              # with the far field
    python benchmarks/bench_distributed.py --from-run out/wires/trajectory.h5 --ranks 2 4 8   # RCB against METIS

Each case starts ``mpiexec -n K`` on this script (``--worker``), which steps a scene scaled to
N filings (``warpmag.bench.scaled_scene``: the scene's own density) as a settled layer
(``warpmag.bench_scaling.settled_layer``) and reports, per step: the wall time, the slowest
rank's exchange and compute time, the ghosts' share of the particles held, the imbalance
(max/mean) of the ranks' compute time and of their measured cost, the far field's cell bytes,
and, with pymetis installed, the imbalance and ghost count of a METIS partition of the same
weighted column graph next to the recursive bisection's. K = 1 also times the single-rank
solver without the distributed path (``single_ms``), the baseline of every ratio.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.append(str(Path(__file__).resolve().parents[1]))

import numpy as np

from benchmarks import harness


def _case(scene_name: str, n: int, far: str):
    from warpmag.bench import scaled_scene
    from warpmag.bench_scaling import settled_layer
    from warpmag.state import Snapshot

    over = {} if far == "none" else {"magnetics.far_field": far}
    scene = scaled_scene(scene_name, n, over)
    pos, quat, axes = settled_layer(scene, n, seed=1)
    z = np.zeros_like(pos)
    return scene, Snapshot(0, 0.0, pos, quat, z, z, z, axes)


def metis_compare(dec, cost: np.ndarray, cols_of_particles: np.ndarray) -> dict:
    """Imbalance and ghost particles of RCB (``dec``) and of a METIS partition of the same
    column graph (vertices: columns weighted by cost; edges: neighbouring columns weighted by
    their particles); ghosts counted as a particle within ``ghost_cells`` of another part."""
    try:
        import pymetis
    except ImportError:
        return {}
    nx, ny = cost.shape
    k = dec.ranks
    counts = np.zeros((nx, ny))
    np.add.at(counts, (cols_of_particles[:, 0], cols_of_particles[:, 1]), 1.0)
    idx = np.arange(nx * ny).reshape(nx, ny)
    xadj, adj, ew = [0], [], []
    for i in range(nx):
        for j in range(ny):
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                a, b = i + di, j + dj
                if 0 <= a < nx and 0 <= b < ny:
                    adj.append(int(idx[a, b]))
                    ew.append(int(counts[i, j] + counts[a, b]) + 1)
            xadj.append(len(adj))
    vw = [int(v) + 1 for v in np.rint(cost).reshape(-1)]
    _, parts = pymetis.part_graph(k, adjacency=pymetis.CSRAdjacency(xadj, adj), eweights=ew, vweights=vw)
    metis_owner = np.asarray(parts).reshape(nx, ny)

    def quality(owner):
        loads = np.array([cost[owner == r].sum() for r in range(k)])
        g = dec.ghost_cells
        ghosts = 0
        for r in range(k):
            mine = owner == r
            near = np.zeros_like(mine)
            for di in range(-g, g + 1):
                for dj in range(-g, g + 1):
                    near |= np.roll(np.roll(mine, di, 0), dj, 1)  # columns within g of part r
            ghosts += int(counts[near & ~mine].sum())
        return float(loads.max() / max(loads.mean(), 1e-30)), ghosts

    rcb_imb, rcb_ghosts = quality(dec.owner_map())
    m_imb, m_ghosts = quality(metis_owner)
    return {"rcb_imbalance": rcb_imb, "rcb_ghosts": rcb_ghosts, "metis_imbalance": m_imb, "metis_ghosts": m_ghosts}


def partition_compare(trajectory: str, ranks: list[int], device: str) -> list[dict]:
    """RCB against METIS on a run's last frame (no MPI): the particles' cost measured by one
    single-rank step from that frame, per column of the scene's decomposition, cut for each K."""
    import warp as wp

    wp.config.quiet = True
    from warpmag.distributed.decomposition import Decomposition
    from warpmag.distributed.local import LocalProblem
    from warpmag.distributed.simulation import ghost_columns
    from warpmag.io.h5md import read_h5md_frame, read_scene
    from warpmag.state import Snapshot

    scene = read_scene(trajectory)
    pos, quat, axes, step, _ = read_h5md_frame(trajectory, -1)
    pos, quat, axes = (np.asarray(a, dtype=np.float64) for a in (pos, quat, axes))
    z = np.zeros_like(pos)
    snap = Snapshot(step, 0.0, pos, quat, z, z, z, axes)
    prob = LocalProblem.from_snapshot(scene, snap, np.arange(len(pos)), device, float(axes[:, 0].max()), len(pos))
    prob.step()
    cell, ghost = ghost_columns(prob)
    cost = prob.costs()
    rows = []
    for k in ranks:
        dec = Decomposition.for_plate(scene.plate.size, cell, k, ghost)
        cols = dec.columns(pos)
        hist = dec.histogram(cols, cost)
        dec = dec.rebalanced(np.rint(hist).astype(np.int64))
        row = {"ranks": k, "n": len(pos), "frame_step": step, "columns": list(dec.shape), "ghost_cells": ghost,
               "uniform_imbalance": Decomposition.for_plate(scene.plate.size, cell, k, ghost).imbalance(hist)}
        row.update(metis_compare(dec, hist, cols))
        rows.append(row)
    return rows


def worker(args) -> int:
    import warp as wp

    wp.config.quiet = True
    from warpmag.distributed import DistributedSimulation, world
    from warpmag.simulation import Simulation

    comm = world()
    scene, snap = _case(args.scene, args.n, args.far)
    row = {"n": len(snap.positions), "ranks": 1 if comm is None else comm.Get_size(), "scene": args.scene, "far": args.far}
    if comm is None:
        from mpi4py import MPI

        comm1 = MPI.COMM_WORLD
        sim = Simulation(scene, device=args.device, _initial=snap)
        sim.step(2)
        with harness.timer(args.device) as t:
            sim.step(args.steps)
        row["single_ms"] = t.seconds / args.steps * 1e3
        comm = comm1
    sim = DistributedSimulation(scene, device=args.device, comm=comm, _initial=snap, balance_every=args.balance_every, refresh_ghosts=not args.no_refresh, ghost_skin=args.skin)
    sim.step(2)
    c0, k0, h0 = sim.comm_s, sim.compute_s, list(sim._held)
    e0, r0, y0, m0 = sim.exchanges, sim.refreshes, sim.comm_bytes, sim.migrations
    b0 = sim._cells.bytes if sim._cells is not None else 0
    comm.Barrier()
    t0 = time.perf_counter()
    sim.step(args.steps)
    comm.Barrier()
    wall = time.perf_counter() - t0
    mine = {"exchange": (sim.comm_s - c0) / args.steps, "compute": (sim.compute_s - k0) / args.steps, "owned": sim._held[0] - h0[0], "ghosts": sim._held[1] - h0[1],
            "cell_bytes": ((sim._cells.bytes if sim._cells is not None else 0) - b0) / args.steps,
            "row_bytes": (sim.comm_bytes - y0) / args.steps, "exchanges": sim.exchanges - e0, "refreshes": sim.refreshes - r0, "migrations": sim.migrations - m0}
    allr = comm.gather(mine, root=0)
    # the cost map of the last step, for the partition comparison
    rec = sim._records or {}
    dec = sim.decomposition
    local = np.zeros(dec.shape)
    cols = dec.columns(rec["state/pos"]) if rec else np.zeros((0, 2), dtype=np.int64)
    if rec:
        np.add.at(local, (cols[:, 0], cols[:, 1]), sim._problem.costs()[sim._owned])
    cost = comm.reduce(local, root=0)
    all_cols = comm.gather(cols, root=0)
    if comm.Get_rank() != 0:
        return 0
    comp = np.array([r["compute"] for r in allr])
    owned = sum(r["owned"] for r in allr)
    ghosts = sum(r["ghosts"] for r in allr)
    row.update(
        ms_per_step=wall / args.steps * 1e3,
        exchange_ms=max(r["exchange"] for r in allr) * 1e3,
        compute_ms=float(comp.max()) * 1e3,
        compute_imbalance=float(comp.max() / comp.mean()) if comp.mean() > 0 else 1.0,
        cost_imbalance=dec.imbalance(cost),
        ghost_fraction=ghosts / max(owned + ghosts, 1),
        cell_bytes_per_step=sum(r["cell_bytes"] for r in allr),
        row_bytes_per_step=sum(r["row_bytes"] for r in allr),
        refreshed_steps=allr[0]["refreshes"],
        exchanged_steps=allr[0]["exchanges"],
        owner_changes=allr[0]["migrations"],
        skin=args.skin,
        ghost_cells=dec.ghost_cells,
        columns=list(dec.shape),
    )
    row["exchange_share"] = row["exchange_ms"] / row["ms_per_step"]
    if row["ranks"] > 1:
        row.update(metis_compare(dec, cost, np.concatenate(all_cols)))
    Path(args.worker).write_text(json.dumps(row))
    return 0


def main(argv=None) -> int:
    p = harness.parser(__doc__)
    p.add_argument("--ranks", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--n", type=int, default=2000, help="filings (per rank with --weak)")
    p.add_argument("--weak", action="store_true", help="n filings per rank (weak scaling); default: n in all (strong)")
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--scene", default="bar_magnet")
    p.add_argument("--far", default="none", choices=["none", "cells", "fft"], help="the far field (default: none, the shipped scenes' setting)")
    p.add_argument("--balance-every", type=int, default=10)
    p.add_argument("--no-refresh", action="store_true", help="every step through the full exchange (no in-place ghost refresh)")
    p.add_argument("--skin", type=int, default=1, help="ghost skin in columns (DistributedSimulation's ghost_skin)")
    p.add_argument("--from-run", metavar="TRAJECTORY", help="compare RCB with METIS on this run's last frame for each --ranks (no MPI)")
    p.add_argument("--worker", help=argparse_hidden())
    args = p.parse_args(argv)
    if args.worker:
        return worker(args)
    device = harness.setup(args)
    if args.from_run:
        rows = partition_compare(args.from_run, args.ranks, device)
        cols = [harness.Column("ranks", "ranks", "d"), harness.Column("N", "n", ",d"), harness.Column("equal areas", "uniform_imbalance", ".2f"),
                harness.Column("RCB imb", "rcb_imbalance", ".2f"), harness.Column("RCB ghosts", "rcb_ghosts", ",d"),
                harness.Column("METIS imb", "metis_imbalance", ".2f"), harness.Column("METIS ghosts", "metis_ghosts", ",d")]
        harness.print_table(rows, cols, title=f"partitions of the measured cost, {args.from_run} (last frame)")
        harness.write_json(args.json, rows, harness.provenance(device, args))
        return 0
    mpiexec = shutil.which("mpiexec", path=str(Path(sys.executable).parent)) or shutil.which("mpiexec")
    if mpiexec is None:
        print("bench_distributed: no mpiexec (pip install 'warpmag[mpi]')", file=sys.stderr)
        return 2
    rows = []
    for k in args.ranks:
        n = args.n * k if args.weak else args.n
        out = Path(f"/tmp/bench_distributed_{k}_{n}_{time.time_ns()}.json")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--device", device, "--n", str(n), "--steps", str(args.steps), "--scene", args.scene,
               "--far", args.far, "--balance-every", str(args.balance_every), "--worker", str(out)] + (["--no-refresh"] if args.no_refresh else []) + ["--skin", str(args.skin)]
        if k > 1:
            cmd = [mpiexec, "-n", str(k), *cmd]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0 or not out.exists():
            print(f"bench_distributed: {k} ranks failed:\n{r.stderr[-2000:]}", file=sys.stderr)
            return 1
        rows.append(json.loads(out.read_text()))
        out.unlink()
    base = next((r for r in rows if r["ranks"] == 1), None)
    for r in rows:
        if base is not None:
            ideal = base["ms_per_step"] * (1.0 if args.weak else 1.0 / r["ranks"])
            r["efficiency"] = ideal / r["ms_per_step"]
            r["vs_single_rank_solver"] = r["ms_per_step"] / base["single_ms"] * (1.0 / r["ranks"] if args.weak else 1.0)
    cols = [harness.Column("ranks", "ranks", "d"), harness.Column("N", "n", ",d"), harness.Column("ms/step", "ms_per_step", ".2f"),
            harness.Column("exch ms", "exchange_ms", ".2f"), harness.Column("comp ms", "compute_ms", ".2f"), harness.Column("eff", "efficiency", ".2f"),
            harness.Column("ghosts", "ghost_fraction", ".3f"), harness.Column("imb cost", "cost_imbalance", ".2f"), harness.Column("imb time", "compute_imbalance", ".2f"),
            harness.Column("cell B/step", "cell_bytes_per_step", ",.0f"), harness.Column("row B/step", "row_bytes_per_step", ",.0f"),
            harness.Column("refreshed", "refreshed_steps", "d")]
    harness.print_table(rows, cols, title=f"{'weak' if args.weak else 'strong'} scaling, {args.scene}, far field {args.far}, on {device}")
    if base is not None:
        print(f"single-rank solver without the distributed path: {base['single_ms']:.2f} ms/step")
    for r in rows:
        if "metis_imbalance" in r:
            print(f"{r['ranks']} ranks: RCB imbalance {r['rcb_imbalance']:.2f} ghosts {r['rcb_ghosts']}; METIS {r['metis_imbalance']:.2f} ghosts {r['metis_ghosts']}")
    harness.write_json(args.json, rows, harness.provenance(device, args))
    return 0


def argparse_hidden():
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    sys.exit(main())
