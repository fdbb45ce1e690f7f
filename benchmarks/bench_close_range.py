"""Close-range magnetic pair models against the exact force between uniformly magnetised ellipsoids.

Command: python benchmarks/bench_close_range.py --device cpu [--random 200] [--json out.json]

Models (``warpmag.kernels.dipole_charges``, run as Warp kernels): point dipole, charge pair
(+-Q at +-l along m, l² = 3 (a² - b²)/5 for an axial moment), softened dipole (eps = kappa
sqrt(l_i² + l_j²)). Reference: ``warpmag.reference.magnets.pair_force_torque_reference``
(surface-charge quadrature with the closed-form field of the other body, float64, refined until
F changes by < 1e-8 between resolutions). Also printed: the
n-pair Gauss line-charge model (numpy, spheroids only) that the charge pair is the n = 1 case of,
the reference's convergence, the float32 cancellation error that made the charge-pair sums
float64, and time per pair evaluation.

Needles are prolate spheroids (b = c) magnetised along the long axis, |M| = 1e5 A/m (the error
measures are relative, so the value does not matter).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import warp as wp
from scipy.special import roots_jacobi

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
import warpmag.reference.magnets as mr  # noqa: E402
from benchmarks import harness  # noqa: E402

Q0 = np.array([0.0, 0.0, 0.0, 1.0])
M_ABS = 1.0e5  # [A/m]
REF_RTOL = 1.0e-8  # reference refined until F changes by less than this between resolutions
B_SEMI = 1.0e-4  # [m] short semi-axis
MODELS = (("point dipole", "point_dipole", 0.0), ("charge pair", "charge_pair", 0.0), ("softened", "softened_dipole", 0.75))


def _rel(a, b):
    return np.linalg.norm(a - b, axis=-1) / np.linalg.norm(b, axis=-1)


def line_charge_model(n_pairs, pos_i, axis_i, m_i, pos_j, axis_j, m_j, f):
    """Force on i of the n-pair Gauss rule of two spheroids' focal line charges (axial moments).

    lambda(z) = 3 m z / (2 f³) on |z| <= f; with t = z² the odd part is a Gauss rule of weight
    sqrt(t) on [0, f²] (Gauss-Jacobi, beta = 1/2): charges ±3 m W_k / (4 f³ z_k) at ±z_k.
    """
    x, w = roots_jacobi(n_pairs, 0.0, 0.5)
    t = f * f * (1.0 + x) / 2.0
    wt = w * (f * f / 2.0) ** 1.5
    z = np.sqrt(t)

    def charges(pos, axis, m):
        q = 3.0 * np.linalg.norm(m) * wt / (4.0 * f**3 * z)
        s = np.sign(np.dot(m, axis))
        p = pos + np.concatenate([z, -z])[:, None] * axis[None, :]
        return p, s * np.concatenate([q, -q])

    pi, qi = charges(pos_i, axis_i, m_i)
    pj, qj = charges(pos_j, axis_j, m_j)
    d = pi[:, None] - pj[None]
    r = np.linalg.norm(d, axis=-1)
    fk = mr.MU0_OVER_4PI * (qi[:, None] * qj[None, :])[..., None] * d / r[..., None] ** 3
    return fk.sum((0, 1)), np.cross(pi - pos_i, fk.sum(1)).sum(0)


def configurations(aspect, rng, n_random):
    """Named configurations: side by side, end to end, far, random parallel and random oriented."""
    a, b = aspect * B_SEMI, B_SEMI
    ax = np.array([a, b, b])
    cases = []
    for k in (2, 3, 4):
        cases.append((f"side by side r = {k}b", np.array([0.0, k * b, 0.0]), Q0, Q0))
    for k in (2.0, 2.2, 3.0, 4.0):
        cases.append((f"end to end r = {k:g}a", np.array([k * a, 0.0, 0.0]), Q0, Q0))
    for k in (10, 40):
        cases.append((f"end to end r = {k}a", np.array([k * a, 0.0, 0.0]), Q0, Q0))
        cases.append((f"side by side r = {k}a", np.array([0.0, k * a, 0.0]), Q0, Q0))
    rand = {"random parallel": [], "random oriented": []}
    for kind in rand:
        for _ in range(n_random):
            if kind == "random parallel":
                qi, qj = Q0, Q0
            else:
                qi, qj = mr.random_quaternions(rng, 2)
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            t = mr.ellipsoid_contact_distance(n, qi, ax, qj, ax) * rng.uniform(1.0, 3.0)
            rand[kind].append((t * n, qi, qj))
    return ax, cases, rand


def moment_along_axis(q, ax):
    """Moment V M e_x [A·m²] along the long axis, sign chosen so that it points towards +x."""
    e = mr.quat_to_matrix(q)[:, 0]
    return mr.ellipsoid_volume(ax) * M_ABS * e * (1.0 if e[0] >= 0.0 else -1.0)


def evaluate(ax, pairs, device, n_line=(1, 2, 3)):
    """Reference and model force/torque on i for a list of (r, q_i, q_j) with j at the origin."""
    f_ref, t_ref, ref_change = [], [], []
    ref_time = 0.0
    rows = {name: ([], []) for name, _, _ in MODELS}
    lines = {n: ([], []) for n in n_line}
    f_foc = np.sqrt(ax[0] ** 2 - ax[1] ** 2)
    for r, qi, qj in pairs:
        mi, mj = moment_along_axis(qi, ax), moment_along_axis(qj, ax)
        vi, vj = mi / mr.ellipsoid_volume(ax), mj / mr.ellipsoid_volume(ax)
        t0 = time.perf_counter()
        f, t, change = mr.pair_force_torque_reference(r, qi, ax, vi, np.zeros(3), qj, ax, vj, rtol=REF_RTOL)
        ref_time += time.perf_counter() - t0
        ref_change.append(change)
        f_ref.append(f)
        t_ref.append(t)
        for n in n_line:
            fl, tl = line_charge_model(
                n, r, mr.quat_to_matrix(qi)[:, 0], mi, np.zeros(3), mr.quat_to_matrix(qj)[:, 0], mj, f_foc
            )
            lines[n][0].append(fl)
            lines[n][1].append(tl)
    r = np.array([p[0] for p in pairs])
    qi = np.array([p[1] for p in pairs])
    qj = np.array([p[2] for p in pairs])
    mi = np.array([moment_along_axis(q, ax) for q in qi])
    mj = np.array([moment_along_axis(q, ax) for q in qj])
    for name, model, kappa in MODELS:
        f, t = mr.pair_model_forces(model, r, qi, ax, mi, np.zeros_like(r), qj, ax, mj, kappa=kappa, device=device)
        rows[name] = (f, t)
    lines = {n: (np.array(v[0]), np.array(v[1])) for n, v in lines.items()}
    evaluate.max_change = max(getattr(evaluate, "max_change", 0.0), max(ref_change))
    return np.array(f_ref), np.array(t_ref), rows, lines, ref_time / len(pairs)


def convergence(ax):
    """Relative change of the reference F between (n_t, n_f) and (2 n_t, 2 n_f) at contact."""
    out = {}
    mv = np.array([M_ABS, 0.0, 0.0])
    for name, r in (("side by side contact", [0.0, 2 * ax[1], 0.0]), ("end to end contact", [2 * ax[0], 0.0, 0.0])):
        prev = None
        for n_t, n_f in ((24, 16), (48, 32), (96, 64), (192, 128)):
            f, _ = mr.ellipsoid_pair_force_torque(r, Q0, ax, mv, np.zeros(3), Q0, ax, mv, n_t, n_f)
            if prev is not None:
                out[f"{name} {n_t // 2}x{n_f // 2} -> {n_t}x{n_f}"] = float(np.linalg.norm(f - prev) / np.linalg.norm(f))
            prev = f
        fl, _ = mr.spheroid_pair_force_torque_line(r, Q0, ax, mv, np.zeros(3), Q0, ax, mv)
        out[f"{name} 96x64 vs focal line"] = float(
            np.linalg.norm(mr.ellipsoid_pair_force_torque(r, Q0, ax, mv, np.zeros(3), Q0, ax, mv)[0] - fl)
            / np.linalg.norm(fl)
        )
    return out


def float32_cancellation(ax, rng):
    """Relative error of the charge-pair force evaluated entirely in float32 (numpy) vs float64."""
    out = {}
    for label, axes in (("needle", ax), ("sphere", np.array([ax[1]] * 3))):
        for k in (2.5, 4.0, 10.0, 40.0):
            n = rng.normal(size=(64, 3))
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            r = k * axes[0] * n
            m = np.tile([mr.ellipsoid_volume(axes) * M_ABS, 0.0, 0.0], (64, 1))
            d = mr.charge_pair_offset_np(m, np.tile(Q0, (64, 1)), axes)
            f64, _ = mr.charge_pair_force_torque_np(r, m, d, m, d)
            r32, m32, d32 = (v.astype(np.float32) for v in (r, m, d))
            qi = np.linalg.norm(m32, axis=1) / (np.float32(2.0) * np.linalg.norm(d32, axis=1))
            f32 = np.zeros_like(r32)
            for s in (1.0, -1.0):
                for u in (1.0, -1.0):
                    p = r32 + np.float32(s) * d32 - np.float32(u) * d32
                    f32 += np.float32(s * u) * (np.float32(1e-7) * qi * qi)[:, None] * p / np.linalg.norm(p, axis=1, keepdims=True) ** 3
            out[f"{label} r = {k:g}a"] = float(np.max(_rel(f32.astype(np.float64), f64)))
    return out


def timing(device, n_pairs, repeat, rng):
    """Seconds per pair evaluation of each Warp model (one launch over n_pairs independent pairs)."""
    ax = np.tile([5 * B_SEMI, B_SEMI, B_SEMI], (n_pairs, 1))
    qi, qj = mr.random_quaternions(rng, n_pairs), mr.random_quaternions(rng, n_pairs)
    v = mr.ellipsoid_volume(ax[0]) * M_ABS
    mi, mj = v * mr.quat_to_matrix(qi)[:, :, 0], v * mr.quat_to_matrix(qj)[:, :, 0]
    pi, pj = rng.normal(size=(n_pairs, 3)) * 2e-3, np.zeros((n_pairs, 3))
    from warpmag.kernels import reference as kref

    arrs = []
    for a, dt in ((pi, wp.vec3), (qi, wp.quat), (ax, wp.vec3), (mi, wp.vec3), (pj, wp.vec3), (qj, wp.quat), (ax, wp.vec3), (mj, wp.vec3)):
        arrs.append(wp.array(a.astype(np.float32), dtype=dt, device=device))
    fo = wp.zeros(n_pairs, dtype=wp.vec3, device=device)
    to = wp.zeros(n_pairs, dtype=wp.vec3, device=device)
    out = {}
    for name, model, kappa in MODELS:
        args = dict(dim=n_pairs, inputs=[mr.PAIR_MODELS[model], kappa, *arrs], outputs=[fo, to], device=device)
        out[name] = harness.time_call(lambda args=args: wp.launch(kref.eval_pair_model, **args), device, repeat=repeat, warmup=1, stat="median") / n_pairs
    return out


def main(argv=None):
    parser = harness.parser(__doc__)
    parser.add_argument("--random", type=int, default=200, help="random placements per aspect and kind")
    parser.add_argument("--pairs", type=int, default=200_000, help="pairs per timing launch")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--aspects", type=int, nargs="+", default=[5, 10], help="needle aspect ratios a / b (the reference row of the timing table is the last one's)")
    args = parser.parse_args(argv)
    args.device = harness.setup(args)
    rng = np.random.default_rng(42)
    result = {"aspects": {}}
    names = [n for n, _, _ in MODELS] + ["2 pairs (numpy)", "3 pairs (numpy)"]
    for aspect in args.aspects:
        ax, cases, rand = configurations(aspect, rng, args.random)
        res = {"convergence": convergence(ax), "cases": {}, "random": {}}
        print(f"\n=== {aspect}:1 needles, a = {ax[0]:.1e} m, b = c = {ax[1]:.1e} m ===")
        for k, v in res["convergence"].items():
            print(f"  reference convergence {k}: {v:.1e}")
        f_ref, t_ref, rows, lines, t_ref_pair = evaluate(ax, [(r, qi, qj) for _, r, qi, qj in cases], args.device)
        res["reference_seconds_per_pair"] = t_ref_pair
        print(f"  {'configuration':24s} {'|F_ref| [N]':>11s} " + " ".join(f"{n:>15s}" for n in names))
        for c, (label, *_rest) in enumerate(cases):
            errs = [float(_rel(rows[n][0][c], f_ref[c])) for n, _, _ in MODELS]
            errs += [float(_rel(lines[k][0][c], f_ref[c])) for k in (2, 3)]
            res["cases"][label] = {"F_ref": float(np.linalg.norm(f_ref[c])), "err_F": dict(zip(names, errs))}
            print(f"  {label:24s} {np.linalg.norm(f_ref[c]):11.3e} " + " ".join(f"{e:15.3g}" for e in errs))
        for kind, pairs in rand.items():
            f_ref, t_ref, rows, lines, _ = evaluate(ax, pairs, args.device)
            stats = {}
            for n in names:
                if n.endswith("(numpy)"):
                    k = int(n[0])
                    f, t = lines[k]
                else:
                    f, t = rows[n]
                ef, et = _rel(f, f_ref), _rel(t, t_ref)
                stats[n] = {
                    "F median": float(np.median(ef)),
                    "F p90": float(np.percentile(ef, 90)),
                    "F max": float(ef.max()),
                    "tau median": float(np.median(et)),
                    "tau p90": float(np.percentile(et, 90)),
                }
            res["random"][kind] = stats
            print(f"  {kind} ({len(pairs)} pairs, 1-3 x contact distance): relative error median / p90 / max")
            for n, s in stats.items():
                print(
                    f"    {n:16s} F {s['F median']:.3g} / {s['F p90']:.3g} / {s['F max']:.3g}"
                    f"   tau {s['tau median']:.3g} / {s['tau p90']:.3g}"
                )
        result["aspects"][str(aspect)] = res
    result["reference_max_change"] = float(evaluate.max_change)
    print(f"\nReference: largest relative change of F at the final refinement over all pairs: {evaluate.max_change:.1e}")
    result["float32_cancellation"] = float32_cancellation(np.array([10 * B_SEMI, B_SEMI, B_SEMI]), rng)
    print("\nCharge-pair force evaluated all in float32, max relative error vs float64 (10:1 needle / sphere):")
    for k, v in result["float32_cancellation"].items():
        print(f"  {k}: {v:.1e}")
    result["seconds_per_pair"] = timing(args.device, args.pairs, args.repeat, rng)
    last = str(args.aspects[-1])
    rows = [{"model": k, "seconds_per_pair": v, "ns_per_pair": v * 1e9} for k, v in result["seconds_per_pair"].items()]
    rows.append({"model": "reference", "seconds_per_pair": result["aspects"][last]["reference_seconds_per_pair"], "note": f"numpy, converged, {last}:1 fixed cases"})
    cols = [
        harness.Column("model", "model"),
        harness.Column("time per pair", lambda r: f"{r['ns_per_pair']:.1f} ns" if "ns_per_pair" in r else f"{r['seconds_per_pair'] * 1e3:.1f} ms", align="right"),
        harness.Column("", "note"),
    ]
    harness.print_table(rows, cols, title=f"\nTime per pair evaluation ({args.device}, {args.pairs} pairs per launch, median of {args.repeat}):")
    meta = harness.provenance(args.device, args, precision="float32 inputs/outputs; charge-pair sums float64")
    harness.write_json(args.json, rows, meta, indent=2, **result)


if __name__ == "__main__":
    main()
