"""The robot side of the MAVLink protocol as a pure object: bytes and a time in, reply bytes out.

A robot process owns one `RobotMavlinkEndpoint`. The transport hands every received sample to `handle` and
sends what it returns; the executive calls `telemetry` every cycle with a `TelemetrySnapshot` and sends what
it returns (telemetry that is due, events, and mission-protocol retries). Nothing here reads a clock or
raises on bad input: bad frames are counted in `codec.dropped`, protocol misuse in `protocol_errors`.

Housekeeping counters in SYS_STATUS (cFS style):
  errors_count1  commands accepted (final ACCEPTED)            errors_count2  commands rejected (other finals)
  errors_count3  frames rejected by signing (unsigned, bad signature, replay)
  errors_count4  frames otherwise dropped (garbage, truncated, bad CRC, unknown id, ...)
  errors_comm    all dropped frames;  drop_rate_comm  dropped / (dropped + decoded), in c%
All saturate at 65535. Retransmissions answered from the record are not counted again.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from craterhaul.mavlink.codec import MavlinkCodec
from craterhaul.mavlink.interfaces import (
    DEFAULT_TELEMETRY_RATES_HZ,
    MISSION_FRAME_LOCAL_NED,
    Command,
    CommandResult,
    CommandSink,
    CommandSource,
    CustomMode,
    GripState,
    HopPoint,
    MessageId,
    Result,
    Severity,
    TelemetrySnapshot,
    hop_from_wire,
    hop_to_wire,
    slope_to_ned,
)
from fsw.mavlink.params import ParameterTable

STATUSTEXT_CHUNK = 50
STATUSTEXT_MAX = 8 * STATUSTEXT_CHUNK
STATUSTEXT_REPEAT_S = 10.0  # the same text at most once in this long (MAVProxy asks for home every 2 s)
STATUSTEXT_MEMORY = 256  # texts remembered for the rate limit
MIN_INTERVAL_US = 1000  # nothing streams faster than 1 kHz
U16_MAX = 0xFFFF
# COMMAND_INT frames whose x/y are local positions (metres x 1e4 on the wire).
LOCAL_FRAMES = frozenset({1, 4, 7, 8, 9, 12, 20, 21})
AUTO_MODES = frozenset({CustomMode.CLIMB, CustomMode.HOP, CustomMode.RUN_PLAN})
MISSION_TYPE_MISSION = 0
MISSION_TYPE_ALL = 255


def _u16(value: int) -> int:
    return max(0, min(U16_MAX, int(value)))


def _u8(value: Any) -> int:
    try:
        return max(0, min(255, int(value)))
    except (TypeError, ValueError):
        return 0


def _f(value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _wire(params: tuple[float, ...]) -> bytes:
    return struct.pack(f"<{len(params)}f", *params)


@dataclass(slots=True)
class _CommandRecord:
    """The last COMMAND_LONG handled from one source: a resend of exactly it is answered without running
    it again. Keyed on the source alone, so a HOLD resent after a RESUME in between is a new HOLD."""

    command: int
    params: bytes  # the float32 wire bytes, so NaN parameters ("unset") compare equal on resend
    result: int
    progress: int
    first_seen_s: float


@dataclass(slots=True)
class _Pending:
    source: CommandSource
    params: bytes
    record: _CommandRecord | None


@dataclass(slots=True)
class _Upload:
    source: tuple[int, int]
    count: int
    items: list[HopPoint]
    last_activity_s: float
    retries: int = 0
    item_params: list[tuple[float, float]] = field(default_factory=list)


class RobotMavlinkEndpoint:
    """Commands, message intervals, parameters, hop-plan missions and telemetry for one robot."""

    def __init__(
        self,
        system_id: int,
        codec: MavlinkCodec,
        params: ParameterTable,
        command_sink: CommandSink,
        telemetry_rates: Mapping[int, float] | None = None,
        *,
        resend_window_s: float = 10.0,
        mission_item_timeout_s: float = 1.5,
        mission_retries: int = 5,
        max_mission_items: int = 1000,
        vehicle_type: int | None = None,
        statustext_repeat_s: float = STATUSTEXT_REPEAT_S,
    ) -> None:
        self.system_id = system_id
        self.component_id = codec.component_id
        self.codec = codec
        self.dialect = codec.dialect
        self.mav = codec.mav
        self.params = params
        self.command_sink = command_sink
        self._set_default_rates(DEFAULT_TELEMETRY_RATES_HZ if telemetry_rates is None else telemetry_rates)
        self.resend_window_s = resend_window_s
        self.mission_item_timeout_s = mission_item_timeout_s
        self.mission_retries = mission_retries
        self.max_mission_items = max_mission_items
        # No standard MAV_TYPE fits a hopping climber. GENERIC has no mode table in pymavlink (MAVProxy) or
        # QGroundControl, so they show our custom mode as a number, never another vehicle's mode name (a
        # GROUND_ROVER got ArduRover's names: CLIMB showed as LEARNING).
        self.vehicle_type = self.dialect.MAV_TYPE_GENERIC if vehicle_type is None else vehicle_type
        self.statustext_repeat_s = statustext_repeat_s

        self.mission: tuple[HopPoint, ...] = ()
        # Each item's (param1, param2) as uploaded: the SIL puts the hop-order index and team total there.
        self.mission_params: tuple[tuple[float, float], ...] = ()
        self.mission_generation = 0
        self.commands_accepted = 0
        self.commands_rejected = 0
        self.retransmissions_answered = 0
        self.params_rejected = 0
        self.statustexts_suppressed = 0
        self.protocol_errors: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()

        self._snapshot: TelemetrySnapshot | None = None
        self._records: dict[tuple[int, int], _CommandRecord] = {}
        self._pending: dict[int, _Pending] = {}
        self._upload: _Upload | None = None
        self._statustext_id = 0
        self._statustext_sent_s: dict[str, float] = {}  # text -> when last sent (rate limit)
        self._now_s = 0.0  # the latest time handed in: STATUSTEXT's rate limit reads it
        self._home_m: tuple[float, float, float] | None = None
        self._handlers, self._builders = self._dispatch_tables()

    def _set_default_rates(self, rates_hz: Mapping[int, float]) -> None:
        """Each stream's interval from its rate (0: off); HEARTBEAT at 1 Hz unless given."""
        rates = dict(rates_hz)
        unknown = set(rates) - set(MessageId)
        if unknown:
            raise ValueError(f"telemetry_rates: cannot stream message ids {sorted(unknown)}")
        self._default_interval_s = {int(i): (1.0 / hz if hz > 0 else None) for i, hz in rates.items()}
        self._default_interval_s.setdefault(MessageId.HEARTBEAT, 1.0)
        self._interval_s: dict[int, float | None] = dict(self._default_interval_s)
        self._next_due_s: dict[int, float] = {}
        self._earliest_due_s = -1.0  # min of _next_due_s over the enabled streams (-1: never sent, due)

    def _dispatch_tables(self) -> tuple[dict[int, Callable[[Any, float, list[bytes]], None]],
                                        dict[int, Callable[[TelemetrySnapshot, int], Any]]]:
        """The handler of each message id received, and the builder of each telemetry stream."""
        d = self.dialect
        handlers = {
            d.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            d.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            d.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            d.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            d.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            d.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            d.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
            d.MAVLINK_MSG_ID_MISSION_ITEM_INT: self._on_mission_item_int,
            d.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            d.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self._on_mission_request_item,
            d.MAVLINK_MSG_ID_MISSION_REQUEST: self._on_mission_request_item,
            d.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            d.MAVLINK_MSG_ID_MISSION_ACK: self._on_mission_ack,
        }
        builders = {
            MessageId.HEARTBEAT: self._heartbeat,
            MessageId.SYS_STATUS: self._sys_status,
            MessageId.LOCAL_POSITION_NED: self._local_position,
            MessageId.GRIP_STATE: self._grip_state,
            MessageId.TETHER_STATE: self._tether_state,
            MessageId.HOP_PROGRESS: self._hop_progress,
            MessageId.PAYLOAD_ESTIMATE: self._payload_estimate,
        }
        return handlers, builders

    # ------------------------------------------------------------------------------------------------------
    # receiving

    def handle(self, frame_bytes: bytes, now_s: float) -> list[bytes]:
        """Process one received sample (one or several frames); the frames to send back."""
        replies: list[bytes] = []
        self._now_s = now_s
        for message in self.codec.decode(frame_bytes):
            handler = self._handlers.get(message.get_msgId())
            if handler is None:
                self.ignored["no_handler"] += 1
                continue
            if not self._addressed_to_us(message):
                self.ignored["other_target"] += 1
                continue
            try:
                handler(message, now_s, replies)
            except Exception as error:  # a bug or a raising executive must not take the link down
                self.protocol_errors["handler_error"] += 1
                self._statustext(
                    replies, Severity.ERROR, f"{message.get_type()} failed: {type(error).__name__}"
                )
        return replies

    def _addressed_to_us(self, message: Any) -> bool:
        target_system = getattr(message, "target_system", 0)
        target_component = getattr(message, "target_component", 0)
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)

    def _send(self, out: list[bytes], message: Any) -> None:
        out.append(self.codec.encode(message))

    def _statustext(self, out: list[bytes], severity: int, text: str) -> None:
        """STATUSTEXT, in 50-character chunks sharing an id when longer (the last chunk is under 50).
        The same text goes out at most once per `statustext_repeat_s`; the others are counted."""
        if not self._statustext_allowed(text):
            self.statustexts_suppressed += 1
            return
        raw = text.encode("ascii", errors="replace")[:STATUSTEXT_MAX]
        if len(raw) <= STATUSTEXT_CHUNK:
            self._send(out, self.mav.statustext_encode(int(severity), raw, 0, 0))
            return
        self._statustext_id = self._statustext_id % U16_MAX + 1
        chunks = [raw[i : i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")
        for sequence, chunk in enumerate(chunks):
            self._send(out, self.mav.statustext_encode(int(severity), chunk, self._statustext_id, sequence))

    def _statustext_allowed(self, text: str) -> bool:
        now, sent = self._now_s, self._statustext_sent_s
        last = sent.get(text)
        if last is not None and now - last < self.statustext_repeat_s:
            return False
        if len(sent) >= STATUSTEXT_MEMORY:  # forget texts whose window has passed (bounded memory)
            for old in [t for t, when in sent.items() if now - when >= self.statustext_repeat_s] or list(sent):
                del sent[old]
        sent[text] = now
        return True

    # ------------------------------------------------------------------------------------------------------
    # commands

    def _on_command_long(self, message: Any, now_s: float, out: list[bytes]) -> None:
        params = (
            message.param1,
            message.param2,
            message.param3,
            message.param4,
            message.param5,
            message.param6,
            message.param7,
        )
        self._command(message, message.command, params, message.confirmation, now_s, out)

    def _on_command_int(self, message: Any, now_s: float, out: list[bytes]) -> None:
        scale = 1e-4 if message.frame in LOCAL_FRAMES else 1.0
        params = (
            message.param1,
            message.param2,
            message.param3,
            message.param4,
            message.x * scale,
            message.y * scale,
            message.z,
        )
        # COMMAND_INT has no confirmation field, so a resend cannot be told from a new command: each one runs.
        self._command(message, message.command, params, None, now_s, out)

    def _on_set_mode(self, message: Any, now_s: float, out: list[bytes]) -> None:
        # SET_MODE is DO_SET_MODE as a message: the sink decides; the ACK names SET_MODE's id, as ArduPilot's.
        params = (float(message.base_mode), float(message.custom_mode), 0.0, 0.0, 0.0, 0.0, 0.0)
        self._command(message, self.dialect.MAV_CMD_DO_SET_MODE, params, None, now_s, out,
                      ack_id=self.dialect.MAVLINK_MSG_ID_SET_MODE)

    def _command(
        self,
        message: Any,
        command_id: int,
        params: tuple[float, ...],
        confirmation: int | None,
        now_s: float,
        out: list[bytes],
        ack_id: int | None = None,
    ) -> None:
        source = CommandSource(message.get_srcSystem(), message.get_srcComponent(), message.get_signed())
        key = (source.system_id, source.component_id)
        wire = _wire(params)
        if confirmation and self._answer_resend(key, command_id, wire, source, now_s, out):
            return
        if command_id in self._pending:
            outcome = CommandResult(Result.TEMPORARILY_REJECTED, f"command {command_id} still in progress")
            extra: list[Any] = []
        else:
            outcome, extra = self._execute(command_id, params, source, now_s)
        result = int(outcome.result)
        progress = _u8(outcome.progress) if result == Result.IN_PROGRESS else 0
        record = None
        if confirmation is not None and result != Result.TEMPORARILY_REJECTED:
            record = self._records[key] = _CommandRecord(command_id, wire, result, progress, now_s)
        if result == Result.IN_PROGRESS:
            self._pending[command_id] = _Pending(source, wire, record)
            self._ack(out, command_id, result, progress, source)
            return
        self._final(out, command_id if ack_id is None else ack_id, result, outcome.reason_text, source)
        for reply in extra:
            self._send(out, reply)

    def _answer_resend(
        self, key: tuple[int, int], command_id: int, wire: bytes, source: CommandSource, now_s: float,
        out: list[bytes],
    ) -> bool:
        """Answer a retransmission (confirmation > 0) from the record; False when it is a new command.

        A resend is the last command handled from its source, same id and parameters, within the window, or
        the same command still in progress from that source. Anything else in between makes it new."""
        record = self._records.get(key)
        if (record is not None and record.command == command_id and record.params == wire
                and now_s - record.first_seen_s <= self.resend_window_s):
            self.retransmissions_answered += 1
            self._ack(out, command_id, record.result, record.progress, source)
            return True
        pending = self._pending.get(command_id)
        if pending is not None and pending.source == source and pending.params == wire:
            self.retransmissions_answered += 1
            self._ack(out, command_id, Result.IN_PROGRESS, pending.record.progress if pending.record else 0, source)
            return True
        return False

    def _execute(
        self, command_id: int, params: tuple[float, ...], source: CommandSource, now_s: float
    ) -> tuple[CommandResult, list[Any]]:
        d = self.dialect
        if command_id == d.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(params, now_s), []
        if command_id == d.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._get_message_interval(params)
        if command_id == d.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(params, now_s)
        if command_id == d.MAV_CMD_GET_HOME_POSITION:  # MAVProxy asks every 2 s
            return self._request_message((float(d.MAVLINK_MSG_ID_HOME_POSITION),), now_s)
        if command_id == d.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return CommandResult.accepted(), [self._autopilot_version()]
        try:
            outcome = self.command_sink.execute(command_id, params, source)
        except Exception as error:
            self.protocol_errors["sink_error"] += 1
            return CommandResult.failed(f"executive raised {type(error).__name__}"), []
        if not isinstance(outcome, CommandResult) or int(outcome.result) not in set(Result):
            self.protocol_errors["sink_bad_result"] += 1
            return CommandResult.failed("executive gave no valid result"), []
        return outcome, []

    def _ack(
        self, out: list[bytes], command_id: int, result: int, progress: int, source: CommandSource
    ) -> None:
        ack = self.mav.command_ack_encode(
            command_id, result, progress, 0, source.system_id, source.component_id
        )
        self._send(out, ack)

    def _final(
        self, out: list[bytes], command_id: int, result: int, reason: str, source: CommandSource
    ) -> None:
        if result == Result.ACCEPTED:
            self.commands_accepted += 1
        else:
            self.commands_rejected += 1
        self._ack(out, command_id, result, 0, source)
        if result == Result.DENIED or (reason and result != Result.ACCEPTED):
            name = Result(result).name if result in set(Result) else str(result)
            self._statustext(out, Severity.WARNING, f"cmd {command_id} {name}: {reason or 'denied'}")

    def command_progress(self, command_id: int, progress: int) -> list[bytes]:
        """An IN_PROGRESS ACK with new progress (0-100) for a long command the executive is running."""
        pending = self._pending.get(command_id)
        if pending is None:
            self.protocol_errors["progress_without_pending"] += 1
            return []
        if pending.record is not None:
            pending.record.progress = _u8(progress)
        out: list[bytes] = []
        self._ack(out, command_id, Result.IN_PROGRESS, _u8(progress), pending.source)
        return out

    def complete_command(self, command_id: int, outcome: CommandResult) -> list[bytes]:
        """The final ACK (and STATUSTEXT if refused) of a command that answered IN_PROGRESS."""
        pending = self._pending.get(command_id)
        if pending is None:
            self.protocol_errors["completion_without_pending"] += 1
            return []
        result = int(outcome.result)
        if result == Result.IN_PROGRESS:
            return self.command_progress(command_id, outcome.progress)
        del self._pending[command_id]
        if pending.record is not None:
            pending.record.result, pending.record.progress = result, 0
        out: list[bytes] = []
        self._final(out, command_id, result, outcome.reason_text, pending.source)
        return out

    def pending_commands(self) -> list[int]:
        return list(self._pending)

    # -- commands the endpoint answers itself

    def _set_message_interval(self, params: tuple[float, ...], now_s: float) -> CommandResult:
        msg_id, interval_us = params[0], params[1]
        if not math.isfinite(msg_id) or int(msg_id) not in self._builders:
            return CommandResult.denied(f"message {msg_id:g} cannot be streamed")
        msg_id = int(msg_id)
        if interval_us == -1:
            if msg_id == MessageId.HEARTBEAT:
                return CommandResult.denied("HEARTBEAT cannot be disabled")
            self._interval_s[msg_id] = None
        elif interval_us == 0:
            self._interval_s[msg_id] = self._default_interval_s.get(msg_id)
        elif not math.isfinite(interval_us) or interval_us < MIN_INTERVAL_US:
            return CommandResult.denied(
                f"interval {interval_us:g} us not in [{MIN_INTERVAL_US}, inf) or -1 or 0"
            )
        else:
            self._interval_s[msg_id] = interval_us / 1e6
        self._next_due_s[msg_id] = now_s  # start the new rate at the next telemetry call
        self._refresh_earliest_due()
        return CommandResult.accepted()

    def _get_message_interval(self, params: tuple[float, ...]) -> tuple[CommandResult, list[Any]]:
        msg_id = int(params[0]) if math.isfinite(params[0]) else -1
        if msg_id not in self._builders:
            interval_us = 0  # 0: not available
        else:
            interval = self._interval_s.get(msg_id)
            interval_us = -1 if interval is None else round(interval * 1e6)
        return CommandResult.accepted(), [
            self.mav.message_interval_encode(max(0, msg_id) & U16_MAX, interval_us)
        ]

    def _request_message(self, params: tuple[float, ...], now_s: float) -> tuple[CommandResult, list[Any]]:
        msg_id = int(params[0]) if math.isfinite(params[0]) else -1
        if msg_id == self.dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return CommandResult.accepted(), [self._autopilot_version()]
        if msg_id == self.dialect.MAVLINK_MSG_ID_HOME_POSITION:
            if self._home_m is None:
                return CommandResult(Result.TEMPORARILY_REJECTED, "no position yet"), []
            return CommandResult.accepted(), [self._home_position(now_s)]
        builder = self._builders.get(msg_id)
        if builder is None:
            return CommandResult.denied(f"message {msg_id} cannot be requested"), []
        if self._snapshot is None:
            return CommandResult(Result.TEMPORARILY_REJECTED, "no telemetry yet"), []
        return CommandResult.accepted(), [builder(self._snapshot, self._time_boot_ms(now_s))]

    # ------------------------------------------------------------------------------------------------------
    # parameters

    def _param_value(self, out: list[bytes], index: int) -> None:
        spec = self.params.spec_at(index)
        if spec is None:
            return
        value = self.params.get(spec.name)
        self._send(
            out,
            self.mav.param_value_encode(
                spec.name.encode("ascii"), value, int(spec.param_type), len(self.params), index
            ),
        )

    def _on_param_request_list(self, message: Any, now_s: float, out: list[bytes]) -> None:
        for index in range(len(self.params)):
            self._param_value(out, index)

    def _on_param_request_read(self, message: Any, now_s: float, out: list[bytes]) -> None:
        index = message.param_index if message.param_index >= 0 else self.params.index_of(message.param_id)
        if index is None or self.params.spec_at(index) is None:
            self.protocol_errors["param_unknown"] += 1
            shown = message.param_id if message.param_index < 0 else f"#{message.param_index}"
            self._statustext(out, Severity.WARNING, f"unknown parameter {shown}")
            return
        self._param_value(out, index)

    def _on_param_set(self, message: Any, now_s: float, out: list[bytes]) -> None:
        name = message.param_id
        accepted, reason = self.params.set(name, message.param_value, message.param_type)
        index = self.params.index_of(name)
        if not accepted:
            self.params_rejected += 1
            self._statustext(out, Severity.WARNING, f"refused {reason}")
        if index is not None:
            # Accepted or not, the ground learns the value now in force.
            self._param_value(out, index)

    # ------------------------------------------------------------------------------------------------------
    # missions (hop plans)

    def _mission_ack(
        self, out: list[bytes], target: tuple[int, int], result: int, mission_type: int = 0
    ) -> None:
        self._send(out, self.mav.mission_ack_encode(target[0], target[1], result, mission_type))

    def _request_item(self, out: list[bytes], upload: _Upload) -> None:
        seq = len(upload.items)
        self._send(out, self.mav.mission_request_int_encode(upload.source[0], upload.source[1], seq, 0))

    def _on_mission_count(self, message: Any, now_s: float, out: list[bytes]) -> None:
        d = self.dialect
        source = (message.get_srcSystem(), message.get_srcComponent())
        if message.mission_type != MISSION_TYPE_MISSION:
            self._mission_ack(out, source, d.MAV_MISSION_UNSUPPORTED, message.mission_type)
            return
        if self._upload is not None and self._upload.source != source:
            self._mission_ack(out, source, d.MAV_MISSION_DENIED)
            self._statustext(out, Severity.WARNING, "mission upload refused: another upload in progress")
            return
        if message.count > self.max_mission_items:
            self._upload = None
            self._mission_ack(out, source, d.MAV_MISSION_NO_SPACE)
            return
        if message.count == 0:
            self._upload = None
            self._set_mission(())
            self._mission_ack(out, source, d.MAV_MISSION_ACCEPTED)
            return
        # A repeated MISSION_COUNT (our first request was lost) simply restarts the upload.
        self._upload = _Upload(source, message.count, [], now_s)
        self._request_item(out, self._upload)

    def _on_mission_item_int(self, message: Any, now_s: float, out: list[bytes]) -> None:
        d = self.dialect
        upload = self._upload
        source = (message.get_srcSystem(), message.get_srcComponent())
        if upload is None or upload.source != source or message.mission_type != MISSION_TYPE_MISSION:
            self.protocol_errors["mission_item_unexpected"] += 1
            return
        if message.seq != len(upload.items):
            # A duplicate or an item out of order: ask again for the one we need.
            self.protocol_errors["mission_item_out_of_sequence"] += 1
            upload.last_activity_s = now_s
            self._request_item(out, upload)
            return
        if message.command != Command.HOP_TO:
            self._upload = None
            self._mission_ack(out, source, d.MAV_MISSION_UNSUPPORTED)
            self._statustext(
                out, Severity.WARNING, f"mission item {message.seq}: only HOP_TO ({Command.HOP_TO})"
            )
            return
        if message.frame != MISSION_FRAME_LOCAL_NED:
            self._upload = None
            self._mission_ack(out, source, d.MAV_MISSION_UNSUPPORTED_FRAME)
            return
        upload.items.append(hop_from_wire(message.x, message.y))
        upload.item_params.append((float(message.param1), float(message.param2)))
        upload.last_activity_s = now_s
        upload.retries = 0
        if len(upload.items) < upload.count:
            self._request_item(out, upload)
            return
        self._upload = None
        self._set_mission(tuple(upload.items), tuple(upload.item_params))
        self._mission_ack(out, source, d.MAV_MISSION_ACCEPTED)

    def _set_mission(self, points: tuple[HopPoint, ...], item_params: tuple[tuple[float, float], ...] = ()) -> None:
        self.mission = points
        self.mission_params = item_params or ((0.0, 0.0),) * len(points)
        self.mission_generation += 1

    def _on_mission_request_list(self, message: Any, now_s: float, out: list[bytes]) -> None:
        count = len(self.mission) if message.mission_type == MISSION_TYPE_MISSION else 0
        source = (message.get_srcSystem(), message.get_srcComponent())
        self._send(out, self.mav.mission_count_encode(source[0], source[1], count, message.mission_type))

    def _on_mission_request_item(self, message: Any, now_s: float, out: list[bytes]) -> None:
        source = (message.get_srcSystem(), message.get_srcComponent())
        if message.mission_type != MISSION_TYPE_MISSION or not 0 <= message.seq < len(self.mission):
            self._mission_ack(out, source, self.dialect.MAV_MISSION_INVALID_SEQUENCE, message.mission_type)
            return
        x, y = hop_to_wire(self.mission[message.seq])
        param1, param2 = self.mission_params[message.seq]
        item = self.mav.mission_item_int_encode(
            source[0], source[1], message.seq, MISSION_FRAME_LOCAL_NED, int(Command.HOP_TO), 0, 1,
            param1, param2, 0.0, 0.0, x, y, 0.0, MISSION_TYPE_MISSION,
        )  # fmt: skip
        self._send(out, item)

    def _on_mission_clear_all(self, message: Any, now_s: float, out: list[bytes]) -> None:
        source = (message.get_srcSystem(), message.get_srcComponent())
        if message.mission_type not in (MISSION_TYPE_MISSION, MISSION_TYPE_ALL):
            self._mission_ack(out, source, self.dialect.MAV_MISSION_UNSUPPORTED, message.mission_type)
            return
        self._upload = None
        self._set_mission(())
        self._mission_ack(out, source, self.dialect.MAV_MISSION_ACCEPTED, message.mission_type)

    def _on_mission_ack(self, message: Any, now_s: float, out: list[bytes]) -> None:
        # The ground ends a download with an ACK (nothing to do) or cancels an upload with a non-zero type.
        upload = self._upload
        if upload is not None and upload.source == (message.get_srcSystem(), message.get_srcComponent()):
            if message.type != self.dialect.MAV_MISSION_ACCEPTED:
                self._upload = None

    def _mission_timers(self, now_s: float, out: list[bytes]) -> None:
        upload = self._upload
        if upload is None or now_s - upload.last_activity_s < self.mission_item_timeout_s:
            return
        if upload.retries >= self.mission_retries:
            self._upload = None
            self.protocol_errors["mission_upload_timeout"] += 1
            self._mission_ack(out, upload.source, self.dialect.MAV_MISSION_OPERATION_CANCELLED)
            return
        upload.retries += 1
        upload.last_activity_s = now_s
        self._request_item(out, upload)

    @property
    def mission_upload_active(self) -> bool:
        return self._upload is not None

    # ------------------------------------------------------------------------------------------------------
    # telemetry

    def telemetry(self, now_s: float, snapshot: TelemetrySnapshot) -> list[bytes]:
        """Frames due now: streamed messages per their intervals, the snapshot's events, mission retries."""
        self._snapshot = snapshot
        self._now_s = now_s
        if snapshot.home_m is not None:
            self._home_m = snapshot.home_m
        elif self._home_m is None:
            self._home_m = snapshot.position_m  # no home given: where the robot was first heard
        out: list[bytes] = []
        time_ms = self._time_boot_ms(now_s)
        for msg_id, interval in self._interval_s.items():
            if interval is None:
                continue
            due = self._next_due_s.get(msg_id)
            if due is not None and now_s < due:
                continue
            # Keep the phase when on time; after a stall, restart from now instead of sending a burst.
            next_due = now_s + interval if due is None or now_s - due >= interval else due + interval
            self._next_due_s[msg_id] = next_due
            try:
                self._send(out, self._builders[msg_id](snapshot, time_ms))
            except Exception as error:  # a malformed snapshot field must not stop the other messages
                self.protocol_errors["telemetry_error"] += 1
                self._statustext(out, Severity.ERROR, f"telemetry {msg_id} failed: {type(error).__name__}")
        self._refresh_earliest_due()
        for event in snapshot.events:
            self._statustext(out, int(event.severity), event.text)
        self._mission_timers(now_s, out)
        return out

    def _refresh_earliest_due(self) -> None:
        dues = [self._next_due_s.get(msg_id, -1.0) for msg_id, interval in self._interval_s.items()
                if interval is not None]
        self._earliest_due_s = min(dues, default=math.inf)

    def telemetry_due(self, now_s: float) -> bool:
        """Whether `telemetry(now_s, ...)` would stream anything (events and mission retries aside):
        lets a fast loop skip building a snapshot on most ticks."""
        return self._upload is not None or now_s >= self._earliest_due_s

    def interval_s(self, msg_id: int) -> float | None:
        """The current streaming interval of a message, None when disabled."""
        return self._interval_s.get(msg_id)

    @staticmethod
    def _time_boot_ms(now_s: float) -> int:
        return int(max(0.0, now_s) * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self, s: TelemetrySnapshot, time_ms: int) -> Any:
        d = self.dialect
        base_mode = d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if s.armed:
            base_mode |= d.MAV_MODE_FLAG_SAFETY_ARMED
        if s.mode in AUTO_MODES:
            base_mode |= d.MAV_MODE_FLAG_AUTO_ENABLED
        return self.mav.heartbeat_encode(
            self.vehicle_type,
            d.MAV_AUTOPILOT_GENERIC,
            base_mode,
            int(s.mode) & 0xFFFFFFFF,
            _u8(s.system_status),
            3,
        )

    def counters(self) -> dict[str, int]:
        """Housekeeping: what SYS_STATUS reports, unsaturated."""
        codec = self.codec
        security = codec.security_rejections
        return {
            "commands_accepted": self.commands_accepted,
            "commands_rejected": self.commands_rejected,
            "frames_rejected_signing": security,
            "frames_dropped_other": codec.dropped_total - security,
            "frames_dropped": codec.dropped_total,
            "frames_decoded": codec.decoded_count,
            "retransmissions_answered": self.retransmissions_answered,
            "params_rejected": self.params_rejected,
            "statustexts_suppressed": self.statustexts_suppressed,
            "protocol_errors": sum(self.protocol_errors.values()),
        }

    def _sys_status(self, s: TelemetrySnapshot, time_ms: int) -> Any:
        d = self.dialect
        counts = self.counters()
        seen = counts["frames_dropped"] + counts["frames_decoded"]
        drop_rate = round(10000 * counts["frames_dropped"] / seen) if seen else 0
        battery = d.MAV_SYS_STATUS_SENSOR_BATTERY if s.battery_voltage_v is not None else 0
        voltage = U16_MAX if s.battery_voltage_v is None else _u16(round(_f(s.battery_voltage_v) * 1000))
        current = (
            -1 if s.battery_current_a is None else max(-1, min(32767, round(_f(s.battery_current_a) * 100)))
        )
        remaining = -1 if s.energy_remaining_pct is None else max(0, min(100, int(s.energy_remaining_pct)))
        return self.mav.sys_status_encode(
            battery, battery, battery, _u16(round(_f(s.cpu_load_pct) * 10)), voltage, current, remaining,
            _u16(drop_rate), _u16(counts["frames_dropped"]),
            _u16(counts["commands_accepted"]), _u16(counts["commands_rejected"]),
            _u16(counts["frames_rejected_signing"]), _u16(counts["frames_dropped_other"]),
        )  # fmt: skip

    def _local_position(self, s: TelemetrySnapshot, time_ms: int) -> Any:
        north, east, down = slope_to_ned(*s.position_m)
        v_north, v_east, v_down = slope_to_ned(*s.velocity_m_s)
        return self.mav.local_position_ned_encode(time_ms, north, east, down, v_north, v_east, v_down)

    def _grip_state(self, s: TelemetrySnapshot, time_ms: int) -> Any:
        state = s.grip_state.wire if isinstance(s.grip_state, GripState) else s.grip_state  # or a raw value
        return self.dialect.MAVLink_grip_state_message(
            time_ms, _f(s.grip_capacity_n), _f(s.grip_load_n), _f(s.grip_margin), _u8(state)
        )

    def _tether_state(self, s: TelemetrySnapshot, time_ms: int) -> Any:
        return self.dialect.MAVLink_tether_state_message(
            time_ms, _f(s.tether_tension_n), _f(s.tether_length_m), _u8(s.tether_direction)
        )

    def _hop_progress(self, s: TelemetrySnapshot, time_ms: int) -> Any:
        target_x, target_y = s.hop_target_m
        return self.dialect.MAVLink_hop_progress_message(
            time_ms, _f(s.hop_progress), _f(target_x), _f(target_y), _u16(s.hop_index), _u8(s.hop_phase)
        )

    def _payload_estimate(self, s: TelemetrySnapshot, time_ms: int) -> Any:
        x, y, phi = s.payload_pose
        return self.dialect.MAVLink_payload_estimate_message(
            time_ms, _f(x), _f(y), _f(phi), [_f(v) for v in s.payload_variance]
        )

    def _home_position(self, now_s: float) -> Any:
        """HOME_POSITION: home in the local frame (NED of the slope frame). No geodetic fix on a crater
        wall, so latitude, longitude and altitude are 0."""
        north, east, down = slope_to_ned(*(_f(v) for v in self._home_m))
        return self.mav.home_position_encode(
            0, 0, 0, north, east, down, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(max(0.0, now_s) * 1e6)
        )

    def _autopilot_version(self) -> Any:
        d = self.dialect
        capabilities = (
            d.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | d.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | d.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | d.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST  # the encoding we send and honour (params.py)
        )
        return self.mav.autopilot_version_encode(
            capabilities, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.system_id
        )
