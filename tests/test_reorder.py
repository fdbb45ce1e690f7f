"""Sorting the particles in memory (``simulation.sort_every``, warpmag.reorder): every per-particle
array moves together, ids and output stay in id order, runs stay deterministic and resumable."""

import numpy as np
import pytest

import warpmag
from warpmag.bench import scaled_scene
from warpmag.io.h5md import read_trajectory

N = 300


def _sim(device, sort_every=0, extra=None, seed=2):
    """bar_magnet's filings in touching chains (the scaling benchmark's layer, shuffled in memory), mass scaling on."""
    from warpmag.bench_scaling import settled_layer

    ov = {"simulation.sort_every": sort_every, "contact.mass_scaling": True, **(extra or {})}
    scene = scaled_scene("bar_magnet", N, ov)
    return warpmag.Simulation.from_arrays(scene, *settled_layer(scene, N, seed=seed), device=device)


def _by_id(sim, a):
    return sim.wp_state.in_id_order(a.numpy())


def test_a_sort_moves_every_per_particle_array_with_its_particle(device):
    """After a few steps (contact lists, moments, mass scales filled) one sort: each array read in
    id order is unchanged bit for bit, the partner lists name the same partners, the particles
    now lie along the Z-order curve, and the model's semi-axes still belong to their ids."""
    sim = _sim(device)
    sim.step(30)
    order = sim.solver.particle_order(sim.wp_state)
    per, idx = order.arrays()
    assert len(per) >= 20 and len(idx) == 1
    ids0 = sim.wp_state.particle_id.numpy().copy()
    np.testing.assert_array_equal(ids0, np.arange(N))
    before = [_by_id(sim, a) for a in per if a is not sim.wp_state.particle_id]
    partner0 = idx[0].numpy().copy()
    order.sort()
    ids = sim.wp_state.particle_id.numpy()
    assert not np.array_equal(ids, ids0) and np.array_equal(np.sort(ids), ids0)
    after = [_by_id(sim, a) for a in per if a is not sim.wp_state.particle_id]
    for b, a in zip(before, after):
        np.testing.assert_array_equal(b, a)
    partner = idx[0].numpy()
    named = np.where(partner >= 0, ids[np.maximum(partner, 0)], -1)  # memory index -> id
    np.testing.assert_array_equal(sim.wp_state.in_id_order(named), partner0)
    assert (partner0 >= 0).sum() > N // 4  # the lists held contacts
    # along the curve: the keys of the new order never decrease
    pos = sim.wp_state.particle_pos.numpy()
    c = np.clip(np.floor((pos[:, :2] - [order.lo[0], order.lo[1]]) * order.inv_cell).astype(np.int64), 0, order.cells - 1)

    def spread(v):
        out = np.zeros_like(v)
        for b in range(15):
            out |= ((v >> b) & 1) << (2 * b)
        return out

    keys = spread(c[:, 0]) | (spread(c[:, 1]) << 1)
    assert np.all(np.diff(keys) >= 0)
    np.testing.assert_array_equal(sim.snapshot().semi_axes, sim.model.semi_axes_np)
    np.testing.assert_allclose(_by_id(sim, sim.model.particle_axes), sim.model.semi_axes_np, rtol=1e-6)


def test_sorted_runs_repeat_and_follow_the_unsorted_run_to_rounding(device):
    """Two sorted runs are bit-identical; against the unsorted run only the sums' order differs:
    after 60 steps positions agree to within 8 float32 ulps of the layer's largest coordinate
    (1 ulp = 4.7e-10 m here; measured: 2 ulps in x and y, 0.03 in z)."""
    a, b, ref = _sim(device, 7), _sim(device, 7), _sim(device, 0)
    for s in (a, b, ref):
        s.step(60)
    sa, sb, sr = a.snapshot(), b.snapshot(), ref.snapshot()
    assert a.solver._order.sorts == 9  # before steps 0, 7, ..., 56
    np.testing.assert_array_equal(sa.positions, sb.positions)
    np.testing.assert_array_equal(sa.moments, sb.moments)
    d = np.abs(sa.positions - sr.positions).max(axis=0)
    print("max |dx|, |dy|, |dz| [m]:", d)
    assert np.all(d <= 8 * np.spacing(np.abs(sr.positions).max()))
    assert not np.array_equal(sa.moments, sr.moments)  # the sums did run in another order
    np.testing.assert_allclose(sa.moments, sr.moments, rtol=0, atol=1e-4 * np.abs(sr.moments).max())


def test_a_sorted_run_resumes_bit_for_bit(device, tmp_path):
    """Stopped at step 30 (sorted at 0, 12, 24) and resumed: the frames equal the uninterrupted
    run's, and are written in id order (the semi-axes match the uninterrupted run's ids)."""
    full = _sim(device, 12)
    full.run(steps=60, progress=False, out_dir=tmp_path / "full", frames=6)
    part = _sim(device, 12)
    part.run(steps=60, progress=False, out_dir=tmp_path / "part", frames=6, stop_at=30)
    res = warpmag.Simulation.resume(tmp_path / "part", device=device)
    assert not np.array_equal(res.wp_state.particle_id.numpy(), np.arange(N))  # the order came back
    res.run(progress=False, out_dir=tmp_path / "part")
    a = read_trajectory(tmp_path / "full" / "trajectory.h5")
    b = read_trajectory(tmp_path / "part" / "trajectory.h5")
    np.testing.assert_array_equal(a["step"], b["step"])
    for k in ("position", "orientation", "moment"):
        np.testing.assert_array_equal(a[k], b[k])
    # in id order: each id's last frame is where its filing was laid (it moved little in 60 steps)
    from warpmag.bench_scaling import settled_layer

    laid = settled_layer(full.scene, N, seed=2)[0]
    np.testing.assert_allclose(a["position"][0], laid, rtol=0, atol=1e-9)
    assert np.abs(a["position"][-1] - laid).max() < 50e-6  # measured 8 um; a filing is 300-600 um long


def test_a_permutation_must_be_one():
    sim = _sim("cpu")
    with pytest.raises(ValueError, match="not a permutation"):
        sim.solver.particle_order(sim.wp_state).permute(np.zeros(N, dtype=np.int32))
