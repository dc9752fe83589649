"""A whole mission in one process: the plant and every robot's flight software, in lockstep.

The order of one frame is the SIL's: the plant publishes frame k's sensors; every robot steps
on them with its peers' statuses and answers; the plant advances with the answers that are due
(those to frame k, or with a command delay of L frames those to frame k-L: `sim_hil.lockstep`), and
their statuses travel with the next frame. `run_mission` returns a `MissionResult` with the summary
and the time histories. `beliefs=` gives each robot its own model of the world (`fsw.belief`), and
`each_frame(plant, robots)` runs after every plant step, where the SIL's robots serve their uplink:
tests send operator requests (`RobotFlightSoftware.request_hop`) and read the plant's truth there.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from craterhaul.messages import RobotStatus
from craterhaul.modes import Mode
from craterhaul.profile import Profile
from craterhaul.statics import initial_robot_positions
from fsw.belief import RobotBelief
from fsw.flight_software import RobotFlightSoftware
from ground.judge import MissionJudge, final_modes, summarise
from sim_hil.lockstep import CommandDelayLine
from sim_hil.plant import Plant


@dataclass
class MissionResult:
    summary: dict
    times: np.ndarray
    robot_positions: np.ndarray     # (frames, N, 3)
    payload_positions: np.ndarray   # (frames, 3)
    payload_phi: np.ndarray
    hold: np.ndarray                # (frames, N) bool
    tensions: np.ndarray            # (frames, N)
    modes: list[list[Mode]] = field(default_factory=list)
    events: list[tuple[float, int, str, str]] = field(default_factory=list)


def make_flight_software(profile: Profile, beliefs: Sequence[RobotBelief] | None = None) -> list[RobotFlightSoftware]:
    """One flight software per robot: on the profile's belief from its formation slot, or on `beliefs[i]`."""
    count = profile.robots.count
    if beliefs is not None:
        if len(beliefs) != count:
            raise ValueError(f"beliefs: {len(beliefs)} given for robots.count = {count}")
        return [RobotFlightSoftware(profile, i, belief=beliefs[i]) for i in range(count)]
    starts = initial_robot_positions(profile)
    return [RobotFlightSoftware(profile, i, starts[i]) for i in range(count)]


FrameHook = Callable[[Plant, list[RobotFlightSoftware]], None]


def run_mission(profile: Profile, progress: Callable[[float, int, list[float], list[Mode]], None] | None = None,
                record_every: int = 10, *, beliefs: Sequence[RobotBelief] | None = None,
                each_frame: FrameHook | None = None) -> MissionResult:
    """The mission in lockstep; `progress(sim time, hops, payload position, modes)` every 500 frames;
    `beliefs`: one per robot (default: the profile's); `each_frame(plant, robots)` after every plant step."""
    began = time.perf_counter()
    plant = Plant(profile)
    # Called with the profile alone when no beliefs are given: tests replace make_flight_software so.
    robots = make_flight_software(profile) if beliefs is None else make_flight_software(profile, beliefs)
    frames = plant.sense_initial()
    statuses: dict[int, RobotStatus] = {}
    judge = MissionJudge(profile, plant.frame_period)
    delay_line = CommandDelayLine(len(robots), profile.simulation.command_delay_frames)
    times, robot_positions, payload_positions, phis, holds, tensions, modes = [], [], [], [], [], [], []
    events: list[tuple[float, int, str, str]] = []
    frame_index = 0
    while True:
        commands, new_statuses = [], {}
        for robot, frame in zip(robots, frames, strict=True):
            command, status = robot.step(frame, statuses)
            commands.append(command)
            new_statuses[robot.robot] = status
            for severity, text in robot.take_events():
                events.append((frame.time_s, robot.robot, severity, text))
        due_commands, statuses = delay_line.push(commands, new_statuses)
        frames = plant.step(due_commands)
        if each_frame is not None:
            each_frame(plant, robots)
        if frame_index % record_every == 0:
            truth = plant.truth()
            times.append(truth.time_s)
            robot_positions.append(truth.robot_positions)
            payload_positions.append(truth.payload_position)
            phis.append(truth.payload_phi)
            holds.append(truth.hold)
            tensions.append(truth.tensions_n)
            modes.append([s.mode for s in new_statuses.values()])
        if progress is not None and frame_index % 500 == 0:
            progress(plant.time_s, sum(r.hops_done for r in robots), plant.truth().payload_position,
                     [Mode(r.mode) for r in robots])
        frame_index += 1
        payload_vx, payload_vy = plant.dynamics.view("V")[0, :2].tolist()
        if judge.observe(plant.time_s, math.hypot(payload_vx, payload_vy), plant.released_count,
                         [r.mode for r in robots]):
            break
    truth = plant.truth()
    summary = summarise(profile, truth.payload_position, sum(r.hops_done for r in robots), judge.max_released,
                        truth.time_s, time.perf_counter() - began, judge.finished)
    summary["end"] = judge.reason
    summary["failed_grips"] = int(sum(r.failed_grips for r in robots))
    summary["final_modes"] = final_modes({r.robot: r.mode for r in robots})  # as the SIL's summary.json
    solve_times = [t for r in robots for t in r.hop_solve_times]
    summary["hop_solve_ms_median"] = float(np.median(solve_times) * 1e3) if solve_times else None
    summary["seed"] = profile.mission.seed
    return MissionResult(summary=summary, times=np.array(times), robot_positions=np.array(robot_positions),
                         payload_positions=np.array(payload_positions), payload_phi=np.array(phis),
                         hold=np.array(holds), tensions=np.array(tensions), modes=modes, events=events)
