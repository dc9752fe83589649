"""One robot's flight-software process: the pure `RobotFlightSoftware` wrapped in a Zenoh node.

Per lockstep frame: receive `RobotInput` (sensors and peers' status) from the plant, step the flight
software, answer with `RobotOutput`, and send MAVLink telemetry down to the ground. A frame it has
already answered (a resend) gets the same answer again and is never stepped twice; with a command
delay the plant keeps several frames in flight, so the last few answers are kept. Liveliness tells
it when the ground or a peer is gone: then the executive holds.
"""

from __future__ import annotations

import math
import sys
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
from craterhaul.mavlink.codec import SigningKeyError, signing_key_for, signing_timestamp
from craterhaul.messages import MessageError, RobotInput, RobotOutput, decode, encode
from craterhaul.output import FirstFew
from craterhaul.profile import Profile
from craterhaul.statics import initial_robot_positions
from fsw.flight_software import RobotFlightSoftware
from fsw.grip_sensing import ENGAGED
from fsw.link import RobotLink, telemetry_rates

# A robot that hears nothing from the plant for this long decides the plant is gone.
PLANT_SILENCE_S = 10.0
# How long to wait for a frame before looking at the uplink again: before the start (no frames) this
# is the latency of each mission-protocol round trip.
IDLE_POLL_S = 0.02
GROUND_TOKEN_WAIT_S = 2.0
# Answers kept for resends: more than the frames the plant keeps in flight (command delay + 1 <= 5).
KEPT_ANSWERS = 8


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
    fsw = RobotFlightSoftware(profile, robot, initial_robot_positions(profile)[robot])
    link = RobotLink(fsw, signing_key, start_timestamp=signing_timestamp(time.time()),
                     rates=telemetry_rates(profile))
    team = profile.robots.count
    roles = [robot_role(i) for i in range(team)]
    peer_ids = set(range(team)) - {robot}
    with Bus(config, announce=False) as bus:
        install_stop_handlers(bus)
        topics = bus.topics
        presence = bus.presence()
        inputs = bus.subscribe(topics.sensor(robot))
        uplink = bus.subscribe(topics.mavlink_up(robot))
        control = bus.subscribe(topics.control())
        reply_key, down_key = topics.command(robot), topics.mavlink_down(robot)
        bus.announce()  # subscribers first: the plant takes our token as "ready"
        last_frame = -1
        answers: dict[int, bytes] = {}  # frame -> our answer, the last KEPT_ANSWERS frames
        seen_peers: set[int] = set()
        bad_inputs = FirstFew(f"robot {robot}")  # frames that are no RobotInput, or not ours
        heard_at = time.monotonic()
        freeze_startup_objects()
        while not stop.is_set() and not bus.stop_requested:
            sample = inputs.recv(timeout_s=IDLE_POLL_S)
            while True:  # operator commands, whenever they come
                up = uplink.try_recv()
                if up is None:
                    break
                for reply in link.handle(payload_of(up), fsw_time(fsw)):
                    bus.put(down_key, reply)
            if sample is None:
                if stop_received(control):
                    break
                if time.monotonic() - heard_at > PLANT_SILENCE_S and not presence.alive("plant"):
                    print(f"robot {robot}: plant gone, exiting", file=sys.stderr)
                    return 1
                continue
            heard_at = time.monotonic()
            if last_frame < 0:
                # The start came from the ground once it saw the whole team, so the ground and every peer
                # are up: their tokens may just not have reached us yet (each link forms on its own).
                # Without this wait frame 0 would see "link lost" on a loaded machine (runs differ).
                presence.wait_for(["ground", *[robot_role(i) for i in range(team) if i != robot]],
                                  GROUND_TOKEN_WAIT_S)
            try:
                message = decode(RobotInput, payload_of(sample))
            except MessageError as error:  # not our plant's: say so (the first few), keep flying
                bad_inputs.report(f"{inputs.key}: {error}; dropped")
                continue
            frame = message.sensors
            if frame.robot != robot or (last_frame >= 0 and frame.frame > last_frame + KEPT_ANSWERS):
                # Not a frame our plant would send us (another robot's, or far ahead of the lockstep).
                bad_inputs.report(f"{inputs.key}: frame {frame.frame} for robot {frame.robot} after frame "
                                  f"{last_frame}; dropped")
                continue
            if frame.frame <= last_frame:
                if frame.frame in answers:
                    bus.put(reply_key, answers[frame.frame])  # a resend: answer again, never step twice
                continue
            peers = {status.robot: status for status in message.peers if status.robot in peer_ids}
            seen_peers.update(peers)
            alive_now = presence.alive_now
            alive = [role in alive_now for role in roles]
            alive[robot] = True
            # A peer that was part of the team and is gone, or a lost ground station: hold.
            links_ok = "ground" in alive_now and all(alive[i] for i in seen_peers)
            command, status = fsw.step(frame, peers, links_ok=links_ok, alive=alive)
            events = fsw.take_events()
            last_frame = frame.frame
            if not all(map(math.isfinite, (*command.thrust, *status.position, *status.position_sigma))):
                # JSON has no NaN: the plant could not take this answer and would wait for it for ever.
                print(f"robot {robot}: CRITICAL: frame {frame.frame}: a value of the answer is not finite (thrust "
                      f"{command.thrust}, estimate {status.position}); stopping so the team sees this robot lost",
                      file=sys.stderr, flush=True)
                return 1
            reply = encode(RobotOutput(command=command, status=status, events=[list(e) for e in events]))
            answers[last_frame] = reply
            if len(answers) > KEPT_ANSWERS:
                del answers[next(iter(answers))]  # the oldest: frames are inserted in increasing order
            bus.put(reply_key, reply)
            for ack in link.after_step(frame):  # an operator hop's progress or final ACK
                bus.put(down_key, ack)
            if events or link.endpoint.telemetry_due(frame.time_s):
                not_engaged = [i for i in peers if alive[i] and peers[i].grip_state != ENGAGED]
                reason = f"robot {not_engaged[0]} is {peers[not_engaged[0]].grip_state}" if not_engaged else ""
                snapshot = link.snapshot(not not_engaged, reason, frame, events)
                telemetry = link.telemetry(frame.time_s, snapshot)
                if telemetry:
                    bus.put(down_key, b"".join(telemetry))  # one sample may carry several frames
    return 0


def fsw_time(fsw: RobotFlightSoftware) -> float:
    """The robot's notion of now: the sim time of its last frame (commands are stamped with it)."""
    return fsw.last_time_s
