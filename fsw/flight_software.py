"""One robot's flight software: the composition of its belief, navigation, commander and controller.

`RobotFlightSoftware.step(frame, peers, links_ok)` turns one `SensorFrame` into one
`ActuatorCommand` and the robot's `RobotStatus`. It acts only on its own estimate and sensors
and on what its peers report; it has no clock (time comes in the frame) and does no I/O, so the
in-process simulator and the Zenoh robot node run exactly the same code. One tick, by job:

    navigation  (fsw/navigation.py)  sensors -> estimate (EKF, fsw/estimator.py), payload fix, grip state
    commander   (fsw/commander.py)   modes and interlocks: the mode machine, the team's release rule
                                     (docs/interlock.md), hold/abort
    controller  (fsw/controller.py)  thrust: eq. 9 hop plans (fsw/hop.py) tracked with feedback, thrust
                                     ramp, fuel bookkeeping

Every number about the world comes from the robot's `RobotBelief` (fsw/belief.py), never from the
plant's constants: by default the profile's values, but a belief may differ from the world.
"""

from __future__ import annotations

import math

import numpy as np

from craterhaul.messages import ActuatorCommand, RobotStatus, SensorFrame
from craterhaul.model import PhysicalConstants
from craterhaul.modes import AIRBORNE, Mode
from craterhaul.profile import Profile
from fsw.belief import RobotBelief
from fsw.commander import Commander
from fsw.controller import NO_THRUST, POSITION_GAIN_N_M, VELOCITY_GAIN_N_S_M, HopController
from fsw.estimator import position_variances
from fsw.gait import Gait, PlannedRoute
from fsw.hop import HopOptimizer
from fsw.navigation import Navigation

# Re-exported: callers read the feedback gains and the no-thrust array from here.
__all__ = ["NO_THRUST", "POSITION_GAIN_N_M", "VELOCITY_GAIN_N_S_M", "RobotFlightSoftware"]


class _Part:
    """An attribute of the flight software that lives in one of its parts (read and written through)."""

    def __init__(self, part: str):
        self.part = part

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, software, owner=None):
        return self if software is None else getattr(getattr(software, self.part), self.name)

    def __set__(self, software, value) -> None:
        setattr(getattr(software, self.part), self.name, value)


class RobotFlightSoftware:
    """The flight software of robot `robot` (see the module docstring).

    `initial_position`: where the robot believes it starts (default: the belief's, or its formation
    slot); `belief`: its model of the world (default: `RobotBelief.from_profile(profile, robot)`).
    """

    def __init__(self, profile: Profile, robot: int, initial_position=None, hop_optimizer: HopOptimizer | None = None,
                 belief: RobotBelief | None = None):
        if belief is None:
            start = {} if initial_position is None else {"start_position": initial_position}
            belief = RobotBelief.from_profile(profile, robot, **start)
        elif belief.robot != robot:
            raise ValueError(f"belief.robot = {belief.robot}: a belief of another robot than robot {robot}")
        elif initial_position is not None and tuple(np.asarray(initial_position, dtype=float)) != belief.start_position:
            raise ValueError(f"initial_position = {np.asarray(initial_position, dtype=float).tolist()}: differs "
                             f"from the belief's start {list(belief.start_position)} (give the start in one of them)")
        self.profile, self.robot, self.belief = profile, robot, belief
        hop = profile.hop
        self.dt = 1.0 / profile.simulation.fsw_rate_hz
        self.navigation = Navigation(belief, self.dt)
        # Constants believed otherwise than the profile's (a model-mismatch fault) make a hop NLP of their own: it is
        # solved interpreted, since compiling a structure one run uses costs 15-30 s of a core, more than it saves.
        native = belief.constants == PhysicalConstants.from_profile(profile)
        self.controller = HopController(belief.constants, hop_optimizer or HopOptimizer(
            belief.constants, belief.thrust_max_n, hop.duration_s, hop.intervals, hop.clearance_m,
            solver=hop.solver, terrain=belief.terrain, native=native), belief.grip_actuation_s)
        gait = Gait(belief.payload_start, profile.payload.goal, hop.step_m, belief.nodes, belief.constants)
        # Peers' statuses come with the frames, L + 1 frames old (the lockstep's command delay L).
        self.commander = Commander(robot, gait, self.navigation, self.controller, settle_s=hop.settle_s,
                                   max_attempts=hop.max_attempts, frame_period_s=self.dt,
                                   status_latency_frames=profile.simulation.command_delay_frames)
        self.last_time_s = 0.0

    # What the link, the node and the tests read (and a few set) of the parts.
    estimator, grip, payload_fix = _Part("navigation"), _Part("navigation"), _Part("navigation")
    plan, plan_started_s, target = _Part("controller"), _Part("controller"), _Part("controller")
    thrust, impulse_used_n_s = _Part("controller"), _Part("controller")
    hop_solve_times, hop_optimizer = _Part("controller"), _Part("controller")
    gait, hops_done, failed_grips = _Part("commander"), _Part("commander"), _Part("commander")
    aborted, operator_holding, manual_target = _Part("commander"), _Part("commander"), _Part("commander")
    hold_reason, engage_commanded, events = _Part("commander"), _Part("commander"), _Part("commander")
    settle_s, max_attempts = _Part("commander"), _Part("commander")

    @property
    def mode(self) -> Mode:
        return self.commander.mode

    @mode.setter
    def mode(self, mode: str) -> None:
        self.commander.mode = Mode(mode)

    @property
    def slips(self) -> int:
        """Times this robot's grip sensing turned SLIPPING."""
        return self.navigation.grip.slips

    @property
    def constants(self):
        """The physical constants the robot believes (not the plant's)."""
        return self.belief.constants

    # ------------------------------------------------------------------------------------------
    # Operator requests (from MAVLink commands); they take effect at the next safe point.

    def operator_hold(self, holding: bool) -> None:
        """HOLD: stay gripped once the current hop (if any) has landed. RESUME clears it."""
        self.commander.operator_hold(holding)

    def abort(self) -> None:
        """ABORT: land and grip, then stay gripped for good (SAFE)."""
        self.commander.abort()

    def request_hop(self, x: float, y: float) -> str:
        """HOP_TO: one operator hop to (x, y), then HOLD. '' (queued: the robot leaves its grip once the team
        rule holds, in its release slot) or why not ("hop denied: robot 1 is RELEASING")."""
        return self.commander.request_hop(x, y)

    def interlock_reason(self) -> str:
        """Why the team rule forbids this robot to leave its grip now, judged on the peers of the last frame
        stepped ('' when it allows it): what a RELEASE command's refusal can name."""
        commander = self.commander
        return commander.team_interlock(self.last_time_s, commander.peers, commander.alive)

    def load_route(self, route: PlannedRoute) -> None:
        """Fly the ground's plan (a `PlannedRoute`) instead of the straight-line gait, from now on."""
        self.commander.load_route(route)

    def set_tunable(self, name: str, value: float) -> None:
        if name == "HOP_SETTLE_S":
            self.commander.settle_s = float(value)
        elif name == "HOP_ATTEMPTS":
            self.commander.max_attempts = int(value)

    # ------------------------------------------------------------------------------------------

    def step(self, frame: SensorFrame, peers: dict[int, RobotStatus], links_ok: bool = True,
             alive: list[bool] | None = None) -> tuple[ActuatorCommand, RobotStatus]:
        """One tick: sense and estimate (navigation), decide (commander), thrust (controller)."""
        now = self.last_time_s = frame.time_s
        commander, controller = self.commander, self.controller
        grip_state = self.navigation.step(frame, grounded=commander.mode not in AIRBORNE,
                                          engage_commanded=commander.engage_commanded, thrust=controller.thrust)
        grip_action = commander.step(frame, grip_state, peers, links_ok, alive)
        thrust, finite = controller.burn(self.dt)
        if not finite:  # never fire a thrust that is not a number
            grip_action, thrust = commander.cut_thrust(now, thrust), [0.0, 0.0, 0.0]
        # Positional, in the messages' field order: two of each a tick for every robot.
        robot = self.robot
        command = ActuatorCommand(robot, frame.frame, thrust, grip_action)
        ekf = self.navigation.estimator.ekf
        status = RobotStatus(robot, now, commander.mode, grip_state, commander.hops_done, ekf.x[:3].tolist(),
                             _position_sigmas(ekf.P), commander.failed_grips, commander.hold_reason)
        return command, status

    def take_events(self) -> list[tuple[str, str]]:
        return self.commander.take_events()


def _position_sigmas(covariance: np.ndarray) -> list[float]:
    """The position's one-sigma per axis, as plain floats (NaN for a variance a diverging filter made negative,
    as numpy's square root gives)."""
    return [math.sqrt(variance) if variance >= 0.0 else math.nan for variance in position_variances(covariance)]
