"""The robot's MAVLink side: its flight software seen as a vehicle, and operator commands into it.

`RobotLink` owns the transport-free `RobotMavlinkEndpoint`, fills its `TelemetrySnapshot` from the
flight software each tick, and executes operator commands through `FlightCommandSink`, which holds
the same interlocks as the executive (a release is denied while another live robot is not engaged).
"""

from __future__ import annotations

from fsw.flight_software import RobotFlightSoftware
from fsw.grip_sensing import ENGAGED
from fsw.mavlink.codec import MavlinkCodec, SigningKey
from fsw.mavlink.endpoint import RobotMavlinkEndpoint
from fsw.mavlink.interfaces import (
    Command,
    CommandResult,
    CommandSource,
    CustomMode,
    GripState,
    HopPhase,
    Severity,
    StatusEvent,
    SystemStatus,
    TelemetrySnapshot,
)
from fsw.mavlink.params import ParameterSpec, ParameterTable, ParamType

MODES = {"GRIPPED": CustomMode.CLIMB, "RELEASING": CustomMode.HOP, "THRUSTING": CustomMode.HOP,
         "GRIP_ATTEMPT": CustomMode.HOP, "HOLD": CustomMode.HOLD, "SAFE": CustomMode.SAFE,
         "DONE": CustomMode.HOLD}
PHASES = {"RELEASING": HopPhase.RELEASING, "THRUSTING": HopPhase.FLIGHT, "GRIP_ATTEMPT": HopPhase.GRIPPING}
GRIP_STATES = {"ENGAGED": GripState.ENGAGED, "SLIPPING": GripState.SLIPPING, "RELEASED": GripState.RELEASED}
SEVERITIES = {"INFO": Severity.INFO, "WARNING": Severity.WARNING, "CRITICAL": Severity.CRITICAL}


def tunables(fsw: RobotFlightSoftware) -> ParameterTable:
    """The robot's parameters over MAVLink, with their types and ranges."""
    hop = fsw.profile.hop
    return ParameterTable([
        ParameterSpec("HOP_SETTLE_S", ParamType.REAL32, hop.settle_s, 0.0, 30.0, "wait after a grip"),
        ParameterSpec("HOP_ATTEMPTS", ParamType.INT32, hop.max_attempts, 1, 20, "grip attempts before SAFE"),
        ParameterSpec("ROBOT_ID", ParamType.UINT8, fsw.robot, 0, 255, "robot id (read only in effect)"),
    ], on_change=lambda name, value: fsw.set_tunable(name, value))


class FlightCommandSink:
    """Operator commands for one robot, checked against the interlocks before anything moves."""

    def __init__(self, fsw: RobotFlightSoftware):
        self.fsw = fsw
        self.peers_engaged = True
        self.peers_engaged_reason = ""

    def execute(self, command_id: int, params: tuple[float, ...], source: CommandSource) -> CommandResult:
        fsw = self.fsw
        if command_id == Command.HOLD:
            fsw.operator_hold(True)
            return CommandResult.accepted()
        if command_id == Command.RESUME:
            if fsw.mode == "SAFE":
                return CommandResult.denied("robot is SAFE: abort state needs an engineer")
            fsw.operator_hold(False)
            return CommandResult.accepted()
        if command_id == Command.ABORT:
            fsw.abort()
            return CommandResult.accepted()
        if command_id == Command.RELEASE:
            if not self.peers_engaged:
                return CommandResult.denied(f"release denied: {self.peers_engaged_reason}")
            return CommandResult.denied("release only as part of a hop: send HOP_TO or RESUME")
        if command_id == Command.GRIP:
            if fsw.grip.state == ENGAGED:
                return CommandResult.accepted()
            return CommandResult.denied("grip is engaged automatically at landing")
        return CommandResult.unsupported(f"command {command_id} is not implemented yet")


class RobotLink:
    """Telemetry out, commands in, for one robot's flight software."""

    def __init__(self, fsw: RobotFlightSoftware, signing_key: SigningKey | None = None, start_timestamp: int = 0):
        self.fsw = fsw
        self.sink = FlightCommandSink(fsw)
        codec = MavlinkCodec(system_id=fsw.robot + 1, component_id=1, signing_key=signing_key,
                             sign_outgoing=False, initial_timestamp=start_timestamp)
        self.endpoint = RobotMavlinkEndpoint(fsw.robot + 1, codec, tunables(fsw), self.sink)

    def snapshot(self, peers_engaged: bool, reason: str, frame, events: list[tuple[str, str]]) -> TelemetrySnapshot:
        fsw = self.fsw
        self.sink.peers_engaged, self.sink.peers_engaged_reason = peers_engaged, reason
        estimate = fsw.estimator
        mode = fsw.mode
        status = {"SAFE": SystemStatus.CRITICAL, "DONE": SystemStatus.STANDBY}.get(mode, SystemStatus.ACTIVE)
        tension = frame.tether_tension_n if frame is not None else 0.0
        statustexts = tuple(StatusEvent(SEVERITIES.get(severity, Severity.INFO), text) for severity, text in events)
        progress = 0.0
        if mode == "THRUSTING" and fsw.plan is not None and frame is not None:
            progress = min(1.0, max(0.0, (frame.time_s - fsw.plan_started_s) / fsw.plan.duration))
        return TelemetrySnapshot(
            mode=MODES.get(mode, CustomMode.INIT), system_status=status, armed=mode not in ("DONE",),
            position_m=tuple(float(v) for v in estimate.position),
            velocity_m_s=tuple(float(v) for v in estimate.velocity),
            grip_state=GRIP_STATES[fsw.grip.state], grip_capacity_n=fsw.profile.grip.capacity_n,
            grip_load_n=float(frame.spine_load_n) if frame is not None else 0.0,
            tether_tension_n=float(tension),
            tether_length_m=fsw.constants.tether_rest_length + tension / fsw.constants.tether_stiffness,
            hop_index=fsw.hops_done, hop_phase=PHASES.get(mode, HopPhase.IDLE), hop_progress=progress,
            hop_target_m=(float(fsw.target[0]), float(fsw.target[1])),
            payload_pose=tuple(float(v) for v in fsw.payload_fix),
            payload_variance=(fsw.profile.sensors.payload_fix_noise_m**2,) * 3,
            energy_remaining_pct=int(max(0.0, 100.0 - fsw.impulse_used_n_s / 10.0)),
            events=statustexts)

    def telemetry(self, now_s: float, snapshot: TelemetrySnapshot) -> list[bytes]:
        return self.endpoint.telemetry(now_s, snapshot)

    def handle(self, frame_bytes: bytes, now_s: float) -> list[bytes]:
        return self.endpoint.handle(frame_bytes, now_s)
