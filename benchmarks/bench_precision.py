"""Precision where it pays: the float32 separation filter and the float32 charge pair, error and time.

Three parts, each against float64 on the same float32 inputs:

1. separation test: for random pairs (the shapes of tests/test_geometry.py, centres 0.3 of the
   long axes apart), the candidate pairs of a settled layer of 5:1 needles (0.995 of touching
   apart, turned +-10 deg, 1e3 minor axes from the origin) and the held-out near-touching set of
   tests/test_geometry.py (signed depths 1e-4 .. -1e-4 minor axes): pairs past the capsule
   prefilter, share the float32 filter defers to the float64 Sturm chain, disagreements with the
   float64 test (must be 0), and ns per pair of the float64 test and of the filtered test;
2. depth of the default measure on the held-out set (Perram-Wertheim 8 + Newton 4, the
   simulation's limits): worst relative and absolute error per depth, misclassified pairs;
3. charge pair (kernels/dipole_charges.py): worst relative error of field, gradient, force and
   torque of the float32 evaluation, of a plain float32 sum of the Coulomb terms (why the
   cancellation-free form is needed) and of the float64 reference functions, the share of pair
   forces that run in float32, and ns per pair of the float32 and the float64 functions.

Usage:
    python benchmarks/bench_precision.py --device cpu [--n 4000] [--json out.json]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import warp as wp

if not __package__:  # run as a file (python benchmarks/NAME.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from tests.test_geometry import _held_out, needle_layer_pairs, shape_pairs  # noqa: E402  (the test sets' one definition)
from warpmag.reference import magnets as mr  # noqa: E402
from warpmag.geometry import ellipsoid_overlap  # noqa: E402
from warpmag.kernels import dipole_charges as kc  # noqa: E402
from warpmag.kernels import ellipsoid as ke  # noqa: E402

wp.set_module_options({"enable_backward": False})


# ----------------------------------------------------------------------------- separation


@wp.kernel
def _capsule(ca: wp.array[wp.vec3], qa: wp.array[wp.quat], ha: wp.array[wp.vec3], cb: wp.array[wp.vec3], qb: wp.array[wp.quat], hb: wp.array[wp.vec3], out: wp.array[float]):
    i = wp.tid()
    gap, sa, sb = ke.capsule_gap_local(cb[i] - ca[i], qa[i], ha[i], qb[i], hb[i])
    out[i] = gap


def to_wp(pairs, device):
    dts = (wp.vec3, wp.quat, wp.vec3, wp.vec3, wp.quat, wp.vec3)
    return [wp.array(a, dtype=d, device=device) for a, d in zip(pairs, dts)]


def separation_rows(args, device, rng):
    rows = []
    sets = {"random": shape_pairs(rng, args.n), "layer": needle_layer_pairs(rng)}
    sets["near-touching"], _, _, _ = _held_out(args.seed, [1e-4, 1e-5, 1e-6, -1e-6, -1e-5, -1e-4], n_per=max(args.n // 24, 10))
    for name, pairs in sets.items():
        n = len(pairs[0])
        w = to_wp(pairs, device)
        gap = wp.zeros(n, dtype=float, device=device)
        wp.launch(_capsule, dim=n, inputs=w, outputs=[gap], device=device)
        past = gap.numpy() <= 0.0
        # the pairs past the prefilter only, as the narrow phase sees them
        wpast = to_wp([p[past] for p in pairs], device)
        m = int(past.sum())
        outs = {}
        times = {}
        for mode, label in ((ke.SEPARATION_MODE_F64, "float64"), (ke.SEPARATION_MODE_FILTERED, "filtered"), (ke.SEPARATION_MODE_FILTER_ONLY, "filter")):
            sep = wp.zeros(m, dtype=wp.int32, device=device)
            dfr = wp.zeros(m, dtype=wp.int32, device=device)

            def launch(mode=mode, sep=sep, dfr=dfr):
                wp.launch(ke.eval_ellipsoid_separation_mode, dim=m, inputs=[*wpast, 0, int(mode)], outputs=[sep, dfr], device=device)

            times[label] = harness.time_call(launch, device, repeat=args.repeat, warmup=1, stat="min") / m * 1e9
            outs[label] = (sep.numpy().copy(), dfr.numpy().copy())
        s64 = outs["float64"][0]
        verdict = outs["filter"][0]
        decided = verdict >= 0
        rows.append(dict(
            set=name, pairs=n, past_capsule=m, deferred=float(np.mean(outs["filtered"][1])),
            filter_wrong=int(np.sum(decided & (verdict != s64))), mixed_wrong=int(np.sum(outs["filtered"][0] != s64)),
            ns_float64=times["float64"], ns_filtered=times["filtered"], ns_filter_only=times["filter"],
        ))  # fmt: skip
    return rows


# ----------------------------------------------------------------------------- depth


def depth_rows(args, device):
    depths = [1e-3, 1e-4, 1e-5, 3e-6, 1e-6, -1e-6, -1e-5]
    pairs, ref, sigma, target = _held_out(args.seed + 1, depths, n_per=max(args.n // 40, 10))
    res = ellipsoid_overlap(*pairs, device=device, pw_iter_max=8, newton_iter_max=4, closest_points=False)
    rows = []
    for d in depths:
        k = target == d
        ov = k & (ref > 1e-7 * sigma)
        rel = np.abs(res.depth[ov] - ref[ov]) / ref[ov]
        ab = np.abs(res.depth[ov] - ref[ov]) / sigma[ov]
        checked = k & (np.abs(ref) > 1e-7 * sigma)
        rows.append(dict(
            depth=d, pairs=int(k.sum()), overlapping=int(ov.sum()),
            rel_err_max=float(rel.max()) if ov.any() else None, abs_err_max=float(ab.max()) if ov.any() else None,
            misclassified=int(np.sum(checked & (res.separated != (ref < 0)))),
        ))  # fmt: skip
    return rows


# ----------------------------------------------------------------------------- charge pair


@wp.kernel
def _charge_all(
    r: wp.array[wp.vec3], mi: wp.array[wp.vec3], di: wp.array[wp.vec3], mj: wp.array[wp.vec3], dj: wp.array[wp.vec3], rs: float,
    f32: wp.array[wp.vec3], t32: wp.array[wp.vec3], fplain: wp.array[wp.vec3], b32: wp.array[wp.vec3], bplain: wp.array[wp.vec3],
    g32: wp.array[wp.mat33], g64: wp.array[wp.mat33], f64: wp.array[wp.vec3],
):  # fmt: skip
    k = wp.tid()
    f, t = kc.charge_pair_interaction(r[k], mi[k], di[k], mj[k], dj[k], rs)
    f32[k] = f
    t32[k] = t
    f2, t2 = kc.charge_pair_interaction_f64(r[k], mi[k], di[k], mj[k], dj[k], rs)
    f64[k] = f2
    # plain float32: the four (two) Coulomb terms summed as they are
    kqq = kc.MU0_OVER_4PI * kc._charge32(mi[k], di[k]) * kc._charge32(mj[k], dj[k])
    acc = wp.vec3(0.0)
    for s in range(2):
        for u in range(2):
            ss = 1.0 - 2.0 * float(s)
            uu = 1.0 - 2.0 * float(u)
            p = r[k] + ss * di[k] - uu * dj[k]
            lp = wp.max(wp.length(p), rs)
            acc += (ss * uu) * p / (lp * lp * lp)
    fplain[k] = kqq * acc
    b32[k] = kc.charge_pair_field(mj[k], dj[k], r[k], rs)
    pm = r[k] - dj[k]
    pp = r[k] + dj[k]
    lm = wp.max(wp.length(pm), rs)
    lpp = wp.max(wp.length(pp), rs)
    bplain[k] = kc.MU0_OVER_4PI * kc._charge32(mj[k], dj[k]) * (pm / (lm * lm * lm) - pp / (lpp * lpp * lpp))
    g32[k] = kc.charge_pair_field_gradient(mj[k], dj[k], r[k], rs)
    g64[k] = kc.charge_pair_field_gradient_f64(mj[k], dj[k], r[k], rs)


@wp.kernel
def _time_force(r: wp.array[wp.vec3], mi: wp.array[wp.vec3], di: wp.array[wp.vec3], mj: wp.array[wp.vec3], dj: wp.array[wp.vec3], rs: float, f64: int, out: wp.array[wp.vec3]):
    k = wp.tid()
    if f64 != 0:
        f, t = kc.charge_pair_interaction_f64(r[k], mi[k], di[k], mj[k], dj[k], rs)
        out[k] = f + t
    else:
        f, t = kc.charge_pair_interaction(r[k], mi[k], di[k], mj[k], dj[k], rs)
        out[k] = f + t


@wp.kernel
def _time_field(r: wp.array[wp.vec3], mj: wp.array[wp.vec3], dj: wp.array[wp.vec3], rs: float, f64: int, out: wp.array[wp.vec3], gout: wp.array[wp.mat33]):
    k = wp.tid()
    if f64 != 0:
        out[k] = kc.charge_pair_field_f64(mj[k], dj[k], r[k], rs)
        gout[k] = kc.charge_pair_field_gradient_f64(mj[k], dj[k], r[k], rs)
    else:
        out[k] = kc.charge_pair_field(mj[k], dj[k], r[k], rs)
        gout[k] = kc.charge_pair_field_gradient(mj[k], dj[k], r[k], rs)


CHARGE_CASES = [
    ("needles 5:1", [5e-4, 1e-4, 1e-4], [5e-4, 1e-4, 1e-4], 0.3),
    ("needles 10:1 / 6:1.5:1", [1e-3, 1e-4, 1e-4], [6e-4, 1.5e-4, 1e-4], 0.3),
    ("needles 5:1, moments off axis", [5e-4, 1e-4, 1e-4], [5e-4, 1e-4, 1e-4], 3.0),
    ("spheres", [1e-4] * 3, [1e-4] * 3, 1.0),
    ("3:2:1", [3e-4, 2e-4, 1e-4], [3e-4, 2e-4, 1e-4], 1.0),
]
BANDS = [(0.05, 1.0), (1.0, 3.0), (3.0, 10.0), (10.0, 30.0)]  # centre distance / 2a


def _rel(a, b):
    nb = np.linalg.norm(b, axis=-1)
    ok = nb > 1e-9 * nb.max()
    return float(np.max(np.linalg.norm(a - b, axis=-1)[ok] / nb[ok]))


def charge_sample(rng, n, axi, axj, tilt, lo, hi):
    axi, axj = np.asarray(axi), np.asarray(axj)
    qi, qj = mr.random_quaternions(rng, n), mr.random_quaternions(rng, n)
    mi = 1e-6 * (mr.quat_to_matrix(qi)[:, :, 0] + tilt * rng.normal(size=(n, 3)))
    mj = 1e-6 * (mr.quat_to_matrix(qj)[:, :, 0] + tilt * rng.normal(size=(n, 3)))
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = u * (2 * axi[0] * rng.uniform(lo, hi, n))[:, None]
    di, dj = mr.charge_pair_offset_np(mi, qi, axi), mr.charge_pair_offset_np(mj, qj, axj)
    rs = float(np.float32(0.5 * (axi.min() + axj.min())))
    return [np.ascontiguousarray(v, dtype=np.float32) for v in (r, mi, di, mj, dj)], rs


def charge_rows(args, device, rng):
    rows = []
    for name, axi, axj, tilt in CHARGE_CASES:
        for lo, hi in BANDS:
            f32in, rs = charge_sample(rng, args.n, axi, axj, tilt, lo, hi)
            n = args.n
            ins = [wp.array(v, dtype=wp.vec3, device=device) for v in f32in]
            outs = [wp.zeros(n, dtype=wp.vec3, device=device) for _ in range(5)] + [wp.zeros(n, dtype=wp.mat33, device=device) for _ in range(2)] + [wp.zeros(n, dtype=wp.vec3, device=device)]
            wp.launch(_charge_all, dim=n, inputs=[*ins, rs], outputs=outs, device=device)
            f32, t32, fplain, b32, bplain, g32, g64, f64 = (o.numpy().astype(np.float64) for o in outs)
            r, mi, di, mj, dj = (v.astype(np.float64) for v in f32in)
            fn, tn = mr.charge_pair_force_torque_np(r, mi, di, mj, dj, rs)
            bn = mr.charge_pair_field_np(mj, dj, r, rs)
            gs = np.linalg.norm(g64, axis=(1, 2))
            nz = gs > 0
            l_min = np.minimum(np.linalg.norm(di, axis=1), np.linalg.norm(dj, axis=1))
            rows.append(dict(
                case=name, r_over_2a=f"{lo:g}-{hi:g}",
                field=_rel(b32, bn), field_plain=_rel(bplain, bn),
                grad=float(np.max(np.linalg.norm(g32 - g64, axis=(1, 2))[nz] / gs[nz])),
                force=_rel(f32, fn), force_plain=_rel(fplain, fn), force_f64=_rel(f64, fn), torque=_rel(t32, tn),
                torque_mb=float(np.max(np.linalg.norm(t32 - tn, axis=1) / (0.5 * np.linalg.norm(mi, axis=1) * sum(np.linalg.norm(mr.charge_pair_field_np(mj, dj, r + s * di, rs), axis=1) for s in (1.0, -1.0))))),
                f32_share=float(np.mean(np.linalg.norm(r, axis=1) <= float(kc.CHARGE_F32_REACH) * l_min)),
            ))  # fmt: skip
    return rows


def charge_timing(args, device, rng):
    """ns per pair over args.n_time pairs of 5:1 needles at 0.1-6 a apart (moments near the axes: float32 branch)."""
    rows = []
    for label, tilt in (("needles near contact (float32 branch)", 0.3), ("needles, moments off axis (mostly float64 branch)", 3.0)):
        f32in, rs = charge_sample(rng, args.n_time, [5e-4, 1e-4, 1e-4], [5e-4, 1e-4, 1e-4], tilt, 0.05, 3.0)
        n = args.n_time
        ins = [wp.array(v, dtype=wp.vec3, device=device) for v in f32in]
        out = wp.zeros(n, dtype=wp.vec3, device=device)
        gout = wp.zeros(n, dtype=wp.mat33, device=device)
        row = dict(case=label)
        for f64 in (1, 0):
            t_force = harness.time_call(lambda f64=f64: wp.launch(_time_force, dim=n, inputs=[*ins, rs, f64], outputs=[out], device=device), device, repeat=args.repeat, warmup=1, stat="min")
            t_field = harness.time_call(lambda f64=f64: wp.launch(_time_field, dim=n, inputs=[ins[0], ins[3], ins[4], rs, f64], outputs=[out, gout], device=device), device, repeat=args.repeat, warmup=1, stat="min")
            key = "float64" if f64 else "float32"
            row[f"force_ns_{key}"] = t_force / n * 1e9
            row[f"field_ns_{key}"] = t_field / n * 1e9
        rows.append(row)
    return rows


SEP_COLUMNS = [
    harness.Column("set", "set"),
    harness.Column("pairs", "pairs", "d"),
    harness.Column("past capsule", "past_capsule", "d"),
    harness.Column("deferred", "deferred", ".4f"),
    harness.Column("filter wrong", "filter_wrong", "d"),
    harness.Column("mixed wrong", "mixed_wrong", "d"),
    harness.Column("ns float64", "ns_float64", ".0f"),
    harness.Column("ns filtered", "ns_filtered", ".0f"),
    harness.Column("ns filter", "ns_filter_only", ".0f"),
]
DEPTH_COLUMNS = [
    harness.Column("depth/sigma", "depth", ".0e"),
    harness.Column("pairs", "pairs", "d"),
    harness.Column("overlapping", "overlapping", "d"),
    harness.Column("rel err max", "rel_err_max", ".1e", missing="-"),
    harness.Column("abs err/sigma max", "abs_err_max", ".1e", missing="-"),
    harness.Column("misclassified", "misclassified", "d"),
]
CHARGE_COLUMNS = [
    harness.Column("case", "case"),
    harness.Column("r/2a", "r_over_2a"),
    harness.Column("B", "field", ".1e"),
    harness.Column("B plain f32", "field_plain", ".1e"),
    harness.Column("grad B", "grad", ".1e"),
    harness.Column("F", "force", ".1e"),
    harness.Column("F plain f32", "force_plain", ".1e"),
    harness.Column("F f64 fn", "force_f64", ".1e"),
    harness.Column("torque", "torque", ".1e"),
    harness.Column("torque/(m B at charges)", "torque_mb", ".1e"),
    harness.Column("F in f32", "f32_share", ".2f"),
]
TIME_COLUMNS = [
    harness.Column("case", "case"),
    harness.Column("F+tau ns f64", "force_ns_float64", ".1f"),
    harness.Column("F+tau ns f32", "force_ns_float32", ".1f"),
    harness.Column("B+G ns f64", "field_ns_float64", ".1f"),
    harness.Column("B+G ns f32", "field_ns_float32", ".1f"),
]


def main(argv=None):
    parser = harness.parser(__doc__)
    parser.add_argument("--n", type=int, default=4000, help="pairs per set / per charge case and distance band")
    parser.add_argument("--n-time", type=int, default=200000, help="pairs of the charge-pair timing")
    parser.add_argument("--repeat", type=int, default=5, help="timed repetitions (best is reported)")
    parser.add_argument("--seed", type=int, default=42)
    args = parser.parse_args(argv)
    device = wp.get_device(harness.setup(args))
    rng = np.random.default_rng(args.seed)
    sep = separation_rows(args, device, rng)
    harness.print_table(sep, SEP_COLUMNS, title="Separation test: float32 filter + float64 chain vs float64 chain (pairs past the capsule prefilter)")
    depth = depth_rows(args, device)
    print()
    harness.print_table(depth, DEPTH_COLUMNS, title="Default depth measure (PW 8 + Newton 4) on the held-out near-touching set")
    charges = charge_rows(args, device, rng)
    print()
    harness.print_table(charges, CHARGE_COLUMNS, title="Charge pair, float32 vs float64 numpy: worst relative error")
    timing = charge_timing(args, device, rng)
    print()
    harness.print_table(timing, TIME_COLUMNS, title="Charge pair, ns per pair")
    meta = harness.provenance(device, args, precision="float32 filter + float64 Sturm chain; float32 charge pair within 25 l, float64 beyond")
    harness.write_json(args.json, sep, meta, depth=depth, charges=charges, charge_timing=timing)


if __name__ == "__main__":
    main()
