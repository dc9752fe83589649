"""The hop controller: plan the eq. 9 hop, track it with feedback, ramp the thrust off, count the fuel.

The commander says what to do (plan a hop, fly it, hold thrust for the spines to catch, ramp off,
thrusters off); `HopController` computes the thrust that does it and keeps its bookkeeping: the
plan flown and when it started, the target, this tick's thrust, the impulse spent. It reads no
sensors of its own: the estimate and the frame's tether reading are passed in.
"""

from __future__ import annotations

import math

import numpy as np

from craterhaul.messages import SensorFrame
from craterhaul.model import PhysicalConstants
from fsw.hop import HopOptimizer, HopPlan

# Feedback on the estimate around the eq. 9 trajectory (a 1 kg robot: about 4.5 rad/s, zeta 0.9).
POSITION_GAIN_N_M = 20.0
VELOCITY_GAIN_N_S_M = 8.0
THRUST_RAMP_S = 0.3
# The thrust ramp starts this long after the spines' actuation time, once they have caught.
RAMP_MARGIN_S = 0.05
PRESS_FRACTION = 0.5

# The thrust of every tick without a burn: one read-only array, never rebuilt; checked for by identity.
NO_THRUST = np.zeros(3)
NO_THRUST.flags.writeable = False


class HopController:
    """Thrust for one robot (see the module docstring)."""

    def __init__(self, constants: PhysicalConstants, hop_optimizer: HopOptimizer, grip_actuation_s: float):
        self.constants = constants
        self.hop_optimizer = hop_optimizer
        self.ramp_start_s = grip_actuation_s + RAMP_MARGIN_S  # from the grip command to the ramp's start
        self.ramp_end_s = self.ramp_start_s + THRUST_RAMP_S
        self.plan: HopPlan | None = None
        self.plan_started_s = 0.0
        self.hold_position: np.ndarray | None = None  # where the holding thrust is for (terrain: its normal)
        self.target = np.zeros(3)
        self.thrust = NO_THRUST
        self.hop_solve_times: list[float] = []
        self.impulse_used_n_s = 0.0  # integral of |T| dt: the fuel spent

    def plan_hop(self, now: float, start: np.ndarray, target: np.ndarray, node: np.ndarray,
                 landing_node: np.ndarray | None = None) -> None:
        """Solve eq. 9 from `start` to `target` (the tether to `node`; at landing to `landing_node`, if the
        payload will have moved); the hop starts at `now`. Raises `HopInfeasible` (and keeps no plan) when
        there is none. A hop to the landing just flown to is the retry of a failed grip (`HopOptimizer.node_models`)."""
        retry = bool(np.array_equal(target, self.target))
        self.target = target
        self.plan = None
        self.plan = self.hop_optimizer.solve(start, target, node, landing_node=landing_node, retry=retry)
        self.hop_solve_times.append(self.plan.solve_time_s)
        self.plan_started_s = now

    def track(self, now: float, position: np.ndarray, velocity: np.ndarray) -> bool:
        """Thrust along the plan: its feedforward plus feedback on the estimate. True once the hop's time is up."""
        t = now - self.plan_started_s
        planned_position, planned_velocity, feedforward = self.plan.sample(t)
        feedback = POSITION_GAIN_N_M * (planned_position - position) + \
            VELOCITY_GAIN_N_S_M * (planned_velocity - velocity)
        self.thrust = feedforward + feedback
        return t >= self.plan.duration

    def hold(self, frame: SensorFrame, position: np.ndarray | None = None) -> None:
        """The thrust that holds the robot where it is (at the landing point, so the spines can catch; on a
        terrain also at a release, so it does not slide off as the spines let go). `position`: where it is
        (on a terrain its surface's normal orients the hold; the plane's is z)."""
        self.hold_position = position
        self.thrust = self._holding_thrust(frame)

    def ramp_off(self, elapsed: float, frame: SensorFrame) -> float:
        """The holding thrust ramped off, `elapsed` seconds after the grip command; the fraction gone (0 to 1)."""
        fraction = float(min(max((elapsed - self.ramp_start_s) / THRUST_RAMP_S, 0.0), 1.0))  # np.clip: 2.5% of a climb
        self.thrust = (1.0 - fraction) * self._holding_thrust(frame)
        return fraction

    def off(self) -> None:
        self.thrust = NO_THRUST

    def burn(self, dt: float) -> tuple[list[float], bool]:
        """This tick's thrust and whether it is finite; its impulse counted when it is (the commander
        cuts the thrusters when it is not: a diverged estimate or plan)."""
        if self.thrust is NO_THRUST:  # most ticks: gripped, nothing to burn
            return [0.0, 0.0, 0.0], True
        thrust = self.thrust.tolist()
        if not all(map(math.isfinite, thrust)):
            return thrust, False
        self.impulse_used_n_s += math.sqrt(thrust[0] ** 2 + thrust[1] ** 2 + thrust[2] ** 2) * dt
        return thrust, True

    def _holding_thrust(self, frame: SensorFrame) -> np.ndarray:
        """Thrust that cancels the tether's and gravity's pull along the surface and presses the spines into the
        rock (a fraction of the weight's normal part), so they can catch. On the plane: in the plane, pressing
        along z (the paper's). On a terrain, along the local surface at `hold_position`, pressing along its
        normal, and cancelling any normal pull that would lift the robot off the rock."""
        constants = self.constants
        tether = frame.tether_tension_n * np.asarray(frame.tether_direction)
        weight = constants.robot_mass * constants.gravity_vector
        pull = tether + weight
        terrain = getattr(self.hop_optimizer, "terrain", None)
        if terrain is None or self.hold_position is None:
            press = PRESS_FRACTION * weight[2]
            return np.array([-pull[0], -pull[1], press])
        normal = np.array(terrain.normal_at(float(self.hold_position[0]), float(self.hold_position[1])))
        pull_normal = float(pull @ normal)
        press = PRESS_FRACTION * float(weight @ normal)  # negative: into the rock
        return -(pull - pull_normal * normal) + (press - max(pull_normal, 0.0)) * normal
