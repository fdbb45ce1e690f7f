"""Golden trajectories: short CPU runs whose final state must stay the same to the bit.

Each case runs a built-in scene from its strewing (seed 0) on the CPU for a few dozen to a few
hundred steps and hashes the raw bytes of the final positions, orientations, velocities, angular
velocities and moments (sha256 of each float32 array). A refactor that leaves the physics alone
leaves every hash unchanged; one that reorders a floating-point sum changes them, and the failure
says which arrays differ and by how much (against tests/data/golden_final_state.npz, the same
final arrays).

The cases cover the step's stages: the magnetic near field (charge pairs and point dipoles), the
cell far field (direct at orders 2 and 3, and by FFT on its lattice), particle contacts, the
plate, wire colliders, selective mass scaling and tapping. The strewing regions are shrunk (scene
overrides) so that filings touch within the run: over a pole of the bar magnet, in a box around
one of four_wires' rods (its collider contacts start after ~550 steps), and on a small plate for
the FFT (its lattice spans the plate).

The hashes hold for the Warp version, CPU kind and numpy they were recorded with (GOLDEN_ENV).
Regenerate them ONLY for a change that is meant to alter trajectories, and say so in its commit:

    python tests/test_golden.py --regenerate     # prints the new GOLDEN table, rewrites the .npz
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).parent / "data" / "golden_final_state.npz"
ARRAYS = ("positions", "orientations", "velocities", "angular_velocities", "moments")

# over the bar magnet's -x pole (x = -0.03 m): strong gradients, filings touch within ~50 steps
POLE = {"strew.x": [-0.033, -0.027], "strew.y": [-0.003, 0.003], "strew.height": [0.03e-3, 0.3e-3]}
# the far-field lattice spans the plate: a 16 mm plate keeps the FFT's lattice small
SMALL_PLATE = {"plate.size": [0.016, 0.016], "strew.x": [-0.003, 0.003], "strew.y": [-0.003, 0.003], "strew.height": [0.03e-3, 0.2e-3]}
# around four_wires' rod at (-0.02, -0.02) (radius 1 mm): collider contacts from step ~550
ROD = {"strew.x": [-0.0215, -0.0185], "strew.y": [-0.0215, -0.0185], "strew.height": [0.03e-3, 0.5e-3]}

# name: (scene, overrides, particles, steps)
CASES = {
    # magnetics (charge-pair near field, one sweep), contacts, plate
    "bar_magnet_near": ("bar_magnet", POLE, 100, 100),
    # + far field by FFT on the plate's lattice (order 1)
    "bar_magnet_fft": ("bar_magnet", {**SMALL_PLATE, "magnetics.far_field": "fft"}, 100, 100),
    # + direct cell far field of order 2, point-dipole near field (softened)
    "bar_magnet_cells_point": ("bar_magnet", {**POLE, "magnetics.far_field": "cells", "magnetics.far_order": 2, "magnetics.close_range": "point"}, 100, 100),
    # + order 3 reused every 3 steps, 5x5x5 near block, moments updated every 2 steps
    "bar_magnet_cells_order3": (
        "bar_magnet",
        {**POLE, "magnetics.far_field": "cells", "magnetics.far_order": 3, "magnetics.far_every": 3, "magnetics.near_block": 2, "magnetics.update_every": 2},
        100,
        100,
    ),
    # wire colliders, with the scene's own mass scaling and tapping
    "four_wires_rod": ("four_wires", ROD, 60, 600),
    # mass scaling and tapping switched on by overrides (a fast, small tap: 2 kHz, 1 um)
    "bar_magnet_scaling_tapping": (
        "bar_magnet",
        {**POLE, "contact.mass_scaling": True, "contact.mass_scale_ratio": 0.8, "tapping.amplitude": 1.0e-6, "tapping.frequency": 2000.0},
        100,
        100,
    ),
}

# first recorded at d0a9503 (unchanged through f94ddc4); regenerated for the float32 charge-pair
# close range and the capsule prefilter's rounding bound (commit "precision where it pays"), which
# change trajectories by design (warp-lang 1.19.0, numpy 2.4.6, AMD EPYC, x86_64); see the module docstring
GOLDEN_ENV = {"commit": "precision", "warp": "1.19.0", "numpy": "2.4.6", "machine": "x86_64", "cpu_features": "avx2,fma"}
GOLDEN = {
    'bar_magnet_near': {
        'positions': 'bcf1c0b75e921b94b727ff37932984589d448b324d10060165aeb4320472e9f0',
        'orientations': '36479d910cb1825e0f5e6e956525bffd93317af6cae85d1d5cda33cd97b8e117',
        'velocities': '7f9cede6120484d27aa9fd125feb183aff4988ab9ab5760e070e14a597899425',
        'angular_velocities': '0f7b89cd5e3bc34cf0d1ea4222d1841e7fbae2f4006be286584583497c45224c',
        'moments': '1c6821eb3f4f4f621175284b2c2bc9a80d66cd8b7d37cf4a13ab654426249b1f',
    },
    'bar_magnet_fft': {
        'positions': 'a240e6db6c90d6b5cc45a8c54ffdc0ee8908346d68a1066d789155f459ab2bb0',
        'orientations': 'b4249575a0e6f62d77f428157ddc7bdd8b795d84480afc8ba3216438ae3de79a',
        'velocities': '760f11b6001d995afbbfeebed9c808cada0742724346bf11b1e766809660f215',
        'angular_velocities': '20e146855f1da8d97fea8bba4229b7e9168ccc65ba29872d67c3dff255aa9494',
        'moments': '8234654ec92622cef0aab02706cff65690aa8888a2e99365595ff2ec03a27547',
    },
    'bar_magnet_cells_point': {
        'positions': 'b6b9c19a5602373e1e2bc2b3f04c74e02a108caacfb7a36d043842821ae6d436',
        'orientations': '1c94cd81eba492596f4fe4ae5841d2cd4853a780a89886c7727f557b77ce78f5',
        'velocities': 'c9686bd85addb2e04f56a1527de1f941957f0781319505d06d2c2c29319e93b1',
        'angular_velocities': 'ec981927ffc3b7ec43709825f03a432d8267284f338175a0b59e1453e46bff6d',
        'moments': 'f571d453620ba7a5dedb9ca684611928e9ead62d7266292cbef49cddfb1fddc7',
    },
    'bar_magnet_cells_order3': {
        'positions': 'e825442085b8c57cd97c613ca3ca07787653ae1c7ae3b57528eface5abbba3af',
        'orientations': 'd717109de874ed157edc5170d9cc4624d0f043c461ec7b6c57a0eec29b39b533',
        'velocities': '49f400287783f72c95b129de98c47bdc421a04ace26da7be6719088df80fd0d5',
        'angular_velocities': 'c308d46a816fed66d6478c31dd2fd579895b438c5f1566dd9d4d07b2fb813184',
        'moments': '246168bf163bc43c1a7d7c21088bb37e593ab4253ba250fe279947726866c606',
    },
    'four_wires_rod': {
        'positions': 'fa3820031d855a73f4789fe49f9342ce971e14187cf64ce5e66fd25500c21699',
        'orientations': '5dc5b7b1f731212d76ee71bf28312e9bdb87dc16cebeecd4eaf0951a113ae550',
        'velocities': 'e085089c63bcf0d4e50bfe7f85df528787f855fca6fe42de36cc2f7ba50f6c6e',
        'angular_velocities': 'b42788bc48a1af21aa29553e5c293e89414c8395b1176505fca913e91344c424',
        'moments': 'dca583270d09fa91bacd9c2f62ab6c0d8f28e0884432436e891fb0920b7f23ea',
    },
    'bar_magnet_scaling_tapping': {
        'positions': 'ddcc75ddffa0cab91a7847dcf2662885cebba8f27d1579bfaf228156b48ea29b',
        'orientations': 'c30eeb1bccde3cc76c3bca5b88de29b31a7dad4e1566851aca1547b8a9e87d51',
        'velocities': '672074a3bfed1855d960613663af2c5f4a74182f54bc559a393115097c8d72d4',
        'angular_velocities': '26e671e30e5d28a588cc6f83f5dc0235aceaf9def7cc19992c23c5ba2e5ec709',
        'moments': 'ea015447516d4acf34b7ac9e6aeaecfa92fa23895c60116adb75ac3d3d8ff206',
    },
}


def run_case(name: str) -> dict[str, np.ndarray]:
    """The final arrays of one case (float32, as the device state holds them)."""
    import warpmag

    scene_name, overrides, particles, steps = CASES[name]
    scene = warpmag.load_scene(scene_name, overrides=overrides)
    sim = warpmag.Simulation(scene, particles=particles, device="cpu", seed=0)
    sim.step(steps)
    snap = sim.snapshot() if callable(getattr(sim, "snapshot", None)) else sim.state  # numpy copies
    return {k: np.ascontiguousarray(getattr(snap, k)) for k in ARRAYS}


def digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def _environment() -> dict:
    import platform

    import warp as wp

    try:  # the instruction-set extensions a CPU kernel's code generation may use
        flags = set(open("/proc/cpuinfo").read().split("flags")[1].split("\n")[0].split())
    except (OSError, IndexError):
        flags = set()
    features = ",".join(f for f in ("avx2", "avx512f", "fma") if f in flags)
    return {"warp": wp.config.version, "numpy": np.__version__, "machine": platform.machine(), "cpu_features": features}


def _explain(name: str, got: dict[str, np.ndarray], bad: list[str]) -> str:
    """Which arrays differ, and by how much against the stored final state."""
    lines = [f"golden case {name!r} ({CASES[name][0]}, {CASES[name][2]} particles, {CASES[name][3]} steps): final state changed in {', '.join(bad)}"]
    ref = np.load(DATA) if DATA.exists() else None
    for k in ARRAYS:
        a = got[k]
        mark = "DIFFERS"
        if k not in bad:
            lines.append(f"  same    {k}")
            continue
        if ref is None or f"{name}/{k}" not in ref:
            lines.append(f"  {mark} {k}: sha256 {digest(a)[:16]} (no stored reference to compare)")
            continue
        r = ref[f"{name}/{k}"]
        if r.shape != a.shape or r.dtype != a.dtype:
            lines.append(f"  {mark} {k}: shape/dtype {a.shape} {a.dtype}, stored {r.shape} {r.dtype}")
            continue
        d = np.abs(a.astype(np.float64) - r.astype(np.float64))
        if not np.all(np.isfinite(a)):
            lines.append(f"  {mark} {k}: {int((~np.isfinite(a)).sum())} non-finite entries")
            continue
        worst = np.unravel_index(int(np.argmax(d)), d.shape)
        scale = float(np.abs(r).max()) or 1.0
        lines.append(
            f"  {mark} {k}: max |diff| {d.max():.3e} (of max |value| {scale:.3e}; relative {d.max() / scale:.1e}) at particle {worst[0]}, "
            f"{int((d.reshape(len(d), -1) > 0).any(axis=1).sum())} of {len(d)} particles differ"
        )
    env = _environment()
    if any(env[k] != GOLDEN_ENV[k] for k in env):
        lines.append(f"  recorded with {GOLDEN_ENV}; running {env}: a different Warp, numpy or CPU kind can change the bits alone")
    return "\n".join(lines)


@pytest.mark.parametrize("name", list(CASES))
def test_golden_trajectory(name):
    env = _environment()
    if any(env[k] != GOLDEN_ENV[k] for k in env):
        # the bits are pinned for one Warp, numpy and CPU kind; elsewhere they may differ with
        # the physics unchanged (the suite's own determinism tests still run everywhere)
        pytest.skip(f"golden hashes recorded with {GOLDEN_ENV}, running {env}")
    got = run_case(name)
    expected = GOLDEN[name]
    bad = [k for k in ARRAYS if digest(got[k]) != expected[k]]
    if bad:
        pytest.fail(_explain(name, got, bad), pytrace=False)


def test_golden_data_matches_hashes():
    """The stored final arrays are the ones the hashes were taken of (so the diffs above are fair)."""
    ref = np.load(DATA)
    assert sorted(ref.files) == sorted(f"{n}/{k}" for n in CASES for k in ARRAYS)
    for n in CASES:
        for k in ARRAYS:
            assert digest(ref[f"{n}/{k}"]) == GOLDEN[n][k], f"{n}/{k}"


def _regenerate():
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no greeting, no module-load lines
    finals = {n: run_case(n) for n in CASES}
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **{f"{n}/{k}": a for n, arrs in finals.items() for k, a in arrs.items()})
    print("GOLDEN = {")
    for n, arrs in finals.items():
        print(f"    {n!r}: {{")
        for k in ARRAYS:
            print(f"        {k!r}: {digest(arrs[k])!r},")
        print("    },")
    print("}")
    print(f"# environment: {_environment()}; wrote {DATA} ({DATA.stat().st_size} bytes)")


if __name__ == "__main__":
    if "--regenerate" in sys.argv:
        _regenerate()
    else:
        print(__doc__)
