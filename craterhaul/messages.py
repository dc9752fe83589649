"""Every message that crosses a component boundary, defined once.

The plant sends each robot a `SensorFrame` per flight-software tick and each robot answers with
an `ActuatorCommand` for the same frame. In one process they are passed as objects; over Zenoh
the same dataclasses travel as JSON (`encode` / `decode`), and the recorder derives each
channel's JSON schema from the dataclass (`json_schema`).
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any

GRIP_COMMANDS = ("keep", "engage", "release")


@dataclass
class SensorFrame:
    """What robot `robot` senses at the end of frame `frame` (sim time `time_s`).

    imu_specific_force: accelerometer in the slope frame (a - f_g, with noise and bias), m/s^2.
    beacon_ranges: ranges to the rim beacons (metres) when a ranging epoch falls in this frame.
    spine_load_n: the spine load cells' reading (tangential load borne by the spines).
    tether_tension_n, tether_direction: load cell and angle sensor at the robot's tether exit.
    contact: the foot switch (touching the plane).
    payload_fix: the payload's [x, y, phi] seen by the robot's camera, when a fix falls in this frame.
    """

    robot: int
    frame: int
    time_s: float
    imu_specific_force: list[float]
    spine_load_n: float
    tether_tension_n: float
    tether_direction: list[float]
    contact: bool
    beacon_ranges: list[float] | None = None
    payload_fix: list[float] | None = None


@dataclass
class ActuatorCommand:
    """Robot `robot`'s answer to frame `frame`: thrust T (newtons, slope frame) and a grip action."""

    robot: int
    frame: int
    thrust: list[float]
    grip: str = "keep"


@dataclass
class RobotStatus:
    """What a robot tells its peers and the ground each tick: the interlocks act on these."""

    robot: int
    time_s: float
    mode: str
    grip_state: str
    hops_done: int
    position: list[float]
    position_sigma: list[float]
    failed_grips: int = 0
    hold_reason: str = ""


@dataclass
class PlantTruth:
    """The plant's truth after a frame: for recording and review only, never for the robots."""

    frame: int
    time_s: float
    robot_positions: list[list[float]]
    robot_velocities: list[list[float]]
    payload_position: list[float]
    payload_velocity: list[float]
    payload_phi: float
    hold: list[bool]
    tensions_n: list[float]
    grip_loads_n: list[float]
    capacities_n: list[float]


@dataclass
class RobotInput:
    """Plant -> robot, once per lockstep frame: the robot's sensors and its peers' status.

    In SIL the plant also stands in for the team's radio: each robot's status from frame k-1 reaches
    its peers with frame k, exactly as in the in-process run, so both give the same results.
    """

    sensors: SensorFrame
    peers: list[RobotStatus]


@dataclass
class RobotOutput:
    """Robot -> plant (and recorder), answering one frame: the command and the robot's status."""

    command: ActuatorCommand
    status: RobotStatus
    events: list[list[str]] = field(default_factory=list)  # [severity, text] since the last frame


@dataclass
class Control:
    """Ground -> everyone: `start` the mission, or `stop` it (with the reason and the result)."""

    action: str
    reason: str = ""
    success: bool = False


@dataclass
class TeamGoal:
    """The ground station's goal for the team: the payload's goal and the hop plan, if any."""

    payload_goal: list[float]
    plan: list[list[float]] | None = field(default=None)


def to_dict(message: Any) -> dict[str, Any]:
    return dataclasses.asdict(message)


def encode(message: Any) -> bytes:
    return json.dumps(dataclasses.asdict(message), separators=(",", ":")).encode()


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a message dataclass (nested ones included) from plain data."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        kind, value = hints[f.name], data[f.name]
        if dataclasses.is_dataclass(kind) and isinstance(value, dict):
            value = from_dict(kind, value)
        elif typing.get_origin(kind) is list:
            (item,) = typing.get_args(kind)
            if dataclasses.is_dataclass(item):
                value = [from_dict(item, v) for v in value]
        values[f.name] = value
    return cls(**values)


def decode(cls: type, payload: bytes | str) -> Any:
    return from_dict(cls, json.loads(payload))


def _schema_of(kind: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(kind):
        return json_schema(kind)
    origin = typing.get_origin(kind)
    if origin in (types.UnionType, typing.Union):
        options = [k for k in typing.get_args(kind) if k is not type(None)]
        return {"anyOf": [_schema_of(options[0]), {"type": "null"}]}
    if origin is list:
        return {"type": "array", "items": _schema_of(typing.get_args(kind)[0])}
    return {float: {"type": "number"}, int: {"type": "integer"}, bool: {"type": "boolean"},
            str: {"type": "string"}}.get(kind, {})


def json_schema(cls: type) -> dict[str, Any]:
    """The JSON schema of a message dataclass, for MCAP channels."""
    hints = typing.get_type_hints(cls)
    return {"title": cls.__name__, "type": "object",
            "properties": {f.name: _schema_of(hints[f.name]) for f in dataclasses.fields(cls)},
            "required": [f.name for f in dataclasses.fields(cls)
                         if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]}
