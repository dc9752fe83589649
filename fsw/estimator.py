"""The robot's state estimator: an EKF (filterpy) over position and velocity in the slope frame.

Predict with the accelerometer (a = specific force + f_g, the attitude being known), update
with ranges to the rim beacons (the nonlinear measurement the EKF linearises), and with a zero
velocity pseudo-measurement while the spines are engaged (the robot cannot move then).
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter


class PositionEstimator:
    """EKF on x = [r (3), v (3)]; `estimate` and `sigma` are what the executive may use."""

    def __init__(self, initial_position, gravity_vector, dt: float, beacons, *, imu_noise: float,
                 range_noise: float, initial_sigma: float = 0.05, bias_walk: float = 0.005):
        self.dt = dt
        self.gravity = np.asarray(gravity_vector, dtype=float)
        self.beacons = np.asarray(beacons, dtype=float)
        ekf = ExtendedKalmanFilter(dim_x=6, dim_z=len(self.beacons))
        ekf.x = np.concatenate([np.asarray(initial_position, dtype=float), np.zeros(3)])
        ekf.P = np.diag([initial_sigma**2] * 3 + [0.01**2] * 3)
        ekf.F = np.eye(6)
        ekf.F[:3, 3:] = dt * np.eye(3)
        # The accelerometer noise (and a little for its unknown bias) drives the process noise.
        accel_variance = imu_noise**2 + bias_walk**2
        g = np.vstack([0.5 * dt**2 * np.eye(3), dt * np.eye(3)])
        ekf.Q = g @ g.T * accel_variance
        ekf.R = np.eye(len(self.beacons)) * range_noise**2
        self._jacobian = np.zeros((len(self.beacons), 6))
        ekf.B = np.vstack([0.5 * dt**2 * np.eye(3), dt * np.eye(3)])
        self.ekf = ekf

    def predict(self, specific_force) -> None:
        self.ekf.predict(u=np.asarray(specific_force, dtype=float) + self.gravity)

    def _range_model(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h(x), the ranges to the beacons, and its Jacobian H (velocity columns zero), from one set of offsets."""
        offsets = x[:3] - self.beacons
        ranges = np.sqrt(np.einsum("ij,ij->i", offsets, offsets))
        jacobian = self._jacobian
        jacobian[:, :3] = offsets / ranges[:, None]
        return ranges, jacobian

    def _ranges(self, x: np.ndarray) -> np.ndarray:
        return self._range_model(x)[0]

    def _range_jacobian(self, x: np.ndarray) -> np.ndarray:
        return self._range_model(x)[1]

    def update_ranges(self, ranges) -> None:
        """filterpy's `ExtendedKalmanFilter.update` (Joseph form), written out for this measurement.

        The same equations in the same order, but h(x) and H come from one `_range_model` call, S is
        solved instead of inverted, and z is not deep-copied: about a third of the cost, which matters
        at 10 Hz in every robot (tests hold it equal to filterpy's update with `_ranges`/`_range_jacobian`).
        """
        ekf = self.ekf
        z = np.asarray(ranges, dtype=float)
        predicted, H = self._range_model(ekf.x)
        PHT = ekf.P @ H.T
        ekf.S = H @ PHT + ekf.R
        ekf.K = np.linalg.solve(ekf.S, PHT.T).T  # S is symmetric: (S^-1 PHT^T)^T = PHT S^-1
        ekf.y = z - predicted
        ekf.x = ekf.x + ekf.K @ ekf.y
        I_KH = ekf._I - ekf.K @ H
        ekf.P = I_KH @ ekf.P @ I_KH.T + ekf.K @ ekf.R @ ekf.K.T
        ekf.z = z.copy()

    def hold_still(self, position_walk: float = 1e-5, compliance: float = 0.003) -> None:
        """The spines are engaged, so the robot cannot move: switch to a stationary model.

        Instead of integrating the accelerometer, the velocity is pinned to zero (its covariance
        and cross terms dropped) and the position only random-walks by `position_walk` metres per
        tick; range updates still refine it. This is the zero-velocity update taken to its limit.
        The engaged spines are compliant (millimetres as the tether's pull changes), so the position
        variance never drops below `compliance` squared.
        """
        ekf = self.ekf
        ekf.x[3:] = 0.0
        ekf.P[3:, :] = 0.0
        ekf.P[:, 3:] = 0.0
        ekf.P[3, 3] = ekf.P[4, 4] = ekf.P[5, 5] = 1e-6
        floor = compliance**2
        for axis in range(3):
            ekf.P[axis, axis] = max(ekf.P[axis, axis] + position_walk**2, floor)

    def update_contact_height(self, height: float = 0.0, sigma: float = 0.003) -> None:
        """The foot switch says the robot touches the plane: its height is known (a pseudo-measurement)."""
        ekf = self.ekf
        h = np.zeros((1, 6))
        h[0, 2] = 1.0
        s = h @ ekf.P @ h.T + sigma**2
        gain = ekf.P @ h.T / s
        ekf.x = ekf.x + (gain * (height - ekf.x[2])).ravel()
        ekf.P = (np.eye(6) - gain @ h) @ ekf.P

    @property
    def position(self) -> np.ndarray:
        return self.ekf.x[:3].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.ekf.x[3:].copy()

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.ekf.P))
