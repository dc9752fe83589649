"""The climbing gait: whose turn it is to hop, and where each robot lands.

One robot hops at a time, in id order, round after round. In round k the team draws the payload
to the waypoint R_k, k steps of `step_m` along the line from R_0 to the goal (or along the
planner's payload path when there is one); robot i lands at its formation slot for R_k (see
`craterhaul.statics.formation_slots`), so that once every robot of round k has landed the payload
rests at R_k. Everything here is a pure function of the mission, of the robot's believed constants
(`fsw.belief`: the slots are where it believes the tethers balance the payload) and of the peers' hop counts.
"""

from __future__ import annotations

import math

import numpy as np

from craterhaul.checks import check_number
from craterhaul.model import PhysicalConstants
from craterhaul.statics import equilibrium_stretches, formation_slots


class Gait:
    """Waypoints, slots and turns for a team of `robots` with tether nodes `nodes` (N x 2)."""

    def __init__(self, start, goal, step: float, nodes: np.ndarray, constants: PhysicalConstants,
                 path: list[list[float]] | None = None):
        self.start = np.asarray(start, dtype=float)[:2]
        self.goal = np.asarray(goal, dtype=float)[:2]
        for name, point in (("start", self.start), ("goal", self.goal)):
            if not np.isfinite(point).all():
                raise ValueError(f"{name} = {point.tolist()!r}: must be finite")
        check_number("step", step)  # 0 divides by zero, a negative step makes one round of it all
        self.nodes = np.asarray(nodes, dtype=float)
        self.robots = len(self.nodes)
        self.constants = constants
        self._stretches = equilibrium_stretches(self.nodes, constants)
        self.waypoints = self._make_waypoints(step, path)
        self.rounds = len(self.waypoints) - 1  # round k (1-based) draws the payload to waypoints[k]

    def _make_waypoints(self, step: float, path) -> np.ndarray:
        points = np.vstack([self.start, *(np.asarray(path, dtype=float)[:, :2] if path else []), self.goal])
        segments = np.linalg.norm(np.diff(points, axis=0), axis=1)
        total = float(segments.sum())
        rounds = max(1, math.ceil(total / step - 1e-9))
        distances = np.linspace(0, total, rounds + 1)
        cumulative = np.concatenate([[0], np.cumsum(segments)])
        return np.column_stack([np.interp(distances, cumulative, points[:, axis]) for axis in (0, 1)])

    @property
    def total_hops(self) -> int:
        return self.rounds * self.robots

    def landing(self, robot: int, round_index: int) -> np.ndarray:
        """Where `robot` lands in round `round_index` (1-based; 0: the start formation), as [x, y]."""
        _check_landing(robot, round_index, self.robots)
        waypoint = self.waypoints[min(round_index, self.rounds)]
        return formation_slots(waypoint, self.nodes, self.constants, self._stretches)[robot]

    def is_turn(self, robot: int, hops_done: list[int], alive: list[bool] | None = None) -> bool:
        """Robot's turn: every earlier live robot has done one hop more, every later one as many."""
        mine = hops_done[robot]
        if mine >= self.rounds:
            return False
        for other, count in enumerate(hops_done):
            if other == robot or (alive is not None and not alive[other]):
                continue
            expected = mine + 1 if other < robot else mine
            if count != expected:
                return False
        return True

    def finished(self, hops_done: list[int]) -> bool:
        # Every count at least the rounds, as one C call: this runs every tick a robot waits on its spines.
        return not hops_done or min(hops_done) >= self.rounds


def _check_landing(robot: int, index: int, robots: int) -> None:
    """A negative robot or round would index from the end: robot -1 is the last robot, round -5 five from the goal."""
    if not 0 <= robot < robots:
        raise ValueError(f"robot = {robot!r}: the team's robots are 0 to {robots - 1}")
    if index < 0:
        raise ValueError(f"round_index = {index!r}: must be >= 0")


class PlannedRoute:
    """A hop plan from the ground's planner: each robot's landings and the team's hop order.

    `landings[i]` is robot i's list of [x, y] (entry 0 its start); `hop_order` lists (robot,
    landing index) pairs, one robot moving at a time. Same interface as `Gait` for the executive.
    """

    def __init__(self, landings: list[list[list[float]]], hop_order: list[list[int]]):
        self.landings = [np.asarray(points, dtype=float) for points in landings]
        self.hop_order = [(int(robot), int(index)) for robot, index in hop_order]
        self.robots = len(self.landings)

    @property
    def total_hops(self) -> int:
        return len(self.hop_order)

    def landing(self, robot: int, hop_index: int) -> np.ndarray:
        _check_landing(robot, hop_index, self.robots)
        points = self.landings[robot]
        return points[min(hop_index, len(points) - 1)]

    def is_turn(self, robot: int, hops_done: list[int], alive: list[bool] | None = None) -> bool:
        step = sum(hops_done)
        return step < len(self.hop_order) and self.hop_order[step] == (robot, hops_done[robot] + 1)

    def finished(self, hops_done: list[int]) -> bool:
        return all(hops_done[i] >= len(self.landings[i]) - 1 for i in range(self.robots))
