"""The plant process: the pure `Plant` wrapped in a Zenoh node that steps the world in lockstep.

Per frame k the plant sends every robot of the team its `RobotInput` (sensors of frame k and the peers'
status from the answers it last applied) and the `PlantTruth`, then waits until every robot has
answered the frame that is due, and steps with those answers: frame k itself, or with a command delay
of L frames frame k-L, so that L + 1 frames are in flight (`sim_hil.lockstep`).
An answer for an older frame is a repeat and is counted and dropped; a robot that stays silent gets
its frame again (counted as resent), and one still silent `sil.robot_lost_after_s` after the first resend
is lost (on the bus, but stuck). A robot whose liveliness token goes (a hang or a crash) holds the
lockstep: the world does not step until it is back (its frames in flight are sent again) or until
`sil.robot_lost_after_s` has passed; then it is lost, its thrusters stop and its spines stay as they are.
The plant steps at most to the frame the ground's pace allows, and at the end exactly to the last frame
the ground names (docs/endings.md). `--realtime` paces frames to the wall clock.

The profile's `[[faults]]` act at their sim time, as in one process (docs/faults.md): the plant's and the
links' through `sim_hil.faults` (`PlantFaults` round each step, `StatusForwarding` on the peers' statuses
each frame carries), and a robot killed or hung by the schedule: from the frame its fault starts the robot
gets no frames and idles (its answers to the frames it had are waited for first), and with `--supervised`
the supervisor (`craterhaul sil`) is asked to SIGKILL or SIGSTOP its process before the lockstep goes on,
and to SIGCONT it at the fault's end, when the robot gets frames again. Out longer than
`sil.robot_lost_after_s` of sim time, it is lost. Nothing of this depends on the wall clock, so same-seed
runs stay identical.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from craterhaul.bus import (
    KEPT_LOG_BATCHES,
    LOSS_CAUSES,
    Bus,
    BusConfig,
    Subscription,
    control_actions,
    freeze_startup_objects,
    install_stop_handlers,
    pace_updates,
    payload_of,
    robot_role,
    stop_received,
)
from craterhaul.faults import outage_action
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
from sim_hil.faults import PlantFaults, StatusForwarding
from sim_hil.lockstep import due_frame, idle_command
from sim_hil.plant import Plant

if TYPE_CHECKING:
    import zenoh

# How long the plant waits for a robot's answer before sending its frame again. The bus is lossless
# (BLOCK congestion control), so this only fires for a frame lost with a link; keep it long enough that
# a robot starved of CPU on a loaded machine is not mistaken for a lost frame.
RESEND_AFTER_S = 2.0
START_TIMEOUT_S = 60.0
# The lockstep log goes to the recorder every this many frames, or sooner once this much wall time has
# passed (a paced run), so a killed run loses at most a fraction of a second of it.
LOG_EVERY_FRAMES = 10
LOG_EVERY_S = 0.05


# After the lockstep ends, how long the plant waits for the ground's stop before it exits anyway.
END_WAIT_S = 10.0
# How long the plant waits for the supervisor to carry out a scheduled kill, hang or resume.
SUPERVISOR_WAIT_S = 10.0


@dataclass
class LockstepCounters:
    frames: int = 0
    repeated_replies: int = 0  # answers to a frame already applied, or a second answer to one in flight
    lost_frames: int = 0       # frames sent again (to a robot back on the bus, or after a silence)
    robots_lost: int = 0       # robots out of the team at the end
    departures: int = 0        # times a robot left the bus (one that came back counts too)
    returns: int = 0           # times a robot came back before it was lost
    held_s: float = 0.0        # wall time the lockstep held for robots gone from the bus
    outages: int = 0           # scheduled kills and hangs begun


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
        # Each batch is numbered (0, 1, ...; in its put's attachment) and the last ones kept: the bus lost one
        # now and then under load (docs/bus.md), and the ground asks for the batches from the one it lacks.
        self.sequence = 0
        self._kept: dict[int, bytes] = {}
        self.resent = 0

    def add(self, key: str, payload: bytes) -> None:
        self._records.append((key, payload, time.time_ns()))

    def frame_done(self) -> None:
        self._frames += 1
        if self._frames >= LOG_EVERY_FRAMES or time.monotonic() - self._sent_at >= LOG_EVERY_S:
            self.flush()

    def flush(self) -> None:
        if self._records:
            batch = pack_records(self._records)
            self._bus.put(self._key, batch, attachment=str(self.sequence).encode())
            self._kept[self.sequence] = batch
            self._kept.pop(self.sequence - KEPT_LOG_BATCHES, None)
            self.sequence += 1
            self._records = []
        self._frames, self._sent_at = 0, time.monotonic()

    def resend(self, first: int) -> None:
        """Every batch kept from number `first` on, again (the ground lacks `first`)."""
        for number in range(max(first, 0), self.sequence):
            if (batch := self._kept.get(number)) is not None:
                self._bus.put(self._key, batch, attachment=str(number).encode())
                self.resent += 1

    def serve(self, requests: Subscription) -> None:
        """Carry out the ground's resend requests that came (each the number of the first batch it lacks), as one:
        from the earliest asked for."""
        first = None
        while (sample := requests.try_recv()) is not None:
            try:
                number = int(payload_of(sample))
            except ValueError:
                continue  # not a batch number: nothing to send
            first = number if first is None else min(first, number)
        if first is not None:
            self.resend(first)


class SupervisorLink:
    """The plant's side of the supervisor channel: a scheduled kill, hang or resume of a robot's process, asked
    for and waited on (the lockstep does not step on until the process is as the schedule says)."""

    def __init__(self, bus: Bus, stop: threading.Event, supervised: bool) -> None:
        self.bus, self.stop, self.supervised = bus, stop, supervised
        self.key = bus.topics.supervisor_request()
        self.done = bus.subscribe(bus.topics.supervisor_done()) if supervised else None
        self.requests = 0
        self.failures: list[str] = []
        self.while_waiting: Callable[[], None] | None = None  # what the plant keeps doing meanwhile (the log's resends)

    def ask(self, action: str, robot: int, frame: int) -> None:
        """Ask for `action` on `robot`'s process and wait for it to be done. Unsupervised (a plant started by
        hand) the outage is the lockstep's alone: the robot's process keeps running, it just gets no frames."""
        if not self.supervised:
            if not self.requests:
                print("plant: no supervisor (--supervised not given): a scheduled kill or hang only stops the robot's "
                      "frames; its process keeps running", file=sys.stderr, flush=True)
            self.requests += 1
            return
        self.requests += 1
        request_id = self.requests
        self.bus.put(self.key, json.dumps({"id": request_id, "action": action, "robot": robot,
                                           "frame": frame}).encode())
        deadline = time.monotonic() + SUPERVISOR_WAIT_S
        while not self.stop.is_set() and time.monotonic() < deadline:
            sample = self.done.recv(timeout_s=0.05)
            if self.while_waiting is not None:
                self.while_waiting()
            if sample is None:
                continue
            try:
                answer = json.loads(payload_of(sample))
                if int(answer["id"]) != request_id:
                    continue
            except (ValueError, KeyError, TypeError):
                continue
            if not answer.get("ok", False):
                self._failed(f"{action} robot {robot}: {answer.get('detail', 'refused')}")
            return
        if not self.stop.is_set():
            self._failed(f"{action} robot {robot}: no answer from the supervisor in {SUPERVISOR_WAIT_S:g} s")

    def _failed(self, text: str) -> None:
        self.failures.append(text)
        print(f"plant: supervisor: {text}; the lockstep goes on by the schedule", file=sys.stderr, flush=True)


class PlantNode:
    """The plant on an open bus: waits for the ground's start, then steps the world in lockstep with the
    live robots until a stop (the time limit's hold included), and reports its lockstep statistics."""

    def __init__(self, profile: Profile, plant: Plant, bus: Bus, stop: threading.Event, realtime: bool,
                 supervised: bool = False) -> None:
        self.profile, self.plant, self.bus, self.stop, self.realtime = profile, plant, bus, stop, realtime
        self.team = team = profile.robots.count
        self.roles = [robot_role(i) for i in range(team)]
        self.counters = LockstepCounters()
        topics = bus.topics
        self.presence = bus.presence()
        self.replies = bus.subscribe(topics.command("*"))
        self.answer_robots = topics.answer_robots(team)
        self.control = bus.subscribe(topics.control())
        self.sensor_keys = [topics.sensor(i) for i in range(team)]
        self.truth_key = topics.truth()
        self.delay = profile.simulation.command_delay_frames
        self.idle = [idle_command(i) for i in range(team)]
        self.members: list[int] = []
        self.statuses: dict[int, RobotStatus] = {}
        self.frames: list = []  # each robot's SensorFrame of the frame to send
        self.in_flight: dict[int, FrameInFlight] = {}  # with a command delay of L frames, L + 1 of them
        self.last_sent = [-1] * self.team  # by robot: the frame sent it last (its next frame names it)
        self.round_trips: list[float] = []
        self.bad_answers = FirstFew("plant")  # answers that were no RobotOutput, or not their key's robot's
        self.log: LockstepLog | None = None
        self.loop_began = self.last_step_at = 0.0
        self.pace = bus.subscribe(topics.pace())
        self.resend_requests = bus.subscribe(topics.lockstep_log_resend())
        self.event_key = topics.lockstep_event()
        self.frame_limit = -1  # the last frame the ground lets us step to
        self.last_frame: int | None = None  # the run's last frame, once the ground names it
        self.gone: dict[int, float] = {}  # robots of the team gone from the bus -> when they went
        self.held_since: float | None = None
        self.ground_gone_since: float | None = None
        self.lost_after_s = profile.sil.robot_lost_after_s
        self.ending = ""  # why the lockstep ended: "last frame", "stop", "ground lost", "diverged"
        self.faults = list(profile.faults)
        self.plant_faults, self.forwarding = PlantFaults(profile), StatusForwarding(profile)
        self.supervisor = SupervisorLink(bus, stop, supervised)
        self.outage: dict[int, tuple[str, float]] = {}  # robot out by the schedule -> (action, sim time since)

    def run(self) -> int:
        """0 once the run ended on the ground's last frame or stop; 1 if the ground is gone or the state diverged."""
        self.bus.announce()
        if not self._wait_for_start():
            return 1
        self._join_team()
        self.frames = self.plant.sense_initial()
        self.log = LockstepLog(self.bus)
        self.supervisor.while_waiting = lambda: self.log.serve(self.resend_requests)
        self._event("team", members=self.members)
        self._lockstep()
        if self.ending == "last frame":
            self._answer_frames_in_flight()
        if self.ending != "diverged":
            self._put_truth()
        self._event("end", ending=self.ending)
        self.log.flush()
        self._report()
        self._wait_for_the_ground()
        return 1 if self.ending in ("ground lost", "diverged") else 0

    def _event(self, kind: str, **fields: object) -> None:
        """A lockstep event in the log, stamped with the frame it happened at (that frame's truth is next or
        was just sent)."""
        self.log.add(self.event_key, json.dumps({"event": kind, "frame": self.plant.frame, **fields}).encode())

    def _wait_for_the_ground(self) -> None:
        """Stay on the bus until the ground's stop (it may still be reading the log), or it is gone."""
        began = time.monotonic()
        while not self.stop.is_set() and time.monotonic() - began < END_WAIT_S:
            self.log.serve(self.resend_requests)
            if stop_received(self.control, wait_s=0.1) or "ground" not in self.presence.alive_now:
                return

    def _wait_for_start(self) -> bool:
        """Wait for the ground's start (it sends it once every robot and the recorder are up); False if
        none came in `START_TIMEOUT_S`. A stop right behind the start is honoured."""
        began = time.monotonic()
        while not self.stop.is_set():
            actions = control_actions(self.control, wait_s=0.2)
            if "stop" in actions and "start" not in actions:
                print("plant: the ground station ended the mission before the start", file=sys.stderr, flush=True)
                return False
            if "start" in actions:
                if "stop" in actions[actions.index("start"):]:
                    self.stop.set()
                return True
            if time.monotonic() - began > START_TIMEOUT_S:
                print("plant: no start from the ground station", file=sys.stderr)
                return False
        return True

    def _join_team(self) -> None:
        # The ground starts us once it sees the whole team; our own view may lag by a few ms.
        self.presence.wait_for([*self.roles, *(["supervisor"] if self.supervisor.supervised else [])], timeout_s=10.0)
        self.members = [i for i in range(self.team) if self.presence.alive(self.roles[i])]
        if len(self.members) < self.team:
            print(f"plant: starting without robots {sorted(set(range(self.team)) - set(self.members))}",
                  file=sys.stderr)

    def _lockstep(self) -> None:
        plant, stop, bus = self.plant, self.stop, self.bus
        wall_start = time.monotonic()
        self.loop_began = self.last_step_at = time.perf_counter()
        freeze_startup_objects()
        while not self.ending:
            if stop.is_set() or bus.stop_requested:
                self.ending = "stop"
            elif self.last_frame is not None and plant.frame >= self.last_frame:
                self.ending = "last frame"
            elif plant.frame > self.frame_limit:
                self._wait_for_pace()
            else:
                self._one_frame()
                if self.realtime:
                    ahead = wall_start + plant.time_s - time.monotonic()
                    if ahead > 0:
                        time.sleep(ahead)

    def _one_frame(self) -> None:
        plant = self.plant
        if plant.frame not in self.in_flight:
            self._publish()
        due = due_frame(plant.frame, self.delay)
        answers: dict[int, RobotOutput] = {}
        if due >= 0:
            answers = self._collect(due)
            if answers is None:
                return
        self._step(answers)
        if not np.isfinite(plant.dynamics.state[0]).all():
            print(f"plant: DIVERGED at frame {plant.frame} (t = {plant.time_s:.2f} s): the state is not finite; "
                  "ending the run", file=sys.stderr, flush=True)
            self._event("diverged")
            self.ending = "diverged"

    def _wait_for_pace(self) -> None:
        """Wait until the ground lets us step further or names the last frame (its judging is behind)."""
        self.log.flush()  # the ground judges from the log: it needs every frame so far to pace us on
        self.log.serve(self.resend_requests)
        for frame, last in pace_updates(self.pace, wait_s=0.05):
            self.frame_limit = max(self.frame_limit, frame)
            if last:
                self.last_frame = frame
        if self.plant.frame > self.frame_limit and self.last_frame is None:
            self._check_the_ground()

    def _check_the_ground(self) -> None:
        """While waiting: a stop with no last frame (an interrupted run) ends at once; a ground gone from the bus
        for longer than `sil.robot_lost_after_s` too (under CPU starvation every link can drop and re-form)."""
        if self.last_frame is not None:
            return
        if stop_received(self.control):
            self.stop.set()
        elif "ground" in self.presence.alive_now:
            self.ground_gone_since = None
        elif self.ground_gone_since is None:
            self.ground_gone_since = time.monotonic()
            print(f"plant: the ground station is gone from the bus at frame {self.plant.frame}; waiting up to "
                  f"{self.lost_after_s:g} s", file=sys.stderr, flush=True)
        elif time.monotonic() - self.ground_gone_since > self.lost_after_s:
            print(f"plant: the ground station is lost at frame {self.plant.frame}; stopping", file=sys.stderr,
                  flush=True)
            self.ending = "ground lost"

    def _answer_frames_in_flight(self) -> None:
        """At the last frame: wait for every answer to the frames still in flight, so that the log holds them
        all (with a command delay they were sent before the last frame and are never applied)."""
        for frame in sorted(self.in_flight):
            if self._collect(frame) is None:
                return

    def _publish(self) -> None:
        """Send each member that answers by the schedule its frame (sensors and the peers' statuses its links
        let through), then the truth."""
        self._follow_the_schedule()
        self.log.serve(self.resend_requests)
        payloads = {}
        members, frames, log, bus = self.members, self.frames, self.log, self.bus
        # Every robot's view, lost ones included, as in one process (the link faults' draws stay the same).
        views = self.forwarding.deliver(self.plant.time_s, self.statuses, range(self.team))
        for i in members:
            if i in self.outage:
                continue
            view = views[i]
            peers = [view[j] for j in members if j != i and j in view]
            payloads[i] = encode(RobotInput(sensors=frames[i], peers=peers, previous_frame=self.last_sent[i]))
            self.last_sent[i] = self.plant.frame
            bus.put(self.sensor_keys[i], payloads[i])
            log.add(self.sensor_keys[i], payloads[i])
        self.in_flight[self.plant.frame] = FrameInFlight(payloads, time.perf_counter())
        # The truth is logged while the robots think: it is off the lockstep's critical path.
        self._put_truth()
        log.frame_done()

    def _follow_the_schedule(self) -> None:
        """Begin and end the scheduled outages (robot killed or hung) at this frame's sim time, as the
        in-process supervisor does (`craterhaul.app.mission.FaultedTeam`); one out too long is lost."""
        time_s, frame = self.plant.time_s, self.plant.frame
        for i in list(self.members):
            action = outage_action(self.faults, i, time_s)
            if action is not None and i not in self.outage:
                self._answers_of(i)  # it answers every frame it had before it stops, as in one process
                if i not in self.members or self.stop.is_set():
                    continue  # lost meanwhile (gone from the bus too long), or a stop
                self.outage[i] = (action, time_s)
                self.counters.outages += 1
                self._event("outage", robot=i, action=action, time_s=time_s)
                self.log.flush()
                print(f"plant: robot {i} {'killed' if action == 'kill' else 'hung'} by the profile's faults at frame "
                      f"{frame} (t = {time_s:.2f} s)", file=sys.stderr, flush=True)
                self.supervisor.ask(action, i, frame)
            elif action is None and i in self.outage:
                was, since = self.outage.pop(i)
                if was == "hang":
                    self.supervisor.ask("resume", i, frame)
                self._event("resumed", robot=i, time_s=time_s, away_s=time_s - since)
                print(f"plant: robot {i} answers again at frame {frame} (t = {time_s:.2f} s)", file=sys.stderr,
                      flush=True)
            elif action is not None and time_s - self.outage[i][1] > self.lost_after_s:
                was, since = self.outage.pop(i)
                if was == "hang":
                    self.supervisor.ask("resume", i, frame)  # let its process run (to its stop), out of the team
                self._lose(i, f"out {time_s - since:.1f} s of sim time", "outage")

    def _answers_of(self, robot: int) -> None:
        """Wait until `robot` has answered every frame in flight it was sent."""
        self._await(lambda: {robot} if any(robot in sent.payloads and robot not in sent.answers
                                           for sent in self.in_flight.values()) else set())

    def _put_truth(self) -> None:
        truth = encode(self.plant.truth())
        self.log.add(self.truth_key, truth)
        if self.bus.has_subscribers(self.truth_key):  # a live monitor (the recorder reads the log)
            self.bus.put(self.truth_key, truth)

    def _collect(self, due: int) -> dict[int, RobotOutput] | None:
        """Every answer to frame `due` from the team it went to (a robot lost meanwhile drops out); None on a
        stop or a lost ground."""
        entry = self.in_flight[due]
        if not self._await(lambda: set(entry.payloads) - set(entry.answers)):
            return None
        self.round_trips.append(time.perf_counter() - self.in_flight.pop(due).sent_at)
        return entry.answers

    def _await(self, missing) -> bool:
        """Take answers until `missing()` (the robots still owed) is empty; False on a stop or a lost ground."""
        replies = self.replies
        waiting_since = time.monotonic()
        silent_since: dict[int, float] = {}  # robot -> since when it owes an answer, on the bus, resent to
        while owed := missing():
            sample = replies.recv(timeout_s=0.05)
            if sample is not None:
                self._take_answer(sample)
                continue
            self._watch_the_team()
            self._check_the_ground()
            if self.stop.is_set() or self.ending == "ground lost":
                return False
            self.log.serve(self.resend_requests)  # the ground may lack a batch sent before this wait
            now = time.monotonic()
            if self.gone:  # a hold: the silence that counts starts when the team is back (and resent to)
                waiting_since = now
                silent_since.clear()
            elif now - waiting_since > RESEND_AFTER_S:
                self._lose_the_silent(owed, silent_since)
                self._resend(owed & set(self.members))
                waiting_since = now
        if self.gone:  # answers can come before a timeout lets the watch see the robot back: look now
            self._watch_the_team()
        self._end_hold()
        return True

    def _lose_the_silent(self, owed: set[int], silent_since: dict[int, float]) -> None:
        """A robot on the bus that has not answered its frames for longer than `sil.robot_lost_after_s` since they
        were first resent to it is lost as one gone from the bus is (its process may be stuck with its Zenoh
        threads alive: the lockstep would otherwise wait for it for ever). Counted from the first resend, so a
        frame lost with a link is always sent again before anyone is lost, whatever the limit."""
        now = time.monotonic()
        for robot in sorted(owed & set(self.members)):
            since = silent_since.setdefault(robot, now)  # now: its first resend, just below
            if now - since > self.lost_after_s:
                self._lose(robot, f"on the bus {now - since + RESEND_AFTER_S:.1f} s without answering", "silent")

    def _watch_the_team(self) -> None:
        """A robot gone from the bus holds the lockstep; back, it gets its frames in flight again; gone longer
        than `sil.robot_lost_after_s`, it is lost."""
        alive_now, now, frame = self.presence.alive_now, time.monotonic(), self.plant.frame
        for i in list(self.members):
            if i in self.outage:
                continue  # killed or hung by the schedule: no frame waits for it
            present = self.roles[i] in alive_now
            if not present and i not in self.gone:
                self.gone[i] = now
                self.held_since = self.held_since or now
                self.counters.departures += 1
                self._event("gone", robot=i)
                self.log.flush()  # the ground hears of the hold now, not when it ends
                print(f"plant: robot {i} gone from the bus at frame {frame}; the lockstep holds for it (up to "
                      f"{self.lost_after_s:g} s)", file=sys.stderr, flush=True)
            elif present and i in self.gone:
                away = now - self.gone.pop(i)
                self.counters.returns += 1
                self._event("back", robot=i)
                print(f"plant: robot {i} back after {away:.1f} s; its frames in flight again, resuming at frame "
                      f"{frame}", file=sys.stderr, flush=True)
                self._resend({i})
            elif not present and now - self.gone[i] > self.lost_after_s:
                self._lose(i, f"gone {now - self.gone.pop(i):.1f} s", "gone")

    def _lose(self, robot: int, how: str, cause: str) -> None:
        """The robot leaves the team: no frame waits for it, its thrusters stop, its spines stay as they are.
        `cause`: a key of `LOSS_CAUSES`."""
        assert cause in LOSS_CAUSES, cause
        self.members.remove(robot)
        self.statuses.pop(robot, None)
        for sent in self.in_flight.values():
            sent.payloads.pop(robot, None)
        self.counters.robots_lost += 1
        # The cause is a word (gone from the bus, silent on it, out by the schedule): the event repeats to the byte.
        self._event("lost", robot=robot, members=self.members, cause=cause)
        self.log.flush()
        print(f"plant: robot {robot} LOST at frame {self.plant.frame}: {how}, more than sil.robot_lost_after_s = "
              f"{self.lost_after_s:g} s", file=sys.stderr, flush=True)

    def _end_hold(self) -> None:
        if self.held_since is not None and not self.gone:
            self.counters.held_s += time.monotonic() - self.held_since
            self.held_since = None

    def _resend(self, robots: set[int]) -> None:
        """Every frame in flight these robots have not answered, again (counted as lost)."""
        for i in robots:
            for sent in self.in_flight.values():
                if i in sent.payloads and i not in sent.answers:
                    self.bus.put(self.sensor_keys[i], sent.payloads[i])
                    self.log.add(self.sensor_keys[i], sent.payloads[i])
                    self.counters.lost_frames += 1

    def _take_answer(self, sample: zenoh.Sample) -> None:
        payload = payload_of(sample)
        key = str(sample.key_expr)
        self.log.add(key, payload)  # recorded as it came, malformed or not
        try:
            output = decode(RobotOutput, payload)
        except MessageError as error:
            self.bad_answers.report(f"{key}: {error}; dropped")
            return
        if (problem := answer_problem(output, self.answer_robots.get(key))) is not None:
            self.bad_answers.report(f"{key}: {problem}; dropped")
            return
        sent = self.in_flight.get(output.command.frame)
        robot = output.command.robot
        if sent is None or robot in sent.answers or robot not in sent.payloads:
            # An answer to a frame already applied, or twice, or from a robot lost since (its thrusters stay off).
            self.counters.repeated_replies += 1
            return
        sent.answers[robot] = output

    def _step(self, answers: dict[int, RobotOutput]) -> None:
        """Step the world with these answers (a robot without one idles), and look for the ground's stop."""
        # The next frame carries the statuses of these answers only (in robot order): a robot that did not
        # answer (out by the schedule, or lost) is missing from it, and its peers see it so.
        self.statuses = {i: answers[i].status for i in sorted(answers) if i in self.members}
        commands = [answers[i].command if i in answers else self.idle[i] for i in range(self.team)]
        self.frames = self.plant_faults.step(self.plant, commands)
        self.counters.frames += 1
        self.last_step_at = time.perf_counter()
        if stop_received(self.control):
            self.stop.set()

    def _report(self) -> None:
        counters, round_trips = self.counters, self.round_trips
        elapsed = self.last_step_at - self.loop_began  # the stepping only, not the wait for the ground's stop
        stats = {"frames": counters.frames, "wall_s": elapsed, "sim_s": self.plant.time_s,
                 "frames_per_s": counters.frames / elapsed if elapsed > 0 else 0.0,
                 "round_trip_median_us": 1e6 * float(np.median(round_trips)) if round_trips else None,
                 "round_trip_p99_us": 1e6 * float(np.percentile(round_trips, 99)) if round_trips else None,
                 "lost_frames": counters.lost_frames, "repeated_replies": counters.repeated_replies,
                 "bad_answers": self.bad_answers.count,
                 "robots_lost": counters.robots_lost, "departures": counters.departures,
                 "returns": counters.returns, "held_s": round(counters.held_s, 3), "ending": self.ending,
                 "last_frame": self.plant.frame, "outages": counters.outages,
                 "status_drops": self.forwarding.dropped, "slips_caused": self.plant_faults.slips_caused,
                 "supervisor_failures": self.supervisor.failures, "log_batches_resent": self.log.resent}
        print("plant-stats " + json.dumps(stats), file=sys.stderr)
        print(f"plant: {counters.frames} frames, {counters.lost_frames} resent, {counters.repeated_replies} "
              f"repeated replies dropped, {self.bad_answers.count} bad answers dropped, {counters.departures} "
              f"departures, {counters.returns} returns, {counters.robots_lost} robots lost; ended on "
              f"{self.ending} at frame {self.plant.frame}", file=sys.stderr, flush=True)
        self.bus.put(self.bus.topics.stats("plant"), json.dumps(stats).encode())  # for the ground's summary


def run_plant_node(profile: Profile, config: BusConfig, realtime: bool = False, supervised: bool = False) -> int:
    stop = install_stop_handlers()
    plant = Plant(profile)
    with Bus(config, announce=False) as bus:
        install_stop_handlers(bus)
        return PlantNode(profile, plant, bus, stop, realtime, supervised).run()
