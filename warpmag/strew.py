"""Strewing: random filings in a thin layer above the plate, with no initial overlaps.

Shapes are drawn per species (by weight), each semi-axis uniform in its range and then sorted
so that a >= b >= c. Centres are uniform in the strewing box, orientations uniform on SO(3)
(Shoemake 1992). Overlaps are removed by redrawing: each ellipsoid lies inside the capsule with
segment half-length a - b along its long axis and radius b (for x = a - b + t, t in [0, b], the
ellipsoid's radius b sqrt(1 - x^2/a^2) never leaves the capsule's end cap), so two particles whose
capsules are disjoint cannot overlap; any pair whose capsules intersect, and any particle that
would reach below the plate or into a collider (the scene's colliders and, with
``physics.wire_colliders``, its wires; tested by the bounding sphere), has its later particle
redrawn, until none is left. Everything
comes from one numpy PCG64 generator seeded with ``seed``, so the same scene and seed strew the
same filings on every machine.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .rotation import quat_rotate as quat_rotate_np
from .reorder import zorder_permutation
from .scene import Scene, SceneError

__all__ = ["strew", "sample_shapes", "random_quaternions", "quat_rotate_np", "capsule_overlaps"]


def random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniformly distributed unit quaternions (x, y, z, w), shape (n, 4)."""
    u1, u2, u3 = rng.random((3, n))
    s1, s2 = np.sqrt(1.0 - u1), np.sqrt(u1)
    t2, t3 = 2.0 * np.pi * u2, 2.0 * np.pi * u3
    return np.stack([s1 * np.sin(t2), s1 * np.cos(t2), s2 * np.sin(t3), s2 * np.cos(t3)], axis=1)


def sample_shapes(scene: Scene, n: int, rng: np.random.Generator) -> np.ndarray:
    """Semi-axes (n, 3), each row sorted a >= b >= c, drawn from the scene's species."""
    shapes = scene.particles.shapes
    w = np.array([s.weight for s in shapes], dtype=np.float64)
    species = rng.choice(len(shapes), size=n, p=w / w.sum())
    axes = np.empty((n, 3))
    for k, s in enumerate(shapes):
        idx = np.nonzero(species == k)[0]
        for j, spec in enumerate((s.a, s.b, s.c)):
            lo, hi = spec if isinstance(spec, tuple) else (spec, spec)
            axes[idx, j] = rng.uniform(lo, hi, size=idx.size)
    return -np.sort(-axes, axis=1)


def _segment_distance(p1, d1, p2, d2):
    """Distance between segments p1 + s d1 and p2 + t d2, s, t in [-1, 1] (vectorised, Ericson 5.1.9)."""
    # reparameterise to [0, 1]: start P = p - d, direction D = 2 d
    P1, P2 = p1 - d1, p2 - d2
    D1, D2 = 2.0 * d1, 2.0 * d2
    r = P1 - P2
    a = np.einsum("ij,ij->i", D1, D1)
    e = np.einsum("ij,ij->i", D2, D2)
    f = np.einsum("ij,ij->i", D2, r)
    c = np.einsum("ij,ij->i", D1, r)
    b = np.einsum("ij,ij->i", D1, D2)
    tiny = 1e-30
    denom = a * e - b * b
    s = np.where(denom > 1e-12 * np.maximum(a * e, tiny), np.clip((b * f - c * e) / np.maximum(denom, tiny), 0.0, 1.0), 0.0)
    s = np.where(a <= tiny, 0.0, s)
    t = np.where(e > tiny, (b * s + f) / np.maximum(e, tiny), 0.0)
    # clamp t and recompute s
    t_lo, t_hi = t < 0.0, t > 1.0
    t = np.clip(t, 0.0, 1.0)
    s = np.where(t_lo, np.clip(-c / np.maximum(a, tiny), 0.0, 1.0), s)
    s = np.where(t_hi, np.clip((b - c) / np.maximum(a, tiny), 0.0, 1.0), s)
    s = np.where(a <= tiny, 0.0, s)
    # second segment degenerate (a point, e.g. a disc's capsule): closest s on the first to it
    s = np.where((e <= tiny) & (a > tiny), np.clip(-c / np.maximum(a, tiny), 0.0, 1.0), s)
    c1 = P1 + s[:, None] * D1
    c2 = P2 + t[:, None] * D2
    return np.linalg.norm(c1 - c2, axis=1)


def capsule_overlaps(pos: np.ndarray, quat: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Index pairs (k, 2), i < j, whose enclosing capsules intersect (so the ellipsoids might)."""
    n = len(pos)
    if n < 2:
        return np.zeros((0, 2), dtype=np.int64)
    rmax = float(axes[:, 0].max())
    pairs = cKDTree(pos).query_pairs(2.0 * rmax, output_type="ndarray")
    if len(pairs) == 0:
        return pairs.reshape(0, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    ex = np.zeros((n, 3))
    ex[:, 0] = axes[:, 0] - axes[:, 1]
    half = quat_rotate_np(quat, ex)
    dist = _segment_distance(pos[i], half[i], pos[j], half[j])
    return pairs[dist < axes[i, 1] + axes[j, 1]]


def lowest_offset(quat: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Half-height |M^T e_z| of each ellipsoid: its centre's height above its lowest point [m]."""
    ez_body = quat_rotate_np(quat * np.array([-1.0, -1.0, -1.0, 1.0]), np.broadcast_to([0.0, 0.0, 1.0], (len(quat), 3)))
    return np.linalg.norm(axes * ez_body, axis=1)


def collider_overlaps(pos: np.ndarray, axes: np.ndarray, scene: Scene) -> np.ndarray:
    """Boolean (n,): the particle's bounding sphere (radius a) reaches into one of the scene's
    colliders (``warpmag.stages.colliders.collider_arrays``: capsules, cylinders, boxes)."""
    from .stages.colliders import collider_arrays  # the stage module imports the Warp kernels

    col = collider_arrays(scene)
    bad = np.zeros(len(pos), dtype=bool)
    reach = axes[:, 0]
    for kind, center, q, size in zip(col["kind"], col["center"], col["quat"], col["size"]):
        # the centre in the collider's frame (body z: the capsule's or cylinder's axis)
        local = quat_rotate_np(np.broadcast_to(q * np.array([-1.0, -1.0, -1.0, 1.0]), (len(pos), 4)), pos - center)
        if kind == 0 or kind == 1:  # capsule, cylinder: (half-length, radius, 0)
            half, radius = size[0], size[1]
            rho = np.hypot(local[:, 0], local[:, 1])
            if kind == 0:
                dz = np.maximum(np.abs(local[:, 2]) - half, 0.0)
                bad |= np.hypot(rho, dz) < radius + reach
            else:
                bad |= (rho < radius + reach) & (np.abs(local[:, 2]) < half + reach)
        else:  # box: half extents
            d = np.maximum(np.abs(local) - size, 0.0)
            bad |= np.linalg.norm(d, axis=1) < reach
    return bad


def strew(scene: Scene, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (positions (n,3), orientations (n,4) xyzw, semi_axes (n,3)) in float64.

    Raises:
        SceneError: the strewing region cannot hold ``n`` particles without overlaps.
    """
    rng = np.random.default_rng(seed)
    axes = sample_shapes(scene, n, rng)
    amax = float(axes[:, 0].max()) if n else 0.0
    hx, hy = scene.plate.size[0] / 2, scene.plate.size[1] / 2
    xr = scene.strew.x or (-hx + amax, hx - amax)
    yr = scene.strew.y or (-hy + amax, hy - amax)
    z0 = scene.plate.z
    hr = scene.strew.height
    lo = np.array([xr[0], yr[0], z0 + hr[0]])
    hi = np.array([xr[1], yr[1], z0 + hr[1]])

    def draw(k):
        return rng.uniform(lo, hi, size=(k, 3)), random_quaternions(rng, k)

    pos, quat = draw(n)
    todo = np.arange(n)
    for _ in range(scene.strew.max_rounds):
        below = pos[:, 2] - lowest_offset(quat, axes) < z0
        pairs = capsule_overlaps(pos, quat, axes)
        bad = collider_overlaps(pos, axes, scene)
        bad[below] = True
        bad[pairs[:, 1]] = True
        todo = np.nonzero(bad)[0]
        if todo.size == 0:
            # numbered along a Z-order curve of the plate: a particle's neighbours are near it in
            # memory from the first step, so the neighbour loops read nearby addresses (on a GPU
            # coalesced), in single-rank and distributed runs alike (docs/performance.md,
            # "Particle order")
            order = zorder_permutation(pos, scene.plate.size, 2.0 * amax)
            return pos[order], quat[order], axes[order]
        pos[todo], quat[todo] = draw(todo.size)
    raise SceneError(
        f"scene file '{scene.path}': key 'strew': could not place {n} particles without overlaps in "
        f"{scene.strew.max_rounds} rounds ({todo.size} still overlap): enlarge strew.x/strew.y/strew.height "
        f"or lower particles.count"
    )
