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
# close range and the capsule prefilter's rounding bound (commit "precision where it pays"), and
# again when strewing began to number the filings along a Z-order curve (the same filings under
# other ids: tests/test_strew.py checks that the run is the same, renumbered, to rounding), both
# by design (warp-lang 1.19.0, numpy 2.4.6, AMD EPYC, x86_64); see the module docstring
GOLDEN_ENV = {"commit": "zorder strewing", "warp": "1.19.0", "numpy": "2.4.6", "machine": "x86_64", "cpu_features": "avx2,fma"}
GOLDEN = {
    'bar_magnet_near': {
        'positions': 'df7ce95930a0b1ca7020be12274b36c48837445765e86df5c36ba2c8068bcdb2',
        'orientations': 'b8064a7140a3b32a294e76e177786a3940c9aa3f961d448865ac1128d02b2a8d',
        'velocities': '6b079cc83bc5cfa6d1aa7b435705f1c72359e067be7594691c40491759c3ee41',
        'angular_velocities': '43d9bbda048b05c8d2b1e6564e31dfc114e8c25fec777293777a5df56ac7dbd9',
        'moments': '7dbd88ba0bfc7c3c014d4a763ffa8227fb74aa82fdbbcf23203ef160137a0736',
    },
    'bar_magnet_fft': {
        'positions': '5350db3e50b6cc93a0b7117521ad75b19e7b6ea59daf4d11a103950dc0faeb2a',
        'orientations': '4fc7cecfc8623c8339d45d090b5b8fc32172f28b62c9c397ca19cda27151f7af',
        'velocities': 'a54dcdf1eb942700008bc56cbd704699c1d9ced3d2c36436a8a088b51c82e6dd',
        'angular_velocities': '377da534806645786f69c4dc038e02dbd51aee30dd584fe93a8d0b20473c5a8b',
        'moments': '90eccb7ecfb47be0ae64699f05e89f549126ba1708d7d6325f17ab0abfd9ea38',
    },
    'bar_magnet_cells_point': {
        'positions': '2b4e3a727cf3f610db244009048fdd49b4f2d9702d32f19f93c9eb0145949288',
        'orientations': '88144b5002b416dd43d03e44b5f08e4d05df71c82a86a86b181f26438bedbcda',
        'velocities': '32f07cbe8a49f89858e9bdae852c7f12a996cffaba26b8c7addb1445314299f1',
        'angular_velocities': 'e0c1e4c2b2e96c98b8d30fe13245431c7c090678cdd326f72f3b05f7059c04d2',
        'moments': '28544b8ba60e5e8874f9c873e3b6f6e737d9cf3bff27528912cf53ec94d9f81b',
    },
    'bar_magnet_cells_order3': {
        'positions': '5d0b9575ee70b1d3378307a23f9c0eb101ec23ad5eac8cee45beab1255d8e08c',
        'orientations': '58a3774a64250e1b3af730d01e00e33d953c2079302aa43b686ad49088cd5c0c',
        'velocities': '66420ab3f1a9477663157cecc1a520a53251ffd7d2753e1c13d1dbb6b93b98a7',
        'angular_velocities': '89b7fddde1a89ce7d0e0fbc40d6dd8b83237cb03a96f962f7b42924d0a6625a5',
        'moments': 'd797c2e1efb4d4a3878342484761699f40c10510c9dc72ae768f485973ef12b5',
    },
    'four_wires_rod': {
        'positions': '755c93ae8cfe29e9f5c5626e112a1916e6432fbda92972661cb7b9b30656ddc1',
        'orientations': 'f6dac370edb81ac29fec322e7eddec1570cfd84f0008b9e0a9de5d45e67bf5a5',
        'velocities': '0ccecb691e1eef24c9d840dd933ae8a67ebd78861eebd5bc16caba062d91ba45',
        'angular_velocities': '3804838abdb21f168bab2c19ff7d296d39873d4bd8903a82954bf44c14421dad',
        'moments': 'e454f25a2f6d683574a9ad10d25ab3dcd89efcfb404ca4298643d4ecce0e2ade',
    },
    'bar_magnet_scaling_tapping': {
        'positions': '428cd1fbdac2510fcaf0a38c55344861d628f0e13473b0e67b59bf066d5e1549',
        'orientations': 'fb355a0cee81edb4982c6467fc9ab5f70c838fe4373e25d246c819910c336afe',
        'velocities': 'c734ee2ea35dfe13a3ecb89f8ef03f24a81b0135976eb0ab8645d3e7361f5b7a',
        'angular_velocities': '29bfae55532edf7afb7cf9baca988ede8a2b0f86c49cb405528b9c4acc0db54b',
        'moments': '93b0c098381bf07084d1b865dcd0e96561fd312bb19144076e10e469020ff27a',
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
