"""The in-process runner's shortcuts (session 4 of 2026-12-17) give what the plain computation gives, to the bit:
the plant's sensor noise drawn in blocks, the plant faults' windows, a held estimator's repeat tick, and the team's
step on a calm frame."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

from craterhaul.app.mission import FaultedTeam, make_flight_software
from craterhaul.faults import acting_windows, active, is_active, within_any
from craterhaul.messages import ActuatorCommand
from craterhaul.profile import load_profile, profile_from_dict, profile_to_dict
from sim_hil.faults import PlantFaults
from sim_hil.lockstep import CommandDelayLine
from sim_hil.plant import NOISE_BLOCK_FRAMES, Plant

ROOT = Path(__file__).resolve().parents[1]
PROFILE = load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml")


def _with_faults(faults: list[dict]):
    data = copy.deepcopy(profile_to_dict(PROFILE))
    data["faults"] = faults
    return profile_from_dict(data)


def test_the_plant_draws_each_frames_noise_as_one_draw_a_frame_would():
    plant = Plant(PROFILE)
    # The plant's own stream: the IMU biases first, then one standard-normal draw per frame.
    stream = np.random.default_rng(np.random.SeedSequence(PROFILE.mission.seed).spawn(2)[0])
    stream.normal(0, PROFILE.sensors.imu_bias_m_s2, (plant.robots, 3))
    expected = np.zeros_like(plant.dynamics.noise[0])
    plant.sense_initial()
    stream.standard_normal(out=expected)
    assert plant.dynamics.noise[0].tolist() == expected.tolist()
    idle = [ActuatorCommand(robot=i, frame=0, thrust=[0.0, 0.0, 0.0]) for i in range(plant.robots)]
    for _ in range(NOISE_BLOCK_FRAMES + 5):  # across a block's end
        plant.step(idle)
        stream.standard_normal(out=expected)
        assert plant.dynamics.noise[0].tolist() == expected.tolist()


def test_the_plant_faults_act_exactly_when_a_plant_fault_is_active():
    faults = [{"kind": "beacon_bias", "target": 0, "start_s": 1.0, "duration_s": 0.5, "magnitude": 0.3},
              {"kind": "thruster_weak", "target": 1, "start_s": 2.0, "magnitude": 0.5},  # to the end
              {"kind": "robot_hung", "target": 2, "start_s": 0.5, "duration_s": 3.0},  # not the plant's
              {"kind": "model_mismatch", "target": 2, "quantity": "robot_mass", "magnitude": 0.1}]  # untimed
    profile = _with_faults(faults)
    wrapper = PlantFaults(profile)
    plant_kinds = [f for f in profile.faults if f.kind in ("beacon_bias", "thruster_weak")]
    times = np.round(np.arange(0.0, 4.0, 0.02), 2).tolist() + [0.999999, 1.5, 1.500001, 2.0]
    for time_s in times:
        assert within_any(wrapper._windows, time_s) == bool(active(plant_kinds, time_s)), time_s
        # The kernel's windows are `is_active` for every kind, the untimed one included (it acts throughout).
        for fault in profile.faults:
            assert within_any(acting_windows([fault]), time_s) == is_active(fault, time_s), (fault.kind, time_s)
    assert not PlantFaults(_with_faults(faults[2:]))._windows  # the hang and the belief's fault: nothing to wrap


def test_a_held_estimator_repeats_the_full_hold_to_the_bit():
    repeated, full = (make_flight_software(PROFILE)[0].estimator for _ in range(2))
    for estimator in (repeated, full):
        estimator.predict([0.3, -1.2, 0.7])
    for tick in range(6):
        repeated.hold_still(position_walk=1e-3)
        full.ekf.P, full.ekf.x = full.ekf.P.copy(), full.ekf.x.copy()  # new arrays: the full path every tick
        full.hold_still(position_walk=1e-3)
        assert repeated.ekf.P.tolist() == full.ekf.P.tolist(), tick
        assert repeated.ekf.x.tolist() == full.ekf.x.tolist(), tick
    ranges = np.linalg.norm(repeated.beacons - [0.5, 0.5, 0.0], axis=1) + 0.01
    for estimator in (repeated, full):  # a range update puts a new P in place: the next hold is the full one
        estimator.update_ranges(ranges)
        estimator.hold_still()
    assert repeated.ekf.P.tolist() == full.ekf.P.tolist()
    assert repeated.ekf.x.tolist() == full.ekf.x.tolist()


def test_a_calm_frame_steps_the_team_as_the_general_path_does():
    """No fault: every frame with all statuses in takes the calm path; a link fault that never acts keeps the team
    on the general path. Both give the same commands and statuses, frame by frame."""
    never = _with_faults([{"kind": "link_dropped", "target": 0, "peer": 1, "start_s": 1000.0, "duration_s": 1.0,
                           "magnitude": 1.0}])
    runs = []
    for profile in (PROFILE, never):
        plant, robots = Plant(PROFILE), make_flight_software(PROFILE)
        team = FaultedTeam(profile, robots)
        delay = CommandDelayLine(len(robots), PROFILE.simulation.command_delay_frames)
        frames, statuses, answers = plant.sense_initial(), {}, []
        for _ in range(400):  # robot 0 releases and hops at 1.2 s
            commands, new_statuses = team.step(frames, statuses)
            due, statuses = delay.push(commands, new_statuses)
            frames = plant.step(due)
            answers.append((commands, new_statuses))
        runs.append(answers)
    calm, general = runs
    assert calm == general
    assert any(command.grip == "release" for commands, _ in calm for command in commands)  # a hop began
