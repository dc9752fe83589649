"""A MAVLink parameter table: names of at most 16 characters, MAV_PARAM_TYPE types, range checks.

Values travel in PARAM_VALUE.param_value (a float) "C-cast" style (value converted, as ArduPilot does): the
robot declares MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST. Integer parameters are therefore limited to
|value| <= 2**24, where a float is exact.

What a set accepts for an integer parameter:
* the parameter's own type or REAL32 (MAVProxy and most ground stations send every set as REAL32) with the
  number itself (C-cast);
* the parameter's own type with the integer's bytes in the float (byte-wise, PX4 style). The two never
  collide: a byte-wise integer up to 2**24 is a float below 2**-125 (or a NaN when negative), never a whole
  number, and a C-cast value is always one; 0 is 0 in both.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum

PARAM_NAME_MAX = 16
FLOAT_EXACT_INT = 2**24


class ParamType(IntEnum):
    """MAV_PARAM_TYPE values this table supports."""

    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9


_INTEGER_LIMITS: dict[ParamType, tuple[int, int]] = {
    ParamType.UINT8: (0, 255),
    ParamType.INT8: (-128, 127),
    ParamType.UINT16: (0, 65535),
    ParamType.INT16: (-32768, 32767),
    ParamType.UINT32: (0, FLOAT_EXACT_INT),
    ParamType.INT32: (-FLOAT_EXACT_INT, FLOAT_EXACT_INT),
}


_WIDTH_BITS = {ParamType.UINT8: 8, ParamType.INT8: 8, ParamType.UINT16: 16, ParamType.INT16: 16,
               ParamType.UINT32: 32, ParamType.INT32: 32}
_SIGNED = frozenset({ParamType.INT8, ParamType.INT16, ParamType.INT32})


def _bytewise_integer(kind: ParamType, value: float) -> float:
    """A byte-wise encoded integer's value (its bytes in the float's), or `value` when it is a C-cast one
    (a whole number). A float holding neither stays as it is and is refused by the range checks."""
    if math.isfinite(value) and value == int(value):
        return value
    bits = struct.unpack("<I", struct.pack("<f", value))[0]
    width = _WIDTH_BITS[kind]
    if width < 32 and bits >> width:
        return value  # stray high bytes: not a byte-wise integer of this width
    number = bits & ((1 << width) - 1)
    if kind in _SIGNED and number >> (width - 1):
        number -= 1 << width
    return float(number)


class ParameterError(ValueError):
    """A parameter specification is invalid (raised when building the table, never on the wire)."""


@dataclass(frozen=True, slots=True)
class ParameterSpec:
    name: str
    param_type: ParamType
    default: float
    minimum: float
    maximum: float
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > PARAM_NAME_MAX or not self.name.isascii() or "\0" in self.name:
            raise ParameterError(f"parameter name {self.name!r}: 1-{PARAM_NAME_MAX} ASCII characters")
        try:
            kind = ParamType(self.param_type)
        except ValueError:
            raise ParameterError(
                f"parameter {self.name}: unsupported MAV_PARAM_TYPE {self.param_type}"
            ) from None
        object.__setattr__(self, "param_type", kind)
        if not all(math.isfinite(v) for v in (self.default, self.minimum, self.maximum)):
            raise ParameterError(f"parameter {self.name}: default and bounds must be finite")
        if not self.minimum <= self.default <= self.maximum:
            raise ParameterError(
                f"parameter {self.name}: default {self.default} outside [{self.minimum}, {self.maximum}]"
            )
        limits = _INTEGER_LIMITS.get(kind)
        if limits is not None:
            low, high = limits
            for value in (self.default, self.minimum, self.maximum):
                if value != int(value) or not low <= value <= high:
                    raise ParameterError(
                        f"parameter {self.name}: {value} is not a {kind.name} in [{low}, {high}]"
                    )

    @property
    def is_integer(self) -> bool:
        return self.param_type is not ParamType.REAL32


class ParameterTable:
    """Parameters in a fixed order (PARAM_VALUE.param_index is the position); `set` refuses, never raises,
    on bad input."""

    def __init__(
        self, specs: Iterable[ParameterSpec], on_change: Callable[[str, float], None] | None = None
    ) -> None:
        self._specs: list[ParameterSpec] = list(specs)
        self._index: dict[str, int] = {}
        for position, spec in enumerate(self._specs):
            if spec.name in self._index:
                raise ParameterError(f"parameter {spec.name}: defined twice")
            self._index[spec.name] = position
        self._values: list[float] = [self._normalise(spec, spec.default) for spec in self._specs]
        self.on_change = on_change

    @staticmethod
    def _normalise(spec: ParameterSpec, value: float) -> float:
        if spec.is_integer:
            return float(int(value))
        # Store what the wire carries (float32), so get() equals what the ground reads back.
        return struct.unpack("<f", struct.pack("<f", value))[0]

    def __len__(self) -> int:
        return len(self._specs)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def names(self) -> list[str]:
        return [spec.name for spec in self._specs]

    def index_of(self, name: str) -> int | None:
        return self._index.get(name)

    def spec(self, name: str) -> ParameterSpec:
        return self._specs[self._index[name]]

    def spec_at(self, index: int) -> ParameterSpec | None:
        return self._specs[index] if 0 <= index < len(self._specs) else None

    def get(self, name: str) -> float:
        return self._values[self._index[name]]

    def set(self, name: str, value: float, param_type: int | None = None) -> tuple[bool, str]:
        """Set a value if it is valid for the parameter; (accepted, reason when refused)."""
        position = self._index.get(name)
        if position is None:
            return False, f"unknown parameter {name}"
        spec = self._specs[position]
        if param_type is not None and param_type != spec.param_type and not (
            spec.is_integer and param_type == ParamType.REAL32
        ):
            return False, f"{name}: type {param_type} sent, parameter is {spec.param_type.name}"
        if spec.is_integer and param_type == spec.param_type and isinstance(value, float):
            value = _bytewise_integer(spec.param_type, value)
        if not isinstance(value, int | float) or not math.isfinite(value):
            return False, f"{name}: {value} is not a finite number"
        if spec.is_integer and value != int(value):
            return False, f"{name}: {value} is not an integer"
        if not spec.minimum <= value <= spec.maximum:
            return False, f"{name}: {value:g} outside [{spec.minimum:g}, {spec.maximum:g}]"
        self._values[position] = self._normalise(spec, value)
        if self.on_change is not None:
            self.on_change(name, self._values[position])
        return True, ""
