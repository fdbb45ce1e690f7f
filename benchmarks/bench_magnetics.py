"""Magnetics stage: per-part times of one step (external field, sweeps, dipole fields, forces).

Command: python benchmarks/bench_magnetics.py --device cpu --n 2000 5000 10000 [--json out.json]

For each N the particles (soft iron needles 0.5 x 0.1 x 0.1 mm, random in-plane directions) sit
in a plate-like layer (``warpmag.reference.samples.sample_plate_layer``, pitch ``--spacing``) over a
cuboid magnet, built through ``warpmag.Simulation.from_arrays``. The stage runs one untimed
step (JIT, allocation), then ``--repeat`` timed evaluations of its parts, each bracketed by
``wp.synchronize_device``:

* ``ext``: applied field and gradient at the particles (all sources, one kernel);
* ``bind``: binning, hash grid build and cell sort (once per step, shared by all sweeps);
* ``sweeps``: ``sweeps`` x (dipole field without gradient + moment update);
* ``final``: dipole field and gradient with the final moments (near + far);
* ``forces``: F = G^T m, tau = m x B.

Errors: relative RMS of the stage's dipole field B and force F (dipole part) against the
float64 numpy O(N^2) sum at the same moments, over at most ``--sample`` particles (softening off,
so both are point-dipole sums).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import warp as wp

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
import warpmag  # noqa: E402
from benchmarks import harness  # noqa: E402
from benchmarks.harness import rel_rms as _rel_rms  # noqa: E402
from warpmag.reference.dipole_sums import dipole_fields_direct
from warpmag.reference.samples import sample_plate_layer
from warpmag.kernels import magnetic_forces as kmag
from warpmag.scene import parse_scene

SCENE = """
[simulation]
dt = 5e-6
[plate]
size = [{size}, {size}]
[particles]
count = 0
magnetization = "soft"
[[particles.shapes]]
a = 0.5e-3
b = 0.1e-3
c = 0.1e-3
[strew]
height = [0.1e-3, 0.6e-3]
[physics]
contacts = false
plate = false
[magnetics]
far_field = "{far}"
far_order = {order}
far_every = {every}
near_block = {block}
sweeps = {sweeps}
cell_size = {cell}
close_range = "point"
softening = false
[[sources]]
type = "cuboid"
center = [0.0, 0.0, -0.008]
dimensions = [0.06, 0.012, 0.01]
polarization = [0.38, 0.0, 0.0]
"""


def _timed(device, fn, repeat):
    return 1e3 * harness.time_call(fn, device, repeat=repeat)


def bench_one(n, far, sweeps, spacing, cell, repeat, sample, device, rng, order=1, every=1, block=1):
    x, _ = sample_plate_layer(n, spacing, rng)
    size = np.ceil(np.sqrt(n)) * spacing
    x[:, :2] -= 0.5 * size
    x[:, 2] += 0.1e-3
    ang = rng.uniform(0.0, 2.0 * np.pi, n)
    quat = np.column_stack([np.zeros(n), np.zeros(n), np.sin(ang / 2), np.cos(ang / 2)])
    axes = np.tile([0.5e-3, 0.1e-3, 0.1e-3], (n, 1))
    scene = parse_scene(SCENE.format(size=1.02 * size, far=far, order=order, every=every, block=block, sweeps=sweeps, cell=cell * spacing), path="<bench>")
    sim = warpmag.Simulation.from_arrays(scene, x, quat, axes, device=device)
    stage = next(s for s in sim.solver.stages if s.name == "magnetics")
    model, st = sim.model, sim.wp_state
    sim.step(2)  # JIT, allocation, moments near their converged state
    dip = stage.dipoles

    def ext():
        wp.launch(
            stage.field.kernel,
            dim=n,
            inputs=[stage.field.source_kind, stage.field.source_data, stage.field.source_count, st.particle_pos],
            outputs=[stage.b_ext, stage.g_ext],
            device=model.device,
        )

    def sweep_all():
        for _ in range(sweeps):
            b = dip.evaluate(st.particle_moment, want_grad=False)[0]
            stage._sweep(model, st, b)

    def final():
        stage._b_dip, stage._g_dip = dip.evaluate(st.particle_moment, want_grad=True)

    def forces():
        wp.launch(
            kmag.apply_field_wrench,
            dim=n,
            inputs=[st.particle_moment, stage.b_ext, stage.g_ext, stage._b_dip, stage._g_dip, 1],
            outputs=[st.particle_f, st.particle_tau],
            device=model.device,
        )

    row = dict(n=n, far_field=far, far_order=order, far_every=every, near_block=block, sweeps=sweeps, capturable=stage.capturable)
    row["ext_ms"] = _timed(device, ext, repeat)
    row["bind_ms"] = _timed(device, lambda: dip.bind(st.particle_pos), repeat)
    row["sweeps_ms"] = _timed(device, sweep_all, repeat)
    row["final_ms"] = _timed(device, final, repeat)
    row["forces_ms"] = _timed(device, forces, repeat)
    row["stage_ms"] = _timed(device, lambda: stage.eval(model, st), repeat)
    row["neighbors_mean"] = float(dip.neighbor_count.numpy().mean())
    # errors of the final dipole field / force against the float64 direct sum at the same moments
    final()
    pos = st.particle_pos.numpy().astype(np.float64)
    m = st.particle_moment.numpy().astype(np.float64)
    targets = np.sort(rng.choice(n, size=min(n, sample), replace=False))
    b_ref, g_ref = dipole_fields_direct(pos, m, targets=targets)
    b = stage._b_dip.numpy()[targets].astype(np.float64)
    g = stage._g_dip.numpy()[targets].astype(np.float64)
    f = np.einsum("tba,tb->ta", g, m[targets])
    f_ref = np.einsum("tba,tb->ta", g_ref, m[targets])
    row["err_B"] = _rel_rms(b, b_ref)
    row["err_F"] = _rel_rms(f, f_ref)
    return row


def main(argv=None):
    p = harness.parser(__doc__)
    p.add_argument("--n", type=int, nargs="+", default=[2000, 5000, 10000])
    p.add_argument("--far", nargs="+", default=["none", "cells", "fft"])
    p.add_argument("--sweeps", type=int, default=2)
    p.add_argument("--order", type=int, default=1, help="magnetics.far_order")
    p.add_argument("--every", type=int, default=1, help="magnetics.far_every")
    p.add_argument("--block", type=int, default=1, help="magnetics.near_block")
    p.add_argument("--spacing", type=float, default=1.2e-3, help="lattice pitch of the layer [m]")
    p.add_argument("--cell", type=float, default=2.0, help="cell size in units of the pitch")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--sample", type=int, default=1000)
    p.add_argument("--seed", type=int, default=42)
    args = p.parse_args(argv)
    args.device = harness.setup(args)
    rng = np.random.default_rng(args.seed)
    rows = [
        bench_one(n, far, args.sweeps, args.spacing, args.cell, args.repeat, args.sample, args.device, rng, order=args.order, every=args.every, block=args.block)
        for n in args.n
        for far in args.far
    ]
    print(
        f"device {wp.get_device(args.device).name}, pitch {args.spacing} m, cell {args.cell} pitches, sweeps {args.sweeps}, "
        f"far_order {args.order}, far_every {args.every}, near_block {args.block}"
    )
    keys = ("ext_ms", "bind_ms", "sweeps_ms", "final_ms", "forces_ms", "stage_ms")
    cols = [harness.Column("N", "n", "d"), harness.Column("far", "far_field", align="right"), harness.Column("graph", lambda r: str(r["capturable"])[0], align="right")]
    cols += [harness.Column(k[:-3], k, ".2f") for k in keys]
    cols += [harness.Column("|Omega|", "neighbors_mean", ".1f"), harness.Column("err B", "err_B", ".4f"), harness.Column("err F", "err_F", ".4f")]
    harness.print_table(rows, cols)
    harness.write_json(args.json, rows, harness.provenance(args.device, args, precision="float32 pairs, float64 sums"))


if __name__ == "__main__":
    main()
