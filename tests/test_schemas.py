"""Every recorded message against its own channel's schema (issue 17): MAVLink types with array fields, NaN
parameters, the signature verdicts the recorder adds, and every message of a real SIL run."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time
from pathlib import Path

import jsonschema
import pytest
from conftest import PROFILES, PYTHON, wait_for
from mcap.reader import make_reader

from craterhaul.mavlink.codec import MavlinkCodec, SigningKey, signing_timestamp
from craterhaul.mavlink.dialect import load_dialect
from ground.recorder import NOT_GIVEN, Recorder, mavlink_schema

KEY = SigningKey(bytes(range(32)))
OTHER_KEY = SigningKey(bytes(range(1, 33)))
DIALECT = load_dialect()
WITH_ARRAYS = sorted((cls for cls in DIALECT.mavlink_map.values() if any(cls.array_lengths)),
                     key=lambda cls: cls.msgname)
_INT_LIMITS = {"int8_t": 127, "uint8_t": 255, "int16_t": -32768, "uint16_t": 65535, "int32_t": -2**31,
               "uint32_t": 2**32 - 1, "int64_t": -2**63, "uint64_t": 2**64 - 1}


def _extreme(cls: type) -> object:
    """A message of a type with every field at an edge: full arrays, NaN floats, integers at their limits."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    values = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        length = lengths[name]
        if kind == "char":
            values.append(b"Z" * max(length, 1))
            continue
        scalar = math.nan if kind in ("float", "double") else _INT_LIMITS[kind]
        values.append([scalar] * length if length else scalar)
    return cls(*values)


def _messages(path: Path) -> list[tuple[str, dict, dict]]:
    """(topic, schema, message) for every message, read by mcap's default (seeking, indexed) reader."""
    out = []
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            out.append((channel.topic, json.loads(schema.data), json.loads(message.data)))
    return out


def _invalid(messages: list[tuple[str, dict, dict]]) -> list[str]:
    validators: dict[str, jsonschema.protocols.Validator] = {}
    problems = []
    for topic, schema, message in messages:
        validator = validators.get(topic)
        if validator is None:
            validator = validators[topic] = jsonschema.validators.validator_for(schema)(schema)
        problems += [f"{topic}: {error.message[:160]}" for error in validator.iter_errors(message)]
    return problems


def test_the_array_types_of_the_issue_are_among_those_checked():
    names = {cls.msgname for cls in WITH_ARRAYS}
    assert {"PARAM_VALUE", "PARAM_SET", "AUTOPILOT_VERSION", "PARAM_REQUEST_READ", "SETUP_SIGNING"} <= names


def test_the_schema_pairs_each_field_with_its_own_type_and_length():
    schema = mavlink_schema(DIALECT.MAVLink_autopilot_version_message)
    properties = schema["properties"]
    assert properties["uid2"] == {"type": "array", "minItems": 18, "maxItems": 18,
                                  "items": {"type": "integer", "minimum": 0, "maximum": 255}}
    assert properties["capabilities"]["maximum"] == 2**64 - 1 and properties["vendor_id"]["maximum"] == 65535
    param_value = mavlink_schema(DIALECT.MAVLink_param_value_message)["properties"]
    assert param_value["param_id"] == {"type": "string"}
    assert param_value["param_value"]["type"] == ["number", "null"]
    assert param_value["param_count"]["type"] == "integer"


def test_every_dialect_message_with_array_fields_validates_against_its_recorded_schema(tmp_path):
    sender = MavlinkCodec(7, 1, KEY, sign_outgoing=True, initial_timestamp=signing_timestamp(time.time()))
    recorder = Recorder(tmp_path / "r.mcap", "craterhaul/m", MavlinkCodec(255, 190), scene_rate_hz=0,
                        signing_key=KEY)
    for cls in WITH_ARRAYS:
        recorder.record("craterhaul/m/mavlink/up/0", sender.encode(_extreme(cls)))
    recorder.close()
    messages = _messages(tmp_path / "r.mcap")
    assert {topic.split("/")[-1] for topic, _, _ in messages} == {cls.msgname for cls in WITH_ARRAYS}
    assert _invalid(messages) == []
    by_type = {message["mavpackettype"]: message for _, _, message in messages}
    assert by_type["PARAM_VALUE"]["param_value"] is None  # NaN: null, which the schema allows
    assert by_type["AUTOPILOT_VERSION"]["uid2"] == [255] * 18
    assert all(message["signed"] and message["link_check"] == "valid" for message in by_type.values())


def test_the_schema_rejects_what_the_wire_cannot_carry():
    schema = mavlink_schema(DIALECT.MAVLink_param_value_message)
    good = {"mavpackettype": "PARAM_VALUE", "sysid": 1, "compid": 1, "signed": False, "link_check": "no_key",
            "param_id": "GRIP_N", "param_value": 1.5, "param_type": 9, "param_count": 3, "param_index": 0}
    jsonschema.validate(good, schema)
    for field, value in [("param_type", 256), ("param_value", "1.5"), ("param_id", ["G"]), ("link_check", "ok"),
                         ("param_extra", 1)]:
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**good, field: value}, schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({name: value for name, value in good.items() if name != "param_index"}, schema)


def _command(codec: MavlinkCodec) -> bytes:
    return codec.encode(DIALECT.MAVLink_command_long_message(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0))


@pytest.mark.parametrize("recorder_key, expected", [
    (KEY, ["valid", "replay", "bad_signature", "unsigned", "valid"]),
    (None, ["no_key"] * 5),
    (NOT_GIVEN, ["unchecked"] * 5),
])
def test_each_uplink_frame_is_marked_as_the_robots_would_judge_it(tmp_path, recorder_key, expected):
    now = signing_timestamp(time.time())
    good = MavlinkCodec(255, 190, KEY, sign_outgoing=True, initial_timestamp=now)
    forger = MavlinkCodec(255, 190, OTHER_KEY, sign_outgoing=True, initial_timestamp=now + 10**6)
    first = _command(good)
    frames = [first, first, _command(forger), _command(MavlinkCodec(255, 190)), _command(good)]
    arguments = {} if recorder_key is NOT_GIVEN else {"signing_key": recorder_key}
    recorder = Recorder(tmp_path / "r.mcap", "craterhaul/m", MavlinkCodec(255, 190), scene_rate_hz=0, **arguments)
    for frame in frames:
        recorder.record("craterhaul/m/mavlink/up/0", frame)
    # Another link keeps its own streams: the same frame on robot 1's uplink is new there, not a replay.
    recorder.record("craterhaul/m/mavlink/up/1", first)
    recorder.close()
    messages = _messages(tmp_path / "r.mcap")
    assert _invalid(messages) == []
    verdicts = [message["link_check"] for topic, _, message in messages if topic.startswith("mavlink/up/0/")]
    assert verdicts == expected
    assert [m["signed"] for t, _, m in messages if t.startswith("mavlink/up/0/")] == [True, True, True, False, True]
    (other,) = [message for topic, _, message in messages if topic.startswith("mavlink/up/1/")]
    assert other["link_check"] == expected[0]


def test_raw_payloads_and_the_grounds_own_values_are_valid_json_under_their_schemas(tmp_path):
    recorder = Recorder(tmp_path / "r.mcap", "craterhaul/m", None, scene_rate_hz=0)
    for payload in (b"[1]", b"{not json", b'{"a": 1}', b"\x00\xff"):
        recorder.record("craterhaul/m/somewhere/else", payload)
    recorder.record_json("ground/summary", "summary", {"type": "object"}, {"goal_error_m": math.nan, 3: "x"})
    recorder.close()
    messages = _messages(tmp_path / "r.mcap")
    assert _invalid(messages) == []
    raw = [message for topic, _, message in messages if topic == "somewhere/else"]
    assert raw == [{"hex": b"[1]".hex()}, {"hex": b"{not json".hex()}, {"a": 1}, {"hex": "00ff"}]
    (summary,) = [message for topic, _, message in messages if topic == "ground/summary"]
    assert summary == {"goal_error_m": None, "3": "x"}


@pytest.mark.slow
def test_every_message_of_a_sil_run_validates_against_its_channels_schema(tmp_path):
    """A real SIL with an operator asking for parameters (PARAM_VALUE: a char array and a float) and
    commanding every robot, then every message of run.mcap against its channel's schema. In real time, stopped
    (SIGINT) once the operator is done: as fast as it goes, a time limit either ended the run before the
    console had found the robots (40 s of sim on a fast machine) or ran on long after (150 s)."""
    out = tmp_path / "sil"
    sil = subprocess.Popen([*PYTHON, "sil", str(PROFILES / "climb_up_15deg.toml"), "--out", str(out), "--quiet",
                            "--realtime"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    try:
        wait_for(lambda: (out / "bus.json").exists() or sil.poll() is not None, "bus.json", 120)
        deadline = time.monotonic() + 120
        gcs = [*PYTHON, "gcs", "--from", str(out)]
        while True:  # bus.json comes before the robots are up: ask again until robot 0 answers
            params = subprocess.run([*gcs, "params", "0"], capture_output=True, text=True, timeout=120)
            if params.returncode == 0 or sil.poll() is not None or time.monotonic() > deadline:
                break
        hold = subprocess.run([*gcs, "cmd", "all", "hold"], capture_output=True, text=True, timeout=120)
        running = sil.poll() is None
        if running:
            sil.send_signal(signal.SIGINT)
        output, _ = sil.communicate(timeout=120)
    finally:
        if sil.poll() is None:
            sil.kill()
            sil.wait()
    assert running, output.decode(errors="replace")  # still on when the operator was done
    assert params.returncode == 0, params.stdout + params.stderr
    assert hold.returncode == 0, hold.stdout + hold.stderr
    messages = _messages(out / "run.mcap")
    topics = {topic for topic, _, _ in messages}
    assert {"truth", "sensor/0", "command/0", "foxglove/scene", "foxglove/tf", "ground/summary",
            "mavlink/down/0/HEARTBEAT", "mavlink/down/0/PARAM_VALUE", "mavlink/up/0/COMMAND_LONG",
            "mavlink/down/1/COMMAND_ACK"} <= topics, output.decode(errors="replace")
    # Every kind of message was there (the topics above) and every one valid; how many there were depends on
    # how fast the machine ran the real-time mission while the operator worked (896 under two CPU hogs).
    assert _invalid(messages) == []
