"""The ground station process: starts the mission, watches every robot, records everything.

It waits until the plant and every robot are on the bus, records every sample into `run.mcap`,
sends `start`, and judges the mission frame by frame from the plant's lockstep log: each truth with the
robots' statuses the plant applied in the step to it, with the same `MissionJudge` as the in-process run.
It paces the plant (`pace`: at most `PACE_WINDOW_FRAMES` past the newest frame judged), so its judging is
never far behind. A robot gone from the bus is reported at once; the plant holds the lockstep for it, and
says in its log when it is back or lost (`lockstep/event`); a lost robot ends the mission in failure after
the survivors have held for `sil.loss_watch_s`. At the end it names the run's last frame (the frame
judged last plus the window), waits for the plant to step exactly to it, sends `stop`, writes
`summary.json` (the same fields as `simulate`, and the ending: docs/endings.md) and exits 0 on success,
1 on failure.

MAVLink (issue 5): it decodes every robot's telemetry through a `TeamConsole` (with the mission's
key when [mavlink] key_file names one). With [mavlink] upload_plan it plans the traverse before the
start, uploads each robot's landings as a mission and sends RUN_PLAN to every robot (plan.json
records the plan). With a bridge connection string (`--mavlink-out`, which `craterhaul sil`
passes on) it forwards telemetry to a standard ground station and its commands in.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from craterhaul.bus import (
    KEPT_LOG_BATCHES,
    LOSS_CAUSES,
    PACE_WINDOW_FRAMES,
    Bus,
    BusConfig,
    Presence,
    Topics,
    batch_number,
    freeze_startup_objects,
    install_stop_handlers,
    pace_payload,
    payload_of,
    robot_role,
)
from craterhaul.mavlink.codec import MavlinkCodec, SigningKeyError, signing_key_for
from craterhaul.mavlink.interfaces import Command, Result
from craterhaul.messages import (
    Control,
    MessageError,
    PlantTruth,
    RobotOutput,
    RobotStatus,
    answer_problem,
    decode,
    encode,
    unpack_records,
)
from craterhaul.modes import GripState
from craterhaul.output import FirstFew, robots_named, table, write_json
from craterhaul.profile import Profile
from craterhaul.topics import COMMAND, LOCKSTEP_EVENT, LOCKSTEP_LOG, STATS, TRUTH, Topic
from ground.gcs import GROUND_COMPONENT, BusConsole, TeamConsole, result_name
from ground.ground_client import UploadState
from ground.judge import ENDINGS, MissionJudge, ending, succeeded, summarise
from ground.outages import OutageWatch
from ground.recorder import Recorder, SceneGeometry
from ground.review_terrain import PROFILE_TOPIC, profile_record

if TYPE_CHECKING:
    import zenoh

STARTUP_TIMEOUT_S = 60.0
# After the stop, how long at most to wait for the lockstep counters of every process still on the bus: they
# come within milliseconds on an idle machine, and the wait ends as soon as they are in. On a starved machine
# (load 7 on 2 cores) 2 s was too short: the summary had no lockstep counters and run.mcap lacked the
# trailing frames, so two same-seed runs differed.
STATS_WAIT_S = 10.0
# Wall seconds without any truth from a plant that is still alive: the bus is broken, end the run.
# Far above a frame's worst case here (tens of ms with 14 processes on 2 cores).
PLANT_SILENCE_S = 15.0
# No lockstep batch for this long: ask the plant for any it sent since the last one taken (one may be lost).
RESEND_SILENCE_S = 1.0
# A lacking batch asked for this long without coming (the plant no longer has it, or cannot hear): the frames
# after it are taken without it, and counted in truths_missed.
GAP_GIVE_UP_S = 10.0
PLAN_UPLOAD_TIMEOUT_S = 60.0


@dataclass
class TeamView:
    """What the ground knows, updated by the main loop from the queued samples."""

    robots: int
    statuses: dict[int, object] = field(default_factory=dict)  # each robot's newest status
    truth: PlantTruth | None = None
    # Truths to judge, each with the statuses the plant applied in the step to it and the robots lost by then.
    truths: list[tuple[PlantTruth, dict[int, RobotStatus], frozenset[int]]] = field(default_factory=list)
    events: list[tuple[float, int, str, str]] = field(default_factory=list)
    new_truth: threading.Event = field(default_factory=threading.Event)
    lost_at: dict[int, int] = field(default_factory=dict)  # robot -> frame the plant dropped it at
    lockstep_events: list[dict] = field(default_factory=list)
    diverged_at: int | None = None
    plant_end: str = ""  # the plant's `end` event: its log is complete
    stats: dict[str, dict] = field(default_factory=dict)  # each process's lockstep counters, by `stats/<who>`
    outages: OutageWatch = field(init=False)  # the scheduled kills and hangs, timed (made for the team's size)
    slips: int = 0  # times a robot's grip sensing turned SLIPPING

    def __post_init__(self) -> None:
        self.outages = OutageWatch(self.robots)


def upload_plan(profile: Profile, console: BusConsole, out: Path) -> dict:
    """Plan the traverse, upload each robot's landings, send RUN_PLAN to all; what happened, as JSON."""
    from ground.routes import team_missions  # the one "profile -> each robot's route", as simulate flies it

    began = time.monotonic()
    try:
        team = team_missions(profile)
    except Exception as error:  # noqa: BLE001 - any planning failure ends the mission with its reason
        return {"ok": False, "error": f"planning failed: {error}"}
    planning_s = time.monotonic() - began
    write_json(out / "plan.json", team.plan_json())
    missions = team.missions
    uploads = console.upload(missions, PLAN_UPLOAD_TIMEOUT_S)
    report = {"ok": False, "hops": len(team.hop_order), "planning_s": round(planning_s, 3),
              "upload_s": round(time.monotonic() - began - planning_s, 3),
              "uploads": {str(robot): (state.value if state else "none") for robot, state in uploads.items()}}
    if not all(state is UploadState.ACCEPTED for state in uploads.values()):
        report["error"] = "mission upload failed"
        return report
    results = console.command(sorted(missions), Command.RUN_PLAN, (0.0,), timeout_s=10.0)
    report["run_plan"] = {str(robot): result_name(result) for robot, result in results.items()}
    report["ok"] = all(result == Result.ACCEPTED for result in results.values())
    if not report["ok"]:
        report["error"] = "RUN_PLAN refused: " + "; ".join(
            f"robot {view.robot}: {view.statustexts[-1]}" for view in console.console.views if view.statustexts)
    return report


class BatchOrder:
    """The plant's lockstep log batches in the plant's order (pure: no bus). Each batch is numbered 0, 1, ... in
    its put's attachment. One that comes after a gap waits until the missing ones come again (the ground asks
    for them from `missing`), so the log and the judging see every frame once, in order. A batch without a
    number (a plant from before the numbering, or a test's) is taken as it comes."""

    def __init__(self) -> None:
        self.next = 0  # the number of the batch due
        self.duplicates = 0  # batches that came again after they were taken (a resend overlapping what came)
        self._held: dict[int, bytes] = {}

    def take(self, number: int | None, payload: bytes) -> list[bytes]:
        """The batches to take now, in order (empty: this one waits for an earlier one, or came twice)."""
        if number is None:
            return [payload]
        if number < self.next or number in self._held:
            self.duplicates += 1
            return []
        if number > self.next:
            self._held[number] = payload
            return []
        due = [payload]
        self.next += 1
        while (held := self._held.pop(self.next, None)) is not None:
            due.append(held)
            self.next += 1
        return due

    @property
    def missing(self) -> int | None:
        """The first batch lacking while later ones wait (None: no gap seen)."""
        return self.next if self._held else None

    def skip_gap(self) -> list[bytes]:
        """Give the lacking batches up: the waiting ones from the first, in order (the frames of the gap are
        then missing from the log, as before batches were numbered)."""
        if not self._held:
            return []
        self.next = min(self._held)
        return self.take(self.next, self._held.pop(self.next))


class Intake:
    """The samples the ground takes off the bus: queued on Zenoh's threads (`on_sample`), then recorded and
    read into the team's view by the main loop (`drain`). Which topic a key is comes from the table."""

    def __init__(self, topics: Topics, team: int, recorder: Recorder, view: TeamView, console: BusConsole,
                 delay: int) -> None:
        self.inbox: deque[tuple[str, bytes, int, int | None]] = deque()  # key, payload, time, batch number
        self.recorder, self.view, self.console = recorder, view, console
        self.index = topics.index
        self.log_key = topics.lockstep_log()
        self.answer_robots = topics.answer_robots(team)
        self.stats_prefix = topics.stats("")
        self.delay = delay
        # Each robot's answers read and not yet applied at the newest truth, in frame order (a repeat is skipped).
        self.pending: dict[int, deque[tuple[int, RobotStatus]]] = {i: deque() for i in range(team)}
        self.applied: dict[int, RobotStatus] = {}
        self.applied_frames: dict[int, int] = {}
        self.bad_logs = FirstFew("ground", shown=1)  # lockstep log batches that are not our plant's
        self.bad_messages = FirstFew("ground")  # answers and truths it would judge by that are no such message
        self.last_truth_frame = -1
        self.truths_missed = 0  # frames whose truth never reached us (a lockstep batch lost on the way)
        self.batches = BatchOrder()
        self.resend_requests = 0  # times the plant was asked for its batches again
        self._asked_at = -1.0  # when it was last asked (monotonic)
        self._gap_since: float | None = None  # when the first batch now lacking was found lacking
        self.last_batch_at = time.monotonic()  # when a lockstep batch last came
        self.ask_resend: Callable[[int], None] | None = None  # puts the request (the node sets it)

    def on_sample(self, sample: zenoh.Sample) -> None:
        # On a Zenoh thread: only queue the sample (a slow callback would back-pressure the
        # publishers); the main loop records and decodes.
        key = str(sample.key_expr)
        payload = payload_of(sample)
        if key == self.log_key:
            self.inbox.append((key, payload, time.time_ns(), batch_number(sample)))
            self.view.new_truth.set()  # the plant's lockstep log: truths, and the robots' answers
        else:
            self.inbox.append((key, payload, time.time_ns(), None))
            self.console.feed(key, payload)

    def drain(self) -> None:
        inbox, topic_of = self.inbox, self.index.topic_of
        while inbox:
            key, payload, received_ns, number = inbox.popleft()
            topic = topic_of(key)
            if topic is LOCKSTEP_LOG:
                self._take_numbered(number, payload)
            else:
                self._take(key, topic, payload, received_ns)
        self.ask_for_missing()

    def _take_numbered(self, order: int | None, payload: bytes) -> None:
        self.last_batch_at = time.monotonic()
        if order is not None and order > self.batches.next + KEPT_LOG_BATCHES:
            self.bad_logs.report(f"batch {order} when {self.batches.next} is due: not our plant's; dropped")
            return
        for batch in self.batches.take(order, payload):
            self._take_batch(batch)

    def take_what_is_held(self) -> None:
        """At the end: every batch still waiting behind a gap, in order (the gap counts in truths_missed)."""
        self.drain()
        while batches := self.batches.skip_gap():
            for batch in batches:
                self._take_batch(batch)

    def ask_for_missing(self, every_s: float = 0.5) -> None:
        """Ask the plant for its batches from the first one lacking (again every `every_s` while it lacks); past
        `GAP_GIVE_UP_S`, go on without it."""
        if self.batches.missing is None:
            self._gap_since = None
            return
        now = time.monotonic()
        if self._gap_since is None:
            self._gap_since = now
        if now - self._gap_since > GAP_GIVE_UP_S:
            print(f"ground: lockstep log batch {self.batches.missing} never came again; going on without it",
                  file=sys.stderr, flush=True)
            self._gap_since = None
            for batch in self.batches.skip_gap():
                self._take_batch(batch)
            return
        self._ask(self.batches.missing, every_s)

    def ask_after_silence(self, every_s: float = RESEND_SILENCE_S) -> None:
        """No batch for `every_s`: the last ones may be the lost ones (no later one shows the gap), so ask for any
        from the next number on; a plant that sent none since (holding, or paced) has nothing to send."""
        if time.monotonic() - self.last_batch_at >= every_s:
            self._ask(self.batches.next, every_s)

    def _ask(self, first: int, every_s: float) -> None:
        now = time.monotonic()
        if self.ask_resend is not None and now - self._asked_at >= every_s:
            self._asked_at = now
            self.resend_requests += 1
            self.ask_resend(first)

    def _bad_message(self, key: str, error: MessageError | str) -> None:
        # Recorded as it came (the log shows what was on the bus), left out of the judging.
        self.bad_messages.report(f"{key}: {error}; not judged")

    def _take(self, key: str, topic: Topic | None, payload: bytes, log_time_ns: int) -> None:
        if topic is TRUTH:
            self._take_truth(key, payload, log_time_ns)
            return
        self.recorder.record(key, payload, log_time_ns)
        if topic is COMMAND:
            self._take_answer(key, payload)
        elif topic is LOCKSTEP_EVENT:
            self._take_event(payload)
        elif topic is STATS:
            try:
                self.view.stats[key[len(self.stats_prefix):]] = json.loads(payload)
            except ValueError:
                self._bad_message(key, "not JSON")

    def _take_event(self, payload: bytes) -> None:
        """The plant's lockstep events: a robot gone, back or lost, a diverged state, the end of its log."""
        try:
            event = json.loads(payload)
            kind, frame = event["event"], int(event["frame"])
        except (ValueError, KeyError, TypeError):
            self._bad_message(self.index.prefix + "lockstep/event", "not a lockstep event")
            return
        view = self.view
        view.lockstep_events.append(event)
        try:
            view.outages.on_lockstep_event(event)
        except (ValueError, KeyError, TypeError):
            self._bad_message(self.index.prefix + "lockstep/event", "an outage event without its fields")
        if kind == "lost":
            view.lost_at[int(event["robot"])] = frame
            why = LOSS_CAUSES.get(str(event.get("cause")), "gone longer than sil.robot_lost_after_s")
            print(f"ground: LOST robot {event['robot']} at frame {frame}: {why}; the survivors hold", file=sys.stderr,
                  flush=True)
        elif kind == "back":
            print(f"ground: robot {event['robot']} back at frame {frame}: the team resumes", file=sys.stderr,
                  flush=True)
        elif kind == "gone":
            print(f"ground: the lockstep holds at frame {frame} for robot {event['robot']}", file=sys.stderr,
                  flush=True)
        elif kind == "diverged":
            view.diverged_at = frame
        elif kind == "end":
            view.plant_end = str(event.get("ending", "end"))

    def _take_truth(self, key: str, payload: bytes, log_time_ns: int) -> None:
        try:
            truth = decode(PlantTruth, payload)
        except MessageError as error:
            self.recorder.record(key, payload, log_time_ns)
            self._bad_message(key, error)
            return
        self.recorder.record(key, payload, log_time_ns, sim_time_s=truth.time_s)
        if truth.frame > self.last_truth_frame + 1:
            self.truths_missed += truth.frame - self.last_truth_frame - 1
            print(f"ground: WARNING: truths of frames {self.last_truth_frame + 1}-{truth.frame - 1} never came (a "
                  "lockstep batch lost); judged without them", file=sys.stderr, flush=True)
        self.last_truth_frame = max(self.last_truth_frame, truth.frame)
        # The statuses the plant stepped to this frame with: the answers to frame k - 1 - L (all in its log
        # before this truth), so every run judges the same frame with the same statuses.
        due, applied = truth.frame - 1 - self.delay, self.applied
        for robot, waiting in self.pending.items():
            while waiting and waiting[0][0] <= due:
                self.applied_frames[robot], applied[robot] = waiting.popleft()
        view = self.view
        view.truth = truth
        view.truths.append((truth, dict(applied), frozenset(view.lost_at)))

    def _take_answer(self, key: str, payload: bytes) -> bool:
        """Judge by one answer; False if it was not a valid answer of the robot whose key it came on."""
        try:
            output = decode(RobotOutput, payload)
        except MessageError as error:
            self._bad_message(key, error)
            return False
        if (problem := answer_problem(output, self.answer_robots.get(key))) is not None:  # the plant dropped it too
            self._bad_message(key, problem)
            return False
        robot, frame = output.status.robot, output.command.frame
        waiting = self.pending[robot]
        if frame <= (waiting[-1][0] if waiting else self.applied_frames.get(robot, -1)):
            return True  # a repeat (a resent frame answered again): read already, events and all
        waiting.append((frame, output.status))
        previous = self.view.statuses.get(robot)
        if output.status.grip_state == GripState.SLIPPING and (previous is None
                                                               or previous.grip_state != GripState.SLIPPING):
            self.view.slips += 1  # as the in-process campaign counts them (its grip sensing turning SLIPPING)
        self.view.statuses[robot] = output.status
        for severity, text in output.events:
            self.view.events.append((output.status.time_s, output.status.robot, severity, text))
            self.view.outages.on_robot_event(output.status.time_s, output.status.robot, str(text))
        return True

    def _take_batch(self, payload: bytes) -> None:
        try:
            records = unpack_records(payload)
        except ValueError as error:  # not our plant's: say so once, keep the run
            self.bad_logs.report(f"{error}; batch dropped")
            return
        topic_of = self.index.topic_of
        for key, record_payload, log_time_ns in records:
            self._take(key, topic_of(key), record_payload, log_time_ns)


class LossWatch:
    """Robots whose liveliness token went before the end (a hang or a crash: the plant decides which by how
    long it stays gone): when, and the lines that said so."""

    def __init__(self, recorder: Recorder, stop: threading.Event, began: float, lost_after_s: float) -> None:
        self.recorder, self.stop, self.began, self.lost_after_s = recorder, stop, began, lost_after_s
        self.gone: dict[int, float] = {}  # robot -> when it went (monotonic), while it is gone
        self.gone_unix: dict[int, float] = {}  # robot -> when it last went (wall clock)
        self.departures = self.returns = 0
        self.reports: list[str] = []
        self.stop_sent = threading.Event()

    def on_presence(self, role: str, alive: bool) -> None:
        # After our stop the robots leave as told, and after a Ctrl-C or SIGTERM they leave with us: no loss.
        if not role.startswith("robot/") or self.stop_sent.is_set() or self.stop.is_set():
            return
        robot = int(role.split("/")[1])
        if not alive:
            self.gone[robot] = time.monotonic()
            self.gone_unix[robot] = time.time()
            self.departures += 1
            wall_s = time.monotonic() - self.began
            self._report(f"ground: robot {robot} gone from the bus (liveliness) at wall {wall_s:.2f} s; the lockstep "
                         f"holds for it up to {self.lost_after_s:g} s", "WARNING", f"robot {robot} gone")
        elif robot in self.gone:
            away = time.monotonic() - self.gone.pop(robot)
            self.returns += 1
            self._report(f"ground: robot {robot} back on the bus after {away:.1f} s", "INFO", f"robot {robot} back")

    def _report(self, message: str, severity: str, text: str) -> None:
        self.reports.append(message)
        print(message, file=sys.stderr, flush=True)
        self.recorder.record_json("ground/event", "event", {"type": "object"},
                                  {"severity": severity, "text": text, "wall_s": time.time()})


class Judging:
    """The mission judged frame by frame with the same `MissionJudge` as in process, and what a loss does:
    the survivors are watched holding for `sil.loss_watch_s` of sim time after the frame the plant dropped
    the robot, then the mission ends."""

    def __init__(self, profile: Profile) -> None:
        self.team = profile.robots.count
        self.loss_watch_s = profile.sil.loss_watch_s
        self.judge = MissionJudge(profile, 1.0 / profile.simulation.fsw_rate_hz)
        self.final: PlantTruth | None = None
        self.judged_frame = -1
        self.loss_time_s: float | None = None
        self.payload_at_loss: float | None = None
        self.lowest_after_loss: float | None = None
        self.lost_after_complete: set[int] = set()

    def observe(self, truths: list[tuple[PlantTruth, dict[int, RobotStatus], frozenset[int]]]) -> None:
        for truth, statuses, lost in truths:
            self.judged_frame = truth.frame
            if lost and self.judge.finished:  # every robot was DONE: a late loss is noted, it fails nothing
                self.lost_after_complete |= lost
            lost_in_mission = lost - self.lost_after_complete
            modes = [statuses[i].mode for i in sorted(statuses) if i not in lost]
            speed = float(np.hypot(*truth.payload_velocity[:2]))
            released = sum(1 for i, held in enumerate(truth.hold) if not held and i not in lost)
            if lost_in_mission and self.loss_time_s is None:
                self.loss_time_s, self.payload_at_loss = truth.time_s, truth.payload_position[1]
            if self.loss_time_s is not None:
                y = truth.payload_position[1]
                self.lowest_after_loss = y if self.lowest_after_loss is None else min(self.lowest_after_loss, y)
            watched = self.loss_time_s is not None and truth.time_s - self.loss_time_s >= self.loss_watch_s
            if self.judge.observe(truth.time_s, speed, released, modes if len(modes) == self.team else [],
                                  len(lost_in_mission) if watched else 0):
                self.final = truth
                return


def resting_truth(profile: Profile) -> PlantTruth:
    """The truth of a mission that never got a frame: the payload where it starts."""
    return PlantTruth(frame=0, time_s=0.0, robot_positions=[], robot_velocities=[],
                      payload_position=list(profile.payload.start), payload_velocity=[0.0, 0.0, 0.0],
                      payload_phi=0.0, hold=[], tensions_n=[], grip_loads_n=[], capacities_n=[])


class GroundNode:
    """The ground station on an open bus: records, waits for the team, starts, judges, stops, summarises."""

    def __init__(self, profile: Profile, bus: Bus, out: Path, signing_key: object, stop: threading.Event,
                 began: float, progress: bool) -> None:
        self.profile, self.bus, self.out, self.stop, self.progress = profile, bus, out, stop, progress
        self.team = profile.robots.count
        self.began = began
        # Opened once the bus is: a bus that will not open must not replace the last run's log.
        # With the mission's key every MAVLink frame gets the robots' verdict (link_check: docs/logs.md).
        self.recorder = Recorder(out / "run.mcap", bus.topics.root, MavlinkCodec(255, 190),
                                 scene=SceneGeometry.from_profile(profile), signing_key=signing_key)
        # The profile rides in the log, so the review can judge the terrain the run was on.
        self.recorder.record_json(PROFILE_TOPIC, "profile", {"type": "object"}, profile_record(profile))
        install_stop_handlers(bus)
        self.signing_key = signing_key
        self.console = BusConsole(bus, TeamConsole(self.team, signing_key, system_id=profile.mavlink.ground_system_id,
                                                   component_id=GROUND_COMPONENT), subscribe=False)
        self.view = TeamView(self.team)
        self.intake = Intake(bus.topics, self.team, self.recorder, self.view, self.console,
                             profile.simulation.command_delay_frames)
        resend_key = bus.topics.lockstep_log_resend()
        self.intake.ask_resend = lambda first: bus.put(resend_key, str(first).encode())
        # The lockstep's own traffic comes in the plant's log.
        self.subscriptions = [bus.subscribe_callback(key, self.intake.on_sample) for key in bus.topics.recorded()]
        self.losses = LossWatch(self.recorder, stop, began, profile.sil.robot_lost_after_s)
        self.paced = -1  # the last frame the plant was let step to
        self.plant_gone_since: float | None = None
        self.end_message = ""
        self.judging = Judging(profile)
        self.bridge = None
        self.unsigned_gcs: bool | None = None  # --mavlink-unsigned-gcs (None: the bridge's environment variable)
        self.presence: Presence | None = None
        self.mavlink_report: dict = {"signed": signing_key is not None}

    def run(self, mavlink_out: str | None) -> int:
        """The whole mission; the exit code (0 success, 1 failure, 2 a bridge that would not open)."""
        if mavlink_out and not self._open_bridge(mavlink_out):
            self.recorder.close()
            return 2
        self.presence = self.bus.presence(self.losses.on_presence)
        self.bus.announce()
        refused = self._wait_for_team()
        if refused is None:
            refused = self._start()
        if refused is not None:
            return refused
        self._watch()
        return self._finish()

    def _open_bridge(self, mavlink_out: str) -> bool:
        from ground.bridge import MavlinkBridge

        try:
            self.bridge = MavlinkBridge(self.bus, mavlink_out, self.team, self.signing_key,
                                        self.profile.mavlink.ground_system_id, unsigned_gcs=self.unsigned_gcs)
        except Exception as error:  # noqa: BLE001 - a bad connection string: one line, no mission
            print(f"ground: --mavlink-out {mavlink_out}: {error}", file=sys.stderr)
            return False
        print(f"ground: MAVLink bridge on {mavlink_out}", file=sys.stderr, flush=True)
        return True

    def _wait_for_team(self) -> int | None:
        """None once the plant and every robot are on the bus; else the exit code, the log finished. A robot
        that was up and left again ends the wait at once (`robot lost before start`)."""
        roles = ["plant", *[robot_role(i) for i in range(self.team)]]
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while not self.presence.wait_for(roles, 0.2):
            if self.bus.stop_requested:  # SIGINT or SIGTERM before the team was up: a finished, empty log
                return self._end_before_start("interrupted before the start", "stopped before the team was up")
            if self._gone_too_long():
                return self._lost_before_start()
            if time.monotonic() > deadline:
                missing = sorted(set(roles) - self.presence.roles())
                return self._end_before_start("not on the bus", f"not on the bus after {STARTUP_TIMEOUT_S:g} s: "
                                              f"{', '.join(missing)}")
        return None

    def _gone_too_long(self) -> bool:
        """A robot that joined and has been gone longer than `sil.robot_lost_after_s` (a blip under load is not)."""
        now, limit = time.monotonic(), self.profile.sil.robot_lost_after_s
        return any(now - since > limit for since in self.losses.gone.values())

    def _lost_before_start(self) -> int:
        robots = ", ".join(map(str, sorted(self.losses.gone)))
        return self._end_before_start("robot lost before start", f"robot {robots} left the bus before the start; "
                                      "the mission does not start")

    def _end_before_start(self, end: str, message: str) -> int:
        """A mission that never started: the team told to stop, a finished empty log, a summary saying why."""
        print(f"ground: {message}", file=sys.stderr, flush=True)
        self.bus.put(self.bus.topics.control(), encode(Control(action="stop", reason=end, success=False)))
        self.recorder.close()
        write_json(self.out / "summary.json", {"success": False, "end": end, "end_message": message,
                                               "robots_lost": sorted(self.losses.gone), "mavlink": self.mavlink_report})
        return 1

    def _start(self) -> int | None:
        """Upload the plan if the profile asks for one, then send `start`; None, or 1 if the upload failed."""
        bus, topics = self.bus, self.bus.topics
        bus.wait_for_subscribers([topics.control()], timeout_s=5.0)
        if self.profile.mavlink.upload_plan:
            bus.wait_for_subscribers([topics.mavlink_up(i) for i in range(self.team)], timeout_s=5.0)
            report = upload_plan(self.profile, self.console, self.out)
            self.mavlink_report["plan_upload"] = report
            if not report["ok"]:
                return self._end_before_start("plan upload failed", str(report.get("error")))
            print(f"ground: plan of {report['hops']} hops uploaded and running", file=sys.stderr, flush=True)
        if self._gone_too_long():
            return self._lost_before_start()
        self._pace(PACE_WINDOW_FRAMES)
        bus.put(topics.control(), encode(Control(action="start")))
        return None

    def _watch(self) -> None:
        """Judge the truths frame by frame until the mission is over, the plant is gone or diverged, or a stop;
        pace the plant on the frames judged."""
        view, judging = self.view, self.judging
        last_print = 0.0
        freeze_startup_objects()
        last_truth_at = time.monotonic()
        while not self.stop.is_set():
            woken = view.new_truth.wait(timeout=0.2)
            view.new_truth.clear()
            self.intake.drain()  # whatever came, woken or not: silence is judged by the truths taken, not by wake-ups
            if view.truths:
                last_truth_at = time.monotonic()
                self.console.pump()  # the robots' telemetry and anything the console owes them
                truths, view.truths = view.truths, []
                for _truth, statuses, lost in truths:
                    view.outages.on_truth(statuses, lost)
                judging.observe(truths)
                if judging.judge.over:
                    break
                self._pace(judging.judged_frame + PACE_WINDOW_FRAMES)
            if view.diverged_at is not None:
                self._end("diverged", f"the plant's state turned non-finite at frame {view.diverged_at}")
                break
            self.intake.ask_after_silence()  # the batch before a pace wait may be the lost one
            if not view.truths and self._plant_gone(last_truth_at):
                break
            if self.progress and woken and time.monotonic() - last_print > 1.0 and view.truth is not None:
                last_print = time.monotonic()
                self._print_progress()

    def _pace(self, frame: int, last: bool = False) -> None:
        """Let the plant step up to `frame` (`last`: and end there)."""
        if frame > self.paced or last:
            self.paced = frame
            self.bus.put(self.bus.topics.pace(), pace_payload(frame, last))

    def _end(self, end: str, message: str) -> None:
        judge = self.judging.judge
        judge.over, judge.reason, self.end_message = True, end, message
        self.judging.final = self.judging.final or self.view.truth

    def _plant_away(self) -> bool:
        """Whether the plant has been gone from the bus longer than `sil.robot_lost_after_s` (a link lost to
        CPU starvation re-forms within that; a plant that died does not)."""
        if self.presence.alive("plant"):
            self.plant_gone_since = None
            return False
        if self.plant_gone_since is None:
            self.plant_gone_since = time.monotonic()
            print("ground: the plant is gone from the bus; waiting for it", file=sys.stderr, flush=True)
        return time.monotonic() - self.plant_gone_since > self.profile.sil.robot_lost_after_s

    def _plant_gone(self, last_truth_at: float) -> bool:
        """Whether the plant left, or is alive and sent nothing for `PLANT_SILENCE_S` plus `sil.robot_lost_after_s`
        (the run then ends)."""
        if self._plant_away():
            self._end("plant lost", "the plant left the bus")
            return True
        if not self.presence.alive("plant"):
            return False
        # The plant may hold the lockstep (no frames) for sil.robot_lost_after_s on top of its resends, for a robot
        # gone from the bus or silent on it, before it loses the robot and steps on: silence beyond that is broken.
        allowed_s = PLANT_SILENCE_S + self.profile.sil.robot_lost_after_s
        if time.monotonic() - last_truth_at <= allowed_s:
            return False
        subscriptions = self.subscriptions
        failed = [s for s in subscriptions if s.errors]
        self._end("plant silent", f"no frames from the plant for {allowed_s:g} s")
        print(f"ground: {self.end_message} (it is alive: the bus links are broken; "
              f"{sum(s.received for s in subscriptions)} samples came in all, "
              f"{sum(s.errors for s in failed)} failed in their callback"
              + (f", the last with {failed[-1].last_error!r}" if failed else "") + ")",
              file=sys.stderr, flush=True)
        return True

    def _run_to_the_last_frame(self, last_frame: int) -> None:
        """Name the run's last frame and record until the plant's log ends there (or the plant is gone, or a
        stop): two runs of one seed then record the same frames, the trailing ones too."""
        self._pace(last_frame, last=True)
        deadline = time.monotonic() + self.profile.sil.robot_lost_after_s + PLANT_SILENCE_S
        view = self.view
        while not view.plant_end and not self.stop.is_set() and time.monotonic() < deadline:
            if not view.new_truth.wait(timeout=0.1):
                self.intake.ask_after_silence()  # the batch with the end may be the lost one
            view.new_truth.clear()
            self.intake.drain()
            view.truths.clear()
            if self._plant_away():
                break
        if not view.plant_end:
            print(f"ground: the plant's log did not reach the last frame {last_frame}", file=sys.stderr, flush=True)

    def _wait_for_stats(self) -> None:
        """After the stop: each process's lockstep counters (the plant's and each robot's still on the bus)."""
        deadline = time.monotonic() + STATS_WAIT_S
        roles = {"plant": "plant", **{str(i): robot_role(i) for i in range(self.team)}}
        while time.monotonic() < deadline:
            self.intake.drain()
            alive = self.presence.roles()
            if all(who in self.view.stats or role not in alive for who, role in roles.items()):
                return
            time.sleep(0.02)  # polling a condition with a deadline: the counters come within milliseconds

    def _print_progress(self) -> None:
        statuses = self.view.statuses
        hops = sum(s.hops_done for s in statuses.values())
        R = self.view.truth.payload_position
        print(f"  t = {self.view.truth.time_s:7.1f} s   hops {hops:3d}   payload [{R[0]:.2f}, {R[1]:.2f}]   "
              f"modes {' '.join(statuses[i].mode for i in sorted(statuses))}", file=sys.stderr, flush=True)

    def _finish(self) -> int:
        """Run the plant to the last frame, send the team its stop, finish run.mcap, write summary.json and
        print it; the exit code."""
        judge, judging = self.judging.judge, self.judging
        if not judge.over:
            self._end("interrupted", "stopped by SIGINT or SIGTERM")
        elif judge.reason in ("complete", "time limit", "a robot is SAFE", "robot lost"):
            self._run_to_the_last_frame(judging.final.frame + PACE_WINDOW_FRAMES)
        final = judging.final
        self.losses.stop_sent.set()
        success = final is not None and succeeded(self.profile, final.payload_position, judge.max_released,
                                                  judge.finished)
        self.bus.put(self.bus.topics.control(), encode(Control(action="stop", reason=judge.reason, success=success)))
        self._wait_for_stats()
        self.intake.take_what_is_held()  # batches after a gap that never came are still the log's
        summary = self._summary(final if final is not None else resting_truth(self.profile), judge.finished)
        self.console.pump()
        summary["mavlink"] = self._mavlink_summary()
        self.recorder.record_json("ground/summary", "summary", {"type": "object"}, summary)
        self.recorder.close()
        write_json(self.out / "summary.json", summary)
        self._print_summary(summary)
        return 0 if summary["success"] else 1

    def _summary(self, final: PlantTruth, finished: bool) -> dict:
        """summary.json: `simulate`'s fields, and what only a run over the bus has (losses, bad messages)."""
        judge, judging, losses, view = self.judging.judge, self.judging, self.losses, self.view
        statuses, events = view.statuses, view.events
        hops = sum(s.hops_done for s in statuses.values())
        summary = summarise(self.profile, final.payload_position, hops, judge.max_released, final.time_s,
                            time.monotonic() - self.began, finished)
        summary["end"] = ending(judge.reason, summary["success"])
        summary["end_message"] = self.end_message or ENDINGS[summary["end"]][1]
        summary["final_frame"] = final.frame
        # A loss the plant decided at the judged last frame or later came after the end: in one process the run
        # stops before the robots step on that frame (the trailing frames to the named last frame count nothing).
        after_end = {robot for robot, frame in view.lost_at.items() if frame >= final.frame}
        # Lost once every robot was DONE (while the payload settled, or on the way to the last frame): noted only.
        after_complete = judging.lost_after_complete | (after_end if finished else set())
        summary["robots_lost"] = sorted(set(view.lost_at) - after_complete - after_end)
        summary["robots_lost_after_complete"] = sorted(after_complete)
        summary["robots_lost_after_end"] = sorted(after_end - after_complete)
        summary["final_modes"] = {str(i): statuses[i].mode for i in sorted(statuses)}
        summary["loss_reports"] = losses.reports
        summary["loss_detected_unix_s"] = {str(robot): losses.gone_unix[robot] for robot in sorted(view.lost_at)
                                           if robot in losses.gone_unix}
        summary["failed_grips"] = int(sum(getattr(s, "failed_grips", 0) for s in statuses.values()))
        summary["seed"] = self.profile.mission.seed
        summary["events_by_severity"] = {level: sum(1 for e in events if e[2] == level)
                                         for level in sorted({e[2] for e in events})}
        summary["payload_y_at_loss"] = judging.payload_at_loss
        summary["payload_lowest_y_after_loss"] = judging.lowest_after_loss
        summary["lockstep"] = {"plant": view.stats.get("plant"),
                               "robots": {who: stats for who, stats in sorted(view.stats.items()) if who != "plant"},
                               "departures": losses.departures, "returns": losses.returns,
                               "events": [e for e in view.lockstep_events if e["event"] != "team"]}
        summary["faults"] = [dataclasses.asdict(fault) for fault in self.profile.faults]
        summary.update(view.outages.summary())  # detection and hold latency, as in one process
        plant_stats = view.stats.get("plant") or {}
        summary["status_drops"] = plant_stats.get("status_drops")
        summary["slips"] = view.slips
        summary["lockstep_log_batches_dropped"] = self.intake.bad_logs.count
        summary["truths_missed"] = self.intake.truths_missed
        summary["lockstep_log_resend_requests"] = self.intake.resend_requests
        summary["lockstep_log_batches_twice"] = self.intake.batches.duplicates
        summary["bad_messages_not_judged"] = self.intake.bad_messages.count
        # A sample that failed in the ground's own callback is lost to the log: told apart from a loss on the bus.
        failed = [subscription for subscription in self.subscriptions if subscription.errors]
        summary["bus_callback_errors"] = sum(subscription.errors for subscription in failed)
        summary["bus_callback_last_error"] = repr(failed[-1].last_error) if failed else None
        return summary

    def _mavlink_summary(self) -> dict:
        report = self.mavlink_report
        report["robots"] = {str(v.robot): {"mode": v.mode, "counters": v.counters, "frames": sum(v.received.values())}
                            for v in self.console.console.views}
        report["frames_dropped_at_ground"] = dict(self.console.console.codec.dropped)
        if self.bridge is not None:
            self.bridge.close()
            report["bridge"] = dict(self.bridge.counts)
        return report

    def _print_summary(self, summary: dict) -> None:
        rows = [("payload final", f"[{summary['payload_final'][0]:.3f}, {summary['payload_final'][1]:.3f}]"),
                ("goal error (m)", f"{summary['goal_error_m']:.3f}"), ("hops", summary["hops"]),
                ("failed grips", summary["failed_grips"]), ("most released at once", summary["max_released_at_once"]),
                ("robots lost", robots_named(summary["robots_lost"])),
                ("sim time (s)", f"{summary['sim_time_s']:.1f}"), ("wall time (s)", f"{summary['wall_time_s']:.2f}"),
                ("end", summary["end"]), ("result", "SUCCESS" if summary["success"] else "FAILURE")]
        print(table(["", self.profile.mission.name + " (SIL)"], rows))
        print(f"wrote {self.out / 'summary.json'} and {self.out / 'run.mcap'} ({self.recorder.messages} messages)")
        sys.stdout.flush()


def run_ground_node(profile: Profile, config: BusConfig, out: Path, progress: bool = True,
                    mavlink_out: str | None = None, mavlink_unsigned_gcs: bool | None = None) -> int:
    stop = install_stop_handlers()
    try:
        signing_key = signing_key_for(profile, warn=lambda text: print(f"ground: {text}", file=sys.stderr,
                                                                       flush=True))
    except SigningKeyError as error:
        print(f"ground: {error}", file=sys.stderr)
        return 2
    began = time.monotonic()
    with Bus(config, announce=False) as bus:
        node = GroundNode(profile, bus, out, signing_key, stop, began, progress)
        node.unsigned_gcs = mavlink_unsigned_gcs
        return node.run(mavlink_out)
