"""The large benchmark cases (bar_magnet_1e6, the 1e7 scaling case) on the CPU: their construction
at reduced size with the same per-particle densities, and their capacity arithmetic at full size."""

import numpy as np
import pytest

from warpmag.bench import scaled_scene
from warpmag.stages.contacts import ContactStage, check_list_capacity, hash_grid_dims
from warpmag.dipole import _GRID_CELLS_MAX, DipoleInteractions
from warpmag.stages.magnetics import magnetic_domain
from warpmag.simulation import Simulation

INT32_MAX = 2**31 - 1


def test_scaled_scene_keeps_the_density():
    """The plate and strewing region grow with sqrt(N): filings per plate area stay the scene's."""
    base = scaled_scene("bar_magnet", 6000)
    for n in (1500, 1_000_000, 10_000_000):
        s = scaled_scene("bar_magnet", n)
        np.testing.assert_allclose(n / np.prod(s.plate.size), 6000 / np.prod(base.plate.size), rtol=1e-12)
        np.testing.assert_allclose(np.ptp(s.strew.x) * np.ptp(s.strew.y) / np.prod(s.plate.size), np.ptp(base.strew.x) * np.ptp(base.strew.y) / np.prod(base.plate.size), rtol=1e-12)


def test_the_1e6_case_at_reduced_size_runs_within_its_default_capacities(device):
    """bar_magnet at the 1e6 case's density on a small plate: every stage built as at 1e6, a few
    steps with finite states, no contact list grown or dropped (the defaults hold this density)."""
    sim = Simulation(scaled_scene("bar_magnet", 1500), device=device, seed=0)
    assert [s.name for s in sim.solver.stages] == ["magnetics", "contacts", "plate"]
    summary = sim.run(steps=3, progress=False)
    contacts = sim.solver.stages[1]
    assert summary.contact_overflow == 0 and contacts.growth_log == []
    assert contacts.neighbor_slots == ContactStage.neighbor_slots and contacts.pair_slots == ContactStage.pair_slots
    st = sim.snapshot()
    assert np.all(np.isfinite(st.positions)) and np.all(np.isfinite(st.moments))
    assert np.abs(st.moments).max() > 0  # the magnetics stage ran


@pytest.mark.parametrize("n", [1_000_000, 10_000_000])
def test_large_case_capacities_stay_in_int32(n):
    """At 1e6 and 1e7 filings every index the step computes fits int32: contact lists (n x slots),
    the contact and near-field hash grids (capped cell counts), and the magnetic lattice."""
    scene = scaled_scene("bar_magnet", n)
    a_max = max(float(np.max(sh.a)) for sh in scene.particles.shapes)
    check_list_capacity(n, max(ContactStage.neighbor_slots, ContactStage.pair_slots, ContactStage.history_slots))
    dims = hash_grid_dims(scene.plate.size, 2.0 * a_max)
    assert int(np.prod(dims)) <= 1 << 23
    cfg = scene.magnetics
    cell = cfg.cell_size or 4.0 * a_max * 3.0 / (2 * cfg.near_block + 1)

    class _Model:  # what magnetic_domain reads
        pass

    m = _Model()
    m.scene, m.particle_count = scene, n
    m.semi_axes_np = np.array([[a_max, a_max, a_max]])
    m.max_semi_axis = a_max
    lo, hi = magnetic_domain(m, cell)
    dip = DipoleInteractions(cell_size=cell, far_field="fft", domain=(lo, hi), device="cpu")  # sizes only: nothing allocated
    assert int(np.prod(dip._dims)) < INT32_MAX
    gd = np.clip(dip._dims + 2, 2 * cfg.near_block + 2, dip.grid_dim_max)
    assert np.prod(gd) < INT32_MAX and _GRID_CELLS_MAX < INT32_MAX


def test_settled_layer_has_the_scene_density_and_chains():
    """The scaling cases' layer: N filings of the scene's shapes on its strewing region at its
    density, lying flat on the plate, each row a chain touching tip to tip (no pair apart along
    a row, none sunk deeper than the laid overlap)."""
    from warpmag.bench_scaling import settled_layer

    n = 3000
    scene = scaled_scene("bar_magnet", n)
    pos, quat, axes = settled_layer(scene, n, seed=1, order="rows")
    (x0, x1), (y0, y1) = scene.strew.x, scene.strew.y
    assert np.all((pos[:, 0] > x0) & (pos[:, 0] < x1) & (pos[:, 1] > y0) & (pos[:, 1] < y1))
    np.testing.assert_allclose(pos[:, 2], scene.plate.z + axes[:, 2])  # lying flat on the glass
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, rtol=1e-12)
    a_range = scene.particles.shapes[0].a
    assert a_range[0] <= axes[:, 0].min() and axes[:, 0].max() <= a_range[1]
    rows = np.unique(pos[:, 1])
    # the rows' count gives the scene's filings per area: their total length fills the width
    assert len(rows) == np.ceil((2 * axes[:, 0] - 0.02 * axes[:, 2]).sum() / (x1 - x0))
    same = pos[1:, 1] == pos[:-1, 1]
    gap = (pos[1:, 0] - pos[:-1, 0]) - (axes[1:, 0] + axes[:-1, 0])  # along the axis, tip to tip
    np.testing.assert_allclose(gap[same], -0.02 * axes[1:, 2][same], rtol=1e-9, atol=1e-15)
    shuffled = settled_layer(scene, n, seed=1)[0]
    assert not np.array_equal(shuffled, pos) and np.allclose(np.sort(shuffled[:, 0]), np.sort(pos[:, 0]))


def test_bench_scaling_reports_stages_memory_and_kernel_bytes(tmp_path, device):
    """``warpmag bench --scaling`` at a tiny size: its JSON has the step, every stage, the
    memory per particle, and bytes per particle for each kernel of the step; the chains touch."""
    import json

    from warpmag.bench import main

    out = tmp_path / "scaling.json"
    assert main(["--scaling", "--sizes", "600", "--steps", "2", "--device", device, "--output", str(out)]) == 0
    (r,) = json.loads(out.read_text())
    assert r["n"] == 600 and r["step_ms"] > 0 and set(r["stages_ms"]) == {"magnetics", "contacts", "plate"}
    assert 1.5 < r["touching_per_particle"] < 2.0  # chains: two contacts each, one at a row's ends
    assert 500 < r["array_bytes_per_particle"] < 20000
    k = r["kernels"]
    assert "integrate_rigid" in k and k["integrate_rigid"]["launches_per_step"] == 1
    assert k["integrate_rigid"]["bytes_per_particle"] >= 6 * 12  # reads and writes pos, vel, omega at least
    assert r["grids"] == "shared" and r["provenance"]["date"][:2] == "20" and "--scaling" in r["provenance"]["command"]
    # two grids per step for comparison (bench --grids own): the same layer, the same touching pairs
    out2 = tmp_path / "scaling_own.json"
    assert main(["--scaling", "--sizes", "600", "--steps", "2", "--device", device, "--grids", "own", "--output", str(out2)]) == 0
    import warpmag.stages

    assert warpmag.stages.SHARE_NEIGHBOR_GRID  # the switch holds only while the benchmark runs
    (r2,) = json.loads(out2.read_text())
    assert r2["grids"] == "own" and r2["touching_per_particle"] == r["touching_per_particle"]


def test_kernel_timing_records_match_their_kernels():
    """The scaling benchmark pairs Warp's timing records with the kernels it counted bytes for:
    a record is "forward kernel <key>_<hash>"; a key that is a prefix of another is not it."""
    from warpmag.bench_scaling import _is_kernel

    assert _is_kernel("forward kernel near_field_charge_55e5c2cd", "near_field_charge")
    assert _is_kernel("forward kernel pair_list_kernel__locals__eval_contact_pair_list_6d02633b", "pair_list_kernel__locals__eval_contact_pair_list")
    assert not _is_kernel("forward kernel near_field_charge_wrench_0312a8c2", "near_field_charge")
    assert not _is_kernel("builtin kernel compute_cell_offsets", "compute_cell_offsets")


def test_launch_bytes_count_the_arrays_of_struct_arguments():
    """A kernel that takes its arrays in a struct (the far field's ``CellFields``) is charged
    for them as for plain array arguments; fields left unset and scalars count nothing."""
    import warp as wp

    from warpmag.bench_scaling import launch_arrays
    from warpmag.kernels.far_field import CellFields

    pos = wp.zeros(4, dtype=wp.vec3, device="cpu")
    hess = wp.zeros((4, 3), dtype=wp.mat33, device="cpu")
    cells = CellFields()
    cells.pos, cells.field, cells.hess = pos, pos, hess
    assert [a.shape for a in launch_arrays(cells)] == [(4,), (4,), (4, 3)]
    (only,) = launch_arrays(pos)
    assert only is pos and launch_arrays(3) == [] and launch_arrays(wp.vec3i(1, 2, 3)) == []


def test_scaling_layer_tiled_from_a_run(tmp_path, device):
    """``bench --scaling --from-run``: the resting filings of a run's last frame tiled without
    overlap between tiles (each tile an exact shifted copy, nearest tiles first), and the case
    runs on it."""
    import json

    from warpmag.bench import main
    from warpmag.bench_scaling import layer_from_run
    from warpmag.cli import main as cli_main
    from warpmag.io.h5md import read_h5md_frame

    run = tmp_path / "run"
    args = ["run", "bar_magnet", "--particles", "40", "--steps", "20", "--frames", "2", "--out", str(run), "--no-usd", "--no-render", "--quiet", "--device", device]
    args += ["-o", "strew.x=[-0.0315, -0.0285]", "-o", "strew.y=[-0.0015, 0.0015]", "-o", "strew.height=[0.03e-3, 0.1e-3]"]
    assert cli_main(args) == 0
    traj = run / "trajectory.h5"
    p0, q0, a0, _, _ = read_h5md_frame(traj, -1)
    scene = scaled_scene("bar_magnet", 100)
    pos, quat, axes = layer_from_run(traj, scene, 100)
    m = len(p0)
    assert pos.shape == (100, 3) and m == 40  # every filing rests on the plate after 20 steps
    for t in range(100 // m + 1):  # tile t: the run's filings shifted in-plane, nothing else changed
        rows = slice(t * m, min(100, (t + 1) * m))
        k = rows.stop - rows.start
        shift = pos[rows] - p0[:k]
        np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), atol=1e-9)
        assert shift[0, 2] == pytest.approx(0.0, abs=1e-9)
        np.testing.assert_array_equal(quat[rows], q0[:k])
        np.testing.assert_array_equal(axes[rows], a0[:k])
    tile = np.repeat(np.arange(3), m)[:100]
    d = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=2)
    other = tile[:, None] != tile[None, :]
    assert d[other].min() > float(a0.max())  # tiles apart by more than a semi-axis
    # tile 0 at the plate's centre, the next ones around it
    assert np.linalg.norm(pos[:m, :2].mean(axis=0)) < np.linalg.norm(pos[m : 2 * m, :2].mean(axis=0))
    out = tmp_path / "tiled.json"
    assert main(["--scaling", "--sizes", "100", "--steps", "2", "--device", device, "--from-run", str(traj), "--output", str(out)]) == 0
    (r,) = json.loads(out.read_text())
    assert r["n"] == 100 and r["layer"].startswith("tiled from") and r["step_ms"] > 0
