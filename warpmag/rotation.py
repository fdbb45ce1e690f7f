"""Quaternion helpers of the host code (NumPy, float64).

Quaternions are Warp's ``(x, y, z, w)``, body to world, everywhere in warpmag; the one
conversion to another order lives where a format needs it (``warpmag.io.usd``,
``warpmag.io.gsd``). The device code has its own in ``warpmag.kernels.math`` and Warp's
``wp.quat_*``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["quat_to_matrix", "quat_rotate", "quat_conjugate", "quat_z_to"]


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix (body to world) of quaternion(s) ``(x, y, z, w)`` (normalised here), shape (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    r[..., 0, 1] = 2.0 * (x * y - z * w)
    r[..., 0, 2] = 2.0 * (x * z + y * w)
    r[..., 1, 0] = 2.0 * (x * y + z * w)
    r[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    r[..., 1, 2] = 2.0 * (y * z - x * w)
    r[..., 2, 0] = 2.0 * (x * z - y * w)
    r[..., 2, 1] = 2.0 * (y * z + x * w)
    r[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return r


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4), (x, y, z, w), body to world."""
    q = np.asarray(q)
    v = np.asarray(v)
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """The inverse rotation of unit quaternions ``q`` (..., 4): (-x, -y, -z, w)."""
    return np.asarray(q) * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_z_to(axis) -> np.ndarray:
    """Unit quaternion (x, y, z, w) rotating body +z onto the direction of ``axis`` (any length)."""
    d = np.asarray(axis, float) / np.linalg.norm(axis)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c < -1.0 + 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])  # half turn about x
    v = np.cross(z, d)
    q = np.array([v[0], v[1], v[2], 1.0 + c])
    return q / np.linalg.norm(q)
