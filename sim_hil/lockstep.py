"""The lockstep's one timing rule, for both drivers of the plant (in-process mission and Zenoh plant node).

With a command delay of L frames (`simulation.command_delay_frames`), the plant steps from frame k to
k+1 with the commands that answered frame k-L (idle ones while k-L < 0), and frame k+1 carries to each
robot the peers' statuses of those same answers. L = 0 is ArduPilot-style lockstep: a command acts in
the frame it answers. L = 1 is logical execution time: what a robot computes from frame k's sensors acts
over frame k+1, as on a robot that writes its outputs at the next tick; it lets the SIL plant send frame
k+1 while the robots still think about frame k (two frames in flight, see docs/architecture.md).
"""

from __future__ import annotations

from collections import deque

from craterhaul.messages import ActuatorCommand, RobotStatus


def idle_command(robot: int, frame: int = 0) -> ActuatorCommand:
    """No thrust, grip kept: what acts before a robot's first due answer, or for a robot that is gone."""
    return ActuatorCommand(robot=robot, frame=frame, thrust=[0.0, 0.0, 0.0])


def due_frame(frame: int, delay: int) -> int:
    """The frame whose answers the step from `frame` to `frame + 1` applies (negative: none yet)."""
    return frame - delay


class CommandDelayLine:
    """The in-process driver's side of the rule: answers wait here for `delay` frames.

    `push(commands, statuses)` takes the answers to the current frame and gives back the ones due now:
    the commands the plant steps with and the statuses the next frame carries.
    """

    def __init__(self, robots: int, delay: int) -> None:
        if delay < 0:
            raise ValueError(f"command delay {delay!r}: must be >= 0")
        self.delay = delay
        self._idle = [idle_command(robot) for robot in range(robots)]
        self._waiting: deque[tuple[list[ActuatorCommand], dict[int, RobotStatus]]] = deque()

    def push(self, commands: list[ActuatorCommand],
             statuses: dict[int, RobotStatus]) -> tuple[list[ActuatorCommand], dict[int, RobotStatus]]:
        self._waiting.append((commands, statuses))
        if len(self._waiting) > self.delay:
            return self._waiting.popleft()
        return self._idle, {}
