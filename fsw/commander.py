"""The commander: one robot's modes and interlocks (as PX4's commander is to its controllers).

`Commander.step` runs the mode machine once per tick on the grip state and the peers' statuses,
tells the hop controller (`fsw.controller`) what to fly, and returns the grip action of the tick.

    GRIPPED       spines engaged, waiting for its turn
    RELEASING     its turn: spines commanded free, waiting for the load cells to read zero
    THRUSTING     flying the eq. 9 thrust profile, with feedback on the estimate
    GRIP_ATTEMPT  at the landing point: holding thrust, spines engaging, thrust ramped off
    HOLD          a peer or the ground is lost, or the operator holds: stay gripped
    SAFE          the grip failed too often, no hop is feasible, or a thrust was not finite: stay gripped
    DONE          the mission's last round is complete

Interlocks: a robot releases only on its turn of the gait, once it has been engaged for `settle_s`
and every other live robot reports ENGAGED; abort, hold and resume act only while it is on its
spines (a hop in the air lands first); a robot on its spines never thrusts, and re-grips if they slip.
"""

from __future__ import annotations

import numpy as np

from craterhaul.messages import RobotStatus, SensorFrame
from craterhaul.modes import AIRBORNE, GripState, Mode
from fsw.controller import HopController
from fsw.gait import Gait, PlannedRoute
from fsw.grip_sensing import ENGAGED, RELEASED
from fsw.hop import HopInfeasible
from fsw.navigation import Navigation

GRIP_CONFIRM_TIMEOUT_S = 0.6   # after the thrust ramp: how long the spines may take to report ENGAGED
RELEASE_TIMEOUT_S = 0.5        # the load cells should read zero by then; fly anyway
# The members as module names: a global is read about ten times faster than an enum class attribute.
GRIPPED, RELEASING, THRUSTING, GRIP_ATTEMPT = Mode.GRIPPED, Mode.RELEASING, Mode.THRUSTING, Mode.GRIP_ATTEMPT
HOLD, SAFE, DONE = Mode.HOLD, Mode.SAFE, Mode.DONE
WAITING = (GRIPPED, HOLD)  # on its spines, and may still hop (not SAFE, not DONE)
KEEP = "keep"


class Commander:
    """Modes and interlocks of robot `robot` (see the module docstring)."""

    def __init__(self, robot: int, gait: Gait | PlannedRoute, navigation: Navigation, controller: HopController,
                 *, settle_s: float, max_attempts: int):
        self.robot, self.gait = robot, gait
        self.navigation, self.controller = navigation, controller
        self.settle_s, self.max_attempts = settle_s, max_attempts
        self.mode = GRIPPED
        self.mode_entered_s = 0.0
        self.hops_done = 0
        self.failed_grips = 0
        self.attempts = 0                         # grip attempts at the current landing
        self.hold_reason = ""
        self.settled_since_s: float | None = None
        self.engage_commanded = True
        self.operator_holding = False
        self.manual_target: np.ndarray | None = None
        self.manual_hop = False                   # the hop in flight is the operator's
        self.aborted = False
        self.events: list[tuple[str, str]] = []  # (severity, text) since the last take

    # ------------------------------------------------------------------------------------------
    # Operator requests (from MAVLink commands); they take effect at the next safe point.

    def operator_hold(self, holding: bool) -> None:
        self.operator_holding = holding
        self._event("INFO", f"robot {self.robot}: operator {'hold' if holding else 'resume'}")

    def abort(self) -> None:
        self.aborted = True
        self._event("WARNING", f"robot {self.robot}: abort commanded")

    def request_hop(self, x: float, y: float) -> str:
        if self.mode not in WAITING:
            return f"robot is {self.mode}, not gripped"
        self.manual_target = np.array([x, y, 0.0])
        self.operator_holding = False
        self._event("INFO", f"robot {self.robot}: operator hop to [{x:.2f}, {y:.2f}] queued")
        return ""

    def load_route(self, route: PlannedRoute) -> None:
        self.gait = route
        self._event("INFO", f"robot {self.robot}: plan loaded ({route.total_hops} team hops)")

    # ------------------------------------------------------------------------------------------

    def step(self, frame: SensorFrame, grip_state: GripState, peers: dict[int, RobotStatus], links_ok: bool = True,
             alive: list[bool] | None = None) -> str:
        """One tick of the mode machine; the grip action ("keep", "engage" or "release")."""
        now = frame.time_s
        self._supervise(now, links_ok)
        mode = self.mode
        if mode == GRIPPED:
            action = self._gripped(now, grip_state, peers, alive)
        elif mode == RELEASING:
            action = self._releasing(now, grip_state)
        elif mode == THRUSTING:
            action = self._thrusting(now, frame)
        elif mode == GRIP_ATTEMPT:
            action = self._grip_attempt(now, frame, grip_state)
        else:
            action = KEEP
        if self.mode not in AIRBORNE:  # on its spines: never thrust
            self.controller.off()
            if grip_state == RELEASED and action == KEEP:
                # The spines slipped off (or never caught): keep trying to grip where it stands.
                action = self._grip(engage=True)
        return action

    def cut_thrust(self, now: float, thrust: list[float]) -> str:
        """The interlock on a thrust that is not a number (a diverged estimate or plan): off, grip, SAFE."""
        self._event("CRITICAL", f"robot {self.robot}: thrust {thrust} is not finite: thrusters off, gripping")
        self.controller.off()
        self._enter(SAFE, now)
        return self._grip(engage=True)

    def plan_hop(self, now: float) -> bool:
        """Have the controller plan the next hop (the gait's, or the operator's); False (and a CRITICAL
        event) when no hop is feasible."""
        estimator = self.navigation.estimator
        start = estimator.position
        if self.manual_hop:
            target = self.manual_target.copy()
        else:
            landing = self.gait.landing(self.robot, self.hops_done + 1)
            target = np.array([landing[0], landing[1], 0.0])
        try:
            self.controller.plan_hop(now, start, target, self.navigation.node_position())
        except HopInfeasible as error:
            self._event("CRITICAL", f"robot {self.robot}: {error}")
            return False
        return True

    def take_events(self) -> list[tuple[str, str]]:
        events, self.events = self.events, []
        return events

    # ------------------------------------------------------------------------------------------

    def _supervise(self, now: float, links_ok: bool) -> None:
        """Abort, hold and resume: only while waiting on its spines (a hop in flight lands first)."""
        mode = self.mode
        if mode not in WAITING:
            return
        if self.aborted:
            self._event("CRITICAL", f"robot {self.robot}: aborted, gripped and staying")
            self._enter(SAFE, now)
        elif not links_ok or self.operator_holding:
            reason = "operator hold" if self.operator_holding else "link lost"
            if mode != HOLD or reason != self.hold_reason:
                self._event("WARNING", f"robot {self.robot}: {reason}, holding")
            self.hold_reason = reason
            self._enter(HOLD, now)
        elif mode == HOLD:
            self._event("INFO", f"robot {self.robot}: {self.hold_reason} cleared, resuming")
            self.hold_reason = ""
            self._enter(GRIPPED, now)

    def _gripped(self, now: float, grip_state: GripState, peers: dict[int, RobotStatus],
                 alive: list[bool] | None) -> str:
        self.controller.off()
        hops = [peers[i].hops_done if i in peers else 0 for i in range(self.gait.robots)]
        hops[self.robot] = self.hops_done
        manual = self.manual_target is not None
        if self.gait.finished(hops) and not manual:
            self._event("INFO", f"robot {self.robot}: mission complete")
            self._enter(DONE, now)
        elif ((manual or self.gait.is_turn(self.robot, hops, alive)) and self._others_engaged(peers, alive)
              and grip_state == ENGAGED):
            self.manual_hop = manual
            if self.settled_since_s is None:
                self.settled_since_s = now
            if now - self.settled_since_s >= self.settle_s:
                self._enter(RELEASING, now)
                return self._grip(engage=False)
        else:
            self.settled_since_s = None
        return KEEP

    def _others_engaged(self, peers: dict[int, RobotStatus], alive: list[bool] | None) -> bool:
        """The release interlock: every other live robot reports ENGAGED (no report: not engaged)."""
        return all(i in peers and peers[i].grip_state == ENGAGED for i in range(self.gait.robots)
                   if i != self.robot and (alive is None or alive[i]))

    def _releasing(self, now: float, grip_state: GripState) -> str:
        if grip_state == RELEASED or now - self.mode_entered_s > RELEASE_TIMEOUT_S:
            self.attempts = 0
            if self.plan_hop(now):
                target = self.controller.target
                self._event("INFO", f"robot {self.robot}: hop {self.hops_done + 1} to "
                                    f"[{target[0]:.2f}, {target[1]:.2f}]")
                self._enter(THRUSTING, now)
            else:
                self._enter(SAFE, now)
                return self._grip(engage=True)
        return KEEP

    def _thrusting(self, now: float, frame: SensorFrame) -> str:
        estimator = self.navigation.estimator
        if self.controller.track(now, estimator.position, estimator.velocity):
            self.controller.hold(frame)
            self._enter(GRIP_ATTEMPT, now)
            return self._grip(engage=True)
        return KEEP

    def _grip_attempt(self, now: float, frame: SensorFrame, grip_state: GripState) -> str:
        elapsed = now - self.mode_entered_s
        fraction = self.controller.ramp_off(elapsed, frame)
        if fraction >= 1.0 and grip_state == ENGAGED:
            self._landed(now)
        elif elapsed > self.controller.ramp_end_s + GRIP_CONFIRM_TIMEOUT_S:
            return self._grip_failed(now)
        return KEEP

    def _landed(self, now: float) -> None:
        self.settled_since_s = None
        if self.manual_hop:
            # An operator hop is not part of the gait: hold where it landed until RESUME.
            self.manual_target, self.manual_hop, self.operator_holding = None, False, True
            self._event("INFO", f"robot {self.robot}: operator hop done, holding")
        else:
            self.hops_done += 1
        self._enter(GRIPPED, now)

    def _grip_failed(self, now: float) -> str:
        """No grip at the landing: fly the hop again from where it is, or SAFE after `max_attempts`."""
        self.failed_grips += 1
        self.attempts += 1
        self._event("WARNING", f"robot {self.robot}: grip failed at hop {self.hops_done + 1} "
                               f"(attempt {self.attempts})")
        if self.attempts >= self.max_attempts:
            self._event("CRITICAL", f"robot {self.robot}: {self.attempts} failed grips, SAFE")
            self._enter(SAFE, now)
            return self._grip(engage=True)
        if self.plan_hop(now):
            self._enter(THRUSTING, now)
            return self._grip(engage=False)
        self._enter(SAFE, now)
        return KEEP

    def _grip(self, engage: bool) -> str:
        self.engage_commanded = engage
        return "engage" if engage else "release"

    def _enter(self, mode: Mode, now: float) -> None:
        self.mode, self.mode_entered_s = mode, now

    def _event(self, severity: str, text: str) -> None:
        self.events.append((severity, text))
