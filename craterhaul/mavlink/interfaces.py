"""What the robot's executive and the MAVLink endpoint exchange: plain data, no pymavlink import.

The enums mirror the dialect (craterhaul/mavlink/craterhaul.xml) and MAVLink common; tests check they agree.
The robot's own vocabulary is `craterhaul.modes` (`Mode`, `GripState`): `MODE_ON_WIRE` below is the one place
a `Mode` becomes HEARTBEAT.custom_mode, HEARTBEAT.system_status and HOP_PROGRESS.phase, and `mode_from_wire`
the one place the ground reads it back; `GripState.wire` is GRIP_STATE.state.

Frames: the slope frame has x across the slope, y up the slope and z out of the surface (right-handed, as
in the paper's inclined-plane frame). MAVLink's local frame is NED; the mapping used everywhere on the
wire is north = slope y, east = slope x, down = -slope z (also right-handed: y x x = -z).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple, Protocol, runtime_checkable

from craterhaul.modes import GripState, Mode


class CustomMode(IntEnum):
    """HEARTBEAT.custom_mode (dialect enum CRATERHAUL_MODE)."""

    INIT = 0
    HOLD = 1
    CLIMB = 2
    HOP = 3
    RUN_PLAN = 4
    SAFE = 5


class TetherDirection(IntEnum):
    """Dialect enum CRATERHAUL_TETHER_DIRECTION."""

    HOLDING = 0
    PAYING_OUT = 1
    REELING_IN = 2


class HopPhase(IntEnum):
    """Dialect enum CRATERHAUL_HOP_PHASE."""

    IDLE = 0
    RELEASING = 1
    FLIGHT = 2
    LANDING = 3
    GRIPPING = 4
    COMPLETE = 5
    ABORTED = 6


class Command(IntEnum):
    """Our MAV_CMD entries (user region, clear of common's 31000-31014)."""

    HOP_TO = 31100  # param1 slope x [m], param2 slope y [m]
    GRIP = 31101  # param1 force fraction 0-1 (0: configured default)
    RELEASE = 31102
    HOLD = 31103
    RESUME = 31104
    ABORT = 31105
    RUN_PLAN = 31106  # param1 index of the first hop


class MessageId(IntEnum):
    """Ids of the messages the robot streams (dialect ids 42100-42103 are ours)."""

    HEARTBEAT = 0
    SYS_STATUS = 1
    LOCAL_POSITION_NED = 32
    GRIP_STATE = 42100
    TETHER_STATE = 42101
    HOP_PROGRESS = 42102
    PAYLOAD_ESTIMATE = 42103


DEFAULT_TELEMETRY_RATES_HZ: dict[int, float] = {
    MessageId.HEARTBEAT: 1.0,
    MessageId.SYS_STATUS: 1.0,
    MessageId.LOCAL_POSITION_NED: 10.0,
    MessageId.GRIP_STATE: 5.0,
    MessageId.TETHER_STATE: 5.0,
    MessageId.HOP_PROGRESS: 2.0,
    MessageId.PAYLOAD_ESTIMATE: 5.0,
}


class SystemStatus(IntEnum):
    """MAV_STATE, for HEARTBEAT.system_status."""

    UNINIT = 0
    BOOT = 1
    CALIBRATING = 2
    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6
    POWEROFF = 7
    FLIGHT_TERMINATION = 8


class ModeOnWire(NamedTuple):
    """How a `Mode` shows on the wire: HEARTBEAT.custom_mode and .system_status, HOP_PROGRESS.phase."""

    custom_mode: CustomMode
    system_status: SystemStatus
    hop_phase: HopPhase


# The one mapping of the executive's modes to the dialect. HEARTBEAT alone tells the gripped modes apart
# (DONE is HOLD on standby); the hop phase tells which part of a HOP the robot is in.
MODE_ON_WIRE: dict[Mode, ModeOnWire] = {
    Mode.GRIPPED: ModeOnWire(CustomMode.CLIMB, SystemStatus.ACTIVE, HopPhase.IDLE),
    Mode.RELEASING: ModeOnWire(CustomMode.HOP, SystemStatus.ACTIVE, HopPhase.RELEASING),
    Mode.THRUSTING: ModeOnWire(CustomMode.HOP, SystemStatus.ACTIVE, HopPhase.FLIGHT),
    Mode.GRIP_ATTEMPT: ModeOnWire(CustomMode.HOP, SystemStatus.ACTIVE, HopPhase.GRIPPING),
    Mode.HOLD: ModeOnWire(CustomMode.HOLD, SystemStatus.ACTIVE, HopPhase.IDLE),
    Mode.SAFE: ModeOnWire(CustomMode.SAFE, SystemStatus.CRITICAL, HopPhase.IDLE),
    Mode.DONE: ModeOnWire(CustomMode.HOLD, SystemStatus.STANDBY, HopPhase.IDLE),
}


# HEARTBEAT.type the robot sends: GENERIC, for which stock ground stations have no mode table of their own.
MAV_TYPE_GENERIC = 0


def pymavlink_mode_map() -> dict[str, dict[str, str]]:
    """Our custom modes as pymavlink's ~/.pymavlink/custom_mode_map.json wants them ({type: {number: name}}):
    with it, pymavlink and MAVProxy name our modes and MAVProxy's `mode HOLD` sends DO_SET_MODE HOLD. It
    names every MAV_TYPE_GENERIC vehicle's modes so, which is why it is the user's choice, not a default."""
    return {str(MAV_TYPE_GENERIC): {str(int(mode)): mode.name for mode in CustomMode}}


def mode_to_wire(mode: Mode | str) -> ModeOnWire:
    """The custom mode, system status and hop phase a robot in `mode` sends (KeyError: not a Mode word)."""
    return MODE_ON_WIRE[Mode(mode)]


def mode_from_wire(custom_mode: int, system_status: int, hop_phase: int) -> Mode | None:
    """The `Mode` a robot that sends these is in; None when no Mode sends that custom mode (INIT, RUN_PLAN,
    or a number outside the dialect).

    HEARTBEAT and HOP_PROGRESS arrive apart, so the phase may be older than the heartbeat: the custom mode
    decides (with the system status, then the phase, choosing among the modes that send it), and a phase
    that fits none of them picks the first (a HOP heard before its phase reads RELEASING, how a hop begins).
    """
    modes = [mode for mode, wire in MODE_ON_WIRE.items() if wire.custom_mode == custom_mode]
    by_status = [mode for mode in modes if MODE_ON_WIRE[mode].system_status == system_status] or modes
    by_phase = [mode for mode in by_status if MODE_ON_WIRE[mode].hop_phase == hop_phase] or by_status
    return by_phase[0] if by_phase else None


class Result(IntEnum):
    """MAV_RESULT, for COMMAND_ACK.result."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    COMMAND_LONG_ONLY = 7
    COMMAND_INT_ONLY = 8


class Severity(IntEnum):
    """MAV_SEVERITY, for STATUSTEXT."""

    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


def slope_to_ned(x: float, y: float, z: float = 0.0) -> tuple[float, float, float]:
    """Slope frame (x across, y up-slope, z out of surface) to MAVLink local NED."""
    return (y, x, -z)


def ned_to_slope(north: float, east: float, down: float = 0.0) -> tuple[float, float, float]:
    """MAVLink local NED to the slope frame."""
    return (east, north, -down)


@dataclass(frozen=True, slots=True)
class HopPoint:
    """A hop landing point of a plan, in the slope frame [m]."""

    x: float
    y: float


@dataclass(frozen=True, slots=True)
class StatusEvent:
    """One event for the operator: sent once as STATUSTEXT (split in chunks when over 50 characters)."""

    severity: Severity | int
    text: str


@dataclass(slots=True)
class TelemetrySnapshot:
    """What the executive knows now; the endpoint turns it into telemetry. Slope frame, SI units.

    `events` are the events since the previous snapshot: each is sent once, so the executive drains its
    queue into every snapshot it hands over.
    """

    mode: CustomMode | int = CustomMode.INIT
    system_status: SystemStatus | int = SystemStatus.BOOT
    armed: bool = False
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    grip_state: GripState | int = GripState.RELEASED
    grip_capacity_n: float = 0.0
    grip_load_n: float = 0.0
    tether_tension_n: float = 0.0
    tether_length_m: float = 0.0
    tether_direction: TetherDirection | int = TetherDirection.HOLDING
    hop_index: int = 0
    hop_phase: HopPhase | int = HopPhase.IDLE
    hop_progress: float = 0.0
    hop_target_m: tuple[float, float] = (0.0, 0.0)
    payload_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x [m], y [m], phi [rad]
    payload_variance: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m^2, m^2, rad^2
    battery_voltage_v: float | None = None
    battery_current_a: float | None = None
    energy_remaining_pct: int | None = None  # battery or fuel-cell reserve
    cpu_load_pct: float = 0.0
    home_m: tuple[float, float, float] | None = None  # HOME_POSITION; None: where the robot was first heard
    events: tuple[StatusEvent, ...] = field(default_factory=tuple)

    @property
    def grip_margin(self) -> float:
        """(capacity - load) / capacity; 0 when there is no capacity."""
        if self.grip_capacity_n <= 0.0:
            return 0.0
        return (self.grip_capacity_n - self.grip_load_n) / self.grip_capacity_n


@dataclass(frozen=True, slots=True)
class CommandSource:
    """Who sent a command: MAVLink system and component, and whether its signature was verified."""

    system_id: int
    component_id: int
    signed: bool


@dataclass(frozen=True, slots=True)
class CommandResult:
    """The executive's answer to a command. IN_PROGRESS means: a final result follows through
    `RobotMavlinkEndpoint.complete_command` (progress 0-100, or 255 for unknown)."""

    result: Result | int
    reason_text: str = ""
    progress: int = 0

    @classmethod
    def accepted(cls) -> CommandResult:
        return cls(Result.ACCEPTED)

    @classmethod
    def denied(cls, reason: str) -> CommandResult:
        return cls(Result.DENIED, reason)

    @classmethod
    def unsupported(cls, reason: str = "") -> CommandResult:
        return cls(Result.UNSUPPORTED, reason)

    @classmethod
    def failed(cls, reason: str) -> CommandResult:
        return cls(Result.FAILED, reason)

    @classmethod
    def in_progress(cls, progress: int = 0) -> CommandResult:
        return cls(Result.IN_PROGRESS, "", progress)


@runtime_checkable
class CommandSink(Protocol):
    """Implemented by the executive. `params` has seven floats: COMMAND_LONG param1..7, or COMMAND_INT
    param1..4, x, y, z with x and y in metres for local frames (the wire carries metres x 1e4) and raw
    degrees x 1e7 otherwise. Must not block: a long command answers IN_PROGRESS and completes later."""

    def execute(self, command_id: int, params: tuple[float, ...], source: CommandSource) -> CommandResult: ...


# Hop plans travel as MISSION_ITEM_INT with command HOP_TO in MAV_FRAME_LOCAL_NED (frame 1): x = north and
# y = east in metres x 1e4 (the MISSION_ITEM_INT convention for local frames), so slope y goes in x.
MISSION_FRAME_LOCAL_NED = 1
LOCAL_INT_SCALE = 1e4
INT32_MAX = 2**31 - 1


def hop_to_wire(point: HopPoint) -> tuple[int, int]:
    """MISSION_ITEM_INT (x, y) for a hop landing point; ValueError if it does not fit in int32."""
    north, east, _ = slope_to_ned(point.x, point.y)
    wire = (round(north * LOCAL_INT_SCALE), round(east * LOCAL_INT_SCALE))
    if not all(abs(value) <= INT32_MAX for value in wire):
        raise ValueError(f"hop point {point} is out of MISSION_ITEM_INT range")
    return wire


def hop_from_wire(x: int, y: int) -> HopPoint:
    """The hop landing point of a MISSION_ITEM_INT's (x, y) in MAV_FRAME_LOCAL_NED."""
    slope_x, slope_y, _ = ned_to_slope(x / LOCAL_INT_SCALE, y / LOCAL_INT_SCALE)
    return HopPoint(slope_x, slope_y)
