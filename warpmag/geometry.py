"""Ellipsoid-ellipsoid contact geometry for batches of pairs: NumPy in, NumPy out.

This is the host face of :mod:`warpmag.kernels.ellipsoid`; the simulation's contact kernel calls
the same ``@wp.func``\\ s (``ellipsoid_contact`` or its parts) directly.

Conventions: centres and semi-axes in metres, quaternions Warp ``(x, y, z, w)`` body to world,
semi-axes ``(a, b, c)`` with ``a >= b >= c`` along body x, y, z. The normal points from A to B,
and ``depth > 0`` when the bodies overlap (0 when separated). See ``docs/design/contacts.md``.

Example:
    >>> import numpy as np
    >>> from warpmag.geometry import ellipsoid_overlap
    >>> q = np.array([[0.0, 0.0, 0.0, 1.0]])
    >>> res = ellipsoid_overlap([[0, 0, 0]], q, [[1, 1, 1]], [[1.5, 0, 0]], q, [[1, 1, 1]], device="cpu")
    >>> round(float(res.depth[0]), 6), res.normal[0].round(6).tolist()
    (0.5, [1.0, 0.0, 0.0])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpmag.kernels import ellipsoid as _k

METHODS = {
    "descent": 0,
    "perram_wertheim": 1,
    "depth": 2,
}
"""Contact measures: the paper's steepest descent, Perram-Wertheim, refined true depth."""


@dataclass
class EllipsoidContact:
    """Narrow-phase result for N pairs (also readable as a dict: ``res["depth"]``)."""

    separated: np.ndarray
    """True where the ellipsoids are disjoint (exact algebraic test), shape (N,), bool."""
    depth: np.ndarray
    """Overlap depth [m] (>= 0, 0 when separated), shape (N,), float32."""
    normal: np.ndarray
    """Unit contact normal from A to B, shape (N, 3), float32."""
    point_a: np.ndarray
    """Contact point on A [m] (closest point for separated pairs), shape (N, 3), float32."""
    point_b: np.ndarray
    """Contact point on B [m] (closest point for separated pairs), shape (N, 3), float32."""
    distance: np.ndarray
    """Distance between separated bodies [m] (0 for overlapping pairs), shape (N,), float32."""
    pw_lambda: np.ndarray
    """Perram-Wertheim maximiser, reusable as the next call's ``lambda0``, shape (N,), float32."""
    iterations: np.ndarray
    """Iterations used: columns (Perram-Wertheim, descent, Newton), shape (N, 3), int32."""

    def __getitem__(self, key: str) -> np.ndarray:
        return getattr(self, key)

    def keys(self) -> list[str]:
        """Field names, so that ``dict(res)`` works."""
        return list(self.__dataclass_fields__)


def _pairs(ca, qa, ha, cb, qb, hb) -> tuple[np.ndarray, ...]:
    """Validate and broadcast the six pair arrays to float32 (N, 3) / (N, 4)."""
    arrays = [np.atleast_2d(np.asarray(x, dtype=np.float32)) for x in (ca, qa, ha, cb, qb, hb)]
    n = max(a.shape[0] for a in arrays)
    widths = (3, 4, 3, 3, 4, 3)
    names = ("ca", "qa", "ha", "cb", "qb", "hb")
    out = []
    for a, w, name in zip(arrays, widths, names):
        if a.ndim != 2 or a.shape[1] != w or a.shape[0] not in (1, n):
            raise ValueError(f"{name} must have shape (N, {w}) or ({w},), got {a.shape}")
        out.append(np.ascontiguousarray(np.broadcast_to(a, (n, w))))
    for h, name in ((out[2], "ha"), (out[5], "hb")):
        if not (np.all(h[:, 2] > 0.0) and np.all(h[:, 0] >= h[:, 1]) and np.all(h[:, 1] >= h[:, 2])):
            raise ValueError(f"{name}: semi-axes must satisfy a >= b >= c > 0 (long axis = body x)")
    for q, name in ((out[1], "qa"), (out[4], "qb")):
        if np.any(np.linalg.norm(q, axis=1) < 1.0e-6):
            raise ValueError(f"{name}: quaternions must be non-zero (they are normalised internally)")
    return tuple(out)


def ellipsoid_overlap(
    ca,
    qa,
    ha,
    cb,
    qb,
    hb,
    device=None,
    method: str = "depth",
    lambda0=None,
    pw_iter_max: int = 30,
    descent_iter_max: int = 200,
    newton_iter_max: int = 20,
    closest_points: bool = True,
) -> EllipsoidContact:
    """Overlap depth, normal and contact points of N ellipsoid pairs.

    Args:
        ca, cb: centres [m], shape (N, 3) (or (3,) to broadcast).
        qa, qb: orientations, quaternions (x, y, z, w) body to world, shape (N, 4).
        ha, hb: semi-axes (a >= b >= c) [m], shape (N, 3).
        device: Warp device (default: Warp's default device).
        method: "depth" (true penetration depth along the common normal, default),
            "perram_wertheim" (support gap along the Perram-Wertheim normal) or "descent"
            (Klein & Ertl's steepest-descent contact points).
        lambda0: optional Perram-Wertheim warm start, shape (N,) (e.g. a previous ``pw_lambda``).
        pw_iter_max, descent_iter_max, newton_iter_max: iteration caps of the three iterations.
        closest_points: also compute closest points and distances of separated pairs.

    Returns:
        EllipsoidContact with fields separated, depth, normal, point_a, point_b, distance,
        pw_lambda, iterations.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    ca, qa, ha, cb, qb, hb = _pairs(ca, qa, ha, cb, qb, hb)
    n = ca.shape[0]
    device = wp.get_device(device)
    lam = np.full(n, -1.0, dtype=np.float32)
    if lambda0 is not None:
        lam[:] = np.broadcast_to(np.asarray(lambda0, dtype=np.float32), (n,))
    inputs = [
        wp.array(ca, dtype=wp.vec3, device=device),
        wp.array(qa, dtype=wp.quat, device=device),
        wp.array(ha, dtype=wp.vec3, device=device),
        wp.array(cb, dtype=wp.vec3, device=device),
        wp.array(qb, dtype=wp.quat, device=device),
        wp.array(hb, dtype=wp.vec3, device=device),
        wp.array(lam, dtype=float, device=device),
        METHODS[method],
        int(pw_iter_max),
        int(descent_iter_max),
        int(newton_iter_max),
        int(bool(closest_points)),
    ]
    outputs = [
        wp.zeros(n, dtype=wp.int32, device=device),
        wp.zeros(n, dtype=float, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=wp.vec3, device=device),
        wp.zeros(n, dtype=float, device=device),
        wp.zeros(n, dtype=float, device=device),
        wp.zeros(n, dtype=wp.vec3i, device=device),
    ]
    if n > 0:
        wp.launch(_k.eval_ellipsoid_overlap, dim=n, inputs=inputs, outputs=outputs, device=device)
    sep, depth, normal, pa, pb, dist, lam_out, iters = (o.numpy() for o in outputs)
    return EllipsoidContact(
        separated=sep.astype(bool),
        depth=depth,
        normal=normal,
        point_a=pa,
        point_b=pb,
        distance=dist,
        pw_lambda=lam_out,
        iterations=iters.astype(np.int32),
    )


SEPARATION_PRECISIONS = {"float64": 0, "mixed": 1, "filter": 2}
"""Separation test variants: the float64 Sturm chain on every pair; the float32 filter with the
float64 chain for the pairs it defers (the default, what the simulation runs); the filter alone."""


def _separation(ca, qa, ha, cb, qb, hb, device, prefilter, precision):
    if precision not in SEPARATION_PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(SEPARATION_PRECISIONS)}, got {precision!r}")
    ca, qa, ha, cb, qb, hb = _pairs(ca, qa, ha, cb, qb, hb)
    n = ca.shape[0]
    device = wp.get_device(device)
    out = wp.zeros(n, dtype=wp.int32, device=device)
    deferred = wp.zeros(n, dtype=wp.int32, device=device)
    if n > 0:
        wp.launch(
            _k.eval_ellipsoid_separation_mode,
            dim=n,
            inputs=[
                wp.array(ca, dtype=wp.vec3, device=device),
                wp.array(qa, dtype=wp.quat, device=device),
                wp.array(ha, dtype=wp.vec3, device=device),
                wp.array(cb, dtype=wp.vec3, device=device),
                wp.array(qb, dtype=wp.quat, device=device),
                wp.array(hb, dtype=wp.vec3, device=device),
                int(bool(prefilter)),
                SEPARATION_PRECISIONS[precision],
            ],
            outputs=[out, deferred],
            device=device,
        )
    return out.numpy(), deferred.numpy().astype(bool)


def ellipsoid_separated(ca, qa, ha, cb, qb, hb, device=None, prefilter: bool = True, precision: str = "mixed") -> np.ndarray:
    """Exact separation test of N ellipsoid pairs: capsule prefilter, float32 filter, Wang-Wang-Kim in float64.

    Args:
        ca, qa, ha, cb, qb, hb: as for :func:`ellipsoid_overlap`.
        device: Warp device.
        prefilter: reject with the bounding capsules first (exact, with a rounding margin; off
            only to time the tests behind it).
        precision: "mixed" (default, as in the simulation): the float32 filter decides the clear
            cases and the float64 algebraic test the pairs it defers; "float64": the float64
            test on every pair. Both give the same verdicts (tested).

    Returns:
        Shape (N,) bool, True where the ellipsoids are disjoint (touching counts as not separated).
    """
    if precision == "filter":
        raise ValueError("precision='filter' leaves pairs undecided: use ellipsoid_separation_filter")
    sep, _ = _separation(ca, qa, ha, cb, qb, hb, device, prefilter, precision)
    return sep.astype(bool)


def ellipsoid_separation_filter(ca, qa, ha, cb, qb, hb, device=None, prefilter: bool = True) -> np.ndarray:
    """The float32 filter's verdict alone (after the capsule prefilter if ``prefilter``).

    Returns:
        Shape (N,) int32: 1 separated, 0 overlapping, -1 deferred to the float64 test.
    """
    sep, _ = _separation(ca, qa, ha, cb, qb, hb, device, prefilter, "filter")
    return sep
