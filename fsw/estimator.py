"""The robot's state estimator: an EKF (filterpy) over position and velocity in the slope frame.

Predict with the accelerometer (a = specific force + f_g, the attitude being known), update
with ranges to the rim beacons (the nonlinear measurement the EKF linearises), and with a zero
velocity pseudo-measurement while the spines are engaged (the robot cannot move then). Its
gravity, beacons and noises are the robot's belief (`fsw.belief`); `fsw.navigation` feeds it each tick.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from craterhaul.checks import check_number
from craterhaul.native import compile_function


def _range_measurement(x: ca.SX, positions: ca.SX) -> tuple[ca.SX, ca.SX]:
    """h(x), the ranges from r = x[:3] to the beacons (rows of `positions`), and its Jacobian H
    (the velocity columns zero)."""
    beacons = positions.shape[0]
    offsets = ca.repmat(x[:3].T, beacons, 1) - positions
    predicted = ca.sqrt(ca.sum2(offsets * offsets))
    # A robot on a beacon has no direction to it: its row of H is 0 there (the range says nothing of where it
    # moves), not 0/0, whose NaN would take the whole estimate for good.
    distance = ca.fmax(predicted, 1e-9)
    return predicted, ca.horzcat(offsets / ca.repmat(distance, 1, 3), ca.SX.zeros(beacons, 3))


@lru_cache(maxsize=8)
def _range_model_function(beacons: int) -> ca.Function:
    x, positions = ca.SX.sym("x", 6), ca.SX.sym("beacons", beacons, 3)
    return ca.Function("range_model", [x, positions], list(_range_measurement(x, positions)))


@lru_cache(maxsize=8)
def _range_update_function(beacons: int) -> ca.Function:
    """filterpy's `ExtendedKalmanFilter.update` (Joseph form) for the beacon ranges, as one native call.

    (x, P^T, z, beacons (B x 3, column-major), R) -> (x+, P+^T, K^T, y): matrices cross the buffer
    transposed, since CasADi is column-major and numpy row-major.
    """
    x = ca.SX.sym("x", 6)
    p_transposed = ca.SX.sym("P_T", 6, 6)
    z = ca.SX.sym("z", beacons)
    positions = ca.SX.sym("beacons", beacons, 3)
    r = ca.SX.sym("R", beacons, beacons)
    P = p_transposed.T
    predicted, H = _range_measurement(x, positions)
    PHT = P @ H.T
    S = H @ PHT + r
    K = ca.solve(S, PHT.T).T  # S is symmetric: (S^-1 PHT^T)^T = PHT S^-1
    innovation = z - predicted
    x_new = x + K @ innovation
    I_KH = ca.SX.eye(6) - K @ H
    P_new = I_KH @ P @ I_KH.T + K @ r @ K.T
    function = ca.Function(f"ekf_range_update_b{beacons}", [x, p_transposed, z, positions, r],
                           [x_new, P_new.T, K.T, innovation], {"cse": True})
    return compile_function(function)


# The velocity rows of P while the spines hold: no velocity, no cross terms, a variance of 1e-6 (m/s)^2.
def position_variances(covariance: np.ndarray) -> tuple[float, float, float]:
    """The x, y, z variances of the 6 x 6 covariance P, as plain floats: read by flat index (a third of
    `diagonal()`'s cost; every robot reads them every tick)."""
    return covariance.item(0), covariance.item(7), covariance.item(14)


HELD_VELOCITY_ROWS = np.hstack([np.zeros((3, 3)), 1e-6 * np.eye(3)])
HELD_VELOCITY_ROWS.flags.writeable = False
# The foot switch's measurement row (the height z) and the identity, built once.
HEIGHT_ROW = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
HEIGHT_ROW.flags.writeable = False
IDENTITY_6 = np.eye(6)
IDENTITY_6.flags.writeable = False


class PositionEstimator:
    """EKF on x = [r (3), v (3)]; `estimate` and `sigma` are what the executive may use."""

    def __init__(self, initial_position, gravity_vector, dt: float, beacons, *, imu_noise: float,
                 range_noise: float, initial_sigma: float = 0.05, bias_walk: float = 0.005):
        check_number("dt", dt)  # dt 0 gives a filter that never moves, NaN one of NaN
        start = np.asarray(initial_position, dtype=float)
        if start.shape != (3,) or not np.isfinite(start).all():
            raise ValueError(f"initial_position = {start.tolist()!r}: must be three finite numbers (m)")
        for name, value in (("imu_noise", imu_noise), ("range_noise", range_noise), ("initial_sigma", initial_sigma),
                            ("bias_walk", bias_walk)):
            check_number(name, value, strict=False)
        rows = np.asarray(beacons, dtype=float)
        if rows.size and (rows.ndim != 2 or rows.shape[1] != 3 or not np.isfinite(rows).all()):
            raise ValueError(f"beacons = {rows.tolist()!r}: must be rows of three finite numbers (m)")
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
        ekf.B = np.vstack([0.5 * dt**2 * np.eye(3), dt * np.eye(3)])
        self.ekf = ekf
        # hold_still's last covariance and state (the very arrays) and the position variances it wrote there.
        self._held_covariance: np.ndarray | None = None
        self._held_state: np.ndarray | None = None
        self._held_variances = (0.0, 0.0, 0.0)
        # The range update's buffers, bound once to its native function (see update_ranges).
        count = len(self.beacons)
        self._x_in, self._p_in, self._z_in = np.zeros(6), np.zeros((6, 6)), np.zeros(count)
        self._beacons_in = self.beacons.T.copy()  # B x 3 in CasADi's column-major order
        self._r_in = np.array(ekf.R, dtype=float)
        self._x_out, self._p_out, self._k_out = np.zeros(6), np.zeros((6, 6)), np.zeros((6, count))
        self._y_out = np.zeros(count)
        self._update_buffer, self._update = _range_update_function(count).buffer()
        for index, array in enumerate((self._x_in, self._p_in, self._z_in, self._beacons_in, self._r_in)):
            self._update_buffer.set_arg(index, memoryview(array.reshape(-1)))
        for index, array in enumerate((self._x_out, self._p_out, self._k_out, self._y_out)):
            self._update_buffer.set_res(index, memoryview(array.reshape(-1)))

    def predict(self, specific_force) -> None:
        """filterpy's `ExtendedKalmanFilter.predict` with u = specific force + f_g: the same products in the same
        order, without the copies of the prior it keeps (nothing here reads them; this runs every tick in flight)."""
        ekf = self.ekf
        F = ekf.F
        u = self.gravity + specific_force  # (the sum commutes to the bit)
        # ndarray.dot is np.dot (one C function) without np.dot's dispatch: a microsecond a tick in flight
        ekf.x = F.dot(ekf.x) + ekf.B.dot(u)
        ekf.P = F.dot(ekf.P).dot(F.T) + ekf.Q

    def _range_model(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """h(x) and H evaluated (for checks against filterpy's update; the filter itself runs them native)."""
        predicted, jacobian = _range_model_function(len(self.beacons))(x, self.beacons)
        return np.asarray(predicted).ravel(), np.asarray(jacobian)

    def _ranges(self, x: np.ndarray) -> np.ndarray:
        return self._range_model(x)[0]

    def _range_jacobian(self, x: np.ndarray) -> np.ndarray:
        return self._range_model(x)[1]

    def update_ranges(self, ranges) -> None:
        """filterpy's `ExtendedKalmanFilter.update` (Joseph form) for the ranges, as one native call.

        The same equations in the same order (`_range_update_function`), about a tenth of the cost of
        filterpy's own update, which matters at 10 Hz in every robot; tests hold it equal to filterpy's
        update with `_ranges`/`_range_jacobian`. Sets x, P, K, y and z as filterpy's update does.
        """
        ekf = self.ekf
        if len(ranges) != len(self._z_in):
            raise ValueError(f"ranges: {len(ranges)} given for {len(self._z_in)} beacons")
        self._x_in[:] = ekf.x
        self._p_in[...] = ekf.P
        self._z_in[:] = ranges
        self._update()
        ekf.y = self._y_out.copy()
        ekf.x = self._x_out.copy()
        ekf.P = self._p_out.copy()
        ekf.K = self._k_out.copy()
        ekf.z = self._z_in.copy()

    def hold_still(self, position_walk: float = 1e-5, compliance: float = 0.003) -> None:
        """The spines are engaged, so the robot cannot move: switch to a stationary model.

        Instead of integrating the accelerometer, the velocity is pinned to zero (its covariance
        and cross terms dropped) and the position only random-walks by `position_walk` metres per
        tick; range updates still refine it. This is the zero-velocity update taken to its limit.
        The engaged spines are compliant (millimetres as the tether's pull changes), so the position
        variance never drops below `compliance` squared.
        """
        ekf = self.ekf
        P = ekf.P
        if P is self._held_covariance and ekf.x is self._held_state:
            # Held on the last tick and nothing since (every other step here puts new arrays in place, and
            # nothing else writes into them): the velocity is still pinned, the variances are those written.
            xx, yy, zz = self._held_variances
        else:
            ekf.x[3:] = 0.0
            P[3:] = HELD_VELOCITY_ROWS  # every tick on the spines for every robot: two slice writes, not five
            P[:3, 3:] = 0.0
            xx, yy, zz = position_variances(P)
            self._held_covariance, self._held_state = P, ekf.x
        walk, floor = position_walk**2, compliance**2
        variances = self._held_variances = max(xx + walk, floor), max(yy + walk, floor), max(zz + walk, floor)
        P[0, 0], P[1, 1], P[2, 2] = variances

    def update_contact_height(self, height: float = 0.0, sigma: float = 0.003) -> None:
        """The foot switch says the robot touches the plane: its height is known (a pseudo-measurement)."""
        ekf = self.ekf
        h = HEIGHT_ROW
        s = h @ ekf.P @ h.T + sigma**2
        gain = ekf.P @ h.T / s
        ekf.x = ekf.x + (gain * (height - ekf.x[2])).ravel()
        ekf.P = (IDENTITY_6 - gain @ h) @ ekf.P

    @property
    def position(self) -> np.ndarray:
        return self.ekf.x[:3].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.ekf.x[3:].copy()

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.ekf.P))
