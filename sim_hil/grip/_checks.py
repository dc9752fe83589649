"""Argument checks for the grip model's public entry points: one ValueError naming argument and value.

Called once per model or engagement, never per grip attempt (`GripCapacityModel.draw` checks nothing).
"""

from __future__ import annotations

import math
import numbers

import numpy as np


def _is_real(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def positive(name: str, value: object) -> None:
    """`value` must be a finite number > 0."""
    if not (_is_real(value) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} {value!r}: must be a finite number > 0")


def non_negative(name: str, value: object) -> None:
    """`value` must be a finite number >= 0."""
    if not (_is_real(value) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} {value!r}: must be a finite number >= 0")


def count(name: str, value: object, least: int = 1) -> None:
    """`value` must be an integer (not a float, not a bool) >= `least`."""
    if not (isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= least):
        raise ValueError(f"{name} {value!r}: must be an integer >= {least}")


def load_angle(name: str, value: object) -> None:
    """psi_load (degrees) must lie strictly between -90 and 90: see `engage`."""
    if not (_is_real(value) and -90.0 < value < 90.0):
        raise ValueError(f"{name} {value!r}: must be > -90 and < 90 degrees (the pull's angle to the "
                         "mean plane, along the loading direction)")


def finite_heights(name: str, heights: np.ndarray) -> None:
    """Every height must be finite: a NaN or inf height has no traced surface."""
    finite = np.isfinite(heights)
    if not finite.all():
        first = np.unravel_index(int(np.argmin(finite)), heights.shape)
        where = tuple(int(i) for i in first)
        raise ValueError(f"{name}: {heights.size - int(finite.sum())} of {heights.size} heights are not "
                         f"finite (the first, at index {where}, is {float(heights[first])!r})")
