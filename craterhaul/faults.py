"""The fault model (issue 16): what can go wrong in a mission, and when.

A profile's `[[faults]]` entries (the record is `craterhaul.profile.Fault`, checked with the rest of the
profile) each name a `FaultKind`, a target robot (and for a link, the peer at its other end), a start in
sim time, a duration and a magnitude in the kind's unit (`KINDS`). Each is applied at its sim time by the
layer that owns it, so a run with faults is as reproducible as one without:

    plant       sensor frames out and commands in, the grip's capacity (`sim_hil.faults.PlantFaults`)
    bus         the peers' statuses the plant forwards (`sim_hil.faults.StatusForwarding`)
    supervisor  a robot's process killed or hung (`craterhaul.app.mission`; `sil` for processes)
    belief      what the flight software believes from the start (`fsw.belief.beliefs_for_faults`)

This module is the pure part: the kinds and the schedule queries (which faults act at sim time t). It
imports nothing of the project, so the profile can take its kind names from here.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol


class FaultKind(StrEnum):
    """Every kind of fault; the words are the profile's and the campaign's `fault_kinds`."""

    ROBOT_KILLED = "robot_killed"              # the robot's process dies: it never answers again
    ROBOT_HUNG = "robot_hung"                  # it stops answering for duration_s, then resumes
    LINK_DROPPED = "link_dropped"              # each status on the link is lost with probability magnitude
    LINK_DELAYED = "link_delayed"              # statuses on the link arrive magnitude s late
    LINK_PARTITIONED = "link_partitioned"      # nothing passes the link
    BEACON_BIAS = "beacon_bias"                # every beacon range of the target reads magnitude m long
    BEACON_DROPOUT = "beacon_dropout"          # the target gets no beacon ranges
    IMU_BIAS = "imu_bias"                      # a step of magnitude m/s^2 on the accelerometer's x axis
    LOAD_CELL_STUCK = "load_cell_stuck"        # the spine load cell repeats the reading of the start
    THRUSTER_WEAK = "thruster_weak"            # the thrust applied is (1 - magnitude) of the commanded
    THRUSTER_STUCK_OFF = "thruster_stuck_off"  # no thrust at all
    GRIP_CAPACITY_DROP = "grip_capacity_drop"  # the grip's capacity f_load falls by the fraction magnitude
    GRIP_FAIL = "grip_fail"                    # each grip caught meanwhile holds nothing, with probability magnitude
    MODEL_MISMATCH = "model_mismatch"          # the flight software's belief of `quantity` is off by magnitude


@dataclass(frozen=True)
class KindInfo:
    layer: str            # who applies it: plant, bus, supervisor, belief
    unit: str             # of the magnitude ("" when the magnitude is not used)
    magnitude_max: float  # the largest magnitude that means something
    timed: bool           # False: acts from the start for the whole run (start_s and duration_s unused)


KINDS: dict[FaultKind, KindInfo] = {
    FaultKind.ROBOT_KILLED: KindInfo("supervisor", "", 1e6, True),
    FaultKind.ROBOT_HUNG: KindInfo("supervisor", "", 1e6, True),
    FaultKind.LINK_DROPPED: KindInfo("bus", "probability", 1.0, True),
    FaultKind.LINK_DELAYED: KindInfo("bus", "s", 60.0, True),
    FaultKind.LINK_PARTITIONED: KindInfo("bus", "", 1e6, True),
    FaultKind.BEACON_BIAS: KindInfo("plant", "m", 100.0, True),
    FaultKind.BEACON_DROPOUT: KindInfo("plant", "", 1e6, True),
    FaultKind.IMU_BIAS: KindInfo("plant", "m/s^2", 10.0, True),
    FaultKind.LOAD_CELL_STUCK: KindInfo("plant", "", 1e6, True),
    FaultKind.THRUSTER_WEAK: KindInfo("plant", "fraction lost", 1.0, True),
    FaultKind.THRUSTER_STUCK_OFF: KindInfo("plant", "", 1e6, True),
    FaultKind.GRIP_CAPACITY_DROP: KindInfo("plant", "fraction lost", 1.0, True),
    FaultKind.GRIP_FAIL: KindInfo("plant", "probability", 1.0, True),
    FaultKind.MODEL_MISMATCH: KindInfo("belief", "relative error (masses, stiffness) or m (positions)", 10.0, False),
}
KIND_NAMES: tuple[str, ...] = tuple(kind.value for kind in FaultKind)
LINK_KINDS = frozenset({FaultKind.LINK_DROPPED, FaultKind.LINK_DELAYED, FaultKind.LINK_PARTITIONED})
# What a model mismatch may be about: a physical constant scaled by (1 + magnitude), or a position moved
# magnitude metres along x.
MISMATCH_FACTORS = {"payload_mass": "payload_mass", "robot_mass": "robot_mass",
                    "tether_stiffness": "tether_stiffness"}
MISMATCH_OFFSETS = ("beacons", "start_position")
MISMATCH_QUANTITIES: tuple[str, ...] = (*MISMATCH_FACTORS, *MISMATCH_OFFSETS)
EVERY_PEER = -1  # a link fault's `peer`: the target cut from (or late to) every other robot


class FaultLike(Protocol):
    kind: str
    target: int
    peer: int
    start_s: float
    duration_s: float
    magnitude: float
    quantity: str


# Sim times are frame counts times the frame period, bounds sums of decimals: 0.2 + 0.1 is 0.30000000000000004, above
# frame 15's 0.3, so a 0.1 s window from 0.2 s held six frames of 50 Hz (1% of such ends, scanned). Both bounds are
# compared this much early, which moves only a time within it of a bound (frames lie 1e-2 s apart and more).
TIME_TOLERANCE_S = 1e-9


def end_s(fault: FaultLike) -> float:
    """When the fault stops acting: start + duration; a kill, or a duration of 0, lasts to the end."""
    if fault.kind == FaultKind.ROBOT_KILLED or fault.duration_s == 0:
        return float("inf")
    return fault.start_s + fault.duration_s


def is_active(fault: FaultLike, time_s: float) -> bool:
    """Whether `fault` acts at sim time `time_s`: from its start (included) to its end (excluded)."""
    if not KINDS[fault.kind].timed:  # a StrEnum is looked up by its word, so a kind given as a str is found too
        return True
    return fault.start_s - TIME_TOLERANCE_S <= time_s < end_s(fault) - TIME_TOLERANCE_S


def acting_windows(faults: Iterable[FaultLike]) -> list[tuple[float, float]]:
    """Each fault's window [start, end) of sim time as plain numbers (a fault of an untimed kind: all of it), for the
    checks made every frame, where `is_active`'s lookups per fault would cost more than the rest of the check."""
    return [(fault.start_s - TIME_TOLERANCE_S, end_s(fault) - TIME_TOLERANCE_S) if KINDS[fault.kind].timed
            else (-math.inf, math.inf) for fault in faults]


def within_any(windows: Iterable[tuple[float, float]], time_s: float) -> bool:
    """Whether `time_s` lies in one of `windows` (`acting_windows`): `is_active` of any of their faults."""
    for start, end in windows:  # a loop, not any() over a generator: twice a frame, one window a run
        if start <= time_s < end:
            return True
    return False


def active(faults: Iterable[FaultLike], time_s: float, kind: FaultKind | str | None = None,
           target: int | None = None) -> list[FaultLike]:
    """The faults acting at `time_s`, of `kind` and on `target` when given."""
    return [fault for fault in faults
            if (kind is None or fault.kind == kind) and (target is None or fault.target == target)
            and is_active(fault, time_s)]


def of_kind(faults: Iterable[FaultLike], *kinds: FaultKind | str) -> list[FaultLike]:
    """The faults of these kinds, whenever they act."""
    return [fault for fault in faults if fault.kind in kinds]


def on_link(fault: FaultLike, sender: int, receiver: int) -> bool:
    """Whether a link fault lies between `sender` and `receiver` (either way round)."""
    ends = {fault.target, fault.peer}
    if fault.peer == EVERY_PEER:
        return fault.target in (sender, receiver) and sender != receiver
    return ends == {sender, receiver}


def answering(faults: Iterable[FaultLike], robot: int, time_s: float) -> bool:
    """False while `robot`'s process is dead or hung at `time_s`."""
    return not active(faults, time_s, FaultKind.ROBOT_KILLED, robot) and \
        not active(faults, time_s, FaultKind.ROBOT_HUNG, robot)


def earliest_start(faults: Iterable[FaultLike], *kinds: FaultKind | str) -> float | None:
    """The first start among faults of these kinds (any kind when none is named), or None."""
    starts = [fault.start_s for fault in faults if not kinds or fault.kind in kinds]
    return min(starts) if starts else None


def outage_action(faults: Iterable[FaultLike], robot: int, time_s: float) -> str | None:
    """What the supervisor does to `robot`'s process at `time_s`: "kill", "hang", or None (it answers)."""
    if active(faults, time_s, FaultKind.ROBOT_KILLED, robot):
        return "kill"
    if active(faults, time_s, FaultKind.ROBOT_HUNG, robot):
        return "hang"
    return None


# A robot's events the first frame a peer it had heard is missing from its frames, and the first frame it is
# heard again: the ground times each outage's detection by these (every live robot has said the peer is
# silent, or was silent on it already), in the SIL as in one process.
_PEER_EVENT = re.compile(r"^robot (\d+): peer (\d+) (silent|heard again)\b")


def peer_silent_text(robot: int, peer: int) -> str:
    return f"robot {robot}: peer {peer} silent, links not ok"


def peer_heard_text(robot: int, peer: int) -> str:
    return f"robot {robot}: peer {peer} heard again"


class SilentPeers:
    """The peers one robot had heard and misses now: `update` gives the events of those newly missing and of
    those heard again (the SIL's robot node and the in-process runner say them the same way)."""

    def __init__(self, robot: int) -> None:
        self.robot = robot
        self.silent: set[int] = set()

    def update(self, seen: Iterable[int], alive: list[bool]) -> list[tuple[str, str]]:
        if not self.silent and all(alive):  # every frame of a calm run: nothing to say
            return []
        silent = {i for i in seen if not alive[i]}
        events = [("WARNING", peer_silent_text(self.robot, i)) for i in sorted(silent - self.silent)]
        events += [("INFO", peer_heard_text(self.robot, i)) for i in sorted(self.silent - silent)]
        self.silent = silent
        return events


def peer_event(text: str) -> tuple[int, int, bool] | None:
    """(robot, peer, silent) of a `peer_silent_text` (True) or `peer_heard_text` (False) event, else None."""
    match = _PEER_EVENT.match(text)
    return (int(match.group(1)), int(match.group(2)), match.group(3) == "silent") if match else None
