"""Ellipsoidal particle magnetics on the host: demagnetisation factors and magnetisation models.

NumPy float64 references of the device functions in ``warpmag.kernels.magnetize``, plus
:func:`magnetize`, a host entry point that runs the device kernel.

Conventions: SI units; H [A/m], Ms [A/m], moments [A·m²] in the world frame; quaternions are
Warp's ``(x, y, z, w)``, body to world; semi-axes lie along body x, y, z.
"""

from __future__ import annotations

import numpy as np

from warpmag.rotation import quat_to_matrix

MODELS = {"saturated": 0, "linear": 1}


def carlson_rd(x, y, z, tol: float = 1.0e-3) -> np.ndarray:
    """Carlson's R_D(x, y, z), vectorised float64 duplication (error ~ tol^6 ~ 1e-18)."""
    x, y, z = (np.array(v, dtype=np.float64) for v in np.broadcast_arrays(x, y, z))
    s = np.zeros_like(x)
    fac = np.ones_like(x)
    while True:
        ave = (x + y + 3.0 * z) / 5.0
        dx, dy, dz = (ave - x) / ave, (ave - y) / ave, (ave - z) / ave
        if np.all(np.maximum(np.maximum(np.abs(dx), np.abs(dy)), np.abs(dz)) < tol):
            break
        sx, sy, sz = np.sqrt(x), np.sqrt(y), np.sqrt(z)
        lam = sx * (sy + sz) + sy * sz
        s = s + fac / (sz * (z + lam))
        fac = 0.25 * fac
        x, y, z = 0.25 * (x + lam), 0.25 * (y + lam), 0.25 * (z + lam)
    ea = dx * dy
    eb = dz * dz
    ec = ea - eb
    ed = ea - 6.0 * eb
    ee = ed + ec + ec
    series = 1.0 + ed * (-3.0 / 14.0 + 9.0 / 88.0 * ed - 9.0 / 52.0 * dz * ee) + dz * (
        ee / 6.0 + dz * (-9.0 / 22.0 * ec + dz * 3.0 / 26.0 * ea)
    )
    return 3.0 * s + fac * series / (ave * np.sqrt(ave))


def demag_factors(semi_axes) -> np.ndarray:
    """Demagnetisation factors of ellipsoids, in the order the semi-axes are given.

    Osborne (Phys. Rev. 67, 1945): N_a = (abc/2) int_0^inf ds / ((a^2 + s) sqrt((a^2+s)(b^2+s)(c^2+s)))
    = (abc/3) R_D(b^2, c^2, a^2), and cyclically.

    Args:
        semi_axes: (N, 3) or (3,) semi-axes [m], any order, all > 0.

    Returns:
        (N, 3) (or (3,)) factors, each in (0, 1), summing to 1.
    """
    ax = np.asarray(semi_axes, dtype=np.float64)
    one = ax.ndim == 1
    ax = np.atleast_2d(ax)
    if np.any(ax <= 0.0):
        raise ValueError("semi-axes must be positive")
    ax = ax / ax.max(axis=1, keepdims=True)
    a, b, c = ax[:, 0], ax[:, 1], ax[:, 2]
    abc3 = a * b * c / 3.0
    out = np.stack(
        [abc3 * carlson_rd(b * b, c * c, a * a), abc3 * carlson_rd(c * c, a * a, b * b), abc3 * carlson_rd(a * a, b * b, c * c)],
        axis=1,
    )
    return out[0] if one else out


def saturated_energy(u, h, demag) -> np.ndarray:
    """Reduced energy E / (mu0 V Ms^2) = -h·u + 1/2 sum_k N_k u_k^2 (body frame, h = H/Ms)."""
    u = np.asarray(u, dtype=np.float64)
    return -(u @ np.asarray(h)) + 0.5 * (u * u) @ np.asarray(demag)


def saturated_direction(h, demag) -> np.ndarray:
    """Float64 reference of ``kernels.magnetize.saturated_direction`` for one particle.

    Global minimiser of -h·u + 1/2 sum N_k u_k^2 on |u| = 1 (body frame, h = H_body/Ms); the
    same monotone Newton iteration on the secular equation as the device, in float64.
    """
    h = np.asarray(h, dtype=np.float64)
    n = np.asarray(demag, dtype=np.float64)
    kmin = int(np.argmin(n))
    d = n - n[kmin]
    t_hi = float(np.linalg.norm(h))
    if t_hi == 0.0:
        return np.eye(3)[kmin]
    t = max(0.0, float(np.max(np.abs(h) - d)))

    def u_of(t):
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(h != 0.0, h / (d + t), 0.0)

    for _ in range(200):
        u = u_of(t)
        un2 = float(u @ u)
        if un2 <= 1.0:
            break
        un = np.sqrt(un2)
        dk = d + t
        dsum = float(np.sum(np.where(dk > 0.0, u * u / np.where(dk > 0.0, dk, 1.0), 0.0)))
        t_new = min(t + (un - 1.0) * un2 / dsum, t_hi)
        if t_new - t <= 1.0e-15 * t_new:
            t = t_new
            break
        t = t_new
    u = u_of(t)
    un2 = float(u @ u)
    if t == 0.0 and un2 < 1.0:
        u[kmin] = np.sqrt(1.0 - un2)
    return u / np.linalg.norm(u)


def _volumes(axes):
    return 4.0 / 3.0 * np.pi * np.prod(axes, axis=1)


def moments_reference(h_world, quat, semi_axes, ms, chi, model: str, demag=None) -> np.ndarray:
    """Float64 reference moments [A·m²] (N, 3) for H (N, 3) [A/m], quats (N, 4), semi-axes (N, 3).

    ``model`` is "saturated" (|M| = Ms, energy minimum, Klein & Ertl eq. 2) or "linear"
    (M_k = H_k / (N_k + 1/chi) in the body frame, capped at Ms). ``demag`` defaults to
    :func:`demag_factors` of the semi-axes (body order).
    """
    h_world = np.atleast_2d(np.asarray(h_world, dtype=np.float64))
    quat = np.atleast_2d(np.asarray(quat, dtype=np.float64))
    axes = np.atleast_2d(np.asarray(semi_axes, dtype=np.float64))
    n = demag_factors(axes) if demag is None else np.atleast_2d(np.asarray(demag, dtype=np.float64))
    vol = _volumes(axes)
    out = np.zeros_like(h_world)
    for i in range(h_world.shape[0]):
        rot = quat_to_matrix(quat[i])
        hb = rot.T @ h_world[i]
        if model == "saturated":
            mb = ms * saturated_direction(hb / ms, n[i])
        elif model == "linear":
            mb = hb / (n[i] + 1.0 / chi)
            mn = np.linalg.norm(mb)
            if mn > ms:
                mb *= ms / mn
        else:
            raise ValueError(f"unknown model {model!r}; expected one of {sorted(MODELS)}")
        out[i] = vol[i] * (rot @ mb)
    return out


def magnetize(h_world_np, quat_np, semi_axes_np, Ms, chi, model: str, device=None, demag_np=None) -> np.ndarray:
    """Moments [A·m²] (N, 3) of N ellipsoids in local fields H, computed on a Warp device (float32).

    Args:
        h_world_np: (N, 3) local field H [A/m], world frame (applied + other particles).
        quat_np: (N, 4) orientations, Warp (x, y, z, w), body to world.
        semi_axes_np: (N, 3) semi-axes [m] along body x, y, z.
        Ms: saturation magnetisation [A/m].
        chi: intrinsic susceptibility (used by the "linear" model only; > 0).
        model: "saturated" or "linear".
        device: Warp device (default: Warp's default device).
        demag_np: optional (N, 3) body-frame demagnetisation factors; default from the semi-axes
            (float64 :func:`demag_factors`).
    """
    import warp as wp

    from warpmag.kernels.magnetize import compute_moments

    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; expected one of {sorted(MODELS)}")
    h = np.atleast_2d(np.asarray(h_world_np, dtype=np.float32))
    q = np.atleast_2d(np.asarray(quat_np, dtype=np.float32))
    axes = np.atleast_2d(np.asarray(semi_axes_np, dtype=np.float64))
    n = demag_factors(axes) if demag_np is None else np.atleast_2d(demag_np)
    dev = wp.get_device(device)
    out = wp.zeros(h.shape[0], dtype=wp.vec3, device=dev)
    wp.launch(
        compute_moments,
        dim=h.shape[0],
        inputs=[
            wp.array(axes.astype(np.float32), dtype=wp.vec3, device=dev),
            wp.array(np.asarray(n, dtype=np.float32), dtype=wp.vec3, device=dev),
            float(Ms),
            float(chi) if model == "linear" else 1.0,
            MODELS[model],
            wp.array(q, dtype=wp.quat, device=dev),
            wp.array(h, dtype=wp.vec3, device=dev),
        ],
        outputs=[out],
        device=dev,
    )
    return out.numpy().astype(np.float64)


def demag_factors_device(semi_axes_np, device=None) -> np.ndarray:
    """Demagnetisation factors (N, 3) computed by the float32 device function (for tests/benchmarks)."""
    import warp as wp

    from warpmag.kernels.magnetize import compute_demag_factors

    axes = np.atleast_2d(np.asarray(semi_axes_np, dtype=np.float32))
    dev = wp.get_device(device)
    out = wp.zeros(axes.shape[0], dtype=wp.vec3, device=dev)
    wp.launch(
        compute_demag_factors,
        dim=axes.shape[0],
        inputs=[wp.array(axes, dtype=wp.vec3, device=dev)],
        outputs=[out],
        device=dev,
    )
    return out.numpy().astype(np.float64)
