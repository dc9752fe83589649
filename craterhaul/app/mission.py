"""A whole mission in one process: the plant and every robot's flight software, in lockstep.

The order of one frame is the SIL's: the plant publishes frame k's sensors; every robot steps
on them with its peers' statuses and answers; the plant advances with the answers that are due
(those to frame k, or with a command delay of L frames those to frame k-L: `sim_hil.lockstep`), and
their statuses travel with the next frame. `run_mission` returns a `MissionResult` with the summary
and the time histories. `beliefs=` gives each robot its own model of the world (`fsw.belief`), and
`each_frame(plant, robots)` runs after every plant step, where the SIL's robots serve their uplink:
tests send operator requests (`RobotFlightSoftware.request_hop`) and read the plant's truth there.
With `[mavlink] upload_plan` the team flies the ground's plan as in the SIL: planned before the start by the
one function the SIL's ground uploads from (`ground.routes.team_missions`), each robot's mission rebuilt into
its route as on RUN_PLAN.

The profile's `[[faults]]` act at their sim time (docs/faults.md): the plant's through `sim_hil.faults.PlantFaults`,
the links' through `sim_hil.faults.StatusForwarding`, a model mismatch through the beliefs
(`fsw.belief.beliefs_for_faults`), and a robot killed or hung here, as the SIL's supervisor does it: the robot
stops answering (thrusters off, spines as they are, its status no longer reaching its peers), a hung one
answers again at its fault's end. Its peers see the gap as the SIL's robots do (a peer once heard and now
missing: links not ok, HOLD). Gone longer than `sil.robot_lost_after_s` of sim time it is lost, and the
mission ends `sil.loss_watch_s` later. The summary adds each outage's detection (every live peer saw it
missing) and hold (every one holding).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from craterhaul.checks import check_number
from craterhaul.faults import FaultKind, SilentPeers, acting_windows, outage_action, within_any
from craterhaul.messages import ActuatorCommand, RobotStatus, SensorFrame
from craterhaul.modes import Mode
from craterhaul.profile import Profile
from craterhaul.statics import initial_robot_positions
from fsw.belief import RobotBelief, beliefs_for_faults
from fsw.flight_software import RobotFlightSoftware
from fsw.link import route_from_mission
from ground.judge import ENDINGS, MissionJudge, ending, final_modes, summarise
from ground.outages import OutageWatch
from ground.routes import TeamMissions, team_missions
from sim_hil.faults import PlantFaults, StatusForwarding
from sim_hil.lockstep import CommandDelayLine, idle_command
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


def fly_the_plan(robots: list[RobotFlightSoftware], missions: TeamMissions) -> None:
    """Each robot flies its mission from the team plan, rebuilt as the SIL's robots rebuild the uploaded one
    on RUN_PLAN (`fsw.link.FlightCommandSink`: `route_from_mission` from its estimate, then the plan runs)."""
    for robot in robots:
        points, params = missions.missions[robot.robot]
        start = [float(v) for v in robot.estimator.position[:2]]
        robot.load_route(route_from_mission(robot.gait.robots, robot.robot, start, points, params))
        robot.operator_hold(False)


FrameHook = Callable[[Plant, list[RobotFlightSoftware]], None]


class FaultedTeam:
    """The robots as the supervisor and the links see them: who answers, what each hears, who is lost."""

    def __init__(self, profile: Profile, robots: list[RobotFlightSoftware]):
        self.profile, self.robots = profile, robots
        self.faults = list(profile.faults)
        # The robots a kill or hang may strike: only they are asked of the schedule each frame.
        stops = [f for f in self.faults if f.kind in (FaultKind.ROBOT_KILLED, FaultKind.ROBOT_HUNG)]
        self.may_stop = tuple(sorted({f.target for f in stops}))
        # Each such robot's windows [start, end) of not answering (`craterhaul.faults.answering`, kept as numbers).
        self._stopped_windows = {robot: acting_windows(f for f in stops if f.target == robot)
                                 for robot in self.may_stop}
        self.forwarding = StatusForwarding(profile)
        self.seen: list[set[int]] = [set() for _ in robots]
        self.silent = [SilentPeers(robot.robot) for robot in robots]
        self.gone_since: dict[int, float] = {}    # robot -> sim time it stopped answering
        self.lost_at: dict[int, float] = {}       # robot -> sim time it was declared lost
        self.outages = OutageWatch(len(robots))   # each stop of a robot: when it was seen and held (as the SIL's)
        self.events: list[tuple[float, int, str, str]] = []

    def step(self, frames: list[SensorFrame], statuses: dict[int, RobotStatus]):
        """Every answering robot steps on its frame and the statuses its links let through."""
        time_s = frames[0].time_s
        # Who answers this frame is settled first, as the SIL's plant settles it before it sends the frame.
        stopped = {robot for robot in self.may_stop if not self._answering(robot, time_s)}
        if not stopped and not self.forwarding.links and len(statuses) == len(self.robots):
            return self._step_calm(frames, statuses)
        views = self.forwarding.deliver(time_s, statuses, [robot.robot for robot in self.robots])
        commands: list[ActuatorCommand] = []
        new_statuses: dict[int, RobotStatus] = {}
        for robot, frame in zip(self.robots, frames, strict=True):
            if robot.robot in stopped:
                commands.append(idle_command(robot.robot, frame.frame))  # thrusters off, spines as they are
                continue
            peers = {i: status for i, status in views[robot.robot].items() if i != robot.robot}
            self.seen[robot.robot].update(peers)
            alive = [i in peers if i in self.seen[robot.robot] else True for i in range(len(self.robots))]
            alive[robot.robot] = True
            command, status = robot.step(frame, peers, links_ok=all(alive), alive=alive)
            commands.append(command)
            new_statuses[robot.robot] = status
            self._record_events(time_s, robot.robot,
                                robot.take_events() + self.silent[robot.robot].update(self.seen[robot.robot], alive))
        self.outages.on_truth(new_statuses, self.lost_at)
        return commands, new_statuses

    def _step_calm(self, frames: list[SensorFrame], statuses: dict[int, RobotStatus]):
        """`step` on a frame where every robot answers and every status reaches every peer (no robot stopped, no
        link fault in the run, and each robot's status in): each robot hears all its peers, so all are alive and its
        links ok. The same steps as `step` takes then, without the per-robot views it builds (most frames of
        most runs; 8% of a climb in one process went to them)."""
        time_s = frames[0].time_s
        commands: list[ActuatorCommand] = []
        new_statuses: dict[int, RobotStatus] = {}
        count = len(self.robots)
        for robot, frame in zip(self.robots, frames, strict=True):
            index = robot.robot
            peers = {i: status for i, status in statuses.items() if i != index}
            seen = self.seen[index]
            if len(seen) < count - 1:
                seen.update(peers)
            command, status = robot.step(frame, peers, links_ok=True, alive=[True] * count)
            commands.append(command)
            new_statuses[index] = status
            events = robot.take_events()
            silent = self.silent[index]
            if silent.silent:  # every peer heard again: SilentPeers says so
                events += silent.update(seen, [True] * count)
            self._record_events(time_s, index, events)
        self.outages.on_truth(new_statuses, self.lost_at)
        return commands, new_statuses

    def _record_events(self, time_s: float, robot: int, events: list[tuple[str, str]]) -> None:
        for severity, text in events:
            self.events.append((time_s, robot, severity, text))
            self.outages.on_robot_event(time_s, robot, text)

    def _answering(self, robot: int, time_s: float) -> bool:
        if robot in self.lost_at:
            return False
        if not within_any(self._stopped_windows[robot], time_s):
            if self.gone_since.pop(robot, None) is not None:
                self.outages.on_lockstep_event({"event": "resumed", "robot": robot, "time_s": time_s})
                self.events.append((time_s, robot, "INFO", f"robot {robot}: answering again"))
            return True
        if robot not in self.gone_since:
            self.gone_since[robot] = time_s
            self.outages.on_lockstep_event({"event": "outage", "robot": robot, "time_s": time_s,
                                            "action": outage_action(self.faults, robot, time_s)})
            self.events.append((time_s, robot, "WARNING", f"robot {robot}: stopped answering (fault)"))
        elif time_s - self.gone_since[robot] > self.profile.sil.robot_lost_after_s:
            self.lost_at[robot] = time_s
            self.outages.on_lockstep_event({"event": "lost", "robot": robot})
            self.events.append((time_s, robot, "CRITICAL", f"robot {robot}: LOST after "
                                f"sil.robot_lost_after_s = {self.profile.sil.robot_lost_after_s:g} s"))
            return False
        return False

    def robots_lost(self, time_s: float) -> int:
        """Robots lost at least `sil.loss_watch_s` ago: the survivors have been watched holding that long."""
        if not self.lost_at:
            return 0
        return sum(1 for at in self.lost_at.values() if time_s - at >= self.profile.sil.loss_watch_s)

    def fault_summary(self) -> dict:
        return {"faults": [dataclasses.asdict(f) for f in self.faults], **self.outages.summary(),
                "robots_lost": sorted(self.lost_at), "status_drops": self.forwarding.dropped}


def run_mission(profile: Profile, progress: Callable[[float, int, list[float], list[Mode]], None] | None = None,
                record_every: int = 10, *, beliefs: Sequence[RobotBelief] | None = None,
                each_frame: FrameHook | None = None) -> MissionResult:
    """The mission in lockstep; `progress(sim time, hops, payload position, modes)` every 500 frames;
    `beliefs`: one per robot (default: the profile's, or its model mismatches); `each_frame(plant, robots)`
    after every plant step."""
    check_number("record_every", record_every, 1, integer=True)  # 0 divides by zero, a negative records every frame
    began = time.perf_counter()
    plant = Plant(profile)
    beliefs = beliefs if beliefs is not None else beliefs_for_faults(profile)
    # Called with the profile alone when no beliefs are given: tests replace make_flight_software so.
    robots = make_flight_software(profile) if beliefs is None else make_flight_software(profile, beliefs)
    planning_began = time.perf_counter()
    plan = team_missions(profile) if profile.mavlink.upload_plan else None  # as the SIL's ground, before the start
    planning_s = time.perf_counter() - planning_began
    if plan is not None:
        fly_the_plan(robots, plan)
    team, plant_faults = FaultedTeam(profile, robots), PlantFaults(profile)
    frames = plant.sense_initial()
    statuses: dict[int, RobotStatus] = {}
    judge = MissionJudge(profile, plant.frame_period)
    delay_line = CommandDelayLine(len(robots), profile.simulation.command_delay_frames)
    times, robot_positions, payload_positions, phis, holds, tensions, modes = [], [], [], [], [], [], []
    frame_index = 0
    state = plant.dynamics.state[0]  # the plant's state row: stepped in place, so these views stay current
    payload_velocity = plant.dynamics.view("V")[0, :2]
    while True:
        commands, new_statuses = team.step(frames, statuses)
        due_commands, statuses = delay_line.push(commands, new_statuses)
        frames = plant_faults.step(plant, due_commands)
        if each_frame is not None:
            each_frame(plant, robots)
        team_modes = [r.mode for r in robots]
        if frame_index % record_every == 0:
            truth = plant.truth()
            times.append(truth.time_s)
            robot_positions.append(truth.robot_positions)
            payload_positions.append(truth.payload_position)
            phis.append(truth.payload_phi)
            holds.append(truth.hold)
            tensions.append(truth.tensions_n)
            modes.append(team_modes)
        if progress is not None and frame_index % 500 == 0:
            progress(plant.time_s, sum(r.hops_done for r in robots), plant.truth().payload_position,
                     [Mode(r.mode) for r in robots])
        frame_index += 1
        # A state turned non-finite ends the run, as the SIL's plant does (docs/endings.md). One sum is finite
        # whenever every value is (a sum that overflows only costs the full look); a dot product is the cheapest
        # such sum (a NaN or an infinity makes it non-finite; only squares above 1e308 overflow it).
        if not math.isfinite(state.dot(state)) and not np.isfinite(state).all():
            return _diverged(profile, plant, robots, frame_index, began, times, robot_positions, payload_positions,
                             phis, holds, tensions, modes, team)
        payload_vx, payload_vy = payload_velocity.tolist()
        if judge.observe(plant.time_s, math.hypot(payload_vx, payload_vy), plant.released_count,
                         team_modes, robots_lost=team.robots_lost(plant.time_s)):
            break
    truth = plant.truth()
    summary = summarise(profile, truth.payload_position, sum(r.hops_done for r in robots), judge.max_released,
                        truth.time_s, time.perf_counter() - began, judge.finished)
    summary["end"] = ending(judge.reason, summary["success"])  # the SIL's names for the same endings
    summary["end_message"] = ENDINGS[summary["end"]][1] if summary["end"] in ENDINGS else ""
    summary.update(_grip_counts(robots))
    summary["final_modes"] = final_modes({r.robot: r.mode for r in robots})  # as the SIL's summary.json
    solve_times = [t for r in robots for t in r.hop_solve_times]
    summary["hop_solve_ms_median"] = float(np.median(solve_times) * 1e3) if solve_times else None
    summary["seed"] = profile.mission.seed
    summary.update(team.fault_summary())
    if plan is not None:
        summary["plan"] = {"hops": len(plan.hop_order), "planner": plan.planner,
                           "turn_deg": round(plan.plan.turn_deg, 3), "planning_s": round(planning_s, 3)}
    return MissionResult(summary=summary, times=np.array(times), robot_positions=np.array(robot_positions),
                         payload_positions=np.array(payload_positions), payload_phi=np.array(phis),
                         hold=np.array(holds), tensions=np.array(tensions), modes=modes, events=team.events)


def _grip_counts(robots: list[RobotFlightSoftware]) -> dict[str, int]:
    """The team's failed grips and slips (the SIL's ground counts the same from the robots' statuses)."""
    return {"failed_grips": int(sum(r.failed_grips for r in robots)), "slips": int(sum(r.slips for r in robots))}


def _diverged(profile: Profile, plant, robots, frames: int, began: float, times, robot_positions, payload_positions,
              phis, holds, tensions, modes, team) -> MissionResult:
    """The run's end when the plant's state turned non-finite: a summary that is valid JSON (no NaN), the
    frame it happened at, and the series recorded up to it."""
    message = f"{ENDINGS['diverged'][1]} (frame {frames}, t = {plant.time_s:.3f} s)"
    summary = {"profile": profile.mission.name, "success": False, "end": "diverged", "end_message": message,
               "sim_time_s": float(plant.time_s), "wall_time_s": time.perf_counter() - began,
               "hops": int(sum(r.hops_done for r in robots)), "seed": profile.mission.seed,
               **_grip_counts(robots), "final_modes": final_modes({r.robot: r.mode for r in robots}),
               **team.fault_summary()}  # the faults that were acting, as every other ending says them
    return MissionResult(summary=summary, times=np.array(times), robot_positions=np.array(robot_positions),
                         payload_positions=np.array(payload_positions), payload_phi=np.array(phis),
                         hold=np.array(holds), tensions=np.array(tensions), modes=modes, events=team.events)
