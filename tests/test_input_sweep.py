"""Input nobody meant, through the offline commands (helper-28's sweep): a log of another tool or with messages
of the wrong shape, a --repair that cannot be written, a campaign into an earlier run's folder, a flag named as
itself. Each is one line and exit 2 (or the review's exit 3 for a part not read), never a traceback, and an
earlier run's files are never mixed with a new one's."""

from __future__ import annotations

import contextlib
import errno
import json
import shutil
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from craterhaul.app.cli import main
from ground.review import review_log
from ground.review_synthetic import write_log

ROOT = Path(__file__).resolve().parents[1]


def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as stop:
        code = stop.code
    out, err = capsys.readouterr()
    return code, out, err


def _one_line(err: str) -> bool:
    return len(err.strip().splitlines()) == 1 and "Traceback" not in err


def _messages(path: Path) -> list[tuple[str, str, str, bytes, str, int, bytes]]:
    with open(path, "rb") as stream:
        return [(channel.topic, schema.name if schema else "", schema.encoding if schema else "",
                 schema.data if schema else b"", channel.message_encoding, message.log_time, message.data)
                for schema, channel, message in make_reader(stream).iter_messages()]


def _rewrite(source: Path, target: Path, change, extra: list[tuple[str, bytes]] = ()) -> None:
    """`source` copied to `target`, each message's payload through `change(topic, index on its topic, data)`,
    then `extra` (topic, payload) messages at the end."""
    seen: dict[str, int] = {}
    with open(target, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        schemas: dict[tuple[str, str], int] = {}
        channels: dict[str, int] = {}

        def channel_of(topic: str, name: str = "x", encoding: str = "jsonschema", data: bytes = b"{}",
                       message_encoding: str = "json") -> int:
            if (name, encoding) not in schemas:
                schemas[(name, encoding)] = writer.register_schema(name=name, encoding=encoding, data=data)
            if topic not in channels:
                channels[topic] = writer.register_channel(topic=topic, message_encoding=message_encoding,
                                                          schema_id=schemas[(name, encoding)])
            return channels[topic]

        last = 0
        for topic, name, encoding, schema, message_encoding, log_time, data in _messages(source):
            index = seen[topic] = seen.get(topic, -1) + 1
            writer.add_message(channel_id=channel_of(topic, name, encoding, schema, message_encoding),
                               log_time=log_time, publish_time=log_time, data=change(topic, index, data))
            last = log_time
        for k, (topic, data) in enumerate(extra):
            writer.add_message(channel_id=channel_of(topic), log_time=last + k + 1, publish_time=last + k + 1,
                               data=data)
        writer.finish()


def _with_field(data: bytes, path: tuple, value) -> bytes:
    document = json.loads(data)
    target = document
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return json.dumps(document).encode()


# Messages of the wrong shape: (topic, which one on it, the field path, the value). Each crashed the review
# (the pass, the summary or the figures) with a traceback before, or left a truth sample half kept.
MALFORMED = {
    "truth hold a number": ("truth", 30, ("hold",), 1.5),
    "truth time a string": ("truth", 30, ("time_s",), "x"),
    "truth positions ragged": ("truth", 30, ("robot_positions", 1), [1.0, 2.0]),
    "truth tensions text": ("truth", 30, ("tensions_n", 0), "a"),
    "truth tensions short": ("truth", 30, ("grip_loads_n",), [1.0]),
    "command frame a string": ("command/1", 30, ("command", "frame"), "x"),
    "command frame null": ("command/1", 30, ("command", "frame"), None),
    "command grip state a table": ("command/1", 30, ("status", "grip_state"), {"a": 1}),
    "command time a list": ("command/1", 30, ("status", "time_s"), [1, 2]),
    "command events not pairs": ("command/1", 30, ("events",), [[1, 2, 3]]),
    "command hops a float": ("command/1", 30, ("status", "hops_done"), 1.8e19),
    "sensor frame a string": ("sensor/1", 30, ("sensors", "frame"), "x"),
}


def _malformed_log(tmp_path: Path, topic: str, which: int, field: tuple, value) -> Path:
    clean, broken = tmp_path / "clean.mcap", tmp_path / "broken.mcap"
    write_log(clean, 200)
    _rewrite(clean, broken, lambda t, i, data: _with_field(data, field, value) if (t, i) == (topic, which) else data)
    return broken


@pytest.mark.parametrize("case", list(MALFORMED))
def test_a_message_of_the_wrong_shape_is_counted_and_skipped_whole(case, tmp_path, capsys):
    topic, which, field, value = MALFORMED[case]
    log = _malformed_log(tmp_path, topic, which, field, value)
    review = review_log(log)
    assert review.parse_errors == 1, review.first_parse_error
    assert review.first_parse_error.startswith(topic)
    # Nothing of it kept: every truth series is one sample per truth message read.
    series = [review.truth_times, review.truth_hold, review.truth_tensions, review.truth_loads,
              review.truth_capacities, review.truth_positions, review.truth_payload]
    assert len({len(s) for s in series}) == 1
    assert len(review.truth_times) == 200 - (topic == "truth")
    track = review.robots[1]
    assert len(track.frames) == len(track.states) == len(track.modes) == len(track.times) == len(track.positions)
    figures = case in ("command grip state a table", "truth positions ragged")  # the figures once they crashed
    code, out, err = _run(["review", str(log), "--out", str(tmp_path / "review")] + ([] if figures else ["--no-plots"]),
                          capsys)
    # Held in what was read, but a message was not read: 3, as for a damaged part (its frame counter not judged).
    assert code == 3 and "Traceback" not in err and "unparsable messages" in out
    assert (tmp_path / "review" / "review.json").is_file()
    assert (tmp_path / "review" / "grip_timeline.png").is_file() == figures


@pytest.mark.parametrize("topic, payload", [
    ("lockstep/event", b'"outage"'), ("lockstep/event", b'{"event": "outage", "robot": "x", "frame": 1, '
                                                         b'"time_s": 1.0}'),
    ("ground/summary", b"[1, 2]"), ("ground/event", b"[]"), ("control", b"7"),
    ("mavlink/up/0/COMMAND_LONG", b'{"target_system": 1, "command": "x"}'),
    ("mavlink/down/0/COMMAND_ACK", b'{"command": [1], "result": 0}'),
    ("mavlink/down/0/STATUSTEXT", b'{"severity": "bad"}'),
])
def test_a_ground_or_mavlink_message_of_the_wrong_shape_is_counted(topic, payload, tmp_path, capsys):
    clean, broken = tmp_path / "clean.mcap", tmp_path / "broken.mcap"
    write_log(clean, 100)
    _rewrite(clean, broken, lambda t, i, data: data, extra=[(topic, payload)])
    review = review_log(broken)
    assert review.parse_errors == 1 and review.first_parse_error.startswith(topic)
    code, out, err = _run(["review", str(broken)], capsys)
    assert code == 3 and "Traceback" not in err


@pytest.mark.parametrize("topic", ["command/99999999999999", "sensor/\u00b2", "command/\u0663",
                                   "mavlink/up/\u00b2/COMMAND_LONG"])
def test_a_topic_with_no_robot_index_is_only_counted(topic, tmp_path, capsys):
    clean, odd = tmp_path / "clean.mcap", tmp_path / "odd.mcap"
    write_log(clean, 100)
    release = json.dumps({"command": {"robot": 0, "frame": 5, "thrust": [0, 0, 0], "grip": "release"},
                          "status": {"robot": 0, "time_s": 0.1, "mode": "RELEASING", "grip_state": "RELEASED",
                                     "hops_done": 0, "position": [0, 0, 0], "position_sigma": [0, 0, 0],
                                     "failed_grips": 0}, "events": []}).encode()
    _rewrite(clean, odd, lambda t, i, data: data, extra=[(topic, release)])
    code, _, err = _run(["review", str(odd)], capsys)
    assert code == 0 and "Traceback" not in err


def _foreign_log(path: Path) -> None:
    """A log of another tool: its own channels and schemas, payloads that are not JSON."""
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="another tool")
        schema = writer.register_schema(name="geometry_msgs/Pose", encoding="ros2msg", data=b"float64 x")
        pose = writer.register_channel(topic="/pose", message_encoding="cdr", schema_id=schema)
        raw = writer.register_channel(topic="/raw", message_encoding="", schema_id=0)
        for i in range(50):
            writer.add_message(channel_id=pose, log_time=i * 10**7, publish_time=i * 10**7, data=b"\x00" * 8)
            writer.add_message(channel_id=raw, log_time=i * 10**7, publish_time=i * 10**7, data=b"\xff\xfe")
        writer.finish()


def test_a_log_of_another_tool_is_bad_input_not_every_invariant_held(tmp_path, capsys):
    log, out = tmp_path / "foreign.mcap", tmp_path / "review"
    _foreign_log(log)
    code, stdout, err = _run(["review", str(log), "--out", str(out)], capsys)
    assert code == 2 and stdout == "" and _one_line(err) and "another tool" in err
    assert not out.exists()
    code, stdout, err = _run(["review", str(log), "--channels"], capsys)  # what it holds can still be listed
    assert code == 0 and "/pose" in stdout and "/raw" in stdout


def test_a_log_of_only_garbage_on_the_grounds_channels_is_not_read_whole(tmp_path, capsys):
    clean, garbage = tmp_path / "clean.mcap", tmp_path / "garbage.mcap"
    write_log(clean, 60)
    _rewrite(clean, garbage, lambda t, i, data: b"not json" if t.startswith(("truth", "command")) else data)
    code, out, err = _run(["review", str(garbage)], capsys)
    assert code == 3 and "unparsable messages" in out and "Traceback" not in err


# -- review --repair ---------------------------------------------------------------------------------------

def test_repair_into_a_directory_it_cannot_write_is_one_line(tmp_path, capsys, monkeypatch):
    log = tmp_path / "run.mcap"
    write_log(log, 60)
    target = tmp_path / "copy.mcap"
    monkeypatch.setattr("ground.repair.os.access", lambda path, mode: Path(path) != tmp_path)  # as a non-root user
    code, out, err = _run(["review", str(log), "--repair", str(target)], capsys)
    assert code == 2 and _one_line(err) and "not writable" in err and not target.exists()


def test_a_repair_whose_write_fails_leaves_no_half_copy_and_the_old_one_whole(tmp_path, capsys, monkeypatch):
    log, target = tmp_path / "run.mcap", tmp_path / "copy.mcap"
    write_log(log, 60)
    target.write_bytes(b"the earlier copy")

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr("ground.repair._write_copy", full_disk)
    code, _, err = _run(["review", str(log), "--repair", str(target), "--overwrite"], capsys)
    assert code == 2 and _one_line(err) and "No space left" in err
    assert target.read_bytes() == b"the earlier copy" and sorted(p.name for p in tmp_path.iterdir()) == \
        ["copy.mcap", "run.mcap"]


def test_repair_to_an_empty_name_says_so(tmp_path, capsys):
    write_log(tmp_path / "run.mcap", 60)
    code, _, err = _run(["review", str(tmp_path / "run.mcap"), "--repair", ""], capsys)
    assert code == 2 and _one_line(err) and "--repair ''" in err


# -- campaign and optimize -----------------------------------------------------------------------------------

class _Stop(Exception):
    """Raised where the campaign's runs would begin: the test is about its --out, not the runs."""


def test_a_campaign_into_an_earlier_runs_folder_moves_that_run_aside(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"success": true}')
    (out / ".craterhaul-run.json").write_text(json.dumps({"command": "simulate", "pid": 0, "kept": []}))
    monkeypatch.setattr("craterhaul.app.cluster.dask_client", lambda *args: contextlib.nullcontext(None))
    monkeypatch.setattr("craterhaul.app.cluster.cluster_threads", lambda client: 1)

    def runs(*args, **kwargs):
        raise _Stop

    monkeypatch.setattr("craterhaul.app.campaign.run_campaign", runs)
    with pytest.raises(_Stop):
        main(["campaign", str(ROOT / "mission_profiles" / "climb_up_15deg.toml"), "--runs", "1", "--out", str(out),
              "--quiet"])
    err = capsys.readouterr().err
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("out.previous-")]
    assert len(aside) == 1 and (aside[0] / "summary.json").read_text() == '{"success": true}'
    assert f"moved it to {aside[0]}" in err
    assert not (out / "summary.json").exists()
    assert json.loads((out / ".craterhaul-run.json").read_text())["command"] == "campaign"


def test_a_campaign_into_a_folder_holding_a_campaign_is_still_refused_untouched(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "campaign.json").write_text("{}")
    code, _, err = _run(["campaign", str(ROOT / "mission_profiles" / "climb_up_15deg.toml"), "--runs", "1",
                         "--out", str(out)], capsys)
    assert code == 2 and _one_line(err) and "holds a campaign" in err
    assert sorted(p.name for p in out.iterdir()) == ["campaign.json"]


@pytest.mark.parametrize("out", ["", "file"])
def test_a_campaign_out_that_cannot_be_a_folder_is_refused_before_the_cluster(out, tmp_path, capsys, monkeypatch):
    def no_cluster(*args):
        raise AssertionError("the cluster was started")

    monkeypatch.setattr("craterhaul.app.cluster.dask_client", no_cluster)
    if out == "file":
        out = str(tmp_path / "a_file")
        Path(out).write_text("x")
    code, _, err = _run(["campaign", str(ROOT / "mission_profiles" / "climb_up_15deg.toml"), "--runs", "1",
                         "--out", out], capsys)
    assert code == 2 and _one_line(err) and "--out" in err


@pytest.mark.parametrize("seed", ["-1", "4294967296", "99999999999999999999999"])
def test_an_optimize_seed_out_of_range_is_named_as_the_flag(seed, tmp_path, capsys):
    code, _, err = _run(["optimize", str(ROOT / "mission_profiles" / "climb_up_15deg.toml"), "--out",
                         str(tmp_path / "out"), "--seed", seed], capsys)
    assert code == 2 and _one_line(err) and err.startswith("craterhaul optimize: --seed ")
    assert not (tmp_path / "out").exists()


def test_the_synthetic_log_is_still_complete_and_held(tmp_path, capsys):
    """The checks of each message's shape refuse none of what the ground writes."""
    write_log(tmp_path / "run.mcap", 300, command_every=40)
    review = review_log(tmp_path / "run.mcap")
    assert review.parse_errors == 0 and review.commands > 0
    code, _, _ = _run(["review", str(tmp_path / "run.mcap")], capsys)
    assert code == 0
    shutil.rmtree(tmp_path)


def test_a_profile_saved_with_a_byte_order_mark_loads_as_without(tmp_path):
    from craterhaul.profile import load_profile

    source = ROOT / "mission_profiles" / "climb_up_15deg.toml"
    marked = tmp_path / "marked.toml"
    marked.write_bytes(b"\xef\xbb\xbf" + source.read_bytes())  # Notepad's UTF-8: it was "not valid TOML", line 1
    assert load_profile(marked).mission == load_profile(source).mission


def test_a_bad_byte_after_a_byte_order_mark_is_named_where_the_user_sees_it(tmp_path):
    from craterhaul.profile import ProfileError, load_profile

    text = '[mission]\nname = "caf\xe9"\n'.encode("latin-1")  # Latin-1, not UTF-8: byte 0xe9 at column 12
    for prefix in (b"", b"\xef\xbb\xbf"):
        (tmp_path / "bad.toml").write_bytes(prefix + text)
        with pytest.raises(ProfileError, match="byte 0xe9 at line 2, column 12 is not UTF-8"):
            load_profile(tmp_path / "bad.toml")


@pytest.mark.parametrize("kind, refused", [("robot_killed", True), ("beacon_bias", True), ("model_mismatch", False)])
def test_a_fault_starting_after_the_time_limit_is_refused_as_never_acting(kind, refused, tmp_path, capsys):
    profile = tmp_path / "late.toml"
    profile.write_text(f'[[faults]]\nkind = "{kind}"\ntarget = 1\nstart_s = 950.0\n\n'
                       + (ROOT / "mission_profiles" / "climb_up_15deg.toml").read_text())  # time_limit_s = 900
    code, _, err = _run(["plan", str(profile), "--out", str(tmp_path / "out"), "--algorithm", "no such planner"],
                        capsys)
    assert code == 2 and _one_line(err)
    # model_mismatch holds from the start: not refused for its start, the run goes on to the next check.
    assert ("faults[0].start_s = 950.0: at or after mission.time_limit_s = 900.0" in err) == refused, err
    assert not (tmp_path / "out").exists()


def test_bytes_after_the_closing_magic_are_not_a_complete_log(tmp_path, capsys):
    """A whole log with 64 kB more behind it (a write appended, the rest of a longer file written over) read as
    `complete`, exit 0: every message is still read, but the file is not only the log (exit 3), and nothing is
    left unjudged for it (it follows the log's end)."""
    log = tmp_path / "run.mcap"
    write_log(log, 100, command_every=40)
    whole = review_log(log)
    with open(log, "ab") as stream:
        stream.write(b"\x00" * 65536)
    review = review_log(log)
    file = review.file_report()
    assert not file["complete"] and file["read_to_the_end"] and file["skipped"][0]["what"] == "trailing bytes"
    assert review.messages == whole.messages and review.invariant_report() == whole.invariant_report()
    code, out, err = _run(["review", str(log)], capsys)
    assert code == 3 and "bytes follow" not in err and "trailing bytes" in out


def test_an_unparsable_sensor_message_of_a_robot_not_in_the_team_adds_no_robot(tmp_path):
    clean, broken = tmp_path / "clean.mcap", tmp_path / "broken.mcap"
    write_log(clean, 100)
    _rewrite(clean, broken, lambda t, i, data: data, extra=[("sensor/7", b'{"frame": "not a number"}')])
    review = review_log(broken)
    assert review.parse_errors == 1
    assert sorted(review.robots) == sorted(review_log(clean).robots)  # robot 7 was made by the failed parse
