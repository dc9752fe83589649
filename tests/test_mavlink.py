"""The transport-free MAVLink layer: dialect, codec and signing, robot endpoint, ground client, fuzzing."""

from __future__ import annotations

import os
import random
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from craterhaul.mavlink import dialect as dialect_module
from craterhaul.mavlink.codec import (
    BAD_CRC,
    BAD_SIGNATURE,
    REPLAY,
    UNKNOWN_MESSAGE_ID,
    UNSIGNED,
    MavlinkCodec,
    SigningKey,
    SigningKeyError,
    load_signing_key,
    signing_timestamp,
    write_signing_key,
)
from craterhaul.mavlink.interfaces import (
    Command,
    CommandResult,
    CommandSink,
    CustomMode,
    GripState,
    HopPhase,
    HopPoint,
    MessageId,
    Result,
    Severity,
    StatusEvent,
    SystemStatus,
    TelemetrySnapshot,
    TetherDirection,
)
from fsw.mavlink.endpoint import RobotMavlinkEndpoint
from fsw.mavlink.params import ParameterError, ParameterSpec, ParameterTable, ParamType
from ground.ground_client import CommandState, GroundClient, UploadState

REPO = Path(__file__).resolve().parents[1]
KEY = SigningKey(bytes(range(1, 33)))
OTHER_KEY = SigningKey(bytes(range(101, 133)))
T0 = signing_timestamp(1_800_000_000.0)  # a fixed wall time: tests own no clock either
ROBOT, GROUND = (1, 1), (255, 190)
d = dialect_module.load_dialect()


class RecordingSink:
    """A CommandSink that records calls and answers from a table (default ACCEPTED)."""

    def __init__(self, answers: dict[int, CommandResult] | None = None) -> None:
        self.calls: list[tuple[int, tuple[float, ...], object]] = []
        self.answers = answers or {}

    def execute(self, command_id, params, source):
        self.calls.append((command_id, params, source))
        return self.answers.get(command_id, CommandResult.accepted())


def make_params() -> ParameterTable:
    return ParameterTable(
        [
            ParameterSpec("GRIP_FORCE_N", ParamType.REAL32, 40.0, 0.0, 120.0, "grip force"),
            ParameterSpec("HOP_RETRIES", ParamType.UINT8, 3, 0, 10),
            ParameterSpec("TETHER_MAX_M", ParamType.REAL32, 12.5, 1.0, 50.0),
            ParameterSpec("ROBOT_INDEX", ParamType.INT32, 0, -5, 100),
        ]
    )


class Link:
    """A robot endpoint and a ground client joined by hand: nothing moves unless a test moves it."""

    def __init__(
        self, sink: RecordingSink | None = None, rates: dict[int, float] | None = None, **endpoint_kw
    ):
        self.robot_codec = MavlinkCodec(*ROBOT, KEY, True, T0)
        self.ground_codec = MavlinkCodec(*GROUND, KEY, True, T0, link_id=1)
        self.sink = sink or RecordingSink()
        self.endpoint = RobotMavlinkEndpoint(
            ROBOT[0], self.robot_codec, make_params(), self.sink, rates, **endpoint_kw
        )
        self.client = GroundClient(self.ground_codec, ROBOT[0], ROBOT[1])

    def to_robot(self, frames: bytes | list[bytes], now_s: float) -> list[bytes]:
        if isinstance(frames, list):
            frames = b"".join(frames)
        return self.endpoint.handle(frames, now_s)

    def to_ground(self, frames: list[bytes], now_s: float) -> tuple[list, list[bytes]]:
        return self.client.handle(b"".join(frames), now_s)


def of_type(messages: list, name: str) -> list:
    return [m for m in messages if m.get_type() == name]


def acks_for(link: Link, frame: bytes, now_s: float) -> list:
    """The COMMAND_ACKs the robot answers one frame with."""
    return of_type(link.ground_codec.decode(b"".join(link.to_robot(frame, now_s))), "COMMAND_ACK")


def joined_texts(messages: list) -> list[str]:
    """STATUSTEXT texts with chunks (same non-zero id) joined."""
    texts: dict[object, str] = {}
    for number, message in enumerate(of_type(messages, "STATUSTEXT")):
        key = message.id or f"single-{number}"
        texts[key] = texts.get(key, "") + message.text
    return list(texts.values())


def command_frame(codec: MavlinkCodec, command: int, confirmation: int = 0, params=(0.0,) * 7) -> bytes:
    return codec.encode(d.MAVLink_command_long_message(ROBOT[0], ROBOT[1], command, confirmation, *params))


# ---------------------------------------------------------------------------------------------------------
# dialect


def test_dialect_ids_and_enums_match_the_interface_mirrors():
    assert {m.value for m in MessageId} <= set(d.mavlink_map)
    assert d.MAVLINK_MSG_ID_GRIP_STATE == MessageId.GRIP_STATE == 42100
    assert d.MAVLINK_MSG_ID_PAYLOAD_ESTIMATE == 42103
    for mirror, prefix in [
        (CustomMode, "CRATERHAUL_MODE_"),
        (TetherDirection, "CRATERHAUL_TETHER_DIRECTION_"),
        (HopPhase, "CRATERHAUL_HOP_PHASE_"),
        (Command, "MAV_CMD_CRATERHAUL_"),
        (SystemStatus, "MAV_STATE_"),
        (Result, "MAV_RESULT_"),
        (Severity, "MAV_SEVERITY_"),
    ]:
        for member in mirror:
            assert getattr(d, prefix + member.name) == member.value, (prefix, member)
    for state in GripState:  # the one grip vocabulary (a string enum) carries its dialect value
        assert getattr(d, "CRATERHAUL_GRIP_STATE_" + state.name) == state.wire, state
    # our command ids are not common's user commands
    assert not {c.value for c in Command} & set(range(31000, 31015))


def test_generated_module_lives_in_the_cache_not_the_repo():
    path = Path(d.__file__).resolve()
    assert REPO not in path.parents
    assert dialect_module.dialect_hash() in str(path)
    assert dialect_module.load_dialect() is d  # cached per process


@pytest.mark.slow  # four processes generating at once
def test_concurrent_generation_in_fresh_cache(tmp_path):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path))
    code = "from craterhaul.mavlink.dialect import load_dialect; print(load_dialect().__file__)"
    procs = [
        subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
        for _ in range(4)
    ]
    outputs = [p.communicate(timeout=60)[0].strip() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert len(set(outputs)) == 1 and outputs[0].startswith(str(tmp_path))
    directory = Path(outputs[0]).parent
    assert sorted(p.name for p in directory.iterdir() if not p.name.startswith("__")) == [
        "craterhaul_dialect.py"
    ]


def test_damaged_cache_file_is_regenerated(tmp_path):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path))
    code = "from craterhaul.mavlink.dialect import load_dialect; print(load_dialect().MAVLINK_MSG_ID_GRIP_STATE)"
    first = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True)
    (cached,) = tmp_path.glob("craterhaul/mavlink/*/craterhaul_dialect.py")
    cached.write_text("this is not python (\n")
    again = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True)
    assert first.stdout.strip() == again.stdout.strip() == "42100", again.stderr


# ---------------------------------------------------------------------------------------------------------
# key files


def test_key_file_round_trip_and_permissions(tmp_path):
    path = tmp_path / "team.key"
    key = write_signing_key(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert load_signing_key(path) == key
    with pytest.raises(SigningKeyError, match="already exists"):
        write_signing_key(path)


def test_key_file_errors_are_one_line_naming_the_file(tmp_path):
    missing = tmp_path / "nope.key"
    with pytest.raises(SigningKeyError) as error:
        load_signing_key(missing)
    assert str(missing) in str(error.value) and "\n" not in str(error.value)
    short = tmp_path / "short.key"
    short.write_bytes(b"abc")
    short.chmod(0o600)
    with pytest.raises(SigningKeyError, match="3 bytes") as error:
        load_signing_key(short)
    assert str(short) in str(error.value) and "\n" not in str(error.value)
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY.secret)
    raw.chmod(0o644)
    with pytest.raises(SigningKeyError, match="readable by others"):
        load_signing_key(raw)
    raw.chmod(0o600)
    assert load_signing_key(raw) == KEY


def test_key_never_shown():
    codec = MavlinkCodec(*ROBOT, KEY, True, T0)
    for text in (repr(KEY), str(KEY), repr(codec)):
        assert KEY.secret.hex() not in text and repr(KEY.secret) not in text
    assert KEY.fingerprint() in repr(codec)


# ---------------------------------------------------------------------------------------------------------
# signing


def test_signed_command_accepted_and_executed_once():
    link = Link()
    frame = link.client.hop_to(HopPoint(3.0, 8.5), now_s=0.0)
    replies = link.to_robot(frame, 0.0)
    acks = of_type(link.ground_codec.decode(b"".join(replies)), "COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [(Command.HOP_TO, Result.ACCEPTED)]
    assert acks[0].get_signed()  # the robot signs its replies
    ((command_id, params, source),) = link.sink.calls
    assert command_id == Command.HOP_TO and params[:2] == (3.0, 8.5)
    assert source.signed and (source.system_id, source.component_id) == GROUND


@pytest.mark.parametrize("who", ["unsigned", "wrong_key", "replay"])
def test_bad_signatures_rejected_counted_never_executed(who):
    link = Link()
    # Even a receiver told to accept every unsigned type must refuse unsigned commands.
    link.robot_codec.allow_unsigned_callback = lambda msg_id: True
    good = command_frame(link.ground_codec, Command.RELEASE)
    if who == "unsigned":
        frames = [command_frame(MavlinkCodec(*GROUND), Command.RELEASE)]
        reason = UNSIGNED
    elif who == "wrong_key":
        frames = [
            command_frame(MavlinkCodec(*GROUND, OTHER_KEY, True, T0 + 10**9, link_id=1), Command.RELEASE)
        ]
        reason = BAD_SIGNATURE
    else:
        assert link.to_robot(good, 0.0)  # first receipt is genuine
        link.sink.calls.clear()
        frames = [good, good]
        reason = REPLAY
    for frame in frames:
        assert link.to_robot(frame, 1.0) == []
    assert link.robot_codec.dropped[reason] == len(frames)
    assert link.sink.calls == []
    assert link.endpoint.counters()["frames_rejected_signing"] == len(frames)
    # A forged frame with a far-future timestamp must not poison the stream for the genuine sender.
    assert [a.result for a in acks_for(link, command_frame(link.ground_codec, Command.HOLD), 2.0)] == [0]


def test_unsigned_telemetry_allowed_by_policy_but_commands_still_need_signatures():
    from craterhaul.mavlink.codec import MUST_SIGN_NAMES

    receiver = MavlinkCodec(*GROUND, KEY, True, T0, allow_unsigned_callback=lambda msg_id: True)
    plain = MavlinkCodec(*ROBOT)
    heartbeat = plain.encode(d.MAVLink_heartbeat_message(10, 0, 1, 1, 4, 3))
    grip = plain.encode(d.MAVLink_grip_state_message(1, 50.0, 10.0, 0.8, 1))
    assert [m.get_type() for m in receiver.decode(heartbeat + grip)] == ["HEARTBEAT", "GRIP_STATE"]
    for name in ("COMMAND_LONG", "COMMAND_INT", "PARAM_SET", "MISSION_COUNT", "MISSION_ITEM_INT"):
        assert d.mavlink_map[
            getattr(d, "MAVLINK_MSG_ID_" + name)
        ].msgname in MUST_SIGN_NAMES or name.startswith("MISSION_")
        assert getattr(d, "MAVLINK_MSG_ID_" + name) in receiver.must_sign_ids
    assert receiver.decode(command_frame(plain, Command.ABORT)) == []
    assert receiver.dropped[UNSIGNED] == 1
    strict = MavlinkCodec(*GROUND, KEY, True, T0)  # no callback: nothing unsigned passes
    assert strict.decode(heartbeat) == [] and strict.dropped[UNSIGNED] == 1


def test_stale_new_stream_is_a_replay_but_restart_seeded_from_clock_is_not():
    receiver = MavlinkCodec(*ROBOT, KEY, False, T0)
    old = MavlinkCodec(*GROUND, KEY, True, T0 - 2 * 60 * 100_000)  # two minutes behind, never seen
    assert receiver.decode(command_frame(old, Command.HOLD)) == []
    assert receiver.dropped[REPLAY] == 1
    fresh = MavlinkCodec(*GROUND, KEY, True, T0)
    assert len(receiver.decode(command_frame(fresh, Command.HOLD))) == 1


# ---------------------------------------------------------------------------------------------------------
# commands


def test_resend_not_executed_twice_and_each_receipt_answered_with_the_same_ack():
    link = Link(RecordingSink({Command.GRIP: CommandResult.accepted()}))
    first = link.client.send_command(Command.GRIP, (0.5,), now_s=0.0)
    lost = link.to_robot(first, 0.0)  # the ACK is lost on the way back
    assert len(of_type(link.ground_codec.decode(b"".join(lost)), "COMMAND_ACK")) == 1
    assert link.client.poll(0.5) == []  # not yet due
    resend = link.client.poll(1.0)
    assert len(resend) == 1
    (resent,) = MavlinkCodec(0, 0).decode(resend[0])
    assert resent.confirmation == 1
    replies = link.to_robot(resend, 1.0)
    acks = of_type(link.ground_codec.decode(b"".join(replies)), "COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [(Command.GRIP, Result.ACCEPTED)]
    assert len(link.sink.calls) == 1
    assert link.endpoint.retransmissions_answered == 1
    assert link.endpoint.commands_accepted == 1  # counted once
    # A new command (confirmation 0) with the same parameters is a new command and runs again.
    link.client.commands.clear()
    link.to_robot(link.client.send_command(Command.GRIP, (0.5,), now_s=2.0), 2.0)
    assert len(link.sink.calls) == 2


def test_a_resend_after_another_command_in_between_is_carried_out_again():
    # HOLD, RESUME, then HOLD resent (same command, confirmation 1): the last command handled from this
    # source is RESUME, so this HOLD is new and runs; an ACK from HOLD's old record would leave it hopping.
    link = Link()
    for command, confirmation in [(Command.HOLD, 0), (Command.RESUME, 0), (Command.HOLD, 1)]:
        acks = acks_for(link, command_frame(link.ground_codec, command, confirmation), 1.0)
        assert [(a.command, a.result) for a in acks] == [(command, Result.ACCEPTED)]
    assert [call[0] for call in link.sink.calls] == [Command.HOLD, Command.RESUME, Command.HOLD]
    assert link.endpoint.retransmissions_answered == 0
    # A resend of the last one handled is still answered from the record, not run again.
    acks_for(link, command_frame(link.ground_codec, Command.HOLD, 2), 1.5)
    assert len(link.sink.calls) == 3 and link.endpoint.retransmissions_answered == 1


def test_resend_of_a_command_in_progress_after_another_gets_in_progress_not_a_rejection():
    link = Link(RecordingSink({Command.HOP_TO: CommandResult.in_progress(0)}))
    hop = command_frame(link.ground_codec, Command.HOP_TO, 0, (1.0, 2.0) + (0.0,) * 5)
    acks_for(link, hop, 0.0)
    acks_for(link, command_frame(link.ground_codec, Command.GRIP), 0.5)
    resent = command_frame(link.ground_codec, Command.HOP_TO, 1, (1.0, 2.0) + (0.0,) * 5)
    assert [a.result for a in acks_for(link, resent, 1.0)] == [Result.IN_PROGRESS]
    assert [call[0] for call in link.sink.calls] == [Command.HOP_TO, Command.GRIP]


def test_client_marks_done_on_ack_and_times_out_without_one():
    link = Link()
    link.to_ground(link.to_robot(link.client.send_command(Command.HOLD, now_s=0.0), 0.0), 0.0)
    assert link.client.command_state(Command.HOLD).state is CommandState.DONE
    assert link.client.command_state(Command.HOLD).result == Result.ACCEPTED
    link.client.send_command(Command.RESUME, now_s=0.0)
    sent = sum(len(link.client.poll(t)) for t in range(1, 10))
    assert sent == link.client.max_attempts - 1
    assert link.client.command_state(Command.RESUME).state is CommandState.TIMED_OUT


@pytest.mark.parametrize(
    "answer", [CommandResult.accepted(), CommandResult.denied("grip margin 0.05 below 0.2"),
               CommandResult.unsupported(), CommandResult.failed("winch jammed")],
)  # fmt: skip
def test_exactly_one_final_ack_and_statustext_on_denied(answer):
    link = Link(RecordingSink({Command.RELEASE: answer}))
    replies = link.to_robot(link.client.send_command(Command.RELEASE, now_s=0.0), 0.0)
    messages = link.ground_codec.decode(b"".join(replies))
    acks = of_type(messages, "COMMAND_ACK")
    assert [a.result for a in acks] == [answer.result]
    texts = joined_texts(messages)
    if answer.result in (Result.DENIED, Result.FAILED):
        assert len(texts) == 1 and answer.reason_text in texts[0]
    else:
        assert texts == []
    counters = link.endpoint.counters()
    assert (counters["commands_accepted"], counters["commands_rejected"]) == (
        (1, 0) if answer.result == Result.ACCEPTED else (0, 1)
    )


def test_long_command_in_progress_then_one_final_ack():
    link = Link(RecordingSink({Command.HOP_TO: CommandResult.in_progress(0)}))
    sent = link.client.hop_to(HopPoint(1.0, 2.0), now_s=0.0)
    acks = of_type(link.ground_codec.decode(b"".join(link.to_robot(sent, 0.0))), "COMMAND_ACK")
    assert [(a.result, a.progress) for a in acks] == [(Result.IN_PROGRESS, 0)]
    assert link.endpoint.pending_commands() == [Command.HOP_TO]
    progress = of_type(
        link.ground_codec.decode(b"".join(link.endpoint.command_progress(Command.HOP_TO, 40))), "COMMAND_ACK"
    )
    assert [(a.result, a.progress) for a in progress] == [(Result.IN_PROGRESS, 40)]
    # a second HOP_TO while the first runs is refused for now, not queued
    other = MavlinkCodec(*GROUND, KEY, True, T0 + 5, link_id=2)
    busy = acks_for(link, command_frame(other, Command.HOP_TO), 0.5)
    assert [a.result for a in busy] == [Result.TEMPORARILY_REJECTED]
    # a resend while in progress gets the in-progress answer, not a second execution
    resend = link.to_robot(link.client.poll(1.0), 1.0)
    assert [
        (a.result, a.progress) for a in of_type(link.ground_codec.decode(b"".join(resend)), "COMMAND_ACK")
    ] == [(Result.IN_PROGRESS, 40)]
    final = link.endpoint.complete_command(Command.HOP_TO, CommandResult.accepted())
    link.to_ground(final, 2.0)
    assert link.client.command_state(Command.HOP_TO).result == Result.ACCEPTED
    assert link.endpoint.complete_command(Command.HOP_TO, CommandResult.accepted()) == []  # only once
    assert len(link.sink.calls) == 1 and link.endpoint.commands_accepted == 1


def test_raising_sink_gives_failed_ack_and_is_counted():
    class Broken:
        def execute(self, command_id, params, source):
            raise RuntimeError("boom")

    assert isinstance(Broken(), CommandSink)
    link = Link(Broken())
    messages = link.ground_codec.decode(
        b"".join(link.to_robot(command_frame(link.ground_codec, Command.GRIP), 0.0))
    )
    assert [a.result for a in of_type(messages, "COMMAND_ACK")] == [Result.FAILED]
    assert link.endpoint.protocol_errors["sink_error"] == 1


def test_command_int_local_frame_positions_in_metres():
    link = Link()
    frame = link.ground_codec.encode(
        d.MAVLink_command_int_message(1, 1, 1, Command.HOP_TO, 0, 0, 0, 0, 0, 0, 25_000, -12_500, 0.0)
    )
    link.to_robot(frame, 0.0)
    ((_, params, _),) = link.sink.calls
    assert params[4:6] == (2.5, -1.25)


def test_commands_for_other_robots_ignored():
    link = Link()
    frame = link.ground_codec.encode(
        d.MAVLink_command_long_message(7, 1, Command.ABORT, 0, 0, 0, 0, 0, 0, 0, 0)
    )
    assert link.to_robot(frame, 0.0) == [] and link.sink.calls == []
    assert link.endpoint.ignored["other_target"] == 1


# ---------------------------------------------------------------------------------------------------------
# message intervals and telemetry


def snapshot(**kw) -> TelemetrySnapshot:
    base = dict(
        mode=CustomMode.CLIMB, system_status=SystemStatus.ACTIVE, armed=True, position_m=(3.0, 8.0, 0.1),
        velocity_m_s=(0.1, 0.2, 0.0), grip_state=GripState.ENGAGED, grip_capacity_n=60.0, grip_load_n=15.0,
        tether_tension_n=22.0, tether_length_m=4.5, tether_direction=TetherDirection.REELING_IN, hop_index=2,
        hop_phase=HopPhase.FLIGHT, hop_progress=0.5, hop_target_m=(3.1, 8.4), payload_pose=(3.0, 6.0, 0.2),
        payload_variance=(0.01, 0.02, 0.003), battery_voltage_v=11.7, energy_remaining_pct=80,
    )  # fmt: skip
    base.update(kw)
    return TelemetrySnapshot(**base)


def count_over(link: Link, name: str, start_s: float, seconds: float, step_s: float = 0.01) -> int:
    total = 0
    steps = round(seconds / step_s)
    for i in range(steps):
        frames = link.endpoint.telemetry(start_s + i * step_s, snapshot())
        total += len(of_type(link.ground_codec.decode(b"".join(frames)), name))
    return total


def test_set_message_interval_changes_the_rate():
    link = Link()
    assert count_over(link, "LOCAL_POSITION_NED", 0.0, 10.0) == pytest.approx(100, abs=1)
    assert count_over(link, "HEARTBEAT", 10.0, 10.0) == pytest.approx(10, abs=1)
    set_20hz = command_frame(
        link.ground_codec, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, (32, 50_000, 0, 0, 0, 0, 0)
    )
    acks = of_type(link.ground_codec.decode(b"".join(link.to_robot(set_20hz, 20.0))), "COMMAND_ACK")
    assert [a.result for a in acks] == [Result.ACCEPTED]
    assert count_over(link, "LOCAL_POSITION_NED", 20.0, 10.0) == pytest.approx(200, abs=1)
    disable = command_frame(link.ground_codec, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, (32, -1, 0, 0, 0, 0, 0))
    link.to_robot(disable, 30.0)
    assert count_over(link, "LOCAL_POSITION_NED", 30.0, 5.0) == 0
    no_heartbeat = command_frame(link.ground_codec, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, (0, -1, 0, 0, 0, 0, 0))
    messages = link.ground_codec.decode(b"".join(link.to_robot(no_heartbeat, 35.0)))
    assert [a.result for a in of_type(messages, "COMMAND_ACK")] == [Result.DENIED]
    assert of_type(messages, "STATUSTEXT")
    default = command_frame(link.ground_codec, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0, (32, 0, 0, 0, 0, 0, 0))
    link.to_robot(default, 36.0)
    assert link.endpoint.interval_s(32) == pytest.approx(0.1)


def test_telemetry_due_says_exactly_when_telemetry_would_stream():
    link = Link()
    commands = {150: (32, 50_000), 300: (33, -1), 420: (32, 0), 500: (0, 2_000_000)}  # tick -> (msg id, us)
    due_ticks = 0
    for tick in range(700):
        now_s = 0.013 * tick  # off the streams' phase, so that some ticks fall due and some do not
        if tick in commands:
            msg_id, interval_us = commands[tick]
            link.to_robot(command_frame(link.ground_codec, d.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        (msg_id, interval_us, 0, 0, 0, 0, 0)), now_s)
        due = link.endpoint.telemetry_due(now_s)
        assert due == bool(link.endpoint.telemetry(now_s, snapshot())), f"tick {tick}"
        due_ticks += due
    assert 0 < due_ticks < 700


def test_initial_rates_from_dict_and_request_message():
    link = Link(rates={MessageId.HEARTBEAT: 1.0, MessageId.GRIP_STATE: 2.0})
    assert count_over(link, "GRIP_STATE", 0.0, 5.0) == pytest.approx(10, abs=1)
    assert count_over(link, "LOCAL_POSITION_NED", 5.0, 2.0) == 0
    request = command_frame(link.ground_codec, d.MAV_CMD_REQUEST_MESSAGE, 0, (42103, 0, 0, 0, 0, 0, 0))
    messages = link.ground_codec.decode(b"".join(link.to_robot(request, 7.0)))
    assert [m.get_type() for m in messages] == ["COMMAND_ACK", "PAYLOAD_ESTIMATE"]
    assert messages[1].x == pytest.approx(3.0) and messages[1].covariance[1] == pytest.approx(0.02)
    with pytest.raises(ValueError):
        Link(rates={77: 1.0})


def test_heartbeat_position_and_sys_status_content():
    link = Link()
    link.to_robot(command_frame(MavlinkCodec(*GROUND), Command.GRIP), 0.0)  # one unsigned: rejected
    link.to_robot(b"\x00garbage", 0.0)
    link.to_robot(link.client.send_command(Command.GRIP, now_s=0.0), 0.0)
    frames = link.endpoint.telemetry(0.0, snapshot())
    messages = {m.get_type(): m for m in link.ground_codec.decode(b"".join(frames))}
    heartbeat = messages["HEARTBEAT"]
    assert heartbeat.custom_mode == CustomMode.CLIMB and heartbeat.system_status == SystemStatus.ACTIVE
    assert heartbeat.base_mode & d.MAV_MODE_FLAG_SAFETY_ARMED and heartbeat.base_mode & 1
    position = messages["LOCAL_POSITION_NED"]
    # slope (x across, y up, z out) -> NED (north = y, east = x, down = -z)
    assert (position.x, position.y, position.z) == pytest.approx((8.0, 3.0, -0.1))
    assert (position.vx, position.vy) == pytest.approx((0.2, 0.1))
    status = messages["SYS_STATUS"]
    assert (status.errors_count1, status.errors_count2, status.errors_count3) == (1, 0, 1)
    assert status.errors_count4 >= 1 and status.errors_comm == status.errors_count3 + status.errors_count4
    assert status.voltage_battery == 11700 and status.battery_remaining == 80
    grip = messages["GRIP_STATE"]
    assert grip.state == GripState.ENGAGED.wire and grip.margin == pytest.approx(0.75)
    assert messages["HOP_PROGRESS"].phase == HopPhase.FLIGHT and messages[
        "TETHER_STATE"
    ].length == pytest.approx(4.5)


def test_heartbeat_type_has_no_other_vehicles_mode_table():
    link = Link()
    messages = link.ground_codec.decode(b"".join(link.endpoint.telemetry(0.0, snapshot())))
    (heartbeat,) = of_type(messages, "HEARTBEAT")
    # GENERIC + GENERIC: pymavlink (MAVProxy) and QGroundControl have no mode names for it, so they show
    # the custom mode as a number; GROUND_ROVER got ArduRover's table (CLIMB read as LEARNING).
    assert (heartbeat.type, heartbeat.autopilot) == (d.MAV_TYPE_GENERIC, d.MAV_AUTOPILOT_GENERIC)
    assert heartbeat.base_mode & d.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


@pytest.mark.parametrize("ask", ["get_home_position", "request_message"])
def test_home_position_answered_in_the_local_frame(ask):
    link = Link()
    request = (command_frame(link.ground_codec, d.MAV_CMD_GET_HOME_POSITION) if ask == "get_home_position" else
               command_frame(link.ground_codec, d.MAV_CMD_REQUEST_MESSAGE, 0, (242.0,) + (0.0,) * 6))
    early = acks_for(link, request, 0.0)
    assert [a.result for a in early] == [Result.TEMPORARILY_REJECTED]  # no position heard yet
    link.endpoint.telemetry(0.0, snapshot(position_m=(3.0, 8.0, 0.1)))
    link.endpoint.telemetry(1.0, snapshot(position_m=(5.0, 9.0, 0.1)))  # home stays where it was first heard
    request = (command_frame(link.ground_codec, d.MAV_CMD_GET_HOME_POSITION) if ask == "get_home_position" else
               command_frame(link.ground_codec, d.MAV_CMD_REQUEST_MESSAGE, 0, (242.0,) + (0.0,) * 6))
    messages = link.ground_codec.decode(b"".join(link.to_robot(request, 2.0)))
    assert [(a.result) for a in of_type(messages, "COMMAND_ACK")] == [Result.ACCEPTED]
    assert of_type(messages, "STATUSTEXT") == []
    (home,) = of_type(messages, "HOME_POSITION")
    assert (home.x, home.y, home.z) == pytest.approx((8.0, 3.0, -0.1))  # NED of the slope frame
    assert (home.latitude, home.longitude) == (0, 0)


def test_same_statustext_at_most_once_per_window_and_counted():
    link = Link(RecordingSink({Command.RELEASE: CommandResult.denied("release only as part of a hop")}),
                statustext_repeat_s=10.0)

    def texts_at(now_s: float) -> list[str]:
        frame = command_frame(link.ground_codec, Command.RELEASE)
        return joined_texts(link.ground_codec.decode(b"".join(link.to_robot(frame, now_s))))

    assert len(texts_at(0.0)) == 1
    assert texts_at(2.0) == [] and texts_at(9.9) == []  # each still ACKed, the text not repeated
    assert link.endpoint.counters()["statustexts_suppressed"] == 2
    assert len(texts_at(10.0)) == 1
    assert link.endpoint.commands_rejected == 4


def test_set_mode_goes_to_the_sink_as_do_set_mode_and_is_acked():
    link = Link(RecordingSink({d.MAV_CMD_DO_SET_MODE: CommandResult.denied("mode HOP needs a target")}))
    frame = link.ground_codec.encode(d.MAVLink_set_mode_message(ROBOT[0], 1, int(CustomMode.HOP)))
    messages = link.ground_codec.decode(b"".join(link.to_robot(frame, 0.0)))
    (ack,) = of_type(messages, "COMMAND_ACK")
    assert (ack.command, ack.result) == (d.MAVLINK_MSG_ID_SET_MODE, Result.DENIED)  # as ArduPilot answers
    assert "needs a target" in joined_texts(messages)[0]
    ((command_id, params, _),) = link.sink.calls
    assert command_id == d.MAV_CMD_DO_SET_MODE and params[:2] == (1.0, float(CustomMode.HOP))
    unsigned = MavlinkCodec(*GROUND).encode(d.MAVLink_set_mode_message(ROBOT[0], 1, int(CustomMode.HOLD)))
    assert link.to_robot(unsigned, 1.0) == [] and len(link.sink.calls) == 1  # SET_MODE must be signed


def test_events_sent_once_and_long_text_chunked():
    link = Link(rates={MessageId.HEARTBEAT: 1.0})
    long_text = "slip detected on robot 2; load shifted to robots 1 and 3; holding until the grip recovers"
    frames = link.endpoint.telemetry(0.0, snapshot(events=(StatusEvent(Severity.CRITICAL, long_text),)))
    texts = of_type(link.ground_codec.decode(b"".join(frames)), "STATUSTEXT")
    assert len(texts) == 2 and texts[0].id == texts[1].id != 0 and [t.chunk_seq for t in texts] == [0, 1]
    assert texts[0].text + texts[1].text == long_text and texts[0].severity == Severity.CRITICAL
    assert (
        of_type(link.ground_codec.decode(b"".join(link.endpoint.telemetry(0.5, snapshot()))), "STATUSTEXT")
        == []
    )


# ---------------------------------------------------------------------------------------------------------
# parameters


def test_params_list_read_and_set_with_range_checks():
    link = Link()
    link.to_ground(link.to_robot(link.client.request_parameters(), 0.0), 0.0)
    assert link.client.params == pytest.approx(
        {"GRIP_FORCE_N": 40.0, "HOP_RETRIES": 3, "TETHER_MAX_M": 12.5, "ROBOT_INDEX": 0}
    )
    assert link.client.param_count == 4 and link.client.param_types["HOP_RETRIES"] == ParamType.UINT8
    link.client.params.clear()
    link.to_ground(link.to_robot(link.client.request_parameter("TETHER_MAX_M"), 0.0), 0.0)
    assert link.client.params == {"TETHER_MAX_M": 12.5}

    replies = link.to_robot(link.client.set_parameter("GRIP_FORCE_N", 55.5, ParamType.REAL32), 1.0)
    link.to_ground(replies, 1.0)
    assert link.endpoint.params.get("GRIP_FORCE_N") == 55.5 and link.client.params["GRIP_FORCE_N"] == 55.5

    for name, value, kind in [
        ("GRIP_FORCE_N", 500.0, ParamType.REAL32),  # above max
        ("HOP_RETRIES", 2.5, ParamType.UINT8),  # not an integer
        ("HOP_RETRIES", 4.5, ParamType.REAL32),  # REAL32 is taken for an integer parameter, but whole only
        ("TETHER_MAX_M", 3, ParamType.INT32),  # wrong type: a REAL32 parameter takes REAL32 only
        ("ROBOT_INDEX", -6, ParamType.INT32),  # below min
        ("TETHER_MAX_M", float("nan"), ParamType.REAL32),
    ]:
        before = link.endpoint.params.get(name)
        messages = link.ground_codec.decode(
            b"".join(link.to_robot(link.client.set_parameter(name, value, kind), 2.0))
        )
        (value_message,) = of_type(messages, "PARAM_VALUE")
        assert value_message.param_id == name and value_message.param_value == before
        assert link.endpoint.params.get(name) == before
        (text,) = joined_texts(messages)
        assert name in text and "refused" in text
    assert link.endpoint.params_rejected == 6
    unknown = link.ground_codec.decode(b"".join(link.to_robot(link.client.set_parameter("NOPE", 1, 9), 3.0)))
    assert [m.get_type() for m in unknown] == ["STATUSTEXT"]


def test_integer_parameters_take_real32_c_cast_and_bytewise_sets():
    import struct

    link = Link()
    # MAVProxy sends every set as REAL32 with the number itself (C-cast): an integer parameter takes it.
    (value,) = of_type(link.ground_codec.decode(b"".join(
        link.to_robot(link.client.set_parameter("HOP_RETRIES", 7, ParamType.REAL32), 0.0))), "PARAM_VALUE")
    assert (value.param_value, value.param_type) == (7.0, ParamType.UINT8)
    assert link.endpoint.params.get("HOP_RETRIES") == 7
    # Byte-wise (PX4 style, the integer's bytes in the float) with the parameter's own type is read too.
    for name, kind, number, pattern in [("HOP_RETRIES", ParamType.UINT8, 9, ">xxxB"),
                                        ("ROBOT_INDEX", ParamType.INT32, -4, ">i"),
                                        ("ROBOT_INDEX", ParamType.INT32, 42, ">i")]:
        (encoded,) = struct.unpack(">f", struct.pack(pattern, number))
        assert not float(encoded).is_integer()  # never a whole number: never taken for a C-cast value
        link.to_robot(link.client.set_parameter(name, encoded, kind), 1.0)
        assert link.endpoint.params.get(name) == number
    # The robot declares the encoding it sends and honours: C-cast.
    version = link.ground_codec.decode(b"".join(link.to_robot(
        command_frame(link.ground_codec, d.MAV_CMD_REQUEST_MESSAGE, 0, (148.0,) + (0.0,) * 6), 2.0)))
    (autopilot,) = of_type(version, "AUTOPILOT_VERSION")
    assert autopilot.capabilities & d.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert not autopilot.capabilities & d.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def test_parameter_specs_are_checked():
    with pytest.raises(ParameterError):
        ParameterSpec("A_NAME_LONGER_THAN_16", ParamType.REAL32, 0, 0, 1)
    with pytest.raises(ParameterError):
        ParameterSpec("X", ParamType.UINT8, 300, 0, 300)
    with pytest.raises(ParameterError):
        ParameterSpec("X", ParamType.REAL32, 2, 0, 1)
    with pytest.raises(ParameterError):
        ParameterTable([ParameterSpec("X", 9, 0, 0, 1), ParameterSpec("X", 9, 0, 0, 1)])


# ---------------------------------------------------------------------------------------------------------
# missions


def flat(points) -> list[float]:
    return [value for point in points for value in (point.x, point.y)]


def run_until_quiet(link: Link, first: list[bytes], start_s: float, drop=lambda frame: False, max_steps=200):
    """Shuttle frames both ways, calling both sides' timers, until nothing moves; `drop` loses frames."""
    to_robot, now = list(first), start_s
    for _ in range(max_steps):
        to_ground = []
        for frame in to_robot:
            if not drop(frame):
                to_ground += link.to_robot(frame, now)
        to_robot = []
        for frame in to_ground:
            to_robot += link.client.handle(frame, now)[1]
        if not to_robot:
            now += 0.5
            to_ground = link.endpoint.telemetry(now, snapshot())
            for frame in to_ground:
                to_robot += link.client.handle(frame, now)[1]
            to_robot += link.client.poll(now)
        if link.client.upload and link.client.upload.state is not UploadState.SENDING and not to_robot:
            return now
    return now


def test_mission_upload_round_trip_and_empty_mission():
    link = Link(rates={MessageId.HEARTBEAT: 1.0})
    link.to_ground(link.to_robot(link.client.request_mission_count(), 0.0), 0.0)
    assert link.client.mission_count == 0  # nothing loaded yet
    plan = [HopPoint(3.0, 2.0 + 0.8 * i) for i in range(8)] + [HopPoint(3.1, 8.4)]
    run_until_quiet(link, [link.client.upload_mission(plan, 1.0)], 1.0)
    assert link.client.upload.state is UploadState.ACCEPTED
    assert link.endpoint.mission_generation == 1
    assert flat(link.endpoint.mission) == pytest.approx(flat(plan))
    link.to_ground(link.to_robot(link.client.request_mission_count(), 30.0), 30.0)
    assert link.client.mission_count == len(plan)
    item_request = link.ground_codec.encode(d.MAVLink_mission_request_int_message(1, 1, 8, 0))
    (item,) = link.ground_codec.decode(b"".join(link.to_robot(item_request, 31.0)))
    assert (item.command, item.frame, item.x, item.y) == (
        Command.HOP_TO,
        1,
        84_000,
        31_000,
    )  # north = slope y
    # uploading an empty plan clears it
    run_until_quiet(link, [link.client.upload_mission([], 40.0)], 40.0)
    assert link.endpoint.mission == () and link.client.upload.state is UploadState.ACCEPTED


def test_mission_upload_survives_lost_frames():
    link = Link(rates={MessageId.HEARTBEAT: 1.0})
    plan = [HopPoint(float(i), float(i) / 2) for i in range(5)]
    lost = {"n": 0}

    def drop_every_third(frame: bytes) -> bool:
        lost["n"] += 1
        return lost["n"] % 3 == 0

    run_until_quiet(link, [link.client.upload_mission(plan, 0.0)], 0.0, drop=drop_every_third)
    assert link.client.upload.state is UploadState.ACCEPTED
    assert flat(link.endpoint.mission) == pytest.approx(flat(plan))


def test_robot_cancels_upload_when_ground_goes_silent():
    link = Link(rates={MessageId.HEARTBEAT: 1.0})
    link.to_robot(link.client.upload_mission([HopPoint(1, 1), HopPoint(2, 2)], 0.0), 0.0)
    assert link.endpoint.mission_upload_active
    cancelled = []
    for step in range(1, 40):
        frames = link.endpoint.telemetry(step * 0.5, snapshot())
        cancelled += [m for m in of_type(link.ground_codec.decode(b"".join(frames)), "MISSION_ACK")]
    assert [m.type for m in cancelled] == [d.MAV_MISSION_OPERATION_CANCELLED]
    assert not link.endpoint.mission_upload_active and link.endpoint.mission == ()


def test_mission_item_with_wrong_command_rejected():
    link = Link()
    link.to_robot(link.ground_codec.encode(d.MAVLink_mission_count_message(1, 1, 1, 0)), 0.0)
    bad = d.MAVLink_mission_item_int_message(1, 1, 0, 1, 16, 0, 1, 0, 0, 0, 0, 10, 10, 0.0, 0)
    (ack,) = of_type(
        link.ground_codec.decode(b"".join(link.to_robot(link.ground_codec.encode(bad), 0.1))), "MISSION_ACK"
    )
    assert ack.type == d.MAV_MISSION_UNSUPPORTED and link.endpoint.mission == ()


# ---------------------------------------------------------------------------------------------------------
# robustness: at least 100,000 hostile inputs, counted and dropped, never raising


def valid_frames(codec: MavlinkCodec, count: int, rng: random.Random) -> list[bytes]:
    makers = [
        lambda: d.MAVLink_grip_state_message(
            rng.randrange(1 << 32), rng.random() * 90, rng.random() * 40, 0.5, 1
        ),
        lambda: d.MAVLink_payload_estimate_message(rng.randrange(1 << 20), 1.0, 2.0, 0.1, [0.1, 0.2, 0.3]),
        lambda: d.MAVLink_command_long_message(1, 1, rng.choice(list(Command)), 0, 1, 2, 3, 4, 5, 6, 7),
        lambda: d.MAVLink_statustext_message(4, b"x" * rng.randrange(1, 50), 0, 0),
        lambda: d.MAVLink_param_set_message(1, 1, b"GRIP_FORCE_N", 10.0, 9),
    ]
    return [codec.encode(rng.choice(makers)()) for _ in range(count)]


def with_unknown_id(frame: bytes, msg_id: int) -> bytes:
    out = bytearray(frame)
    out[7:10] = msg_id.to_bytes(3, "little")
    return bytes(out)


def test_fuzz_hundred_thousand_hostile_inputs():
    rng = random.Random(20261212)
    keyed = MavlinkCodec(*ROBOT, KEY, False, T0)
    plain = MavlinkCodec(*ROBOT)
    sender = MavlinkCodec(*GROUND, KEY, True, T0)
    frames = valid_frames(sender, 400, rng)
    unknown_ids = [i for i in (42999, 12345, 0xFFFFFF, 60999) if i not in d.mavlink_map]
    inputs = 0

    # 1. random bytes, with and without STX bytes sprinkled in
    for _ in range(40_000):
        blob = bytearray(rng.randbytes(rng.randrange(0, 120)))
        for _ in range(rng.randrange(0, 3)):
            if blob:
                blob[rng.randrange(len(blob))] = 0xFD
        assert keyed.decode(blob) == []
        inputs += 1
    # 2. truncated valid frames
    for _ in range(20_000):
        frame = rng.choice(frames)
        assert keyed.decode(frame[: rng.randrange(0, len(frame))]) == []
        inputs += 1
    # 3. any single bit flipped anywhere in a signed frame: CRC or signature catches it
    crc_before = keyed.dropped[BAD_CRC]
    for _ in range(20_000):
        frame = bytearray(rng.choice(frames))
        frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
        assert keyed.decode(frame) == []
        inputs += 1
    # 4. flipped CRC bytes specifically
    for _ in range(10_000):
        frame = bytearray(rng.choice(frames))
        crc_at = 10 + frame[1] + rng.randrange(2)
        frame[crc_at] ^= rng.randrange(1, 256)
        assert plain.decode(frame) == []
        inputs += 1
    assert keyed.dropped[BAD_CRC] > crc_before and plain.dropped[BAD_CRC] == 10_000
    # 5. unknown message ids
    unknown_before = plain.dropped[UNKNOWN_MESSAGE_ID]
    for _ in range(10_000):
        assert plain.decode(with_unknown_id(rng.choice(frames), rng.choice(unknown_ids))) == []
        inputs += 1
    assert plain.dropped[UNKNOWN_MESSAGE_ID] - unknown_before >= 10_000
    # 6. junk around valid frames in one sample: the valid ones still come through (resync). Unsigned
    # frames: a receiver without a key cannot tell a cut signature from a whole one.
    frames = valid_frames(MavlinkCodec(*GROUND), 400, rng)
    for _ in range(5_000):
        good = rng.sample(frames, 2)
        junk = rng.randbytes(rng.randrange(0, 30)).replace(b"\xfd", b"\x00")
        broken = rng.choice(frames)[:-3]
        sample = junk + good[0] + broken + good[1] + junk
        decoded = plain.decode(sample)
        assert [m.get_msgbuf() for m in decoded] == [bytearray(good[0]), bytearray(good[1])]
        inputs += 1
    # 7. the whole stack: hostile samples straight into an endpoint never raise
    link = Link()
    for _ in range(2_000):
        frame = bytearray(rng.choice(frames))
        frame[rng.randrange(len(frame))] ^= 0xFF
        assert link.to_robot(bytes(frame), 0.0) == []
        inputs += 1
    assert link.sink.calls == []
    assert inputs >= 100_000
    # a frame cut at the end of one sample does not eat the next sample's first frame
    fresh = valid_frames(sender, 2, rng)
    assert keyed.decode(fresh[0][:9]) == []
    assert len(keyed.decode(fresh[1])) == 1


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=400))
def test_property_endpoint_never_raises_on_arbitrary_bytes(blob):
    link = _shared_link()
    before = link.endpoint.codec.dropped_total
    assert link.to_robot(blob, 0.0) == []
    assert link.sink.calls == []
    assert (link.endpoint.codec.dropped_total > before) == bool(blob)


_LINK: list[Link] = []


def _shared_link() -> Link:
    if not _LINK:
        _LINK.append(Link())
    return _LINK[0]
