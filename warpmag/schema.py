"""Building blocks of the scene schema (pydantic): strict tables and the SI value types.

``warpmag.scene`` assembles the scene from them, and each field source in ``warpmag.fields``
declares its own table with them (so a source's keys are written once, next to its physics).
"""

from __future__ import annotations

import math
from typing import Annotated, Union

from pydantic import AfterValidator, BaseModel, ConfigDict, Field


def _unit_quat(v):
    """A rotation must be a unit quaternion (x, y, z, w) to 1e-3: a norm far from 1 is a typo."""
    n = math.sqrt(sum(c * c for c in v))
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"rotation must be a unit quaternion (x, y, z, w); its norm is {n:.6g} (each component divided by it gives the unit one)")
    return v


def nonzero(v, what: str):
    """``v`` unchanged, or ValueError if it is the zero vector."""
    if math.hypot(*v) == 0.0:
        raise ValueError(f"{what} must be a non-zero vector")
    return v


PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
Quat = Annotated[tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat], AfterValidator(_unit_quat)]
Range = tuple[FiniteFloat, FiniteFloat]
LengthSpec = Union[PositiveFloat, tuple[PositiveFloat, PositiveFloat]]


class Strict(BaseModel):
    """A scene table: unknown keys are errors, values are frozen, attribute docstrings document keys."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)
