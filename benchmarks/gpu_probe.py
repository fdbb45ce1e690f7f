"""Correctness probe of the CUDA step at scale: run bar_magnet at growing N with Warp's per-launch
error check (``wp.config.verify_cuda``), stage by stage, so that an illegal address names the
kernel and the stage that raised it; then time the whole step where it ran.

    python benchmarks/gpu_probe.py --device cuda:0 --n 100000 1000000 [--steps 3] [--json out.json]

Each size runs in its own process (a CUDA illegal address poisons the context): the parent only
collects what each child prints as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import traceback


def child(n: int, steps: int, device: str, scene: str, verify: bool) -> dict:
    import warp as wp

    wp.config.verify_cuda = verify
    wp.config.quiet = True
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
        t0 = time.perf_counter()
        sim.step(20)
        wp.synchronize_device(device)
        out["step_ms"] = (time.perf_counter() - t0) / 20 * 1e3
        stages = {}
        for stage in sim.solver.stages:
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            for _ in range(5):
                stage.eval(model, st)
            wp.synchronize_device(device)
            stages[stage.name] = (time.perf_counter() - t0) / 5 * 1e3
        out["stages_ms"] = stages
        if device.startswith("cuda"):
            out["mem_used_GB"] = (wp.get_device(device).total_memory - wp.get_device(device).free_memory) / 1e9
        out["ok"] = True
        out["stage"] = None
    except Exception as e:  # the point of the probe: report, never hide
        out["error"] = f"{type(e).__name__}: {e}"
        out["traceback"] = traceback.format_exc()[-3000:]
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda:0")
    p.add_argument("--n", type=int, nargs="+", default=[100000, 1000000])
    p.add_argument("--steps", type=int, default=3)
    p.add_argument("--scene", default="bar_magnet")
    p.add_argument("--no-verify", action="store_true")
    p.add_argument("--json")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        print("RESULT " + json.dumps(child(a.n[0], a.steps, a.device, a.scene, not a.no_verify)), flush=True)
        return 0
    results = []
    for n in a.n:
        cmd = [sys.executable, __file__, "--child", "--device", a.device, "--n", str(n), "--steps", str(a.steps), "--scene", a.scene]
        if a.no_verify:
            cmd.append("--no-verify")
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
    if a.json:
        with open(a.json, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
