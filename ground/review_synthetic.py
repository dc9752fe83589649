"""Synthetic telemetry logs with the ground recorder's channel layout, for review tests and the benchmark.

`write_log` writes a plausible lockstep mission with mcap's own Writer: per frame one `truth`, and per
robot one `sensor/<i>` and one `command/<i>`, MAVLink telemetry at reduced rates, commands with their
ACKs, and the ground's summary. Robots take turns releasing (one at a time, the others engaged), so a
nominal log holds every invariant; the keyword arguments break them on purpose. Modes and grip states are
the `craterhaul.modes` words (a robot's turn: RELEASING, then THRUSTING while released, else GRIPPED), and
the MAVLink telemetry carries them as the robots send them (`mode_to_wire`, `GripState.wire`). As on a real
robot, a releasing robot's grip may still read ENGAGED for a few frames (`release_grip_lag`), and an
operator hop (`operator_hops`) releases a robot off its turn, as a HOP_TO does.

With a `profile` the log carries it (`ground/profile`, as the ground records it) and the team lives on its
terrain: the payload goes in a straight line from payload.start to payload.goal over the frames, the robots
2 m up-slope of it, each body at its static Hertz penetration on the surface (a released robot 0.1 m above
it), so the terrain invariant judges where that line goes (`sunk` pushes a robot into the ground). With
`relief=False` the bodies rest on the mean plane instead, ignoring the relief: the truth of the old plane plant
under a crater profile, which flew the straight gait through the cliff band and reported SUCCESS.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from craterhaul.mavlink.interfaces import mode_to_wire
from craterhaul.messages import PlantTruth, RobotInput, RobotOutput, json_schema
from craterhaul.modes import GripState, Mode
from craterhaul.profile import Profile
from craterhaul.terrain import Terrain, terrain_from_profile
from ground.review_terrain import PROFILE_TOPIC, profile_record

DT_S = 0.02  # 50 Hz lockstep, as the profiles' fsw_rate_hz
WALL_PER_SIM = 1 / 12  # the SIL runs about 12 times faster than real time here
START_NS = 1_700_000_000_000_000_000


class _Channels:
    def __init__(self, writer: Writer):
        self.writer = writer
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.sequence = 0

    def write(self, topic: str, schema_name: str, schema: dict, value: Any, log_time_ns: int) -> None:
        channel = self.channels.get(topic)
        if channel is None:
            if schema_name not in self.schemas:
                self.schemas[schema_name] = self.writer.register_schema(
                    name=schema_name, encoding="jsonschema", data=orjson.dumps(schema))
            channel = self.channels[topic] = self.writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self.schemas[schema_name])
        self.sequence += 1
        data = value if isinstance(value, bytes) else orjson.dumps(value)
        self.writer.add_message(channel_id=channel, log_time=log_time_ns, data=data, publish_time=log_time_ns,
                                sequence=self.sequence)


def _mavlink(channels: _Channels, direction: str, robot: int, kind: str, fields: dict, log_time_ns: int) -> None:
    value = {"mavpackettype": kind, **fields}
    channels.write(f"mavlink/{direction}/{robot}/{kind}", f"mavlink.{kind}", {"type": "object"}, value, log_time_ns)


@dataclass
class _Options:
    """What `write_log` was asked to write and to break, by frame."""

    robots: int
    hop_frames: int
    release_frames: int
    overrides: dict[tuple[int, int], dict[str, Any]]
    double: set[int]
    no_truth: set[int]
    no_sensor: set[tuple[int, int]]
    delayed: set[tuple[int, int]]
    lag: tuple[int, int] | None
    command_at: dict[int, list[tuple[int, int, int]]]
    ack_at: dict[int, list[tuple[int, int, int]]]
    command_every: int
    telemetry: bool
    operator_hops: dict[int, int]  # robot -> frame of its operator hop's release
    grip_lag: int
    command_fields: dict[tuple[int, int], dict[str, Any]]  # (frame, robot) -> fields of that COMMAND_LONG
    frames: int = 0
    profile: Profile | None = None
    sunk: tuple[int, int, float] | None = None  # (robot, from frame, metres) pushed into the ground
    relief: bool = True  # bodies on the terrain's relief (False: on its mean plane, as the old plane plant)


@dataclass
class _Frame:
    """One lockstep frame of the synthetic team: who is released, the grip commands, where everything is."""

    frame: int
    time_s: float
    log_ns: int
    released: list[bool]
    modes: list[Mode]
    grips: list[str]
    grip_states: list[GripState]  # what each robot's grip sensing reads
    positions: list[list[float]]
    payload: list[float]


def _by_frame(rows: Iterable[tuple[int, int, int, int]]) -> dict[int, list[tuple[int, int, int]]]:
    at: dict[int, list[tuple[int, int, int]]] = {}
    for frame, *rest in rows:
        at.setdefault(frame, []).append(tuple(rest))
    return at


class _MissionWriter:
    """The synthetic team's frames, written channel by channel; the late samples are held here."""

    def __init__(self, channels: _Channels, options: _Options):
        self.channels, self.options = channels, options
        self.truth_schema, self.input_schema, self.output_schema = json_schema(PlantTruth), \
            json_schema(RobotInput), json_schema(RobotOutput)
        robots = options.robots
        self.base = [[3.0 + 1.0 * (i - (robots - 1) / 2), 10.0, 0.0] for i in range(robots)]
        self.hops = [0] * robots
        self.held_back: list[tuple[str, dict, int]] = []
        self.lagging: deque[tuple[int, tuple[str, dict, int]]] = deque()  # (frame to write it in, record)
        self.terrain: Terrain | None = None
        if options.profile is not None:
            self.terrain = terrain_from_profile(options.profile)
            # The plant's surface: the relief, or the mean plane the old plant simulated under every profile
            # (a new grid: dataclasses.replace would carry the relief's cached contact table along).
            terrain = self.terrain
            self.surface = terrain if options.relief else Terrain(
                np.zeros_like(terrain.heights), terrain.cell_size_m, terrain.origin_m,
                mean_slope_deg=terrain.mean_slope_deg, source="mean plane")
            channels.write(PROFILE_TOPIC, "profile", {"type": "object"}, profile_record(options.profile), START_NS)

    def frame(self, frame: int) -> None:
        state = self._advance(frame)
        if frame not in self.options.no_truth:
            self._truth(state)
        self._sensors(state)
        self._answers(state)
        self._flush_late(state)
        if self.options.telemetry:
            self._telemetry(state)
        self._commands(state)

    def _advance(self, frame: int) -> _Frame:
        """Robots take turns: released for `release_frames` from phase 5 of their turn, then engage; an
        operator hop does the same off its turn (and is not counted as a hop of the gait)."""
        options, robots = self.options, self.options.robots
        time_s = round(frame * DT_S, 6)
        log_ns = START_NS + int(frame * DT_S * WALL_PER_SIM * 1e9)
        turn, phase = (frame // options.hop_frames) % robots, frame % options.hop_frames
        descent = 0.3 * (frame / (options.hop_frames * robots))
        state = _Frame(frame, time_s, log_ns, [False] * robots, [Mode.GRIPPED] * robots, ["keep"] * robots,
                       [GripState.ENGAGED] * robots, [], [3.0, 8.0 - descent, 0.0])
        if self._hop(state, turn, phase - 5):
            self.hops[turn] += 1
        for robot, start in options.operator_hops.items():
            self._hop(state, robot, frame - start)
        if frame in options.double:
            state.released[0] = state.released[1] = True
            state.modes[0] = state.modes[1] = Mode.THRUSTING
            state.grip_states[0] = state.grip_states[1] = GripState.RELEASED
        state.positions = [[p[0], p[1] - descent - (0.15 if state.released[i] else 0.0), p[2]]
                           for i, p in enumerate(self.base)]
        if self.terrain is not None:
            self._on_terrain(state)
        sunk = options.sunk
        if sunk is not None and frame >= sunk[1]:
            state.positions[sunk[0]][2] -= sunk[2]
        return state

    def _on_terrain(self, state: _Frame) -> None:
        """The bodies along the profile's start-to-goal line, each resting on the terrain's surface."""
        profile, terrain = self.options.profile, self.surface
        assert profile is not None and terrain is not None
        share = state.frame / max(1, self.options.frames - 1)
        start, goal = profile.payload.start, profile.payload.goal
        x, y = (start[k] + share * (goal[k] - start[k]) for k in range(2))
        theta = math.radians(profile.environment.slope_deg)
        gravity = profile.environment.gravity_m_s2 * np.array([0.0, -math.sin(theta), -math.cos(theta)])
        stiffness = profile.contact.stiffness_n_m15

        def resting(bx: float, by: float, mass: float) -> float:
            return terrain.resting_height(bx, by, mass, gravity, stiffness)

        state.payload = [x, y, resting(x, y, profile.payload.mass_kg)]
        count = self.options.robots
        for i in range(count):
            rx, ry = x + 1.0 * (i - (count - 1) / 2), y + 2.0
            lift = 0.1 if state.released[i] else 0.0
            state.positions[i] = [rx, ry, resting(rx, ry, profile.robots.mass_kg) + lift]

    def _hop(self, state: _Frame, robot: int, step: int) -> bool:
        """Robot `robot` at frame `step` of a hop (0: the release); True at its landing (grip engaged)."""
        options = self.options
        if 0 <= step < options.release_frames:
            state.released[robot] = True
            # RELEASING while the load cells still read a load (the grip sensing's hysteresis), then flying.
            state.modes[robot] = Mode.RELEASING if step < max(1, options.grip_lag) else Mode.THRUSTING
            state.grip_states[robot] = GripState.ENGAGED if step < options.grip_lag else GripState.RELEASED
            if step == 0:
                state.grips[robot] = "release"
        elif step == options.release_frames:
            state.grips[robot] = "engage"
            return True
        return False

    def _truth(self, state: _Frame) -> None:
        robots, released = self.options.robots, state.released
        self.channels.write("truth", "PlantTruth", self.truth_schema, {
            "frame": state.frame, "time_s": state.time_s, "robot_positions": state.positions,
            "robot_velocities": [[0.0, -0.01, 0.0]] * robots, "payload_position": state.payload,
            "payload_velocity": [0.0, -0.01, 0.0], "payload_phi": 0.01 * (state.frame % 7),
            "hold": [not r for r in released], "tensions_n": [2.0 + 0.1 * (state.frame % 5)] * robots,
            "grip_loads_n": [0.0 if r else 3.0 for r in released], "capacities_n": [40.0] * robots}, state.log_ns)

    def _sensors(self, state: _Frame) -> None:
        for robot in range(self.options.robots):
            if (state.frame, robot) not in self.options.no_sensor:
                self.channels.write(f"sensor/{robot}", "RobotInput", self.input_schema, {
                    "sensors": {"robot": robot, "frame": state.frame, "time_s": state.time_s,
                                "imu_specific_force": [0.01, 0.41, 1.53], "spine_load_n": 3.0,
                                "tether_tension_n": 2.0, "tether_direction": [-0.5, -0.86, 0.0], "contact": True,
                                "beacon_ranges": None, "payload_fix": None},
                    "peers": []}, state.log_ns + 1000)

    def _answers(self, state: _Frame) -> None:
        options = self.options
        for robot in range(options.robots):
            record = (f"command/{robot}", self._answer(state, robot), state.log_ns + 2000 + robot)
            if (state.frame, robot) in options.delayed:
                self.held_back.append(record)
            elif options.lag is not None and robot == options.lag[0]:
                self.lagging.append((state.frame + options.lag[1], record))
            else:
                self.channels.write(record[0], "RobotOutput", self.output_schema, record[1], record[2])

    def _answer(self, state: _Frame, robot: int) -> dict[str, Any]:
        """Robot `robot`'s RobotOutput for the frame, with the frame's overrides applied."""
        position = state.positions[robot]
        status = {"robot": robot, "time_s": state.time_s, "mode": state.modes[robot],
                  "grip_state": state.grip_states[robot], "hops_done": self.hops[robot],
                  "position": [position[0] + 0.002, position[1] - 0.003, 0.0],
                  "position_sigma": [0.007, 0.007, 0.02], "failed_grips": 0, "hold_reason": ""}
        command = {"robot": robot, "frame": state.frame, "thrust": [0.0, 0.0, 0.0], "grip": state.grips[robot]}
        for key, value in self.options.overrides.get((state.frame, robot), {}).items():
            (command if key in command else status)[key] = value
        events = [["INFO", f"robot {robot} hop {self.hops[robot]} done"]] if state.grips[robot] == "engage" else []
        return {"command": command, "status": status, "events": events}

    def _flush_late(self, state: _Frame) -> None:
        """The held-back answers once a later frame's were written; the lagging ones when their frame comes."""
        held_back, frame = self.held_back, state.frame
        if frame - 1 >= 0 and held_back and held_back[0][1]["command"]["frame"] < frame:
            for topic, value, _ in held_back:
                self.channels.write(topic, "RobotOutput", self.output_schema, value, state.log_ns + 2500)
            held_back.clear()
        while self.lagging and self.lagging[0][0] <= frame:
            topic, value, _ = self.lagging.popleft()[1]
            self.channels.write(topic, "RobotOutput", self.output_schema, value, state.log_ns + 2600)

    def _telemetry(self, state: _Frame) -> None:
        frame, log_ns, time_ms = state.frame, state.log_ns + 3000, int(state.time_s * 1000)
        for robot in range(self.options.robots):
            if frame % 5 == robot % 5:
                _mavlink(self.channels, "down", robot, "LOCAL_POSITION_NED",
                         {"time_boot_ms": time_ms, "x": state.positions[robot][1], "y": state.positions[robot][0],
                          "z": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0, "sysid": robot + 1}, log_ns)
            if frame % 10 == 3:
                grip_state = state.grip_states[robot]
                _mavlink(self.channels, "down", robot, "GRIP_STATE",
                         {"time_boot_ms": time_ms, "capacity": 40.0, "load": 3.0, "margin": 37.0,
                          "state": grip_state.wire, "sysid": robot + 1}, log_ns)
            if frame % 50 == 7:
                wire = mode_to_wire(state.modes[robot])
                _mavlink(self.channels, "down", robot, "HEARTBEAT",
                         {"type": 0, "autopilot": 0, "base_mode": 133, "custom_mode": int(wire.custom_mode),
                          "system_status": int(wire.system_status), "mavlink_version": 3, "sysid": robot + 1},
                         log_ns)

    def _commands(self, state: _Frame) -> None:
        """The frame's COMMAND_LONGs up and COMMAND_ACKs down (with `command_every`, one more every so often)."""
        options, frame, robots = self.options, state.frame, self.options.robots
        scheduled = list(options.command_at.get(frame, []))
        if options.command_every and frame % options.command_every == 11:
            scheduled.append((frame // options.command_every % robots, 511, 0))
            options.ack_at.setdefault(frame + 2, []).append((frame // options.command_every % robots, 511, 0))
        for robot, command_id, confirmation in scheduled:
            _mavlink(self.channels, "up", robot, "COMMAND_LONG",
                     {"target_system": robot + 1, "target_component": 1, "command": command_id,
                      "confirmation": confirmation, **{f"param{k}": 0.0 for k in range(1, 8)}, "sysid": 255,
                      **options.command_fields.get((frame, robot), {})},
                     state.log_ns + 4000)
        for robot, command_id, result in options.ack_at.get(frame, []):
            _mavlink(self.channels, "down", robot, "COMMAND_ACK",
                     {"command": command_id, "result": result, "progress": 0, "result_param2": 0,
                      "target_system": 255, "target_component": 190, "sysid": robot + 1}, state.log_ns + 5000)

    def finish(self, frames: int, summary: bool) -> None:
        """The answers still lagging, then the ground's summary."""
        end_ns = START_NS + int(frames * DT_S * WALL_PER_SIM * 1e9)
        for _, (topic, value, _) in self.lagging:
            self.channels.write(topic, "RobotOutput", self.output_schema, value, end_ns - 1)
        if summary:
            self.channels.write("ground/summary", "summary", {"type": "object"},
                                {"profile": "synthetic", "success": True, "end": "complete", "goal_error_m": 0.01,
                                 "hops": sum(self.hops)}, end_ns)


def write_log(path: str | Path, frames: int, robots: int = 3, *, hop_frames: int = 50, release_frames: int = 15,
              overrides: dict[tuple[int, int], dict[str, Any]] | None = None,
              double_release: Iterable[int] = (), skip_truth: Iterable[int] = (),
              skip_sensor: Iterable[tuple[int, int]] = (), late: Iterable[tuple[int, int]] = (),
              lag: tuple[int, int] | None = None,
              commands: Iterable[tuple[int, int, int, int]] = (), acks: Iterable[tuple[int, int, int, int]] = (),
              command_every: int = 0, telemetry: bool = True, summary: bool = True,
              operator_hops: Iterable[tuple[int, int]] = (), release_grip_lag: int = 0,
              command_fields: dict[tuple[int, int], dict[str, Any]] | None = None,
              profile: Profile | None = None, sunk: tuple[int, int, float] | None = None, relief: bool = True,
              chunk_size: int = 64 * 1024, compression: CompressionType = CompressionType.ZSTD) -> int:
    """Write a mission of `frames` lockstep frames; returns the number of messages.

    overrides: {(frame, robot): {"grip_state": ..., "grip": ..., ...}} changes that robot's status or
      command in that frame.
    double_release: frames in which truth.hold shows robots 0 and 1 released together.
    skip_truth / skip_sensor: frames (or (frame, robot)) left out, as a lost sample would be.
    late: (frame, robot) whose command/<robot> sample is recorded after the next frame's (the recorder
      hears the robots on different links, so this happens in real logs).
    lag: (robot, frames): every command/<robot> sample is recorded that many frames late (a starved
      recorder reads one link long after another); the rest are flushed at the end.
    commands: (frame, robot, command id, confirmation) COMMAND_LONGs up; acks: (frame, robot, command id,
      result) COMMAND_ACKs down. command_every > 0 adds a command with its ACK two frames later every so often.
    operator_hops: (robot, frame): that robot also releases at that frame, off its turn, for `release_frames`
      (an operator's HOP_TO), then engages; one per robot.
    release_grip_lag: for this many frames from each release the releasing robot stays RELEASING with its grip
      still reading ENGAGED (the truth shows it released), as a real robot's grip sensing does.
    command_fields: {(frame, robot): {...}} fields that override that frame's COMMAND_LONG on that robot's link
      (a broadcast's target_system 0, the recorder's link_check verdict).
    profile: the mission's profile, recorded on ground/profile; the team walks its terrain from payload.start
      to payload.goal (module docstring).
    sunk: (robot, frame, metres): from that frame on the robot's truth is that far below where it would be.
    relief: False puts the bodies on the terrain's mean plane (the old plane plant's truth).
    """
    options = _Options(robots, hop_frames, release_frames, overrides or {}, set(double_release), set(skip_truth),
                       set(skip_sensor), set(late), lag, _by_frame(commands), _by_frame(acks), command_every,
                       telemetry, dict(operator_hops), release_grip_lag, command_fields or {}, frames, profile, sunk,
                       relief)
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size, compression=compression)
        writer.start(profile="", library="craterhaul-synthetic")
        channels = _Channels(writer)
        mission = _MissionWriter(channels, options)
        for frame in range(frames):
            mission.frame(frame)
        mission.finish(frames, summary)
        writer.finish()
    return channels.sequence
