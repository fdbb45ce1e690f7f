"""Contact cost in dense 3-D piles: uniform needles against a wide spread of shapes and sizes.

Command: python benchmarks/bench_pile.py --device cpu --n 1000 [--steps 12000] [--json out.json]

Each case drops N particles onto a small patch of the plate (the strewing box is sized so that
they land several layers deep), lets them settle for ``--steps`` steps under gravity and drag,
then measures per particle: neighbours within the bounding spheres (what the hash-grid query
tests), pairs past the capsule prefilter (what reaches the exact test), touching pairs, and the
contact stage's time per step (grid build + the two contact kernels, median of ``--repeat``).

Cases: "uniform" (5:1 needles, a = 0.25 mm), and "mixed" (the pile of the contact tests: 5:1
needles 0.3-0.5 mm long, 20:1 needles 0.8 mm long, discs 0.25 x 0.05 mm, blobs 0.2 x 0.15 x
0.1 mm: long semi-axes 0.2-0.8 mm, minor semi-axes 0.04-0.1 mm). The hash-grid cell follows the
largest particle, so small ones see more candidates: this is the cost of the size spread.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import warp as wp

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402

SCENE = """
[simulation]
dt = 5e-6
linear_drag = 50.0
angular_drag = 200.0
[plate]
size = [0.05, 0.05]
[particles]
count = {count}
{shapes}
[strew]
x = [-{half}, {half}]
y = [-{half}, {half}]
height = [0.1e-3, {top}]
[contact]
restitution = 0.3
friction_static = 0.4
friction_dynamic = 0.4
[physics]
magnetism = false
"""

SHAPES = {
    "uniform": [((0.25e-3,), (0.05e-3,), (0.05e-3,))],
    "mixed": [((0.3e-3, 0.5e-3), (0.06e-3, 0.1e-3), (0.06e-3, 0.1e-3)), ((0.8e-3,), (0.04e-3,), (0.04e-3,)), ((0.25e-3,), (0.24e-3,), (0.05e-3,)), ((0.2e-3,), (0.15e-3,), (0.1e-3,))],
}


def _shape_text(shapes):
    out = []
    for a, b, c in shapes:
        fmt = lambda v: str(list(v)) if len(v) == 2 else str(v[0])  # noqa: E731
        out.append(f"[[particles.shapes]]\na = {fmt(a)}\nb = {fmt(b)}\nc = {fmt(c)}\n")
    return "\n".join(out)


def run_case(kind: str, n: int, steps: int, repeat: int, device: str) -> dict:
    import warpmag
    from warpmag.kernels import reference as kref
    from warpmag.scene import parse_scene

    half = 0.8e-3 * np.sqrt(n / 100)  # two to three layers of filings once they have landed
    scene = parse_scene(SCENE.format(count=n, shapes=_shape_text(SHAPES[kind]), half=half, top=10.0e-3), path="<bench_pile>")
    sim = warpmag.Simulation(scene, device=device, seed=3)
    sim.step(steps)
    model, state = sim.model, sim.wp_state
    stage = next(s for s in sim.solver.stages if s.name == "contacts")
    cand = wp.zeros(n, dtype=wp.int32, device=device)
    caps = wp.zeros(n, dtype=wp.int32, device=device)
    stage.build_grid(state)
    wp.launch(
        kref.count_contact_candidates,
        dim=n,
        inputs=[stage.grid.id, stage.cell, model.particle_axes, 0, state.particle_pos, state.particle_quat],
        outputs=[cand, caps, wp.zeros(n, dtype=wp.int32, device=device)],
        device=device,
    )
    t_stage = harness.time_call(lambda: stage.eval(model, state), device, repeat=repeat, stat="median")
    axes = sim.model.semi_axes_np
    z = sim.snapshot().positions[:, 2]
    return {
        "case": kind,
        "n": n,
        "steps": steps,
        "layers": float(np.percentile(z, 95) / np.median(axes[:, 2]) / 2.0),
        "candidates_per_particle": float(cand.numpy().mean()),
        "capsule_pass_per_particle": float(caps.numpy().mean()),
        "touching_per_particle": float(stage.contact_count.numpy().mean()),
        "stage_us": 1e6 * t_stage,
        "stage_us_per_particle": 1e6 * t_stage / n,
    }


COLUMNS = [
    harness.Column("case", "case"),
    harness.Column("95% height [minor diameters]", "layers", ".1f"),
    harness.Column("candidates/p", "candidates_per_particle", ".1f"),
    harness.Column("past capsule/p", "capsule_pass_per_particle", ".1f"),
    harness.Column("touching/p", "touching_per_particle", ".2f"),
    harness.Column("stage us", "stage_us", ".0f"),
    harness.Column("us/particle", "stage_us_per_particle", ".2f"),
]


def main(argv=None):
    p = harness.parser(__doc__)
    p.add_argument("--n", type=int, default=1000)
    p.add_argument("--steps", type=int, default=12000)
    p.add_argument("--repeat", type=int, default=5)
    a = p.parse_args(argv)
    a.device = harness.setup(a)
    rows = [run_case(k, a.n, a.steps, a.repeat, a.device) for k in SHAPES]
    print(f"device {wp.get_device(a.device).name}, N = {a.n}, settled {a.steps} steps")
    harness.print_table(rows, COLUMNS)
    harness.write_json(a.json, rows, harness.provenance(a.device, a))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
