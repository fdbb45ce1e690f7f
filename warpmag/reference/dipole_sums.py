"""O(N^2) references of the particle dipole field, gradient, force and torque.

``dipole_fields_all_pairs`` runs one Warp kernel over all pairs (float32 pairs, float64 sums);
``dipole_fields_direct`` and ``dipole_forces_direct`` are float64 numpy sums over all pairs (or
pairs within a cutoff), in chunks of rows.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpmag.constants import MU_0_OVER_4PI as MU0_OVER_4PI  # mu0 / (4 pi) [T·m/A]
from warpmag.kernels import reference as kref


def dipole_fields_all_pairs(positions: wp.array, moments: wp.array) -> tuple[wp.array, wp.array, wp.array, wp.array]:
    """O(N^2) Warp reference (float32 pairs, float64 sums): field, gradient, force, torque.

    Forces and torques come from the pair functions (``dipole_pair_force`` /
    ``dipole_pair_torque``), not from G^T m, so they check that route independently.

    Returns:
        ``(field [T], field_grad [T/m], force [N], torque [N·m])``, shape (N,) each.
    """
    n = positions.shape[0]
    d = positions.device
    out = [
        wp.zeros(n, dtype=wp.vec3, device=d),
        wp.zeros(n, dtype=wp.mat33, device=d),
        wp.zeros(n, dtype=wp.vec3, device=d),
        wp.zeros(n, dtype=wp.vec3, device=d),
    ]
    wp.launch(kref.eval_dipole_all_pairs, dim=n, inputs=[positions, moments, n], outputs=out, device=d)
    return tuple(out)


def _pair_blocks(positions, rows, cutoff):
    r = positions[rows, None, :] - positions[None, :, :]  # (b, N, 3), r_ij = x_i - x_j
    dist = np.linalg.norm(r, axis=-1)
    valid = dist > 0.0
    if cutoff is not None:
        valid &= dist < cutoff
    safe = np.where(valid, dist, 1.0)
    return r / safe[..., None], safe, valid


_PAIR_BLOCK_ENTRIES = 1 << 24
"""Pairs per chunk of the O(N^2) references at the most (~30 doubles each: about 4 GB)."""


def _target_rows(n, targets, block):
    t = np.arange(n) if targets is None else np.asarray(targets, dtype=np.int64)
    # fewer rows per chunk for large N, so that a chunk's (rows x N) temporaries stay bounded
    block = max(1, min(int(block), _PAIR_BLOCK_ENTRIES // max(n, 1)))
    for s in range(0, len(t), block):
        yield slice(s, min(s + block, len(t))), t[s : s + block]


def dipole_fields_direct(
    positions: np.ndarray,
    moments: np.ndarray,
    cutoff: float | None = None,
    targets: np.ndarray | None = None,
    block: int = 128,
) -> tuple[np.ndarray, np.ndarray]:
    """Float64 numpy O(N^2) field and gradient at every particle (or ``targets``) from all others.

    Args:
        positions: (N, 3) [m].
        moments: (N, 3) [A·m²].
        cutoff: If given, only pairs with |r_ij| < cutoff [m] count.
        targets: Optional particle indices (T,) to evaluate at; default all N.
        block: Rows per chunk (memory ~ block * N * 30 doubles; fewer for large N, so that a
            chunk holds at most ``_PAIR_BLOCK_ENTRIES`` pairs).

    Returns:
        ``(field (T, 3) [T], field_grad (T, 3, 3) [T/m])``, G[i, a, b] = dB_a/dx_b.
    """
    x = np.asarray(positions, dtype=np.float64)
    m = np.asarray(moments, dtype=np.float64)
    n = x.shape[0] if targets is None else len(targets)
    field = np.zeros((n, 3))
    grad = np.zeros((n, 3, 3))
    eye = np.eye(3)
    for out, rows in _target_rows(x.shape[0], targets, block):
        nv, d, valid = _pair_blocks(x, rows, cutoff)
        mn = np.einsum("bjk,jk->bj", nv, m)
        c3 = np.where(valid, MU0_OVER_4PI / d**3, 0.0)
        field[out] = np.einsum("bj,bjk->bk", c3, 3.0 * mn[..., None] * nv - m[None])
        c4 = np.where(valid, 3.0 * MU0_OVER_4PI / d**4, 0.0)
        g = (
            nv[..., :, None] * m[None, :, None, :]
            + m[None, :, :, None] * nv[..., None, :]
            + mn[..., None, None] * eye
            - 5.0 * mn[..., None, None] * nv[..., :, None] * nv[..., None, :]
        )
        grad[out] = np.einsum("bj,bjkl->bkl", c4, g)
    return field, grad


def dipole_forces_direct(
    positions: np.ndarray,
    moments: np.ndarray,
    cutoff: float | None = None,
    targets: np.ndarray | None = None,
    block: int = 128,
) -> tuple[np.ndarray, np.ndarray]:
    """Float64 numpy O(N^2) pair-summed force and torque on every particle (or ``targets``).

    The force is the closed-form pair force (not G^T m):
    F_ij = 3k/r^4 [(m_i·n) m_j + (m_j·n) m_i + (m_i·m_j) n - 5 (m_i·n)(m_j·n) n], n = r_ij/|r_ij|.

    Args: as :func:`dipole_fields_direct`.

    Returns:
        ``(force (T, 3) [N], torque (T, 3) [N·m])``.
    """
    x = np.asarray(positions, dtype=np.float64)
    m = np.asarray(moments, dtype=np.float64)
    n = x.shape[0] if targets is None else len(targets)
    force = np.zeros((n, 3))
    torque = np.zeros((n, 3))
    for out, rows in _target_rows(x.shape[0], targets, block):
        nv, d, valid = _pair_blocks(x, rows, cutoff)
        mi = m[rows][:, None, :]
        a = np.einsum("bjk,bk->bj", nv, m[rows])
        b = np.einsum("bjk,jk->bj", nv, m)
        mimj = m[rows] @ m.T
        c4 = np.where(valid, 3.0 * MU0_OVER_4PI / d**4, 0.0)
        f = a[..., None] * m[None] + b[..., None] * mi + (mimj - 5.0 * a * b)[..., None] * nv
        force[out] = np.einsum("bj,bjk->bk", c4, f)
        c3 = np.where(valid, MU0_OVER_4PI / d**3, 0.0)
        bfield = np.einsum("bj,bjk->bk", c3, 3.0 * b[..., None] * nv - m[None])
        torque[out] = np.cross(m[rows], bfield)
    return force, torque
