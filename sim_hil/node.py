"""The plant process: the pure `Plant` wrapped in a Zenoh node that steps the world in lockstep.

Per frame k the plant sends every live robot its `RobotInput` (sensors of frame k and the peers'
status from the answers it last applied) and the `PlantTruth`, then waits until every live robot has
answered the frame that is due, and steps with those answers: frame k itself, or with a command delay
of L frames frame k-L, so that L + 1 frames are in flight (`sim_hil.lockstep`).
An answer for an older frame is a repeat and is counted and dropped; a robot that stays silent gets
its frame again (counted as lost), and one whose liveliness token is gone leaves the team: its
thrusters stop and its spines stay as they are. `--realtime` paces frames to the wall clock.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from craterhaul.bus import (
    Bus,
    BusConfig,
    control_actions,
    freeze_startup_objects,
    install_stop_handlers,
    payload_of,
    robot_role,
    stop_received,
)
from craterhaul.messages import (
    MessageError,
    RobotInput,
    RobotOutput,
    RobotStatus,
    answer_problem,
    decode,
    encode,
    pack_records,
)
from craterhaul.output import FirstFew
from craterhaul.profile import Profile
from sim_hil.lockstep import due_frame, idle_command
from sim_hil.plant import Plant

# How long the plant waits for a robot's answer before sending its frame again. The bus is lossless
# (BLOCK congestion control), so this only fires for a frame lost with a link; keep it long enough that
# a robot starved of CPU on a loaded machine is not mistaken for a lost frame.
RESEND_AFTER_S = 2.0
START_TIMEOUT_S = 60.0
# The lockstep log goes to the recorder every this many frames, or sooner once this much wall time has
# passed (a paced run), so a killed run loses at most a fraction of a second of it.
LOG_EVERY_FRAMES = 10
LOG_EVERY_S = 0.05


@dataclass
class LockstepCounters:
    frames: int = 0
    repeated_replies: int = 0
    lost_frames: int = 0
    robots_lost: int = 0       # robots out of the team at the end
    departures: int = 0        # times a robot left the team (one that came back counts too)


@dataclass
class FrameInFlight:
    """A frame sent and not yet applied: what each robot was sent (kept for a resend), when, and the
    answers so far."""

    payloads: dict[int, bytes]
    sent_at: float
    answers: dict[int, RobotOutput] = field(default_factory=dict)


class LockstepLog:
    """The plant's copy of the lockstep traffic (every sensor frame sent, answer received and truth), for
    the recorder, in batches on `Topics.lockstep_log`: the recorder then wakes once a batch instead of
    for every message, and no lockstep put has to reach a second process."""

    def __init__(self, bus: Bus) -> None:
        self._bus, self._key = bus, bus.topics.lockstep_log()
        self._records: list[tuple[str, bytes, int]] = []
        self._frames = 0
        self._sent_at = time.monotonic()

    def add(self, key: str, payload: bytes) -> None:
        self._records.append((key, payload, time.time_ns()))

    def frame_done(self) -> None:
        self._frames += 1
        if self._frames >= LOG_EVERY_FRAMES or time.monotonic() - self._sent_at >= LOG_EVERY_S:
            self.flush()

    def flush(self) -> None:
        if self._records:
            self._bus.put(self._key, pack_records(self._records))
            self._records = []
        self._frames, self._sent_at = 0, time.monotonic()


def run_plant_node(profile: Profile, config: BusConfig, realtime: bool = False) -> int:
    stop = install_stop_handlers()
    plant = Plant(profile)
    team = profile.robots.count
    roles = [robot_role(i) for i in range(team)]
    counters = LockstepCounters()
    with Bus(config, announce=False) as bus:
        install_stop_handlers(bus)
        topics = bus.topics
        presence = bus.presence()
        replies = bus.subscribe(topics.command("*"))
        answer_robots = topics.answer_robots(team)
        control = bus.subscribe(topics.control())
        bus.announce()
        # Wait for the ground's start (it sends it once every robot and the recorder are up).
        began = time.monotonic()
        while not stop.is_set():
            actions = control_actions(control, wait_s=0.2)
            if "start" in actions:
                if "stop" in actions[actions.index("start"):]:  # a stop right behind it: honour it
                    stop.set()
                break
            if time.monotonic() - began > START_TIMEOUT_S:
                print("plant: no start from the ground station", file=sys.stderr)
                return 1
        # The ground starts us once it sees the whole team; our own view may lag by a few ms.
        presence.wait_for([robot_role(i) for i in range(team)], timeout_s=10.0)
        members = [i for i in range(team) if presence.alive(robot_role(i))]
        if len(members) < team:
            print(f"plant: starting without robots {sorted(set(range(team)) - set(members))}", file=sys.stderr)
        statuses: dict[int, RobotStatus] = {}
        frames = plant.sense_initial()
        sensor_keys = [topics.sensor(i) for i in range(team)]
        truth_key = topics.truth()
        delay = profile.simulation.command_delay_frames
        in_flight: dict[int, FrameInFlight] = {}  # with a command delay of L frames, L + 1 of them
        log = LockstepLog(bus)

        bad_answers = FirstFew("plant")  # answers that were no RobotOutput, or not their key's robot's

        def put_truth() -> None:
            truth = encode(plant.truth())
            log.add(truth_key, truth)
            if bus.has_subscribers(truth_key):  # a live monitor (the recorder reads the log)
                bus.put(truth_key, truth)

        def publish() -> None:
            payloads = {}
            for i in members:
                peers = [statuses[j] for j in members if j != i and j in statuses]
                payloads[i] = encode(RobotInput(sensors=frames[i], peers=peers))
                bus.put(sensor_keys[i], payloads[i])
                log.add(sensor_keys[i], payloads[i])
            in_flight[plant.frame] = FrameInFlight(payloads, time.perf_counter())
            # The truth is logged while the robots think: it is off the lockstep's critical path.
            put_truth()
            log.frame_done()

        wall_start = time.monotonic()
        loop_began = time.perf_counter()
        round_trips: list[float] = []
        idle = [idle_command(i) for i in range(team)]
        freeze_startup_objects()
        time_limit_s = profile.mission.time_limit_s
        last_step_at = loop_began
        while not stop.is_set() and not bus.stop_requested:
            if plant.time_s >= time_limit_s + plant.frame_period:
                # The ground ends the mission at its time limit; a ground behind on a loaded machine
                # must not let the world run on past it: hold here until its stop comes.
                log.flush()
                if stop_received(control, wait_s=0.1):
                    stop.set()
                continue
            if plant.frame not in in_flight:
                # Who is alive now: a robot whose token comes back (a link that re-formed) is stepped again.
                alive_now = presence.alive_now
                now_members = [i for i in range(team) if roles[i] in alive_now]
                counters.departures += len(set(members) - set(now_members))
                members = now_members
                counters.robots_lost = team - len(members)
                publish()
            due = due_frame(plant.frame, delay)
            answers: dict[int, RobotOutput] = {}
            if due >= 0:
                answers = in_flight[due].answers
                # The robots this frame went to and that are still alive (a robot lost mid-frame drops out).
                expected = set(in_flight[due].payloads)
                waiting_since = time.monotonic()
                while not stop.is_set() and expected - set(answers):
                    sample = replies.recv(timeout_s=0.05)
                    if sample is None:
                        expected = {i for i in expected if presence.alive(robot_role(i))}
                        if time.monotonic() - waiting_since > RESEND_AFTER_S:
                            for i in expected - set(answers):  # every frame in flight it has not answered
                                for sent in in_flight.values():
                                    if i in sent.payloads and i not in sent.answers:
                                        bus.put(sensor_keys[i], sent.payloads[i])
                                        log.add(sensor_keys[i], sent.payloads[i])
                                        counters.lost_frames += 1
                            waiting_since = time.monotonic()
                        continue
                    payload = payload_of(sample)
                    key = str(sample.key_expr)
                    log.add(key, payload)  # recorded as it came, malformed or not
                    try:
                        output = decode(RobotOutput, payload)
                    except MessageError as error:
                        bad_answers.report(f"{key}: {error}; dropped")
                        continue
                    if (problem := answer_problem(output, answer_robots.get(key))) is not None:
                        bad_answers.report(f"{key}: {problem}; dropped")
                        continue
                    sent = in_flight.get(output.command.frame)
                    if sent is None or output.command.robot in sent.answers:
                        counters.repeated_replies += 1  # an answer to a frame already applied, or twice
                        continue
                    sent.answers[output.command.robot] = output
                if stop.is_set():
                    break
                round_trips.append(time.perf_counter() - in_flight.pop(due).sent_at)
            for i, output in answers.items():
                statuses[i] = output.status
            for i in set(statuses) - set(members):
                del statuses[i]
            commands = [answers[i].command if i in answers else idle[i] for i in range(team)]
            frames = plant.step(commands)
            counters.frames += 1
            last_step_at = time.perf_counter()
            if stop_received(control):
                stop.set()
            if realtime:
                ahead = wall_start + plant.time_s - time.monotonic()
                if ahead > 0:
                    time.sleep(ahead)
        put_truth()
        log.flush()
        elapsed = last_step_at - loop_began  # the stepping only, not a hold at the time limit
        stats = {"frames": counters.frames, "wall_s": elapsed, "sim_s": plant.time_s,
                 "frames_per_s": counters.frames / elapsed if elapsed > 0 else 0.0,
                 "round_trip_median_us": 1e6 * float(np.median(round_trips)) if round_trips else None,
                 "round_trip_p99_us": 1e6 * float(np.percentile(round_trips, 99)) if round_trips else None,
                 "lost_frames": counters.lost_frames, "repeated_replies": counters.repeated_replies,
                 "bad_answers": bad_answers.count,
                 "robots_lost": counters.robots_lost, "departures": counters.departures}
        print("plant-stats " + json.dumps(stats), file=sys.stderr)
        print(f"plant: {counters.frames} frames, {counters.lost_frames} resent, {counters.repeated_replies} "
              f"repeated replies dropped, {bad_answers.count} bad answers dropped, "
              f"{counters.robots_lost} robots lost", file=sys.stderr)
    return 0
