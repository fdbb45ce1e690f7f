"""Correctness probe of the CUDA step at scale: run bar_magnet at growing N with Warp's per-launch
error check (``wp.config.verify_cuda``), stage by stage, so that an illegal address names the
kernel and the stage that raised it; then time the whole step where it ran.

    python benchmarks/gpu_probe.py --device cuda:0 --n 100000 1000000 [--steps 3] [--json out.json]

Each size runs in its own process (a CUDA illegal address poisons the context): the parent only
collects what each child prints as one JSON line.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import traceback
from pathlib import Path

if not __package__:  # run as a file (python benchmarks/<name>.py): the repository root on the path
    sys.path.append(str(Path(__file__).resolve().parents[1]))
from benchmarks import harness  # noqa: E402


def child(n: int, steps: int, device: str, scene: str, verify: bool, events: bool = False) -> dict:
    import warp as wp

    wp.config.verify_cuda = verify
    wp.config.log_level = wp.LOG_WARNING  # no greeting, no module-load lines
    from warpmag.kernels import integrate as kint
    from warpmag.bench import scaled_scene
    from warpmag.simulation import Simulation

    out = {"n": n, "scene": scene, "verify_cuda": verify, "stage": None, "ok": False}
    try:
        out["stage"] = "build"
        t0 = time.perf_counter()
        sim = Simulation(scaled_scene(scene, n), particles=n, device=device, seed=0)
        wp.synchronize_device(device)
        out["build_s"] = time.perf_counter() - t0
        out["particles"] = sim.particle_count
        st = sim.wp_state
        model = sim.model
        for i in range(steps):
            out["stage"] = f"step {i}: clear"
            wp.launch(kint.clear_wrench, dim=model.particle_count, inputs=[], outputs=[st.particle_f, st.particle_tau], device=model.device)
            for stage in sim.solver.stages:
                out["stage"] = f"step {i}: {stage.name}"
                stage.eval(model, st)
                wp.synchronize_device(device)
        out["stage"] = "whole steps"
        sim.step(steps)
        wp.synchronize_device(device)
        out["stage"] = "timed"
        out["verified_steps"] = steps  # the checked part passed; a graph capture cannot run verified
        wp.config.verify_cuda = False
        with harness.timer(device, events) as t:
            sim.step(20)
        out["step_ms"] = t.seconds / 20 * 1e3
        stages = {}
        for stage in sim.solver.stages:
            stages[stage.name] = harness.time_call(lambda stage=stage: stage.eval(model, st), device, repeat=5, cuda_events=events) * 1e3
        out["stages_ms"] = stages
        if device.startswith("cuda"):
            out["mem_used_GB"] = (wp.get_device(device).total_memory - wp.get_device(device).free_memory) / 1e9
        out["ok"] = True
        out["stage"] = None
    except Exception as e:  # the point of the probe: report, never hide
        out["error"] = f"{type(e).__name__}: {e}"
        out["traceback"] = traceback.format_exc()[-3000:]
    return out


def main(argv=None) -> int:
    import argparse

    p = harness.parser(__doc__, device="cuda:0")
    p.add_argument("--n", type=int, nargs="+", default=[100000, 1000000])
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--scene", default="bar_magnet")
    p.add_argument("--no-verify", action="store_true")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        print("RESULT " + json.dumps(child(a.n[0], a.steps, a.device, a.scene, not a.no_verify, a.cuda_events)), flush=True)
        return 0
    results = []
    for n in a.n:
        cmd = [sys.executable, __file__, "--child", "--device", a.device, "--n", str(n), "--steps", str(a.steps), "--scene", a.scene]
        if a.no_verify:
            cmd.append("--no-verify")
        if a.cuda_events:
            cmd.append("--cuda-events")
        r = subprocess.run(cmd, capture_output=True, text=True)
        line = [x for x in r.stdout.splitlines() if x.startswith("RESULT ")]
        res = json.loads(line[-1][7:]) if line else {"n": n, "ok": False, "error": f"child exited {r.returncode}", "stderr": r.stderr[-3000:]}
        results.append(res)
        msg = f"N={n:>9d} ok={res['ok']}"
        if res.get("ok"):
            msg += f" step {res['step_ms']:.3f} ms  " + ", ".join(f"{k} {v:.3f}" for k, v in res["stages_ms"].items()) + f"  mem {res.get('mem_used_GB', 0):.1f} GB"
        else:
            msg += f" at {res.get('stage')}: {res.get('error')}\n{res.get('traceback', res.get('stderr', ''))}"
        print(msg, flush=True)
    stages = list(dict.fromkeys(k for r in results for k in r.get("stages_ms", {})))
    cols = [
        harness.Column("N", "n", "d"),
        harness.Column("ok", lambda r: str(r["ok"])),
        harness.Column("step ms", "step_ms", ".3f"),
        *(harness.Column(f"{s} ms", lambda r, s=s: r.get("stages_ms", {}).get(s), ".3f") for s in stages),
        harness.Column("mem GB", "mem_used_GB", ".1f"),
        harness.Column("failed at", "stage"),
    ]
    harness.print_table(results, cols, title="summary:")
    if a.json:
        try:  # the parent has not touched the device so far: a broken context must not cost the results
            dev = harness.setup(a)
        except Exception:  # noqa: BLE001
            dev = None
        harness.write_json(a.json, results, harness.provenance(dev, a))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
