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

Interlocks: a robot releases only on its turn of the gait (or for an operator hop), once it has been
engaged for `settle_s`, and only under the team rule (docs/interlock.md): every other live robot's
status among this frame's peers reports ENGAGED in a mode on its spines (not RELEASING, THRUSTING or
GRIP_ATTEMPT), no more than L + 1 frames old. The gait's turns never overlap; an operator hop begins only
in its robot's release slot and, off its turn, once the robot whose turn it is is held, so that two
robots can never decide in frames too close for either to see the other's status. Abort, hold and
resume act only while it is on its spines (a hop in the air lands first); a robot on its spines never
thrusts, and re-grips if they slip.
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
# A gait hop whose grip catches farther than this from its target (by the estimate) did not reach its landing: the
# robot fell (a thruster fault) and flies the hop again, SAFE after `max_attempts` such misses. Landings miss by
# 0.04 m on the paper's climbs and by up to 0.73 m on the crater traverse, a thruster-less hop by 2.5 m.
LANDING_TOLERANCE_M = 1.0
# The members as module names: a global is read about ten times faster than an enum class attribute.
GRIPPED, RELEASING, THRUSTING, GRIP_ATTEMPT = Mode.GRIPPED, Mode.RELEASING, Mode.THRUSTING, Mode.GRIP_ATTEMPT
HOLD, SAFE, DONE = Mode.HOLD, Mode.SAFE, Mode.DONE
WAITING = (GRIPPED, HOLD)  # on its spines, and may still hop (not SAFE, not DONE)
# A peer in one of these may begin a release on its turn at any frame (HOLD, SAFE and DONE may not).
WAITING_TO_TURN = frozenset({GRIPPED, *AIRBORNE})
KEEP = "keep"


class Commander:
    """Modes and interlocks of robot `robot` (see the module docstring)."""

    def __init__(self, robot: int, gait: Gait | PlannedRoute, navigation: Navigation, controller: HopController,
                 *, settle_s: float, max_attempts: int, frame_period_s: float, status_latency_frames: int = 0):
        self.robot, self.gait = robot, gait
        # The team rule's timing: a peer's status reaches this robot L + 1 frames after the frame it
        # describes (L = simulation.command_delay_frames, sim_hil/lockstep.py).
        self.frame_period_s, self.status_latency_frames = frame_period_s, status_latency_frames
        self.navigation, self.controller = navigation, controller
        self.settle_s, self.max_attempts = settle_s, max_attempts
        self.mode = GRIPPED
        self.mode_entered_s = 0.0
        self.hops_done = 0
        self.failed_grips = 0
        self.attempts = 0                         # grip attempts at the current landing
        self.missed_landings = 0                  # gait hops in a row that gripped short of their landing
        self.hold_reason = ""
        self.settled_since_s: float | None = None
        self.engage_commanded = True
        self.operator_holding = False
        self.manual_target: np.ndarray | None = None
        self.manual_hop = False                   # the hop in flight is the operator's
        self.aborted = False
        self.events: list[tuple[str, str]] = []  # (severity, text) since the last take
        # The peers' statuses and liveliness of the frame stepped last: what an operator request is judged on.
        self.peers: dict[int, RobotStatus] = {}
        self.alive: list[bool] | None = None

    # ------------------------------------------------------------------------------------------
    # Operator requests (from MAVLink commands); they take effect at the next safe point.

    def operator_hold(self, holding: bool) -> None:
        self.operator_holding = holding
        self._event("INFO", f"robot {self.robot}: operator {'hold' if holding else 'resume'}")

    def abort(self) -> None:
        self.aborted = True
        self._event("WARNING", f"robot {self.robot}: abort commanded")

    def request_hop(self, x: float, y: float) -> str:
        """An operator hop: '' (queued: it leaves its grip once the team rule holds in its slot) or why not.

        Denied when the robot is not on its spines and waiting, or when a peer's status of the last frame
        already breaks the team rule (a peer off its grip or not ENGAGED). A peer not heard from yet does
        not deny the request: the release itself still waits for every live peer's report."""
        if self.mode not in WAITING:
            return f"robot is {self.mode}, not gripped"
        reason = self.peer_off_grip(self.peers, self.alive)
        if reason:
            self._event("WARNING", f"robot {self.robot}: operator hop to [{x:.2f}, {y:.2f}] denied: {reason}")
            return f"hop denied: {reason}"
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
        self.peers, self.alive = peers, alive
        self._supervise(now, links_ok)
        mode = self.mode
        if mode == GRIPPED:
            action = self._gripped(frame, grip_state, peers, alive)
        elif mode == RELEASING:
            action = self._releasing(now, frame, grip_state)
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
            target = self.navigation.landing_point(self.manual_target[0], self.manual_target[1])
        else:
            landing = self.gait.landing(self.robot, self.hops_done + 1)
            target = self.navigation.landing_point(landing[0], landing[1])
        peers = {i: status.position for i, status in self.peers.items() if i != self.robot}
        try:
            self.controller.plan_hop(now, start, target, self.navigation.node_position(),
                                     self.navigation.node_at_landing(target, peers))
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
            self.settled_since_s = None  # back from HOLD, the settle time starts again
            self._enter(HOLD, now)
        elif mode == HOLD:
            self._event("INFO", f"robot {self.robot}: {self.hold_reason} cleared, resuming")
            self.hold_reason = ""
            self._enter(GRIPPED, now)

    def _gripped(self, frame: SensorFrame, grip_state: GripState, peers: dict[int, RobotStatus],
                 alive: list[bool] | None) -> str:
        self.controller.off()
        now = frame.time_s
        hops = [peers[i].hops_done if i in peers else 0 for i in range(self.gait.robots)]
        hops[self.robot] = self.hops_done
        manual = self.manual_target is not None
        if self.gait.finished(hops) and not manual:
            self._event("INFO", f"robot {self.robot}: mission complete")
            self._enter(DONE, now)
            return KEEP
        my_turn = self.gait.is_turn(self.robot, hops, alive)
        if ((my_turn or (manual and self._turn_holder_held(hops, peers, alive))) and grip_state == ENGAGED
                and not self.team_interlock(now, peers, alive)):
            self.manual_hop = manual
            if self.settled_since_s is None:
                self.settled_since_s = now
            # The gait's own turns never overlap (a turn passes on only once the robot before has landed);
            # an operator hop takes its robot's release slot so that it never overlaps another one.
            if now - self.settled_since_s >= self._settle_needed_s() and (not manual or self.release_slot(frame.frame)):
                self._enter(RELEASING, now)
                self._hold_at_release(frame)
                return self._grip(engage=False)
        else:
            self.settled_since_s = None
        return KEEP

    def _settle_needed_s(self) -> float:
        """How long to stay engaged before a release: `settle_s`, but never under 2 L + 1 frames (and a half,
        for rounding), so that a robot back from HOLD cannot release before a peer that saw it held does."""
        return max(self.settle_s, (2 * self.status_latency_frames + 1.5) * self.frame_period_s)

    def _turn_holder_held(self, hops: list[int], peers: dict[int, RobotStatus], alive: list[bool] | None) -> bool:
        """Off its turn, an operator hop waits until the robot whose turn it is (as far as this robot can tell
        from its peers' hop counts) is held (HOLD, SAFE or DONE), gone, or the route is finished: that robot
        cannot then begin the gait's release before seeing this one in the air. A route that does not name
        the other robots' turns (an uploaded plan) needs every other live robot held."""
        if self.gait.finished(hops):
            return True
        others = [i for i in range(self.gait.robots) if i != self.robot and (alive is None or alive[i])]
        holders = [i for i in others if self.gait.is_turn(i, hops, alive)] or others
        return all(i in peers and peers[i].mode not in WAITING_TO_TURN for i in holders)

    def peer_off_grip(self, peers: dict[int, RobotStatus], alive: list[bool] | None) -> str:
        """The first live peer whose status breaks the team rule (off its grip by mode, or not ENGAGED), in
        words ("robot 1 is RELEASING"); '' when none does. Peers with no status are not judged here."""
        for other, status in peers.items():
            if other == self.robot or (alive is not None and not alive[other]):
                continue
            if status.mode in AIRBORNE:
                return f"robot {other} is {status.mode}"
            if status.grip_state != ENGAGED:
                return f"robot {other} is {status.grip_state}"
        return ""

    def team_interlock(self, now: float, peers: dict[int, RobotStatus], alive: list[bool] | None) -> str:
        """The team rule on this frame's peers: '' when every other live robot reports ENGAGED in a mode on
        its spines, in a status at most L + 1 frames old (the lockstep's latency: an older one may hide a
        release); else why not, in words. A live robot that has not reported blocks the release."""
        latest = self.status_latency_frames + 1
        for other in range(self.gait.robots):
            if other == self.robot or (alive is not None and not alive[other]):
                continue
            status = peers.get(other)
            if status is None:
                return f"robot {other} has not reported"
            age = round((now - status.time_s) / self.frame_period_s)
            if age > latest:
                return f"robot {other}'s status is {age} frames old (more than {latest})"
        return self.peer_off_grip(peers, alive)

    def release_slot(self, frame_index: int) -> bool:
        """Whether frame `frame_index` is this robot's slot to begin a release: frames k with
        k mod (N (L + 1)) = i (L + 1). Two robots' slots are always at least L + 1 frames apart, so the
        later of two releases sees the earlier one in its peers' statuses (docs/interlock.md)."""
        width = self.status_latency_frames + 1
        return frame_index % (self.gait.robots * width) == self.robot * width

    def _hold_at_release(self, frame: SensorFrame) -> None:
        """On a terrain, hold thrust from the release command on: a robot whose spines let go on a steep wall
        against its tether otherwise slides (metres a second within the release's few frames) before its hop's
        thrust begins, and lands against a tether the slide has stretched. On the plane the paper's release
        (no thrust until the hop) stands."""
        if self.navigation.belief.terrain is not None:
            self.controller.hold(frame, self.navigation.estimator.position)

    def _releasing(self, now: float, frame: SensorFrame, grip_state: GripState) -> str:
        self._hold_at_release(frame)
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
            self.controller.hold(frame, self.controller.target)
            self._enter(GRIP_ATTEMPT, now)
            return self._grip(engage=True)
        return KEEP

    def _grip_attempt(self, now: float, frame: SensorFrame, grip_state: GripState) -> str:
        elapsed = now - self.mode_entered_s
        fraction = self.controller.ramp_off(elapsed, frame)
        if fraction >= 1.0 and grip_state == ENGAGED:
            return self._landed(now)
        elif elapsed > self.controller.ramp_end_s + GRIP_CONFIRM_TIMEOUT_S:
            return self._grip_failed(now)
        return KEEP

    def _landed(self, now: float) -> str:
        self.settled_since_s = None
        if self.manual_hop:
            # An operator hop is not part of the gait: hold where it landed until RESUME.
            self.manual_target, self.manual_hop, self.operator_holding = None, False, True
            self._event("INFO", f"robot {self.robot}: operator hop done, holding")
        elif (miss := self._landing_miss()) > LANDING_TOLERANCE_M:
            # Gripped, but not where the hop was for: not a hop done (the team's formation would be wrong for
            # the round), so its turn stays and it flies the hop again from here.
            self.missed_landings += 1
            x, y = self.controller.target[:2].tolist()
            self._event("WARNING", f"robot {self.robot}: gripped {miss:.2f} m from hop {self.hops_done + 1}'s target "
                                   f"[{x:.2f}, {y:.2f}]: not counted ({self.missed_landings} in a row)")
            if self.missed_landings >= self.max_attempts:
                self._event("CRITICAL", f"robot {self.robot}: {self.missed_landings} landings missed, SAFE")
                self._enter(SAFE, now)
                return KEEP
        else:
            self.missed_landings = 0
            self.hops_done += 1
        self._enter(GRIPPED, now)
        return KEEP

    def _landing_miss(self) -> float:
        """How far (m, along the slope) the estimate lies from the hop's target."""
        position, target = self.navigation.estimator.ekf.x, self.controller.target
        return float(np.hypot(position[0] - target[0], position[1] - target[1]))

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
