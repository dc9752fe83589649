"""The ground side of the protocol as a pure object, for the operator console: no sockets, no clock.

`GroundClient` builds (signed, if its codec signs) COMMAND_LONGs, resends them with an increasing
confirmation until a final COMMAND_ACK arrives, uploads a hop plan as a step-driven state machine, and
requests and sets parameters. Feed every received sample to `handle(sample, now_s)` and call
`poll(now_s)` regularly; send whatever bytes either returns.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from craterhaul.mavlink.codec import MavlinkCodec
from craterhaul.mavlink.interfaces import MISSION_FRAME_LOCAL_NED, Command, HopPoint, Result, hop_to_wire

MAX_CONFIRMATION = 255


class CommandState(Enum):
    WAITING = "waiting"  # sent, no ACK yet
    IN_PROGRESS = "in_progress"  # the robot answered IN_PROGRESS; waiting for the final ACK
    DONE = "done"  # a final ACK arrived: see result
    TIMED_OUT = "timed_out"


@dataclass(slots=True)
class PendingCommand:
    command_id: int
    params: tuple[float, ...]
    confirmation: int
    last_sent_s: float
    attempts: int = 1
    state: CommandState = CommandState.WAITING
    result: int | None = None
    progress: int | None = None
    acks_received: int = 0


class UploadState(Enum):
    SENDING = "sending"
    ACCEPTED = "accepted"
    FAILED = "failed"


@dataclass(slots=True)
class MissionUpload:
    """One hop-plan upload: MISSION_COUNT, then items as the robot requests them, until MISSION_ACK."""

    points: tuple[HopPoint, ...]
    last_activity_s: float
    last_seq: int | None = None  # what to resend on timeout: None for MISSION_COUNT, else that item
    retries: int = 0
    state: UploadState = UploadState.SENDING
    result: int | None = None  # MAV_MISSION_RESULT of the robot's ACK (or OPERATION_CANCELLED on timeout)
    items_sent: int = 0
    requested: set[int] = field(default_factory=set)
    item_params: tuple[tuple[float, float], ...] = ()  # per item (param1, param2); empty: zeros


class GroundClient:
    """Talks to one robot (target_system, target_component)."""

    def __init__(
        self,
        codec: MavlinkCodec,
        target_system: int,
        target_component: int = 1,
        *,
        resend_interval_s: float = 1.0,
        max_attempts: int = 5,
        in_progress_timeout_s: float = 60.0,
        mission_timeout_s: float = 2.0,
        mission_retries: int = 5,
    ) -> None:
        self.codec = codec
        self.mav = codec.mav
        self.dialect = codec.dialect
        self.target_system = target_system
        self.target_component = target_component
        self.resend_interval_s = resend_interval_s
        self.max_attempts = max_attempts
        self.in_progress_timeout_s = in_progress_timeout_s
        self.mission_timeout_s = mission_timeout_s
        self.mission_retries = mission_retries
        self.commands: dict[int, PendingCommand] = {}
        self.params: dict[str, float] = {}
        self.param_types: dict[str, int] = {}
        self.param_count: int | None = None
        self.statustexts: list[tuple[int, str]] = []
        self.upload: MissionUpload | None = None
        self.mission_count: int | None = None  # the robot's answer to MISSION_REQUEST_LIST
        self.unmatched: Counter[str] = Counter()

    # -- commands ------------------------------------------------------------------------------------------

    def send_command(self, command_id: int, params: Sequence[float] = (), now_s: float = 0.0) -> bytes:
        """A new COMMAND_LONG (confirmation 0); one command of each id may be outstanding at a time."""
        current = self.commands.get(command_id)
        if current is not None and current.state in (CommandState.WAITING, CommandState.IN_PROGRESS):
            raise ValueError(f"command {command_id} is still outstanding ({current.state.value})")
        if len(params) > 7:
            raise ValueError("COMMAND_LONG carries at most seven parameters")
        full = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        self.commands[command_id] = PendingCommand(command_id, full, 0, now_s)
        return self._command_frame(self.commands[command_id])

    def hop_to(self, point: HopPoint, now_s: float) -> bytes:
        return self.send_command(Command.HOP_TO, (point.x, point.y), now_s)

    def _command_frame(self, pending: PendingCommand) -> bytes:
        return self.codec.encode(
            self.mav.command_long_encode(
                self.target_system,
                self.target_component,
                pending.command_id,
                pending.confirmation,
                *pending.params,
            )
        )

    def command_state(self, command_id: int) -> PendingCommand | None:
        return self.commands.get(command_id)

    def _on_command_ack(self, message: Any, now_s: float) -> None:
        pending = self.commands.get(message.command)
        if pending is None:
            self.unmatched["command_ack"] += 1
            return
        pending.acks_received += 1
        if pending.state in (CommandState.DONE, CommandState.TIMED_OUT):
            self.unmatched["late_command_ack"] += 1  # an answer to one of our resends
            return
        if message.result == Result.IN_PROGRESS:
            pending.state = CommandState.IN_PROGRESS
            pending.progress = message.progress
            pending.last_sent_s = now_s  # the in-progress timeout runs from the latest progress report
            return
        pending.state = CommandState.DONE
        pending.result = message.result

    # -- parameters ----------------------------------------------------------------------------------------

    def request_parameters(self) -> bytes:
        return self.codec.encode(
            self.mav.param_request_list_encode(self.target_system, self.target_component)
        )

    def request_parameter(self, name: str) -> bytes:
        return self.codec.encode(
            self.mav.param_request_read_encode(
                self.target_system, self.target_component, name.encode("ascii"), -1
            )
        )

    def set_parameter(self, name: str, value: float, param_type: int) -> bytes:
        return self.codec.encode(
            self.mav.param_set_encode(
                self.target_system, self.target_component, name.encode("ascii"), float(value), param_type
            )
        )

    def _on_param_value(self, message: Any) -> None:
        self.params[message.param_id] = message.param_value
        self.param_types[message.param_id] = message.param_type
        self.param_count = message.param_count

    # -- missions ------------------------------------------------------------------------------------------

    def upload_mission(
        self,
        points: Sequence[HopPoint],
        now_s: float,
        item_params: Sequence[tuple[float, float]] = (),
    ) -> bytes:
        """Start uploading a hop plan: the MISSION_COUNT to send. Progress through handle() and poll().

        `item_params` gives each item's MISSION_ITEM_INT (param1, param2) (the SIL: hop-order index, team
        total); empty sends zeros."""
        if item_params and len(item_params) != len(points):
            raise ValueError(f"{len(item_params)} item params for {len(points)} hop points")
        for point in points:
            if not (math.isfinite(point.x) and math.isfinite(point.y)):
                raise ValueError(f"hop point {point} is not finite")
            hop_to_wire(point)  # raises if out of range, before anything is sent
        self.upload = MissionUpload(tuple(points), now_s, item_params=tuple(
            (float(a), float(b)) for a, b in item_params))
        return self._count_frame(self.upload)

    def _count_frame(self, upload: MissionUpload) -> bytes:
        # Re-encoded on every resend: a signed frame sent twice verbatim is rejected as a replay.
        count = self.mav.mission_count_encode(
            self.target_system, self.target_component, len(upload.points), 0
        )
        return self.codec.encode(count)

    def request_mission_count(self) -> bytes:
        """MISSION_REQUEST_LIST; the robot's MISSION_COUNT lands in `mission_count`."""
        self.mission_count = None
        return self.codec.encode(
            self.mav.mission_request_list_encode(self.target_system, self.target_component, 0)
        )

    def _item_frame(self, upload: MissionUpload, seq: int) -> bytes:
        x, y = hop_to_wire(upload.points[seq])
        param1, param2 = upload.item_params[seq] if upload.item_params else (0.0, 0.0)
        item = self.mav.mission_item_int_encode(
            self.target_system, self.target_component, seq, MISSION_FRAME_LOCAL_NED, int(Command.HOP_TO),
            1 if seq == 0 else 0, 1, param1, param2, 0.0, 0.0, x, y, 0.0, 0,
        )  # fmt: skip
        return self.codec.encode(item)

    def _on_mission_request(self, message: Any, now_s: float, out: list[bytes]) -> None:
        upload = self.upload
        if upload is None or upload.state is not UploadState.SENDING or message.mission_type != 0:
            self.unmatched["mission_request"] += 1
            return
        if not 0 <= message.seq < len(upload.points):
            self.unmatched["mission_request_bad_seq"] += 1
            return
        frame = self._item_frame(upload, message.seq)
        upload.requested.add(message.seq)
        upload.items_sent += 1
        upload.last_seq = message.seq
        upload.last_activity_s = now_s
        upload.retries = 0
        out.append(frame)

    def _on_mission_ack(self, message: Any) -> None:
        upload = self.upload
        if upload is None or upload.state is not UploadState.SENDING:
            self.unmatched["mission_ack"] += 1
            return
        upload.result = message.type
        accepted = message.type == self.dialect.MAV_MISSION_ACCEPTED
        # Accepted only if the robot saw every item (a stray early ACK is not success).
        complete = len(upload.requested) == len(upload.points)
        upload.state = UploadState.ACCEPTED if accepted and complete else UploadState.FAILED

    # -- receiving and timers -----------------------------------------------------------------------------

    def handle(self, sample: bytes, now_s: float) -> tuple[list[Any], list[bytes]]:
        """Decode a sample from the robot: (messages for the console, frames to send back)."""
        d = self.dialect
        out: list[bytes] = []
        messages = []
        for message in self.codec.decode(sample):
            if message.get_srcSystem() != self.target_system:
                continue
            messages.append(message)
            if getattr(message, "target_system", 0) not in (0, self.codec.system_id):
                continue
            # Another console of the same system (the SIL ground and `craterhaul gcs` share 255): not ours.
            if getattr(message, "target_component", 0) not in (0, self.codec.component_id):
                continue
            msg_id = message.get_msgId()
            if msg_id == d.MAVLINK_MSG_ID_COMMAND_ACK:
                self._on_command_ack(message, now_s)
            elif msg_id == d.MAVLINK_MSG_ID_PARAM_VALUE:
                self._on_param_value(message)
            elif msg_id in (d.MAVLINK_MSG_ID_MISSION_REQUEST_INT, d.MAVLINK_MSG_ID_MISSION_REQUEST):
                self._on_mission_request(message, now_s, out)
            elif msg_id == d.MAVLINK_MSG_ID_MISSION_ACK:
                self._on_mission_ack(message)
            elif msg_id == d.MAVLINK_MSG_ID_MISSION_COUNT:
                self.mission_count = message.count
            elif msg_id == d.MAVLINK_MSG_ID_STATUSTEXT:
                self.statustexts.append((message.severity, message.text))
        return messages, out

    def poll(self, now_s: float) -> list[bytes]:
        """Resends due now (commands with confirmation + 1, the last mission frame) and timeouts."""
        out: list[bytes] = []
        for pending in self.commands.values():
            if (
                pending.state is CommandState.WAITING
                and now_s - pending.last_sent_s >= self.resend_interval_s
            ):
                if pending.attempts >= self.max_attempts:
                    pending.state = CommandState.TIMED_OUT
                    continue
                pending.attempts += 1
                pending.confirmation = min(MAX_CONFIRMATION, pending.confirmation + 1)
                pending.last_sent_s = now_s
                out.append(self._command_frame(pending))
            elif (
                pending.state is CommandState.IN_PROGRESS
                and now_s - pending.last_sent_s >= self.in_progress_timeout_s
            ):
                pending.state = CommandState.TIMED_OUT
        upload = self.upload
        if upload is not None and upload.state is UploadState.SENDING:
            if now_s - upload.last_activity_s >= self.mission_timeout_s:
                if upload.retries >= self.mission_retries:
                    upload.state = UploadState.FAILED
                    upload.result = self.dialect.MAV_MISSION_OPERATION_CANCELLED
                    out.append(
                        self.codec.encode(
                            self.mav.mission_ack_encode(
                                self.target_system, self.target_component, upload.result, 0
                            )
                        )
                    )
                else:
                    upload.retries += 1
                    upload.last_activity_s = now_s
                    seq = upload.last_seq
                    out.append(self._count_frame(upload) if seq is None else self._item_frame(upload, seq))
        return out
