"""The ground station process: starts the mission, watches every robot, records everything.

It waits until the plant and every robot are on the bus, records every sample into `run.mcap`,
sends `start`, and judges the mission from the plant's truth and the robots' status with the same
`MissionJudge` as the in-process run. A robot whose liveliness token disappears is reported at once
(with the wall-clock delay) and the mission ends in failure after the team has had time to hold.
At the end it sends `stop`, writes `summary.json` (the same fields as `simulate`) and exits 0 on
success, 1 on failure.

MAVLink (issue 5): it decodes every robot's telemetry through a `TeamConsole` (with the mission's
key when [mavlink] key_file names one). With [mavlink] upload_plan it plans the traverse before the
start, uploads each robot's landings as a mission and sends RUN_PLAN to every robot (plan.json
records the plan). With a bridge connection string (`--mavlink-out`, which `craterhaul sil`
passes on) it forwards telemetry to a standard ground station and its commands in.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from craterhaul.bus import (
    Bus,
    BusConfig,
    Presence,
    Topics,
    freeze_startup_objects,
    install_stop_handlers,
    payload_of,
    robot_role,
)
from craterhaul.mavlink.codec import MavlinkCodec, SigningKeyError, signing_key_for
from craterhaul.mavlink.interfaces import Command, Result
from craterhaul.messages import (
    NO_EVENTS_SUFFIX,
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
from craterhaul.output import FirstFew, table, write_json
from craterhaul.profile import Profile
from craterhaul.topics import COMMAND, LOCKSTEP_LOG, TRUTH, Topic
from ground.gcs import GROUND_COMPONENT, BusConsole, TeamConsole, plan_items, result_name
from ground.ground_client import UploadState
from ground.judge import MissionJudge, succeeded, summarise
from ground.recorder import Recorder, SceneGeometry

if TYPE_CHECKING:
    import zenoh

STARTUP_TIMEOUT_S = 60.0
# After a robot is lost, how long (sim seconds) the rest of the team is watched holding before the end.
LOSS_WATCH_S = 5.0
# Wall seconds without any truth from a plant that is still alive: the bus is broken, end the run.
# Far above a frame's worst case here (tens of ms with 14 processes on 2 cores).
PLANT_SILENCE_S = 15.0
PLAN_UPLOAD_TIMEOUT_S = 60.0


@dataclass
class TeamView:
    """What the ground knows, updated by the main loop from the queued samples."""

    robots: int
    statuses: dict[int, object] = field(default_factory=dict)
    truth: PlantTruth | None = None
    truths: list[PlantTruth] = field(default_factory=list)
    events: list[tuple[float, int, str, str]] = field(default_factory=list)
    new_truth: threading.Event = field(default_factory=threading.Event)


def upload_plan(profile: Profile, console: BusConsole, out: Path) -> dict:
    """Plan the traverse, upload each robot's landings, send RUN_PLAN to all; what happened, as JSON."""
    from ground.planner import plan_from_profile

    began = time.monotonic()
    try:
        _, plan = plan_from_profile(profile)
    except Exception as error:  # noqa: BLE001 - any planning failure ends the mission with its reason
        return {"ok": False, "error": f"planning failed: {error}"}
    planning_s = time.monotonic() - began
    landings = [[list(map(float, point)) for point in points] for points in plan.landings]
    hop_order = [[int(robot), int(index)] for robot, index in plan.hop_order]
    write_json(out / "plan.json", {"landings": landings, "hop_order": hop_order, "planner": plan.planner})
    missions = plan_items(landings, hop_order)
    uploads = console.upload(missions, PLAN_UPLOAD_TIMEOUT_S)
    report = {"ok": False, "hops": len(hop_order), "planning_s": round(planning_s, 3),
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


class Intake:
    """The samples the ground takes off the bus: queued on Zenoh's threads (`on_sample`), then recorded and
    read into the team's view by the main loop (`drain`). Which topic a key is comes from the table."""

    def __init__(self, topics: Topics, team: int, recorder: Recorder, view: TeamView, console: BusConsole) -> None:
        self.inbox: deque[tuple[str, bytes, int]] = deque()
        self.recorder, self.view, self.console = recorder, view, console
        self.index = topics.index
        self.log_key = topics.lockstep_log()
        self.answer_robots = topics.answer_robots(team)
        self.bad_logs = FirstFew("ground", shown=1)  # lockstep log batches that are not our plant's
        self.bad_messages = FirstFew("ground")  # answers and truths it would judge by that are no such message

    def on_sample(self, sample: zenoh.Sample) -> None:
        # On a Zenoh thread: only queue the sample (a slow callback would back-pressure the
        # publishers); the main loop records and decodes.
        key = str(sample.key_expr)
        payload = payload_of(sample)
        self.inbox.append((key, payload, time.time_ns()))
        if key == self.log_key:
            self.view.new_truth.set()  # the plant's lockstep log: truths, and the robots' answers
        else:
            self.console.feed(key, payload)

    def drain(self) -> None:
        inbox, topic_of = self.inbox, self.index.topic_of
        while inbox:
            key, payload, received_ns = inbox.popleft()
            topic = topic_of(key)
            if topic is LOCKSTEP_LOG:
                self._take_batch(payload)
            else:
                self._take(key, topic, payload, received_ns)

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

    def _take_truth(self, key: str, payload: bytes, log_time_ns: int) -> None:
        try:
            truth = decode(PlantTruth, payload)
        except MessageError as error:
            self.recorder.record(key, payload, log_time_ns)
            self._bad_message(key, error)
            return
        self.recorder.record(key, payload, log_time_ns, sim_time_s=truth.time_s)
        self.view.truth = truth
        self.view.truths.append(truth)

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
        self.view.statuses[output.status.robot] = output.status
        for severity, text in output.events:
            self.view.events.append((output.status.time_s, output.status.robot, severity, text))
        return True

    def _take_batch(self, payload: bytes) -> None:
        try:
            records = unpack_records(payload)
        except ValueError as error:  # not our plant's: say so once, keep the run
            self.bad_logs.report(f"{error}; batch dropped")
            return
        # Of a batch's answers only the events and each robot's last status matter here (the judge looks
        # at the statuses once the batch is in): decode those answers with events, and of the ones
        # without, each robot's newest valid one (since its last valid answer read).
        unread: dict[str, list[bytes]] = {}
        topic_of, record = self.index.topic_of, self.recorder.record
        for key, record_payload, log_time_ns in records:
            topic = topic_of(key)
            if topic is not COMMAND:
                self._take(key, topic, record_payload, log_time_ns)
                continue
            record(key, record_payload, log_time_ns)
            if record_payload.endswith(NO_EVENTS_SUFFIX):
                unread.setdefault(key, []).append(record_payload)
            elif self._take_answer(key, record_payload):
                unread.pop(key, None)
        for key, payloads in unread.items():
            for record_payload in reversed(payloads):
                if self._take_answer(key, record_payload):
                    break


class LossWatch:
    """Robots whose liveliness token went before the end: when, and the lines that said so."""

    def __init__(self, recorder: Recorder, stop: threading.Event, began: float) -> None:
        self.recorder, self.stop, self.began = recorder, stop, began
        self.lost: dict[int, float] = {}
        self.lost_unix: dict[int, float] = {}
        self.reports: list[str] = []
        self.stop_sent = threading.Event()

    def on_presence(self, role: str, alive: bool) -> None:
        # After our stop the robots leave as told, and after a Ctrl-C or SIGTERM they leave with us: no loss.
        if not alive and role.startswith("robot/") and not self.stop_sent.is_set() and not self.stop.is_set():
            robot = int(role.split("/")[1])
            self.lost[robot] = time.monotonic()
            self.lost_unix[robot] = time.time()
            message = f"ground: LOST robot {robot} (liveliness gone) at wall {time.monotonic() - self.began:.2f} s"
            self.reports.append(message)
            print(message, file=sys.stderr, flush=True)
            self.recorder.record_json("ground/event", "event", {"type": "object"},
                                      {"severity": "CRITICAL", "text": f"robot {robot} lost", "wall_s": time.time()})


class Judging:
    """The mission judged truth by truth with the same `MissionJudge` as in process, and what a loss does:
    the survivors are watched holding for `LOSS_WATCH_S` of sim time, then the mission ends."""

    def __init__(self, profile: Profile) -> None:
        self.team = profile.robots.count
        self.judge = MissionJudge(profile, 1.0 / profile.simulation.fsw_rate_hz)
        self.final: PlantTruth | None = None
        self.loss_time_s: float | None = None
        self.payload_at_loss: float | None = None
        self.lowest_after_loss: float | None = None

    def observe(self, truths: list[PlantTruth], statuses: dict[int, RobotStatus], lost: dict[int, float]) -> None:
        for truth in truths:
            modes = [statuses[i].mode for i in sorted(statuses) if i not in lost]
            speed = float(np.hypot(*truth.payload_velocity[:2]))
            released = sum(1 for i, held in enumerate(truth.hold) if not held and i not in lost)
            if lost and self.loss_time_s is None:
                self.loss_time_s, self.payload_at_loss = truth.time_s, truth.payload_position[1]
            if self.loss_time_s is not None:
                y = truth.payload_position[1]
                self.lowest_after_loss = y if self.lowest_after_loss is None else min(self.lowest_after_loss, y)
            watched = self.loss_time_s is not None and truth.time_s - self.loss_time_s >= LOSS_WATCH_S
            if self.judge.observe(truth.time_s, speed, released, modes if len(modes) == self.team else [],
                                  len(lost) if watched else 0):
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
        self.recorder = Recorder(out / "run.mcap", bus.topics.root, MavlinkCodec(255, 190),
                                 scene=SceneGeometry.from_profile(profile))
        install_stop_handlers(bus)
        self.signing_key = signing_key
        self.console = BusConsole(bus, TeamConsole(self.team, signing_key, system_id=profile.mavlink.ground_system_id,
                                                   component_id=GROUND_COMPONENT), subscribe=False)
        self.view = TeamView(self.team)
        self.intake = Intake(bus.topics, self.team, self.recorder, self.view, self.console)
        # The lockstep's own traffic comes in the plant's log.
        self.subscriptions = [bus.subscribe_callback(key, self.intake.on_sample) for key in bus.topics.recorded()]
        self.losses = LossWatch(self.recorder, stop, began)
        self.judging = Judging(profile)
        self.bridge = None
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
                                        self.profile.mavlink.ground_system_id)
        except Exception as error:  # noqa: BLE001 - a bad connection string: one line, no mission
            print(f"ground: --mavlink-out {mavlink_out}: {error}", file=sys.stderr)
            return False
        print(f"ground: MAVLink bridge on {mavlink_out}", file=sys.stderr, flush=True)
        return True

    def _wait_for_team(self) -> int | None:
        """None once the plant and every robot are on the bus; else the exit code, the log finished."""
        roles = ["plant", *[robot_role(i) for i in range(self.team)]]
        if self.presence.wait_for(roles, STARTUP_TIMEOUT_S):
            return None
        self.recorder.close()
        if self.bus.stop_requested:  # SIGINT or SIGTERM before the team was up: a finished, empty log
            write_json(self.out / "summary.json", {"success": False, "end": "interrupted before the start"})
            return 1
        missing = sorted(set(roles) - self.presence.roles())
        print(f"ground: not on the bus after {STARTUP_TIMEOUT_S:g} s: {', '.join(missing)}", file=sys.stderr)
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
                print(f"ground: {report.get('error')}", file=sys.stderr, flush=True)
                bus.put(topics.control(), encode(Control(action="stop", reason="plan upload failed", success=False)))
                self.recorder.close()
                write_json(self.out / "summary.json", {"success": False, "end": "plan upload failed",
                                                       "mavlink": self.mavlink_report})
                return 1
            print(f"ground: plan of {report['hops']} hops uploaded and running", file=sys.stderr, flush=True)
        bus.put(topics.control(), encode(Control(action="start")))
        return None

    def _watch(self) -> None:
        """Judge the truths as they come until the mission is over, the plant is gone, or a stop."""
        view, judging = self.view, self.judging
        last_print = 0.0
        freeze_startup_objects()
        last_truth_at = time.monotonic()
        while not self.stop.is_set():
            woken = view.new_truth.wait(timeout=0.2)
            view.new_truth.clear()
            self.intake.drain()  # whatever came, woken or not: silence is judged by the truths taken, not by wake-ups
            if not view.truths:
                if self._plant_gone(last_truth_at):
                    break
                if not woken:
                    continue
            else:
                last_truth_at = time.monotonic()
            self.console.pump()  # the robots' telemetry and anything the console owes them
            truths, view.truths = view.truths, []
            judging.observe(truths, view.statuses, self.losses.lost)
            if judging.judge.over:
                break
            if self.progress and time.monotonic() - last_print > 1.0 and view.truth is not None:
                last_print = time.monotonic()
                self._print_progress()

    def _plant_gone(self, last_truth_at: float) -> bool:
        """Whether the plant left, or is alive and sent nothing for `PLANT_SILENCE_S` (the reason is judged)."""
        judge = self.judging.judge
        if not self.presence.alive("plant"):
            judge.reason = "plant lost"
            return True
        if time.monotonic() - last_truth_at <= PLANT_SILENCE_S:
            return False
        judge.reason = f"no frames from the plant for {PLANT_SILENCE_S:g} s"
        subscriptions = self.subscriptions
        failed = [s for s in subscriptions if s.errors]
        print(f"ground: {judge.reason} (it is alive: the bus links are broken; "
              f"{sum(s.received for s in subscriptions)} samples came in all, "
              f"{sum(s.errors for s in failed)} failed in their callback"
              + (f", the last with {failed[-1].last_error!r}" if failed else "") + ")",
              file=sys.stderr, flush=True)
        return True

    def _print_progress(self) -> None:
        statuses = self.view.statuses
        hops = sum(s.hops_done for s in statuses.values())
        R = self.view.truth.payload_position
        print(f"  t = {self.view.truth.time_s:7.1f} s   hops {hops:3d}   payload [{R[0]:.2f}, {R[1]:.2f}]   "
              f"modes {' '.join(statuses[i].mode for i in sorted(statuses))}", file=sys.stderr, flush=True)

    def _finish(self) -> int:
        """Send the team its stop, finish run.mcap, write summary.json and print it; the exit code."""
        judge, final = self.judging.judge, self.judging.final
        if not judge.over:
            final = self.view.truth
            judge.reason = judge.reason or "interrupted (SIGINT or SIGTERM)"
        self.losses.stop_sent.set()
        finished = judge.finished and not self.losses.lost
        success = final is not None and succeeded(self.profile, final.payload_position, judge.max_released, finished)
        self.bus.put(self.bus.topics.control(), encode(Control(action="stop", reason=judge.reason, success=success)))
        time.sleep(0.2)  # let the last samples arrive before the file is finished
        self.intake.drain()
        summary = self._summary(final if final is not None else resting_truth(self.profile), finished)
        self.console.pump()
        summary["mavlink"] = self._mavlink_summary()
        self.recorder.record_json("ground/summary", "summary", {"type": "object"}, summary)
        self.recorder.close()
        write_json(self.out / "summary.json", summary)
        self._print_summary(summary)
        return 0 if summary["success"] else 1

    def _summary(self, final: PlantTruth, finished: bool) -> dict:
        """summary.json: `simulate`'s fields, and what only a run over the bus has (losses, bad messages)."""
        judge, judging, losses = self.judging.judge, self.judging, self.losses
        statuses, events = self.view.statuses, self.view.events
        hops = sum(s.hops_done for s in statuses.values())
        summary = summarise(self.profile, final.payload_position, hops, judge.max_released, final.time_s,
                            time.monotonic() - self.began, finished)
        summary["end"] = judge.reason
        summary["robots_lost"] = sorted(losses.lost)
        summary["final_modes"] = {str(i): statuses[i].mode for i in sorted(statuses)}
        summary["loss_reports"] = losses.reports
        summary["loss_detected_unix_s"] = {str(robot): t for robot, t in losses.lost_unix.items()}
        summary["failed_grips"] = int(sum(getattr(s, "failed_grips", 0) for s in statuses.values()))
        summary["seed"] = self.profile.mission.seed
        summary["events_by_severity"] = {level: sum(1 for e in events if e[2] == level)
                                         for level in sorted({e[2] for e in events})}
        summary["payload_y_at_loss"] = judging.payload_at_loss
        summary["payload_lowest_y_after_loss"] = judging.lowest_after_loss
        summary["lockstep_log_batches_dropped"] = self.intake.bad_logs.count
        summary["bad_messages_not_judged"] = self.intake.bad_messages.count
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
                ("robots lost", ", ".join(map(str, summary["robots_lost"])) or "none"),
                ("sim time (s)", f"{summary['sim_time_s']:.1f}"), ("wall time (s)", f"{summary['wall_time_s']:.2f}"),
                ("end", summary["end"]), ("result", "SUCCESS" if summary["success"] else "FAILURE")]
        print(table(["", self.profile.mission.name + " (SIL)"], rows))
        print(f"wrote {self.out / 'summary.json'} and {self.out / 'run.mcap'} ({self.recorder.messages} messages)")
        sys.stdout.flush()


def run_ground_node(profile: Profile, config: BusConfig, out: Path, progress: bool = True,
                    mavlink_out: str | None = None) -> int:
    stop = install_stop_handlers()
    try:
        signing_key = signing_key_for(profile, warn=lambda text: print(f"ground: {text}", file=sys.stderr,
                                                                       flush=True))
    except SigningKeyError as error:
        print(f"ground: {error}", file=sys.stderr)
        return 2
    began = time.monotonic()
    with Bus(config, announce=False) as bus:
        return GroundNode(profile, bus, out, signing_key, stop, began, progress).run(mavlink_out)
