"""The plant: the world one robot team lives in, stepped one flight-software frame at a time.

`Plant.step(commands)` takes every robot's `ActuatorCommand` for the current frame, applies the
actuator models (thrust limit and efficiency, grip actuation and release times), advances the
dynamics by one frame, and returns each robot's `SensorFrame` and the `PlantTruth`. It owns no
clock and does no I/O: the in-process simulator and the Zenoh plant node both drive it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from craterhaul.messages import ActuatorCommand, PlantTruth, SensorFrame
from craterhaul.profile import Profile
from sim_hil.batch import BatchDynamics
from sim_hil.model import PhysicalConstants
from sim_hil.statics import initial_robot_positions, node_positions_body, rest_penetration

# Spines can catch only when the robot is touching the plane (z is the lowest point's height).
CONTACT_HEIGHT_M = 0.005
# How long deployed spines wait for a touchdown before the attempt counts as failed.
ENGAGE_WINDOW_S = 0.5


def capacity_source(profile: Profile) -> Callable[[np.random.Generator], float]:
    """How each grip attempt's capacity f_load is drawn: the surface model, or the profile's constant."""
    if profile.grip.use_surface:
        from sim_hil.grip.capacity import GripCapacityModel

        return GripCapacityModel.from_section(profile.surface, seed=profile.mission.seed).draw
    constant = profile.grip.capacity_n
    return lambda rng: constant


@dataclass
class _Spines:
    """Actuator state of one robot's spines."""

    phase: str = "engaged"      # free, engaging, engaged, releasing
    timer_s: float = 0.0


class Plant:
    """One system: N robots, one payload, their sensors and actuators (see module docstring)."""

    def __init__(self, profile: Profile, scheme: str = "verlet"):
        self.profile = profile
        self.constants = PhysicalConstants.from_profile(profile)
        self.robots = profile.robots.count
        sim = profile.simulation
        self.dt = 1.0 / sim.physics_rate_hz
        self.substeps = int(round(sim.physics_rate_hz / sim.fsw_rate_hz))
        self.frame_period = self.dt * self.substeps
        self.dynamics = BatchDynamics(self.robots, 1, self.dt, self.substeps, scheme)
        self.nodes = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m)
        sensor_seed, grip_seed = np.random.SeedSequence(profile.mission.seed).spawn(2)
        self._sensor_rng = np.random.default_rng(sensor_seed)
        self._grip_rng = np.random.default_rng(grip_seed)
        self._draw_capacity = capacity_source(profile)
        sensors = profile.sensors
        self._imu_bias = self._sensor_rng.normal(0, sensors.imu_bias_m_s2, (self.robots, 3))
        self._beacons = np.asarray(sensors.beacons, dtype=float)
        self._beacon_every = max(1, int(round(sim.fsw_rate_hz / sensors.beacon_rate_hz)))
        self._fix_every = max(1, int(round(sim.fsw_rate_hz / sensors.payload_fix_rate_hz)))
        self._hold_slice = self.dynamics.slices["hold"]
        # Constant per run, so computed once: what the IMU adds to the true acceleration (bias - f_g),
        # and each noise column's standard deviation ([imu 3, load 1, tension 1, ranges B, fix 3]).
        self._imu_offset = self._imu_bias - self.constants.gravity_vector
        beacon_count = len(self._beacons)
        self._noise_sigma = np.array([sensors.imu_noise_m_s2] * 3 + [sensors.load_cell_noise_n, sensors.tension_noise_n]
                                     + [sensors.beacon_noise_m] * beacon_count + [sensors.payload_fix_noise_m] * 3)
        self._mean_acceleration = np.zeros((self.robots, 3))
        self.frame = 0
        self.time_s = 0.0
        self.spines = [_Spines() for _ in range(self.robots)]
        self.failed_engagements = 0
        self._reset_state()

    def _reset_state(self) -> None:
        d = self.dynamics
        start = np.asarray(self.profile.payload.start, dtype=float)
        robots = initial_robot_positions(self.profile)
        d.view("r")[0] = robots
        d.view("R")[0] = [start[0], start[1], -rest_penetration(self.constants.payload_mass, self.constants)]
        d.view("hold")[0] = 1.0
        d.anchor[0] = robots[:, :2]
        d.nodes[0] = self.nodes
        d.constants[0] = self.constants.as_vector()
        for i in range(self.robots):
            d.capacity[0, i] = self._draw_capacity(self._grip_rng)

    # ------------------------------------------------------------------------------------------

    def _apply_grip(self, robot: int, action: str) -> None:
        spines, d = self.spines[robot], self.dynamics
        if action == "engage" and spines.phase in ("free", "releasing"):
            spines.phase, spines.timer_s = "engaging", 0.0
        elif action == "release" and spines.phase in ("engaged", "engaging"):
            spines.phase, spines.timer_s = "releasing", 0.0
        grip = self.profile.grip
        if spines.phase == "engaging" and spines.timer_s >= grip.actuation_time_s:
            # Deployed spines catch at the first touch of the rock, or the attempt times out.
            position = d.view("r")[0, robot]
            if position[2] <= CONTACT_HEIGHT_M:
                capacity = self._draw_capacity(self._grip_rng)
                if self._grip_rng.random() < self.profile.faults.grip_fail_probability:
                    capacity = 0.0
                if capacity > 0:
                    spines.phase = "engaged"
                    d.anchor[0, robot] = position[:2]
                    d.capacity[0, robot] = capacity
                    d.view("hold")[0, robot] = 1.0
                else:
                    self._fail_engagement(robot)
            elif spines.timer_s >= grip.actuation_time_s + ENGAGE_WINDOW_S:
                self._fail_engagement(robot)
        elif spines.phase == "releasing" and spines.timer_s >= grip.release_time_s:
            spines.phase = "free"
            d.view("hold")[0, robot] = 0.0

    def _fail_engagement(self, robot: int) -> None:
        self.failed_engagements += 1
        self.spines[robot].phase = "free"
        self.dynamics.view("hold")[0, robot] = 0.0

    def step(self, commands: list[ActuatorCommand]) -> list[SensorFrame]:
        """Advance one frame with these commands (one per robot, any order); `truth()` on demand."""
        d = self.dynamics
        limit = self.profile.robots.thrust_max_n
        efficiency = self.profile.faults.thrust_efficiency
        for command in commands:
            tx, ty, tz = command.thrust
            magnitude = math.sqrt(tx * tx + ty * ty + tz * tz)
            scale = efficiency * (limit / magnitude if magnitude > limit else 1.0)
            d.thrust[0, command.robot] = (tx * scale, ty * scale, tz * scale)
            if command.grip != "keep" or self.spines[command.robot].phase in ("engaging", "releasing"):
                self._apply_grip(command.robot, command.grip)
        velocity_before = d.view("v")[0].copy()
        d.advance()
        # A strapdown IMU reports the frame's delta-velocity: the mean acceleration over the frame.
        self._mean_acceleration = (d.view("v")[0] - velocity_before) / self.frame_period
        hold = d.state[0, self._hold_slice]
        for robot, spines in enumerate(self.spines):
            spines.timer_s += self.frame_period
            if spines.phase == "engaged" and hold[robot] < 0.5:
                spines.phase = "free"  # the spines slipped off: the robot must grip again
        self.frame += 1
        self.time_s = self.frame * self.frame_period
        return self._sense()

    @property
    def released_count(self) -> int:
        """How many robots are not held by their spines right now (truth)."""
        return sum(1 for hold in self.dynamics.state[0, self._hold_slice].tolist() if hold < 0.5)

    # ------------------------------------------------------------------------------------------

    def _sense(self) -> list[SensorFrame]:
        d = self.dynamics
        r, R = d.view("r")[0], d.view("R")[0]
        phi = float(d.view("phi")[0, 0])
        ranging = self.frame % self._beacon_every == 0
        fixing = self.frame % self._fix_every == 0
        # All of a frame's noise in one draw, scaled per column: [imu 3, load 1, tension 1, ranges B, fix 3].
        beacons = len(self._beacons)
        noise = self._sensor_rng.standard_normal((self.robots, 8 + beacons)) * self._noise_sigma
        specific_force = self._mean_acceleration + self._imu_offset + noise[:, 0:3]
        cos_phi, sin_phi = math.cos(phi), math.sin(phi)
        # Robot -> its attachment point p_i on the rim (rotated by phi, at the payload's height).
        towards = R - r
        towards[:, :2] += self.nodes @ np.array(((cos_phi, sin_phi), (-sin_phi, cos_phi)))
        lengths = np.sqrt(np.einsum("ij,ij->i", towards, towards))
        directions = (towards / np.maximum(lengths, 1e-9)[:, None]).tolist()
        loads = np.maximum(0.0, d.grip_loads[0] + noise[:, 3]).tolist()
        tensions = np.maximum(0.0, d.tensions[0] + noise[:, 4]).tolist()
        ranges = fixes = [None] * self.robots
        if ranging:
            offsets = self._beacons[None, :, :] - r[:, None, :]
            ranges = (np.sqrt(np.einsum("ijk,ijk->ij", offsets, offsets)) + noise[:, 5:5 + beacons]).tolist()
        if fixing:
            fixes = (noise[:, 5 + beacons:8 + beacons] + (R[0], R[1], phi)).tolist()
        forces = specific_force.tolist()
        contact = (r[:, 2] <= CONTACT_HEIGHT_M).tolist()
        frame, time_s = self.frame, self.time_s
        return [SensorFrame(robot=i, frame=frame, time_s=time_s, imu_specific_force=forces[i], spine_load_n=loads[i],
                            tether_tension_n=tensions[i], tether_direction=directions[i], contact=contact[i],
                            beacon_ranges=ranges[i], payload_fix=fixes[i])
                for i in range(self.robots)]

    def truth(self) -> PlantTruth:
        d = self.dynamics
        return PlantTruth(
            frame=self.frame, time_s=self.time_s,
            robot_positions=d.view("r")[0].tolist(), robot_velocities=d.view("v")[0].tolist(),
            payload_position=d.view("R")[0].tolist(), payload_velocity=d.view("V")[0].tolist(),
            payload_phi=float(d.view("phi")[0, 0]),
            hold=[bool(h > 0.5) for h in d.view("hold")[0]],
            tensions_n=d.tensions[0].tolist(), grip_loads_n=d.grip_loads[0].tolist(),
            capacities_n=d.capacity[0].tolist(),
        )

    def sense_initial(self) -> list[SensorFrame]:
        """Frame 0: what the robots sense before any command (the plant at rest)."""
        return self._sense()
