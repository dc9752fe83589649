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

import numpy as np

from craterhaul.bus import Bus, BusConfig, Topics, freeze_startup_objects, install_stop_handlers, payload_of, robot_role
from craterhaul.mavlink.codec import MavlinkCodec, SigningKeyError, signing_key_for
from craterhaul.mavlink.interfaces import Command, Result
from craterhaul.messages import (
    NO_EVENTS_SUFFIX,
    Control,
    MessageError,
    PlantTruth,
    RobotOutput,
    answer_problem,
    decode,
    encode,
    unpack_records,
)
from craterhaul.output import FirstFew, table, write_json
from craterhaul.profile import Profile
from ground.gcs import GROUND_COMPONENT, BusConsole, TeamConsole, plan_items, result_name
from ground.ground_client import UploadState
from ground.judge import MissionJudge, succeeded, summarise
from ground.recorder import Recorder, SceneGeometry

STARTUP_TIMEOUT_S = 60.0
# After a robot is lost, how long (sim seconds) the rest of the team is watched holding before the end.
LOSS_WATCH_S = 5.0
# Wall seconds without any truth from a plant that is still alive: the bus is broken, end the run.
# Far above a frame's worst case here (tens of ms with 14 processes on 2 cores).
PLANT_SILENCE_S = 15.0
PLAN_UPLOAD_TIMEOUT_S = 60.0
# The bridge's connection string, from `craterhaul sil --mavlink-out` (the ground command has no flag).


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


def run_ground_node(profile: Profile, config: BusConfig, out: Path, progress: bool = True,
                    mavlink_out: str | None = None) -> int:
    stop = install_stop_handlers()
    try:
        signing_key = signing_key_for(profile, warn=lambda text: print(f"ground: {text}", file=sys.stderr,
                                                                       flush=True))
    except SigningKeyError as error:
        print(f"ground: {error}", file=sys.stderr)
        return 2
    team = profile.robots.count
    view = TeamView(team)
    inbox: deque[tuple[str, bytes, int]] = deque()
    lost: dict[int, float] = {}
    lost_unix: dict[int, float] = {}
    began = time.monotonic()
    loss_reports: list[str] = []

    mission_topics = Topics(config.mission)
    log_key = mission_topics.lockstep_log()
    answer_robots = mission_topics.answer_robots(team)
    bad_logs = FirstFew("ground", shown=1)  # lockstep log batches that are not our plant's
    bad_messages = FirstFew("ground")  # answers and truths it would judge by that are no such message

    def on_sample(sample) -> None:
        # On a Zenoh thread: only queue the sample (a slow callback would back-pressure the
        # publishers); the main loop records and decodes.
        key = str(sample.key_expr)
        payload = payload_of(sample)
        inbox.append((key, payload, time.time_ns()))
        if key == log_key:
            view.new_truth.set()  # the plant's lockstep log: truths, and the robots' answers
        elif console is not None:
            console.feed(key, payload)

    def bad_message(key: str, error: MessageError | str) -> None:
        # Recorded as it came (the log shows what was on the bus), left out of the judging.
        bad_messages.report(f"{key}: {error}; not judged")

    def take(key: str, payload: bytes, log_time_ns: int) -> None:
        if key.endswith("/truth"):
            try:
                truth = decode(PlantTruth, payload)
            except MessageError as error:
                recorder.record(key, payload, log_time_ns)
                bad_message(key, error)
                return
            recorder.record(key, payload, log_time_ns, sim_time_s=truth.time_s)
            view.truth = truth
            view.truths.append(truth)
            return
        recorder.record(key, payload, log_time_ns)
        if "/command/" in key:
            take_answer(key, payload)

    def take_answer(key: str, payload: bytes) -> bool:
        """Judge by one answer; False if it was not a valid answer of the robot whose key it came on."""
        try:
            output = decode(RobotOutput, payload)
        except MessageError as error:
            bad_message(key, error)
            return False
        if (problem := answer_problem(output, answer_robots.get(key))) is not None:  # the plant dropped it too
            bad_message(key, problem)
            return False
        view.statuses[output.status.robot] = output.status
        for severity, text in output.events:
            view.events.append((output.status.time_s, output.status.robot, severity, text))
        return True

    def drain() -> None:
        while inbox:
            key, payload, received_ns = inbox.popleft()
            if key != log_key:
                take(key, payload, received_ns)
                continue
            try:
                records = unpack_records(payload)
            except ValueError as error:  # not our plant's: say so once, keep the run
                bad_logs.report(f"{error}; batch dropped")
                continue
            # Of a batch's answers only the events and each robot's last status matter here (the judge
            # looks at the statuses once the batch is in): decode those answers with events, and of the
            # ones without, each robot's newest valid one (since its last valid answer read).
            unread: dict[str, list[bytes]] = {}
            for record_key, record_payload, log_time_ns in records:
                if "/command/" not in record_key:
                    take(record_key, record_payload, log_time_ns)
                    continue
                recorder.record(record_key, record_payload, log_time_ns)
                if record_payload.endswith(NO_EVENTS_SUFFIX):
                    unread.setdefault(record_key, []).append(record_payload)
                elif take_answer(record_key, record_payload):
                    unread.pop(record_key, None)
            for record_key, payloads in unread.items():
                for record_payload in reversed(payloads):
                    if take_answer(record_key, record_payload):
                        break

    stop_sent = threading.Event()

    def on_presence(role: str, alive: bool) -> None:
        # After our stop the robots leave as told, and after a Ctrl-C or SIGTERM they leave with us: no loss.
        if not alive and role.startswith("robot/") and not stop_sent.is_set() and not stop.is_set():
            robot = int(role.split("/")[1])
            lost[robot] = time.monotonic()
            lost_unix[robot] = time.time()
            message = f"ground: LOST robot {robot} (liveliness gone) at wall {time.monotonic() - began:.2f} s"
            loss_reports.append(message)
            print(message, file=sys.stderr, flush=True)
            recorder.record_json("ground/event", "event", {"type": "object"},
                                 {"severity": "CRITICAL", "text": f"robot {robot} lost", "wall_s": time.time()})

    result = 1
    console: BusConsole | None = None
    bridge = None
    mavlink_report: dict = {"signed": signing_key is not None}
    with Bus(config, announce=False) as bus:
        # Opened once the bus is: a bus that will not open must not replace the last run's log.
        recorder = Recorder(out / "run.mcap", f"craterhaul/{config.mission}", MavlinkCodec(255, 190),
                            scene=SceneGeometry.from_profile(profile))
        install_stop_handlers(bus)
        topics = bus.topics
        console = BusConsole(bus, TeamConsole(team, signing_key, system_id=profile.mavlink.ground_system_id,
                                              component_id=GROUND_COMPONENT), subscribe=False)
        # The lockstep's own traffic comes in the plant's log.
        subscriptions = [bus.subscribe_callback(key, on_sample) for key in topics.recorded()]
        if mavlink_out:
            from ground.bridge import MavlinkBridge

            try:
                bridge = MavlinkBridge(bus, mavlink_out, team, signing_key, profile.mavlink.ground_system_id)
            except Exception as error:  # noqa: BLE001 - a bad connection string: one line, no mission
                print(f"ground: --mavlink-out {mavlink_out}: {error}", file=sys.stderr)
                recorder.close()
                return 2
            print(f"ground: MAVLink bridge on {mavlink_out}", file=sys.stderr, flush=True)
        presence = bus.presence(on_presence)
        bus.announce()
        roles = ["plant", *[robot_role(i) for i in range(team)]]
        if not presence.wait_for(roles, STARTUP_TIMEOUT_S):
            if bus.stop_requested:  # SIGINT or SIGTERM before the team was up: a finished, empty log
                recorder.close()
                write_json(out / "summary.json", {"success": False, "end": "interrupted before the start"})
                return 1
            missing = sorted(set(roles) - presence.roles())
            print(f"ground: not on the bus after {STARTUP_TIMEOUT_S:g} s: {', '.join(missing)}", file=sys.stderr)
            recorder.close()
            return 1
        bus.wait_for_subscribers([topics.control()], timeout_s=5.0)
        if profile.mavlink.upload_plan:
            bus.wait_for_subscribers([topics.mavlink_up(i) for i in range(team)], timeout_s=5.0)
            report = upload_plan(profile, console, out)
            mavlink_report["plan_upload"] = report
            if not report["ok"]:
                print(f"ground: {report.get('error')}", file=sys.stderr, flush=True)
                bus.put(topics.control(), encode(Control(action="stop", reason="plan upload failed",
                                                         success=False)))
                recorder.close()
                write_json(out / "summary.json", {"success": False, "end": "plan upload failed",
                                                  "mavlink": mavlink_report})
                return 1
            print(f"ground: plan of {report['hops']} hops uploaded and running", file=sys.stderr, flush=True)
        bus.put(topics.control(), encode(Control(action="start")))
        judge = MissionJudge(profile, 1.0 / profile.simulation.fsw_rate_hz)
        last_print = 0.0
        loss_time_s: float | None = None
        final: PlantTruth | None = None
        payload_at_loss: float | None = None
        lowest_after_loss: float | None = None
        freeze_startup_objects()
        last_truth_at = time.monotonic()
        while not stop.is_set():
            woken = view.new_truth.wait(timeout=0.2)
            view.new_truth.clear()
            drain()  # whatever came, woken or not: silence is judged by the truths taken, not by wake-ups
            if not view.truths:
                if not presence.alive("plant"):
                    judge.reason = "plant lost"
                    break
                if time.monotonic() - last_truth_at > PLANT_SILENCE_S:
                    judge.reason = f"no frames from the plant for {PLANT_SILENCE_S:g} s"
                    failed = [s for s in subscriptions if s.errors]
                    print(f"ground: {judge.reason} (it is alive: the bus links are broken; "
                          f"{sum(s.received for s in subscriptions)} samples came in all, "
                          f"{sum(s.errors for s in failed)} failed in their callback"
                          + (f", the last with {failed[-1].last_error!r}" if failed else "") + ")",
                          file=sys.stderr, flush=True)
                    break
                if not woken:
                    continue
            else:
                last_truth_at = time.monotonic()
            console.pump()  # the robots' telemetry and anything the console owes them
            truths, view.truths = view.truths, []
            statuses = view.statuses
            for truth in truths:
                modes = [statuses[i].mode for i in sorted(statuses) if i not in lost]
                speed = float(np.hypot(*truth.payload_velocity[:2]))
                released = sum(1 for i, held in enumerate(truth.hold) if not held and i not in lost)
                if lost and loss_time_s is None:
                    loss_time_s, payload_at_loss = truth.time_s, truth.payload_position[1]
                if loss_time_s is not None:
                    y = truth.payload_position[1]
                    lowest_after_loss = y if lowest_after_loss is None else min(lowest_after_loss, y)
                # A loss ends the mission, after the survivors were watched holding for a while.
                losses = len(lost) if loss_time_s is not None and truth.time_s - loss_time_s >= LOSS_WATCH_S else 0
                if judge.observe(truth.time_s, speed, released, modes if len(modes) == team else [], losses):
                    final = truth
                    break
            if judge.over:
                break
            if progress and time.monotonic() - last_print > 1.0 and view.truth is not None:
                last_print = time.monotonic()
                hops = sum(s.hops_done for s in statuses.values())
                R = view.truth.payload_position
                print(f"  t = {view.truth.time_s:7.1f} s   hops {hops:3d}   payload [{R[0]:.2f}, {R[1]:.2f}]   "
                      f"modes {' '.join(statuses[i].mode for i in sorted(statuses))}", file=sys.stderr, flush=True)
        if not judge.over:
            final = view.truth
            judge.reason = judge.reason or "interrupted (SIGINT or SIGTERM)"
        stop_sent.set()
        finished = judge.finished and not lost
        success = final is not None and succeeded(profile, final.payload_position, judge.max_released, finished)
        bus.put(topics.control(), encode(Control(action="stop", reason=judge.reason, success=success)))
        time.sleep(0.2)  # let the last samples arrive before the file is finished
        drain()
        statuses, events = view.statuses, view.events
        hops = sum(s.hops_done for s in statuses.values())
        if final is None:
            final = PlantTruth(frame=0, time_s=0.0, robot_positions=[], robot_velocities=[],
                               payload_position=list(profile.payload.start), payload_velocity=[0.0, 0.0, 0.0],
                               payload_phi=0.0, hold=[], tensions_n=[], grip_loads_n=[], capacities_n=[])
        summary = summarise(profile, final.payload_position, hops, judge.max_released, final.time_s,
                            time.monotonic() - began, finished)
        summary["end"] = judge.reason
        summary["robots_lost"] = sorted(lost)
        summary["final_modes"] = {str(i): statuses[i].mode for i in sorted(statuses)}
        summary["loss_reports"] = loss_reports
        summary["loss_detected_unix_s"] = {str(robot): t for robot, t in lost_unix.items()}
        summary["failed_grips"] = int(sum(getattr(s, "failed_grips", 0) for s in statuses.values()))
        summary["seed"] = profile.mission.seed
        summary["events_by_severity"] = {level: sum(1 for e in events if e[2] == level)
                                         for level in sorted({e[2] for e in events})}
        summary["payload_y_at_loss"] = payload_at_loss
        summary["payload_lowest_y_after_loss"] = lowest_after_loss
        summary["lockstep_log_batches_dropped"] = bad_logs.count
        summary["bad_messages_not_judged"] = bad_messages.count
        console.pump()
        mavlink_report["robots"] = {str(v.robot): {"mode": v.mode, "counters": v.counters,
                                                   "frames": sum(v.received.values())}
                                    for v in console.console.views}
        mavlink_report["frames_dropped_at_ground"] = dict(console.console.codec.dropped)
        if bridge is not None:
            bridge.close()
            mavlink_report["bridge"] = dict(bridge.counts)
        summary["mavlink"] = mavlink_report
        recorder.record_json("ground/summary", "summary", {"type": "object"}, summary)
        recorder.close()
        write_json(out / "summary.json", summary)
        result = 0 if summary["success"] else 1
        rows = [("payload final", f"[{summary['payload_final'][0]:.3f}, {summary['payload_final'][1]:.3f}]"),
                ("goal error (m)", f"{summary['goal_error_m']:.3f}"), ("hops", summary["hops"]),
                ("failed grips", summary["failed_grips"]), ("most released at once", summary["max_released_at_once"]),
                ("robots lost", ", ".join(map(str, summary["robots_lost"])) or "none"),
                ("sim time (s)", f"{summary['sim_time_s']:.1f}"), ("wall time (s)", f"{summary['wall_time_s']:.2f}"),
                ("end", summary["end"]), ("result", "SUCCESS" if summary["success"] else "FAILURE")]
        print(table(["", profile.mission.name + " (SIL)"], rows))
        print(f"wrote {out / 'summary.json'} and {out / 'run.mcap'} ({recorder.messages} messages)")
        sys.stdout.flush()
    return result
