"""What the in-process speed-ups cache or shortcut gives the same numbers, to the bit, as the plain computation."""

from __future__ import annotations

import copy
import dataclasses
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from craterhaul.model import CONSTANT_NAMES, PhysicalConstants, tether_tension
from craterhaul.profile import load_profile

ROOT = Path(__file__).resolve().parents[1]
PROFILE = load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml")
CONSTANTS = PhysicalConstants.from_profile(PROFILE)
BEACONS = [[0.0, 12.0, 1.0], [6.0, 12.0, 1.5], [-6.0, 12.0, 0.5], [0.0, -4.0, 1.0]]


def _estimator():
    from fsw.estimator import PositionEstimator

    return PositionEstimator([1.0, 2.0, 0.0], CONSTANTS.gravity_vector, 0.02, BEACONS, imu_noise=0.05,
                             range_noise=0.05)


def test_gravity_is_computed_once_read_only_and_equals_its_formula():
    g, theta = CONSTANTS.gravity, CONSTANTS.slope
    assert CONSTANTS.gravity_vector.tolist() == [0.0, -g * np.sin(theta), -g * np.cos(theta)]
    assert CONSTANTS.gravity_vector is CONSTANTS.gravity_vector
    with pytest.raises(ValueError):
        CONSTANTS.gravity_vector[1] = 0.0
    steeper = dataclasses.replace(CONSTANTS, slope=0.5)  # a new object: its own vector
    assert steeper.gravity_vector[1] == -g * np.sin(0.5)
    assert steeper == dataclasses.replace(steeper) and hash(steeper) == hash(dataclasses.replace(steeper))


def test_the_compiled_resting_tether_equals_eq_2_evaluated_on_numbers():
    from fsw.hop import _resting_tether

    numbers = {name: float(value) for name, value in zip(CONSTANT_NAMES, CONSTANTS.as_vector(), strict=True)}
    rng = np.random.default_rng(7)
    for _ in range(300):  # slack and taut tethers
        robot = rng.normal(0.0, 2.0, 3)
        node = robot + rng.normal(0.0, 1.5, 3)
        force, tension = tether_tension(ca.DM(robot), ca.DM.zeros(3), ca.DM(node), ca.DM.zeros(3), numbers)
        compiled_force, compiled_tension = _resting_tether(CONSTANTS)(robot, node)
        assert np.asarray(compiled_force).tolist() == np.asarray(force).tolist()
        assert float(compiled_tension) == float(tension)


def test_predict_equals_filterpys_predict_to_the_bit():
    ours = _estimator()
    rng = np.random.default_rng(3)
    for _ in range(20):
        force = rng.normal(0.0, 1.0, 3) - CONSTANTS.gravity_vector
        reference = copy.deepcopy(ours.ekf)
        reference.predict(u=np.asarray(force) + CONSTANTS.gravity_vector)
        ours.predict(force)
        assert ours.ekf.x.tolist() == reference.x.tolist()
        assert ours.ekf.P.tolist() == reference.P.tolist()


def test_holding_still_pins_the_velocity_and_walks_the_position_variance():
    estimator = _estimator()
    rng = np.random.default_rng(5)
    for _ in range(5):
        estimator.predict(rng.normal(0.0, 1.0, 3))
    before = estimator.ekf.P.copy()
    estimator.hold_still(position_walk=1e-3, compliance=0.003)
    P = estimator.ekf.P
    assert estimator.ekf.x[3:].tolist() == [0.0, 0.0, 0.0]
    assert P[3:, 3:].tolist() == (1e-6 * np.eye(3)).tolist()
    assert not P[:3, 3:].any() and not P[3:, :3].any()
    for axis in range(3):
        assert P[axis, axis] == max(before[axis, axis] + 1e-3**2, 0.003**2)
    off_diagonal = ~np.eye(3, dtype=bool)
    assert P[:3, :3][off_diagonal].tolist() == before[:3, :3][off_diagonal].tolist()


def test_the_contact_height_update_is_the_kalman_update_of_a_height_measurement():
    estimator = _estimator()
    estimator.predict([0.3, -0.2, 0.1])
    x, P = estimator.ekf.x.copy(), estimator.ekf.P.copy()
    h = np.zeros((1, 6))
    h[0, 2] = 1.0
    gain = P @ h.T / (h @ P @ h.T + 0.003**2)
    estimator.update_contact_height(0.02)
    assert estimator.ekf.x.tolist() == (x + (gain * (0.02 - x[2])).ravel()).tolist()
    assert estimator.ekf.P.tolist() == ((np.eye(6) - gain @ h) @ P).tolist()


def test_grip_sensing_judges_with_the_gravity_last_given():
    from fsw.grip_sensing import GripSensing

    grip = GripSensing(1.5, [0.0, -2.0, -9.0])
    assert grip.expected_spine_load(3.0, [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]) == math.hypot(0.0, 3.0 - 3.0)
    grip.gravity = np.array([1.0, -4.0, -8.0])  # the navigation turns it into a terrain's local frame
    assert grip.gravity.tolist() == [1.0, -4.0, -8.0]
    assert grip.expected_spine_load(3.0, [0.0, 1.0, 0.0], [0.5, 0.0, 0.0]) == math.hypot(1.5 + 0.5, 3.0 - 6.0)


def test_only_a_robot_believing_the_profiles_constants_builds_its_hop_nlp_native():
    from fsw.belief import RobotBelief
    from fsw.flight_software import RobotFlightSoftware

    own = RobotFlightSoftware(PROFILE, 0)
    wrong = RobotFlightSoftware(PROFILE, 1, belief=RobotBelief.from_profile(PROFILE, 1).mismatched(payload_mass=1.3))
    assert own.hop_optimizer._solvers.builder is not None
    assert wrong.hop_optimizer._solvers.builder is None
    assert wrong.hop_optimizer._solvers is not own.hop_optimizer._solvers


def test_the_native_ipopt_fallback_gives_the_interpreted_iterates_to_the_bit():
    from fsw import hop

    optimizer = hop.HopOptimizer(CONSTANTS, thrust_max=15.0, duration=1.5, intervals=8, clearance=0.1, native=True)
    solvers = optimizer._solvers
    interpreted = ca.nlpsol("hop_ipopt", "ipopt", solvers.nlp, hop.IPOPT_OPTIONS)  # what the fallback starts as
    # The native one, from the machine's cache or built as the fallback's first use builds it. (Taking it only
    # from the fallback's build skipped this test whenever an earlier run had left it on record.)
    library = hop.library_by_recipe(f"{solvers.recipe}_ipopt")
    if library is None:
        solvers.builder.join(300)  # hang guards: the builds take seconds, far longer on a starved machine
        solvers.ipopt(False)
        if solvers.fallback_builder is not None:
            solvers.fallback_builder.join(300)
        library = hop.library_by_recipe(f"{solvers.recipe}_ipopt")
    if library is None:
        if hop.shared_library("probe", lambda path: path.write_text("int x;")) is None:
            pytest.skip("no C compiler on this machine")
        pytest.fail("the IPOPT fallback did not go native")
    native = ca.nlpsol("hop_ipopt", "ipopt", str(library), hop.IPOPT_OPTIONS)
    start, target, node = np.array([4.04, 3.80, 0.0]), np.array([4.05, 4.09, 0.0]), np.array([3.5, 2.87, 0.0])
    arguments = {"x0": optimizer._initial_guess(start, target), "p": np.concatenate([start, target, node]),
                 "lbg": solvers.lbg, "ubg": solvers.ubg}
    expected, got = interpreted(**arguments), native(**arguments)
    assert native.stats()["iter_count"] == interpreted.stats()["iter_count"]
    for name in ("x", "f", "lam_g", "lam_x"):
        assert np.asarray(got[name]).tolist() == np.asarray(expected[name]).tolist()


def test_a_step_function_loaded_by_its_recipe_is_the_one_built_from_scratch():
    from sim_hil import batch

    sim = PROFILE.simulation
    substeps = int(round(sim.physics_rate_hz / sim.fsw_rate_hz))
    arguments = (3, 1.0 / sim.physics_rate_hz, substeps, "verlet", 1, len(PROFILE.sensors.beacons), False, None)
    assert batch._recipe(*arguments) != batch._recipe(*arguments[:2], substeps + 1, *arguments[3:])
    built = batch.compile_function(batch._build_step_function(*arguments))
    batch._step_function(*arguments)  # records the recipe on a machine that had none
    known = batch.compiled_by_recipe(batch._recipe(*arguments))
    if known is None:
        pytest.skip("no native step library (no compiler?)")
    rng = np.random.default_rng(11)
    inputs = [rng.normal(0.0, 1.0, built.size_in(i)) for i in range(built.n_in())]
    inputs[2] = np.abs(inputs[2]) + 0.5  # the physical constants: positive
    for expected, got in zip(built(*inputs), known(*inputs), strict=True):
        assert np.asarray(got).tolist() == np.asarray(expected).tolist()
