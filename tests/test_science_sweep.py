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
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from test_faults import faulted
from test_interlock import _Watch
from test_model import energy_drift

from craterhaul.app.mission import run_mission
from craterhaul.errors import UserError
from craterhaul.messages import ActuatorCommand, SensorFrame
from craterhaul.model import PhysicalConstants, build_step_function
from craterhaul.modes import Mode
from craterhaul.profile import load_profile, profile_from_dict, profile_to_dict
from craterhaul.statics import (
    BALANCE_TOLERANCE,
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
from fsw.hop import HopPlan, analytic_minimum_effort
from fsw.navigation import Navigation
from sim_hil.batch import BatchDynamics
from sim_hil.faults import PlantFaults
from sim_hil.grip import MATERIALS, minimum_grip_angle, spine_capacity_n
from sim_hil.grip.capacity import effective_radius_um
from sim_hil.lockstep import idle_command
from sim_hil.plant import Plant, check_world
from sim_hil.sensors import build_sensor_function

ROOT = Path(__file__).resolve().parents[1]
CLIMB = profile_to_dict(load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml"))
PROFILE = profile_from_dict(CLIMB)
CONSTANTS = PhysicalConstants.from_profile(PROFILE)
NODES = node_positions_body(PROFILE.robots.attach_angles_deg, PROFILE.payload.radius_m)
BEACONS = [[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 10.0, 0.0], [6.0, 10.0, 0.0]]
NAN, INF = math.nan, math.inf


def climb(faults: list[dict], time_limit_s: float = 20.0, seed: int = 1):
    """The paper's climb with these faults, cut to `time_limit_s` (test_faults' builder, a shorter default)."""
    return faulted(faults, time_limit_s, seed)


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
    (lambda: Gait([3.0, 2.0], [3.0, 8.0], 0.3, NODES, CONSTANTS).landing(-1, 1), "robot = -1"),  # was robot 2's
    (lambda: Gait([3.0, 2.0], [3.0, 8.0], 0.3, NODES, CONSTANTS).landing(0, -5), "round_index = -5"),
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
    (lambda: build_sensor_function(3, 4, 0.0), "frame_period = 0.0"),
    (lambda: build_sensor_function(0, 4, 0.02), "robots = 0"),
    (lambda: analytic_minimum_effort(0.3, 0.0, 1.62), "duration = 0.0"),
    (lambda: HopPlan(np.linspace(0, 1.5, 4), np.zeros((4, 6)), np.zeros((3, 3)), 0.0, 1, 0.0).sample(NAN), "t = nan"),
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


# ------------------------------------------------------------------------------------------------
# Invariants


# Teams whose tethers all pull up the slope (attach angles in [10, 170] deg) and hold it: a node either side of
# straight up (its mirror image about 90 deg is added), on slopes of 1 to 40 deg.
teams = st.lists(st.floats(10.0, 170.0), min_size=1, max_size=4).map(lambda angles: [*angles, 180.0 - angles[0]])
slopes = st.floats(1.0, 40.0)


@settings(max_examples=60, deadline=None)
@given(angles=teams, slope_deg=slopes, mass=st.floats(1.0, 50.0), stiffness=st.floats(5.0, 200.0))
# Found by this test: a light payload on stiff tethers at 1 deg (a load of 1e-4 m) was left 1.1e-3 unbalanced
# while lsq_linear's tolerances were absolute (equilibrium_stretches now solves for e / |load|).
@example(angles=[79.0, 98.0, 124.0, 101.0], slope_deg=1.0, mass=1.0, stiffness=33.0)
def test_the_formation_holds_the_payload_in_static_equilibrium(angles, slope_deg, mass, stiffness) -> None:
    """Each robot stands radially out from its node at l_0 + e_i with e_i >= 0, so its tether pulls k e_i along the
    node's direction (no torque about the centre), and the pulls balance the weight along the slope (eq. 1 at rest,
    eq. 4's friction zero)."""
    constants = dataclasses.replace(CONSTANTS, slope=math.radians(slope_deg), payload_mass=mass,
                                    tether_stiffness=stiffness)
    nodes = node_positions_body(angles, 1.0)
    stretches = equilibrium_stretches(nodes, constants)
    assert (stretches >= 0).all()
    payload = np.array([3.0, 4.0])
    robots = formation_slots(payload, nodes, constants, stretches)
    lines = payload + nodes - robots  # from each robot to its node
    lengths = np.linalg.norm(lines, axis=1)
    np.testing.assert_allclose(lengths, constants.tether_rest_length + stretches, rtol=1e-12)
    pulls = (constants.tether_stiffness * stretches / lengths)[:, None] * lines  # on each robot, towards its node
    torque = nodes[:, 0] * -pulls[:, 1] - nodes[:, 1] * -pulls[:, 0]  # each node's arm x the pull on the payload
    weight = constants.payload_mass * constants.gravity_vector[:2]
    np.testing.assert_allclose(torque, 0.0, atol=1e-9 * stiffness)
    # The tethers pull the payload by -pulls: with the weight they sum to zero, to the bounded least squares'
    # precision (its regularisation's bias: BALANCE_TOLERANCE, which check_world uses too).
    np.testing.assert_allclose(-pulls.sum(axis=0) + weight, 0.0, atol=BALANCE_TOLERANCE * np.linalg.norm(weight))
    assert unbalanced_pull(nodes, constants, stretches) <= BALANCE_TOLERANCE * np.linalg.norm(weight)


@settings(max_examples=30, deadline=None)
@given(angles=teams, slope_deg=slopes)
def test_the_payload_under_its_formation_rests_where_the_formation_was_made_for(angles, slope_deg) -> None:
    """payload_equilibrium (damped Newton on the tethers, gravity and torsion) at the robots of formation_slots, from
    a guess 0.2 m off, returns to the waypoint the slots were made for: the two statics agree."""
    constants = dataclasses.replace(CONSTANTS, slope=math.radians(slope_deg))
    nodes = node_positions_body(angles, 1.0)
    robots = formation_slots(np.array([3.0, 4.0]), nodes, constants)
    x, y, phi, converged = payload_equilibrium(robots, nodes, constants, SurfacePull.plane(constants),
                                               (3.1, 3.8, 0.05))
    assert converged
    # One tether alone leaves phi free but for the torsion spring; the least-norm stretches are held to 1e-6.
    assert math.hypot(x - 3.0, y - 4.0) < 1e-4 and abs(phi) < 1e-4


radii = st.floats(0.5, 500.0)


@settings(max_examples=100, deadline=None)
@given(tip=radii, asperity=radii, larger=st.floats(1.01, 10.0), material=st.sampled_from(sorted(MATERIALS)))
def test_spine_capacity_grows_with_either_radius_and_stays_within_the_tips(tip, asperity, larger, material) -> None:
    """Eq. 7: R = 1 / (1/r_s + 1/r_a) grows with either radius and stays below both; eq. 6: f_max grows as R^2."""
    radius = float(effective_radius_um(tip, asperity))
    assert radius < min(tip, asperity)
    assert float(effective_radius_um(tip * larger, asperity)) > radius
    assert float(effective_radius_um(tip, asperity * larger)) > radius
    rock = MATERIALS[material]
    ratio = float(spine_capacity_n(radius * larger, rock)) / float(spine_capacity_n(radius, rock))
    assert ratio == pytest.approx(larger**2, rel=1e-12)


@settings(max_examples=100, deadline=None)
@given(load=st.floats(-80.0, 80.0), more=st.floats(0.1, 5.0), friction=st.floats(0.0, 2.0))
def test_a_steeper_pull_or_less_friction_asks_for_a_steeper_face(load, more, friction) -> None:
    """Eq. 5: psi_min = psi_load + arccot(mu) grows with the pull's angle and falls as the friction grows."""
    base = minimum_grip_angle(math.radians(load), friction)
    assert minimum_grip_angle(math.radians(min(load + more, 89.9)), friction) >= base
    assert minimum_grip_angle(math.radians(load), friction + more) < base


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), height=st.floats(0.05, 0.5), spread=st.floats(1.6, 2.6))
def test_energy_is_conserved_with_damping_off_from_any_start(seed, height, spread) -> None:
    """Velocity Verlet with every damper and the friction off, from random velocities of robots above the slope on
    taut or slack tethers: over 2 s the mechanical energy drifts under 1e-3 of the kinetic energy that moved."""
    constants = CONSTANTS.without_dissipation()
    system = BatchDynamics(3, 1, 1e-3, 10, "verlet")
    system.constants[0] = constants.as_vector()
    system.nodes[0] = NODES
    rng = np.random.default_rng(seed)
    system.view("r")[0] = np.column_stack([NODES * spread + [3.0, 4.0], np.full(3, height)])
    system.view("v")[0] = rng.normal(0, 0.4, (3, 3))
    system.view("R")[0] = [3.0, 4.0, 0.0]
    system.view("V")[0] = [*rng.normal(0, 0.2, 2), 0.0]
    system.view("omega")[0] = rng.normal(0, 0.3)
    system.view("hold")[0] = 0.0
    _, drift, kinetic_scale = energy_drift(system, constants, 200)
    assert kinetic_scale > 0.01
    assert drift < 1e-3 * kinetic_scale


def test_same_seed_same_grip_draws_and_another_seed_other_ones() -> None:
    """The basalt climb draws every grip's capacity from the surface model: one seed, one sequence."""
    data = profile_to_dict(load_profile(ROOT / "mission_profiles" / "climb_up_15deg_basalt.toml"))

    def capacities(seed: int) -> list[float]:
        data["mission"]["seed"] = seed
        plant = Plant(profile_from_dict(data))
        return [plant._draw_capacity(plant._grip_rng) for _ in range(20)]

    assert capacities(5) == capacities(5) != capacities(6)


# ------------------------------------------------------------------------------------------------
# Thrust faults


def test_a_robot_whose_thrust_dies_mid_hop_does_not_count_the_hop_it_fell_from() -> None:
    """Robot 0's thrusters give nothing from 1.6 s, 0.4 s into its first hop: it falls and grips 2.5 m from its
    landing. That hop (and each retry's) counted as done, so the team went on to the time limit with a wrong
    formation and a hop count of hops never flown; now the miss is said and the hop flown again, and the robot is
    SAFE after hop.max_attempts misses or failed grips."""
    profile = climb([{"kind": "thruster_weak", "target": 0, "start_s": 1.6, "magnitude": 1.0}], time_limit_s=60.0)
    result = run_mission(profile)
    summary = result.summary
    assert summary["end"] == "a robot is SAFE" and summary["hops"] == 0 and summary["final_modes"]["0"] == "SAFE"
    misses = [text for _, robot, severity, text in result.events if robot == 0 and "not counted" in text]
    assert misses and all(severity == "WARNING" for _, robot, severity, text in result.events if text in misses)
    assert float(misses[0].split(" m from ")[0].rsplit(" ", 1)[1]) > 2.0


def test_thrusters_dead_on_every_robot_from_the_start_give_up_safe_with_no_hop_counted() -> None:
    profile = climb([{"kind": "thruster_stuck_off", "target": robot, "start_s": 0.0} for robot in range(3)])
    summary = run_mission(profile).summary
    assert summary["end"] == "a robot is SAFE" and summary["hops"] == 0 and summary["max_released_at_once"] == 1


def test_an_operator_hop_that_lands_far_from_its_point_is_held_not_counted_as_a_missed_landing() -> None:
    """The missed-landing rule is the gait's: an operator HOP_TO holds where it landed, whatever the miss. With its
    thruster dead, robot 0 asked to hop 1.2 m across the slope slides down on its tether and grips 2 m away."""
    asked: dict[int, tuple[float, float]] = {}

    def hop_across(robots) -> dict[int, str]:
        x, y, _ = robots[0].estimator.position
        asked[0] = (float(x) - 1.2, float(y))
        return {0: robots[0].request_hop(*asked[0])}

    profile = climb([{"kind": "thruster_stuck_off", "target": 0, "start_s": 0.0}], time_limit_s=12.0)
    watch = _Watch(lambda plant, robots: plant.time_s >= 0.3 and robots[0].mode is Mode.GRIPPED, hop_across)
    result = run_mission(profile, each_frame=watch)
    assert watch.answers == {0: ""}  # queued
    landed = result.robot_positions[-1][0][:2]
    assert math.dist(landed, asked[0]) > 1.5  # a gait hop landing here would be a miss
    texts = [text for _, robot, _, text in result.events if robot == 0]
    assert "robot 0: operator hop done, holding" in texts and not any("not counted" in t for t in texts)
    assert result.summary["final_modes"]["0"] == "HOLD" and result.summary["end"] == "time limit"


# ------------------------------------------------------------------------------------------------
# The in-process runner


def test_a_run_that_diverges_under_a_fault_still_says_its_faults_in_valid_json() -> None:
    import json

    profile = climb([{"kind": "beacon_bias", "target": 0, "start_s": 0.0, "magnitude": 0.1}], time_limit_s=5.0)

    def blow_up(plant, robots) -> None:
        if plant.time_s > 0.5:
            plant.dynamics.state[0][0] = math.nan  # as a blown-up integration would leave it

    summary = run_mission(profile, each_frame=blow_up).summary
    assert summary["end"] == "diverged" and summary["faults"][0]["kind"] == "beacon_bias"
    assert summary["robots_lost"] == [] and summary["outages"] == []
    json.dumps(summary, allow_nan=False)


@pytest.mark.parametrize("every", [0, -1, 2.5])
def test_a_record_interval_that_is_not_a_whole_number_of_frames_is_refused(every) -> None:
    with pytest.raises(ValueError, match=re.escape(f"record_every = {every!r}")):
        run_mission(PROFILE, record_every=every)


# ------------------------------------------------------------------------------------------------
# Fault windows


def _readings(profile, frames: int) -> list[tuple[float, float]]:
    """(sim time, robot 0's spine load reading) of each frame of a gripped team at rest, through the plant's faults."""
    plant, faults = Plant(profile), PlantFaults(profile)
    out = []
    for frame in range(frames):
        sensed = faults.step(plant, [idle_command(robot, frame) for robot in range(plant.robots)])
        out.append((sensed[0].time_s, sensed[0].spine_load_n))
    return out


def test_a_fault_window_holds_its_duration_in_frames_whatever_the_rounding_of_its_end() -> None:
    """0.2 + 0.1 is 0.30000000000000004, above frame 15's time 0.3: the window held six 50 Hz frames, not five."""
    profile = climb([{"kind": "load_cell_stuck", "target": 0, "start_s": 0.2, "duration_s": 0.1}])
    readings = _readings(profile, 20)
    assert round(readings[9][0], 2) == 0.2  # the frame ending at 0.2 s: the window's first
    stuck = [time_s for time_s, load in readings if load == readings[9][1]]
    assert [round(t, 2) for t in stuck] == [0.2, 0.22, 0.24, 0.26, 0.28]


def test_a_second_stuck_load_cell_repeats_its_own_first_reading() -> None:
    """Two load_cell_stuck windows on one robot: the second repeated the first one's reading (kept by robot)."""
    profile = climb([{"kind": "load_cell_stuck", "target": 0, "start_s": 0.2, "duration_s": 0.1},
                     {"kind": "load_cell_stuck", "target": 0, "start_s": 0.6, "duration_s": 0.1}])
    readings = dict((round(t, 2), load) for t, load in _readings(profile, 40))
    assert readings[0.62] == readings[0.6] != readings[0.2] == readings[0.28]
    assert readings[0.58] != readings[0.6]  # noise: each frame's reading differs


class Released:
    """`each_frame` hook: the most robots off their grips in any frame, by the plant's truth."""

    def __init__(self) -> None:
        self.most = 0

    def __call__(self, plant, robots) -> None:
        self.most = max(self.most, plant.released_count)


@pytest.mark.parametrize(("faults", "released"), [
    # Robot 1's grip cut while robot 0 is in its first hop (1.2 to 2.7 s): two off their grips at once.
    ([{"kind": "grip_capacity_drop", "target": 1, "start_s": 1.8, "duration_s": 0.3, "magnitude": 0.99}], 2),
    # Every robot's grip cut at once, all three gripped: the whole team slips.
    ([{"kind": "grip_capacity_drop", "target": robot, "start_s": 3.0, "duration_s": 0.5, "magnitude": 0.99}
      for robot in range(3)], 3),
])
def test_slips_mid_hop_and_on_every_robot_at_once_are_reported_as_the_truth_had_them(faults, released) -> None:
    watch = Released()
    summary = run_mission(climb(faults, time_limit_s=12.0), each_frame=watch).summary
    assert watch.most == released == summary["max_released_at_once"]
    assert summary["slips"] >= len(faults) and summary["hops"] >= 3  # the team gripped again and climbed on


def test_numpy_integers_are_integers_to_the_argument_checks() -> None:
    """One rule for every argument (craterhaul.checks.check_number): a count from numpy is a count."""
    GripSensing(1.0, CONSTANTS.gravity_vector, confirm_ticks=np.int64(5))
    build_sensor_function(np.int64(3), np.int64(4), np.float64(0.02))
    with pytest.raises(ValueError, match="confirm_ticks = True"):  # a bool is no count
        GripSensing(1.0, CONSTANTS.gravity_vector, confirm_ticks=True)
