"""Strewing: deterministic from the seed, inside the layer, no overlaps, shapes as specified."""

import numpy as np

from warpmag.scene import load_scene, parse_scene
from warpmag.strew import _segment_distance, capsule_overlaps, lowest_offset, quat_rotate_np, random_quaternions, strew


def _scene():
    return load_scene("bar_magnet", overrides={"particles.count": 400})


def test_same_seed_same_filings_other_seed_others():
    """Strew twice with one seed (identical) and once with another (different)."""
    s = _scene()
    a = strew(s, 400, seed=3)
    b = strew(s, 400, seed=3)
    c = strew(s, 400, seed=4)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[0], c[0])


def test_filings_lie_in_the_layer_above_the_plate():
    """Keep every centre in the strewing box and every ellipsoid above the plate."""
    s = _scene()
    pos, quat, axes = strew(s, 400, seed=1)
    assert np.all(pos[:, 0] >= s.strew.x[0]) and np.all(pos[:, 0] <= s.strew.x[1])
    assert np.all(pos[:, 1] >= s.strew.y[0]) and np.all(pos[:, 1] <= s.strew.y[1])
    assert np.all(pos[:, 2] >= s.plate_z + s.strew.height[0]) and np.all(pos[:, 2] <= s.plate_z + s.strew.height[1])
    # lowest point by brute force over surface samples (independent of lowest_offset)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    for i in range(0, 400, 37):
        pts = quat_rotate_np(np.broadcast_to(quat[i], (len(u), 4)), u * axes[i]) + pos[i]
        assert pts[:, 2].min() >= s.plate_z - 1e-12
        # sampled depth below the centre never exceeds the exact support offset, and comes close
        sampled = pos[i, 2] - pts[:, 2].min()
        exact = lowest_offset(quat[i : i + 1], axes[i : i + 1])[0]
        assert sampled <= exact * (1 + 1e-12) and sampled > 0.98 * exact
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)


def test_shapes_are_sorted_and_within_their_ranges():
    """Draw semi-axes in the scene's ranges, sorted a >= b >= c."""
    s = _scene()
    _, _, axes = strew(s, 400, seed=2)
    sh = s.particles.shapes[0]
    assert np.all(np.diff(axes, axis=1) <= 0)
    assert axes[:, 0].min() >= sh.a[0] and axes[:, 0].max() <= sh.a[1]
    assert axes[:, 2].min() >= min(sh.c) and axes[:, 2].max() <= max(sh.b)


def test_no_two_filings_overlap():
    """Strew densely and check no pair of ellipsoids overlaps, by surface sampling."""
    text = """
[plate]
size = [0.01, 0.01]
[particles]
count = 300
[[particles.shapes]]
a = 0.4e-3
b = 0.1e-3
c = 0.08e-3
[strew]
height = [0.1e-3, 0.8e-3]
"""
    s = parse_scene(text)
    pos, quat, axes = strew(s, 300, seed=5)
    assert len(capsule_overlaps(pos, quat, axes)) == 0
    # independent check: no sample point of one ellipsoid lies inside another
    rng = np.random.default_rng(1)
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    close = 0
    for i in range(300):
        d = np.linalg.norm(pos - pos[i], axis=1)
        for j in np.nonzero((d < 2 * axes[:, 0].max()) & (np.arange(300) > i))[0]:
            close += 1
            pts = quat_rotate_np(np.broadcast_to(quat[i], (len(u), 4)), u * axes[i]) + pos[i]
            local = quat_rotate_np(np.broadcast_to(quat[j] * [-1, -1, -1, 1], (len(u), 4)), pts - pos[j]) / axes[j]
            assert np.all(np.sum(local**2, axis=1) > 1.0), (i, j)
    assert close > 50  # the check saw many near pairs, so the strewing really was dense


def test_segment_distance_matches_brute_force():
    """Compare the vectorised segment-segment distance with dense sampling, parallel cases too."""
    rng = np.random.default_rng(42)
    n = 200
    p1, p2 = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    d1, d2 = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    d2[:20] = d1[:20] * 0.7  # parallel segments
    d1[20:30] = 0.0  # a point against a segment
    d2[30:40] = 0.0  # a segment against a point
    d1[40:45] = 0.0
    d2[40:45] = 0.0  # two points
    got = _segment_distance(p1, d1, p2, d2)
    s = np.linspace(-1, 1, 401)
    for k in range(n):
        a = p1[k] + s[:, None] * d1[k]
        b = p2[k] + s[:, None] * d2[k]
        ref = np.min(np.linalg.norm(a[:, None] - b[None], axis=2))
        # grid spacing 0.005 of the segment: the sampled minimum overshoots by at most ~|d| * 0.005
        assert got[k] <= ref + 1e-12 and ref - got[k] < 0.006 * (np.linalg.norm(d1[k]) + np.linalg.norm(d2[k])) + 1e-9


def test_random_quaternions_are_uniform():
    """Draw quaternions whose rotated x axes cover the sphere uniformly (mean ~ 0, <x^2> ~ 1/3)."""
    rng = np.random.default_rng(0)
    q = random_quaternions(rng, 20000)
    v = quat_rotate_np(q, np.broadcast_to([1.0, 0.0, 0.0], (len(q), 3)))
    # 20000 samples: the mean of a uniform unit vector component has std 1/sqrt(3 * 20000) = 0.004
    assert np.all(np.abs(v.mean(axis=0)) < 0.02)
    np.testing.assert_allclose((v**2).mean(axis=0), 1 / 3, atol=0.01)


def test_no_filing_is_strewn_into_a_collider():
    """The wires (capsules), a cylinder and a box: uniform draws reach into them, strewn filings do not."""
    from warpmag.strew import collider_overlaps

    scene = parse_scene(
        """
[plate]
size = [0.02, 0.02]
[particles]
count = 3000
[[particles.shapes]]
a = [0.2e-3, 0.4e-3]
b = [0.05e-3, 0.08e-3]
c = [0.04e-3, 0.06e-3]
[strew]
height = [0.1e-3, 2.0e-3]
[physics]
wire_colliders = true
[[sources]]
type = "wire"
start = [-0.004, 0.0, -0.5]
end = [-0.004, 0.0, 0.5]
current = 10.0
radius = 1.0e-3
[[colliders]]
type = "cylinder"
center = [0.004, 0.004, 0.0]
axis = [0.0, 0.0, 1.0]
radius = 1.5e-3
height = 0.01
[[colliders]]
type = "box"
center = [0.004, -0.005, 0.0005]
dimensions = [0.004, 0.002, 0.001]
""",
        path="<test>",
    )
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.009, 0.009, (20000, 2)), rng.uniform(0.1e-3, 2e-3, 20000)])
    axes = np.tile([0.3e-3, 0.06e-3, 0.05e-3], (len(pts), 1))
    hit = collider_overlaps(pts, axes, scene)
    # brute force: distance from each centre to each solid, against the reach a = 0.3 mm
    d_wire = np.hypot(pts[:, 0] + 0.004, pts[:, 1]) - 1.0e-3
    d_cyl = np.hypot(pts[:, 0] - 0.004, pts[:, 1] - 0.004) - 1.5e-3  # the plate layer lies well inside its height
    box_d = np.maximum(np.abs(pts - [0.004, -0.005, 0.0005]) - [0.002, 0.001, 0.0005], 0.0)
    d_box = np.linalg.norm(box_d, axis=1)
    expect = (d_wire < 0.3e-3) | (d_cyl < 0.3e-3) | (d_box < 0.3e-3)
    assert expect.sum() > 1000
    np.testing.assert_array_equal(hit, expect)
    pos, quat, ax = strew(scene, scene.particles.count, 0)
    assert not collider_overlaps(pos, ax, scene).any()


def test_filings_are_numbered_along_the_z_order_curve_the_device_sort_uses():
    """Strewn filings come numbered along the Z-order curve of the plate's cells (neighbours near
    in memory): the same order the device sort (``simulation.sort_every``) gives, so sorting a
    freshly strewn run moves nothing; and the set of filings is the one strewing drew."""
    import warpmag
    from warpmag.reorder import zorder_permutation

    s = load_scene("bar_magnet", overrides={"particles.count": 500, "simulation.sort_every": 1})
    pos, quat, axes = strew(s, 500, seed=5)
    assert np.array_equal(zorder_permutation(pos, s.plate.size, 2.0 * axes[:, 0].max()), np.arange(500))
    sim = warpmag.Simulation.from_arrays(s, pos, quat, axes, device="cpu")
    sim.solver.particle_order(sim.wp_state).sort()
    assert np.array_equal(sim.wp_state.particle_id.numpy(), np.arange(500))
    # neighbours in memory are neighbours on the plate: the mean gap between consecutive filings
    # is a small fraction of the random order's
    gap = lambda p: np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).mean()  # noqa: E731
    assert gap(pos) < 0.25 * gap(pos[np.random.default_rng(0).permutation(500)])


def test_the_z_order_numbering_changes_ids_not_physics(monkeypatch):
    """The same filings numbered as drawn (the permutation switched off) and in Z-order step to the
    same state, renumbered, up to the rounding of sums taken in another order."""
    import warpmag
    import warpmag.strew as ws
    from warpmag.reorder import zorder_permutation

    s = load_scene("bar_magnet", overrides={"particles.count": 100, "strew.x": [-0.033, -0.027], "strew.y": [-0.003, 0.003], "strew.height": [0.03e-3, 0.3e-3]})
    zpos, zquat, zaxes = strew(s, 100, seed=0)
    monkeypatch.setattr(ws, "zorder_permutation", lambda p, size, cell: np.arange(len(p)))
    pos, quat, axes = strew(s, 100, seed=0)
    perm = zorder_permutation(pos, s.plate.size, 2.0 * axes[:, 0].max())
    assert not np.array_equal(perm, np.arange(100))  # the numbering does change
    for a, b in ((zpos, pos), (zquat, quat), (zaxes, axes)):
        np.testing.assert_array_equal(a, b[perm])
    runs = [warpmag.Simulation.from_arrays(s, p, q, a, device="cpu") for p, q, a in ((pos, quat, axes), (zpos, zquat, zaxes))]
    for r in runs:
        r.step(20)
    drawn, zordered = (r.snapshot() for r in runs)
    # measured (development CPU, 2026-12-22): equal positions and 9e-7 m/s apart in velocity after
    # 20 steps (sums over neighbours in another order round differently); the filings move (below)
    np.testing.assert_allclose(zordered.positions, drawn.positions[perm], rtol=0, atol=1e-9)
    np.testing.assert_allclose(zordered.velocities, drawn.velocities[perm], rtol=0, atol=1e-5)
    assert np.abs(drawn.velocities).max() > 1e-2
