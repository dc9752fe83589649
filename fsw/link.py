"""The robot's MAVLink side: its flight software seen as a vehicle, and operator commands into it.

`RobotLink` owns the transport-free `RobotMavlinkEndpoint`, fills its `TelemetrySnapshot` from the
flight software each tick, and executes operator commands through `FlightCommandSink`, which holds
the same interlocks as the executive (a release is denied while another live robot is not engaged).

Commands (see docs/mavlink.md for the whole table):
    HOP_TO x y   one operator hop: IN_PROGRESS with progress, then ACCEPTED once landed and gripped,
                 FAILED if the hop ended in SAFE; DENIED with the executive's reason when refused
    GRIP         ACCEPTED when gripped or gripping (the executive re-engages loose spines by itself);
                 DENIED mid-hop (the spines engage at landing)
    RELEASE      always DENIED: a release is only ever part of a hop (HOP_TO, RESUME, RUN_PLAN); the
                 reason says which peer is not engaged when that interlock would refuse it anyway
    HOLD/RESUME  operator hold, cleared by RESUME (SAFE needs an engineer: RESUME is DENIED there)
    ABORT        land, grip and stay (SAFE); the console sends it to every robot
    RUN_PLAN     fly the uploaded mission (HOP_TO items whose param1 is the item's index in the team's
                 hop order and param2 the team's total hops) instead of the straight-line gait
    DO_SET_MODE  (and SET_MODE) with base_mode CUSTOM_MODE_ENABLED: custom mode HOLD is HOLD, CLIMB is
                 RESUME, RUN_PLAN is RUN_PLAN, SAFE is ABORT; HOP and INIT are DENIED with the reason
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from craterhaul.mavlink.codec import MavlinkCodec, SigningKey
from craterhaul.mavlink.interfaces import (
    Command,
    CommandResult,
    CommandSource,
    CustomMode,
    HopPoint,
    MessageId,
    Severity,
    StatusEvent,
    TelemetrySnapshot,
    mode_to_wire,
)
from craterhaul.modes import GripState, Mode
from craterhaul.profile import Profile
from fsw.gait import PlannedRoute
from fsw.mavlink.endpoint import RobotMavlinkEndpoint
from fsw.mavlink.params import ParameterSpec, ParameterTable, ParamType

if TYPE_CHECKING:  # the ground station and `sil` import this module without the flight software's cost
    from fsw.flight_software import RobotFlightSoftware

MAV_CMD_DO_SET_MODE = 176
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
# What a ground station's "mode X" (DO_SET_MODE or SET_MODE with a custom mode) does: the command it stands for.
MODE_COMMANDS = {CustomMode.HOLD: Command.HOLD, CustomMode.CLIMB: Command.RESUME,
                 CustomMode.RUN_PLAN: Command.RUN_PLAN, CustomMode.SAFE: Command.ABORT}
SEVERITIES = {"INFO": Severity.INFO, "WARNING": Severity.WARNING, "CRITICAL": Severity.CRITICAL}
# Where a plan may start and an operator hop ends: gripped and waiting, or held.
WAITING = (Mode.GRIPPED, Mode.HOLD)
# How far an operator hop is in each airborne mode before the flight itself reports (THRUSTING: 10-90).
HOP_PROGRESS_PCT = {Mode.RELEASING: 5, Mode.GRIP_ATTEMPT: 90}
# An operator hop's progress is reported in steps of this many percent (not every tick).
PROGRESS_STEP_PCT = 10


def telemetry_rates(profile: Profile) -> dict[int, float]:
    """Per-message streaming rates (Hz of sim time) from the [mavlink] section; 0 disables a stream."""
    m = profile.mavlink
    return {MessageId.HEARTBEAT: m.heartbeat_hz, MessageId.SYS_STATUS: m.sys_status_hz,
            MessageId.LOCAL_POSITION_NED: m.local_position_hz, MessageId.GRIP_STATE: m.grip_state_hz,
            MessageId.TETHER_STATE: m.tether_state_hz, MessageId.HOP_PROGRESS: m.hop_progress_hz,
            MessageId.PAYLOAD_ESTIMATE: m.payload_estimate_hz}


def tunables(fsw: RobotFlightSoftware) -> ParameterTable:
    """The robot's parameters over MAVLink, with their types and ranges."""
    hop = fsw.profile.hop
    return ParameterTable([
        ParameterSpec("HOP_SETTLE_S", ParamType.REAL32, hop.settle_s, 0.0, 30.0, "wait after a grip"),
        ParameterSpec("HOP_ATTEMPTS", ParamType.INT32, hop.max_attempts, 1, 20, "grip attempts before SAFE"),
        ParameterSpec("ROBOT_ID", ParamType.UINT8, fsw.robot, 0, 255, "robot id (read only in effect)"),
    ], on_change=lambda name, value: fsw.set_tunable(name, value))


class UploadedRoute(PlannedRoute):
    """A `PlannedRoute` rebuilt from one robot's uploaded mission: its own landings and the slots of the
    team's hop order that are its own. The other robots' slots are unknown placeholders, so the plan is
    finished when the team has made all `total` hops (the robots fly it in the one shared order)."""

    def __init__(self, robots: int, robot: int, start_xy, points: list[HopPoint], indices: list[int], total: int):
        landings = [[[math.nan, math.nan]] for _ in range(robots)]
        landings[robot] = [list(start_xy), *([p.x, p.y] for p in points)]
        order = [[-1, slot] for slot in range(total)]
        for hop, slot in enumerate(indices, start=1):
            order[slot] = [robot, hop]
        super().__init__(landings, order)

    def finished(self, hops_done: list[int]) -> bool:
        return sum(hops_done) >= len(self.hop_order)


def route_from_mission(robots: int, robot: int, start_xy, points, item_params) -> UploadedRoute:
    """The robot's `UploadedRoute`; ValueError (one line) when the items do not make a hop order."""
    if not points:
        raise ValueError("no plan uploaded")
    totals = {param2 for _, param2 in item_params}
    if len(totals) != 1:
        raise ValueError("mission items disagree on the team's total hops (param2)")
    total = next(iter(totals))
    indices = [param1 for param1, _ in item_params]
    if not all(float(v).is_integer() for v in (*indices, total)) or not 0 < total <= 100_000:
        raise ValueError("mission item param1/param2 must be whole hop-order indices and total")
    indices_int, total_int = [int(v) for v in indices], int(total)
    if indices_int != sorted(set(indices_int)) or indices_int[0] < 0 or indices_int[-1] >= total_int:
        raise ValueError(f"hop-order indices must rise within 0..{total_int - 1}")
    return UploadedRoute(robots, robot, start_xy, list(points), indices_int, total_int)


class FlightCommandSink:
    """Operator commands for one robot, checked against the interlocks before anything moves."""

    def __init__(self, fsw: RobotFlightSoftware):
        self.fsw = fsw
        self.peers_engaged = True
        self.peers_engaged_reason = ""
        self.hop_in_progress = False
        self.endpoint: RobotMavlinkEndpoint | None = None  # set by RobotLink: the uploaded mission

    def execute(self, command_id: int, params: tuple[float, ...], source: CommandSource) -> CommandResult:
        fsw = self.fsw
        if command_id == Command.HOLD:
            fsw.operator_hold(True)
            return CommandResult.accepted()
        if command_id == Command.RESUME:
            if fsw.mode == Mode.SAFE:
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
            if Mode(fsw.mode).airborne:
                return CommandResult.denied(f"robot is {fsw.mode}: the spines engage at landing")
            return CommandResult.accepted()  # gripped, or re-engaging by itself (see the executive)
        if command_id == Command.HOP_TO:
            return self._hop_to(params)
        if command_id == Command.RUN_PLAN:
            return self._run_plan(params)
        if command_id == MAV_CMD_DO_SET_MODE:
            return self._set_mode(params, source)
        return CommandResult.unsupported(f"command {command_id} is not implemented")

    def _set_mode(self, params: tuple[float, ...], source: CommandSource) -> CommandResult:
        """A stock ground station's mode change: the command the custom mode stands for, or a refusal."""
        base_mode, custom = params[0], params[1]
        names = ", ".join(f"{mode.name} {int(mode)}" for mode in MODE_COMMANDS)
        if not (math.isfinite(base_mode) and int(base_mode) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return CommandResult.denied(f"set a custom mode (base_mode flag 1): {names}")
        if custom == CustomMode.HOP:
            return CommandResult.denied("mode HOP needs a target: send HOP_TO x y")
        command = MODE_COMMANDS.get(int(custom)) if math.isfinite(custom) and custom == int(custom) else None
        if command is None:
            return CommandResult.denied(f"custom mode {custom:g} cannot be set; modes: {names}")
        return self.execute(command, (0.0,) * 7, source)

    def _hop_to(self, params: tuple[float, ...]) -> CommandResult:
        x, y = params[0], params[1]
        if not (math.isfinite(x) and math.isfinite(y)):
            return CommandResult.denied("HOP_TO needs a finite x and y")
        if self.fsw.aborted or self.fsw.mode == Mode.SAFE:
            return CommandResult.denied("robot is aborted/SAFE")
        reason = self.fsw.request_hop(float(x), float(y))
        if reason:
            return CommandResult.denied(reason)
        self.hop_in_progress = True
        return CommandResult.in_progress(0)

    def _run_plan(self, params: tuple[float, ...]) -> CommandResult:
        fsw, endpoint = self.fsw, self.endpoint
        first = params[0]
        if math.isfinite(first) and first != 0:
            return CommandResult.denied("RUN_PLAN flies a plan from its first hop only (param1 0)")
        if fsw.hops_done != 0 or fsw.mode not in WAITING:
            return CommandResult.denied(f"robot is {fsw.mode} after {fsw.hops_done} hops: a plan starts "
                                        "from the mission start")
        if endpoint is None or endpoint.mission_upload_active:
            return CommandResult.denied("a mission upload is in progress")
        start = fsw.estimator.position[:2]
        try:
            route = route_from_mission(fsw.gait.robots, fsw.robot, [float(v) for v in start],
                                       endpoint.mission, endpoint.mission_params)
        except ValueError as error:
            return CommandResult.denied(str(error))
        fsw.load_route(route)
        fsw.operator_hold(False)
        return CommandResult.accepted()


class RobotLink:
    """Telemetry out, commands in, for one robot's flight software."""

    def __init__(self, fsw: RobotFlightSoftware, signing_key: SigningKey | None = None, start_timestamp: int = 0,
                 rates: dict[int, float] | None = None):
        self.fsw = fsw
        self.sink = FlightCommandSink(fsw)
        # With a key the robot signs everything it sends: the ground, holding the key, accepts nothing
        # unsigned (mission requests least of all).
        codec = MavlinkCodec(system_id=fsw.robot + 1, component_id=1, signing_key=signing_key,
                             sign_outgoing=signing_key is not None, initial_timestamp=start_timestamp)
        self.endpoint = RobotMavlinkEndpoint(fsw.robot + 1, codec, tunables(fsw), self.sink, rates)
        self.sink.endpoint = self.endpoint
        self._progress_sent = 0  # the command's own IN_PROGRESS ACK said 0

    def snapshot(self, peers_engaged: bool, reason: str, frame, events: list[tuple[str, str]]) -> TelemetrySnapshot:
        fsw = self.fsw
        self.sink.peers_engaged, self.sink.peers_engaged_reason = peers_engaged, reason
        estimate = fsw.estimator
        mode = Mode(fsw.mode)
        wire = mode_to_wire(mode)
        tension = frame.tether_tension_n if frame is not None else 0.0
        statustexts = tuple(StatusEvent(SEVERITIES.get(severity, Severity.INFO), text) for severity, text in events)
        return TelemetrySnapshot(
            mode=wire.custom_mode, system_status=wire.system_status, armed=mode != Mode.DONE,
            position_m=tuple(float(v) for v in estimate.position),
            velocity_m_s=tuple(float(v) for v in estimate.velocity),
            grip_state=GripState(fsw.grip.state), grip_capacity_n=fsw.profile.grip.capacity_n,
            grip_load_n=float(frame.spine_load_n) if frame is not None else 0.0,
            tether_tension_n=float(tension),
            tether_length_m=fsw.constants.tether_rest_length + tension / fsw.constants.tether_stiffness,
            hop_index=fsw.hops_done, hop_phase=wire.hop_phase,
            hop_progress=self._flight_fraction(frame),
            hop_target_m=(float(fsw.target[0]), float(fsw.target[1])),
            payload_pose=tuple(float(v) for v in fsw.payload_fix),
            payload_variance=(fsw.profile.sensors.payload_fix_noise_m**2,) * 3,
            energy_remaining_pct=int(max(0.0, 100.0 - fsw.impulse_used_n_s / 10.0)),
            events=statustexts)

    def _flight_fraction(self, frame) -> float:
        fsw = self.fsw
        if fsw.mode == Mode.THRUSTING and fsw.plan is not None and frame is not None:
            return min(1.0, max(0.0, (frame.time_s - fsw.plan_started_s) / fsw.plan.duration))
        return 0.0

    def after_step(self, frame) -> list[bytes]:
        """Progress and the final ACK of an operator hop, from the executive's state after a step."""
        sink, fsw, endpoint = self.sink, self.fsw, self.endpoint
        if not sink.hop_in_progress:
            return []
        if fsw.mode == Mode.SAFE:
            sink.hop_in_progress, self._progress_sent = False, 0
            return endpoint.complete_command(Command.HOP_TO, CommandResult.failed(
                "hop failed: robot SAFE" + (" (aborted)" if fsw.aborted else "")))
        if fsw.manual_target is None and fsw.mode in WAITING and fsw.grip.state == GripState.ENGAGED:
            sink.hop_in_progress, self._progress_sent = False, 0
            return endpoint.complete_command(Command.HOP_TO, CommandResult.accepted())
        progress = HOP_PROGRESS_PCT.get(fsw.mode, 0)
        if fsw.mode == Mode.THRUSTING:
            progress = 10 + int(80 * self._flight_fraction(frame))
        bucket = progress - progress % PROGRESS_STEP_PCT if progress >= PROGRESS_STEP_PCT else progress
        if bucket == self._progress_sent:
            return []
        self._progress_sent = bucket
        return endpoint.command_progress(Command.HOP_TO, bucket)

    def telemetry(self, now_s: float, snapshot: TelemetrySnapshot) -> list[bytes]:
        return self.endpoint.telemetry(now_s, snapshot)

    def handle(self, frame_bytes: bytes, now_s: float) -> list[bytes]:
        return self.endpoint.handle(frame_bytes, now_s)

