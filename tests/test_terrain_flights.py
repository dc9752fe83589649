"""Regressions of issue 15's flown plans on terrain: the release's thrust, the landing hold along the local surface,
the goal formation where the payload settles on the ground itself, and the robots' margin off the map's edge."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from craterhaul.messages import RobotStatus, SensorFrame
from craterhaul.model import PhysicalConstants
from craterhaul.modes import GripState, Mode
from craterhaul.profile import load_profile
from craterhaul.terrain import terrain_from_profile
from fsw.controller import NO_THRUST, PRESS_FRACTION, HopController
from fsw.flight_software import RobotFlightSoftware

PROFILES = Path(__file__).resolve().parents[1] / "mission_profiles"
CRATER = load_profile(PROFILES / "crater_wall_traverse.toml")
PLANE = load_profile(PROFILES / "climb_up_15deg.toml")
CRATER_CONSTANTS = PhysicalConstants.from_profile(CRATER)


def _frame(time_s: float, tension: float, direction) -> SensorFrame:
    return SensorFrame(robot=0, frame=round(time_s * 50), time_s=time_s, imu_specific_force=[0.0, 0.0, 0.0],
                       spine_load_n=5.0, tether_tension_n=tension, tether_direction=list(direction), contact=True)


def _released_thrust(profile) -> np.ndarray:
    """Robot 0's thrust in the tick it commands its release on its first turn (its peers engaged and fresh)."""
    robot = RobotFlightSoftware(profile, 0)
    commander = robot.commander
    commander.settled_since_s = 0.0
    now = 10.0
    peers = {i: RobotStatus(robot=i, time_s=now, mode=Mode.GRIPPED, grip_state=GripState.ENGAGED, hops_done=0,
                            position=[0.0, 0.0, 0.0], position_sigma=[0.01] * 3) for i in (1, 2)}
    action = commander.step(_frame(now, 8.0, [0.6, -0.8, 0.0]), GripState.ENGAGED, peers)
    assert action == "release" and commander.mode is Mode.RELEASING
    return robot.controller.thrust


def test_a_robot_on_a_terrain_holds_thrust_from_its_release_on_and_on_the_plane_does_not():
    # Released with no thrust on the crater's wall, robots slid at ~2 m/s before their hop began (query 9).
    thrust = _released_thrust(CRATER)
    assert thrust is not NO_THRUST and np.linalg.norm(thrust) > 3.0
    assert _released_thrust(PLANE) is NO_THRUST  # the paper's release, unchanged


def test_the_holding_thrust_on_a_terrain_cancels_the_pull_along_the_local_surface_and_presses_along_its_normal():
    robot = RobotFlightSoftware(CRATER, 0)
    terrain, constants = robot.belief.terrain, robot.belief.constants
    where = np.array([7.75, 7.25, 0.0])  # a steep face of the crater (its normal 43 deg off the slope frame's)
    normal = np.array(terrain.normal_at(where[0], where[1]))
    assert normal[2] < 0.75  # steep here: the plane's hold would press along the wrong axis
    direction = np.array([0.3, -0.9, -0.2]) / np.linalg.norm([0.3, -0.9, -0.2])
    frame = _frame(1.0, 12.0, direction)
    robot.controller.hold(frame, where)
    pull = 12.0 * direction + constants.robot_mass * constants.gravity_vector
    net = robot.controller.thrust + pull
    tangential = net - (net @ normal) * normal
    np.testing.assert_allclose(tangential, 0.0, atol=1e-9)
    expected = PRESS_FRACTION * constants.robot_mass * (constants.gravity_vector @ normal) + min(pull @ normal, 0.0)
    assert net @ normal == pytest.approx(expected, abs=1e-9)


def test_the_goal_formation_settles_the_payload_at_the_goal_on_the_ground_itself():
    from ground.planner import PayloadStatics, payload_from_profile

    terrain = terrain_from_profile(CRATER)
    statics = PayloadStatics(terrain, payload_from_profile(CRATER))
    goal = tuple(CRATER.payload.goal[:2])
    averaged, heading = statics.formation(goal)
    settled, _ = statics.formation(goal, settled=True)
    rest, ok = statics.rest(settled, np.array([goal[0], goal[1], heading]))
    where, converged = statics.settle(settled, rest)
    assert ok and converged and np.hypot(*(where[:2] - goal)) < 1e-3
    # The disk-averaged formation's payload settles elsewhere on this wall: the miss the flights showed.
    rest, _ = statics.rest(averaged, np.array([goal[0], goal[1], heading]))
    assert np.hypot(*(statics.settle(averaged, rest)[0][:2] - goal)) > 0.02


def test_robots_keep_their_radius_off_the_maps_edge():
    from ground.planner import PayloadStatics, TeamSpace, payload_from_profile, settings_from_profile

    terrain = terrain_from_profile(CRATER)
    settings, payload = settings_from_profile(CRATER), payload_from_profile(CRATER)
    space = TeamSpace(terrain, 1, settings, payload, PayloadStatics(terrain, payload).pull)
    x0, x1, _, _ = terrain.extent
    y = 8.0
    inside = x1 - settings.robot_radius_m - 2 * terrain.cell_size_m
    assert not terrain.is_obstacle(inside, y) and not terrain.is_obstacle(x1 - 0.02, y)
    assert bool(space.robots_free(np.array([[inside, y]])))
    assert not bool(space.robots_free(np.array([[x1 - 0.02, y]])))  # the flight's landing error would leave the map


def test_the_team_starts_in_the_plans_start_formation_and_planner_and_robot_agree_on_a_landings_hold():
    """initial_robot_positions finds the profile's terrain itself (the plant's and the beliefs' call); the planner's
    hold need takes the tether in 3-D as the robot's landing check does, to a millinewton."""
    from craterhaul.statics import initial_robot_positions, rotated_nodes
    from ground.planner import PayloadStatics, payload_from_profile, team_endpoints

    terrain = terrain_from_profile(CRATER)
    start, _ = team_endpoints(CRATER, terrain)
    np.testing.assert_array_equal(initial_robot_positions(CRATER)[:, :2], start)
    statics = PayloadStatics(terrain, payload_from_profile(CRATER))
    rest, ok = statics.rest(start, statics.guess(start, tuple(CRATER.payload.start[:2])))
    assert ok
    hop = RobotFlightSoftware(CRATER, 0).controller.hop_optimizer
    nodes = rotated_nodes(CRATER.robots.attach_angles_deg, CRATER.payload.radius_m, rest[2]) + rest[:2]
    for robot in range(3):
        node = np.array([*nodes[robot], float(terrain.height(*rest[:2]))])
        target = np.array([*start[robot], float(terrain.height(*start[robot]))])
        need, _ = hop.landing_hold_need(target, node)
        assert statics.hold_need(start, robot, rest) == pytest.approx(need, abs=1e-3)


def test_a_hop_planned_again_to_the_landing_just_flown_to_is_a_retry():
    """The retry of a failed grip (the same landing again) asks the hop NLP for its retry's node models."""
    class Recorder:
        def __init__(self):
            self.retries = []

        def solve(self, start, target, node, landing_node=None, retry=False):
            self.retries.append(retry)
            raise RuntimeError("recorded")  # no plan needed

    recorder = Recorder()
    controller = HopController(CRATER_CONSTANTS, recorder, grip_actuation_s=0.1)
    for target in ([1.0, 2.0, 0.0], [1.0, 2.0, 0.0], [1.5, 2.0, 0.0]):
        with pytest.raises(RuntimeError, match="recorded"):
            controller.plan_hop(0.0, np.zeros(3), np.array(target), np.zeros(3), np.ones(3))
    assert recorder.retries == [False, True, False]
