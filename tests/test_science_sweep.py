"""The science API and the in-process fault paths no other test drove: bad arguments refused in one ValueError naming
them, faults that strike together or strike every grip, and invariants of the model (closed-form where there is one)."""

from __future__ import annotations

import copy
import dataclasses
import math
import re
from pathlib import Path

import numpy as np
import pytest

from craterhaul.app.mission import run_mission
from craterhaul.errors import UserError
from craterhaul.messages import ActuatorCommand, SensorFrame
from craterhaul.model import PhysicalConstants, build_step_function
from craterhaul.profile import load_profile, profile_from_dict, profile_to_dict
from craterhaul.statics import (
    SurfacePull,
    equilibrium_stretches,
    formation_slots,
    node_positions_body,
    payload_equilibrium,
    rest_penetration,
    unbalanced_pull,
)
from craterhaul.terrain import Terrain, tilted_plane
from fsw.belief import RobotBelief
from fsw.estimator import PositionEstimator
from fsw.gait import Gait
from fsw.grip_sensing import GripSensing
from fsw.navigation import Navigation
from sim_hil.faults import PlantFaults
from sim_hil.lockstep import idle_command
from sim_hil.plant import Plant, check_world

ROOT = Path(__file__).resolve().parents[1]
CLIMB = profile_to_dict(load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml"))
PROFILE = profile_from_dict(CLIMB)
CONSTANTS = PhysicalConstants.from_profile(PROFILE)
NODES = node_positions_body(PROFILE.robots.attach_angles_deg, PROFILE.payload.radius_m)
BEACONS = [[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 10.0, 0.0], [6.0, 10.0, 0.0]]
NAN, INF = math.nan, math.inf


def climb(faults: list[dict], time_limit_s: float = 20.0, seed: int = 1):
    data = copy.deepcopy(CLIMB)
    data["mission"]["time_limit_s"], data["mission"]["seed"] = time_limit_s, seed
    data["faults"] = faults
    return profile_from_dict(data)


class Capacities:
    """`each_frame` hook: every robot's grip capacity, frame by frame."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def __call__(self, plant, robots) -> None:
        self.rows.append(plant.dynamics.capacity[0].tolist())

    def of(self, robot: int) -> list[float]:
        return [row[robot] for row in self.rows]


# ------------------------------------------------------------------------------------------------
# Grip faults


def test_a_certain_grip_fail_empties_every_grip_caught_so_the_robot_gives_up_safe() -> None:
    """grip_fail with probability 1 on robot 0 from the start: its first hop's grip and every retry hold nothing, so
    after hop.max_attempts it is SAFE. (The profile's capacity is one constant: judged by a capacity that changed,
    a new grip drew the number the last one had and was never struck: the run climbed on to its time limit.)"""
    profile = climb([{"kind": "grip_fail", "target": 0, "start_s": 0.0, "magnitude": 1.0}])
    watch = Capacities()
    summary = run_mission(profile, each_frame=watch).summary
    assert watch.of(0)[0] == profile.grip.capacity_n  # the grip held at the start is not one caught meanwhile
    assert 0.0 in watch.of(0)
    assert summary["end"] == "a robot is SAFE" and not summary["success"]
    assert summary["failed_grips"] == profile.hop.max_attempts and summary["hops"] == 0


@pytest.mark.parametrize(("faults", "left"), [
    # Two drops on one robot at once compound: 40 N -> 20 -> 10.
    ([("grip_capacity_drop", 0.5), ("grip_capacity_drop", 0.5)], 0.25),
    # A fail that never draws true, listed first, leaves the drop after it to act.
    ([("grip_fail", 0.0), ("grip_capacity_drop", 0.5)], 0.5),
])
def test_two_grip_faults_on_one_robot_at_once_both_act(faults, left) -> None:
    profile = climb([{"kind": kind, "target": 2, "start_s": 3.0, "duration_s": 0.5, "magnitude": magnitude}
                     for kind, magnitude in faults], time_limit_s=4.0)
    watch = Capacities()
    run_mission(profile, each_frame=watch)
    assert min(watch.of(2)) == pytest.approx(left * profile.grip.capacity_n)


def test_a_grip_cut_below_its_load_slips_and_the_faults_count_the_slip() -> None:
    """Robot 2 gripped at rest, its spines cut to 1% (0.4 N, under the load they bear): one slip, the faults'."""
    profile = climb([{"kind": "grip_capacity_drop", "target": 2, "start_s": 0.1, "duration_s": 0.2,
                      "magnitude": 0.99}])
    plant, faults = Plant(profile), PlantFaults(profile)
    for frame in range(25):
        faults.step(plant, [idle_command(robot, frame) for robot in range(plant.robots)])
    assert plant.slips == [0, 0, 1] and faults.slips_caused == 1
    assert plant.truth().hold == [True, True, False]


# ------------------------------------------------------------------------------------------------
# Arguments nobody meant: one ValueError naming the argument and its value (no NaN, no hang, no wrong answer)


def _estimator(**changes):
    arguments = {"initial_position": [1.0, 1.0, 0.0], "dt": 0.02, "beacons": BEACONS, **changes}
    return PositionEstimator(arguments.pop("initial_position"), CONSTANTS.gravity_vector, arguments.pop("dt"),
                             arguments.pop("beacons"), imu_noise=0.05, range_noise=0.05, **arguments)


@pytest.mark.parametrize(("call", "named"), [
    (lambda: build_step_function(0, 1e-3, 20), "robots = 0"),
    (lambda: build_step_function(3, 0.0, 20), "dt = 0.0"),
    (lambda: build_step_function(3, -1e-3, 20), "dt = -0.001"),
    (lambda: build_step_function(3, NAN, 20), "dt = nan"),
    (lambda: rest_penetration(-1.0, CONSTANTS), "mass = -1.0"),
    (lambda: rest_penetration(NAN, CONSTANTS), "mass = nan"),
    (lambda: node_positions_body([60.0, 90.0, 120.0], 0.0), "radius = 0.0"),
    (lambda: node_positions_body([60.0, 90.0, 120.0], -1.0), "radius = -1.0"),
    (lambda: node_positions_body([60.0, NAN], 1.0), "attach_angles_deg = [60.0, nan]"),
    (lambda: equilibrium_stretches(np.array([[1.0, 0.0], [0.0, 0.0]]), CONSTANTS), "nodes[1] = [0.0, 0.0]"),
    (lambda: equilibrium_stretches(NODES, dataclasses.replace(CONSTANTS, tether_stiffness=0.0)),
     "tether_stiffness = 0.0"),
    (lambda: formation_slots(np.array([NAN, 2.0]), NODES, CONSTANTS), "payload_xy = [nan, 2.0]"),
    (lambda: payload_equilibrium(NODES + 3.0, NODES, CONSTANTS, SurfacePull.plane(CONSTANTS), (NAN, 2.0, 0.0)),
     "guess = [nan, 2.0, 0.0]"),
    (lambda: Gait([3.0, 2.0], [3.0, 8.0], 0.0, NODES, CONSTANTS), "step = 0.0"),
    (lambda: Gait([3.0, 2.0], [3.0, 8.0], -0.3, NODES, CONSTANTS), "step = -0.3"),
    (lambda: Gait([3.0, 2.0], [3.0, INF], 0.3, NODES, CONSTANTS), "goal = [3.0, inf]"),
    (lambda: _estimator(dt=0.0), "dt = 0.0"),
    (lambda: _estimator(initial_position=[NAN, 0.0, 0.0]), "initial_position = [nan, 0.0, 0.0]"),
    (lambda: _estimator(initial_sigma=-1.0), "initial_sigma = -1.0"),
    (lambda: _estimator().update_ranges([5.0, 6.0]), "ranges: 2 given for 4 beacons"),
    (lambda: GripSensing(1.0, CONSTANTS.gravity_vector, confirm_ticks=0), "confirm_ticks = 0"),
    (lambda: GripSensing(-1.0, CONSTANTS.gravity_vector), "robot_mass = -1.0"),
    (lambda: Terrain(np.zeros((3, 3)), 1.0).plane_coefficients(NAN, 1.0), "(nan, 1.0)"),
    (lambda: Terrain(np.zeros((3, 3)), 1.0).resting_height(1.0, 1.0, -1.0, CONSTANTS.gravity_vector, 1e5),
     "mass = -1.0"),
    (lambda: tilted_plane((1.0, 1.0), 0.1, 90.0), "slope_deg = 90.0"),
])
def test_a_meaningless_argument_is_one_value_error_naming_it(call, named) -> None:
    with pytest.raises(ValueError, match=re.escape(named)):
        call()


def test_a_nan_point_on_a_terrain_reads_nan_not_an_index_error() -> None:
    terrain = Terrain(np.arange(9.0).reshape(3, 3), 1.0)
    assert np.isnan(terrain.height(NAN, 1.0)) and np.isnan(terrain.relief_gradient(1.0, NAN)).all()
    heights = terrain.height(np.array([0.5, NAN]), np.array([0.5, 0.5]))
    assert heights[0] == pytest.approx(2.0) and np.isnan(heights[1])  # d = x + 3 y at (0.5, 0.5)


def test_a_frame_without_every_robots_command_is_refused_before_anything_moves() -> None:
    """The plant's thrust buffer keeps the last frame's values: a robot left out of a frame fired them on."""
    plant = Plant(PROFILE)
    plant.step([ActuatorCommand(0, 0, [0.0, 0.0, 10.0])] + [idle_command(robot) for robot in (1, 2)])
    state = plant.dynamics.state.copy()
    with pytest.raises(ValueError, match=re.escape("none for robot(s) [0]")):
        plant.step([idle_command(1, 1), idle_command(2, 1)])
    assert np.array_equal(plant.dynamics.state, state) and plant.frame == 1


def test_tethers_none_of_which_pulls_up_the_slope_are_refused_before_the_run() -> None:
    """Tethers across the slope leave the whole weight along it unbalanced: the team hopped after a sliding payload
    to the time limit. simulate and sil refuse such a profile in one line (check_world)."""
    data = copy.deepcopy(CLIMB)
    data["robots"]["attach_angles_deg"] = [0.0, 180.0, 0.0]
    across = profile_from_dict(data)
    weight = CONSTANTS.payload_mass * CONSTANTS.gravity * math.sin(CONSTANTS.slope)
    nodes = node_positions_body(across.robots.attach_angles_deg, across.payload.radius_m)
    assert unbalanced_pull(nodes, CONSTANTS) == pytest.approx(weight, rel=1e-6)
    assert unbalanced_pull(NODES, CONSTANTS) < 1e-6 * weight
    with pytest.raises(UserError, match=re.escape("robots.attach_angles_deg = [0.0, 180.0, 0.0]")):
        check_world(across)
    check_world(PROFILE)


# ------------------------------------------------------------------------------------------------
# Sensors that go NaN, and a robot on a beacon


def _frame(time_s: float, ranges=None, force=tuple(-CONSTANTS.gravity_vector), fix=None) -> SensorFrame:
    """A frame of a robot at rest off its spines (its accelerometer reads -f_g) with these readings."""
    return SensorFrame(robot=0, frame=int(round(time_s / 0.02)), time_s=time_s, imu_specific_force=list(force),
                       spine_load_n=0.0, tether_tension_n=0.0, tether_direction=[0.0, 1.0, 0.0], contact=False,
                       beacon_ranges=None if ranges is None else list(ranges),
                       payload_fix=None if fix is None else list(fix))


def test_a_reading_that_is_not_a_number_is_left_out_and_the_estimate_stays_finite() -> None:
    """A NaN range, IMU sample or payload fix made the EKF NaN for good; now each is dropped (counted), the range
    epoch as a dropout and the IMU as a coast on the velocity, and the good readings after it are used."""
    belief = RobotBelief.from_profile(PROFILE, 0)
    navigation = Navigation(belief, 0.02)
    start = navigation.estimator.position
    bad = [_frame(0.02, ranges=[NAN] * len(belief.beacons)), _frame(0.04, force=(NAN, 0.0, 0.0)),
           _frame(0.06, fix=[NAN, 1.0, 0.0])]
    for frame in bad:
        navigation.step(frame, grounded=False, engage_commanded=False, thrust=np.zeros(3))
    assert navigation.rejected_readings == 3
    assert np.isfinite(navigation.estimator.ekf.x).all() and np.isfinite(navigation.estimator.ekf.P).all()
    assert np.isfinite(navigation.payload_fix).all()
    # Coasting: no acceleration from a sample that is not one (the filter's velocity started at 0).
    assert np.allclose(navigation.estimator.position, start, atol=1e-9)


def test_a_robot_on_a_beacon_keeps_a_finite_estimate() -> None:
    """Range 0 to a beacon: its Jacobian row was 0/0, NaN in the whole estimate; now the other beacons fix it."""
    estimator = _estimator(initial_position=BEACONS[0])
    truth = np.array(BEACONS[0])
    estimator.update_ranges([float(np.linalg.norm(truth - beacon)) for beacon in np.array(BEACONS)])
    assert np.isfinite(estimator.ekf.x).all()
    assert np.linalg.norm(estimator.position - truth) < 0.01
