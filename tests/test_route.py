"""Flying the ground's plan: profile -> per-robot routes (ground.routes), rebuilt as the MAVLink upload rebuilds
them (fsw.link.route_from_mission), and flown in-process over the terrain the robots believe."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from craterhaul.profile import load_profile
from craterhaul.statics import rest_penetration
from fsw.link import route_from_mission
from ground.gcs import plan_items
from ground.routes import FORMATION_TOLERANCE_M, from_the_robots_start

PROFILES = Path(__file__).resolve().parents[1] / "mission_profiles"

# A team plan of 3 robots: landings per robot (entry 0 the start), and a hop order that is not id order.
LANDINGS = [[[0.0, 0.0], [0.1, 0.3], [0.2, 0.6]],
            [[1.0, 0.0], [1.0, 0.3], [1.1, 0.6]],
            [[2.0, 0.0], [1.9, 0.3], [1.8, 0.6]]]
HOP_ORDER = [[2, 1], [0, 1], [1, 1], [1, 2], [2, 2], [0, 2]]


def test_the_uploaded_missions_give_each_robot_its_landings_in_the_plans_hop_order():
    missions = plan_items(LANDINGS, HOP_ORDER)
    routes = [route_from_mission(3, robot, LANDINGS[robot][0], *missions[robot]) for robot in range(3)]
    hops_done = [0, 0, 0]
    for robot, index in HOP_ORDER:
        turns = [r for r in range(3) if routes[r].is_turn(r, hops_done)]
        assert turns == [robot]  # one robot at a time, the plan's
        np.testing.assert_array_equal(routes[robot].landing(robot, hops_done[robot] + 1), LANDINGS[robot][index])
        assert not any(route.finished(hops_done) for route in routes)
        hops_done[robot] += 1
    assert all(route.finished(hops_done) for route in routes)


def test_a_robot_away_from_the_plans_start_formation_hops_there_first_in_the_first_rounds_order():
    starts = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, -0.5]])  # robot 2 starts 0.5 m from the plan's start
    landings, order = from_the_robots_start(starts, LANDINGS, HOP_ORDER)
    assert order == [[2, 1]] + [[robot, index + (robot == 2)] for robot, index in HOP_ORDER]
    assert landings[2] == [[2.0, -0.5], *LANDINGS[2]] and landings[:2] == LANDINGS[:2]
    # In hops of at most max_hop_m: 0.5 m in two rounds of 0.25 m, robot 2 the only one moving.
    landings, order = from_the_robots_start(starts, LANDINGS, HOP_ORDER, max_hop_m=0.3)
    assert order[:2] == [[2, 1], [2, 2]] and order[2:] == [[r, i + 2 * (r == 2)] for r, i in HOP_ORDER]
    np.testing.assert_allclose(landings[2][:3], [[2.0, -0.5], [2.0, -0.25], [2.0, 0.0]])
    near = starts.copy()
    near[2] = [2.0, -FORMATION_TOLERANCE_M * 0.9]
    assert from_the_robots_start(near, LANDINGS, HOP_ORDER) == (LANDINGS, HOP_ORDER)


def _with_the_plan(name: str):
    profile = load_profile(PROFILES / f"{name}.toml")
    return dataclasses.replace(profile, mavlink=dataclasses.replace(profile.mavlink, upload_plan=True))


class TerrainWatch:
    """Every frame, from the plant's truth: robots and payload off obstacle cells and not deeper below the
    surface than contact allows (here three times the payload's static Hertz penetration). Each frame's bodies
    are recorded as the mission flies and checked together after it (the terrain's lookups take arrays: one
    call for every frame, not four bodies times three lookups per frame, which cost more than the mission)."""

    def __init__(self, profile) -> None:
        self.allowed_depth_m = None
        self.terrain = None
        self.times: list[float] = []
        self.bodies: list[list[list[float]]] = []  # per frame: each robot's position, then the payload's

    def __call__(self, plant, robots) -> None:
        if self.allowed_depth_m is None:
            self.terrain = plant.terrain
            self.allowed_depth_m = 3 * rest_penetration(plant.constants.payload_mass, plant.constants)
        truth = plant.truth()
        self.times.append(truth.time_s)
        self.bodies.append([*truth.robot_positions, truth.payload_position])

    def _depths_and_breaks(self) -> tuple[np.ndarray, np.ndarray]:
        bodies = np.asarray(self.bodies, dtype=float).reshape(len(self.bodies), -1, 3)
        x, y, z = bodies[..., 0], bodies[..., 1], bodies[..., 2]
        normal = self.terrain.surface_normal(x, y)
        depth = (self.terrain.height(x, y) - z) * normal[..., 2]  # (0, 0, d - z) . n
        return depth, self.terrain.is_obstacle(x, y) | (depth > self.allowed_depth_m)

    @property
    def breaks(self) -> list[tuple[float, str, float, float]]:
        """(sim time, body, x, y) of every body on an obstacle cell or too deep, in frame order."""
        if not self.bodies:
            return []
        _, broken = self._depths_and_breaks()
        names = [*(["robot"] * (len(self.bodies[0]) - 1)), "payload"]
        return [(self.times[frame], names[body], *map(float, self.bodies[frame][body][:2]))
                for frame, body in zip(*np.nonzero(broken), strict=True)]

    @property
    def deepest_m(self) -> float:
        return float(np.nanmax(self._depths_and_breaks()[0], initial=0.0)) if self.bodies else 0.0


@pytest.mark.slow
@pytest.mark.parametrize("name, turn_deg", [("valley_turn", 60.0), ("crater_wall_traverse", 0.0)])
def test_simulate_flies_the_plan_to_the_goal_without_a_terrain_break(name, turn_deg):
    from craterhaul.app.mission import run_mission

    profile = _with_the_plan(name)
    watch = TerrainWatch(profile)
    result = run_mission(profile, each_frame=watch)
    summary = result.summary
    assert summary["success"], summary["end"]
    assert summary["goal_error_m"] <= profile.mission.goal_tolerance_m
    assert abs(summary["plan"]["turn_deg"]) >= turn_deg  # valley_turn: the formation turned with the route
    assert summary["hops"] == summary["plan"]["hops"]
    assert watch.breaks == [], f"first terrain break: {watch.breaks[0]} (deepest {watch.deepest_m:.4f} m)"
