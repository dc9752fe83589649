"""The one vocabulary of a robot's modes and grip states, shared by every message, the MAVLink mapping, the
progress lines, `gcs`, `summary.json` and the review.

Both are string enums: on the bus and in the logs they are the same words as before (`"GRIPPED"`,
`"ENGAGED"`), so old logs read the same, and a member compares equal to its word. The messages type their
fields with them (msgspec refuses any other word on the way in; orjson writes the word). How a Mode shows
on MAVLink (HEARTBEAT custom mode, system status, hop phase) is `craterhaul.mavlink.interfaces.MODE_ON_WIRE`;
a grip state's dialect value is its `wire`.
"""

from __future__ import annotations

from enum import StrEnum


class Mode(StrEnum):
    """A robot's executive mode (the flight software's commander)."""

    GRIPPED = "GRIPPED"            # spines engaged, waiting for its turn
    RELEASING = "RELEASING"        # its turn: spines commanded free, waiting for the load cells to read zero
    THRUSTING = "THRUSTING"        # flying the eq. 9 thrust profile, with feedback on the estimate
    GRIP_ATTEMPT = "GRIP_ATTEMPT"  # at the landing point: holding thrust, spines engaging, thrust ramped off
    HOLD = "HOLD"                  # a peer or the ground is lost, or the operator holds: stay gripped
    SAFE = "SAFE"                  # the grip failed too often, or no hop is feasible: stay gripped, ask for help
    DONE = "DONE"                  # the mission's last round is complete

    @property
    def airborne(self) -> bool:
        """Off its grip: releasing, flying or landing."""
        return self in AIRBORNE


AIRBORNE = frozenset({Mode.RELEASING, Mode.THRUSTING, Mode.GRIP_ATTEMPT})
# Modes in which a robot that lost sight of a peer is holding: it never leaves its grip while it stays.
HOLDING = frozenset({Mode.HOLD, Mode.SAFE, Mode.DONE})


class GripState(StrEnum):
    """What a robot's grip sensing concludes of its spines (dialect enum CRATERHAUL_GRIP_STATE)."""

    RELEASED = "RELEASED"   # no engagement commanded, or a slip that lasted
    ENGAGED = "ENGAGED"     # the spines carry the robot's load and the robot is still
    SLIPPING = "SLIPPING"   # engaged, but the spines carry much less than that load, or the robot moves

    @property
    def wire(self) -> int:
        """The dialect's value of CRATERHAUL_GRIP_STATE."""
        return _GRIP_WIRE[self]

    @classmethod
    def from_wire(cls, value: int) -> GripState | None:
        """The grip state of a CRATERHAUL_GRIP_STATE value; None for a value outside the dialect."""
        return _GRIP_FROM_WIRE.get(value)


_GRIP_WIRE = {GripState.RELEASED: 0, GripState.ENGAGED: 1, GripState.SLIPPING: 2}
_GRIP_FROM_WIRE = {value: state for state, value in _GRIP_WIRE.items()}
