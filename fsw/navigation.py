"""The estimator glue: from one `SensorFrame` to what the robot believes of its state this tick.

`Navigation.step` feeds the sensors to the position EKF (`fsw.estimator`): a stationary model
while the spines hold (anchored), the accelerometer and the foot switch otherwise, the beacon ranges
when an epoch falls in the frame. It smooths the camera's payload fixes, and classifies the grip
from the load cells (`fsw.grip_sensing`). Every number it assumes comes from the robot's belief.
"""

from __future__ import annotations

import math

import numpy as np

from craterhaul.messages import SensorFrame
from craterhaul.modes import GripState
from craterhaul.statics import payload_equilibrium
from fsw.belief import RobotBelief
from fsw.controller import NO_THRUST
from fsw.estimator import PositionEstimator
from fsw.grip_sensing import ENGAGED, GripSensing

# The payload moves slowly: average the camera fixes (time constant ~1 s at 5 Hz) to beat their noise.
PAYLOAD_FIX_GAIN = 0.2


class Navigation:
    """Position estimate, payload fix and grip state of one robot; `step` once per tick."""

    def __init__(self, belief: RobotBelief, dt: float):
        gravity = belief.constants.gravity_vector
        self.estimator = PositionEstimator(belief.start_position, gravity, dt, belief.beacons,
                                           imu_noise=belief.imu_noise_m_s2,
                                           range_noise=max(belief.beacon_noise_m, 1e-3),
                                           bias_walk=max(belief.imu_bias_m_s2, 1e-3))
        self.grip = GripSensing(belief.constants.robot_mass, gravity)
        self.payload_fix = np.array(list(belief.payload_start[:2]) + [0.0])  # [x, y, phi]
        self._node = belief.attach_nodes[belief.robot]
        self.belief = belief
        self._frame_key: tuple[int, int] | None = None  # the local surface frame's cell (terrain only)
        self._frame = np.eye(3)
        self.rejected_readings = 0  # readings not numbers (IMU, ranges, payload fix): left out of the estimate

    def step(self, frame: SensorFrame, *, grounded: bool, engage_commanded: bool, thrust: np.ndarray) -> GripState:
        """Sense one frame. `grounded`: the commander's mode keeps the robot on its spines;
        `engage_commanded` and `thrust` are what the robot commanded last tick."""
        estimator = self.estimator
        if grounded and self.grip.state == ENGAGED:  # anchored: it cannot move
            estimator.hold_still()
        else:
            force = frame.imu_specific_force
            if not math.isfinite(force[0] + force[1] + force[2]):
                # A reading that is not a number would make the estimate NaN for good: coast on the velocity instead
                # (no acceleration known: u = f + f_g = 0).
                self.rejected_readings += 1
                force = -estimator.gravity
            estimator.predict(force)
            if frame.contact:  # on the ground: at its resting height where the estimate is (the plane: 0)
                if self.belief.terrain is None:
                    estimator.update_contact_height()
                else:
                    x, y = estimator.ekf.x[:2].tolist()  # plain floats: cheaper terrain arithmetic
                    estimator.update_contact_height(self.belief.landing_height(x, y))
        ranges, fix = frame.beacon_ranges, frame.payload_fix
        if ranges is not None:
            if math.isfinite(sum(ranges)):
                estimator.update_ranges(ranges)
            else:  # as an epoch with no ranges (a dropout), not one that poisons the filter
                self.rejected_readings += 1
        if fix is not None:
            if math.isfinite(sum(fix)):
                self.payload_fix += PAYLOAD_FIX_GAIN * (np.asarray(fix, dtype=float) - self.payload_fix)
            else:
                self.rejected_readings += 1
        direction = frame.tether_direction
        # The spines bear the load along the local surface, not the mean plane (judged only while they engage or
        # hold: released, only the load cell's reading counts).
        if self.belief.terrain is not None and engage_commanded:
            rotation = self._surface_frame(*estimator.ekf.x[:2].tolist())
            direction = rotation @ np.asarray(direction, dtype=float)
            if thrust is not NO_THRUST:  # gripped, most ticks: no thrust to turn
                thrust = rotation @ np.asarray(thrust, dtype=float)
        return self.grip.update(engage_commanded=engage_commanded, spine_load=frame.spine_load_n,
                                tension=frame.tether_tension_n, direction=direction,
                                thrust=thrust, speed=math.hypot(estimator.ekf.x[3], estimator.ekf.x[4]),
                                contact=frame.contact)

    def _surface_frame(self, x: float, y: float) -> np.ndarray:
        """Rows: two tangents and the normal of the believed surface at (x, y), so that the grip sensing's in-plane
        load (x, y of a vector in this frame) is the load along the local surface. The gravity it uses is turned
        with it. Kept while the estimate stays within a centimetre (a new normal costs a terrain query)."""
        key = (round(x * 100), round(y * 100))
        if key != self._frame_key:
            nx, ny, nz = self.belief.terrain.normal_at(x, y)
            tx, ty, tz = 1.0 - nx * nx, -nx * ny, -nx * nz  # x less its normal part, then normalised
            size = math.sqrt(tx * tx + ty * ty + tz * tz)
            tx, ty, tz = tx / size, ty / size, tz / size
            self._frame = np.array([[tx, ty, tz], [ny * tz - nz * ty, nz * tx - nx * tz, nx * ty - ny * tx],
                                    [nx, ny, nz]])
            self._frame_key = key
            self.grip.gravity = self._frame @ self.belief.constants.gravity_vector
        return self._frame

    def node_position(self) -> np.ndarray:
        """Where this robot's tether node is, as the payload fix places it: [x, y, z], z the believed ground
        under the payload's centre (0 on the plane)."""
        x, y, phi = self.payload_fix
        px, py = self._node
        return np.array([x + np.cos(phi) * px - np.sin(phi) * py, y + np.sin(phi) * px + np.cos(phi) * py,
                         self.belief.surface_height(x, y)])

    def node_at_landing(self, target_xy, peer_positions: dict[int, list[float]]) -> np.ndarray | None:
        """Where this robot's tether node will be once it has landed at target_xy: the payload at rest under the
        team (its peers where they report, itself at the target) on the believed terrain, from the payload fix
        (`craterhaul.statics.payload_equilibrium`; it settles in a fraction of a hop). None on the plane, when a
        peer is not heard from, or when the equilibrium does not converge: the node where it is now stands."""
        belief = self.belief
        if belief.terrain is None or len(peer_positions) != belief.robots - 1:
            return None
        robots = [list(target_xy[:2]) if i == belief.robot else list(peer_positions[i][:2])
                  for i in range(belief.robots)]
        x, y, phi, converged = payload_equilibrium(robots, belief.nodes, belief.constants, belief.payload_pull,
                                                   tuple(float(v) for v in self.payload_fix))
        if not converged:
            return None
        px, py = self._node
        return np.array([x + np.cos(phi) * px - np.sin(phi) * py, y + np.sin(phi) * px + np.cos(phi) * py,
                         belief.surface_height(x, y)])

    def landing_point(self, x: float, y: float) -> np.ndarray:
        """Where a hop to (x, y) ends: on the ground the robot believes, at its resting height there."""
        return np.array([x, y, self.belief.landing_height(x, y)])
