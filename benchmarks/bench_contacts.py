"""Contact-phase benchmark: dense monolayers of needles on the plate.

For each N: contact candidates and touching pairs per particle, time per step of the hash-grid
build, of the full contact kernel (broad phase + bounding spheres + capsule prefilter + float64
separation test + overlap measure + forces; each pair once, then a gather) for each overlap method, of the one-kernel variant (each pair evaluated by both its particles), of a broad-phase
only variant (bounding spheres + capsule prefilter, no narrow phase), and the depth error of Perram-Wertheim and descent against the refined
depth (limits 30 / 20). Also the Newton's-third-law discrepancy a non-canonical pair order would
leave (each thread evaluating (i, j) in its own order).

The monolayer: needles (semi-axes a : b = aspect : 1, c = b) lying flat at z = c on a lattice
with spacing 0.995 of the touching distance along and across, orientations jittered by +-10
degrees, sizes scaled by a factor log-uniform in [1/spread, spread]: a settled layer with ~1e-3 c
overlaps (the overlaps of a settled pile are Hertz-small).

Usage:
    python benchmarks/bench_contacts.py --device cpu --n 2000 5000 10000 [--spread 2] [--order lattice shuffled] [--json out.json]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import warp as wp

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402


def monolayer(n: int, aspect: float, spread: float, rng: np.random.Generator, b0: float = 0.05e-3, jitter: float = 10.0):
    """Positions, quaternions and semi-axes of a dense flat layer of n needles."""
    scale = np.exp(rng.uniform(-np.log(spread), np.log(spread), n)) if spread > 1 else np.ones(n)
    axes = np.stack([aspect * b0 * scale, b0 * scale, b0 * scale], 1)
    a_lat, b_lat = aspect * b0 * spread, b0 * spread  # lattice for the largest size
    nx = int(np.ceil(np.sqrt(n * b_lat / a_lat)))
    ny = int(np.ceil(n / nx))
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    ix, iy = ix.ravel()[:n], iy.ravel()[:n]
    sx, sy = 2 * a_lat * 0.995, 2 * b_lat * 0.995
    pos = np.stack([(ix - nx / 2) * sx + 0.5 * sx * (iy % 2), (iy - ny / 2) * sy, axes[:, 2]], 1)
    ang = np.radians(rng.uniform(-jitter, jitter, n))
    quat = np.stack([np.zeros(n), np.zeros(n), np.sin(ang / 2), np.cos(ang / 2)], 1)
    return pos, quat, axes, (nx * sx, ny * sy)


def _time(fn, device, repeat):
    return harness.time_call(fn, device, repeat=repeat, warmup=1, stat="median")


def run_case(n: int, aspect: float, spread: float, device: str, repeat: int, seed: int = 42, order: str = "lattice", jitter: float = 10.0) -> dict:
    import warpmag
    from warpmag.stages.contacts import CONTACT_METHODS
    from warpmag.geometry import ellipsoid_overlap
    from warpmag.kernels import contact as kcontact
    from warpmag.kernels import reference as kref
    from warpmag.reference.contacts import one_kernel_launch
    from warpmag.scene import parse_scene

    rng = np.random.default_rng(seed)
    pos, quat, axes, extent = monolayer(n, aspect, spread, rng, jitter=jitter)
    if order == "shuffled":  # memory order unrelated to space, as in a freshly strewn run
        perm = rng.permutation(n)
        pos, quat, axes = pos[perm], quat[perm], axes[perm]
    size = [2 * extent[0] + 0.01, 2 * extent[1] + 0.01]
    scene = parse_scene(f"[plate]\nsize = {size}\n[physics]\nmagnetism = false\n", path="<bench_contacts>")
    sim = warpmag.Simulation.from_arrays(scene, pos, quat, axes, device=device)
    model, state = sim.model, sim.wp_state
    stage = next(s for s in sim.solver.stages if s.name == "contacts")
    out = {"n": n, "aspect": aspect, "spread": spread, "order": order, "jitter_deg": jitter}

    out["grid_build_us"] = 1e6 * _time(lambda: stage.build_grid(state), device, repeat)
    cand = wp.zeros(n, dtype=wp.int32, device=device)
    caps = wp.zeros(n, dtype=wp.int32, device=device)

    sep = wp.zeros(n, dtype=wp.int32, device=device)

    def broad(separation_test=0):
        wp.launch(
            kref.count_contact_candidates,
            dim=n,
            inputs=[stage.grid.id, stage.cell, model.particle_axes, separation_test, state.particle_pos, state.particle_quat],
            outputs=[cand, caps, sep],
            device=device,
        )

    out["broad_only_us"] = 1e6 * _time(broad, device, repeat)
    out["separation_test_us"] = 1e6 * _time(lambda: broad(1), device, repeat)
    out["candidates_per_particle"] = float(cand.numpy().mean())
    out["capsule_pass_per_particle"] = float(caps.numpy().mean())
    for name, code in CONTACT_METHODS.items():
        out[f"kernel_{name}_us"] = 1e6 * _time(lambda code=code: stage.launch(model, state, code), device, repeat)
    # the one-kernel variant (both particles of a pair evaluate it) for the default measure
    out["kernel_depth_onekernel_us"] = 1e6 * _time(lambda: one_kernel_launch(stage, model, state, CONTACT_METHODS["depth"]), device, repeat)
    out["touching_per_particle"] = float(stage.contact_count.numpy().mean())
    if wp.get_device(device).is_cuda:
        from tools.kernel_resources import kernel_resources

        out["kernel_resources"] = kernel_resources(
            [kref.count_contact_candidates, kcontact.find_contact_candidates, kcontact.pair_list_kernel(CONTACT_METHODS['depth']), kcontact.pair_list_kernel(CONTACT_METHODS['depth'], True), kcontact.pair_list_kernel(CONTACT_METHODS['perram_wertheim']), kcontact.gather_contact_pair_list, kref.eval_contact_ellipsoid], device
        )

    # touching pairs (host KD-tree over bounding spheres, then the narrow phase)
    from scipy.spatial import cKDTree

    pairs = cKDTree(pos).query_pairs(2 * axes[:, 0].max(), output_type="ndarray")
    pairs = pairs[np.linalg.norm(pos[pairs[:, 0]] - pos[pairs[:, 1]], axis=1) < axes[pairs[:, 0], 0] + axes[pairs[:, 1], 0]]
    i, j = pairs[:, 0], pairs[:, 1]
    args = (pos[i], quat[i], axes[i], pos[j], quat[j], axes[j])
    cfg = scene.contact
    ref = ellipsoid_overlap(*args, device=device, method="depth", pw_iter_max=30, newton_iter_max=20, closest_points=False)
    touch = ~ref.separated & (ref.depth > 1e-4 * np.minimum(axes[i, 2], axes[j, 2]))
    for name in ("perram_wertheim", "descent", "depth"):
        r = ellipsoid_overlap(*args, device=device, method=name, pw_iter_max=cfg.pw_iter_max, newton_iter_max=cfg.newton_iter_max, descent_iter_max=cfg.descent_iter_max, closest_points=False)
        err = np.abs(r.depth[touch] - ref.depth[touch]) / ref.depth[touch]
        ang = np.degrees(np.arccos(np.clip(np.sum(r.normal[touch] * ref.normal[touch], 1), -1, 1)))
        out[f"{name}_depth_err_median"] = float(np.median(err)) if err.size else 0.0
        out[f"{name}_depth_err_p95"] = float(np.percentile(err, 95)) if err.size else 0.0
        out[f"{name}_normal_err_p95_deg"] = float(np.percentile(ang, 95)) if ang.size else 0.0
    # third law with each thread's own order: (A, B) vs (B, A)
    ab = ellipsoid_overlap(*args, device=device, method="depth", pw_iter_max=cfg.pw_iter_max, newton_iter_max=cfg.newton_iter_max, closest_points=False)
    ba = ellipsoid_overlap(pos[j], quat[j], axes[j], pos[i], quat[i], axes[i], device=device, method="depth", pw_iter_max=cfg.pw_iter_max, newton_iter_max=cfg.newton_iter_max, closest_points=False)
    both = touch & ~ab.separated & ~ba.separated
    # Hertz F ~ depth^1.5: relative force mismatch 1.5 x relative depth mismatch, plus the normal's angle
    dd = np.abs(ab.depth[both] - ba.depth[both]) / ab.depth[both]
    out["unordered_force_mismatch_p95"] = float(np.percentile(1.5 * dd, 95)) if dd.size else 0.0
    out["unordered_force_mismatch_max"] = float(np.max(1.5 * dd)) if dd.size else 0.0
    out["unordered_normal_mismatch_max_deg"] = float(np.degrees(np.arccos(np.clip(np.sum(ab.normal[both] * -ba.normal[both], 1), -1, 1))).max()) if dd.size else 0.0
    out["touching_pairs"] = int(touch.sum())
    out["deep_fraction"] = float(np.mean(ref.depth[touch] > 0.25 * np.minimum(axes[i, 2], axes[j, 2])[touch])) if touch.any() else 0.0
    return out


def main(argv=None):
    p = harness.parser(__doc__)
    p.add_argument("--n", type=int, nargs="+", default=[2000, 5000, 10000])
    p.add_argument("--aspect", type=float, default=5.0)
    p.add_argument("--spread", type=float, nargs="+", default=[1.0, 2.0], help="size spread factors (1: uniform sizes)")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--order", nargs="+", default=["lattice"], choices=["lattice", "shuffled"], help="particle memory order: lattice rows, or a random permutation")
    p.add_argument("--jitter", type=float, nargs="+", default=[10.0], help="orientation jitter [deg]: 10 sinks many tips deep into the next row (a quarter of the touching pairs deeper than 0.25 minor axes), 2 gives shallow contacts")
    args = p.parse_args(argv)
    args.device = harness.setup(args)
    rows = [run_case(n, args.aspect, s, args.device, args.repeat, order=o, jitter=jit) for jit in args.jitter for o in args.order for s in args.spread for n in args.n]
    def err(m):
        return lambda r: f"{r[m + '_depth_err_median']:.1e}/{r[m + '_depth_err_p95']:.1e}"

    cols = [
        harness.Column("N", "n", "d"),
        harness.Column("spread", "spread", ".1f"),
        harness.Column("order", "order"),
        harness.Column("jitter", "jitter_deg", ".0f"),
        harness.Column("cand/p", "candidates_per_particle", ".1f"),
        harness.Column("caps/p", "capsule_pass_per_particle", ".1f"),
        harness.Column("touch/p", "touching_per_particle", ".2f"),
        harness.Column("deep", "deep_fraction", ".2f"),
        harness.Column("grid us", "grid_build_us", ".0f"),
        harness.Column("broad us", "broad_only_us", ".0f"),
        harness.Column("broad + sep test us", "separation_test_us", ".0f"),
        harness.Column("depth us", "kernel_depth_us", ".0f"),
        harness.Column("depth 1-kernel us", "kernel_depth_onekernel_us", ".0f"),
        harness.Column("PW us", "kernel_perram_wertheim_us", ".0f"),
        harness.Column("descent us", "kernel_descent_us", ".0f"),
        harness.Column("PW err med/p95", err("perram_wertheim")),
        harness.Column("desc err med/p95", err("descent")),
        harness.Column("3rd-law max", "unordered_force_mismatch_max", ".1e"),
    ]
    harness.print_table(rows, cols)
    for r in rows[-1:]:
        if "kernel_resources" in r:
            from tools.kernel_resources import format_resources

            print(format_resources(r["kernel_resources"]))
    harness.write_json(args.json, rows, harness.provenance(args.device, args))


if __name__ == "__main__":
    main()
