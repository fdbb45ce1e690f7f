"""Splat renderer: silhouettes, visibility and bounds against float64 NumPy ray casts and closed forms."""

import math

import numpy as np
import pytest
import warp as wp
from scipy.spatial.transform import Rotation

from warpmag.fields import CuboidMagnet
from warpmag.render import Camera, Renderer, RenderScene, color_by_alignment, colormap, save_animation, save_png

# Pixel-centre sampling of a smooth silhouette misclassifies O(perimeter) boundary pixels at
# random; for the ~40,000-pixel ellipses below that is far below 1 %.
AREA_RTOL = 0.01
# float32 versus float64 ray casts disagree only on pixels whose centre lies within ~1e-4 of a
# silhouette edge; allow that many boundary pixels.
MISMATCH_FRACTION = 2.0e-3
# Hit distances: float32 position data and the re-based quadratic give ~1e-7 relative error
# in the ray parameter; 2e-6 leaves an order of magnitude of head room.
DEPTH_RTOL = 2.0e-6
# Robust pixels for id comparison: the two surfaces differ in depth by more than this [m].
DEPTH_GAP = 1.0e-6


def _random_quat(rng):
    return Rotation.random(random_state=rng).as_quat()  # scalar-last (x, y, z, w), Warp order


def _ray_ellipsoid_np(origins, dirs, center, quat, axes):
    """Float64 reference: nearest t > 0 of rays against one ellipsoid, inf on a miss."""
    rot = Rotation.from_quat(quat).as_matrix()
    o = ((origins - center) @ rot) / axes
    d = (dirs @ rot) / axes
    a = np.sum(d * d, -1)
    b = np.sum(o * d, -1)
    c = np.sum(o * o, -1) - 1.0
    disc = b * b - a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    t1 = (-b - sq) / a
    t2 = (-b + sq) / a
    t = np.where(t1 > 0, t1, t2)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _cone_conic(camera, center, quat, axes):
    """Silhouette conic of an ellipsoid in slope coordinates (x/z, y/z, 1), camera axes, float64.

    Rays X = lam v from the eye touch {(X - c)^T A (X - c) = 1} when the quadratic in lam has a
    double root: v^T [A c c^T A - (c^T A c - 1) A] v = 0.
    """
    right, up, forward = camera.basis()
    rc = np.stack([right, up, forward])  # world -> camera
    rot = Rotation.from_quat(quat).as_matrix()
    m = rc @ rot @ np.diag(axes)
    a = np.linalg.inv(m @ m.T)
    c = rc @ (np.asarray(center, float) - np.asarray(camera.position, float))
    ac = a @ c
    return np.outer(ac, ac) - (c @ ac - 1.0) * a


def _conic_area(k):
    """Area enclosed by the ellipse x^T K x = 0, x = (u, v, 1): pi |det K| / det(K_2x2)^(3/2)."""
    return math.pi * abs(np.linalg.det(k)) / np.linalg.det(k[:2, :2]) ** 1.5


def test_silhouette_area_orthographic(device):
    """Match the pixel area of one ellipsoid's orthographic silhouette to pi sqrt(det(P S P^T))."""
    rng = np.random.default_rng(42)
    quat = _random_quat(rng)
    axes = np.array([0.35, 0.18, 0.1])
    cam = Camera(position=(0.05, -0.02, 3.0), target=(0.05, -0.02, 0.0), up=(0.3, 1.0, 0.0), ortho_height=1.0, width=512, height=512)
    vis = Renderer(device).visibility([[0.05, -0.02, 0.0]], [quat], [axes], cam)
    right, up, _ = cam.basis()
    p = np.stack([right, up])
    rot = Rotation.from_quat(quat).as_matrix()
    s = rot @ np.diag(axes**2) @ rot.T
    area = math.pi * math.sqrt(np.linalg.det(p @ s @ p.T))  # [m^2]
    half_w, half_h = cam.half_extents()
    pixel_area = (2 * half_w / cam.width) * (2 * half_h / cam.height)
    assert (vis.ids == 0).sum() * pixel_area == pytest.approx(area, rel=AREA_RTOL)


def test_silhouette_area_perspective(device):
    """Match a perspective silhouette to the analytic conic's area and to a float64 ray cast."""
    rng = np.random.default_rng(42)
    quat = _random_quat(rng)
    axes = np.array([0.3, 0.15, 0.08])
    center = np.array([0.25, 0.1, 0.0])
    cam = Camera(position=(0.4, -1.2, 0.9), target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov_deg=30.0, width=512, height=512)
    vis = Renderer(device).visibility([center], [quat], [axes], cam)
    half_w, half_h = cam.half_extents()
    area_px = _conic_area(_cone_conic(cam, center, quat, axes)) * cam.width * cam.height / (4 * half_w * half_h)
    hits = vis.ids == 0
    assert hits.sum() == pytest.approx(area_px, rel=AREA_RTOL)
    origins, dirs = cam.rays()
    ref_hits = np.isfinite(_ray_ellipsoid_np(origins, dirs, center, quat, axes))
    assert (hits != ref_hits).sum() <= MISMATCH_FRACTION * ref_hits.sum()


@pytest.mark.parametrize("method", ["splat", "bvh"])
def test_two_intersecting_ellipsoids(device, method):
    """Give each pixel the nearer of two interpenetrating ellipsoids, with its float64 depth."""
    rng = np.random.default_rng(42)
    centers = np.array([[0.0, 0.0, 0.0], [0.12, 0.05, 0.04]])
    quats = np.stack([_random_quat(rng), _random_quat(rng)])
    axes = np.array([[0.3, 0.12, 0.1], [0.25, 0.15, 0.1]])
    cam = Camera(position=(0.3, -1.0, 1.2), target=(0.05, 0.02, 0.0), up=(0.0, 0.0, 1.0), fov_deg=25.0, width=96, height=96)
    vis = Renderer(device).visibility(centers, quats, axes, cam, method=method)
    origins, dirs = cam.rays()
    t_ref = np.stack([_ray_ellipsoid_np(origins, dirs, centers[k], quats[k], axes[k]) for k in range(2)])
    best = np.argmin(t_ref, axis=0)
    t_best = np.min(t_ref, axis=0)
    with np.errstate(invalid="ignore"):  # inf - inf where both miss
        gap = np.abs(t_ref[0] - t_ref[1])
    robust = np.isfinite(t_best) & ((gap > DEPTH_GAP) | ~np.isfinite(gap))
    # keep away from silhouettes: the 3x3 neighbourhood must agree in the reference
    pad = np.pad(np.where(np.isfinite(t_best), best, -1), 1, constant_values=-1)
    same = np.ones_like(robust)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= pad[1 + dy : 1 + dy + cam.height, 1 + dx : 1 + dx + cam.width] == best
    robust &= same
    sample = rng.choice(np.flatnonzero(robust), size=min(1500, robust.sum()), replace=False)
    assert len(sample) > 500  # both bodies cover a good part of the image
    assert (best.ravel()[sample] == 0).any() and (best.ravel()[sample] == 1).any()
    np.testing.assert_array_equal(vis.ids.ravel()[sample], best.ravel()[sample])
    np.testing.assert_allclose(vis.depth.ravel()[sample], t_best.ravel()[sample], rtol=DEPTH_RTOL)
    assert np.all(vis.ids[~np.isfinite(t_best) & same] == -1)


def test_top_down_orientation_convention(device):
    """Show a needle along world x along image x, and a +y offset near the image top."""
    cam = Camera.top_down(((-0.5, -0.5, -0.01), (0.5, 0.5, 0.01)), width=100, height=100, margin=0.0)
    # identity quaternion: the long body axis is world x
    vis = Renderer(device).visibility([[0.1, 0.3, 0.0]], [[0.0, 0.0, 0.0, 1.0]], [[0.2, 0.02, 0.02]], cam)
    rows, cols = np.nonzero(vis.ids == 0)
    assert np.ptp(cols) > 5 * np.ptp(rows)  # long along image x
    # pixel centres: col = (x - xmin) / pixel - 0.5, row = (ymax - y) / pixel - 0.5 with 1 cm pixels
    assert np.mean(cols) == pytest.approx((0.1 + 0.5) / 0.01 - 0.5, abs=0.5)
    assert np.mean(rows) == pytest.approx((0.5 - 0.3) / 0.01 - 0.5, abs=0.5)


def test_empty_scene_and_single_pixel(device):
    """Render N = 0 and 1x1 images without error: empty views show only background."""
    renderer = Renderer(device)
    none = np.zeros((0, 3))
    cam = Camera(position=(0, 0, 1), target=(0, 0, 0), up=(0, 1, 0), fov_deg=40.0, width=24, height=16)
    img_empty = renderer.render(none, np.zeros((0, 4)), none, None, cam, aa=2)
    # a particle behind the eye draws nothing: same image as no particle at all
    img_behind = renderer.render([[0, 0, 2.0]], [[0, 0, 0, 1]], [[0.1, 0.05, 0.05]], None, cam, aa=2)
    np.testing.assert_array_equal(img_empty, img_behind)
    assert img_empty.shape == (16, 24, 3)
    tiny = Camera(position=(0, 0, 1), target=(0, 0, 0), up=(0, 1, 0), fov_deg=40.0, width=1, height=1)
    assert renderer.visibility(none, np.zeros((0, 4)), none, tiny).ids.tolist() == [[-1]]
    assert renderer.visibility([[0, 0, 0]], [[0, 0, 0, 1]], [[0.3, 0.2, 0.1]], tiny).ids.tolist() == [[0]]
    img_tiny = renderer.render([[0, 0, 0]], [[0, 0, 0, 1]], [[0.3, 0.2, 0.1]], None, tiny, aa=3)
    assert img_tiny.shape == (1, 1, 3) and not np.array_equal(img_tiny[0, 0], img_empty[8, 12])


def test_tight_bounds_exact_and_smaller_than_square(device):
    """Give tight rectangles equal to the float64 conic's box, fewer fragments than sprites, same image."""
    rng = np.random.default_rng(42)
    n = 60
    centers = rng.uniform(-0.4, 0.4, (n, 3))
    quats = Rotation.random(n, random_state=rng).as_quat()
    axes = np.sort(rng.uniform(0.02, 0.12, (n, 3)), axis=1)[:, ::-1].copy()
    cam = Camera(position=(0.2, -1.5, 1.0), target=(0, 0, 0), up=(0, 0, 1), fov_deg=45.0, width=160, height=120)
    renderer = Renderer(device)
    tight = renderer.visibility(centers, quats, axes, cam, bounds="tight")
    square = renderer.visibility(centers, quats, axes, cam, bounds="square")
    assert tight.fragments < square.fragments
    np.testing.assert_array_equal(tight.ids, square.ids)  # the tight box loses no covered pixel
    rects = renderer.splat_rects(centers, quats, axes, cam)
    half_w, half_h = cam.half_extents()
    checked = 0
    for i in range(n):
        kd = np.linalg.inv(_cone_conic(cam, centers[i], quats[i], axes[i]))  # dual conic: tangent lines
        ext = []
        for j, (half, size) in enumerate(((half_w, cam.width), (half_h, cam.height))):
            # line u = k (or v = k): l = e_j - k e_3, tangent when l^T K* l = 0
            a, b, c = kd[2, 2], -2 * kd[j, 2], kd[j, j]
            ks = np.sort(np.roots([a, b, c]).real) / half
            ext.append(ks)
        xlo, xhi = (ext[0] + 1) * 0.5 * cam.width - 0.5
        ylo, yhi = (1 - ext[1][::-1]) * 0.5 * cam.height - 0.5
        edges = np.array([xlo, xhi, ylo, yhi])
        if np.any(np.abs(edges - np.round(edges)) < 1e-3):
            continue  # an edge within round-off of a pixel centre
        want = [math.ceil(xlo), math.floor(xhi), math.ceil(ylo), math.floor(yhi)]
        want = [max(want[0], 0), min(want[1], cam.width - 1), max(want[2], 0), min(want[3], cam.height - 1)]
        got = rects[i]
        if want[1] < want[0] or want[3] < want[2]:
            assert got[2] < got[0] or got[3] < got[1]
        else:
            assert [got[0], got[2], got[1], got[3]] == want
        checked += 1
    assert checked > n // 2


def test_shadow_falls_along_light(device):
    """Darken the plate where the ray towards the light is blocked by a particle, not elsewhere."""
    scene = RenderScene(plate_z=0.0, plate_size=(1.0, 1.0), plate_thickness=0.02)
    cam = Camera.top_down(scene.bounds(), width=64, height=64, margin=0.0)
    light = np.array([0.5, 0.0, 1.0]) / math.sqrt(1.25)
    center = np.array([-0.1, 0.1, 0.2])
    # the shadow centre: follow -light from the particle down to z = 0
    shadow = center - light * center[2] / light[2]
    mirror = center + np.array([center[0] - shadow[0], 0.0, 0.0])
    kw = dict(aa=1, ambient_occlusion=False, light_dir=light)
    args = ([center], [[0, 0, 0, 1]], [[0.06, 0.06, 0.06]], scene, cam)
    renderer = Renderer(device)
    lit = renderer.render(*args, shadows=True, **kw).astype(float).sum(-1)
    unlit = renderer.render(*args, shadows=False, **kw).astype(float).sum(-1)

    def pix(p):  # pixel (row, col) of plate point p, 1/64 m pixels, top row = +y
        return int((0.5 - p[1]) * 64), int((p[0] + 0.5) * 64)

    # the ambient sky still lights a shadowed plate; the direct share of its radiance is over
    # half, which is more than a 20 % drop after sRGB encoding
    assert lit[pix(shadow)] < 0.8 * unlit[pix(shadow)]
    assert lit[pix(mirror)] == pytest.approx(unlit[pix(mirror)], rel=0.02)


def test_cuboid_pole_colours(device):
    """Paint a box magnet's north half (along its polarization) red and its south half blue."""
    scene = RenderScene(
        plate_z=-0.2,
        plate_size=(1.0, 1.0),
        plate_thickness=0.01,
        sources=[CuboidMagnet([0, 0, 0], [0.6, 0.3, 0.2], [0.0, 0.4, 0.0], [0, 0, math.sin(math.pi / 4), math.cos(math.pi / 4)])],
    )
    cam = Camera.top_down(scene.bounds(), width=32, height=32, margin=0.0)
    img = Renderer(device).render(np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), scene, cam, aa=1, shadows=False).astype(int)
    # the box is turned 90 deg about z, so local +y (the polarization) points along world -x
    north = img[16, 16 - 3]
    south = img[16, 16 + 3]
    assert north[0] > 2 * north[2] and south[2] > 2 * south[0]


def test_color_by_alignment_against_scipy():
    """Colour by |cos(long axis, field)| computed independently with SciPy rotations."""
    rng = np.random.default_rng(42)
    q = Rotation.random(50, random_state=rng)
    field = rng.normal(size=(50, 3))
    axis = q.apply([1.0, 0.0, 0.0])
    cos = np.abs(np.sum(axis * field, -1)) / np.linalg.norm(field, axis=-1)
    np.testing.assert_allclose(color_by_alignment(q.as_quat(), field), colormap(cos), atol=1e-12)


def test_png_and_gif_round_trip(tmp_path):
    """Write a PNG and a two-frame GIF that read back with the same pixels and frame count."""
    from PIL import Image

    rng = np.random.default_rng(42)
    img = rng.integers(0, 256, (7, 5, 3), dtype=np.uint8)
    save_png(img, tmp_path / "a.png")
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "a.png")), img)
    flat = np.full((8, 8, 3), 200, np.uint8)
    save_animation([flat, 255 - flat], tmp_path / "a.gif")
    with Image.open(tmp_path / "a.gif") as gif:
        assert gif.n_frames == 2


def test_shadow_map_agrees_with_shadow_rays(device):
    """Shadows from the light-space depth map match the BVH shadow rays (same scene, no AO)."""
    rng = np.random.default_rng(1)
    n = 300
    pos = np.column_stack([rng.uniform(-0.008, 0.008, n), rng.uniform(-0.006, 0.006, n), np.full(n, 1e-4)])
    pos[:30, 2] = rng.uniform(0.5e-3, 2e-3, 30)  # raised filings cast shadows on others and on the plate
    ang = rng.uniform(0, 2 * np.pi, n)
    quat = np.column_stack([np.zeros(n), np.zeros(n), np.sin(ang / 2), np.cos(ang / 2)])
    axes = np.tile([0.5e-3, 0.1e-3, 0.1e-3], (n, 1))
    scene = RenderScene(plate_z=0.0, plate_size=(0.02, 0.015), plate_thickness=1e-3, sources=[])
    cam = Camera.top_down(scene.bounds(), width=240)
    r = Renderer(device)
    lit = r.render(pos, quat, axes, scene, cam, shadows=False, aa=2).astype(int)
    img = {m: r.render(pos, quat, axes, scene, cam, shadows=True, aa=2, ambient_occlusion=False, shadow_method=m).astype(int) for m in ("bvh", "map")}
    dark = {m: (lit - v).sum(-1) > 30 for m, v in img.items()}
    assert dark["bvh"].sum() > 500  # the scene has shadows
    # the same shadows: counts within 20 % (the map's texels move penumbra edges by about a pixel)
    assert abs(int(dark["map"].sum()) - int(dark["bvh"].sum())) < 0.2 * dark["bvh"].sum()
    assert np.abs(img["map"] - img["bvh"]).mean() < 3.0  # 8-bit levels per channel
    # no particles: the map path renders the bare plate like the ray path
    e = [np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3))]
    np.testing.assert_array_equal(r.render(*e, scene, cam, shadow_method="map"), r.render(*e, scene, cam, ambient_occlusion=False))
    with pytest.raises(ValueError, match="shadow_method"):
        r.render(pos, quat, axes, scene, cam, shadow_method="stencil")


def test_axes_stats_follow_a_new_device_array(device):
    """The cached shadow offset / AO reach are kept for the same device array and recomputed for another one."""
    r = Renderer(device)
    a1 = wp.array(np.array([[0.2, 0.02, 0.02], [0.3, 0.03, 0.01]]), dtype=wp.vec3, device=device)
    assert r._axes_stats(a1, a1) == (pytest.approx(0.01), pytest.approx(0.25))
    del a1  # its memory may now be handed to the next array
    a2 = wp.array(np.array([[0.4, 0.05, 0.05], [0.6, 0.05, 0.04]]), dtype=wp.vec3, device=device)
    assert r._axes_stats(a2, a2) == (pytest.approx(0.04), pytest.approx(0.5))
    assert r._axes_stats(a2, a2) == (pytest.approx(0.04), pytest.approx(0.5))
