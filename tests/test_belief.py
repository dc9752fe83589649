"""The robot's model of the world (`fsw.belief.RobotBelief`): the profile's values by default, its own when
it differs from the plant's, and a robot with a wrong model still climbs (or fails in a named way)."""

from __future__ import annotations

import numpy as np
import pytest

from craterhaul.app import mission
from craterhaul.model import PhysicalConstants
from craterhaul.profile import profile_from_dict
from craterhaul.statics import equilibrium_stretches, initial_robot_positions, node_positions_body
from fsw.belief import RobotBelief
from fsw.flight_software import RobotFlightSoftware
from fsw.hop import HopOptimizer
from sim_hil.plant import Plant

PROFILE = profile_from_dict({})
# Three rounds of 0.3 m: nine hops, about 34 s of climb.
SHORT_CLIMB = profile_from_dict({"payload": {"goal": [3.0, 2.9, 0.0]}, "mission": {"time_limit_s": 60.0}})


def _software(profile, robot: int, belief: RobotBelief) -> RobotFlightSoftware:
    """Flight software on `belief`, its hops solved interpreted (no native build for a new structure)."""
    hop = profile.hop
    optimizer = HopOptimizer(belief.constants, belief.thrust_max_n, hop.duration_s, hop.intervals,
                             hop.clearance_m, native=False)
    return RobotFlightSoftware(profile, robot, hop_optimizer=optimizer, belief=belief)


def test_the_default_belief_is_the_profiles_values():
    belief = RobotBelief.from_profile(PROFILE, 1)
    assert belief.constants == PhysicalConstants.from_profile(PROFILE)
    assert belief.start_position == tuple(initial_robot_positions(PROFILE)[1])
    assert belief.payload_start == tuple(PROFILE.payload.start)
    np.testing.assert_array_equal(belief.nodes, node_positions_body(PROFILE.robots.attach_angles_deg,
                                                                     PROFILE.payload.radius_m))
    assert [list(beacon) for beacon in belief.beacons] == PROFILE.sensors.beacons
    assert belief.thrust_max_n == PROFILE.robots.thrust_max_n
    assert belief.grip_actuation_s == PROFILE.grip.actuation_time_s
    assert (belief.imu_noise_m_s2, belief.imu_bias_m_s2, belief.beacon_noise_m) == (
        PROFILE.sensors.imu_noise_m_s2, PROFILE.sensors.imu_bias_m_s2, PROFILE.sensors.beacon_noise_m)
    # The flight software the callers build (profile, robot, start) runs on exactly that belief.
    software = RobotFlightSoftware(PROFILE, 1, initial_robot_positions(PROFILE)[1])
    assert software.belief == belief
    assert software.controller.hop_optimizer.constants == belief.constants
    np.testing.assert_array_equal(software.estimator.position, initial_robot_positions(PROFILE)[1])


def test_a_heavier_payload_belief_moves_the_robots_landings_by_the_statics_and_leaves_the_plant_alone():
    right = RobotBelief.from_profile(PROFILE, 0)
    heavier = right.mismatched(payload_mass=1.2)
    assert heavier.constants.payload_mass == pytest.approx(1.2 * PROFILE.payload.mass_kg)
    believing, knowing = _software(PROFILE, 0, heavier), _software(PROFILE, 0, right)
    # The tethers must bear a 20% larger load: each robot lands 20% of its stretch e_i further out along u_i.
    stretches = equilibrium_stretches(right.nodes, right.constants)
    directions = right.nodes / np.linalg.norm(right.nodes, axis=1, keepdims=True)
    for robot in range(3):
        shift = believing.gait.landing(robot, 1) - knowing.gait.landing(robot, 1)
        np.testing.assert_allclose(shift, 0.2 * stretches[robot] * directions[robot], atol=1e-6)
    assert believing.controller.hop_optimizer.constants == heavier.constants
    assert Plant(PROFILE).constants == PhysicalConstants.from_profile(PROFILE)  # the world did not change


def test_a_stiffer_tether_belief_changes_the_hop_plan():
    right = RobotBelief.from_profile(PROFILE, 1)
    plans = []
    for belief in (right, right.mismatched(tether_stiffness=1.5)):
        software = _software(PROFILE, 1, belief)
        start = np.asarray(right.start_position)
        target = np.array([start[0], start[1] + 0.3, 0.0])
        software.controller.plan_hop(0.0, start, target, np.array([3.0, 3.0, 0.0]))
        plans.append(software.controller.plan)
    # The tether is taut at the start (it holds the payload): a stiffer one pulls harder against the hop.
    assert plans[1].effort > 1.1 * plans[0].effort
    np.testing.assert_allclose(plans[1].states[-1, :3], plans[0].states[-1, :3], atol=1e-6)


def _climb(monkeypatch, profile, overrides: dict | None = None, **mismatch: float) -> mission.MissionResult:
    """`run_mission` with every robot on the profile's belief, but for `overrides` and `mismatch` factors."""
    def make(profile):
        return [_software(profile, i, RobotBelief.from_profile(profile, i, **(overrides or {})).mismatched(**mismatch))
                for i in range(profile.robots.count)]

    monkeypatch.setattr(mission, "make_flight_software", make)
    return mission.run_mission(profile)


def test_a_team_that_believes_the_payload_heavier_still_climbs_and_leaves_it_up_slope(monkeypatch):
    knowing = _climb(monkeypatch, SHORT_CLIMB).summary
    believing = _climb(monkeypatch, SHORT_CLIMB, payload_mass=1.2).summary
    assert knowing["success"] and believing["success"] and believing["hops"] == knowing["hops"] == 9
    assert believing["max_released_at_once"] == 1
    # Slots 20% further out stretch every tether by 0.2 e_i too much; the payload settles where the true
    # load balances: sum_i u_i u_i^T d = 0.2 (M g sin(theta) / k_t) y_hat, about 17 mm up-slope here.
    belief = RobotBelief.from_profile(SHORT_CLIMB, 0)
    directions = belief.nodes / np.linalg.norm(belief.nodes, axis=1, keepdims=True)
    load = -belief.constants.payload_mass * belief.constants.gravity_vector[:2] / belief.constants.tether_stiffness
    expected = np.linalg.solve(directions.T @ directions, 0.2 * load)
    shift = np.subtract(believing["payload_final"], knowing["payload_final"])[:2]
    assert shift[1] == pytest.approx(expected[1], rel=0.35)


def test_a_team_that_believes_its_thrusters_too_weak_goes_safe_naming_the_limit(monkeypatch):
    result = _climb(monkeypatch, SHORT_CLIMB, {"thrust_max_n": 0.5})
    assert result.summary["end"] == "a robot is SAFE" and result.summary["hops"] == 0
    # Named by the landing-hold check before any solve, or by the eq. 9 thrust bound if the landing holds.
    assert any(severity == "CRITICAL" and ("|T|max = 0.5 N" in text or "|T| <= 0.5 N" in text)
               for _, _, severity, text in result.events)


def test_a_belief_names_what_is_wrong_with_it():
    with pytest.raises(ValueError, match="'payload_mas' is neither a belief nor a physical constant"):
        RobotBelief.from_profile(PROFILE, 0, payload_mas=12.0)
    with pytest.raises(ValueError, match=r"RobotBelief.start_position = .*must be 3 finite numbers"):
        RobotBelief.from_profile(PROFILE, 0, start_position=[1.0, float("nan"), 0.0])
    with pytest.raises(ValueError, match="RobotBelief.thrust_max_n = -1.0"):
        RobotBelief.from_profile(PROFILE, 0, thrust_max_n=-1.0)
    with pytest.raises(ValueError, match="PhysicalConstants.payload_mass = 0.0"):
        RobotBelief.from_profile(PROFILE, 0).mismatched(payload_mass=0.0)
    with pytest.raises(ValueError, match="'mass' is not a physical constant"):
        RobotBelief.from_profile(PROFILE, 0).mismatched(mass=1.2)
    with pytest.raises(ValueError, match="robot = 3: the profile's robots are 0 to 2"):
        RobotBelief.from_profile(PROFILE, 3)
    belief = RobotBelief.from_profile(PROFILE, 0, start_position=[1.0, 2.0, 0.0])
    assert RobotBelief.from_profile(PROFILE, 0, payload_mass=12.0).constants.payload_mass == 12.0
    with pytest.raises(ValueError, match="initial_position = .*differs from the belief's start"):
        RobotFlightSoftware(PROFILE, 0, [1.0, 2.5, 0.0], belief=belief)
    with pytest.raises(ValueError, match="a belief of another robot"):
        RobotFlightSoftware(PROFILE, 1, belief=belief)
