"""Synthetic telemetry logs with the ground recorder's channel layout, for review tests and the benchmark.

`write_log` writes a plausible lockstep mission with mcap's own Writer: per frame one `truth`, and per
robot one `sensor/<i>` and one `command/<i>`, MAVLink telemetry at reduced rates, commands with their
ACKs, and the ground's summary. Robots take turns releasing (one at a time, the others engaged), so a
nominal log holds every invariant; the keyword arguments break them on purpose.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import orjson
from mcap.writer import CompressionType, Writer

from craterhaul.messages import PlantTruth, RobotInput, RobotOutput, json_schema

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


def write_log(path: str | Path, frames: int, robots: int = 3, *, hop_frames: int = 50, release_frames: int = 15,
              overrides: dict[tuple[int, int], dict[str, Any]] | None = None,
              double_release: Iterable[int] = (), skip_truth: Iterable[int] = (),
              skip_sensor: Iterable[tuple[int, int]] = (), late: Iterable[tuple[int, int]] = (),
              lag: tuple[int, int] | None = None,
              commands: Iterable[tuple[int, int, int, int]] = (), acks: Iterable[tuple[int, int, int, int]] = (),
              command_every: int = 0, telemetry: bool = True, summary: bool = True,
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
    """
    overrides = overrides or {}
    double, no_truth, no_sensor, delayed = set(double_release), set(skip_truth), set(skip_sensor), set(late)
    held_back: list[tuple[str, dict, int]] = []
    lagging: deque[tuple[int, tuple[str, dict, int]]] = deque()  # (frame to write it in, record)
    command_at: dict[int, list[tuple[int, int, int]]] = {}
    for frame, robot, command_id, confirmation in commands:
        command_at.setdefault(frame, []).append((robot, command_id, confirmation))
    ack_at: dict[int, list[tuple[int, int, int]]] = {}
    for frame, robot, command_id, result in acks:
        ack_at.setdefault(frame, []).append((robot, command_id, result))
    stream = open(path, "wb")  # noqa: SIM115 - closed at the end
    writer = Writer(stream, chunk_size=chunk_size, compression=compression)
    writer.start(profile="", library="craterhaul-synthetic")
    channels = _Channels(writer)
    truth_schema, input_schema, output_schema = json_schema(PlantTruth), json_schema(RobotInput), \
        json_schema(RobotOutput)
    base = [[3.0 + 1.0 * (i - (robots - 1) / 2), 10.0, 0.0] for i in range(robots)]
    hops = [0] * robots
    grip_state = ["ENGAGED"] * robots
    for frame in range(frames):
        time_s = round(frame * DT_S, 6)
        log_ns = START_NS + int(frame * DT_S * WALL_PER_SIM * 1e9)
        turn, phase = (frame // hop_frames) % robots, frame % hop_frames
        descent = 0.3 * (frame / (hop_frames * robots))
        released = [False] * robots
        grips = ["keep"] * robots
        if 5 <= phase < 5 + release_frames:
            released[turn] = True
            if phase == 5:
                grips[turn] = "release"
        if phase == 5 + release_frames:
            grips[turn] = "engage"
            hops[turn] += 1
        if frame in double:
            released[0] = released[1] = True
        positions = [[p[0], p[1] - descent - (0.15 if released[i] else 0.0), p[2]] for i, p in enumerate(base)]
        payload = [3.0, 8.0 - descent, 0.0]
        if frame not in no_truth:
            channels.write("truth", "PlantTruth", truth_schema, {
                "frame": frame, "time_s": time_s, "robot_positions": positions,
                "robot_velocities": [[0.0, -0.01, 0.0]] * robots, "payload_position": payload,
                "payload_velocity": [0.0, -0.01, 0.0], "payload_phi": 0.01 * (frame % 7),
                "hold": [not r for r in released], "tensions_n": [2.0 + 0.1 * (frame % 5)] * robots,
                "grip_loads_n": [0.0 if r else 3.0 for r in released], "capacities_n": [40.0] * robots}, log_ns)
        for robot in range(robots):
            if (frame, robot) not in no_sensor:
                channels.write(f"sensor/{robot}", "RobotInput", input_schema, {
                    "sensors": {"robot": robot, "frame": frame, "time_s": time_s,
                                "imu_specific_force": [0.01, 0.41, 1.53], "spine_load_n": 3.0,
                                "tether_tension_n": 2.0, "tether_direction": [-0.5, -0.86, 0.0], "contact": True,
                                "beacon_ranges": None, "payload_fix": None},
                    "peers": []}, log_ns + 1000)
        for robot in range(robots):
            change = overrides.get((frame, robot), {})
            grip_state[robot] = "RELEASED" if released[robot] else "ENGAGED"
            status = {"robot": robot, "time_s": time_s, "mode": "HOP" if released[robot] else "GRIPPED",
                      "grip_state": grip_state[robot], "hops_done": hops[robot],
                      "position": [positions[robot][0] + 0.002, positions[robot][1] - 0.003, 0.0],
                      "position_sigma": [0.007, 0.007, 0.02], "failed_grips": 0, "hold_reason": ""}
            command = {"robot": robot, "frame": frame, "thrust": [0.0, 0.0, 0.0], "grip": grips[robot]}
            for key, value in change.items():
                (command if key in command else status)[key] = value
            events = [["INFO", f"robot {robot} hop {hops[robot]} done"]] if grips[robot] == "engage" else []
            record = (f"command/{robot}", {"command": command, "status": status, "events": events},
                      log_ns + 2000 + robot)
            if (frame, robot) in delayed:
                held_back.append(record)
            elif lag is not None and robot == lag[0]:
                lagging.append((frame + lag[1], record))
            else:
                channels.write(record[0], "RobotOutput", output_schema, record[1], record[2])
        if frame - 1 >= 0 and held_back and held_back[0][1]["command"]["frame"] < frame:
            for topic, value, _ in held_back:
                channels.write(topic, "RobotOutput", output_schema, value, log_ns + 2500)
            held_back.clear()
        while lagging and lagging[0][0] <= frame:
            topic, value, _ = lagging.popleft()[1]
            channels.write(topic, "RobotOutput", output_schema, value, log_ns + 2600)
        if telemetry:
            for robot in range(robots):
                if frame % 5 == robot % 5:
                    _mavlink(channels, "down", robot, "LOCAL_POSITION_NED",
                             {"time_boot_ms": int(time_s * 1000), "x": positions[robot][1], "y": positions[robot][0],
                              "z": 0.0, "vx": 0.0, "vy": 0.0, "vz": 0.0, "sysid": robot + 1}, log_ns + 3000)
                if frame % 10 == 3:
                    _mavlink(channels, "down", robot, "GRIP_STATE",
                             {"time_boot_ms": int(time_s * 1000), "capacity": 40.0, "load": 3.0, "margin": 37.0,
                              "state": 1, "sysid": robot + 1}, log_ns + 3000)
                if frame % 50 == 7:
                    _mavlink(channels, "down", robot, "HEARTBEAT",
                             {"type": 10, "autopilot": 0, "base_mode": 133, "custom_mode": 2, "system_status": 4,
                              "mavlink_version": 3, "sysid": robot + 1}, log_ns + 3000)
        scheduled = list(command_at.get(frame, []))
        if command_every and frame % command_every == 11:
            scheduled.append((frame // command_every % robots, 511, 0))
            ack_at.setdefault(frame + 2, []).append((frame // command_every % robots, 511, 0))
        for robot, command_id, confirmation in scheduled:
            _mavlink(channels, "up", robot, "COMMAND_LONG",
                     {"target_system": robot + 1, "target_component": 1, "command": command_id,
                      "confirmation": confirmation, **{f"param{k}": 0.0 for k in range(1, 8)}, "sysid": 255},
                     log_ns + 4000)
        for robot, command_id, result in ack_at.get(frame, []):
            _mavlink(channels, "down", robot, "COMMAND_ACK",
                     {"command": command_id, "result": result, "progress": 0, "result_param2": 0,
                      "target_system": 255, "target_component": 190, "sysid": robot + 1}, log_ns + 5000)
    end_ns = START_NS + int(frames * DT_S * WALL_PER_SIM * 1e9)
    for _, (topic, value, _) in lagging:
        channels.write(topic, "RobotOutput", output_schema, value, end_ns - 1)
    if summary:
        channels.write("ground/summary", "summary", {"type": "object"},
                       {"profile": "synthetic", "success": True, "end": "complete", "goal_error_m": 0.01,
                        "hops": sum(hops)}, end_ns)
    writer.finish()
    stream.close()
    return channels.sequence
