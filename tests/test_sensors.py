"""The plant's sensor models (sim_hil.sensors), run in the native step, against the truth they measure."""

from __future__ import annotations

import math

import numpy as np

from craterhaul.messages import ActuatorCommand
from craterhaul.profile import profile_from_dict
from sim_hil.plant import Plant
from sim_hil.sensors import CONTACT_HEIGHT_M

NOISELESS = {"imu_noise_m_s2": 0.0, "imu_bias_m_s2": 0.0, "load_cell_noise_n": 0.0, "tension_noise_n": 0.0,
             "beacon_noise_m": 0.0, "payload_fix_noise_m": 0.0}


def _plant(**sensors) -> Plant:
    return Plant(profile_from_dict({"sensors": {**NOISELESS, **sensors}}))


def _hold(plant: Plant) -> list[ActuatorCommand]:
    return [ActuatorCommand(robot=i, frame=plant.frame, thrust=[0.0, 0.0, 0.0], grip="keep")
            for i in range(plant.robots)]


def test_noiseless_readings_equal_the_geometry_of_the_truth():
    plant = _plant()
    frames, ranged, fixed = plant.sense_initial(), 0, 0
    for _ in range(60):
        truth = plant.truth()
        r, R, phi = np.array(truth.robot_positions), np.array(truth.payload_position), truth.payload_phi
        rotation = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
        for frame in frames:
            i = frame.robot
            node = np.append(rotation @ plant.nodes[i], 0.0)
            towards = R + node - r[i]
            np.testing.assert_allclose(frame.tether_direction, towards / np.linalg.norm(towards), atol=1e-12)
            assert np.isclose(np.linalg.norm(frame.tether_direction), 1.0)
            assert frame.contact == (r[i, 2] <= CONTACT_HEIGHT_M)
            assert frame.tether_tension_n == max(0.0, truth.tensions_n[i])
            assert frame.spine_load_n == max(0.0, truth.grip_loads_n[i])
            if frame.beacon_ranges is not None:
                ranged += 1
                expected = np.linalg.norm(np.asarray(plant.profile.sensors.beacons) - r[i], axis=1)
                np.testing.assert_allclose(frame.beacon_ranges, expected, atol=1e-12)
            if frame.payload_fix is not None:
                fixed += 1
                np.testing.assert_allclose(frame.payload_fix, [R[0], R[1], phi], atol=1e-12)
        frames = plant.step(_hold(plant))
    assert ranged > 0 and fixed > 0


def test_an_accelerometer_at_rest_reads_minus_gravity_plus_its_bias():
    plant = _plant(imu_bias_m_s2=0.02)
    for _ in range(200):  # let the team settle on its spines
        frames = plant.step(_hold(plant))
    gravity = plant.constants.gravity_vector
    for frame in frames:
        expected = -gravity + plant._imu_bias[frame.robot]
        np.testing.assert_allclose(frame.imu_specific_force, expected, atol=1e-6)


def test_sensor_noise_has_the_profile_sigma_and_is_seeded():
    a, b = _plant(beacon_noise_m=0.01), _plant(beacon_noise_m=0.01)
    errors = []
    for _ in range(500):
        r = np.array(a.truth().robot_positions)
        frames_a, frames_b = a.step(_hold(a)), b.step(_hold(b))
        assert frames_a == frames_b  # same seed, same draws
        for frame in frames_a:
            if frame.beacon_ranges is not None:
                expected = np.linalg.norm(np.asarray(a.profile.sensors.beacons) - r[frame.robot], axis=1)
                errors.extend(np.asarray(frame.beacon_ranges) - expected)
    assert len(errors) > 300
    assert 0.008 < np.std(errors) < 0.012 and abs(np.mean(errors)) < 0.002
