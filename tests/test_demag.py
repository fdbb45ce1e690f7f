"""Demagnetisation factors of ellipsoids: Carlson R_D (host float64 and device float32)."""

import numpy as np
import pytest
import scipy.special as sp

from warpmag.particles import demag_factors, demag_factors_device

# Host: Carlson duplication stopped at tol 1e-3, truncation ~ tol^6 = 1e-18; rounding ~1e-16.
HOST_TOL = 1.0e-13
# Device: float32 R_D (rounding ~1e-7 relative) on factors <= 1; measured max 1e-7.
DEVICE_TOL = 1.0e-6
# Osborne's spheroid formulas themselves cancel near the sphere, as eps / (m^2 - 1)^2 ~ 1e-12 at m = 1.01.
CLOSED_FORM_TOL = 1.0e-10


def _prolate(m):
    """Osborne: long semi-axis a = m b (m > 1), b = c. Returns (N_a, N_b)."""
    na = (m / np.sqrt(m * m - 1.0) * np.arccosh(m) - 1.0) / (m * m - 1.0)
    return na, 0.5 * (1.0 - na)


def _oblate(r):
    """Osborne: a = b, c = r a (r < 1). Returns (N_a, N_c)."""
    nc = (1.0 - r / np.sqrt(1.0 - r * r) * np.arccos(r)) / (1.0 - r * r)
    return 0.5 * (1.0 - nc), nc


def _scipy_reference(ax):
    a, b, c = ax.T
    abc3 = a * b * c / 3.0
    return np.stack(
        [abc3 * sp.elliprd(b * b, c * c, a * a), abc3 * sp.elliprd(c * c, a * a, b * b), abc3 * sp.elliprd(a * a, b * b, c * c)],
        axis=1,
    )


def _closed_form_cases():
    axes, ref = [], []
    for m in (1.01, 1.5, 3.0, 10.0, 100.0):  # prolate up to a 100:1 needle
        na, nb = _prolate(m)
        axes.append([m, 1.0, 1.0])
        ref.append([na, nb, nb])
    for r in (0.99, 0.5, 0.1, 0.01):  # oblate down to a 1:100 disc
        na, nc = _oblate(r)
        axes.append([1.0, 1.0, r])
        ref.append([na, na, nc])
    axes.append([2.0, 2.0, 2.0])
    ref.append([1 / 3, 1 / 3, 1 / 3])
    return np.array(axes) * 1e-4, np.array(ref)


def test_closed_forms_host():
    """Match the sphere (1/3), prolate and oblate closed forms, including 100:1 and 1:100."""
    axes, ref = _closed_form_cases()
    np.testing.assert_allclose(demag_factors(axes), ref, atol=CLOSED_FORM_TOL)


def test_random_ellipsoids_match_scipy_in_any_order():
    """Match scipy.special.elliprd for random ellipsoids with the semi-axes in any order."""
    rng = np.random.default_rng(42)
    ax = 1e-3 * 10.0 ** rng.uniform(-2, 0, (500, 3))
    n = demag_factors(ax)
    np.testing.assert_allclose(n, _scipy_reference(ax), atol=HOST_TOL)
    np.testing.assert_allclose(n.sum(axis=1), 1.0, atol=HOST_TOL)
    perm = rng.permutation(3)
    np.testing.assert_allclose(demag_factors(ax[:, perm]), n[:, perm], atol=HOST_TOL)
    # the largest semi-axis has the smallest factor
    assert np.all(np.argmax(ax, axis=1) == np.argmin(n, axis=1))


def test_device_matches_closed_forms_and_scipy(device):
    """Match closed forms and scipy with the float32 device function, summing to 1."""
    rng = np.random.default_rng(42)
    axes, ref = _closed_form_cases()
    ax_rand = 1e-3 * 10.0 ** rng.uniform(-2, 0, (200, 3))
    nd = demag_factors_device(np.vstack([axes, ax_rand]), device=device)
    np.testing.assert_allclose(nd[: len(axes)], ref, atol=DEVICE_TOL)
    np.testing.assert_allclose(nd[len(axes) :], _scipy_reference(ax_rand), atol=DEVICE_TOL)
    np.testing.assert_allclose(nd.sum(axis=1), 1.0, atol=DEVICE_TOL)


def test_rejects_non_positive_axes():
    """Reject zero or negative semi-axes."""
    with pytest.raises(ValueError):
        demag_factors([[1.0, 0.0, 1.0]])
