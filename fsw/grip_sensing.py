"""Grip sensing: the robot infers its own grip state from its sensors, never from the plant.

The states are the kernel's `craterhaul.modes.GripState`.
ENGAGED: the spines were commanded to engage and their load cells carry the load the robot
feels (tether tension along the plane plus its own weight along the slope) while the estimate
says it is still. SLIPPING: engaged, but the spines carry much less than that load or the robot
moves. RELEASED: no engagement commanded, or a slip that lasted. Each change needs its evidence
for several consecutive ticks (hysteresis), so one noisy sample never flips the state.
"""

from __future__ import annotations

import math

import numpy as np

from craterhaul.checks import check_number
from craterhaul.modes import GripState

# The kernel's enum members as module names: fsw.link and fsw.node import them, and a global is read
# about ten times faster than an enum class attribute (this runs every tick for every robot).
ENGAGED, SLIPPING, RELEASED = GripState.ENGAGED, GripState.SLIPPING, GripState.RELEASED


class GripSensing:
    """Hysteretic grip-state classifier; `update` once per tick."""

    def __init__(self, robot_mass: float, gravity_vector, *, confirm_ticks: int = 5, slip_speed: float = 0.05,
                 bearing_ratio: float = 0.6):
        check_number("robot_mass", robot_mass)
        check_number("confirm_ticks", confirm_ticks, 1, integer=True)  # 0 would flip on every noisy sample
        check_number("slip_speed", slip_speed)
        check_number("bearing_ratio", bearing_ratio)
        self.robot_mass = robot_mass
        self.gravity = gravity_vector
        self.confirm_ticks, self.slip_speed, self.bearing_ratio = confirm_ticks, slip_speed, bearing_ratio
        self.state: GripState = ENGAGED
        self._evidence = 0
        self.expected_load = 0.0
        self.margin = 0.0
        self.slips = 0  # times the state turned SLIPPING (summary.json's and a campaign row's `slips`)

    @property
    def gravity(self) -> np.ndarray:
        """The gravity the robot feels, in the frame its loads are judged in (navigation turns it on a terrain)."""
        return self._gravity

    @gravity.setter
    def gravity(self, gravity_vector) -> None:
        self._gravity = np.asarray(gravity_vector, dtype=float)
        # The weight's in-plane part as plain floats, once per gravity: the load is judged every tick.
        self._weight_x, self._weight_y = (self.robot_mass * self._gravity[:2]).tolist()

    def expected_spine_load(self, tension: float, direction, thrust) -> float:
        """The tangential load the spines must bear if they hold: tether + weight + thrust, in-plane."""
        # Arrays (the controller's thrust, a direction turned on a terrain) read as plain floats: the same sums,
        # without numpy scalars in them (every robot, every tick).
        if type(thrust) is np.ndarray:
            thrust = thrust.tolist()
        if type(direction) is np.ndarray:
            direction = direction.tolist()
        return math.hypot(tension * direction[0] + self._weight_x + thrust[0],
                          tension * direction[1] + self._weight_y + thrust[1])

    def update(self, *, engage_commanded: bool, spine_load: float, tension: float, direction, thrust,
               speed: float, contact: bool) -> GripState:
        self.expected_load = self.expected_spine_load(tension, direction, thrust)
        bearing = spine_load >= self.bearing_ratio * self.expected_load - 0.1
        still = speed < self.slip_speed
        self.margin = spine_load - self.expected_load
        if not engage_commanded:
            wanted = RELEASED if spine_load < 0.2 else self.state
        elif self.state == ENGAGED:
            wanted = ENGAGED if (bearing and still) else SLIPPING
        elif self.state == SLIPPING:
            wanted = ENGAGED if (bearing and still) else RELEASED
        else:  # RELEASED, engagement commanded: engaged once it bears the load in contact
            wanted = ENGAGED if (bearing and still and contact and spine_load > 0.05) else RELEASED
        if wanted == self.state:
            self._evidence = 0
        else:
            self._evidence += 1
            if self._evidence >= self.confirm_ticks:
                self.state, self._evidence = wanted, 0
                if wanted == SLIPPING:
                    self.slips += 1
        return self.state
