"""Ellipsoid narrow phase: time per pair and error of each contact measure, and float32 vs float64.

Runs three parts on random touching / near pairs of several shapes (needles 20:1:1, discs
10:10:1, generic 3:2:1, spheres, needle-disc, 10:1 size ratio):

1. speed vs error: time per pair of the separation test (with and without the capsule
   prefilter), the descent (the paper's |q_a - q_b| and its projection on the normal,
   "descent_proj"), Perram-Wertheim and the refined depth at several iteration limits, and each measure's deviation from the true depth
   (the refined depth with generous limits, itself checked against scipy in tests/test_geometry.py);
2. separation precision: fraction of misclassified pairs vs gap / minor axis for the algebraic
   test in float32, mixed (frame float32, quartic + Sturm float64) and float64;
3. (in the JSON) the raw numbers and provenance.

Usage:
    python benchmarks/bench_overlap.py --device cpu --n 500 --json out.json
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import warp as wp
from scipy.spatial.transform import Rotation

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from warpmag.kernels import ellipsoid as ke  # noqa: E402

wp.set_module_options({"enable_backward": False})

SHAPES = {
    "needle": (20.0, 1.0, 1.0),
    "disc": (10.0, 10.0, 1.0),
    "generic": (3.0, 2.0, 1.0),
    "sphere": (1.0, 1.0, 1.0),
    "big": (10.0, 6.0, 3.0),
    "small": (1.0, 0.6, 0.3),
}
CASES = [("needle", "needle"), ("disc", "disc"), ("generic", "generic"), ("sphere", "sphere"), ("needle", "disc"), ("big", "small")]


@wp.kernel
def eval_separation_precision(
    # Pairs:
    pos_a: wp.array[wp.vec3],
    quat_a: wp.array[wp.quat],
    axes_a: wp.array[wp.vec3],
    pos_b: wp.array[wp.vec3],
    quat_b: wp.array[wp.quat],
    axes_b: wp.array[wp.vec3],
    # Options:
    mode: int,
    # Outputs:
    separated_out: wp.array[wp.int32],
):
    """Algebraic separation test in float32 (mode 0), frame float32 + quartic float64 (1), float64 (2)."""
    i = wp.tid()
    count = int(0)
    if mode == 0:
        q32, c32, det32 = ke.separation_frame(pos_b[i] - pos_a[i], quat_a[i], axes_a[i], quat_b[i], axes_b[i])
        b32, cc32, cd32, e32 = ke.separation_quartic(q32, c32, det32)
        count = ke.quartic_positive_root_count(b32, cc32, cd32, e32)
    elif mode == 1:
        qm, cm, detm = ke.separation_frame(pos_b[i] - pos_a[i], quat_a[i], axes_a[i], quat_b[i], axes_b[i])
        b64, cc64, cd64, e64 = ke.separation_quartic(wp.mat33d(qm), wp.vec3d(cm), wp.float64(detm))
        count = ke.quartic_positive_root_count(b64, cc64, cd64, e64)
    else:
        count = ke.ellipsoid_separation_root_count(pos_a[i], quat_a[i], axes_a[i], pos_b[i], quat_b[i], axes_b[i])
    separated_out[i] = wp.where(count >= 2, 1, 0)


def make_pairs(rng, shape_a, shape_b, gaps):
    """Pairs touching with a random normal n, shifted by gaps along n (negative: overlap).

    Quaternions and semi-axes are rounded to float32 first and c_a = 0, so the only rounding left
    is that of c_b; to first order it moves the gap by n . (c_b32 - c_b), which is added to the
    returned true gaps (exact for gaps >= 0 up to second order, a first-order estimate of minus
    the penetration depth for gaps < 0).
    """
    n = len(gaps)
    ha = np.tile(np.asarray(SHAPES[shape_a], np.float32), (n, 1))
    hb = np.tile(np.asarray(SHAPES[shape_b], np.float32), (n, 1))
    qa = Rotation.random(n, random_state=rng.integers(1 << 31)).as_quat().astype(np.float32)
    qb = Rotation.random(n, random_state=rng.integers(1 << 31)).as_quat().astype(np.float32)
    nn = rng.normal(size=(n, 3))
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    ma = Rotation.from_quat(qa.astype(np.float64)).as_matrix() * ha.astype(np.float64)[:, None, :]
    mb = Rotation.from_quat(qb.astype(np.float64)).as_matrix() * hb.astype(np.float64)[:, None, :]

    def support(m):
        w = np.einsum("kji,kj->ki", m, nn)
        return np.einsum("kij,kj->ki", m, w) / np.linalg.norm(w, axis=1, keepdims=True)

    cb = support(ma) + support(mb) + gaps[:, None] * nn
    cb32 = cb.astype(np.float32)
    true_gap = gaps + np.sum(nn * (cb32 - cb), axis=1)
    ca = np.zeros((n, 3), np.float32)
    return (ca, qa, ha, cb32, qb, hb), true_gap


def to_wp(pairs, device):
    dt = (wp.vec3, wp.quat, wp.vec3, wp.vec3, wp.quat, wp.vec3)
    return [wp.array(a, dtype=d, device=device) for a, d in zip(pairs, dt)]


def timed(fn, repeat, device=None):
    """Best wall time of ``repeat`` calls of fn() [s], after one untimed warm-up call."""
    return harness.time_call(fn, device, repeat=repeat, warmup=1, stat="min")


def run_overlap(wpairs, n, device, method, pw_it, de_it, nt_it):
    outs = [
        wp.zeros(n, dtype=wp.int32, device=device),
        wp.zeros(n, dtype=float, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=float, device=device),
        wp.zeros(n, dtype=float, device=device),
        wp.zeros(n, dtype=wp.vec3i, device=device),
    ]
    lam = wp.full(n, -1.0, dtype=float, device=device)

    def launch():
        wp.launch(
            ke.eval_ellipsoid_overlap,
            dim=n,
            inputs=[*wpairs, lam, method, pw_it, de_it, nt_it, 0],
            outputs=outs,
            device=device,
        )

    return launch, outs


def speed_vs_error(args, device, rng):
    """Part 1: rows of (case, measure, limits, ns/pair, median/p95 relative depth error, p95 normal error)."""
    configs = [("separation", 1), ("separation_alg", 0)]
    configs += [("descent", (0, it, 0)) for it in (10, 30, 100, 300)]
    configs += [("descent_proj", (0, it, 0)) for it in (30, 300)]
    configs += [("perram_wertheim", (it, 0, 0)) for it in (2, 4, 8, 30)]
    configs += [("depth", lim) for lim in ((4, 0, 1), (4, 0, 2), (8, 0, 4), (30, 0, 20))]
    method_id = {"descent": 0, "descent_proj": 0, "perram_wertheim": 1, "depth": 2}
    rows = []
    for sa, sb in CASES:
        sigma = min(min(SHAPES[sa]), min(SHAPES[sb]))
        mag = sigma * np.exp(rng.uniform(np.log(1e-4), np.log(0.5), args.n))
        gaps = np.where(rng.uniform(size=args.n) < 0.8, -mag, mag)  # 80 % touching, 20 % near
        pairs, _ = make_pairs(rng, sa, sb, gaps)
        wpairs = to_wp(pairs, device)
        n = args.n
        truth_launch, truth = run_overlap(wpairs, n, device, 2, 50, 0, 50)
        truth_launch()
        t_sep, t_depth, t_n = (o.numpy().copy() for o in (truth[0], truth[1], truth[2]))
        ov = (t_sep == 0) & (t_depth > 1e-4 * sigma)
        for name, lim in configs:
            if name.startswith("separation"):
                out = wp.zeros(n, dtype=wp.int32, device=device)
                deferred = wp.zeros(n, dtype=wp.int32, device=device)

                def launch(out=out, deferred=deferred, prefilter=lim):
                    mode = ke.SEPARATION_MODE_FILTERED  # the simulation's test: float32 filter, float64 chain when undecided
                    wp.launch(ke.eval_ellipsoid_separation_mode, dim=n, inputs=[*wpairs, prefilter, mode], outputs=[out, deferred], device=device)

                t = timed(launch, args.repeat, device)
                rows.append(dict(case=f"{sa}-{sb}", measure=name, limits="-", ns_per_pair=1e9 * t / n,
                                 depth_err_median=None, depth_err_p95=None, normal_err_p95_deg=None,
                                 iters_mean=None))
                continue
            launch, outs = run_overlap(wpairs, n, device, method_id[name], *lim)
            t = timed(launch, args.repeat, device)
            depth, normal = outs[1].numpy(), outs[2].numpy()
            if name == "descent_proj":
                depth = np.sum((outs[3].numpy() - outs[4].numpy()) * normal, axis=1)
            rel = np.abs(depth[ov] - t_depth[ov]) / t_depth[ov]
            u, v = normal[ov].astype(np.float64), t_n[ov].astype(np.float64)
            ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), np.sum(u * v, axis=1)))
            iters = outs[7].numpy()[ov].sum(axis=1)
            rows.append(dict(case=f"{sa}-{sb}", measure=name, limits="pw=%d,descent=%d,newton=%d" % lim,
                             ns_per_pair=1e9 * t / n, depth_err_median=float(np.median(rel)),
                             depth_err_p95=float(np.percentile(rel, 95)), normal_err_p95_deg=float(np.percentile(ang, 95)),
                             iters_mean=float(iters.mean())))
    return rows


def separation_precision(args, device, rng):
    """Part 2: misclassified fraction vs |gap| / minor axis for float32 / mixed / float64."""
    rows = []
    for sa, sb in CASES:
        sigma = min(min(SHAPES[sa]), min(SHAPES[sb]))
        for g in (1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7):
            m = args.n_sep
            gaps = sigma * g * np.where(np.arange(m) % 2 == 0, 1.0, -1.0)
            pairs, true_gap = make_pairs(rng, sa, sb, gaps)
            keep = np.abs(true_gap) > 0.5 * g * sigma  # rounding of c_b moved it too close to 0
            truth = true_gap > 0.0
            wpairs = to_wp(pairs, device)
            row = dict(case=f"{sa}-{sb}", gap=g, pairs=int(keep.sum()))
            for mode, label in ((0, "float32"), (1, "mixed"), (2, "float64")):
                out = wp.zeros(m, dtype=wp.int32, device=device)
                wp.launch(eval_separation_precision, dim=m, inputs=[*wpairs, mode], outputs=[out], device=device)
                sep = out.numpy().astype(bool)
                row[label] = float(np.mean(sep[keep] != truth[keep]))
            rows.append(row)
    return rows


SPEED_COLUMNS = [
    harness.Column("case", "case"),
    harness.Column("measure", "measure"),
    harness.Column("limits", "limits"),
    harness.Column("ns/pair", "ns_per_pair", ".0f"),
    harness.Column("err med", "depth_err_median", ".1e", missing="-"),
    harness.Column("err p95", "depth_err_p95", ".1e", missing="-"),
    harness.Column("n p95°", "normal_err_p95_deg", ".3f", missing="-"),
    harness.Column("iters", "iters_mean", ".1f", missing="-"),
]
PRECISION_COLUMNS = [
    harness.Column("case", "case"),
    harness.Column("gap/sigma", "gap", ".0e"),
    harness.Column("pairs", "pairs", "d"),
    harness.Column("float32", "float32", ".3f"),
    harness.Column("mixed", "mixed", ".3f"),
    harness.Column("float64", "float64", ".3f"),
]


def print_speed(rows):
    harness.print_table(rows, SPEED_COLUMNS)


def print_precision(rows):
    harness.print_table(rows, PRECISION_COLUMNS)


def main(argv=None):
    parser = harness.parser(__doc__, device=None)
    parser.add_argument("--n", type=int, default=500, help="pairs per shape case (speed/error part)")
    parser.add_argument("--n-sep", type=int, default=400, help="pairs per shape case and gap (precision part)")
    parser.add_argument("--repeat", type=int, default=3, help="timed repetitions (best is reported)")
    parser.add_argument("--seed", type=int, default=42)
    parser.add_argument("--skip-speed", action="store_true", help="run only the precision part")
    args = parser.parse_args(argv)
    device = wp.get_device(harness.setup(args))
    rng = np.random.default_rng(args.seed)
    speed = [] if args.skip_speed else speed_vs_error(args, device, rng)
    print_speed(speed)
    print()
    prec = separation_precision(args, device, rng)
    print_precision(prec)
    meta = harness.provenance(device, args, precision="float32 iterations, float64 separation test and final phi")
    harness.write_json(args.json, speed, meta, separation_precision=prec)


if __name__ == "__main__":
    main()
