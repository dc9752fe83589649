"""The robots' sensor models, as one CasADi function compiled next to the physics.

Each frame the plant reads, per robot: the IMU's specific force (the frame's mean acceleration,
a strapdown delta-velocity, minus f_g plus bias and noise), the spine load cell, the tether's
load cell and exit direction, the ranges to the rim beacons, the payload fix (x, y, phi) and the
foot switch (closed within CONTACT_HEIGHT_M of the surface's tangent plane under the robot).
Written here once and composed with the step function (`sim_hil.batch`), a frame's
sensing is part of the same native call as its physics instead of two dozen numpy calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from craterhaul.checks import check_number
from craterhaul.model import InputLayout, StateLayout, surface_gap

# Spines can catch only when the robot is touching the surface: its lowest point within this gap of the
# tangent plane under it, along the plane's normal (`craterhaul.model.surface_gap`).
CONTACT_HEIGHT_M = 0.005


@dataclass(frozen=True)
class SensorLayout:
    """Columns of the noise and readings rows (one row per robot) and of the parameter vector.

    noise (standard normal draws): [imu 3, load 1, tension 1, ranges B, fix 3].
    readings: [specific force 3, spine load 1, tension 1, tether direction 3, ranges B, fix 3, contact 1].
    parameters: imu offset (bias - f_g, N x 3), beacons (B x 3), noise sigma per noise column (8 + B).
    """

    robots: int
    beacons: int

    @property
    def noise_columns(self) -> int:
        return 8 + self.beacons

    @property
    def reading_columns(self) -> int:
        return 12 + self.beacons

    @property
    def parameter_size(self) -> int:
        return 3 * self.robots + 3 * self.beacons + self.noise_columns

    def parameters(self, imu_offset: np.ndarray, beacons: np.ndarray, *, imu_noise: float, load_noise: float,
                   tension_noise: float, beacon_noise: float, fix_noise: float) -> np.ndarray:
        """The parameter vector: imu_offset (N x 3: bias - f_g), beacons (B x 3), one sigma per noise column."""
        sigma = [imu_noise] * 3 + [load_noise, tension_noise] + [beacon_noise] * self.beacons + [fix_noise] * 3
        return np.concatenate([np.ravel(imu_offset), np.ravel(beacons), sigma])

    def reading_slices(self) -> dict[str, slice]:
        b = self.beacons
        return {"specific_force": slice(0, 3), "spine_load": slice(3, 4), "tension": slice(4, 5),
                "direction": slice(5, 8), "ranges": slice(8, 8 + b), "fix": slice(8 + b, 11 + b),
                "contact": slice(11 + b, 12 + b)}


def build_sensor_function(robots: int, beacons: int, frame_period: float) -> ca.Function:
    """(state_before, state_after, inputs, tensions, grip_loads, parameters, noise) -> readings.

    `noise` and `readings` are (columns x robots) column-major, that is one C-order row per robot.
    The loads are clamped at zero after the noise is added: a load cell reads no negative tension.
    """
    check_number("robots", robots, 1, integer=True)
    check_number("beacons", beacons, 0, integer=True)
    check_number("frame_period", frame_period)  # the IMU divides by it
    layout = SensorLayout(robots, beacons)
    s = StateLayout(robots).slices()
    before = ca.SX.sym("state_before", StateLayout(robots).size)
    after = ca.SX.sym("state_after", StateLayout(robots).size)
    inputs = ca.SX.sym("inputs", InputLayout(robots).size)
    tensions = ca.SX.sym("tensions", robots)
    loads = ca.SX.sym("grip_loads", robots)
    parameters = ca.SX.sym("parameters", layout.parameter_size)
    noise = ca.SX.sym("noise", layout.noise_columns, robots)
    nodes = inputs[InputLayout(robots).slices()["nodes"]]
    surface = inputs[InputLayout(robots).slices()["surface"]]
    imu_offset = parameters[0:3 * robots]
    beacon_positions = parameters[3 * robots:3 * robots + 3 * beacons]
    sigma = parameters[3 * robots + 3 * beacons:]
    R = after[s["R"]]
    phi = after[s["phi"]][0]
    cos_phi, sin_phi = ca.cos(phi), ca.sin(phi)
    columns = []
    for i in range(robots):
        n = noise[:, i] * sigma
        r = after[s["r"]][3 * i:3 * i + 3]
        velocity_change = after[s["v"]][3 * i:3 * i + 3] - before[s["v"]][3 * i:3 * i + 3]
        specific_force = velocity_change / frame_period + imu_offset[3 * i:3 * i + 3] + n[0:3]
        # Robot -> its attachment point p_i on the rim, rotated by phi, at the payload's height.
        node_x, node_y = nodes[2 * i], nodes[2 * i + 1]
        towards = R - r + ca.vertcat(node_x * cos_phi - node_y * sin_phi, node_x * sin_phi + node_y * cos_phi, 0)
        direction = towards / ca.fmax(ca.norm_2(towards), 1e-9)
        ranges = [ca.norm_2(beacon_positions[3 * j:3 * j + 3] - r) + n[5 + j] for j in range(beacons)]
        fix = ca.vertcat(R[0], R[1], phi) + n[5 + beacons:8 + beacons]
        contact = ca.if_else(surface_gap(r, surface[3 * i:3 * i + 3])[0] <= CONTACT_HEIGHT_M, 1, 0)
        columns.append(ca.vertcat(specific_force, ca.fmax(0, loads[i] + n[3]), ca.fmax(0, tensions[i] + n[4]),
                                  direction, *ranges, fix, contact))
    readings = ca.horzcat(*columns)
    return ca.Function(f"sense_n{robots}_b{beacons}", [before, after, inputs, tensions, loads, parameters, noise],
                       [readings], ["state_before", "state_after", "inputs", "tensions", "grip_loads", "parameters",
                                    "noise"], ["readings"])
