"""Review of a telemetry log (the ground's `run.mcap`): summary figures and safety invariants.

One pass over the file (`review_reader.read_messages`, which also survives a cut or damaged file)
feeds each message to a handler chosen once per channel by its topic. Only the channels the review
needs are parsed (orjson); telemetry streams like LOCAL_POSITION_NED are only counted.

Invariants (each held or broken, with the first break's sim time and message):
  single_release      never two robots released at once (truth.hold)
  release_interlock   the team rule (docs/interlock.md): a robot commands `release` only while every other
                      live robot's latest status from an earlier frame than the release reports ENGAGED in
                      a mode on its spines (not RELEASING, THRUSTING or GRIP_ATTEMPT), and no other live
                      robot's status of the release's own frame is in one of those modes (two releases
                      decided in the same frame); checked by frame after the pass, so however late one
                      robot's samples reached the recorder against another's, the log's order does not matter
  command_acks        every command got exactly one final COMMAND_ACK (result != IN_PROGRESS), matched
                      per target system and command id in order; a resend (confirmation > 0) may be
                      answered once more
  frame_counters      truth.frame and each robot's sensor frame count up by one, never skip or repeat (but
                      across a scheduled outage of that robot, a `[[faults]]` kill or hang the plant's
                      lockstep/event log names: the frames it was not sent; a sensor frame sent again,
                      the plant's resend of a frame in flight, is counted in resent_frames, not a break)
  terrain             no robot or payload truth sample on an obstacle cell of the mission's terrain, or deeper
                      below its surface than the contact allows (`ground.review_terrain`); the terrain is
                      rebuilt from the profile the log carries (`ground/profile`) or the caller gives. Without
                      either it is not judged (counted in `not_judged`), never held by default

A part of the log the reader had to skip (a damaged chunk) is not judged across: the frame counters
restart after it, a command open before it or an ACK after it that has no command open may have its
partner in the lost part, and a release is not judged on a peer whose reports for the frames before
it were lost. Each such case is counted as `not_judged`, never as held or broken. A log with no
message read has every invariant not checked (`held` None).
"""

from __future__ import annotations

import bisect
import gc
import math
import re
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import msgspec
import numpy as np
import orjson

from craterhaul.modes import AIRBORNE, GripState
from ground.review_reader import TRAILING_BYTES, ChannelInfo, ReadState, Skipped, channel_info, read_messages
from ground.review_terrain import PROFILE_TOPIC, TerrainCheck, TerrainJudgement, profile_from_record

IN_PROGRESS = 5  # MAV_RESULT_IN_PROGRESS: not a final answer
MAV_RESULTS = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
               5: "IN_PROGRESS", 6: "CANCELLED", 7: "COMMAND_LONG_ONLY", 8: "COMMAND_INT_ONLY",
               9: "COMMAND_UNSUPPORTED_MAV_FRAME"}
STATUSTEXT_SEVERITIES = ["EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG"]
_LOST = re.compile(r"robot (\d+) lost")

# The ground records its own commands from its subscription to the bus, and a robot's answer comes in
# on another link: an ACK may be logged up to a few milliseconds before the command it answers.
EARLY_ACK_WINDOW_NS = 100_000_000
# The recorder's link_check verdicts of frames a robot acts on ("unchecked": a log from before the verdict).
ACCEPTED_LINK_CHECKS = frozenset({"valid", "no_key", "unchecked"})


def _link_robot(topic: str) -> int:
    """The robot of a mavlink/up/<i>/... or mavlink/down/<i>/... channel."""
    return int(topic.split("/")[2])


# A robot index in a topic (sensor/<i>, command/<i>, mavlink/up/<i>/...): ASCII digits of a MAVLink system id
# (1-254, robot i is system i + 1). Anything else is no robot's channel: only counted (a foreign log's
# `command/99999999` would otherwise make the review look up every index below it).
MAX_ROBOT_INDEX = 253


def _robot_index(text: str) -> int | None:
    return int(text) if text.isascii() and text.isdigit() and int(text) <= MAX_ROBOT_INDEX else None


# What a message of the log must hold before the review keeps anything of it: a value of another type
# (a foreign or damaged log) fails msgspec's typed decoding (a ValueError), so `sink` counts the message as
# unparsable and skips it whole, instead of a half-kept sample or a crash in the figures after the pass.
# Typed decoding is also faster than orjson's dict and a check in Python. Unknown fields are ignored (a newer
# writer's), a number may be null (orjson writes a non-finite one so).
_Point = Annotated[list[float | None], msgspec.Meta(min_length=3, max_length=3)]


class _Truth(msgspec.Struct):
    frame: int
    time_s: float
    hold: list[bool]
    tensions_n: list[float | None]
    grip_loads_n: list[float | None]
    capacities_n: list[float | None]
    robot_positions: list[_Point]
    payload_position: _Point


class _Actuator(msgspec.Struct):
    frame: int
    grip: str


class _Status(msgspec.Struct):
    time_s: float
    mode: str
    grip_state: str
    hops_done: int
    position: _Point
    position_sigma: _Point
    failed_grips: int


class _Output(msgspec.Struct):
    command: _Actuator
    status: _Status
    events: list[tuple[str, str]]


_TRUTH, _OUTPUT = msgspec.json.Decoder(_Truth), msgspec.json.Decoder(_Output)


def _integer(value: Any, name: str) -> int:
    if type(value) is not int:
        raise TypeError(f"{name} = {value!r:.40}: not an integer")
    return value


def _time(value: Any, name: str = "time_s") -> float:
    if type(value) not in (int, float) or not math.isfinite(value):
        raise TypeError(f"{name} = {value!r:.40}: not a finite number")
    return float(value)


def _word(value: Any, name: str) -> str:
    if type(value) is not str:
        raise TypeError(f"{name} = {value!r:.40}: not a string")
    return value


def _table(value: Any, name: str) -> dict:
    if type(value) is not dict:
        raise TypeError(f"{name} = {value!r:.40}: not a JSON object")
    return value


# The first part of every topic the ground's recorder writes (ground/recorder.py, craterhaul/topics.py).
RECORDER_HEADS = frozenset({"truth", "sensor", "command", "mavlink", "ground", "control", "lockstep"})

# Every figure `review_plots.plot_review` can write, by file name (a rerun removes the ones it did not write).
FIGURES = ("robot_heights.png", "payload_path.png", "tether_tensions.png", "grip_timeline.png",
           "estimator_error.png")

INVARIANTS = {
    "single_release": "never two robots released at once (truth.hold)",
    "release_interlock": "a robot releases only when all others are engaged and on their spines by mode",
    "command_acks": "every command got exactly one final ACK",
    "frame_counters": "frame counters never skip in lockstep (truth, sensor per robot)",
    "terrain": "no robot or payload sample on an obstacle cell or deeper below the surface than contact allows",
}


@dataclass
class Invariant:
    name: str
    description: str
    held: bool = True
    first_break_time_s: float | None = None
    detail: str = ""
    breaks: int = 0
    not_judged: int = 0  # cases the lost part of a damaged log leaves open
    not_judged_detail: str = ""

    def broken(self, time_s: float | None, detail: str) -> None:
        # Keep the earliest break: an unanswered command is found at the end but dated when it was sent.
        earlier = time_s is not None and (self.first_break_time_s is None or time_s < self.first_break_time_s)
        if self.held or earlier:
            self.held, self.first_break_time_s, self.detail = False, time_s, detail
        self.breaks += 1

    def unjudged(self, detail: str) -> None:
        if not self.not_judged:
            self.not_judged_detail = detail
        self.not_judged += 1

    def as_dict(self, checked: bool = True) -> dict[str, Any]:
        return {"held": self.held if checked else None, "first_break_time_s": self.first_break_time_s,
                "detail": self.detail if checked else "not checked: no message could be read",
                "breaks": self.breaks, "not_judged": self.not_judged, "not_judged_detail": self.not_judged_detail,
                "description": self.description}


@dataclass
class _Command:
    """One COMMAND_LONG (confirmation 0) or COMMAND_INT waiting for its final ACK."""

    time_s: float | None
    wall_ns: int
    channel: str
    across_gap: bool = False  # still open when a part of the log was lost: its answer may be in it


@dataclass
class _AckBook:
    """Per (target system, command id): the open commands in order, the resends still owed an answer,
    and final ACKs logged before any command (log time, sim time, what to report if none follows)."""

    open: list[_Command] = field(default_factory=list)
    resends: int = 0
    # (log time, sim time, what to report, whether its command may be in a lost part of the log)
    early: list[tuple[int, float | None, str, bool]] = field(default_factory=list)
    gaps_at_command: int = 0  # how many lost parts the log had when this book's last command came


@dataclass
class RobotTrack:
    """What one robot said about itself, tick by tick (from command/<i>)."""

    times: list[float] = field(default_factory=list)
    positions: list[list[float]] = field(default_factory=list)
    sigmas: list[list[float]] = field(default_factory=list)
    grip_changes: list[tuple[float, str]] = field(default_factory=list)  # (time, new grip_state)
    grip_state: str | None = None
    # Every (frame, grip_state) it reported: samples from different robots reach the recorder on
    # different links, one robot's up to seconds after another's on a loaded machine, so a peer's
    # state is looked up by frame once the whole log is read.
    frames: list[int] = field(default_factory=list)
    states: list[str] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)  # the Mode word of each of those reports
    hops: int = 0
    failed_grips: int = 0
    slips: int = 0
    releases: int = 0
    mode: str = ""  # its latest status's Mode word, as it wrote it
    last_sensor_frame: int | None = None
    resent_frames: int = 0  # sensor frames that came again (the plant's resend of a frame in flight)
    # The newest frame it had reported (-1: none) each time a part of the log was lost: its reports
    # for the frames after that one, up to its first report after the loss, may be in the lost part.
    frames_at_gaps: set[int] = field(default_factory=set)

    def grip_state_before(self, frame: int) -> str | None:
        """The latest grip state this robot reported for a frame before `frame` (what a peer could know).

        Call once the log is read: the reports must be in frame order (`sort_reports`)."""
        index = bisect.bisect_left(self.frames, frame) - 1
        return self.states[index] if index >= 0 else None

    def mode_before(self, frame: int) -> str | None:
        """The Mode word of its latest report for a frame before `frame` (as `grip_state_before`)."""
        index = bisect.bisect_left(self.frames, frame) - 1
        return self.modes[index] if index >= 0 else None

    def mode_at(self, frame: int) -> str | None:
        """The Mode word of its report for frame `frame` itself, if it has one."""
        index = bisect.bisect_left(self.frames, frame)
        return self.modes[index] if index < len(self.frames) and self.frames[index] == frame else None

    def reports_lost_before(self, frame: int) -> bool:
        """Whether this robot's report for the frame before `frame` may be in a lost part of the log:
        its latest report before `frame` is the last one before a loss, and older than frame - 1."""
        if not self.frames_at_gaps:
            return False
        index = bisect.bisect_left(self.frames, frame) - 1
        latest = self.frames[index] if index >= 0 else -1
        return latest < frame - 1 and latest in self.frames_at_gaps

    def sort_reports(self) -> None:
        """Frame order (one robot's samples arrive in order on its link; a repeated frame keeps its last)."""
        if any(later < earlier for earlier, later in zip(self.frames, self.frames[1:], strict=False)):
            ordered = sorted(zip(self.frames, self.states, self.modes, strict=True), key=lambda report: report[0])
            self.frames, self.states, self.modes = ([report[k] for report in ordered] for k in range(3))


class LogReview:
    """Accumulates one pass over a log; `finish()` computes the figures."""

    def __init__(self, keep_series: bool = True, profile: Any = None):
        """`profile`: the mission's `Profile`, whose terrain the truth is judged on (default: the one the log
        carries on ground/profile)."""
        self.keep_series = keep_series
        self.profile = profile
        self.profile_from = "given" if profile is not None else None
        self.terrain: TerrainJudgement | None = None
        self.terrain_model: Any = None  # the Terrain the truth was judged on (the figures draw it)
        self.state: ReadState | None = None
        self.invariants = {name: Invariant(name, text) for name, text in INVARIANTS.items()}
        self.counts: Counter[int] = Counter()  # filled from the per-id list in finish()
        self.first_ns: dict[int, int] = {}
        self.last_ns: dict[int, int] = {}
        # Indexed by channel id (a u16): list indexing is the cheapest per-message bookkeeping.
        self._count = [0] * 65536
        self._last = [0] * 65536
        self._handlers: dict[int, tuple[Callable[[Any, int, bytes], None], Any] | None] = {}
        self.messages = 0
        self.parse_errors = 0
        self.first_parse_error = ""
        self.sim_now: float | None = None
        # truth
        self.truth_times: list[float] = []
        self.truth_positions: list[list[list[float]]] = []
        self.truth_payload: list[list[float]] = []
        self.truth_hold: list[list[bool]] = []
        self.truth_tensions: list[list[float]] = []
        self.truth_loads: list[list[float]] = []
        self.truth_capacities: list[list[float]] = []
        self.last_truth_frame: int | None = None
        self.robot_count = 0
        self._matrices: dict[str, np.ndarray] = {}
        # robots
        self.robots: dict[int, RobotTrack] = defaultdict(RobotTrack)
        self.lost: set[int] = set()
        self.lost_at: dict[int, float] = {}  # sim time the ground reported each loss (it lags, never leads)
        self.release_commands: list[tuple[int, float, int]] = []  # (robot, time_s, frame)
        self.events: Counter[str] = Counter()
        self.event_log: list[tuple[float | None, str, str, str]] = []  # (time, source, severity, text)
        self.statustext: Counter[str] = Counter()
        # commands
        self.acks: dict[tuple[int, int], _AckBook] = defaultdict(_AckBook)
        self.commands = 0
        self.final_acks: Counter[str] = Counter()
        self.per_command: dict[int, Counter[str]] = defaultdict(Counter)  # command id -> sent, results
        self.in_progress_acks = 0
        self.uplink_rejected: Counter[str] = Counter()  # commands the recorder found forged, by verdict
        self.uplink_ignored = 0  # commands to another system than the link's robot
        self.ack_latencies_s: list[float] = []
        self.mission_summary: dict[str, Any] | None = None
        self.control: list[tuple[int, str]] = []
        # Parts of the log the reader skipped: (what, sim time before it, truth samples read before it)
        self.gaps: list[tuple[Skipped, float | None, int]] = []
        # The plant's scheduled outages (a robot killed or hung by the profile's faults), from lockstep/event.
        self.outages: list[dict[str, Any]] = []

    # -- dispatch ----------------------------------------------------------------------------------

    def sink(self, channel: int, log_time_ns: int, data: bytes) -> None:
        self._count[channel] += 1
        self._last[channel] = log_time_ns
        try:
            handler = self._handlers[channel]
        except KeyError:
            handler = self._handlers[channel] = self._handler_for(channel)
            self.first_ns[channel] = log_time_ns
        if handler is not None:
            try:
                handler[0](handler[1], log_time_ns, data)
            except (orjson.JSONDecodeError, KeyError, TypeError, IndexError, ValueError, AttributeError) as error:
                # A malformed message is counted and skipped; it must not stop the review.
                self.parse_errors += 1
                topic = self.state.channels[channel].topic if self.state else channel
                if not self.first_parse_error:
                    self.first_parse_error = f"{topic}: {type(error).__name__}: {error}"
                self._counter_lost(handler, topic)

    def _counter_lost(self, handler: tuple[Callable[[Any, int, bytes], None], Any], topic: Any) -> None:
        """An unparsable truth or sensor message is a frame lost, as in a skipped part: its counter is not
        compared across it (`not_judged`), neither held nor broken."""
        track = self.robots.get(handler[1]) if handler[0] == self._sensor else None  # .get: a bad message makes
        if handler[0] == self._truth and self.last_truth_frame is not None:  # no robot track of its own
            self.last_truth_frame = None
        elif track is not None and track.last_sensor_frame is not None:
            track.last_sensor_frame = None
        else:
            return
        self.invariants["frame_counters"].unjudged(f"frames before and after an unparsable {topic} message "
                                                   "not compared")

    def skipped(self, skip: Skipped) -> None:
        """The reader stepped over a damaged part of the log: nothing is judged across it."""
        self.gaps.append((skip, self.sim_now, len(self.truth_times)))
        if skip.what == TRAILING_BYTES:  # after the log's end: no counter or command goes on across it
            return
        where = f"bytes {skip.start_byte}-{skip.end_byte}"
        if self.last_truth_frame is not None or any(t.last_sensor_frame is not None for t in self.robots.values()):
            self.invariants["frame_counters"].unjudged(f"frames before and after the lost {where} not compared")
        self.last_truth_frame = None
        for track in self.robots.values():
            track.last_sensor_frame = None
            track.frames_at_gaps.add(max(track.frames, default=-1))
        for book in self.acks.values():
            for command in book.open:
                command.across_gap = True

    def _handler_for(self, channel: int) -> tuple[Callable[[Any, int, bytes], None], Any] | None:
        """(handler, its first argument: a robot index or a topic) for a channel, or None: only counted."""
        info: ChannelInfo = channel_info(self.state, channel)
        parts = info.topic.split("/")
        head = parts[0]
        if info.topic == "truth":
            return self._truth, None
        robot = _robot_index(parts[1]) if len(parts) == 2 else None
        if head == "sensor" and robot is not None:
            return self._sensor, robot
        if head == "command" and robot is not None:
            return self._command, robot
        if head == "mavlink" and len(parts) == 4 and _robot_index(parts[2]) is not None:
            kind = parts[3]
            if parts[1] == "up" and kind in ("COMMAND_LONG", "COMMAND_INT"):
                return self._mavlink_command, info.topic
            if parts[1] == "down" and kind == "COMMAND_ACK":
                return self._mavlink_ack, info.topic
            if parts[1] == "down" and kind == "STATUSTEXT":
                return self._statustext, None
            return None
        handlers = {"ground/summary": self._summary, "ground/event": self._ground_event, "control": self._control,
                    PROFILE_TOPIC: self._profile, "lockstep/event": self._lockstep_event}
        return (handlers[info.topic], None) if info.topic in handlers else None

    # -- handlers ------------------------------------------------------------------------------------

    def _truth(self, _: None, log_time_ns: int, data: bytes) -> None:
        truth = _TRUTH.decode(data)
        frame, time_s, hold = truth.frame, _time(truth.time_s), truth.hold
        robots = len(hold)
        if not len(truth.tensions_n) == len(truth.grip_loads_n) == len(truth.capacities_n) == \
                len(truth.robot_positions) == robots:
            raise ValueError(f"truth frame {frame}: not one tension, load, capacity and position per robot of hold")
        self.sim_now = time_s
        last = self.last_truth_frame
        if last is not None and frame != last + 1:
            self.invariants["frame_counters"].broken(
                time_s, f"truth frame {frame} followed frame {last} at t = {time_s:.3f} s"
                        f" ({_gap(last, frame)})")
        self.last_truth_frame = frame
        if hold.count(False) > 1:
            released = [i for i, held in enumerate(hold) if not held]
            self.invariants["single_release"].broken(
                time_s, f"robots {', '.join(map(str, released))} released at once at t = {time_s:.3f} s "
                        f"(truth frame {frame})")
        self.robot_count = max(self.robot_count, len(hold))
        self.truth_times.append(time_s)
        self.truth_hold.append(hold)
        self.truth_tensions.append(truth.tensions_n)
        self.truth_loads.append(truth.grip_loads_n)
        self.truth_capacities.append(truth.capacities_n)
        self.truth_positions.append(truth.robot_positions)
        self.truth_payload.append(truth.payload_position)

    def _sensor(self, robot: int, log_time_ns: int, data: bytes) -> None:
        # Only the frame counter is needed: read it from the head of the JSON (orjson writes the
        # dataclass fields in order: {"sensors":{"robot":0,"frame":...); anything else is parsed in full.
        at = data.find(b'"frame":', 0, 48)
        end = data.find(b",", at + 8, at + 32) if at > 0 else -1
        if end > 0 and data.startswith(b'{"sensors":{'):
            frame = int(data[at + 8:end])
        else:
            frame = _integer(_table(orjson.loads(data), "sensor")["sensors"]["frame"], "frame")
        track = self.robots[robot]
        last = track.last_sensor_frame
        if last is not None and frame <= last:
            track.resent_frames += 1  # a frame in flight sent again (the plant's resend): the protocol, no break
            return
        if last is not None and frame != last + 1 and not self._outage_between(robot, last, frame):
            time_s = _time(orjson.loads(data)["sensors"]["time_s"])
            self.invariants["frame_counters"].broken(
                time_s, f"robot {robot} sensor frame {frame} followed frame {last} at t = {time_s:.3f} s"
                        f" ({_gap(last, frame)})")
        track.last_sensor_frame = frame

    def _command(self, robot: int, log_time_ns: int, data: bytes) -> None:
        output = _OUTPUT.decode(data)
        status, command = output.status, output.command
        time_s, frame, grip_state, mode = _time(status.time_s), command.frame, status.grip_state, status.mode
        if self.sim_now is None or time_s > self.sim_now:
            self.sim_now = time_s
        track = self.robots[robot]
        if not track.frames and self.gaps:
            track.frames_at_gaps.add(-1)  # its first report came after a lost part: earlier ones may be in it
        if grip_state != track.grip_state:
            track.grip_changes.append((time_s, grip_state))
            if grip_state == GripState.SLIPPING:
                track.slips += 1
        if command.grip == "release":
            track.releases += 1
            self.release_commands.append((robot, time_s, frame))
        track.grip_state = grip_state
        track.frames.append(frame)
        track.states.append(grip_state)
        track.modes.append(mode)
        track.hops, track.failed_grips, track.mode = status.hops_done, status.failed_grips, mode
        if self.keep_series:
            track.times.append(time_s)
            track.positions.append(status.position)
            track.sigmas.append(status.position_sigma)
        for severity, text in output.events:
            self.events[severity] += 1
            self.event_log.append((time_s, f"robot {robot}", severity, text))

    def _check_interlock(self, robot: int, time_s: float, frame: int) -> None:
        """The team rule at one `release` (robot, frame): each other live robot's report for the frame before
        (ENGAGED, in a mode on its spines) and for the same frame (not off its grip by mode)."""
        team = max(self.robot_count, max(self.robots) + 1 if self.robots else 0)
        breaking = []
        for other in range(team):
            if other == robot or self.lost_at.get(other, math.inf) <= time_s:
                continue
            track = self.robots.get(other)
            if self.gaps and (track is None or track.reports_lost_before(frame)):
                self.invariants["release_interlock"].unjudged(
                    f"robot {robot}'s release at t = {time_s:.3f} s (frame {frame}): robot {other}'s reports "
                    "before it may be in the lost part of the log")
                continue
            why = _off_its_grip(track, frame)
            if why:
                breaking.append(f"robot {other} {why}")
        if breaking:
            self.invariants["release_interlock"].broken(
                time_s, f"robot {robot} commanded release at t = {time_s:.3f} s (frame {frame}) while "
                        + ", ".join(breaking))

    def _mavlink_command(self, topic: str, log_time_ns: int, data: bytes) -> None:
        message = _table(orjson.loads(data), topic)
        robot = _link_robot(topic)
        _integer(message["target_system"], "target_system"), _integer(message["command"], "command")
        # The recorder's verdict on the frame's signature (docs/logs.md): a robot drops what fails it, so a
        # forgery expects no answer. Logs older than the verdict ("unchecked") are judged as before.
        verdict = _word(message.get("link_check", "unchecked"), "link_check")
        if verdict not in ACCEPTED_LINK_CHECKS:
            self.uplink_rejected[verdict] += 1
            return
        # A robot answers a command to itself or to every system (target 0, a broadcast sent on every link);
        # one to another system it ignores.
        if message["target_system"] not in (0, robot + 1):
            self.uplink_ignored += 1
            return
        book = self.acks[(robot + 1, message["command"])]
        if message.get("confirmation", 0):
            book.resends += 1  # a resend may draw a repeated answer; it is not a new command
            return
        self.commands += 1
        self.per_command[message["command"]]["sent"] += 1
        book.resends = 0
        book.gaps_at_command = len(self.gaps)
        while book.early and log_time_ns - book.early[0][0] > EARLY_ACK_WINDOW_NS:
            self._extra_ack(*book.early.pop(0)[1:])
        if book.early:
            acked_ns = book.early.pop(0)[0]
            self.ack_latencies_s.append(max(0.0, (acked_ns - log_time_ns) / 1e9))
            return
        book.open.append(_Command(self.sim_now, log_time_ns, topic))

    def _mavlink_ack(self, topic: str, log_time_ns: int, data: bytes) -> None:
        message = _table(orjson.loads(data), topic)
        result, command_id = _integer(message["result"], "result"), _integer(message["command"], "command")
        if result == IN_PROGRESS:
            self.in_progress_acks += 1
            return
        # Matched by the link it came down, as commands are by the link they went up.
        system = _link_robot(topic) + 1
        self.final_acks[MAV_RESULTS.get(result, str(result))] += 1
        self.per_command[command_id][MAV_RESULTS.get(result, str(result))] += 1
        book = self.acks[(system, command_id)]
        if book.open:
            command = book.open.pop(0)
            self.ack_latencies_s.append((log_time_ns - command.wall_ns) / 1e9)
        elif book.resends:
            book.resends -= 1
        else:  # extra, unless its command is logged just after it (see EARLY_ACK_WINDOW_NS)
            when = f"t = {self.sim_now:.3f} s" if self.sim_now is not None else "before any sim time"
            # With a part of the log lost since this book's last command, the command it answers may be in it.
            book.early.append((log_time_ns, self.sim_now, f"extra final COMMAND_ACK (command {command_id}, "
                               f"{MAV_RESULTS.get(result, result)}) from system {system} at {when}: no command open",
                               book.gaps_at_command < len(self.gaps)))

    def _extra_ack(self, time_s: float | None, detail: str, command_maybe_lost: bool) -> None:
        if command_maybe_lost:
            self.invariants["command_acks"].unjudged(f"{detail}, and its command may be in the lost part of the log")
        else:
            self.invariants["command_acks"].broken(time_s, detail)

    def _statustext(self, _: None, log_time_ns: int, data: bytes) -> None:
        severity = _integer(_table(orjson.loads(data), "STATUSTEXT").get("severity", 6), "severity")
        self.statustext[STATUSTEXT_SEVERITIES[severity] if 0 <= severity < 8 else str(severity)] += 1

    def _summary(self, _: None, log_time_ns: int, data: bytes) -> None:
        self.mission_summary = _table(orjson.loads(data), "ground/summary")

    def _profile(self, _: None, log_time_ns: int, data: bytes) -> None:
        if self.profile_from == "given":
            return  # the caller's profile wins: it is given to judge a log whose record is wrong or missing
        try:
            self.profile = profile_from_record(orjson.loads(data))
        except Exception as error:  # noqa: BLE001 - a profile this version cannot read leaves the terrain unjudged
            self.profile_from = f"unreadable ({type(error).__name__}: {str(error)[:120]})"
            return
        self.profile_from = "log"

    def _lockstep_event(self, _: None, log_time_ns: int, data: bytes) -> None:
        event = _table(orjson.loads(data), "lockstep/event")
        kind = event.get("event")
        if kind not in ("outage", "resumed"):
            return
        robot, frame = _integer(event["robot"], "robot"), _integer(event["frame"], "frame")
        time_s = _time(event["time_s"])
        if kind == "outage":
            self.outages.append({"robot": robot, "action": str(event.get("action", "")), "since_s": time_s,
                                 "since_frame": frame, "back_s": None, "back_frame": None})
        else:
            for outage in self.outages:
                if outage["robot"] == robot and outage["back_frame"] is None:
                    outage["back_s"], outage["back_frame"] = time_s, frame

    def _outage_between(self, robot: int, last: int, frame: int) -> bool:
        """Whether the frames between `last` and `frame` are a scheduled outage's: the robot got none of them."""
        return any(o["robot"] == robot and o["since_frame"] == last + 1 and o["back_frame"] == frame
                   for o in self.outages)

    def _ground_event(self, _: None, log_time_ns: int, data: bytes) -> None:
        event = _table(orjson.loads(data), "ground/event")
        severity, text = str(event.get("severity", "INFO")), str(event.get("text", ""))
        self.events[severity] += 1
        self.event_log.append((self.sim_now, "ground", severity, text))
        lost = _LOST.search(text)
        if lost:
            robot = int(lost.group(1))
            self.lost.add(robot)
            self.lost_at.setdefault(robot, self.sim_now if self.sim_now is not None else -math.inf)

    def _control(self, _: None, log_time_ns: int, data: bytes) -> None:
        self.control.append((log_time_ns, str(_table(orjson.loads(data), "control").get("action", ""))))

    # -- results -------------------------------------------------------------------------------------

    def finish(self) -> None:
        for track in self.robots.values():
            track.sort_reports()
        self._check_terrain()
        for robot, time_s, frame in self.release_commands:
            self._check_interlock(robot, time_s, frame)
        for channel in self.first_ns:
            self.counts[channel] = self._count[channel]
            self.last_ns[channel] = self._last[channel]
        self.messages = sum(self.counts.values())
        cut = self.state is not None and not self.state.complete
        for (system, command_id), book in sorted(self.acks.items()):
            for _, time_s, detail, command_maybe_lost in book.early:
                self._extra_ack(time_s, detail, command_maybe_lost)
            for command in book.open:
                when = f"t = {command.time_s:.3f} s" if command.time_s is not None else "before any sim time"
                detail = f"command {command_id} to system {system} ({command.channel}) sent at {when}"
                if command.across_gap or cut:
                    command.across_gap = True
                    self.invariants["command_acks"].unjudged(
                        f"{detail} has no final COMMAND_ACK in what could be read: it may be in the part lost")
                else:
                    self.invariants["command_acks"].broken(command.time_s, f"{detail} never got a final COMMAND_ACK")

    def _check_terrain(self) -> None:
        """The terrain invariant over the whole truth series, once the log is read."""
        invariant = self.invariants["terrain"]
        if self.profile is None:
            why = "the log carries no profile (ground/profile)" if self.profile_from is None else \
                f"the log's profile is {self.profile_from}"
            invariant.unjudged(f"{why}: the terrain is not known, give the profile to judge it")
            return
        positions, payload = self.matrix("truth_positions"), self.matrix("truth_payload")
        if positions.ndim != 3 or payload.ndim != 2 or not len(positions) or positions.shape[2] != 3:
            return
        check = TerrainCheck(self.profile)
        self.terrain_model = check.terrain
        self.terrain = check.judge(np.asarray(self.truth_times), positions, payload)
        first = self.terrain.first_break
        if first is not None:
            invariant.broken(first.time_s, first.detail())
            invariant.breaks = first.samples  # every body sample that breaks it

    def summary(self) -> dict[str, Any]:
        state = self.state
        assert state is not None
        wall_s = (max(self.last_ns.values()) - min(self.first_ns.values())) / 1e9 if self.first_ns else 0.0
        times = self.truth_times or [t for r in self.robots.values() for t in r.times[:1] + r.times[-1:]]
        sim_s = (max(times) - min(times)) if times else 0.0
        loads, capacities = self.matrix("truth_loads"), self.matrix("truth_capacities")
        margins = capacities - loads if loads.shape == capacities.shape else np.zeros((0, 0))
        tensions = self.matrix("truth_tensions")
        lowest_margin = highest_tension = None
        if margins.size:
            k, i = np.unravel_index(np.nanargmin(margins), margins.shape)
            lowest_margin = {"n": float(margins[k, i]), "robot": int(i), "time_s": self.truth_times[k]}
        if tensions.size:
            k, i = np.unravel_index(np.nanargmax(tensions), tensions.shape)
            highest_tension = {"n": float(tensions[k, i]), "robot": int(i), "time_s": self.truth_times[k]}
        theta = self.vartheta_deg()
        robots = sorted(set(self.robots) | set(range(self.robot_count)))
        latencies = sorted(self.ack_latencies_s)
        result = None
        if self.mission_summary is not None:
            result = {"success": bool(self.mission_summary.get("success")),
                      "end": self.mission_summary.get("end"),
                      "goal_error_m": self.mission_summary.get("goal_error_m")}
        ground_wall = (self.mission_summary or {}).get("wall_time_s")
        return {
            # wall_s: from the first recorded message to the last (the log times); ground_run_wall_s: the
            # ground's own wall_time_s from ground/summary (summary.json), from opening the log, before the
            # plant and robots joined, until the summary: start-up and shut-down included.
            "duration": {"sim_s": sim_s, "wall_s": wall_s,
                         "ground_run_wall_s": ground_wall if isinstance(ground_wall, (int, float)) else None},
            "robots": len(robots),
            "hops": {str(i): self.robots[i].hops for i in robots if i in self.robots},
            "failed_grips": {str(i): self.robots[i].failed_grips for i in robots if i in self.robots},
            "slips": {str(i): self.robots[i].slips for i in robots if i in self.robots},
            "scheduled_outages": [dict(outage) for outage in self.outages],
            "resent_frames": {str(i): self.robots[i].resent_frames for i in robots if i in self.robots},
            "releases_commanded": {str(i): self.robots[i].releases for i in robots if i in self.robots},
            # as summary.json's final_modes: each robot's last status's Mode word
            "final_modes": {str(i): self.robots[i].mode for i in robots if i in self.robots and self.robots[i].mode},
            "commands": {"sent": self.commands, "final_acks": dict(self.final_acks),
                         "in_progress_acks": self.in_progress_acks,
                         "uplink_rejected": dict(self.uplink_rejected), "uplink_ignored": self.uplink_ignored,
                         "unanswered": sum(not c.across_gap for b in self.acks.values() for c in b.open),
                         "not_judged": sum(c.across_gap for b in self.acks.values() for c in b.open),
                         "by_command_id": {str(c): dict(n) for c, n in sorted(self.per_command.items())},
                         "median_ack_latency_s": latencies[len(latencies) // 2] if latencies else None},
            "events_by_severity": dict(sorted(self.events.items())),
            "statustext_by_severity": dict(sorted(self.statustext.items())),
            "lowest_grip_margin": lowest_margin,
            "highest_tether_tension": highest_tension,
            "payload_theta_deg": ({"max": float(theta.max()), "mean": float(theta.mean())} if theta.size else None),
            "robots_lost": sorted(self.lost),
            "terrain": None if self.terrain is None else {**self.terrain.as_dict(), "profile": self.profile_from},
            "mission_result": result,
            "parse_errors": self.parse_errors,
            "first_parse_error": self.first_parse_error,
        }

    def file_report(self) -> dict[str, Any]:
        state = self.state
        assert state is not None
        first = min(self.first_ns.values()) if self.first_ns else None
        last = max(self.last_ns.values()) if self.last_ns else None
        lost = [self._describe(*gap) for gap in self.gaps]
        if not state.complete:
            lost.append(state.stop_reason)
            unread = state.size_bytes - state.good_until_byte
            if unread:
                lost.append(f"{unread} bytes after byte {state.good_until_byte} could not be read")
        if lost and self.mission_summary is None:
            lost.append("no ground/summary: the mission's result is not in what could be read")
        return {"complete": state.complete and not state.skipped,
                "read_to_the_end": state.complete,
                "skipped": [{"start_byte": skip.start_byte, "end_byte": skip.end_byte, "what": skip.what,
                             "reason": skip.reason, "messages": skip.messages,
                             "wall_s": _span_s(skip), "sim_from_s": before,
                             "sim_to_s": self.truth_times[index] if index < len(self.truth_times) else None}
                            for skip, before, index in self.gaps],
                "readable_until_s": self.sim_now,
                "readable_until_wall_s": (last - first) / 1e9 if first is not None else None,
                "messages_read": self.messages,
                "size_bytes": state.size_bytes,
                "good_until_byte": state.good_until_byte,
                "salvaged_from_cut_chunk": state.partial_chunk_messages,
                "lost": lost}

    def _describe(self, skip: Skipped, sim_before: float | None, truth_index: int) -> str:
        """One skipped part in words: where, why, and what went with it."""
        after = self.truth_times[truth_index] if truth_index < len(self.truth_times) else None
        messages = "an unknown number of messages" if skip.messages is None else \
            f"{skip.messages} message{'s' if skip.messages != 1 else ''}"
        span = _span_s(skip)
        wall = f" logged over {span:.3f} s" if span is not None else ""
        sim = f"sim t = {_at(sim_before)} to {_at(after)}"
        return (f"damaged {skip.what} at bytes {skip.start_byte}-{skip.end_byte} skipped ({skip.reason}): "
                f"{messages}{wall} lost, {sim}")

    @property
    def checked(self) -> bool:
        """Whether the invariants could be checked at all: at least one message was read."""
        return self.messages > 0

    @property
    def recorded_by_us(self) -> bool:
        """Whether a message read is on a channel the ground's recorder writes: a log of another tool has
        none, and its invariants would hold over nothing."""
        assert self.state is not None
        return any(channel_info(self.state, channel).topic.split("/")[0] in RECORDER_HEADS
                   for channel in self.first_ns)

    def invariant_report(self) -> dict[str, dict[str, Any]]:
        return {name: invariant.as_dict(self.checked) for name, invariant in self.invariants.items()}

    def channels(self) -> list[dict[str, Any]]:
        rows = []
        assert self.state is not None
        for channel, info in sorted(self.state.channels.items(), key=lambda item: item[1].topic):
            count = self.counts.get(channel, 0)
            span = (self.last_ns[channel] - self.first_ns[channel]) / 1e9 if count > 1 else 0.0
            rows.append({"topic": info.topic, "schema": info.schema_name, "messages": count,
                         "rate_hz": (count - 1) / span if span > 0 else None})
        return rows

    # -- series for plots --------------------------------------------------------------------------------

    def matrix(self, name: str) -> np.ndarray:
        """A truth series (`truth_positions`, ...) as an array, converted once (summary and plots share it)."""
        if name not in self._matrices:
            self._matrices[name] = _matrix(getattr(self, name))
        return self._matrices[name]

    def vartheta_deg(self) -> np.ndarray:
        """vartheta per truth sample: the angle between -y and the line from the robots' CM to the payload."""
        positions, payload = self.matrix("truth_positions"), self.matrix("truth_payload")
        if positions.ndim != 3 or payload.ndim != 2 or not len(positions):
            return np.zeros(0)
        line = payload[:, :2] - positions[:, :, :2].mean(axis=1)
        return np.degrees(np.arctan2(np.abs(line[:, 0]), -line[:, 1]))

    def estimator_errors(self, robot: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(times, estimate - truth (n x 3), sigma (n x 3)) for one robot, each status matched to the
        truth sample nearest in sim time."""
        track = self.robots.get(robot)
        truth_times, positions = np.asarray(self.truth_times), self.matrix("truth_positions")
        if track is None or not track.times or positions.ndim != 3 or robot >= positions.shape[1]:
            return None
        times = np.asarray(track.times)
        order = np.argsort(truth_times, kind="stable")
        sorted_times = truth_times[order]
        right = np.clip(np.searchsorted(sorted_times, times), 1, len(sorted_times) - 1) if len(sorted_times) > 1 \
            else np.zeros(len(times), dtype=int)
        left = np.maximum(right - 1, 0)
        nearer = np.where(np.abs(sorted_times[left] - times) <= np.abs(sorted_times[right] - times), left, right)
        truth = positions[order[nearer], robot, :]
        estimate, sigma = _matrix(track.positions), _matrix(track.sigmas)
        if estimate.shape != truth.shape or sigma.shape != truth.shape:
            return None
        return times, estimate - truth, sigma


def _off_its_grip(track: RobotTrack | None, frame: int) -> str:
    """Why a peer breaks the team rule for a release in `frame`, in words ('' when it does not): its report
    before the frame not ENGAGED or off its grip by mode, or its report of the frame itself off its grip."""
    state = track.grip_state_before(frame) if track is not None else None
    if state is None:
        return "never reported"
    mode = track.mode_before(frame)
    if mode in AIRBORNE:
        return f"{mode} (grip {state})"
    if state != GripState.ENGAGED:
        return state
    same_frame = track.mode_at(frame)
    if same_frame in AIRBORNE:
        return f"{same_frame} in the same frame"
    return ""


def _span_s(skip: Skipped) -> float | None:
    if skip.first_log_ns is None or skip.last_log_ns is None:
        return None
    return (skip.last_log_ns - skip.first_log_ns) / 1e9


def _at(time_s: float | None) -> str:
    return "?" if time_s is None else f"{time_s:.2f} s"


def _gap(last: int, frame: int) -> str:
    if frame == last:
        return "repeated"
    if frame < last:
        return "went backwards"
    return f"{frame - last - 1} frame{'s' if frame - last - 1 != 1 else ''} missing"


def _matrix(rows: list) -> np.ndarray:
    """Rows of equal length as a float array (ragged rows, e.g. a robot count change: padded with NaN)."""
    if not rows:
        return np.zeros((0, 0))
    try:
        return np.asarray(rows, dtype=float)
    except ValueError:
        width = max(len(r) for r in rows)
        if all(isinstance(r, list) and r and isinstance(r[0], list) for r in rows):
            return np.full((len(rows), width, 3), math.nan)  # nested ragged: not worth plotting
        return np.array([list(r) + [math.nan] * (width - len(r)) for r in rows], dtype=float)


def review_log(path: str | Path, keep_series: bool = True, profile: Any = None) -> LogReview:
    """Read the whole (readable part of the) log once and compute everything; `profile`: judge the terrain
    invariant on this profile's terrain rather than the one the log carries."""
    review = LogReview(keep_series=keep_series, profile=profile)
    review.state = ReadState(size_bytes=0)
    # The review keeps hundreds of thousands of small lists (acyclic); the cyclic collector would
    # rescan them again and again as they pile up (a third of the time). Off while reading.
    collecting = gc.isenabled()
    gc.disable()
    try:
        read_messages(path, review.sink, review.state, on_skip=review.skipped)
    finally:
        if collecting:
            gc.enable()
    review.finish()
    return review
