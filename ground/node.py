"""The ground station process: starts the mission, watches every robot, records everything.

It waits until the plant and every robot are on the bus, records every sample into `run.mcap`,
sends `start`, and judges the mission from the plant's truth and the robots' status with the same
`MissionJudge` as the in-process run. A robot whose liveliness token disappears is reported at once
(with the wall-clock delay) and the mission ends in failure after the team has had time to hold.
At the end it sends `stop`, writes `summary.json` (the same fields as `simulate`) and exits 0 on
success, 1 on failure.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from craterhaul.bus import Bus, BusConfig, install_stop_handlers, payload_of, robot_role
from craterhaul.messages import Control, PlantTruth, RobotOutput, decode, encode
from craterhaul.mission import MissionJudge, summarise
from craterhaul.output import table, write_json
from craterhaul.profile import Profile
from fsw.mavlink.codec import MavlinkCodec
from ground.recorder import Recorder

STARTUP_TIMEOUT_S = 60.0
# After a robot is lost, how long (sim seconds) the rest of the team is watched holding before the end.
LOSS_WATCH_S = 5.0


@dataclass
class TeamView:
    """What the ground knows, updated by the main loop from the queued samples."""

    robots: int
    statuses: dict[int, object] = field(default_factory=dict)
    truth: PlantTruth | None = None
    truths: list[PlantTruth] = field(default_factory=list)
    events: list[tuple[float, int, str, str]] = field(default_factory=list)
    new_truth: threading.Event = field(default_factory=threading.Event)


def run_ground_node(profile: Profile, config: BusConfig, out: Path, progress: bool = True) -> int:
    stop = install_stop_handlers()
    team = profile.robots.count
    view = TeamView(team)
    inbox: deque[tuple[str, bytes, int]] = deque()
    recorder = Recorder(out / "run.mcap", f"craterhaul/{config.mission}", MavlinkCodec(255, 190))
    lost: dict[int, float] = {}
    lost_unix: dict[int, float] = {}
    began = time.monotonic()
    loss_reports: list[str] = []

    def on_sample(sample) -> None:
        # On a Zenoh thread: only queue the sample (a slow callback would back-pressure the
        # lockstep publishers); the main loop records and decodes.
        key = str(sample.key_expr)
        inbox.append((key, payload_of(sample), time.time_ns()))
        if key.endswith("/truth"):
            view.new_truth.set()

    def drain() -> None:
        while inbox:
            key, payload, received_ns = inbox.popleft()
            recorder.record(key, payload, received_ns)
            if "/command/" in key:
                output = decode(RobotOutput, payload)
                view.statuses[output.status.robot] = output.status
                for severity, text in output.events:
                    view.events.append((output.status.time_s, output.status.robot, severity, text))
            elif key.endswith("/truth"):
                truth = decode(PlantTruth, payload)
                view.truth = truth
                view.truths.append(truth)

    def on_presence(role: str, alive: bool) -> None:
        if not alive and role.startswith("robot/"):
            robot = int(role.split("/")[1])
            lost[robot] = time.monotonic()
            lost_unix[robot] = time.time()
            message = f"ground: LOST robot {robot} (liveliness gone) at wall {time.monotonic() - began:.2f} s"
            loss_reports.append(message)
            print(message, file=sys.stderr, flush=True)
            recorder.record_json("ground/event", "event", {"type": "object"},
                                 {"severity": "CRITICAL", "text": f"robot {robot} lost", "wall_s": time.time()})

    result = 1
    with Bus(config, announce=False) as bus:
        install_stop_handlers(bus)
        topics = bus.topics
        bus.subscribe_callback(topics.everything(), on_sample)
        presence = bus.presence(on_presence)
        bus.announce()
        roles = ["plant", *[robot_role(i) for i in range(team)]]
        if not presence.wait_for(roles, STARTUP_TIMEOUT_S):
            missing = sorted(set(roles) - presence.roles())
            print(f"ground: not on the bus after {STARTUP_TIMEOUT_S:g} s: {', '.join(missing)}", file=sys.stderr)
            recorder.close()
            return 1
        bus.wait_for_subscribers([topics.control()], timeout_s=5.0)
        bus.put(topics.control(), encode(Control(action="start")))
        judge = MissionJudge(profile, 1.0 / profile.simulation.fsw_rate_hz)
        last_print = 0.0
        loss_time_s: float | None = None
        final: PlantTruth | None = None
        payload_at_loss: float | None = None
        lowest_after_loss: float | None = None
        while not stop.is_set():
            if not view.new_truth.wait(timeout=0.2):
                if not presence.alive("plant"):
                    judge.reason = "plant lost"
                    break
                continue
            view.new_truth.clear()
            drain()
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
            judge.reason = judge.reason or "stopped"
        bus.put(topics.control(), encode(Control(action="stop", reason=judge.reason, success=False)))
        time.sleep(0.2)  # let the last samples arrive before the file is finished
        drain()
        statuses, events = view.statuses, view.events
        hops = sum(s.hops_done for s in statuses.values())
        if final is None:
            final = PlantTruth(0, 0.0, [], [], list(profile.payload.start), [0, 0, 0], [0, 0, 0], 0.0, [], [], [], [])
        summary = summarise(profile, final.payload_position, hops, judge.max_released, final.time_s,
                            time.monotonic() - began, judge.finished and not lost)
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
