"""The plant's and the bus's faults (issue 16): a pure wrapper round `Plant.step`, and the peers' statuses
as the faulted links forward them.

`PlantFaults.step(plant, commands)` is `plant.step(commands)` with the profile's `[[faults]]` that act at
that sim time: commands in are faulted first (thruster weak, stuck off), the grip's capacity is cut where
a fault says (a slip), and the sensor frames out are faulted (beacon bias and dropout, IMU bias step,
load cell stuck). A fault acts on the frames whose sim time lies in its window (`craterhaul.faults`): the
commands of the frame that starts at t, the sensors of the frame that ends at t. Random draws (a grip that
fails, a dropped status) come from a generator of their own seeded from mission.seed, so a run with faults
is reproducible and one without draws nothing.

`StatusForwarding.deliver(time_s, statuses)` gives each robot the peers' statuses its links let through:
the in-process runner calls it each frame, and the SIL plant node would call it where it forwards them.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Sequence

import numpy as np

from craterhaul.faults import KINDS, FaultKind, FaultLike, acting_windows, active, of_kind, on_link, within_any
from craterhaul.messages import ActuatorCommand, RobotStatus, SensorFrame
from craterhaul.profile import Profile

# Salt of the faults' own random stream (mission.seed is the root of every draw of a run).
FAULT_STREAM = 0xFA17
_GRIP_KINDS = (FaultKind.GRIP_CAPACITY_DROP, FaultKind.GRIP_FAIL)


def fault_rng(profile: Profile, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([profile.mission.seed, FAULT_STREAM, stream]))


class PlantFaults:
    """The plant-side faults of one run (see the module docstring); stateless for a run without them."""

    def __init__(self, profile: Profile, faults: Sequence[FaultLike] | None = None):
        self.faults = list(profile.faults if faults is None else faults)
        # Only the plant's kinds act here (the others change no command, capacity or frame): when one of them
        # acts, as windows [start, end) compared each frame instead of a scan of every fault.
        self._windows = acting_windows(fault for fault in self.faults if KINDS[fault.kind].layer == "plant")
        self._rng = fault_rng(profile, 0)
        # load_cell_stuck: the reading each fault repeats, by the fault (a robot's second such fault repeats the reading
        # of its own first frame, not the first fault's)
        self._stuck_load: dict[int, float] = {}
        # Grip faults, by their index in `faults`: the plant's count of the robot's grips caught when the fault last
        # looked (`Plant.grips_caught`). A new grip is one more caught, not a capacity that changed: with the profile's
        # constant capacity every grip draws the same number, so a grip_fail judged by values never struck.
        self._grips_seen: dict[int, int] = {}
        self._struck: dict[int, tuple[int, int]] = {}  # robot -> (its grip a fault cut, its slips then)
        self.slips_caused = 0  # slips of grips a fault cut or emptied

    def step(self, plant, commands: list[ActuatorCommand]) -> list[SensorFrame]:
        """`plant.step` with the faults acting at its sim time."""
        if not self._windows:
            return plant.step(commands)  # no plant fault in the run: nothing to wrap (3% of a run in one process)
        # Most frames of a faulted run lie outside every fault's window: nothing to change on them.
        if within_any(self._windows, plant.time_s):
            self.before_step(plant)
            commands = self.commands(commands, plant.time_s)
        frames = plant.step(commands)
        if self._struck:
            self._count_slips(plant)
        return self.frames(frames, plant.time_s) if within_any(self._windows, plant.time_s) else frames

    def _count_slips(self, plant) -> None:
        """A struck grip that slipped is a slip the faults caused; one the robot let go of, or replaced, is not."""
        for robot, (grip, slips) in list(self._struck.items()):
            if plant.slips[robot] > slips:
                self.slips_caused += 1
                del self._struck[robot]
            elif plant.grips_caught[robot] != grip or plant.spines[robot].phase != "engaged":
                del self._struck[robot]

    def commands(self, commands: list[ActuatorCommand], time_s: float) -> list[ActuatorCommand]:
        """The commands the actuators carry out: a weak thruster scales its thrust, a stuck one gives none."""
        out = []
        for command in commands:
            scale = 1.0
            for fault in active(self.faults, time_s, target=command.robot):
                if fault.kind == FaultKind.THRUSTER_WEAK:
                    scale *= 1.0 - fault.magnitude
                elif fault.kind == FaultKind.THRUSTER_STUCK_OFF:
                    scale = 0.0
            if scale != 1.0:
                command = dataclasses.replace(command, thrust=[value * scale for value in command.thrust])
            out.append(command)
        return out

    def before_step(self, plant) -> None:
        """Grip faults on the plant's capacities (`plant.dynamics.capacity`): a drop cuts the grip the robot
        holds at the fault's start (and each new one while it lasts) to (1 - magnitude); a grip fail empties a grip
        caught meanwhile with its probability. Each fault acts on each grip once, so two on one robot compound."""
        capacity = plant.dynamics.capacity[0]
        for index, fault in enumerate(self.faults):
            if fault.kind not in _GRIP_KINDS or not active([fault], plant.time_s):
                continue
            robot = fault.target
            caught = plant.grips_caught[robot]
            seen = self._grips_seen.get(index)
            if seen == caught:
                continue  # the grip this fault already struck (or, for a fail, the one held at its start)
            self._grips_seen[index] = caught
            if fault.kind == FaultKind.GRIP_CAPACITY_DROP:
                capacity[robot] = float(capacity[robot]) * (1.0 - fault.magnitude)
            elif seen is not None and self._rng.random() < fault.magnitude:  # grip_fail: a grip caught meanwhile
                capacity[robot] = 0.0
            else:
                continue
            if plant.spines[robot].phase == "engaged":
                self._struck[robot] = (caught, plant.slips[robot])

    def frames(self, frames: list[SensorFrame], time_s: float) -> list[SensorFrame]:
        """The frames the robots read: biased or missing ranges, a biased IMU, a load cell stuck."""
        out = []
        for frame in frames:
            changes: dict[str, object] = {}
            for fault in active(self.faults, time_s, target=frame.robot):
                ranges = changes.get("beacon_ranges", frame.beacon_ranges)
                if fault.kind == FaultKind.BEACON_BIAS and ranges is not None:
                    changes["beacon_ranges"] = [value + fault.magnitude for value in ranges]
                elif fault.kind == FaultKind.BEACON_DROPOUT:
                    changes["beacon_ranges"] = None
                elif fault.kind == FaultKind.IMU_BIAS:
                    force = list(changes.get("imu_specific_force", frame.imu_specific_force))
                    force[0] += fault.magnitude
                    changes["imu_specific_force"] = force
                elif fault.kind == FaultKind.LOAD_CELL_STUCK:
                    changes["spine_load_n"] = self._stuck_load.setdefault(id(fault), frame.spine_load_n)
            out.append(dataclasses.replace(frame, **changes) if changes else frame)
        return out


class StatusForwarding:
    """The peers' statuses each robot receives, through links that may be dropped, late or cut."""

    def __init__(self, profile: Profile, faults: Sequence[FaultLike] | None = None):
        faults = list(profile.faults if faults is None else faults)
        self.links = of_kind(faults, FaultKind.LINK_DROPPED, FaultKind.LINK_DELAYED, FaultKind.LINK_PARTITIONED)
        self.frame_period = 1.0 / profile.simulation.fsw_rate_hz
        self._rng = fault_rng(profile, 1)
        longest = max((f.magnitude for f in self.links if f.kind == FaultKind.LINK_DELAYED), default=0.0)
        self._history: deque[dict[int, RobotStatus]] = deque(maxlen=int(round(longest / self.frame_period)) + 1)
        self.dropped = 0

    def deliver(self, time_s: float, statuses: dict[int, RobotStatus], robots: Sequence[int]) -> dict[int, dict]:
        """Each receiver's view of `statuses` (the team's newest, by robot) at sim time `time_s`."""
        if not self.links:
            return {receiver: statuses for receiver in robots}
        self._history.append(dict(statuses))  # only a late link reads it
        acting = active(self.links, time_s)
        views = {}
        for receiver in robots:
            view = {}
            for sender, status in statuses.items():
                got = self._through(acting, sender, receiver, status)
                if got is not None:
                    view[sender] = got
            views[receiver] = view
        return views

    def _through(self, acting: list[FaultLike], sender: int, receiver: int, status: RobotStatus):
        """What of `sender`'s newest status reaches `receiver` (None: nothing this frame)."""
        if sender == receiver:
            return status
        for fault in acting:
            if not on_link(fault, sender, receiver):
                continue
            if fault.kind == FaultKind.LINK_PARTITIONED:
                return None
            if fault.kind == FaultKind.LINK_DROPPED and self._rng.random() < fault.magnitude:
                self.dropped += 1
                return None
            if fault.kind == FaultKind.LINK_DELAYED:
                back = int(round(fault.magnitude / self.frame_period))
                if back >= len(self._history):
                    return None  # nothing sent that long ago has arrived yet
                status = self._history[-1 - back].get(sender)
                if status is None:
                    return None
        return status
