"""Flight software components: estimator consistency, grip sensing hysteresis, release interlock."""

from __future__ import annotations

import numpy as np
import pytest

from craterhaul.app.mission import make_flight_software
from craterhaul.messages import RobotStatus, SensorFrame
from craterhaul.modes import GripState, Mode
from craterhaul.profile import profile_from_dict
from fsw.belief import RobotBelief
from fsw.controller import RAMP_MARGIN_S, THRUST_RAMP_S, HopController
from fsw.flight_software import RobotFlightSoftware
from fsw.grip_sensing import ENGAGED, RELEASED, SLIPPING, GripSensing
from sim_hil.plant import Plant

PROFILE = profile_from_dict({"mission": {"time_limit_s": 40.0}})


def test_estimator_tracks_the_truth_within_its_own_three_sigma():
    plant = Plant(PROFILE)
    robots = make_flight_software(PROFILE)
    frames, statuses = plant.sense_initial(), {}
    inside, total, worst = 0, 0, 0.0
    for _ in range(int(30.0 / plant.frame_period)):
        commands, new = [], {}
        for robot, frame in zip(robots, frames, strict=True):
            command, status = robot.step(frame, statuses)
            commands.append(command)
            new[robot.robot] = status
        statuses = new
        # The estimates are of the time of the frame just sensed: compare before the plant moves on.
        truth = np.asarray(plant.truth().robot_positions)
        frames = plant.step(commands)
        for robot in robots:
            error = np.abs(robot.estimator.position[:2] - truth[robot.robot, :2])
            sigma = robot.estimator.sigma[:2]
            inside += int(np.all(error <= 3 * sigma))
            total += 1
            worst = max(worst, float(error.max()))
    assert sum(r.hops_done for r in robots) >= 4  # the estimate was exercised in flight too
    assert inside / total >= 0.95
    assert worst < 0.08


def _sensing() -> GripSensing:
    return GripSensing(1.0, [0.0, -0.42, -1.56], confirm_ticks=5)


def test_grip_sensing_needs_evidence_for_several_ticks_to_change():
    grip = _sensing()
    held = dict(engage_commanded=True, tension=3.0, direction=[0.0, -1.0, 0.0], thrust=[0, 0, 0], contact=True)
    for _ in range(10):
        assert grip.update(spine_load=3.4, speed=0.0, **held) == ENGAGED
    # One noisy sample of a slack load cell does not flip the state.
    assert grip.update(spine_load=0.0, speed=0.0, **held) == ENGAGED
    assert grip.update(spine_load=3.4, speed=0.0, **held) == ENGAGED
    # A lasting loss of load while still commanded engaged: SLIPPING, then RELEASED.
    states = [grip.update(spine_load=0.1, speed=0.2, **held) for _ in range(12)]
    assert SLIPPING in states and states[-1] == RELEASED
    assert states.index(SLIPPING) >= 4


def test_release_is_held_back_while_a_peer_is_not_engaged():
    plant = Plant(PROFILE)
    robots = make_flight_software(PROFILE)
    frames = plant.sense_initial()
    robot = robots[0]

    def peers(grip_state: str) -> dict[int, RobotStatus]:
        # Statuses of the frame before, as the lockstep delivers them (an older one would hide a release).
        return {i: RobotStatus(i, frames[0].time_s - plant.frame_period, "GRIPPED",
                               grip_state if i == 2 else ENGAGED, 0, [0, 0, 0], [0, 0, 0]) for i in (1, 2)}

    actions = []
    for _ in range(200):  # 4 s: well past the settle time
        command, status = robot.step(frames[0], peers(SLIPPING))
        actions.append(command.grip)
        assert status.mode is Mode.GRIPPED and status.grip_state is GripState.ENGAGED  # the kernel's enums
        frames = plant.step([command] + [type(command)(robot=i, frame=0, thrust=[0, 0, 0]) for i in (1, 2)])
    assert "release" not in actions and robot.mode == "GRIPPED"
    for _ in range(100):
        command, _ = robot.step(frames[0], peers(ENGAGED))
        actions.append(command.grip)
        frames = plant.step([command] + [type(command)(robot=i, frame=0, thrust=[0, 0, 0]) for i in (1, 2)])
    assert "release" in actions  # its turn, and every other robot engaged


def test_range_update_equals_filterpys_own_extended_kalman_update():
    import copy

    from fsw.estimator import PositionEstimator

    beacons = [[0.0, 12.0, 1.0], [6.0, 12.0, 1.5], [-6.0, 12.0, 0.5], [0.0, -4.0, 1.0]]
    ours = PositionEstimator([1.0, 2.0, 0.0], [0.0, -2.5, -9.5], 0.02, beacons, imu_noise=0.05, range_noise=0.05)
    rng = np.random.default_rng(3)
    for _ in range(20):
        ours.predict(rng.normal(0.0, 1.0, 3) + [0.0, 2.5, 9.5])
        reference = copy.deepcopy(ours.ekf)
        ranges = ours._ranges(reference.x) + rng.normal(0.0, 0.05, 4)
        reference.update(ranges, ours._range_jacobian, ours._ranges)
        ours.update_ranges(ranges)
        np.testing.assert_allclose(ours.ekf.x, reference.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ours.ekf.P, reference.P, rtol=0, atol=1e-14)
        np.testing.assert_allclose(ours.ekf.K, reference.K, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ours.ekf.y, reference.y, rtol=0, atol=1e-12)


def test_a_thrust_that_is_not_finite_is_never_fired(monkeypatch):
    plant = Plant(PROFILE)
    robots = make_flight_software(PROFILE)
    frames = plant.sense_initial()
    robot = robots[0]
    def engaged() -> dict[int, RobotStatus]:
        return {i: RobotStatus(i, frames[0].time_s - plant.frame_period, "GRIPPED", ENGAGED, 0, [0, 0, 0], [0, 0, 0])
                for i in (1, 2)}

    for _ in range(400):
        command, _ = robot.step(frames[0], engaged())
        if robot.mode == "THRUSTING":
            break
        frames = plant.step([command] + [type(command)(robot=i, frame=0, thrust=[0, 0, 0]) for i in (1, 2)])
    assert robot.mode == "THRUSTING"
    robot.take_events()
    nan = np.full(3, np.nan)
    monkeypatch.setattr(type(robot.plan), "sample", lambda plan, t: (nan, nan, nan))  # a diverged plan
    command, _ = robot.step(frames[0], engaged())
    assert command.thrust == [0.0, 0.0, 0.0] and command.grip == "engage" and robot.mode == "SAFE"
    assert [severity for severity, _ in robot.take_events()] == ["CRITICAL"]


def test_the_controller_holds_against_tether_and_slope_then_ramps_the_thrust_off_linearly():
    constants = RobotBelief.from_profile(PROFILE, 0).constants
    controller = HopController(constants, hop_optimizer=None, grip_actuation_s=0.1)
    frame = SensorFrame(robot=0, frame=0, time_s=0.0, imu_specific_force=[0.0, 0.0, 0.0], spine_load_n=0.0,
                        tether_tension_n=4.0, tether_direction=[0.6, -0.8, 0.0], contact=True)
    controller.hold(frame)
    holding = controller.thrust.copy()
    weight = constants.robot_mass * constants.gravity_vector
    # In the plane, thrust + tether + weight = 0; along the normal it presses with half the normal weight.
    np.testing.assert_allclose(holding[:2] + 4.0 * np.array([0.6, -0.8]) + weight[:2], 0.0, atol=1e-12)
    assert holding[2] == pytest.approx(0.5 * weight[2])
    ramp_start = 0.1 + RAMP_MARGIN_S
    assert controller.ramp_off(ramp_start, frame) == 0.0
    np.testing.assert_allclose(controller.thrust, holding, atol=1e-12)
    assert controller.ramp_off(ramp_start + THRUST_RAMP_S / 4, frame) == pytest.approx(0.25)
    np.testing.assert_allclose(controller.thrust, 0.75 * holding, atol=1e-12)
    _, finite = controller.burn(0.02)
    assert finite and controller.impulse_used_n_s == pytest.approx(0.02 * np.linalg.norm(0.75 * holding))
    assert controller.ramp_off(ramp_start + THRUST_RAMP_S, frame) == 1.0
    np.testing.assert_allclose(controller.thrust, 0.0, atol=1e-12)


def test_a_robot_believes_the_profiles_terrain_and_lands_at_its_resting_height_there():
    from pathlib import Path

    from craterhaul.profile import load_profile
    from craterhaul.terrain import terrain_from_profile
    from fsw.navigation import Navigation

    plane = RobotBelief.from_profile(PROFILE, 0)
    assert plane.terrain is None and plane.landing_height(1.0, 2.0) == 0.0 and plane.surface_height(1.0, 2.0) == 0.0
    profile = load_profile(Path(__file__).resolve().parents[1] / "mission_profiles" / "valley_turn.toml")
    beliefs = [RobotBelief.from_profile(profile, robot) for robot in range(2)]
    assert beliefs[0].terrain is beliefs[1].terrain  # built once per profile in a process, shared read-only
    truth, c = terrain_from_profile(profile), beliefs[0].constants
    x, y = 9.3, 6.1
    expected = truth.resting_height(x, y, c.robot_mass, c.gravity_vector, c.contact_stiffness)
    assert beliefs[0].landing_height(x, y) == pytest.approx(expected, abs=1e-12)
    assert expected < float(truth.height(x, y)) < expected + 0.01  # on the surface less its penetration
    navigation = Navigation(beliefs[0], 0.02)
    np.testing.assert_allclose(navigation.landing_point(x, y), [x, y, expected], atol=1e-12)
    fix_x, fix_y, _ = navigation.payload_fix
    assert navigation.node_position()[2] == pytest.approx(float(truth.height(fix_x, fix_y)), abs=1e-12)
    # The hop optimizer flies over that ground.
    software = RobotFlightSoftware(profile, 0)
    assert software.hop_optimizer.terrain is beliefs[0].terrain
