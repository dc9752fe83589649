"""The operator console over the bus: one `GroundClient` per robot, the team's view from telemetry.

`TeamConsole` is transport-free (frames and times in, frames out) so the ground station, the
`craterhaul gcs` command and the tests share it; `BusConsole` joins it to a running SIL over Zenoh
(`mavlink_down(i)` in, `mavlink_up(i)` out). Frames from the robots are decoded with the mission's
key when there is one, so unsigned or forged telemetry is dropped and counted like anything else.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from craterhaul.mavlink.codec import MavlinkCodec, SigningKey, signing_timestamp
from craterhaul.mavlink.interfaces import (
    Command,
    HopPhase,
    HopPoint,
    Result,
    hop_from_wire,
    hop_to_wire,
    mode_from_wire,
    ned_to_slope,
)
from craterhaul.modes import GripState
from ground.ground_client import CommandState, GroundClient, UploadState

# Command names the console accepts, with how many parameters each takes at most.
COMMAND_NAMES: dict[str, tuple[int, int]] = {
    "hop_to": (Command.HOP_TO, 2), "grip": (Command.GRIP, 1), "release": (Command.RELEASE, 0),
    "hold": (Command.HOLD, 0), "resume": (Command.RESUME, 0), "abort": (Command.ABORT, 0),
    "run_plan": (Command.RUN_PLAN, 1),
}
# MAV_COMP_ID_MISSIONPLANNER for the SIL's ground station; the console uses its own component so
# that both can talk to the robots at once (ACKs are matched per component).
GROUND_COMPONENT = 190
CONSOLE_COMPONENT = 191


def command_name(command_id: int) -> str:
    for name, (number, _) in COMMAND_NAMES.items():
        if number == command_id:
            return name.upper()
    return str(command_id)


def result_name(result: int | None) -> str:
    if result is None:
        return "NO ANSWER"
    return Result(result).name if result in set(Result) else str(result)


FLOAT32_MAX = 3.4028234663852886e38  # COMMAND_LONG's params and PARAM_SET's value are float32 on the wire
UINT16_MAX = 65535  # COMMAND_LONG's command


def parse_command(name: str, arguments: Sequence[str]) -> tuple[int, tuple[float, ...]]:
    """(command id, params) from a console command line; ValueError (one line) when it is not one, or when
    a value does not fit its MAVLink field (command uint16, params float32)."""
    key = name.lower()
    if key in COMMAND_NAMES:
        command_id, most = COMMAND_NAMES[key]
    elif key.isascii() and key.isdigit():
        command_id, most = int(key), 7
        if command_id > UINT16_MAX:
            raise ValueError(f"command {name!r}: a MAV_CMD id is 0-{UINT16_MAX} (COMMAND_LONG.command is uint16)")
    else:
        raise ValueError(f"unknown command {name!r} (one of {', '.join(COMMAND_NAMES)}, or a MAV_CMD number)")
    if len(arguments) > most:
        raise ValueError(f"{name} takes at most {most} argument(s), got {len(arguments)}")
    params = []
    for argument in arguments:
        try:
            params.append(float(argument))
        except ValueError:
            raise ValueError(f"{name}: argument {argument!r} is not a number") from None
        if not (math.isfinite(params[-1]) and abs(params[-1]) <= FLOAT32_MAX):
            raise ValueError(f"{name}: argument {argument!r} must be finite and within float32 "
                             f"(|x| <= {FLOAT32_MAX:.4g})")
    if command_id == Command.HOP_TO and len(params) != 2:
        raise ValueError("hop_to takes X Y (slope frame, metres)")
    return command_id, tuple(params)


@dataclass
class RobotView:
    """What the console knows of one robot, from its telemetry."""

    robot: int
    heard_s: float | None = None  # console clock of the last frame
    mode: str = "?"  # a `Mode` word, from the last HEARTBEAT and HOP_PROGRESS ("?": none yet, or not a Mode's)
    grip: str = "?"  # a `GripState` word
    heartbeat: tuple[int, int] | None = None  # the last HEARTBEAT's (custom_mode, system_status)
    hop_phase: int = HopPhase.IDLE  # the last HOP_PROGRESS's phase
    position: tuple[float, float, float] | None = None
    energy_pct: int | None = None
    hops: int | None = None
    counters: dict[str, int] = field(default_factory=dict)  # SYS_STATUS housekeeping
    received: Counter[str] = field(default_factory=Counter)  # message type -> count
    final_acks: Counter[int] = field(default_factory=Counter)  # command id -> final COMMAND_ACKs seen
    statustexts: list[str] = field(default_factory=list)
    partial_texts: dict[int, dict[int, str]] = field(default_factory=dict)  # chunked STATUSTEXT by id

    def row(self, now_s: float) -> list[str]:
        position = "-" if self.position is None else f"[{self.position[0]:.2f}, {self.position[1]:.2f}]"
        age = "never" if self.heard_s is None else f"{now_s - self.heard_s:.1f} s"
        energy = "-" if self.energy_pct is None or self.energy_pct < 0 else f"{self.energy_pct} %"
        return [str(self.robot), self.mode, self.grip, position, "-" if self.hops is None else str(self.hops),
                energy, age]


STATUS_HEADERS = ["robot", "mode", "grip", "position (slope m)", "hops", "fuel", "link age"]


def _mode_word(view: RobotView) -> str:
    """The robot's `Mode`, the same word its status, the progress lines and summary.json use."""
    if view.heartbeat is None:
        return "?"
    return mode_from_wire(*view.heartbeat, view.hop_phase) or "?"


class TeamConsole:
    """Commands, parameters, missions and telemetry for robots 0..robots-1 (system ids 1..robots)."""

    def __init__(self, robots: int, key: SigningKey | None = None, system_id: int = 255,
                 component_id: int = CONSOLE_COMPONENT, link_id: int = 0,
                 resend_interval_s: float = 1.0, in_progress_timeout_s: float = 120.0) -> None:
        self.robots = robots
        self.signed = key is not None
        self.codec = MavlinkCodec(system_id, component_id, signing_key=key, sign_outgoing=key is not None,
                                  initial_timestamp=signing_timestamp(time.time()), link_id=link_id)
        self.clients = [GroundClient(self.codec, robot + 1, 1, resend_interval_s=resend_interval_s,
                                     in_progress_timeout_s=in_progress_timeout_s) for robot in range(robots)]
        self.views = [RobotView(robot) for robot in range(robots)]
        self.listeners: list[Callable[[int, object], None]] = []

    def _tick_clock(self) -> None:
        # Keep the signing clock at least at the wall clock: a console started later must never look
        # like a replay to a robot, whatever this one has sent.
        self.codec.advance_signing_clock(signing_timestamp(time.time()))

    # -- receiving --------------------------------------------------------------------------------------
    def handle(self, robot: int, sample: bytes, now_s: float) -> list[bytes]:
        """One sample from robot `robot`'s downlink: update the view; frames to send back up."""
        if not 0 <= robot < self.robots:
            return []
        self._tick_clock()
        messages, replies = self.clients[robot].handle(sample, now_s)
        view = self.views[robot]
        for message in messages:
            self._observe(view, message, now_s)
            for listener in self.listeners:
                listener(robot, message)
        return replies

    def _observe(self, view: RobotView, message, now_s: float) -> None:
        kind = message.get_type()
        view.heard_s = now_s
        view.received[kind] += 1
        if kind == "HEARTBEAT":
            view.heartbeat = (message.custom_mode, message.system_status)
            view.mode = _mode_word(view)
        elif kind == "GRIP_STATE":
            view.grip = GripState.from_wire(message.state) or "?"
        elif kind == "LOCAL_POSITION_NED":
            view.position = ned_to_slope(message.x, message.y, message.z)
        elif kind == "HOP_PROGRESS":
            view.hops, view.hop_phase = message.hop_index, message.phase
            view.mode = _mode_word(view)
        elif kind == "SYS_STATUS":
            view.energy_pct = message.battery_remaining
            view.counters = {"commands_accepted": message.errors_count1, "commands_rejected": message.errors_count2,
                             "frames_rejected_signing": message.errors_count3,
                             "frames_dropped_other": message.errors_count4, "frames_dropped": message.errors_comm}
        elif kind == "COMMAND_ACK" and message.result != Result.IN_PROGRESS and \
                message.target_system == self.codec.system_id and message.target_component == self.codec.component_id:
            view.final_acks[message.command] += 1
        elif kind == "STATUSTEXT":
            text = message.text if isinstance(message.text, str) else message.text.decode("ascii", "replace")
            if not message.id:
                view.statustexts.append(text)
                return
            # A long text comes in 50-character chunks sharing an id; the last one is shorter.
            parts = view.partial_texts.setdefault(message.id, {})
            parts[message.chunk_seq] = text
            if len(text) < 50:
                view.statustexts.append("".join(parts[i] for i in sorted(parts)))
                del view.partial_texts[message.id]

    def poll(self, now_s: float) -> list[tuple[int, bytes]]:
        """Resends and timeouts due now, as (robot, frame)."""
        self._tick_clock()
        return [(robot, frame) for robot, client in enumerate(self.clients) for frame in client.poll(now_s)]

    # -- commanding -------------------------------------------------------------------------------------
    def command(self, robot: int, command_id: int, params: Sequence[float], now_s: float) -> bytes:
        self._tick_clock()
        return self.clients[robot].send_command(command_id, params, now_s)

    def command_done(self, robot: int, command_id: int) -> bool:
        state = self.clients[robot].command_state(command_id)
        return state is not None and state.state in (CommandState.DONE, CommandState.TIMED_OUT)

    def command_result(self, robot: int, command_id: int) -> int | None:
        state = self.clients[robot].command_state(command_id)
        return None if state is None else state.result

    def upload(self, robot: int, points: Sequence[HopPoint], now_s: float,
               item_params: Sequence[tuple[float, float]] = ()) -> bytes:
        self._tick_clock()
        return self.clients[robot].upload_mission(points, now_s, item_params)

    def upload_state(self, robot: int) -> UploadState | None:
        upload = self.clients[robot].upload
        return None if upload is None else upload.state

    def status_rows(self, now_s: float) -> list[list[str]]:
        return [view.row(now_s) for view in self.views]


class BusConsole:
    """A `TeamConsole` on a Zenoh bus. `feed` takes downlink samples (from our own subscription or
    from a process that already subscribes to everything); `pump` handles them and sends replies."""

    def __init__(self, bus, console: TeamConsole, subscribe: bool = True) -> None:
        self.bus, self.console = bus, console
        self.inbox: deque[tuple[int, bytes]] = deque()
        self.arrived = threading.Event()
        self.prefix = bus.topics.mavlink_down("")
        if subscribe:
            bus.subscribe_callback(bus.topics.mavlink_down("*"), lambda s: self.feed(str(s.key_expr),
                                                                                     bytes(s.payload.to_bytes())))

    def feed(self, key: str, payload: bytes) -> None:
        """On a Zenoh thread: only queue (decoding happens in `pump`)."""
        if key.startswith(self.prefix):
            try:
                self.inbox.append((int(key[len(self.prefix):]), payload))
            except ValueError:
                return
            self.arrived.set()

    def send(self, robot: int, frame: bytes) -> None:
        self.bus.put(self.bus.topics.mavlink_up(robot), frame)

    def pump(self, wait_s: float = 0.0) -> None:
        if wait_s > 0 and not self.inbox:
            self.arrived.wait(wait_s)
        self.arrived.clear()
        now = time.monotonic()
        while self.inbox:
            robot, payload = self.inbox.popleft()
            for reply in self.console.handle(robot, payload, now):
                self.send(robot, reply)
        for robot, frame in self.console.poll(time.monotonic()):
            self.send(robot, frame)

    def run_until(self, done: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() >= deadline or self.bus.stop_requested:
                return False
            self.pump(0.02)
        return True

    def command(self, robots: Sequence[int], command_id: int, params: Sequence[float],
                timeout_s: float, on_progress: Callable[[int, int], None] | None = None) -> dict[int, int | None]:
        """Send one command to each robot and wait for every final ACK: robot -> MAV_RESULT (None: none)."""
        now = time.monotonic()
        for robot in robots:
            self.send(robot, self.console.command(robot, command_id, params, now))
        shown: dict[int, int | None] = {}

        def finished() -> bool:
            if on_progress is not None:
                for robot in robots:
                    state = self.console.clients[robot].command_state(command_id)
                    if state is not None and state.state is CommandState.IN_PROGRESS and \
                            shown.get(robot) != state.progress:
                        shown[robot] = state.progress
                        on_progress(robot, state.progress or 0)
            return all(self.console.command_done(robot, command_id) for robot in robots)

        self.run_until(finished, timeout_s)
        return {robot: self.console.command_result(robot, command_id) for robot in robots}

    def upload(self, robot_points: dict[int, tuple[Sequence[HopPoint], Sequence[tuple[float, float]]]],
               timeout_s: float) -> dict[int, UploadState | None]:
        """Upload a hop plan to each robot at once; robot -> final upload state."""
        now = time.monotonic()
        for robot, (points, item_params) in robot_points.items():
            self.send(robot, self.console.upload(robot, points, now, item_params))

        def finished() -> bool:
            return all(self.console.upload_state(robot) is not UploadState.SENDING for robot in robot_points)

        self.run_until(finished, timeout_s)
        return {robot: self.console.upload_state(robot) for robot in robot_points}

    def wait_heard(self, robots: Sequence[int], timeout_s: float, kinds: Sequence[str] = ("HEARTBEAT",)) -> bool:
        """Until every robot has sent each of `kinds` at least once."""
        views = self.console.views
        return self.run_until(lambda: all(views[r].received[k] for r in robots for k in kinds), timeout_s)


def plan_items(landings, hop_order) -> dict[int, tuple[list[HopPoint], list[tuple[float, float]]]]:
    """Each robot's mission from a team plan: its landings after the start, each item's param1 the
    hop's index in the team's hop order and param2 the team's total hops (see fsw/link.py). Each landing is
    the point the MISSION_ITEM_INT carries (0.1 mm steps), so a run in one process flies what the SIL's robots
    receive over the wire."""
    total = len(hop_order)
    missions: dict[int, tuple[list[HopPoint], list[tuple[float, float]]]] = {
        robot: ([], []) for robot in range(len(landings))}
    for slot, (robot, index) in enumerate(hop_order):
        x, y = landings[robot][index][:2]
        points, params = missions[int(robot)]
        points.append(hop_from_wire(*hop_to_wire(HopPoint(float(x), float(y)))))
        params.append((float(slot), float(total)))
    return missions
