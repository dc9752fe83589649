"""One robot's flight-software process: the pure `RobotFlightSoftware` wrapped in a Zenoh node.

Per lockstep frame: receive `RobotInput` (sensors and peers' status) from the plant, step the flight
software, answer with `RobotOutput`, and send MAVLink telemetry down to the ground. A frame it has
already answered (a resend) gets the same answer again and is never stepped twice; with a command
delay the plant keeps several frames in flight, so the last few answers are kept. Repeated frames and
gaps in the frame numbers are counted (`robot-stats`, and `stats/<robot>` for the ground's summary).
A peer is gone when the plant's frame no longer carries its status (the plant stands in for the radio, so
every robot sees the same team on the same frame); a lost ground station is seen by liveliness. Either
way the executive holds.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time

from craterhaul.bus import (
    Bus,
    BusConfig,
    freeze_startup_objects,
    install_stop_handlers,
    payload_of,
    robot_role,
    stop_received,
)
from craterhaul.faults import SilentPeers
from craterhaul.mavlink.codec import SigningKeyError, signing_key_for, signing_timestamp
from craterhaul.messages import MessageError, RobotInput, RobotOutput, RobotStatus, SensorFrame, decode, encode
from craterhaul.output import FirstFew
from craterhaul.profile import Profile
from craterhaul.statics import initial_robot_positions
from fsw.belief import beliefs_for_faults
from fsw.flight_software import RobotFlightSoftware
from fsw.link import RobotLink, telemetry_rates

# A robot that hears nothing from the plant for this long decides the plant is gone.
PLANT_SILENCE_S = 10.0
# How long to wait for a frame before looking at the uplink again: before the start (no frames) this
# is the latency of each mission-protocol round trip.
IDLE_POLL_S = 0.02
GROUND_TOKEN_WAIT_S = 2.0
# Answers kept for resends: more than the frames the plant keeps in flight (command delay + 1 <= 5).
KEPT_ANSWERS = 8


class FrameOrder:
    """Which of the plant's frames to step, and when: each once, in the order the plant sent them (pure: no bus).

    Each frame names the one the plant sent this robot before it (`RobotInput.previous_frame`). A frame that comes
    before that one has been stepped waits for it: the plant sends a frame again until it is answered, so one lost
    while a link re-formed (a hang as long as the lease) is stepped in its turn, as in one process. The frames a
    scheduled hang of ours skipped are counted as gaps; a frame already stepped is a repeat (answer it again)."""

    def __init__(self, kept: int = KEPT_ANSWERS) -> None:
        self.last_frame = -1  # the last frame stepped
        self.repeated = 0  # frames that came again (a resend)
        self.gaps = 0  # frames the plant skipped: a frame numbered above the last one plus one
        self.kept = kept
        self._waiting: dict[int, RobotInput] = {}  # previous_frame -> the frame that came before it

    def take(self, message: RobotInput) -> list[RobotInput] | None:
        """The frames to step now, in order (empty: this one waits for an earlier one); None for a repeat."""
        number = message.sensors.frame
        if number <= self.last_frame:
            self.repeated += 1
            return None
        if message.previous_frame != self.last_frame:
            self._waiting[message.previous_frame] = message
            while len(self._waiting) > self.kept:
                del self._waiting[min(self._waiting)]
            return []
        due = []
        while message is not None:
            number = message.sensors.frame
            self.gaps += max(0, number - self.last_frame - 1)
            self.last_frame = number
            due.append(message)
            message = self._waiting.pop(number, None)  # one that came early and waited for this one
        for previous in [p for p in self._waiting if p < self.last_frame]:
            del self._waiting[previous]  # named a frame before ours: it was a resend of one stepped since
        return due


class RobotNode:
    """One robot's flight software on an open bus: answers each lockstep frame once (a resend gets the same
    answer), serves the operator's uplink, and sends telemetry down."""

    def __init__(self, profile: Profile, robot: int, fsw: RobotFlightSoftware, link: RobotLink, bus: Bus,
                 stop: threading.Event) -> None:
        self.robot, self.fsw, self.link, self.bus, self.stop = robot, fsw, link, bus, stop
        self.team = team = profile.robots.count
        self.roles = [robot_role(i) for i in range(team)]
        self.peer_ids = set(range(team)) - {robot}
        # The furthest a frame may lie ahead of our last: the frames in flight, and a scheduled outage of ours
        # (a hang) as long as the plant keeps a robot in the team.
        self.max_frame_jump = KEPT_ANSWERS + int(profile.sil.robot_lost_after_s * profile.simulation.fsw_rate_hz) + 2
        self.silent_peers = SilentPeers(robot)  # peers heard once and missing from the last frame
        topics = bus.topics
        self.presence = bus.presence()
        self.inputs = bus.subscribe(topics.sensor(robot))
        self.uplink = bus.subscribe(topics.mavlink_up(robot))
        self.control = bus.subscribe(topics.control())
        self.reply_key, self.down_key = topics.command(robot), topics.mavlink_down(robot)
        self.order = FrameOrder()
        self.answers: dict[int, bytes] = {}  # frame -> our answer, the last KEPT_ANSWERS frames
        self.seen_peers: set[int] = set()
        self.bad_inputs = FirstFew(f"robot {robot}")  # frames that are no RobotInput, or not ours
        self.heard_at = time.monotonic()

    def run(self) -> int:
        code = self._fly()
        order = self.order
        stats = {"frames": order.last_frame + 1, "repeated_frames": order.repeated, "frame_gaps": order.gaps,
                 "bad_inputs": self.bad_inputs.count}
        print(f"robot-stats {json.dumps(stats)}", file=sys.stderr, flush=True)
        self.bus.put(self.bus.topics.stats(self.robot), json.dumps(stats).encode())
        return code

    def _fly(self) -> int:
        """Fly until the ground's stop or a stop signal (0); 1 if the plant is gone or an answer is not finite."""
        self.bus.announce()  # subscribers first: the plant takes our token as "ready"
        self.heard_at = time.monotonic()
        freeze_startup_objects()
        while not self.stop.is_set() and not self.bus.stop_requested:
            sample = self.inputs.recv(timeout_s=IDLE_POLL_S)
            self._serve_uplink()
            if sample is not None:
                self.heard_at = time.monotonic()
                if not self._take_frame(payload_of(sample)):
                    return 1
                continue
            if stop_received(self.control):
                break
            if time.monotonic() - self.heard_at > PLANT_SILENCE_S and not self.presence.alive("plant"):
                print(f"robot {self.robot}: plant gone, exiting", file=sys.stderr)
                return 1
        return 0

    def _serve_uplink(self) -> None:
        """Operator commands, whenever they come."""
        while (up := self.uplink.try_recv()) is not None:
            for reply in self.link.handle(payload_of(up), fsw_time(self.fsw)):
                self.bus.put(self.down_key, reply)

    def _take_frame(self, payload: bytes) -> bool:
        """Answer one frame from the plant (stepping only a frame not answered yet, in the plant's order: `FrameOrder`);
        False: stop flying."""
        if self.order.last_frame < 0:
            # The start came from the ground once it saw the whole team, so the ground and every peer are
            # up: their tokens may just not have reached us yet (each link forms on its own). Without this
            # wait frame 0 would see "link lost" on a loaded machine (runs differ).
            self.presence.wait_for(["ground", *[self.roles[i] for i in sorted(self.peer_ids)]], GROUND_TOKEN_WAIT_S)
        try:
            message = decode(RobotInput, payload)
        except MessageError as error:  # not our plant's: say so (the first few), keep flying
            self.bad_inputs.report(f"{self.inputs.key}: {error}; dropped")
            return True
        frame, last_frame = message.sensors, self.order.last_frame
        if frame.robot != self.robot or (last_frame >= 0 and frame.frame > last_frame + self.max_frame_jump):
            # Not a frame our plant would send us (another robot's, or far ahead of the lockstep).
            self.bad_inputs.report(f"{self.inputs.key}: frame {frame.frame} for robot {frame.robot} after frame "
                                   f"{last_frame}; dropped")
            return True
        due = self.order.take(message)
        if due is None:
            if frame.frame in self.answers:
                self.bus.put(self.reply_key, self.answers[frame.frame])  # a resend: answer again, never step twice
            return True
        return all(self._step(early.sensors, early) for early in due)  # stops at the first that says stop

    def _step(self, frame: SensorFrame, message: RobotInput) -> bool:
        """Step the flight software on a new frame, answer it, and send what the ground is owed."""
        peers = {status.robot: status for status in message.peers if status.robot in self.peer_ids}
        self.seen_peers.update(peers)
        alive_now = self.presence.alive_now
        if "ground" not in alive_now:
            # Back from a hang, each link re-forms on its own: the plant's frame may come before the ground's
            # token. A ground that is really gone holds the team a moment later.
            self.presence.wait_for(["ground"], GROUND_TOKEN_WAIT_S)
            alive_now = self.presence.alive_now
        # A peer once in the frames is alive while the plant's frame carries it; one never seen yet (the first
        # frames carry no status) while its token is up.
        alive = [i in peers if i in self.seen_peers else role in alive_now for i, role in enumerate(self.roles)]
        alive[self.robot] = True
        # A peer that was part of the team and is gone, or a lost ground station: hold.
        links_ok = "ground" in alive_now and all(alive[i] for i in self.seen_peers)
        command, status = self.fsw.step(frame, peers, links_ok=links_ok, alive=alive)
        # The first frame a peer heard before is missing, an event: the ground times detection by these.
        events = self.fsw.take_events() + self.silent_peers.update(self.seen_peers, alive)
        if not all(map(math.isfinite, (*command.thrust, *status.position, *status.position_sigma))):
            # JSON has no NaN: the plant could not take this answer and would wait for it for ever.
            print(f"robot {self.robot}: CRITICAL: frame {frame.frame}: a value of the answer is not finite (thrust "
                  f"{command.thrust}, estimate {status.position}); stopping so the team sees this robot lost",
                  file=sys.stderr, flush=True)
            return False
        reply = encode(RobotOutput(command=command, status=status, events=[list(e) for e in events]))
        answers = self.answers
        answers[frame.frame] = reply
        if len(answers) > KEPT_ANSWERS:
            del answers[next(iter(answers))]  # the oldest: frames are inserted in increasing order
        self.bus.put(self.reply_key, reply)
        for ack in self.link.after_step(frame):  # an operator hop's progress or final ACK
            self.bus.put(self.down_key, ack)
        if events or self.link.endpoint.telemetry_due(frame.time_s):
            self._send_telemetry(frame, peers, alive, events)
        return True

    def _send_telemetry(self, frame: SensorFrame, peers: dict[int, RobotStatus], alive: list[bool],
                        events: list[tuple[str, str]]) -> None:
        # The team rule itself (grip state, mode and age of every live peer: docs/interlock.md), not grips alone.
        reason = self.fsw.interlock_reason()
        snapshot = self.link.snapshot(not reason, reason, frame, events)
        telemetry = self.link.telemetry(frame.time_s, snapshot)
        if telemetry:
            self.bus.put(self.down_key, b"".join(telemetry))  # one sample may carry several frames


def run_robot_node(profile: Profile, robot: int, config: BusConfig, signing_key=None) -> int:
    stop = install_stop_handlers()
    if signing_key is None:
        try:
            signing_key = signing_key_for(profile, warn=lambda text: print(f"robot {robot}: {text}",
                                                                            file=sys.stderr, flush=True))
        except SigningKeyError as error:
            print(f"robot {robot}: {error}", file=sys.stderr)
            return 2
    if signing_key is not None:  # the fingerprint only: the key itself is never logged
        print(f"robot {robot}: commands must be signed (key {signing_key.fingerprint()})", file=sys.stderr)
    beliefs = beliefs_for_faults(profile)  # a model_mismatch fault: this robot believes the world wrong
    fsw = (RobotFlightSoftware(profile, robot, initial_robot_positions(profile)[robot]) if beliefs is None
           else RobotFlightSoftware(profile, robot, belief=beliefs[robot]))
    link = RobotLink(fsw, signing_key, start_timestamp=signing_timestamp(time.time()),
                     rates=telemetry_rates(profile))
    with Bus(config, announce=False) as bus:
        install_stop_handlers(bus)
        return RobotNode(profile, robot, fsw, link, bus, stop).run()


def fsw_time(fsw: RobotFlightSoftware) -> float:
    """The robot's notion of now: the sim time of its last frame (commands are stamped with it)."""
    return fsw.last_time_s
