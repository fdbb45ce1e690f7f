"""Physical constants of warpmag's host code (SI).

The device code keeps its own copies as ``wp.constant`` in ``warpmag.kernels.math`` (kernels
import no host code); the two are the same numbers.
"""

import math

MU_0_OVER_4PI = 1.0e-7
"""mu0 / (4 pi) [T·m/A], exact in the classical definition (CODATA's mu0 differs by 5e-10 relative)."""

MU_0 = 4.0 * math.pi * MU_0_OVER_4PI
"""Vacuum permeability mu0 = 4 pi 1e-7 T·m/A (the same float64 as ``4.0e-7 * math.pi``)."""
