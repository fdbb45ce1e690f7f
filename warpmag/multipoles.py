"""Cartesian multipole tensor helpers of the far field (host, NumPy): the symmetric index tables,
their multiplicities, full tensors from distinct components, and the derivatives of 1/r.

Shared by ``warpmag.dipole`` (the cell diagnostics), ``warpmag.lattice_fft`` (the device FFT's
kernel spectra) and ``warpmag.reference.far_field_fft`` (the float64 FFT reference).
"""

from __future__ import annotations

import itertools

import numpy as np


_SYM2 = tuple(itertools.combinations_with_replacement(range(3), 2))  # 6 index pairs a <= b
_SYM3 = tuple(itertools.combinations_with_replacement(range(3), 3))  # 10 index triples
_SYM4 = tuple(itertools.combinations_with_replacement(range(3), 4))  # 15 index quadruples


def _multiplicity(idx) -> float:
    """Number of distinct permutations of the index tuple ``idx`` (its weight in a symmetric sum)."""
    return float(len(set(itertools.permutations(idx))))


def _sym_full(distinct: np.ndarray, table) -> np.ndarray:
    """Full fully-symmetric tensors (..., 3, ..., 3) from their distinct components (..., len(table))."""
    rank = len(table[0])
    out = np.zeros(distinct.shape[:-1] + (3,) * rank, dtype=distinct.dtype)
    for k, idx in enumerate(table):
        for perm in set(itertools.permutations(idx)):
            out[(Ellipsis,) + perm] = distinct[..., k]
    return out


def _sym3_full(distinct: np.ndarray) -> np.ndarray:
    """(..., 3, 3, 3) from the 10 components in the order 000 001 002 011 012 022 111 112 122 222."""
    return _sym_full(distinct, _SYM3)


def _sym4_full(distinct: np.ndarray) -> np.ndarray:
    """(..., 3, 3, 3, 3) from the 15 sorted components 0000 0001 ... 2222."""
    return _sym_full(distinct, _SYM4)


def _inverse_power_derivative(nvec: np.ndarray, idx: tuple[int, ...]) -> np.ndarray:
    """r^(n+1) d^n(1/r)/dx_idx[0]..dx_idx[n-1] for n = len(idx) in 2..5, as a function of n = r/|r|.

    n = 2: 3 n_a n_b - d_ab;  n = 3: -15 n_a n_b n_c + 3 (n_a d_bc + n_b d_ac + n_c d_ab);
    n = 4: 105 n_a n_b n_c n_d - 15 (six n n d terms) + 3 (three d d terms);
    n = 5: -945 n^5 + 105 (ten n n n d terms) - 15 (fifteen n d d terms).
    """
    n = [nvec[i] for i in idx]
    dl = lambda a, b: float(idx[a] == idx[b])  # noqa: E731
    if len(idx) == 5:
        # -945 n^5 + 105 (ten n n n d terms) - 15 (fifteen n d d terms)
        nnnd = 0.0
        for a, b in itertools.combinations(range(5), 2):
            if dl(a, b):
                rest = [n[c] for c in range(5) if c not in (a, b)]
                nnnd = nnnd + rest[0] * rest[1] * rest[2]
        ndd = 0.0
        for i in range(5):
            r = [c for c in range(5) if c != i]
            w = dl(r[0], r[1]) * dl(r[2], r[3]) + dl(r[0], r[2]) * dl(r[1], r[3]) + dl(r[0], r[3]) * dl(r[1], r[2])
            if w:
                ndd = ndd + w * n[i]
        return -945.0 * n[0] * n[1] * n[2] * n[3] * n[4] + 105.0 * nnnd - 15.0 * ndd
    if len(idx) == 2:
        return 3.0 * n[0] * n[1] - dl(0, 1)
    if len(idx) == 3:
        return -15.0 * n[0] * n[1] * n[2] + 3.0 * (n[0] * dl(1, 2) + n[1] * dl(0, 2) + n[2] * dl(0, 1))
    pairs = ((0, 1, 2, 3), (0, 2, 1, 3), (0, 3, 1, 2), (1, 2, 0, 3), (1, 3, 0, 2), (2, 3, 0, 1))
    nnd = sum(n[a] * n[b] * dl(c, d) for a, b, c, d in pairs)
    dd = dl(0, 1) * dl(2, 3) + dl(0, 2) * dl(1, 3) + dl(0, 3) * dl(1, 2)
    return 105.0 * n[0] * n[1] * n[2] * n[3] - 15.0 * nnd + 3.0 * dd
