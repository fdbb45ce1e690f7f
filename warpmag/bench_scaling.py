"""The scaling benchmark: the full step on settled layers of bar_magnet's filings at N = 1e4 .. 1e7.

``warpmag bench --scaling [--sizes 1e4 1e6] [--device cuda:0] [--output scaling.json]``

Each case lays N of the scene's filings flat on its plate, in chains along x (tip to tip, each
contact an overlap of 2 % of the minor semi-axis along the axis, headings jittered by
+-0.5 degrees: wider and the tips slide past each other), the rows spaced so that the layer has the scene's own density (filings per area
of strewing region; the plate and region grown with sqrt(N), ``bench.scaled_scene``); every
stage the scene enables runs (magnetization, charge-pair near field, contacts, plate,
integration). Per case it reports:

* ms per step of the whole step (captured graphs on CUDA) and particle-steps/s;
* ms per step of each stage run alone, and on CUDA of each kernel (Warp's CUDA-event timing);
* memory: bytes of every Warp array the simulation holds, per particle, and on CUDA the
  device memory in use after construction;
* per kernel, the bytes its array arguments hold per particle, and of those its per-particle
  (1-D) arrays', each read or written once: a lower bound of its traffic (the mostly empty
  slot lists and the neighbour gathers' repeated reads left out); the floor time those bytes
  take at the card's copy bandwidth (measured in the same run), and the efficiency floor /
  time, a lower bound of the fraction of bandwidth the kernel reaches.

JSON out, and a short table at the end. Timings are from ``wp.synchronize_device`` brackets.

Not yet a settled layer: the laid chains relax within tens of steps (at 1e4 filings on the CPU,
2026-12-22: touching partners per filing 1.97 after 10 steps, 0.15 after 70; pairs past the
capsule test 1.0 and 0.39), with or without a 5 mT holding field along the chains and with
overlaps from 2 % down to 0.01 % of c; the report gives both counts (``*_start`` and at the
end). ``--from-run TRAJECTORY`` takes a settled layer instead: the resting filings of a run's
last frame tiled over the grown plate (:func:`layer_from_run`; ``benchmarks/gpu_session.sh
settled`` runs bar_magnet at full size and tiles it to 1e6 and 1e7). How still that layer stays
while timed is not measured yet (it needs a settled full-size run: minutes on a GPU).
"""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np
import warp as wp

SIZES = [10_000, 100_000, 1_000_000, 10_000_000]


def settled_layer(scene, n: int, seed: int = 0, density: float = 1.0, order: str = "shuffled"):
    """Positions, quaternions (x, y, z, w) and semi-axes of ``n`` of the scene's filings lying in
    chains on its plate (see the module docstring); ``density`` multiplies the rows per width.
    ``order``: ``"shuffled"`` (particle index unrelated to place), ``"rows"`` (row by row, tip
    to tip: neighbours in space are neighbours in memory) or ``"zorder"`` (along the Z-order
    curve of the plate's cells, as strewing numbers filings)."""
    from .strew import sample_shapes

    rng = np.random.default_rng(seed)
    # sorted by thickness c: neighbours in a chain then lie at the same height (tips meet, as a
    # chain's do on the glass), not offset by up to c_max - c_min, far more than a tip's radius
    axes = sample_shapes(scene, n, rng)
    axes = axes[np.argsort(axes[:, 2], kind="stable")]
    x0, x1 = scene.strew.x or (-0.5 * scene.plate.size[0], 0.5 * scene.plate.size[0])
    y0, y1 = scene.strew.y or (-0.5 * scene.plate.size[1], 0.5 * scene.plate.size[1])
    width = x1 - x0
    overlap = 0.02 * axes[:, 2]
    # each filing takes 2a - overlap of its row; rows of equal length, their count from the density
    length = 2.0 * axes[:, 0] - overlap
    rows = max(1, int(np.ceil(length.sum() / width * density)))  # no row longer than the region
    rows = min(rows, n)
    row = np.minimum((np.cumsum(length) / (length.sum() / rows)).astype(np.int64), rows - 1)
    start = np.searchsorted(row, np.arange(rows))
    x = np.empty(n)
    for r in range(rows):  # within a row: centres one half-length after the previous tip
        a = axes[start[r] : (start[r + 1] if r + 1 < rows else n), 0]
        o = overlap[start[r] : (start[r + 1] if r + 1 < rows else n)]
        if a.size == 0:
            continue
        tips = np.cumsum(2.0 * a - o)
        x[start[r] : start[r] + a.size] = x0 + tips - a
    dy = (y1 - y0) / rows
    y = y0 + (row + 0.5) * dy
    z = scene.plate.z + axes[:, 2]
    ang = np.radians(rng.uniform(-0.5, 0.5, n))
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(ang / 2), np.cos(ang / 2)], 1)
    pos = np.stack([x, y, z], 1)
    if order == "shuffled":  # memory order unrelated to space
        perm = rng.permutation(n)
        pos, quat, axes = pos[perm], quat[perm], axes[perm]
    elif order == "zorder":  # as strewing numbers filings
        from .reorder import zorder_permutation

        perm = zorder_permutation(pos, scene.plate.size, 2.0 * float(axes[:, 0].max()))
        pos, quat, axes = pos[perm], quat[perm], axes[perm]
    elif order != "rows":
        raise ValueError(f"settled_layer: order must be 'shuffled', 'rows' or 'zorder', got {order!r}")
    return pos, quat, axes


def layer_from_run(trajectory, scene, n: int):
    """Positions, quaternions (x, y, z, w) and semi-axes of ``n`` filings tiled from a run's last
    frame: the filings resting on the plate (centre below plate z + 2 of their largest semi-axis)
    are copied on a square lattice of tiles, each shifted by the run's strewing region (the
    bounding box of the resting filings, plus one largest semi-axis of gap), tiles taken in order
    of distance from the plate's centre, and the first ``n`` filings kept. The copies keep the
    run's chains, piles and resting overlaps, so the layer is settled where the laid chains of
    :func:`settled_layer` relax; far from the magnet the tiles rest in a weaker field (the scene
    grows its plate, not its magnet). Deterministic for a given trajectory."""
    from .io.h5md import read_h5md_frame

    pos, quat, axes, _, _ = read_h5md_frame(trajectory, -1)
    pos, quat, axes = (np.asarray(a, dtype=np.float64) for a in (pos, quat, axes))
    z0 = float(scene.plate.z)
    rest = pos[:, 2] < z0 + 2.0 * axes.max(axis=1)
    if not rest.any():
        raise ValueError(f"{trajectory}: no filing rests on the plate in its last frame (nothing to tile)")
    pos, quat, axes = pos[rest], quat[rest], axes[rest]
    gap = float(axes.max())
    lo, hi = pos[:, :2].min(axis=0) - 0.5 * gap, pos[:, :2].max(axis=0) + 0.5 * gap
    size = hi - lo
    centre = 0.5 * (lo + hi)
    k = int(np.ceil(np.sqrt(n / len(pos)))) + 1
    tiles = [(i, j) for i in range(-k, k + 1) for j in range(-k, k + 1)]
    tiles.sort(key=lambda t: (t[0] ** 2 + t[1] ** 2, t[0], t[1]))
    need = int(np.ceil(n / len(pos)))
    out = []
    for i, j in tiles[:need]:
        shift = np.array([i * size[0], j * size[1], 0.0]) - np.array([centre[0], centre[1], 0.0])
        out.append(pos + shift)
    pos_t = np.concatenate(out)[:n]
    reps = len(out)
    return pos_t, np.tile(quat, (reps, 1))[:n], np.tile(axes, (reps, 1))[:n]


def _arrays(obj, seen=None, depth=0):
    """Every distinct wp.array reachable from ``obj``'s attributes (a few levels deep)."""
    seen = {} if seen is None else seen
    if depth > 4 or obj is None:
        return seen
    items = obj.items() if isinstance(obj, dict) else (enumerate(obj) if isinstance(obj, (list, tuple)) else vars(obj).items() if hasattr(obj, "__dict__") else ())
    for _, v in items:
        if isinstance(v, wp.array):
            seen[v.ptr if v.ptr else id(v)] = v
        elif isinstance(v, (dict, list, tuple)) or (hasattr(v, "__dict__") and type(v).__module__.startswith("warpmag")):
            _arrays(v, seen, depth + 1)
    return seen


def array_bytes(sim) -> int:
    """Bytes of the Warp arrays the simulation holds (model, state, solver and stages)."""
    found = {}
    for part in (sim.model, sim.wp_state, sim.solver, *sim.solver.stages):
        _arrays(part, found)
    return int(sum(a.capacity if a.capacity else a.size * wp.types.type_size_in_bytes(a.dtype) for a in found.values()))


def launch_arrays(arg) -> list:
    """The arrays a launch argument passes: the argument itself, or a struct's array fields."""
    if isinstance(arg, wp.array):
        return [arg]
    if wp.types.is_struct(arg):
        return [v for v in (getattr(arg, name) for name in arg._cls.vars) if isinstance(v, wp.array)]
    return []


def launch_bytes(sim) -> dict[str, dict]:
    """Per kernel of one step: launches, the bytes its array arguments hold (a struct argument's
    arrays included; summed over launches), and of those the 1-D arrays' (``dense_bytes``): the
    per-particle arrays that each thread reads or writes once. The per-particle slot lists (2-D)
    are mostly empty, so ``bytes`` overstates their traffic; ``dense_bytes`` leaves them and the
    neighbour gathers' repeated reads out, so it is a lower bound of the traffic and its floor a
    lower bound of the time."""
    rec: dict[str, dict] = defaultdict(lambda: {"launches": 0, "bytes": 0, "dense_bytes": 0})
    real = wp.launch

    def spy(kernel, dim=0, inputs=(), outputs=(), *args, **kw):
        name = getattr(kernel, "key", str(kernel))
        r = rec[name]
        r["launches"] += 1
        for a in (x for arg in list(inputs) + list(outputs) for x in launch_arrays(arg)):
            b = a.size * wp.types.type_size_in_bytes(a.dtype)
            r["bytes"] += b
            if a.ndim == 1:  # per-particle arrays each thread reads or writes once
                r["dense_bytes"] += b
        return real(kernel, dim, inputs, outputs, *args, **kw)

    wp.launch = spy
    try:
        sim.solver.step(sim.wp_state)
        wp.synchronize_device(sim.device)
    finally:
        wp.launch = real
    return dict(rec)


def copy_bandwidth(device, nbytes: int = 1 << 30) -> float:
    """Device-to-device copy bandwidth [B/s] (read + write counted), median of 5."""
    n = nbytes // 4
    a = wp.zeros(n, dtype=wp.float32, device=device)
    b = wp.zeros(n, dtype=wp.float32, device=device)
    wp.copy(b, a)
    ts = []
    for _ in range(5):
        wp.synchronize_device(device)
        t0 = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device(device)
        ts.append(time.perf_counter() - t0)
    return 2.0 * n * 4 / float(np.median(ts))


def kernel_times(sim, reps: int) -> dict[str, float]:
    """CUDA: ms per step of each kernel (and Warp's built-in kernels: sort, scan, hash grid)."""
    if not wp.get_device(sim.device).is_cuda:
        return {}
    wp.synchronize_device(sim.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN)
    for _ in range(reps):
        sim.solver.step(sim.wp_state)
    results = wp.timing_end()
    out: dict[str, float] = defaultdict(float)
    for r in results:
        out[r.name] += r.elapsed / reps
    return dict(out)


def _is_kernel(timing_name: str, kernel: str) -> bool:
    """Whether a ``wp.timing_end`` record (``"forward kernel <key>_<hash>"``) is of ``kernel``
    (the launched kernel's key, as :func:`launch_bytes` counts it)."""
    name = timing_name.removeprefix("forward kernel ")
    if name == timing_name:
        return False  # a built-in kernel (sort, scan, hash grid)
    stem, _, suffix = name.rpartition("_")
    return stem == kernel and len(suffix) == 8 and all(c in "0123456789abcdef" for c in suffix)


def run_scaling_case(n: int, device: str, steps: int = 50, seed: int = 0, density: float = 1.0, scene_name: str = "bar_magnet", order: str = "shuffled", sort_every: int = 0, from_run=None) -> dict:
    """Build the layer of ``n`` filings (laid chains, or tiled from the run ``from_run``: a
    trajectory file; :func:`layer_from_run`), time the step, its stages and kernels, account bytes."""
    from .bench_common import _provenance, scaled_scene, stage_times
    from .simulation import Simulation

    scene = scaled_scene(scene_name, n, {"simulation.sort_every": int(sort_every)})
    if from_run is None:
        pos, quat, axes = settled_layer(scene, n, seed, density, order)
    else:
        pos, quat, axes = layer_from_run(from_run, scene, n)
        # the plate grown to hold the tiles (with a margin of a tenth), not the scene's sqrt(N) growth
        span = 2.2 * float(np.abs(pos[:, :2]).max())
        scene = scaled_scene(scene_name, n, {"simulation.sort_every": int(sort_every), "plate.size": [max(span, scene.plate.size[0]), max(span, scene.plate.size[1])]})
    dev = wp.get_device(device)
    free0 = dev.free_memory if dev.is_cuda else 0
    t0 = time.perf_counter()
    sim = Simulation.from_arrays(scene, pos, quat, axes, device=device)
    wp.synchronize_device(device)
    build_s = time.perf_counter() - t0
    out = {"n": sim.particle_count, "scene": scene_name, "layer": "laid" if from_run is None else f"tiled from {from_run}", "density": density, "order": order, "sort_every": int(sort_every), "device": dev.name, "build_s": build_s}
    contacts = next((s for s in sim.solver.stages if s.name == "contacts"), None)
    out["grids"] = "shared" if contacts is not None and contacts.grid_source is not None else "own"  # bench --grids
    t0 = time.perf_counter()
    sim.step(min(10, steps))
    wp.synchronize_device(device)
    out["jit_s"] = time.perf_counter() - t0
    if contacts is not None:  # the laid layer relaxes over the steps (see the module docstring)
        out["touching_per_particle_start"] = float(contacts.contact_count.numpy().mean())
        out["pairs_per_particle_start"] = float(contacts._pair_total.numpy()[0]) / n
    t0 = time.perf_counter()
    sim.step(steps)
    wp.synchronize_device(device)
    wall = time.perf_counter() - t0
    out["step_ms"] = wall / steps * 1e3
    out["particle_steps_per_s"] = steps / wall * n
    reps = max(1, min(steps, 10))
    out["stages_ms"] = stage_times(sim, reps)
    out["array_bytes_per_particle"] = array_bytes(sim) / n
    if dev.is_cuda:
        out["device_bytes_per_particle"] = (free0 - dev.free_memory) / n
    if contacts is not None:
        out["touching_per_particle"] = float(contacts.contact_count.numpy().mean())
        out["pairs_per_particle"] = float(contacts._pair_total.numpy()[0]) / n  # past the capsule test: the narrow phase's work
        out["contact_lists_grown"] = list(contacts.growth_log)
    mag = next((s for s in sim.solver.stages if s.name == "magnetics"), None)
    if mag is not None and mag.dipoles is not None and mag.dipoles.neighbor_count is not None:
        out["near_set_per_particle"] = float(mag.dipoles.neighbor_count.numpy().mean())
    kb = launch_bytes(sim)
    kt = kernel_times(sim, reps)
    bw = copy_bandwidth(device) if dev.is_cuda else None
    out["copy_bandwidth_GBps"] = bw / 1e9 if bw else None
    kernels = {}
    for name, r in kb.items():
        k = {"launches_per_step": r["launches"], "bytes_per_particle": r["bytes"] / n, "dense_bytes_per_particle": r["dense_bytes"] / n}
        t = sum(v for key, v in kt.items() if _is_kernel(key, name))
        if t > 0:
            k["ms"] = t
            k["floor_ms"] = r["dense_bytes"] / bw * 1e3
            k["efficiency"] = k["floor_ms"] / t
        kernels[name] = k
    out["kernels"] = kernels
    out["builtin_kernels_ms"] = {k: v for k, v in kt.items() if not any(_is_kernel(k, name) for name in kb)}
    out["provenance"] = _provenance(device)
    return out


def print_table(results: list[dict]):
    print(f"{'N':>10s} {'ms/step':>9s} {'p-steps/s':>10s} {'B/particle':>10s}  stages ms")
    for r in results:
        st = ", ".join(f"{k} {v:.3f}" for k, v in r["stages_ms"].items())
        print(f"{r['n']:>10,d} {r['step_ms']:9.3f} {r['particle_steps_per_s']:10.3g} {r['array_bytes_per_particle']:10.0f}  {st}")
    for r in results:
        ks = sorted(((k, v) for k, v in r["kernels"].items() if "ms" in v), key=lambda kv: -kv[1]["ms"])[:6]
        if ks:
            print(f"N = {r['n']:,d}: slowest kernels (ms, per-particle bytes, efficiency against {r['copy_bandwidth_GBps']:.0f} GB/s)")
            for k, v in ks:
                print(f"  {k[:48]:48s} {v['ms']:8.3f} {v['dense_bytes_per_particle']:8.0f} {v['efficiency']:7.3f}")
