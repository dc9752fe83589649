"""One robot's flight software: estimator, grip sensing, hop executive and interlocks.

`RobotFlightSoftware.step(frame, peers, links_ok)` turns one `SensorFrame` into one
`ActuatorCommand` and the robot's `RobotStatus`. It acts only on its own estimate and sensors
and on what its peers report; it has no clock (time comes in the frame) and does no I/O, so the
in-process simulator and the Zenoh robot node run exactly the same code.

Executive modes:
    GRIPPED       spines engaged, waiting for its turn
    RELEASING     its turn: spines commanded free, waiting for the load cells to read zero
    THRUSTING     flying the eq. 9 thrust profile, with feedback on the estimate
    GRIP_ATTEMPT  at the landing point: holding thrust, spines engaging, thrust ramped off
    HOLD          a peer or the ground is lost: stay gripped (land first if in the air)
    SAFE          the grip failed too often, or no hop is feasible: stay gripped, ask for help
    DONE          the mission's last round is complete
"""

from __future__ import annotations

import math

import numpy as np

from craterhaul.messages import ActuatorCommand, RobotStatus, SensorFrame
from craterhaul.model import PhysicalConstants
from craterhaul.profile import Profile
from craterhaul.statics import node_positions_body
from fsw.estimator import PositionEstimator
from fsw.gait import Gait
from fsw.grip_sensing import ENGAGED, RELEASED, GripSensing
from fsw.hop import HopInfeasible, HopOptimizer, HopPlan

# Feedback on the estimate around the eq. 9 trajectory (a 1 kg robot: about 4.5 rad/s, zeta 0.9).
POSITION_GAIN_N_M = 20.0
VELOCITY_GAIN_N_S_M = 8.0
THRUST_RAMP_S = 0.3
GRIP_CONFIRM_TIMEOUT_S = 0.6
PRESS_FRACTION = 0.5
PAYLOAD_FIX_GAIN = 0.2


# The thrust of every tick without a burn: one read-only array, never rebuilt; `step` checks for it by identity.
NO_THRUST = np.zeros(3)
NO_THRUST.flags.writeable = False


class RobotFlightSoftware:
    """The flight software of robot `robot` (see the module docstring)."""

    def __init__(self, profile: Profile, robot: int, initial_position, hop_optimizer: HopOptimizer | None = None):
        self.profile, self.robot = profile, robot
        self.constants = PhysicalConstants.from_profile(profile)
        sim, sensors = profile.simulation, profile.sensors
        self.dt = 1.0 / sim.fsw_rate_hz
        self.estimator = PositionEstimator(initial_position, self.constants.gravity_vector, self.dt,
                                           sensors.beacons, imu_noise=sensors.imu_noise_m_s2,
                                           range_noise=max(sensors.beacon_noise_m, 1e-3),
                                           bias_walk=max(sensors.imu_bias_m_s2, 1e-3))
        self.grip = GripSensing(self.constants.robot_mass, self.constants.gravity_vector)
        self.nodes = node_positions_body(profile.robots.attach_angles_deg, profile.payload.radius_m)
        self.gait = Gait(profile.payload.start, profile.payload.goal, profile.hop.step_m, self.nodes, self.constants)
        self.hop_optimizer = hop_optimizer or HopOptimizer(
            self.constants, profile.robots.thrust_max_n, profile.hop.duration_s, profile.hop.intervals,
            profile.hop.clearance_m, solver=profile.hop.solver)
        self.mode = "GRIPPED"
        self.hops_done = 0
        self.failed_grips = 0
        self.attempts = 0
        self.hold_reason = ""
        self.payload_fix = np.array(profile.payload.start[:2] + [0.0])
        self.plan: HopPlan | None = None
        self.plan_started_s = 0.0
        self.mode_entered_s = 0.0
        self.thrust = NO_THRUST
        self.engage_commanded = True
        self.target = np.zeros(3)
        self.settled_since_s: float | None = None
        self.events: list[tuple[str, str]] = []  # (severity, text) since the last step
        self.hop_solve_times: list[float] = []
        self.impulse_used_n_s = 0.0           # integral of |T| dt: the fuel spent
        self.operator_holding = False
        self.manual_target: np.ndarray | None = None
        self.manual_hop = False
        self.last_time_s = 0.0
        self.aborted = False
        self.settle_s = profile.hop.settle_s
        self.max_attempts = profile.hop.max_attempts

    # ------------------------------------------------------------------------------------------
    # Operator requests (from MAVLink commands); they take effect at the next safe point.

    def operator_hold(self, holding: bool) -> None:
        """HOLD: stay gripped once the current hop (if any) has landed. RESUME clears it."""
        self.operator_holding = holding
        self._event("INFO", f"robot {self.robot}: operator {'hold' if holding else 'resume'}")

    def abort(self) -> None:
        """ABORT: land and grip, then stay gripped for good (SAFE)."""
        self.aborted = True
        self._event("WARNING", f"robot {self.robot}: abort commanded")

    def request_hop(self, x: float, y: float) -> str:
        """HOP_TO: one operator hop to (x, y) when the interlocks allow, then HOLD. '' or why not."""
        if self.mode not in ("GRIPPED", "HOLD"):
            return f"robot is {self.mode}, not gripped"
        self.manual_target = np.array([x, y, 0.0])
        self.operator_holding = False
        self._event("INFO", f"robot {self.robot}: operator hop to [{x:.2f}, {y:.2f}] queued")
        return ""

    def load_route(self, route) -> None:
        """Fly the ground's plan (a `PlannedRoute`) instead of the straight-line gait, from now on."""
        self.gait = route
        self._event("INFO", f"robot {self.robot}: plan loaded ({route.total_hops} team hops)")

    def set_tunable(self, name: str, value: float) -> None:
        if name == "HOP_SETTLE_S":
            self.settle_s = float(value)
        elif name == "HOP_ATTEMPTS":
            self.max_attempts = int(value)

    # ------------------------------------------------------------------------------------------

    def _enter(self, mode: str, now: float) -> None:
        self.mode, self.mode_entered_s = mode, now

    def _event(self, severity: str, text: str) -> None:
        self.events.append((severity, text))

    def _node_position(self) -> np.ndarray:
        x, y, phi = self.payload_fix
        px, py = self.nodes[self.robot]
        return np.array([x + np.cos(phi) * px - np.sin(phi) * py, y + np.sin(phi) * px + np.cos(phi) * py, 0.0])

    def _holding_thrust(self, frame: SensorFrame) -> np.ndarray:
        """In-plane thrust that cancels the tether and the slope's pull, so the spines can catch."""
        tether = frame.tether_tension_n * np.asarray(frame.tether_direction)
        pull = tether + self.constants.robot_mass * self.constants.gravity_vector
        # Press the spines into the rock (a fraction of the normal weight) so they can catch.
        press = PRESS_FRACTION * self.constants.robot_mass * self.constants.gravity_vector[2]
        return np.array([-pull[0], -pull[1], press])

    def _plan_hop(self, now: float) -> bool:
        start = self.estimator.position
        if self.manual_hop:
            self.target = self.manual_target.copy()
        else:
            landing = self.gait.landing(self.robot, self.hops_done + 1)
            self.target = np.array([landing[0], landing[1], 0.0])
        try:
            self.plan = self.hop_optimizer.solve(start, self.target, self._node_position())
        except HopInfeasible as error:
            self._event("CRITICAL", f"robot {self.robot}: {error}")
            self.plan = None
            return False
        self.hop_solve_times.append(self.plan.solve_time_s)
        self.plan_started_s = now
        return True

    # ------------------------------------------------------------------------------------------

    def step(self, frame: SensorFrame, peers: dict[int, RobotStatus], links_ok: bool = True,
             alive: list[bool] | None = None) -> tuple[ActuatorCommand, RobotStatus]:
        """One tick: sense, estimate, decide. `peers` holds the other robots' latest status."""
        now = self.last_time_s = frame.time_s
        estimator = self.estimator
        anchored = self.grip.state == ENGAGED and self.mode in ("GRIPPED", "HOLD", "SAFE", "DONE")
        if anchored:
            estimator.hold_still()
        else:
            estimator.predict(frame.imu_specific_force)
            if frame.contact:
                estimator.update_contact_height()
        if frame.beacon_ranges is not None:
            estimator.update_ranges(frame.beacon_ranges)
        if frame.payload_fix is not None:
            # The payload moves slowly: average the camera fixes (time constant ~1 s) to beat their noise.
            fix = np.asarray(frame.payload_fix, dtype=float)
            self.payload_fix += PAYLOAD_FIX_GAIN * (fix - self.payload_fix)
        grip_state = self.grip.update(engage_commanded=self.engage_commanded, spine_load=frame.spine_load_n,
                                      tension=frame.tether_tension_n, direction=frame.tether_direction,
                                      thrust=self.thrust, speed=math.hypot(estimator.ekf.x[3], estimator.ekf.x[4]),
                                      contact=frame.contact)

        grip_action = "keep"
        mode = self.mode
        if mode in ("GRIPPED", "HOLD") and self.aborted:
            self._event("CRITICAL", f"robot {self.robot}: aborted, gripped and staying")
            self._enter("SAFE", now)
        elif mode in ("GRIPPED", "HOLD") and (not links_ok or self.operator_holding):
            reason = "operator hold" if self.operator_holding else "link lost"
            if mode != "HOLD" or reason != self.hold_reason:
                self._event("WARNING", f"robot {self.robot}: {reason}, holding")
            self.hold_reason = reason
            self._enter("HOLD", now)
        elif mode == "HOLD" and links_ok and not self.operator_holding:
            self._event("INFO", f"robot {self.robot}: {self.hold_reason} cleared, resuming")
            self.hold_reason = ""
            self._enter("GRIPPED", now)

        if self.mode == "GRIPPED":
            self.thrust = NO_THRUST
            hops = [peers[i].hops_done if i in peers else 0 for i in range(self.gait.robots)]
            hops[self.robot] = self.hops_done
            # Interlock: release only when every other live robot reports ENGAGED (no report: not engaged).
            others_engaged = all(i in peers and peers[i].grip_state == ENGAGED for i in range(self.gait.robots)
                                 if i != self.robot and (alive is None or alive[i]))
            manual = self.manual_target is not None
            if self.gait.finished(hops) and not manual:
                self._event("INFO", f"robot {self.robot}: mission complete")
                self._enter("DONE", now)
            elif (manual or self.gait.is_turn(self.robot, hops, alive)) and others_engaged and grip_state == ENGAGED:
                self.manual_hop = manual
                if self.settled_since_s is None:
                    self.settled_since_s = now
                if now - self.settled_since_s >= self.settle_s:
                    grip_action, self.engage_commanded = "release", False
                    self._enter("RELEASING", now)
            else:
                self.settled_since_s = None
        elif self.mode == "RELEASING":
            if grip_state == RELEASED or now - self.mode_entered_s > 0.5:
                self.attempts = 0
                if self._plan_hop(now):
                    self._event("INFO", f"robot {self.robot}: hop {self.hops_done + 1} to "
                                        f"[{self.target[0]:.2f}, {self.target[1]:.2f}]")
                    self._enter("THRUSTING", now)
                else:
                    grip_action, self.engage_commanded = "engage", True
                    self._enter("SAFE", now)
        elif self.mode == "THRUSTING":
            t = now - self.plan_started_s
            position, velocity, feedforward = self.plan.sample(t)
            feedback = POSITION_GAIN_N_M * (position - estimator.position) + \
                VELOCITY_GAIN_N_S_M * (velocity - estimator.velocity)
            self.thrust = feedforward + feedback
            if t >= self.plan.duration:
                grip_action, self.engage_commanded = "engage", True
                self.thrust = self._holding_thrust(frame)
                self._enter("GRIP_ATTEMPT", now)
        elif self.mode == "GRIP_ATTEMPT":
            elapsed = now - self.mode_entered_s
            ramp_start = self.profile.grip.actuation_time_s + 0.05
            fraction = float(np.clip((elapsed - ramp_start) / THRUST_RAMP_S, 0.0, 1.0))
            self.thrust = (1.0 - fraction) * self._holding_thrust(frame)
            if fraction >= 1.0 and grip_state == ENGAGED:
                self.settled_since_s = None
                if self.manual_hop:
                    # An operator hop is not part of the gait: hold where it landed until RESUME.
                    self.manual_target, self.manual_hop, self.operator_holding = None, False, True
                    self._event("INFO", f"robot {self.robot}: operator hop done, holding")
                else:
                    self.hops_done += 1
                self._enter("GRIPPED", now)
            elif elapsed > ramp_start + THRUST_RAMP_S + GRIP_CONFIRM_TIMEOUT_S:
                self.failed_grips += 1
                self.attempts += 1
                self._event("WARNING", f"robot {self.robot}: grip failed at hop {self.hops_done + 1} "
                                       f"(attempt {self.attempts})")
                if self.attempts >= self.max_attempts:
                    self._event("CRITICAL", f"robot {self.robot}: {self.attempts} failed grips, SAFE")
                    grip_action, self.engage_commanded = "engage", True
                    self._enter("SAFE", now)
                elif self._plan_hop(now):
                    grip_action, self.engage_commanded = "release", False
                    self._enter("THRUSTING", now)
                else:
                    self._enter("SAFE", now)
        if self.mode in ("GRIPPED", "SAFE", "DONE", "HOLD"):
            self.thrust = NO_THRUST
            if grip_state == RELEASED and grip_action == "keep":
                # The spines slipped off (or never caught): keep trying to grip where it stands.
                grip_action, self.engage_commanded = "engage", True

        if self.thrust is NO_THRUST:  # most ticks: gripped, nothing to burn
            thrust = [0.0, 0.0, 0.0]
        else:
            thrust = self.thrust.tolist()
            if all(map(math.isfinite, thrust)):
                self.impulse_used_n_s += math.sqrt(thrust[0] ** 2 + thrust[1] ** 2 + thrust[2] ** 2) * self.dt
            else:  # a diverged estimate or plan: never fire a thrust that is not a number
                self._event("CRITICAL", f"robot {self.robot}: thrust {thrust} is not finite: thrusters off, "
                                        "gripping")
                self.thrust, thrust = NO_THRUST, [0.0, 0.0, 0.0]
                grip_action, self.engage_commanded = "engage", True
                self._enter("SAFE", now)
        command = ActuatorCommand(robot=self.robot, frame=frame.frame, thrust=thrust, grip=grip_action)
        status = RobotStatus(robot=self.robot, time_s=now, mode=self.mode, grip_state=grip_state,
                             hops_done=self.hops_done, position=estimator.ekf.x[:3].tolist(),
                             position_sigma=np.sqrt(estimator.ekf.P.diagonal()[:3]).tolist(),
                             failed_grips=self.failed_grips,
                             hold_reason=self.hold_reason)
        return command, status

    def take_events(self) -> list[tuple[str, str]]:
        events, self.events = self.events, []
        return events
