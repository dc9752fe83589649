"""Every message that crosses a component boundary, defined once.

The plant sends each robot a `SensorFrame` per flight-software tick and each robot answers with
an `ActuatorCommand` for the same frame. In one process they are passed as objects; over Zenoh
the same dataclasses travel as JSON (`encode` / `decode`), and the recorder derives each
channel's JSON schema from the dataclass (`json_schema`).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import struct
import types
import typing
from dataclasses import dataclass, field
from typing import Any

import msgspec
import orjson

from craterhaul.modes import GripState, Mode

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
    mode: Mode  # the words as before ("GRIPPED"): a log written before these were enums reads the same
    grip_state: GripState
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

    In SIL the plant also stands in for the team's radio: the statuses of the answers it applied last
    (frame k-1, or k-1-L with a command delay of L frames) reach the peers with frame k, exactly as in
    the in-process run, so both give the same results.
    """

    sensors: SensorFrame
    peers: list[RobotStatus]
    # The frame the plant sent this robot before this one (-1: none). A robot steps a frame only after that one,
    # so a frame lost while a link re-formed (the plant sends it again) is still stepped in its turn.
    previous_frame: int = -1


@dataclass
class RobotOutput:
    """Robot -> plant (and recorder), answering one frame: the command and the robot's status."""

    command: ActuatorCommand
    status: RobotStatus
    events: list[list[str]] = field(default_factory=list)  # [severity, text] since the last frame


def answer_problem(output: RobotOutput, key_robot: int | None) -> str | None:
    """Why `output`, which came on robot `key_robot`'s answer key (None: a key of no robot of the team),
    is not that robot's answer, or not one the plant can apply; None when it is (its key, command and
    status name the same robot, and its thrust and grip are a command's)."""
    command = output.command
    if not key_robot == command.robot == output.status.robot:
        return f"an answer for robot {command.robot} (status of robot {output.status.robot})"
    return command_problem(command)


def command_problem(command: ActuatorCommand) -> str | None:
    """Why the plant could not apply this thrust and grip (None: it could). The one rule for the plant's
    own check and for the answers the SIL takes off the bus."""
    if len(command.thrust) != 3 or not all(map(math.isfinite, command.thrust)):
        return f"thrust {command.thrust!r} is not three finite newtons"
    if command.grip not in GRIP_COMMANDS:
        return f"grip {command.grip!r}: not one of {', '.join(GRIP_COMMANDS)}"
    return None


# How the JSON of a `RobotOutput` without events ends (events is its last field): a reader that only
# wants events can skip decoding such an answer.
NO_EVENTS_SUFFIX = b'"events":[]}'


@dataclass
class Control:
    """Ground -> everyone: `start` the mission, or `stop` it (with the reason and the result)."""

    action: str
    reason: str = ""
    success: bool = False


# One record of a lockstep log: log time (ns), key length, payload length; then the key and the payload.
_RECORD_HEAD = struct.Struct("<qHI")


def pack_records(records: list[tuple[str, bytes, int]]) -> bytes:
    """A lockstep log batch: (bus key, payload, log time ns) records, each payload kept byte for byte.

    The plant sends these to the recorder instead of the recorder listening to every lockstep message
    (docs/architecture.md): one sample per batch in place of several per frame.
    """
    parts = []
    for key, payload, time_ns in records:
        name = key.encode()
        parts += (_RECORD_HEAD.pack(time_ns, len(name), len(payload)), name, payload)
    return b"".join(parts)


def unpack_records(batch: bytes) -> list[tuple[str, bytes, int]]:
    """The records of `pack_records`; ValueError naming the byte offset for a torn or foreign batch."""
    records, at, size = [], 0, len(batch)
    while at < size:
        if at + _RECORD_HEAD.size > size:
            raise ValueError(f"lockstep log: record header cut off at byte {at} of {size}")
        time_ns, name_length, payload_length = _RECORD_HEAD.unpack_from(batch, at)
        start = at + _RECORD_HEAD.size
        end = start + name_length + payload_length
        if end > size:
            raise ValueError(f"lockstep log: record at byte {at} runs past the end ({end} > {size})")
        try:
            key = batch[start:start + name_length].decode()
        except UnicodeDecodeError:
            raise ValueError(f"lockstep log: record at byte {at} has a key that is not UTF-8") from None
        records.append((key, batch[start + name_length:end], time_ns))
        at = end
    return records


def to_dict(message: Any) -> Any:
    """Plain data of a message (nested messages too); faster than dataclasses.asdict's deep copy."""
    if dataclasses.is_dataclass(message):
        return {name: to_dict(value) for name, value in vars(message).items()}
    if isinstance(message, list):
        return [to_dict(value) for value in message]
    return message


def encode(message: Any) -> bytes:
    """A message as compact JSON (orjson serialises dataclasses natively; floats round-trip exactly)."""
    return orjson.dumps(message)


@functools.cache
def _decoder(cls: type) -> msgspec.json.Decoder:
    return msgspec.json.Decoder(cls)


def decode(cls: type, payload: bytes | str) -> Any:
    """A message back from its JSON, checked against the dataclass's field types on the way.

    msgspec builds the dataclasses (nested ones included) straight from the bytes: about 2.5x faster
    than loading a dict and building them in Python, and a payload of the wrong shape fails here, as
    `MessageError`, instead of somewhere downstream.
    """
    try:
        return _decoder(cls).decode(payload)
    except msgspec.MsgspecError as error:
        raise MessageError(f"{cls.__name__}: {error}") from None


class MessageError(ValueError):
    """A bus payload that is not a valid message of the type expected."""


def _schema_of(kind: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(kind):
        return json_schema(kind)
    origin = typing.get_origin(kind)
    if origin in (types.UnionType, typing.Union):
        options = [k for k in typing.get_args(kind) if k is not type(None)]
        return {"anyOf": [_schema_of(options[0]), {"type": "null"}]}
    if origin is list:
        return {"type": "array", "items": _schema_of(typing.get_args(kind)[0])}
    if isinstance(kind, type) and issubclass(kind, enum.StrEnum):
        return {"type": "string", "enum": [member.value for member in kind]}
    return {float: {"type": "number"}, int: {"type": "integer"}, bool: {"type": "boolean"},
            str: {"type": "string"}}.get(kind, {})


@functools.cache
def json_schema(cls: type) -> dict[str, Any]:
    """The JSON schema of a message dataclass, for MCAP channels."""
    hints = typing.get_type_hints(cls)
    return {"title": cls.__name__, "type": "object",
            "properties": {f.name: _schema_of(hints[f.name]) for f in dataclasses.fields(cls)},
            "required": [f.name for f in dataclasses.fields(cls)
                         if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]}
