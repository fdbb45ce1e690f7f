"""Far field of the particle dipoles: speed against error of far_order 1 / 2 / 3, and far_every reuse.

Commands:

    python benchmarks/bench_far_field.py speed --device cpu --n 5000 20000 [--json out.json]
    python benchmarks/bench_far_field.py every --device cpu --particles 3000 --k 1 2 5 10 20
    python benchmarks/bench_far_field.py diagnose --n 2000 --sample 400

``speed``: for each N the particles form a plate-like layer (``warpmag.reference.samples.sample_plate_layer``,
jittered square lattice of pitch ``--spacing``, slab 0.2 pitch thick, moments along a smooth
field), cell size ``--cell`` pitches. Methods: near field only; ``"cells"`` and ``"fft"`` far
field at ``far_order`` 1, 2 and 3. Each runs once untimed (JIT, allocation), then ``--repeat``
timed calls of ``DipoleInteractions.forces`` (bind, field and gradient, F = G^T m, tau) with
per-stage synchronisation. Errors: relative RMS of B and of F against the float64 numpy O(N^2)
sum over at most ``--sample`` particles.

``every``: the built-in ``bar_magnet`` scene (``--particles`` filings strewn with ``--seed``,
its own sweeps, relaxation and charge-pair near field) with ``magnetics.far_field = --far``,
``far_order = --order`` and ``far_every = k``. The stage's ``eval`` is wrapped: after each
step's magnetics (bind, sweeps, final evaluation) a fresh ``DipoleInteractions`` (same cell
size, domain, near model, ``far_every = 1``) evaluates the same positions and moments, and the
difference of the two total dipole fields, which is the staleness of the reused far part
alone, is recorded as relative RMS of B and of F = G^T m against the fresh values, at every
step of the windows ``--windows`` (start steps, ``--width`` steps each).

``diagnose``: float64 numpy only, no Warp. On the same plate layer it splits the cell
expansion's error into its source side (the cell's particles replaced by moments at the cell
point) and its target side (the cell's far field carried to the particles by a Taylor step),
by switching each term on and off and by evaluating each side exactly: sources expanded but
evaluated at every particle, or exact sources but the target step. The second moment
S = sum_j m_j d_j d_j^T enters as at ``far_order = 3``; the fifth and sixth derivatives of 1/r
come from central differences here, and the sixth (the next order of G: S in H, Q in K, and
the fourth derivatives of B at the cell for the step) appears only here. Errors: relative RMS of B and F against the O(N^2) sum over ``--sample`` particles.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from benchmarks.dipole_layer import plate_layer, time_forces  # noqa: E402
from benchmarks.harness import rel_rms as _rel_rms  # noqa: E402
from warpmag.dipole import DipoleInteractions  # noqa: E402
from warpmag.reference.dipole_sums import dipole_fields_direct  # noqa: E402
from warpmag.reference.samples import sample_plate_layer  # noqa: E402

METHODS = (
    ("near only", dict(far_field="none")),
    ("cells, order 1", dict(far_field="cells", far_order=1)),
    ("cells, order 2", dict(far_field="cells", far_order=2)),
    ("fft, order 1", dict(far_field="fft", far_order=1)),
    ("fft, order 2", dict(far_field="fft", far_order=2)),
    ("cells, order 3", dict(far_field="cells", far_order=3)),
    ("fft, order 3", dict(far_field="fft", far_order=3)),
)


# ------------------------------------------------------------------ speed against error


def bench_speed(n, spacing, cell, repeat, sample, device, rng, methods=None, block=1):
    layer = plate_layer(n, spacing, sample, device, rng)
    targets, b_ref, f_ref = layer.targets, layer.b_ref, layer.f_ref
    rows = []
    for name, kw in METHODS:
        if methods and name not in methods:
            continue
        dip = DipoleInteractions(cell * spacing, device=device, profile=True, near_block=block, **kw)
        total, st, f, b = time_forces(dip, layer, repeat, device, far=kw["far_field"] != "none")
        rows.append(
            dict(
                n=n,
                method=name,
                near_block=block,
                cell=cell,
                neighbors_mean=float(dip.neighbor_count.numpy().mean()),
                total_ms=1e3 * total,
                near_ms=st.get("near", 0.0),
                far_ms=st.get("cells", 0.0) + st.get("far", 0.0) + st.get("assign", 0.0),
                cell_count=len(dip.cells()["coord"]) if kw["far_field"] != "none" else None,
                err_B=_rel_rms(b.numpy()[targets].astype(np.float64), b_ref),
                err_F=_rel_rms(f.numpy()[targets].astype(np.float64), f_ref),
            )
        )
    return rows


SPEED_COLUMNS = [
    harness.Column("N", "n", "d"),
    harness.Column("block", "near_block", "d"),
    harness.Column("h", "cell", ".2g"),
    harness.Column("method", "method"),
    harness.Column("ms/eval", "total_ms", ".1f"),
    harness.Column("near", "near_ms", ".1f"),
    harness.Column("far", "far_ms", ".1f"),
    harness.Column("M", "cell_count", "d"),
    harness.Column("|Omega|", "neighbors_mean", ".1f"),
    harness.Column("err B", "err_B", ".2e"),
    harness.Column("err F", "err_F", ".2e"),
]


def print_speed(rows, args):
    print(f"device {wp.get_device(args.device).name}, plate layer, pitch {args.spacing} m")
    harness.print_table(rows, SPEED_COLUMNS)


# ------------------------------------------------------------------ far_every in a run


def bench_every(k, args):
    import warpmag
    from warpmag.scene import load_scene

    overrides = {
        "magnetics.far_field": args.far,
        "magnetics.far_order": args.order,
        "magnetics.far_every": k,
    }
    scene = load_scene("bar_magnet", overrides=overrides)
    sim = warpmag.Simulation(scene, particles=args.particles, device=args.device, seed=args.seed)
    stage = next(s for s in sim.solver.stages if s.name == "magnetics")
    dip = stage.dipoles
    fresh = DipoleInteractions(dip.cell_size, far_field=args.far, far_order=args.order, device=dip.device, domain=dip.domain)
    fresh.charge_offsets = dip.charge_offsets
    fresh.softening_radius = dip.softening_radius
    record = set()
    for w in args.windows:
        record.update(range(w, w + args.width))
    samples = []
    spent = [0.0]  # time in the fresh reference evaluations, left out of ms/step
    original = stage.eval

    def wrapped(model, state, control=None):
        original(model, state, control)
        step = state.step
        if step not in record:
            return
        t1 = time.perf_counter()
        b, g = dip._field.numpy().astype(np.float64), dip._grad.numpy().astype(np.float64)
        fresh.bind(state.particle_pos)
        b0, g0 = (a.numpy().astype(np.float64) for a in fresh.evaluate(state.particle_moment, want_grad=True))
        m = state.particle_moment.numpy().astype(np.float64)
        f = np.einsum("iba,ib->ia", g, m)
        f0 = np.einsum("iba,ib->ia", g0, m)
        samples.append(dict(step=step, age=step % k, err_B=_rel_rms(b, b0), err_F=_rel_rms(f, f0)))
        spent[0] += time.perf_counter() - t1

    stage.eval = wrapped
    last = max(record) + 1
    sim.step(1)  # module load and allocation stay out of the timing
    spent[0] = 0.0
    with harness.timer(args.device) as t:
        sim.step(last - 1)
    wall = t.seconds - spent[0]
    rows = []
    for w in args.windows:
        s = [r for r in samples if w <= r["step"] < w + args.width]
        eb = np.array([r["err_B"] for r in s])
        ef = np.array([r["err_F"] for r in s])
        oldest = np.array([r["age"] == k - 1 for r in s])  # the calls furthest from a recomputation
        rows.append(
            dict(
                k=k,
                window=w,
                steps=len(s),
                err_B_mean=float(eb.mean()),
                err_B_oldest=float(eb[oldest].mean()),
                err_B_max=float(eb.max()),
                err_F_mean=float(ef.mean()),
                err_F_oldest=float(ef[oldest].mean()),
                err_F_max=float(ef.max()),
            )
        )
    return rows, wall / (last - 1)


def print_every(rows, args):
    print(
        f"device {wp.get_device(args.device).name}, bar_magnet, {args.particles} filings, far_field {args.far}, "
        f"far_order {args.order}; staleness of the reused far part against a fresh evaluation"
    )
    print("(mean over the window's steps; 'age k-1': mean over its steps k-1 after a recomputation; max over its steps)")
    cols = [
        harness.Column("k", "k", "d"),
        harness.Column("window", lambda r: f"{r['window']}-{r['window'] + args.width - 1}", align="right"),
        *(harness.Column(title, key, ".1e") for title, key in (("B mean", "err_B_mean"), ("B age k-1", "err_B_oldest"), ("B max", "err_B_max"), ("F mean", "err_F_mean"), ("F age k-1", "err_F_oldest"), ("F max", "err_F_max"))),
        harness.Column("ms/step", "ms_per_step", ".1f"),
    ]
    harness.print_table(rows, cols)


# ------------------------------------------------------------------ error decomposition (float64)


def _inverse_r_derivatives(r):
    """k d^n(1/|r|) for n = 2, 3, 4 as full tensors over the last axis of ``r`` (float64)."""
    k = 1.0e-7
    d = np.linalg.norm(r, axis=-1)
    n = r / d[..., None]
    eye = np.eye(3)
    nn = np.einsum("...a,...b->...ab", n, n)
    t2 = (3.0 * nn - eye) / d[..., None, None] ** 3
    nd = np.einsum("...a,bc->...abc", n, eye)
    s3 = nd + np.einsum("...b,ac->...abc", n, eye) + np.einsum("...c,ab->...abc", n, eye)
    t3 = (-15.0 * np.einsum("...ab,...c->...abc", nn, n) + 3.0 * s3) / d[..., None, None, None] ** 4
    nnd = sum(
        np.einsum(f"...{p[0]}{p[1]},{p[2]}{p[3]}->...abcd", nn, eye)
        for p in ("abcd", "acbd", "adbc", "bcad", "bdac", "cdab")
    )
    dd = np.einsum("ab,cd->abcd", eye, eye) + np.einsum("ac,bd->abcd", eye, eye) + np.einsum("ad,bc->abcd", eye, eye)
    t4 = (105.0 * np.einsum("...ab,...cd->...abcd", nn, nn) - 15.0 * nnd + 3.0 * dd) / d[..., None, None, None, None] ** 5
    return k * t2, k * t3, k * t4


def _fifth_derivative(r):
    """k d^5(1/|r|) by central differences of the fourth (diagnostic accuracy ~1e-8)."""
    eps = 1.0e-5 * np.linalg.norm(r, axis=-1)[..., None]
    cols = []
    for e in np.eye(3):
        cols.append((_inverse_r_derivatives(r + eps * e)[2] - _inverse_r_derivatives(r - eps * e)[2]) / (2.0 * eps[..., None, None, None]))
    return np.stack(cols, -1)


def _sixth_derivative(r):
    """k d^6(1/|r|) by central differences of ``_fifth_derivative`` (diagnostic accuracy ~1e-5)."""
    eps = 1.0e-3 * np.linalg.norm(r, axis=-1)[..., None]
    cols = []
    for e in np.eye(3):
        cols.append((_fifth_derivative(r + eps * e) - _fifth_derivative(r - eps * e)) / (2.0 * eps[..., None, None, None, None]))
    return np.stack(cols, -1)


def diagnose(n, spacing, cell, sample, seed):
    """Error of each variant of the cell expansion (see the module docstring), float64."""
    rng = np.random.default_rng(seed)
    x, m = sample_plate_layer(n, spacing, rng)
    h = cell * spacing
    c = np.floor(x / h).astype(np.int64)
    keys, cell_of = np.unique(c, axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
    ncell = len(keys)
    mc = np.zeros((ncell, 3))
    np.add.at(mc, cell_of, m)
    center = (keys + 0.5) * h
    w = np.einsum("ij,ij->i", m, mc[cell_of])
    first = np.zeros((ncell, 3))
    np.add.at(first, cell_of, w[:, None] * (x - center[cell_of]))
    pos = center + np.clip(first / np.sum(mc**2, 1, keepdims=True), -0.5 * h, 0.5 * h)  # "moment" source
    d = x - pos[cell_of]
    q = np.zeros((ncell, 3, 3))
    np.add.at(q, cell_of, m[:, :, None] * d[:, None, :])
    s2 = np.zeros((ncell, 3, 3, 3))
    np.add.at(s2, cell_of, m[:, :, None, None] * d[:, None, :, None] * d[:, None, None, :])
    targets = np.sort(rng.choice(n, size=min(n, sample), replace=False))
    b_ref, g_ref = dipole_fields_direct(x, m, targets=targets)
    mt = m[targets]
    names = (
        "order 1 (paper): dipole, B + G d, G",
        "+ first moment only",
        "+ second-order target step only",
        "order 2 (= far_order 2)",
        "exact sources, second-order target step",
        "at each particle: dipole",
        "at each particle: dipole + first moment",
        "at each particle: + second moment",
        "+ second moment, second-order target step",
        "order 3 (= far_order 3): + third-order step",
        "exact sources, third-order target step",
        "order 3 + next order of G (d^6 terms)",
    )
    out = {k: ([], []) for k in names}
    exact = ([], [])

    def add(k, b, g):
        out[k][0].append(b)
        out[k][1].append(g)
    for i in targets:
        t = cell_of[i]
        farc = np.abs(keys - keys[t]).max(1) > 1
        farp = farc[cell_of]
        t2, t3, _ = _inverse_r_derivatives(x[i] - x[farp])
        exact[0].append(np.einsum("sab,sb->a", t2, m[farp]))
        exact[1].append(np.einsum("sabc,sb->ac", t3, m[farp]))
        di = x[i] - pos[t]
        # cell-level local expansion at pos[t] from the far cells' moments
        t2, t3, t4 = _inverse_r_derivatives(pos[t] - pos[farc])
        t5 = t5c = _fifth_derivative(pos[t] - pos[farc])
        M, Q, S = mc[farc], q[farc], s2[farc]
        b1, g1, h1 = (np.einsum("sab,sb->a", t2, M), np.einsum("sabc,sb->ac", t3, M), np.einsum("sabcd,sb->acd", t4, M))
        bq, gq = -np.einsum("sabc,sbc->a", t3, Q), -np.einsum("sabcd,sbc->ad", t4, Q)
        bs, gs = 0.5 * np.einsum("sabcd,sbcd->a", t4, S), 0.5 * np.einsum("sabcdf,sbcd->af", t5, S)
        hq = -np.einsum("sabcdf,sbc->adf", t5, Q)

        def step(b, g, hh, second):
            if not second:
                return b + g @ di, g
            hd = np.einsum("acd,c->ad", hh, di)
            return b + g @ di + 0.5 * hd @ di, g + hd

        for k, (b, g, hh, second) in zip(
            names[:4], ((b1, g1, h1, False), (b1 + bq, g1 + gq, h1, False), (b1, g1, h1, True), (b1 + bq, g1 + gq, h1, True))
        ):
            add(k, *step(b, g, hh, second))
        # exact sources: B, G, H of the far particles themselves at pos[t]
        t2, t3, t4 = _inverse_r_derivatives(pos[t] - x[farp])
        add(names[4], *step(np.einsum("sab,sb->a", t2, m[farp]), np.einsum("sabc,sb->ac", t3, m[farp]), np.einsum("sabcd,sb->acd", t4, m[farp]), True))
        # expanded sources evaluated at the particle itself
        t2, t3, t4 = _inverse_r_derivatives(x[i] - pos[farc])
        t5 = _fifth_derivative(x[i] - pos[farc])
        pb, pg = np.einsum("sab,sb->a", t2, M), np.einsum("sabc,sb->ac", t3, M)
        add(names[5], pb, pg)
        pb, pg = pb - np.einsum("sabc,sbc->a", t3, Q), pg - np.einsum("sabcd,sbc->ad", t4, Q)
        add(names[6], pb, pg)
        pb, pg = pb + 0.5 * np.einsum("sabcd,sbcd->a", t4, S), pg + 0.5 * np.einsum("sabcdf,sbcd->af", t5, S)
        add(names[7], pb, pg)
        add(names[8], *step(b1 + bq + bs, g1 + gq + gs, h1 + hq, True))

        def step3(b, g, hh, kk, ll=None):
            hd = np.einsum("acd,c->ad", hh, di)
            kdd = np.einsum("acde,d,e->ac", kk, di, di)
            b = b + g @ di + 0.5 * hd @ di + kdd @ di / 6.0
            g = g + hd + 0.5 * kdd
            if ll is not None:
                lddd = np.einsum("acdef,d,e,f->ac", ll, di, di, di)
                b, g = b + lddd @ di / 24.0, g + lddd / 6.0
            return b, g

        k1 = np.einsum("sabcde,sb->acde", t5c, M)
        add(names[9], *step3(b1 + bq + bs, g1 + gq + gs, h1 + hq, k1))
        t6c = _sixth_derivative(pos[t] - pos[farc])
        add(
            names[11],
            *step3(
                b1 + bq + bs,
                g1 + gq + gs,
                h1 + hq + 0.5 * np.einsum("sabcdef,sbcd->aef", t6c, S),
                k1 - np.einsum("sabcdef,sbc->adef", t6c, Q),
                np.einsum("sabcdef,sb->acdef", t6c, M),
            ),
        )
        t2, t3, t4 = _inverse_r_derivatives(pos[t] - x[farp])
        t5 = _fifth_derivative(pos[t] - x[farp])
        mf = m[farp]
        add(
            names[10],
            *step3(
                np.einsum("sab,sb->a", t2, mf),
                np.einsum("sabc,sb->ac", t3, mf),
                np.einsum("sabcd,sb->acd", t4, mf),
                np.einsum("sabcde,sb->acde", t5, mf),
            ),
        )
    eb, eg = np.array(exact[0]), np.array(exact[1])
    f_ref = np.einsum("tba,tb->ta", g_ref, mt)
    rows = []
    for k, (bb, gg) in out.items():
        bb, gg = np.array(bb), np.array(gg)
        err_b = float(np.linalg.norm(bb - eb) / np.linalg.norm(b_ref))
        err_f = float(np.linalg.norm(np.einsum("tba,tb->ta", gg - eg, mt)) / np.linalg.norm(f_ref))
        rows.append(dict(variant=k, err_B=err_b, err_F=err_f))
    return rows, ncell


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="part", required=True)
    sp = sub.add_parser("speed", help="speed against error of the far-field methods in a plate layer")
    sp.add_argument("--n", type=int, nargs="+", default=[5000, 20000])
    sp.add_argument("--spacing", type=float, default=1.0e-3, help="lattice pitch of the layer [m]")
    sp.add_argument("--cell", type=float, nargs="+", default=[2.0], help="cell sizes h in units of the pitch")
    sp.add_argument("--block", type=int, nargs="+", default=[1], help="near_block values (each with each --cell)")
    sp.add_argument("--repeat", type=int, default=3)
    sp.add_argument("--sample", type=int, default=2000, help="particles checked against the float64 sum")
    sp.add_argument("--methods", nargs="+", default=None, choices=[m[0] for m in METHODS], help="only these rows (default all); the direct \"cells\" rows are O(M^2) in the cells")
    ev = sub.add_parser("every", help="error of far_every = k in a bar_magnet run")
    ev.add_argument("--particles", type=int, default=3000)
    ev.add_argument("--far", default="cells", choices=["cells", "fft"])
    ev.add_argument("--order", type=int, default=1, choices=[1, 2, 3])
    ev.add_argument("--k", type=int, nargs="+", default=[1, 2, 5, 10, 20])
    ev.add_argument("--windows", type=int, nargs="+", default=[0, 1000], help="first steps of the recorded windows")
    ev.add_argument("--width", type=int, default=40, help="steps per window (a multiple of every k keeps all ages)")
    dg = sub.add_parser("diagnose", help="float64 split of the expansion error into source and target side")
    dg.add_argument("--n", type=int, default=2000)
    dg.add_argument("--spacing", type=float, default=1.0e-3)
    dg.add_argument("--cell", type=float, default=2.0)
    dg.add_argument("--sample", type=int, default=400)
    for q in (sp, ev, dg):
        harness.add_arguments(q)
        q.add_argument("--seed", type=int, default=42)
    args = p.parse_args(argv)
    args.device = harness.setup(args)
    if args.part == "speed":
        # the same layer and sample for every block and cell size at one N
        rows = [
            r
            for n in args.n
            for block in args.block
            for cell in args.cell
            for r in bench_speed(n, args.spacing, cell, args.repeat, args.sample, args.device, np.random.default_rng(args.seed), args.methods, block)
        ]
        print_speed(rows, args)
    elif args.part == "diagnose":
        rows, ncell = diagnose(args.n, args.spacing, args.cell, args.sample, args.seed)
        print(f"float64, plate layer N = {args.n}, h = {args.cell} pitches, {ncell} cells, {args.sample} sampled particles")
        harness.print_table(rows, [harness.Column("variant", "variant"), harness.Column("err B", "err_B", ".2e"), harness.Column("err F", "err_F", ".2e")])
    else:
        rows = []
        for k in args.k:
            r, per_step = bench_every(k, args)
            for row in r:
                row["ms_per_step"] = 1e3 * per_step
            rows += r
        print_every(rows, args)
    harness.write_json(args.json, rows, harness.provenance(args.device, args, precision="float32 pairs, float64 sums; FFT float32 on the device"))


if __name__ == "__main__":
    main()
