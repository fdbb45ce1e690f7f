"""The memory estimate of a run against what a built simulation really holds."""

import subprocess
import sys
import tempfile
import tracemalloc

import numpy as np
import pytest
import warp as wp

import warpmag
from warpmag.resources import ResourceError, available_memory, check_memory, estimate_memory

GRID_PARTS = ("contact hash grid", "dipole hash grid")


def _warp_array_bytes(obj) -> int:
    """Bytes of every distinct Warp array reachable from ``obj`` through warpmag objects, lists,
    tuples and dicts (hash grids are not Warp arrays: their cells are checked apart)."""
    seen, ptrs, total, stack = set(), set(), 0, [obj]
    while stack:
        o = stack.pop()
        if id(o) in seen:
            continue
        seen.add(id(o))
        if isinstance(o, wp.array):
            if o.ptr is not None and o.ptr not in ptrs:
                ptrs.add(o.ptr)
                total += o.capacity
        elif isinstance(o, dict):
            stack.extend(o.values())
        elif isinstance(o, (list, tuple)):
            stack.extend(o)
        elif hasattr(o, "__dict__") and type(o).__module__.startswith("warpmag"):
            stack.extend(vars(o).values())
    return total


CASES = [
    ("bar_magnet", {}),
    ("bar_magnet", {"magnetics.far_field": "cells", "contact.mass_scaling": True}),
    ("bar_magnet", {"magnetics.far_field": "fft", "magnetics.far_order": 2, "magnetics.far_every": 3, "magnetics.close_range": "point"}),
    ("four_wires", {}),
    ("bar_magnet", {"simulation.sort_every": 1}),  # sorted before the first step: its buffers exist
]


@pytest.mark.parametrize("name,overrides", CASES)
def test_device_estimate_matches_the_arrays_a_simulation_holds(name, overrides):
    """At 100 and 400 particles (after one step, when every buffer exists) the estimate of the
    Warp arrays is within 3 % of their bytes in total and per added particle; the hash grids'
    cell counts are those the stages built (within 2 %: the estimate takes the largest semi-axis
    the shapes allow, the stage the largest one drawn)."""
    scene = warpmag.load_scene(name, overrides=overrides or None)
    real, est = [], []
    for n in (100, 400):
        sim = warpmag.Simulation(scene, particles=n, device="cpu", seed=0)
        sim.step(1)
        real.append(_warp_array_bytes(sim))
        e = estimate_memory(scene, n, "cpu")
        est.append(e.device_total - sum(e.device.get(k, 0) for k in GRID_PARTS))
        stages = {s.name: s for s in sim.solver.stages}
        if stages["contacts"].grid_source is None:
            cells = int(np.prod(stages["contacts"].grid_dims))
            assert e.device["contact hash grid"] - 24 * n == pytest.approx(8 * cells, rel=0.02)
        else:  # the contacts query the near field's grid: no grid of their own, none estimated
            assert "contact hash grid" not in e.device and stages["contacts"]._own_grid is None
        if "magnetics" in stages and stages["magnetics"].dipoles is not None:
            d = stages["magnetics"].dipoles
            assert e.device["dipole hash grid"] - 24 * n == pytest.approx(8 * int(np.prod(d._grid_dims)), rel=0.02)
    for r, e in zip(real, est):
        assert e == pytest.approx(r, rel=0.03)
    assert (est[1] - est[0]) == pytest.approx(real[1] - real[0], rel=0.03)


def test_render_estimate_matches_the_renderer_buffers(tmp_path):
    """The final picture's estimate against the renderer's buffers after rendering one frame
    (supersampled keys and colours, the image, per-particle splat data), within 15 %."""
    from warpmag.cli import _render_file
    from warpmag.render import renderer as R

    scene = warpmag.load_scene("bar_magnet", overrides={"physics.magnetism": False})
    sim = warpmag.Simulation(scene, particles=300, device="cpu")
    sim.run(steps=2, progress=False, out_dir=tmp_path, frames=1)
    R._RENDERERS.pop("cpu", None)
    _render_file(tmp_path / "trajectory.h5", -1, "top", 320, None, "iron", 2, True, "cpu")
    real = sum(b.capacity for b in R._RENDERERS["cpu"]._buffers.values())
    est = estimate_memory(scene, 300, "cpu", render=True, render_width=320).device["final picture"]
    assert est == pytest.approx(real, rel=0.15)


def test_host_estimate_covers_what_numpy_allocates():
    """Host memory (numpy, traced) of building and running bar_magnet with output grows per
    particle by no more than the estimate's per-particle host bytes and by at least half of them."""
    from warpmag.resources import _HOST_PER_PARTICLE

    scene = warpmag.load_scene("bar_magnet")
    warpmag.Simulation(scene, particles=50, device="cpu").run(steps=2, progress=False, out_dir=tempfile.mkdtemp(), frames=1)  # compiled
    peaks = []
    for n in (1000, 4000):
        tracemalloc.start()
        sim = warpmag.Simulation(scene, particles=n, device="cpu", seed=0)
        sim.run(steps=2, progress=False, out_dir=tempfile.mkdtemp(), frames=1)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        del sim
    per = (peaks[1] - peaks[0]) / 3000
    assert 0.5 * _HOST_PER_PARTICLE <= per <= _HOST_PER_PARTICLE


def test_check_refuses_before_building_and_names_the_numbers(monkeypatch):
    """More than the device has: ResourceError with the estimate and the free memory, raised by
    Simulation before strewing (no particles drawn)."""
    import warpmag.resources as res
    import warpmag.simulation as simmod

    scene = warpmag.load_scene("bar_magnet")
    monkeypatch.setattr(res, "host_available", lambda: (10 << 20, "available RAM"))
    with pytest.raises(ResourceError, match=r"6,000 particles needs about .* MiB .* has 10\.0 MiB \(available RAM\)"):
        check_memory(scene, None, "cpu")
    drawn = []
    monkeypatch.setattr(simmod, "strew_particles", lambda *a: drawn.append(a))
    with pytest.raises(ResourceError):
        warpmag.Simulation(scene, device="cpu")
    assert drawn == []
    monkeypatch.setattr(res, "host_available", lambda: (1 << 40, "available RAM"))
    assert check_memory(scene, None, "cpu").particles == 6000


def test_available_memory_follows_the_address_space_limit():
    """Under ulimit -v the CPU's available memory is at most the limit (a child process)."""
    code = (
        "import resource; resource.setrlimit(resource.RLIMIT_AS, (6 << 30, resource.RLIM_INFINITY));"
        "from warpmag.resources import available_memory; have, src = available_memory('cpu');"
        "print(have <= 6 << 30, src)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    line = out.stdout.strip()
    assert line.startswith("True")
    have, _ = available_memory("cpu")
    assert have > 0


def test_zero_particles_estimate_and_refusal_to_write(tmp_path):
    """No particles: the estimate has no per-particle parts, and a run with output is refused with
    a message (the API keeps empty simulations for stepping)."""
    scene = warpmag.load_scene("bar_magnet")
    e = estimate_memory(scene, 0, "cpu", render=True)
    assert set(k for k, v in e.device.items() if v > 4) == set() and "final picture" not in e.device
    sim = warpmag.Simulation(scene, particles=0, device="cpu")
    sim.step(3)
    with pytest.raises(warpmag.SimulationError, match="no particles"):
        sim.run(steps=3, progress=False, out_dir=tmp_path / "o", frames=1)
    assert not (tmp_path / "o").exists()
