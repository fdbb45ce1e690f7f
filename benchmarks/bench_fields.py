"""Field sources and magnetisation models: device time and float32 error vs the float64 host reference.

Command: python benchmarks/bench_fields.py --device cpu --n 10000 [--json out.json]

Each source is timed with its own specialised field kernel (``DeviceField.kernel``) and with the
kernel of every source kind (``eval_field_points``) on the same points.

For each source kind, B + grad B at N random points 0.2 to 20 source sizes away (one kernel
launch, timed after a warm-up, bracketed by wp.synchronize_device); for each magnetisation model,
N particles in random fields and orientations. Errors: max and median of |B - B_ref|/|B_ref|
and |G - G_ref|_F/|G_ref|_F over the points (models: angle of m and relative |m| error).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import warp as wp

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402
from warpmag.fields import CuboidMagnet, CurrentLoop, CylinderMagnet, Dipole, Solenoid, Superposition, UniformField, Wire
from warpmag.kernels.fields import eval_field_points
from warpmag.kernels.magnetize import compute_moments
from warpmag.particles import MODELS, demag_factors, moments_reference


def _sources():
    ax = np.array([0.3, -0.4, 0.5]) / np.linalg.norm([0.3, -0.4, 0.5])
    return {
        "cuboid": CuboidMagnet([0, 0, 0], [0.02, 0.01, 0.03], [0.3, -0.5, 1.1], [0.1, 0.2, 0.3, 0.927]),
        "cylinder": CylinderMagnet([0, 0, 0], ax, 0.02, 0.03, 1.2),
        "loop": CurrentLoop([0, 0, 0], ax, 0.01, 3.0),
        "solenoid": Solenoid([0, 0, 0], ax, 0.01, 0.03, 120, 2.0),
        "wire": Wire([0, 0, 0], [0.01, -0.02, 0.015], 3.0),
        "dipole": Dipole([0, 0, 0], [0.1, 0.2, -0.3]),
        "uniform": UniformField([1e-3, -2e-3, 5e-4]),
    }


def _time_launch(fn, repeats, device):
    return harness.time_call(fn, device, repeat=repeats, warmup=1)  # warm-up: compile/load


def bench_sources(n, repeats, device, rng):
    rows = []
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * 0.03 * np.exp(rng.uniform(np.log(0.2), np.log(20.0), (n, 1)))
    pts = wp.array(p.astype(np.float32), dtype=wp.vec3, device=device)
    b = wp.zeros(n, dtype=wp.vec3, device=device)
    g = wp.zeros(n, dtype=wp.mat33, device=device)
    for name, src in _sources().items():
        dev = Superposition([src]).to_device(device)

        def run(dev=dev, kernel=None):
            wp.launch(kernel or dev.kernel, dim=n, inputs=[dev.source_kind, dev.source_data, dev.source_count, pts], outputs=[b, g], device=device)

        # the kernel of every source kind on the same points, for the cost of the specialisation
        t_all = _time_launch(lambda dev=dev: run(dev, eval_field_points), repeats, device)
        t = _time_launch(run, repeats, device)
        b_ref, g_ref = src.field_and_gradient(p.astype(np.float32).astype(np.float64))
        eb = np.linalg.norm(b.numpy() - b_ref, axis=1) / np.linalg.norm(b_ref, axis=1)
        gs = np.maximum(np.linalg.norm(g_ref, axis=(1, 2)), np.linalg.norm(b_ref, axis=1) / 0.03)
        eg = np.linalg.norm(g.numpy() - g_ref, axis=(1, 2)) / gs
        rows.append({"case": f"field/{name}", "n": n, "time_ms": 1e3 * t, "ns_per_item": 1e9 * t / n,
                     "err_med": float(np.median(eb)), "err_max": float(np.max(eb)),
                     "grad_err_med": float(np.median(eg)), "grad_err_max": float(np.max(eg)),
                     "ns_per_item_all_kinds": 1e9 * t_all / n})  # fmt: skip
    return rows


def bench_models(n, repeats, device, rng, n_check=2000):
    rows = []
    ms = 1.7e6
    axes = np.sort(1e-4 * rng.uniform(0.1, 1.0, (n, 3)), axis=1)[:, ::-1].copy()
    demag = demag_factors(axes)
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    h = rng.normal(size=(n, 3)) * ms * 10.0 ** rng.uniform(-3, 1, (n, 1))
    arrs = [wp.array(x.astype(np.float32), dtype=t, device=device) for x, t in ((axes, wp.vec3), (demag, wp.vec3), (quat, wp.quat), (h, wp.vec3))]
    out = wp.zeros(n, dtype=wp.vec3, device=device)
    for model, code in MODELS.items():

        def run(code=code):
            wp.launch(compute_moments, dim=n, inputs=[arrs[0], arrs[1], ms, 100.0, code, arrs[2], arrs[3]], outputs=[out], device=device)

        t = _time_launch(run, repeats, device)
        k = min(n, n_check)
        ref = moments_reference(h[:k], quat[:k], axes[:k], ms, 100.0, model, demag=demag[:k])
        m = out.numpy()[:k]
        ang = np.arctan2(np.linalg.norm(np.cross(m, ref), axis=1), np.einsum("ni,ni->n", m, ref))
        rows.append({"case": f"moment/{model}", "n": n, "time_ms": 1e3 * t, "ns_per_item": 1e9 * t / n,
                     "err_med": float(np.median(ang)), "err_max": float(np.max(ang)),
                     "grad_err_med": float("nan"), "grad_err_max": float("nan")})  # fmt: skip
    return rows


COLUMNS = [
    harness.Column("case", "case"),
    harness.Column("ms", "time_ms", ".3f"),
    harness.Column("ns/item", "ns_per_item", ".1f"),
    harness.Column("all kinds", "ns_per_item_all_kinds", ".1f"),
    harness.Column("err med", "err_med", ".1e"),
    harness.Column("err max", "err_max", ".1e"),
    harness.Column("gerr med", "grad_err_med", ".1e"),
    harness.Column("gerr max", "grad_err_max", ".1e"),
]


def main(argv=None):
    parser = harness.parser(__doc__)
    parser.add_argument("--n", type=int, default=10_000, help="points / particles")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    device = wp.get_device(harness.setup(args))
    rng = np.random.default_rng(42)
    rows = bench_sources(args.n, args.repeats, device, rng) + bench_models(args.n, args.repeats, device, rng)
    print(f"device {device.name} ({device.alias}), N = {args.n}, warp {wp.__version__}")
    harness.print_table(rows, COLUMNS)
    print("ns/item: the field kernel of the source's own kind (what a scene launches); all kinds: the kernel of every kind")
    print("errors: fields |dB|/|B| and |dG|/max(|G|, |B|/size); moments: angle [rad] vs float64 reference")
    harness.write_json(args.json, rows, harness.provenance(device, args, precision="float32 device vs float64 host", n=args.n, repeats=args.repeats))


if __name__ == "__main__":
    main()
