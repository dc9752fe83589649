"""Argument checks for the science API: a finite number above a bound, or an integer, named in the error.

One rule for the hop optimizer and the planner, so both word a bad argument the same way
(`name = value: must be a finite number > 0`). Profiles have their own checks (`craterhaul.profile`).
"""

from __future__ import annotations

import math

import numpy as np

from craterhaul.errors import UserError


def check_number(name: str, value: object, low: float = 0.0, strict: bool = True, integer: bool = False,
                 error: type[Exception] = ValueError) -> None:
    """`value` must be a finite number above `low` (or at least `low` when not `strict`); an integer
    at least `low` where `integer`. Otherwise `error`, naming `name` and the value."""
    if integer:
        if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= low):
            raise error(f"{name} = {value!r}: must be an integer >= {low:g}")
        return
    if not (isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(value)
            and (value > low if strict else value >= low)):
        raise error(f"{name} = {value!r}: must be a finite number {'>' if strict else '>='} {low:g}")


SEED_MAX = 2**32 - 1  # every seed of a profile (mission.seed, surface.seed, ...) is a uint32


def check_flag_integer(flag: str, value: int | None, low: int, high: int) -> None:
    """A command-line integer within [low, high]; UserError naming the flag and the value otherwise
    (None: the flag was not given)."""
    if value is not None and not low <= value <= high:
        shown = str(value) if len(str(value)) <= 24 else f"{str(value)[:8]}... ({len(str(value))} digits)"
        raise UserError(f"{flag} {shown}: must be an integer {low}-{high}")
