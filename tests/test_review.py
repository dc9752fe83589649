"""`craterhaul review`: a real SIL log, crafted logs that break each invariant, cut files, export, bad input."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import struct
from pathlib import Path

import orjson
import pytest
from conftest import profile_copy
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from craterhaul.app.cli import main
from craterhaul.messages import PlantTruth, encode
from ground.recorder import FRAME_TRANSFORM_SCHEMA, SCENE_UPDATE_SCHEMA, Recorder, SceneGeometry
from ground.review import review_log
from ground.review_export import flatten
from ground.review_synthetic import DT_S, write_log

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def sil_log(sil_runs) -> Path:
    """One short real SIL run (the climb down, stopped by a 25 s time limit) shared by the tests."""
    run = sil_runs.get("descent_25s", lambda directory: profile_copy(directory, "climb_down_15deg.toml",
                                                                      time_limit_s="25.0"), timeout=240)
    assert run.result.returncode in (0, 1), run.result.stdout + run.result.stderr  # 1: the time limit ends it
    return run.mcap


def _review(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(["review", *args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


# -- a real log -------------------------------------------------------------------------------------------


def _row(out: str, label: str) -> str:
    """The value column of the summary table's row `label`."""
    line = next(line for line in out.splitlines() if line.startswith(label))
    return line[len(label):].strip()


def test_review_of_a_real_sil_log(sil_log, tmp_path, capsys):
    code, out, _ = _review([str(sil_log), "--out", str(tmp_path)], capsys)
    report = json.loads((tmp_path / "review.json").read_text())
    assert code == 0, out
    assert all(i["held"] for i in report["invariants"].values()), report["invariants"]
    with open(sil_log, "rb") as stream:
        statistics = make_reader(stream).get_summary().statistics
    file = report["file"]
    assert file["complete"] and file["messages_read"] == statistics.message_count
    summary = report["summary"]
    assert summary["robots"] == 3 and sum(summary["hops"].values()) >= 2
    # The plant's last truths may come up to 2 s of sim time after the 25 s the ground judged the end at.
    assert 20.0 < summary["duration"]["sim_s"] <= 27.5 and summary["duration"]["wall_s"] > 0
    assert 0 < summary["lowest_grip_margin"]["n"] < 40.0  # capacity 40 N, and the spines carry load
    assert 0 < summary["highest_tether_tension"]["n"] < 30.0
    assert 0 <= summary["payload_theta_deg"]["mean"] <= summary["payload_theta_deg"]["max"] < 45
    assert summary["mission_result"] is not None and summary["mission_result"]["success"] is False
    for name in ("robot_heights", "tether_tensions", "grip_timeline", "payload_path", "estimator_error"):
        assert (tmp_path / f"{name}.png").stat().st_size > 5000, name
    assert "release_interlock" in out and "BROKEN" not in out
    # Two different wall times, each named: the log's span, and the ground's run as summary.json has it.
    ground = json.loads((sil_log.parent / "summary.json").read_text())["wall_time_s"]
    duration = summary["duration"]
    assert duration["ground_run_wall_s"] == pytest.approx(ground) and 0 < duration["wall_s"] < ground
    assert _row(out, "wall time, first to last message (s)") == f"{duration['wall_s']:.2f}"
    assert _row(out, "wall time, ground's whole run (s)").startswith(f"{ground:.2f} (summary.json wall_time_s")


def test_the_recorder_writes_foxglove_scenes_of_the_truth(sil_log):
    with open(sil_log, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        by_topic = {c.topic: c for c in summary.channels.values()}
        assert summary.schemas[by_topic["foxglove/scene"].schema_id].name == "foxglove.SceneUpdate"
        assert summary.schemas[by_topic["foxglove/tf"].schema_id].name == "foxglove.FrameTransform"
        assert {summary.schemas[by_topic[t].schema_id].encoding for t in ("foxglove/scene", "foxglove/tf")} \
            == {"jsonschema"}
        counts = summary.statistics.channel_message_counts
        truth, scenes = counts[by_topic["truth"].id], counts[by_topic["foxglove/scene"].id]
        assert abs(scenes - truth / 5) <= 3  # 50 Hz truth, 10 Hz of sim time
        assert counts[by_topic["foxglove/tf"].id] == 2 * scenes
        _, _, message = next(reader.iter_messages(topics=["foxglove/scene"]))
    scene = orjson.loads(message.data)
    ids = {entity["id"] for entity in scene["entities"]}
    assert ids == {"slope", "payload", "robot/0", "robot/1", "robot/2", "tethers"}
    tethers = next(e for e in scene["entities"] if e["id"] == "tethers")
    assert len(tethers["lines"][0]["points"]) == 6


def _truth(frame: int) -> bytes:
    return encode(PlantTruth(frame, frame * DT_S, [[3.5, 9.8, 0.0], [2.5, 9.8, 0.0]], [[0, 0, 0]] * 2,
                             [3.0, 8.0, 0.0], [0, 0, 0], 0.2, [True, frame % 50 > 10], [2.0, 2.5], [3.0, 0.0],
                             [40.0, 40.0]))


def _required_fields_present(value, schema) -> bool:
    """Every field the JSON schema requires is there, recursively."""
    if schema.get("type") == "object" and isinstance(value, dict):
        return all(k in value for k in schema.get("required", [])) and all(
            _required_fields_present(value[k], s) for k, s in schema["properties"].items() if k in value)
    if schema.get("type") == "array" and isinstance(value, list):
        return all(_required_fields_present(v, schema["items"]) for v in value)
    return True


def test_recorder_scene_rate_nodes_and_schema_conformance(tmp_path):
    geometry = SceneGeometry(nodes=((0.5, 0.866), (-0.5, 0.866)), slope_deg=20.0)
    recorder = Recorder(tmp_path / "r.mcap", "craterhaul/m", None, scene=geometry)
    for frame in range(100):  # 2 s of sim time at 50 Hz
        recorder.record("craterhaul/m/truth", _truth(frame), log_time_ns=10**18 + frame * 10**6)
    recorder.close()
    assert recorder.messages == 100 + 20 + 40 and recorder.scene_errors == 0
    with open(tmp_path / "r.mcap", "rb") as stream:
        messages = list(make_reader(stream).iter_messages())
    scenes = [orjson.loads(m.data) for _, c, m in messages if c.topic == "foxglove/scene"]
    transforms = [orjson.loads(m.data) for _, c, m in messages if c.topic == "foxglove/tf"]
    assert len(scenes) == 20 and len(transforms) == 40
    assert all(_required_fields_present(s, SCENE_UPDATE_SCHEMA) for s in scenes)
    assert all(_required_fields_present(t, FRAME_TRANSFORM_SCHEMA) for t in transforms)
    tethers = next(e for e in scenes[0]["entities"] if e["id"] == "tethers")["lines"][0]["points"]
    # Node 0 = (0.5, 0.866) turned by phi = 0.2 about the payload centre (3, 8).
    import math

    assert tethers[0]["x"] == pytest.approx(3 + 0.5 * math.cos(0.2) - 0.866 * math.sin(0.2))
    assert tethers[0]["y"] == pytest.approx(8 + 0.5 * math.sin(0.2) + 0.866 * math.cos(0.2))
    tilt = next(t for t in transforms if t["child_frame_id"] == "slope")["rotation"]
    assert tilt["x"] == pytest.approx(math.sin(math.radians(10.0)))
    robot = next(e for e in scenes[0]["entities"] if e["id"] == "robot/1")
    assert robot["spheres"][0]["color"]["a"] < 1.0  # frame 0: robot 1 released, drawn faded


# -- crafted logs ---------------------------------------------------------------------------------------

BREAKS = {
    # name: (write_log keywords, broken invariant, first break time (s), words the detail must hold)
    "two robots released": ({"double_release": [300, 301]}, "single_release", 300 * DT_S, "robots 0, 1"),
    "release while a peer slips": ({"overrides": {(299, 0): {"grip_state": "SLIPPING"}, (300, 1): {"grip": "release"}}},
                                   "release_interlock", 300 * DT_S, "robot 0 SLIPPING"),
    "a lagging robot's slip still counts": (
        {"lag": (0, 200), "overrides": {(299, 0): {"grip_state": "SLIPPING"}, (300, 1): {"grip": "release"}}},
        "release_interlock", 300 * DT_S, "robot 0 SLIPPING"),
    "command never answered": ({"commands": [(200, 1, 400, 0)]}, "command_acks", 200 * DT_S, "never got"),
    "ACK without a command": ({"acks": [(250, 2, 400, 0)]}, "command_acks", 250 * DT_S, "extra"),
    # An ACK far before a command (here 300 frames) answers nothing: both are reported.
    "ACK long before its command": ({"commands": [(500, 1, 400, 0)], "acks": [(200, 1, 400, 0)]},
                                    "command_acks", 200 * DT_S, "extra"),
    "two final ACKs for one command": ({"commands": [(200, 1, 400, 0)], "acks": [(202, 1, 400, 0), (203, 1, 400, 4)]},
                                       "command_acks", 203 * DT_S, "extra"),
    # Both an extra ACK (from system 3, at 202) and an unanswered command (to system 2, sent at 200).
    "ACK from the wrong robot": ({"commands": [(200, 1, 400, 0)], "acks": [(202, 2, 400, 0)]},
                                 "command_acks", 200 * DT_S, "to system 2"),
    "truth frame skipped": ({"skip_truth": [400]}, "frame_counters", 401 * DT_S, "truth frame 401 followed frame 399"),
    "sensor frame skipped": ({"skip_sensor": [(500, 2)]}, "frame_counters", 501 * DT_S, "robot 2 sensor frame 501"),
}


@pytest.mark.parametrize("case", list(BREAKS))
def test_a_crafted_log_breaks_exactly_the_invariant_it_was_made_to(case, tmp_path):
    keywords, broken, time_s, words = BREAKS[case]
    write_log(tmp_path / "log.mcap", 700, command_every=150, **keywords)
    report = review_log(tmp_path / "log.mcap").invariant_report()
    assert not report[broken]["held"]
    assert report[broken]["first_break_time_s"] == pytest.approx(time_s)
    assert words in report[broken]["detail"], report[broken]["detail"]
    assert all(i["held"] for name, i in report.items() if name != broken), report


HELD = {
    "nominal": {},
    # A broadcast (target 0) goes up every robot's link, and each robot answers it once on its own.
    "a broadcast answered by every robot": {
        "commands": [(200, robot, 400, 0) for robot in range(3)],
        "acks": [(202, robot, 400, 0) for robot in range(3)],
        "command_fields": {(200, robot): {"target_system": 0} for robot in range(3)}},
    # Forgeries the robots dropped (the recorder's link_check says so) expect no answer.
    "forged commands that no robot answered": {
        "commands": [(200, 0, 400, 0), (210, 1, 400, 0), (220, 2, 400, 0)],
        "command_fields": {(200, 0): {"link_check": "unsigned"}, (210, 1): {"link_check": "bad_signature"},
                           (220, 2): {"link_check": "replay"}}},
    # A command addressed to robot 2 that reached robot 0's link: robot 0 ignores it.
    "a command to another system on a link": {"commands": [(200, 0, 400, 0)],
                                              "command_fields": {(200, 0): {"target_system": 3}}},
    "a resend answered again": {"commands": [(200, 1, 400, 0), (201, 1, 400, 1)],
                                "acks": [(202, 1, 400, 0), (203, 1, 400, 0)]},
    "in progress, then final": {"commands": [(200, 1, 400, 0)], "acks": [(202, 1, 400, 5), (260, 1, 400, 0)]},
    # The recorder hears robot 0's release (frame 305) after robot 1's next frame, which shows robot 1
    # released: robot 0 could only know frame 304, where robot 1 was engaged.
    "samples out of order": {"late": [(305, 0)], "overrides": {(306, 1): {"grip_state": "RELEASED"}}},
    # The ground logs its own command from the bus after the robot's ACK, which came in on another link.
    "an ACK logged just before its command": {"commands": [(201, 1, 400, 0)], "acks": [(200, 1, 400, 0)]},
    # A starved recorder read robot 0's link two seconds behind the others': the order is the frames'.
    "one robot's samples 200 frames late": {"lag": (0, 200)},
    # As a real robot: RELEASING for 5 frames with its load cells still reading ENGAGED, the others gripped.
    "a releasing robot still reads ENGAGED": {"release_grip_lag": 5},
    # An operator hop off its turn, once robot 0 has landed (320) and before robot 1's turn (355).
    "an operator hop between two turns": {"release_grip_lag": 5, "operator_hops": [(1, 330)]},
}


@pytest.mark.parametrize("case", list(HELD))
def test_lawful_logs_hold_every_invariant(case, tmp_path):
    write_log(tmp_path / "log.mcap", 700, command_every=150, **HELD[case])
    review = review_log(tmp_path / "log.mcap")
    assert all(i["held"] for i in review.invariant_report().values()), review.invariant_report()
    commands = review.summary()["commands"]
    assert commands["unanswered"] == 0 and commands["sent"] >= 4


# The finding of issue 16: HOP_TOs to robots 1 and 2 while robot 0 releases (its grip still reading ENGAGED).
# Every peer's grip read ENGAGED in the frame before each release, so a check of grip states alone held.
OVERLAPS = {
    "operator hops during a release": ({"release_grip_lag": 5, "operator_hops": [(1, 307), (2, 308)]}, 307,
                                       "robot 1 commanded release at t = 6.140 s (frame 307) while robot 0 "
                                       "RELEASING (grip ENGAGED)", "robots 0, 1 released at once at t = 6.140 s"),
    "two releases in the same frame": ({"operator_hops": [(1, 305)]}, 305,
                                       "robot 0 commanded release at t = 6.100 s (frame 305) while robot 1 "
                                       "RELEASING in the same frame", "robots 0, 1 released at once at t = 6.100 s"),
}


@pytest.mark.parametrize("case", list(OVERLAPS))
def test_overlapping_releases_break_the_interlock_where_grip_states_alone_held(case, tmp_path):
    keywords, frame, interlock_words, truth_words = OVERLAPS[case]
    write_log(tmp_path / "log.mcap", 700, command_every=150, **keywords)
    review = review_log(tmp_path / "log.mcap")
    report = review.invariant_report()
    interlock, single = report["release_interlock"], report["single_release"]
    assert not interlock["held"] and interlock["first_break_time_s"] == pytest.approx(frame * DT_S)
    assert interlock["detail"] == interlock_words
    assert not single["held"] and single["first_break_time_s"] == pytest.approx(frame * DT_S)
    assert single["detail"].startswith(truth_words), single["detail"]
    assert report["command_acks"]["held"] and report["frame_counters"]["held"]
    releases = [(robot, f) for robot, _, f in review.release_commands if 300 <= f < 320]
    assert all(review.robots[other].grip_state_before(f) == "ENGAGED"
               for robot, f in releases for other in range(3) if other != robot)


def test_summary_figures_of_a_crafted_log(tmp_path):
    write_log(tmp_path / "log.mcap", 700, command_every=150,
              overrides={(420, 2): {"grip_state": "SLIPPING"}, (421, 2): {"grip_state": "SLIPPING"}})
    summary = review_log(tmp_path / "log.mcap").summary()
    assert summary["slips"] == {"0": 0, "1": 0, "2": 1}  # one slip, two ticks long
    assert summary["hops"] == {"0": 5, "1": 5, "2": 4}
    assert summary["lowest_grip_margin"]["n"] == pytest.approx(37.0)
    assert summary["highest_tether_tension"]["n"] == pytest.approx(2.4)
    assert summary["commands"]["final_acks"] == {"ACCEPTED": 5}
    assert summary["duration"]["sim_s"] == pytest.approx(699 * DT_S)
    assert summary["mission_result"] == {"success": True, "end": "complete", "goal_error_m": 0.01}


# -- cut and damaged files --------------------------------------------------------------------------------


def _non_seeking_count(path: Path) -> int:
    count = 0
    with open(path, "rb") as stream:
        try:
            for _ in NonSeekingReader(stream).iter_messages(log_time_order=False):
                count += 1
        except (EndOfFile, struct.error):  # a cut in the summary section ends mcap's reader with struct.error
            pass
    return count


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9, 0.999])
def test_a_cut_log_is_reviewed_up_to_where_it_ends(sil_log, tmp_path, fraction):
    data = sil_log.read_bytes()
    full = review_log(sil_log).file_report()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * fraction)])
    review = review_log(cut)
    file = review.file_report()
    assert not file["complete"] and file["lost"]
    assert 0 < file["messages_read"] < full["messages_read"] or fraction > 0.99
    assert file["messages_read"] >= _non_seeking_count(cut)  # at least what mcap's own reader gets
    assert 0 < file["readable_until_s"] <= full["readable_until_s"]
    # Messages are spread evenly in sim time: a cut at a fraction keeps about that fraction of the run.
    assert abs(file["readable_until_s"] / full["readable_until_s"] - fraction) < 0.15
    assert all(i["held"] for name, i in review.invariant_report().items() if name != "command_acks")


def test_the_cli_reports_a_cut_log_instead_of_failing(sil_log, tmp_path, capsys):
    data = sil_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    code, out, _ = _review([str(cut), "--out", str(tmp_path / "out")], capsys)
    assert code == 3 and "INCOMPLETE" in out and "lost:" in out  # 3: nothing broke in what could be read
    file = json.loads((tmp_path / "out" / "review.json").read_text())["file"]
    assert file["complete"] is False and file["readable_until_s"] > 0


def _chunk_offsets(data: bytes) -> list[int]:
    """Byte offsets of the top-level chunk records (opcode 0x06)."""
    offsets, offset = [], 8
    while offset + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, offset)
        if opcode == 0x06:
            offsets.append(offset)
        if opcode == 0x02:
            break
        offset += 9 + length
    return offsets


def _damage_chunk(data: bytes, chunk: int) -> bytes:
    """One byte flipped in the middle of a chunk record's compressed data."""
    opcode, length = struct.unpack_from("<BQ", data, chunk)
    assert opcode == 0x06
    damaged = bytearray(data)
    damaged[chunk + 9 + length // 2] ^= 0x5A
    return bytes(damaged)


def test_one_damaged_byte_loses_only_its_chunk(sil_log, tmp_path, capsys):
    data = sil_log.read_bytes()
    third = len(data) // 3
    chunk = min(_chunk_offsets(data), key=lambda offset: abs(offset - third))  # the chunk at a third of the log
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(_damage_chunk(data, chunk))
    full, review = review_log(sil_log), review_log(damaged)
    file, whole = review.file_report(), full.file_report()
    assert not file["complete"] and file["read_to_the_end"]
    [skipped] = file["skipped"]
    assert skipped["start_byte"] == chunk and skipped["what"] == "chunk"
    # The writer's message index after the chunk says what it held: exactly what is missing.
    assert 0 < skipped["messages"] < 1000 and file["messages_read"] + skipped["messages"] == whole["messages_read"]
    assert skipped["sim_from_s"] < skipped["sim_to_s"] < skipped["sim_from_s"] + 5
    assert file["readable_until_s"] == whole["readable_until_s"]  # read on to the end of the run
    assert review.summary()["mission_result"] == full.summary()["mission_result"] is not None
    report = review.invariant_report()
    assert all(i["held"] for i in report.values()), report  # the lost frames are no frame-counter break
    assert report["frame_counters"]["not_judged"] == 1
    code, out, _ = _review([str(damaged)], capsys)
    assert code == 3 and f"lost: damaged chunk at bytes {chunk}-{skipped['end_byte']} skipped" in out, out
    assert f"{skipped['messages']} messages" in out and "DAMAGED" in out


def test_a_damaged_first_chunk_keeps_the_channels_it_announced(tmp_path):
    path = tmp_path / "log.mcap"
    total = write_log(path, 700, command_every=150)
    data = path.read_bytes()
    first = _chunk_offsets(data)[0]  # the writer announces each channel in the chunk of its first message
    (tmp_path / "damaged.mcap").write_bytes(_damage_chunk(data, first))
    review = review_log(tmp_path / "damaged.mcap")
    file = review.file_report()
    [skipped] = file["skipped"]
    assert skipped["start_byte"] == first and file["messages_read"] + skipped["messages"] == total
    # The channels come from the summary section: the later truth, statuses and commands are all reviewed.
    assert {c["topic"] for c in review.channels()} == {c["topic"] for c in review_log(path).channels()}
    summary = review.summary()
    assert summary["duration"]["sim_s"] > 0.8 * 699 * DT_S and summary["hops"] == {"0": 5, "1": 5, "2": 4}
    assert all(i["held"] for i in review.invariant_report().values()), review.invariant_report()


@pytest.mark.parametrize("summary", [True, False])
def test_a_damaged_length_reads_on_from_the_chunk_index(summary, tmp_path):
    path = tmp_path / "log.mcap"
    total = write_log(path, 700)
    data = bytearray(path.read_bytes())
    chunks = _chunk_offsets(bytes(data))
    chunk = chunks[2]
    _, length = struct.unpack_from("<BQ", data, chunk)
    struct.pack_into("<Q", data, chunk + 1, length + 1)  # now ends one byte into the next record
    data[chunk + 9 + length // 2] ^= 0x5A
    data[chunk + 9 + length + 1] = 0xEE  # and what it points at is no opcode
    if not summary:
        data = data[:len(data) - 8]  # no closing magic: no summary to find the next chunk by
    (tmp_path / "damaged.mcap").write_bytes(bytes(data))
    file = review_log(tmp_path / "damaged.mcap").file_report()
    [skipped] = file["skipped"]
    assert skipped["start_byte"] == chunk
    if summary:  # the summary's chunk index says where the next chunk starts, and what the lost one held
        assert file["read_to_the_end"] and skipped["end_byte"] == chunks[3]
        assert file["messages_read"] + skipped["messages"] == total and skipped["messages"] > 0
    else:
        assert not file["read_to_the_end"] and skipped["messages"] is None
        assert f"no MCAP record starts at byte {chunk + 9 + length + 1}" in file["lost"][1], file["lost"]
        assert 0 < file["messages_read"] < total


def test_a_length_beyond_a_whole_file_is_damage_not_a_cut(tmp_path):
    path = tmp_path / "log.mcap"
    total = write_log(path, 700)
    data = bytearray(path.read_bytes())
    chunks = _chunk_offsets(bytes(data))
    struct.pack_into("<Q", data, chunks[4] + 1, 1 << 40)  # a high bit of the chunk's length flipped
    (tmp_path / "damaged.mcap").write_bytes(bytes(data))
    file = review_log(tmp_path / "damaged.mcap").file_report()
    [skipped] = file["skipped"]
    assert file["read_to_the_end"] and (skipped["start_byte"], skipped["end_byte"]) == (chunks[4], chunks[5])
    assert f"claims {1 << 40} bytes, more than the file's {len(data)}" in skipped["reason"]
    assert file["messages_read"] + skipped["messages"] == total


def _answer(robot: int, frame: int, grip_state: str = "ENGAGED", grip: str = "keep") -> dict:
    return {"command": {"robot": robot, "frame": frame, "thrust": [0.0, 0.0, 0.0], "grip": grip},
            "status": {"robot": robot, "time_s": frame * DT_S, "mode": "GRIPPED", "grip_state": grip_state,
                       "hops_done": 0, "position": [0.0, 0.0, 0.0], "position_sigma": [0.01] * 3, "failed_grips": 0,
                       "hold_reason": ""}, "events": []}


def _fed_review(lose: bool):
    """Two robots, frames 0-29; frames 10-19 are missing from the feed, as a skipped chunk (`lose`) or
    without a word (a reader that does not know). Robot 0 released at 8-9 and re-engaged in the missing
    part; robot 1 releases at 20 (robot 0's reports for 10-19 missing) and at 26, when robot 0 slips at
    25 (a true break). Command 400 (frame 5) is answered at 12, command 401 (15) at 22, 402 (24) never."""
    from ground.review import LogReview
    from ground.review_reader import ChannelInfo, ReadState, Skipped

    review = LogReview()
    review.state = ReadState(size_bytes=0, complete=True)
    ids: dict[str, int] = {}

    def send(topic: str, value: dict, frame: int) -> None:
        if topic not in ids:
            ids[topic] = len(ids) + 1
            review.state.channels[ids[topic]] = ChannelInfo(ids[topic], topic, "", "json")
        review.sink(ids[topic], 10**18 + frame * 20_000_000 + len(ids), orjson.dumps(value))

    commands = {5: 400, 15: 401, 24: 402}
    acks = {12: 400, 22: 401}
    for frame in range(30):
        if 10 <= frame < 20:
            if frame == 10 and lose:
                review.skipped(Skipped(1000, 2000, "chunk", "test damage"))
            continue
        released = [frame in (8, 9), frame in (20, 26)]
        send("truth", orjson.loads(encode(PlantTruth(
            frame, frame * DT_S, [[3.5, 9.8, 0.0], [2.5, 9.8, 0.0]], [[0, 0, 0]] * 2, [3.0, 8.0, 0.0], [0, 0, 0],
            0.0, [not r for r in released], [2.0, 2.0], [3.0, 3.0], [40.0, 40.0]))), frame)
        state = "RELEASED" if frame in (8, 9) else "SLIPPING" if frame == 25 else "ENGAGED"
        send("command/0", _answer(0, frame, state), frame)
        send("command/1", _answer(1, frame, "ENGAGED", "release" if frame in (20, 26) else "keep"), frame)
        if frame in commands:
            send("mavlink/up/0/COMMAND_LONG", {"target_system": 1, "command": commands[frame], "confirmation": 0},
                 frame)
        if frame in acks:
            send("mavlink/down/0/COMMAND_ACK", {"sysid": 1, "command": acks[frame], "result": 0}, frame)
    review.finish()
    return review.invariant_report()


def test_nothing_is_judged_across_a_lost_part_and_later_breaks_still_count():
    unaware, aware = _fed_review(lose=False), _fed_review(lose=True)
    # Fed the same messages without the skip, each of these is broken: the scenario is a real test.
    assert unaware["frame_counters"]["breaks"] == 1 and "truth frame 20 followed frame 9" in \
        unaware["frame_counters"]["detail"]
    assert unaware["release_interlock"]["breaks"] == 2 and "robot 0 RELEASED" in unaware["release_interlock"]["detail"]
    assert unaware["command_acks"]["breaks"] == 3
    # Told of the loss: what it hides is not judged, what lies after it still is.
    assert aware["frame_counters"]["held"] and aware["frame_counters"]["not_judged"] == 1
    interlock = aware["release_interlock"]
    assert not interlock["held"] and interlock["breaks"] == 1 and "robot 0 SLIPPING" in interlock["detail"]
    assert interlock["first_break_time_s"] == pytest.approx(26 * DT_S) and interlock["not_judged"] == 1
    acks = aware["command_acks"]
    assert acks["breaks"] == 1 and "command 402" in acks["detail"] and acks["not_judged"] == 2, acks
    assert aware["single_release"]["held"] and aware["single_release"]["not_judged"] == 0


# -- export, channels, bad input ---------------------------------------------------------------------------


def test_export_flattens_nested_fields(sil_log, tmp_path, capsys):
    code, _, _ = _review([str(sil_log), "--export", "command/1", "--out", str(tmp_path)], capsys)
    assert code == 0
    rows = list(csv.DictReader((tmp_path / "command_1.csv").open()))
    with open(sil_log, "rb") as stream:
        summary = make_reader(stream).get_summary()
    channel = next(c for c in summary.channels.values() if c.topic == "command/1")
    assert len(rows) == summary.statistics.channel_message_counts[channel.id]
    assert {"status.position.0", "status.position_sigma.2", "command.grip", "status.grip_state"} <= set(rows[0])
    assert rows[0]["status.robot"] == "1"


def test_export_of_a_mavlink_type_spans_every_link(sil_log, capsys):
    code, out, _ = _review([str(sil_log), "--export", "HEARTBEAT"], capsys)
    rows = list(csv.DictReader(io.StringIO(out)))
    assert code == 0 and {r["topic"] for r in rows} == {f"mavlink/down/{i}/HEARTBEAT" for i in range(3)}
    assert {r["sysid"] for r in rows} == {"1", "2", "3"}


def test_channels_lists_counts_and_rates(sil_log, capsys):
    code, out, _ = _review([str(sil_log), "--channels"], capsys)
    assert code == 0
    lines = {line.split()[0]: line.split() for line in out.splitlines()[2:] if line.strip()}
    assert {"truth", "sensor/0", "command/2", "foxglove/scene", "mavlink/down/1/HEARTBEAT"} <= set(lines)
    assert int(lines["truth"][2]) > 1000 and float(lines["truth"][3]) > 50


def test_flatten():
    assert flatten({"a": {"b": [1, [2, 3]]}, "c": None, "d": []}) == {"a.b.0": 1, "a.b.1.0": 2, "a.b.1.1": 3,
                                                                   "c": None, "d": ""}


@pytest.mark.parametrize("kind", ["missing", "text", "directory", "empty"])
def test_a_bad_file_is_one_line_and_exit_2(kind, tmp_path, capsys):
    path = {"missing": tmp_path / "nope.mcap", "text": ROOT / "pyproject.toml", "directory": tmp_path,
            "empty": tmp_path / "empty.mcap"}[kind]
    if kind == "empty":
        path.write_bytes(b"")
    code, out, err = _review([str(path)], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_an_unknown_export_topic_is_a_user_error(tmp_path, capsys):
    write_log(tmp_path / "log.mcap", 60)
    code, _, err = _review([str(tmp_path / "log.mcap"), "--export", "NOPE"], capsys)
    assert code == 2 and "NOPE" in err and len(err.strip().splitlines()) == 1


def test_a_broken_invariant_exits_1(tmp_path, capsys):
    write_log(tmp_path / "log.mcap", 400, double_release=[320])
    code, out, _ = _review([str(tmp_path / "log.mcap")], capsys)
    assert code == 1 and "BROKEN" in out and "6.400" in out


def test_plot_decimation_keeps_a_one_sample_spike():
    import numpy as np

    from craterhaul.app.review_plots import envelope

    times = np.arange(100_001, dtype=float)
    values = np.zeros_like(times)
    values[54_321] = 7.0
    kept_times, kept = envelope(times, values)
    assert len(kept) <= 4100 and kept.max() == 7.0 and kept_times[kept.argmax()] == 54_321
    assert kept_times[-1] == 100_000  # the tail is kept too


@pytest.fixture(scope="module")
def plan_log(crater_plan_run) -> Path:
    """A short SIL run on the crater profile with plan upload: real COMMAND_LONGs (RUN_PLAN) and ACKs (the
    session's shared run, cut to 40 s of sim time)."""
    result = crater_plan_run.result
    assert result.returncode in (0, 1), result.stdout + result.stderr
    return crater_plan_run.mcap


def test_real_commands_are_matched_to_their_acks(plan_log):
    review = review_log(plan_log)
    commands = review.summary()["commands"]
    assert commands["sent"] >= 3 and commands["final_acks"].get("ACCEPTED", 0) >= 3, commands
    assert commands["unanswered"] == 0
    assert all(i["held"] for i in review.invariant_report().values()), review.invariant_report()


def test_uncompressed_logs_are_read_and_a_cut_chunk_is_salvaged(tmp_path):
    from mcap.writer import CompressionType

    path = tmp_path / "plain.mcap"
    total = write_log(path, 600, compression=CompressionType.NONE, chunk_size=256 * 1024)
    data = path.read_bytes()
    assert review_log(path).file_report()["messages_read"] == total
    chunks = _chunk_offsets(data)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:chunks[1] + 100_000])  # well inside the second chunk
    file = review_log(cut).file_report()
    assert file["salvaged_from_cut_chunk"] > 100  # whole records of the cut chunk, not thrown away
    assert file["messages_read"] > _non_seeking_count(cut) + 100


def test_commands_are_counted_per_command_id(tmp_path):
    write_log(tmp_path / "log.mcap", 400, commands=[(100, 0, 400, 0), (200, 1, 400, 0)],
              acks=[(102, 0, 400, 0), (203, 1, 400, 2)], command_every=150)
    commands = review_log(tmp_path / "log.mcap").summary()["commands"]
    assert commands["by_command_id"] == {"400": {"sent": 2, "ACCEPTED": 1, "DENIED": 1},
                                         "511": {"sent": 3, "ACCEPTED": 3}}


# -- logs with nothing in them, flags, the output directory --------------------------------------------------


def _header_only(tmp_path: Path) -> Path:
    """The first 100 bytes of a log: its header record and the start of the first chunk, no message."""
    write_log(tmp_path / "whole.mcap", 60)
    path = tmp_path / "header.mcap"
    path.write_bytes((tmp_path / "whole.mcap").read_bytes()[:100])
    return path


def _magic_and_noise(tmp_path: Path) -> Path:
    import random

    path = tmp_path / "noise.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + random.Random(8).randbytes(92))
    return path


def _no_messages(tmp_path: Path) -> Path:
    """A whole, well-formed MCAP file with a channel and no message."""
    from mcap.writer import Writer

    path = tmp_path / "none.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.register_channel("truth", "json", writer.register_schema("PlantTruth", "jsonschema", b"{}"))
        writer.finish()
    return path


@pytest.mark.parametrize("make", [_header_only, _magic_and_noise, _no_messages])
def test_a_log_without_a_message_is_checked_for_nothing_and_writes_nothing(make, tmp_path, capsys):
    path = make(tmp_path)
    report = review_log(path).invariant_report()
    assert all(i["held"] is None and i["detail"].startswith("not checked") for i in report.values()), report
    out_dir, csv_dir = str(tmp_path / "out"), str(tmp_path / "csv")
    for flags in (["--out", out_dir], ["--channels"], ["--export", "truth", "--out", csv_dir]):
        code, out, err = _review([str(path), *flags], capsys)
        assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, (flags, out, err)
        assert f"{path}: no message could be read" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "csv").exists()


def test_a_nonsense_record_length_is_called_so(tmp_path):
    noise = _magic_and_noise(tmp_path)
    data = noise.read_bytes()
    opcode, length = struct.unpack_from("<BQ", data, 8)
    assert length > len(data)  # the seed's bytes claim a record longer than the file
    [stop, *_] = review_log(noise).file_report()["lost"]
    assert f"a record at byte 8 (opcode 0x{opcode:02x}) claims {length} bytes, more than the file's 100" in stop
    assert "missing" not in stop
    # A file truly cut inside a chunk still says how much of that chunk is missing.
    header = _header_only(tmp_path)
    whole = (tmp_path / "whole.mcap").read_bytes()
    chunk = _chunk_offsets(whole)[0]
    _, chunk_length = struct.unpack_from("<BQ", whole, chunk)
    [stop, *_] = review_log(header).file_report()["lost"]
    missing = chunk + 9 + chunk_length - 100
    assert stop == f"the file ends inside a chunk at byte {chunk} ({missing} bytes of it missing)"


@pytest.mark.parametrize("flags, named", [
    (["--channels", "--export", "HEARTBEAT"], "--channels and --export HEARTBEAT"),
    (["--no-plots"], "--no-plots: only with --out"),
    (["--no-plots", "--export", "truth", "--out", "OUT"], "--no-plots: only for the review"),
    (["--channels", "--no-plots"], "--no-plots: only for the review"),
    (["--channels", "--out", "OUT"], "--out OUT: --channels only prints"),
])
def test_contradictory_or_meaningless_flags_are_one_line_and_exit_2(flags, named, tmp_path, capsys):
    write_log(tmp_path / "log.mcap", 60)
    out_dir = tmp_path / "out"
    flags = [str(out_dir) if flag == "OUT" else flag for flag in flags]
    code, out, err = _review([str(tmp_path / "log.mcap"), *flags], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1, err
    assert named.replace("OUT", str(out_dir)) in err and not out_dir.exists()


def test_an_unknown_export_topic_leaves_no_output_directory(tmp_path, capsys):
    write_log(tmp_path / "log.mcap", 60)
    code, _, err = _review([str(tmp_path / "log.mcap"), "--export", "nosuch", "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "--export nosuch" in err and not (tmp_path / "out").exists()
    code, _, _ = _review([str(tmp_path / "log.mcap"), "--export", "truth", "--out", str(tmp_path / "out")], capsys)
    assert code == 0 and len((tmp_path / "out" / "truth.csv").read_text().splitlines()) == 61  # header + 60


def test_a_rerun_removes_the_figures_of_an_earlier_review_and_nothing_else(tmp_path, capsys):
    from ground.review import FIGURES

    out_dir = tmp_path / "out"
    out_dir.mkdir()
    for name in FIGURES:
        (out_dir / name).write_bytes(b"an earlier log's figure")
    (out_dir / "notes.png").write_bytes(b"the user's")
    (out_dir / FIGURES[0]).unlink()
    (out_dir / FIGURES[0]).mkdir()  # a directory by a figure's name is not the review's to remove
    # The review written beside the run's own log (out/run/run.mcap): a rerun replaces the last review there.
    write_log(out_dir / "run.mcap", 300)
    code, out, _ = _review([str(out_dir / "run.mcap"), "--no-plots", "--out", str(out_dir)], capsys)
    assert code == 0
    assert sorted(p.name for p in out_dir.iterdir()) == sorted([FIGURES[0], "notes.png", "review.json", "run.mcap"])
    assert f"removed {', '.join(FIGURES[1:])} of an earlier review" in out
    (out_dir / FIGURES[0]).rmdir()
    code, out, _ = _review([str(out_dir / "run.mcap"), "--out", str(out_dir)], capsys)
    written = {p.name for p in out_dir.iterdir()} - {"notes.png", "review.json", "run.mcap"}
    assert code == 0 and written == set(FIGURES) and "removed" not in out  # every figure drawn anew


def test_the_grip_timeline_legend_covers_neither_the_title_nor_the_bars(tmp_path):
    import matplotlib.pyplot as plt
    import numpy as np

    from craterhaul.app.review_plots import grip_timeline_figure

    write_log(tmp_path / "log.mcap", 300)
    review = review_log(tmp_path / "log.mcap")
    figure = grip_timeline_figure(review, np.asarray(review.truth_times), "climb_down_15deg")
    figure.canvas.draw()
    renderer = figure.canvas.get_renderer()
    axis = figure.axes[0]
    legend = axis.get_legend().get_window_extent(renderer)
    assert [t.get_text() for t in axis.get_legend().get_texts()] == ["ENGAGED", "SLIPPING", "RELEASED"]
    assert not legend.overlaps(axis.title.get_window_extent(renderer))
    assert not legend.overlaps(axis.get_window_extent(renderer))
    plt.close(figure)


def test_forged_and_stray_uplink_commands_are_counted_not_awaited(tmp_path):
    write_log(tmp_path / "log.mcap", 400, commands=[(200, 0, 400, 0), (210, 1, 400, 0), (220, 2, 400, 0)],
              command_fields={(200, 0): {"link_check": "unsigned"}, (210, 1): {"link_check": "unsigned"},
                              (220, 2): {"target_system": 1}})
    commands = review_log(tmp_path / "log.mcap").summary()["commands"]
    assert commands["uplink_rejected"] == {"unsigned": 2} and commands["uplink_ignored"] == 1
    assert commands["sent"] == 0 and commands["unanswered"] == 0


def test_a_valid_command_without_its_answer_still_breaks(tmp_path):
    # The verdict only spares forgeries: a command that passed the signature check must be answered.
    write_log(tmp_path / "log.mcap", 400, commands=[(200, 1, 400, 0)],
              command_fields={(200, 1): {"link_check": "valid"}})
    report = review_log(tmp_path / "log.mcap").invariant_report()
    assert not report["command_acks"]["held"] and "never got" in report["command_acks"]["detail"]


# -- the terrain invariant ------------------------------------------------------------------------------------

CRATER = ROOT / "mission_profiles" / "crater_wall_traverse.toml"


def test_the_contact_bound_is_the_hertz_penetration_at_three_weights_or_a_one_metre_a_second_landing():
    from ground.review_terrain import contact_bound_m

    mass, g, k = 10.0, 3.71, 1.0e5
    loaded = contact_bound_m(mass, g, k)
    assert k * loaded ** 1.5 == pytest.approx(3 * mass * g, rel=1e-12)
    landed = contact_bound_m(1.0, 1.62, k, 1.0)  # 1 kg landing at 1 m/s: 2/5 k delta^2.5 = 1/2 m v^2
    assert 0.4 * k * landed ** 2.5 == pytest.approx(0.5, rel=1e-12)
    assert landed == pytest.approx(0.01093, abs=1e-5) and contact_bound_m(1.0, 1.62, k) < landed


def test_a_body_resting_where_the_plant_puts_it_reads_its_static_penetration():
    import math

    import numpy as np

    from craterhaul.profile import load_profile
    from ground.review_terrain import TerrainCheck

    profile = load_profile(CRATER)
    check = TerrainCheck(profile)
    terrain, theta = check.terrain, math.radians(profile.environment.slope_deg)
    gravity = profile.environment.gravity_m_s2 * np.array([0.0, -math.sin(theta), -math.cos(theta)])
    points = [(x, y) for x in (2.0, 7.5, 13.0) for y in (1.0, 9.0, 12.5)]
    bodies = np.array([[x, y, terrain.resting_height(x, y, 10.0, gravity, 1.0e5)] for x, y in points])
    normals = terrain.surface_normal(bodies[:, 0], bodies[:, 1])
    static = (10.0 * np.maximum(0.0, -(normals @ gravity)) / 1.0e5) ** (2 / 3)
    np.testing.assert_allclose(check.penetration_m(bodies), static, rtol=1e-9)


def test_a_log_through_the_cliff_band_breaks_the_terrain_invariant_with_time_body_and_place(tmp_path, capsys):
    from craterhaul.profile import load_profile

    write_log(tmp_path / "log.mcap", 1500, profile=load_profile(CRATER))  # its summary says SUCCESS
    code, out, _ = _review([str(tmp_path / "log.mcap")], capsys)
    assert code == 1 and "SUCCESS" in out
    terrain = review_log(tmp_path / "log.mcap").invariant_report()["terrain"]
    assert terrain["held"] is False and terrain["first_break_time_s"] == pytest.approx(2.96)
    assert terrain["detail"].startswith("robot 2 at (10.90, 4.48) m, t = 2.960 s: on an obstacle cell (slope")
    assert terrain["breaks"] > 100


def test_a_robot_5_cm_inside_the_ground_breaks_it(tmp_path):
    from craterhaul.profile import load_profile

    climb = load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml")
    write_log(tmp_path / "log.mcap", 400, profile=climb, sunk=(1, 250, 0.05))
    terrain = review_log(tmp_path / "log.mcap").invariant_report()["terrain"]
    assert terrain["held"] is False and terrain["first_break_time_s"] == pytest.approx(250 * DT_S)
    assert "robot 1" in terrain["detail"] and "50.6 mm below the surface" in terrain["detail"]
    assert "10.9 mm its contact allows" in terrain["detail"]
    write_log(tmp_path / "calm.mcap", 400, profile=climb)
    assert review_log(tmp_path / "calm.mcap").invariant_report()["terrain"]["held"] is True


def test_a_crater_log_clear_of_obstacles_holds_it(tmp_path):
    import dataclasses

    from craterhaul.profile import load_profile

    crater = load_profile(CRATER)
    across = dataclasses.replace(crater, payload=dataclasses.replace(crater.payload, goal=[14.0, 1.6, 0.0]))
    write_log(tmp_path / "log.mcap", 600, profile=across)
    review = review_log(tmp_path / "log.mcap")
    assert review.invariant_report()["terrain"]["held"] is True
    terrain = review.summary()["terrain"]
    assert terrain["profile"] == "log" and terrain["obstacle_samples"] == terrain["too_deep_samples"] == 0
    assert 0 < terrain["deepest_payload_m"] < terrain["payload_bound_m"]


def test_a_log_without_a_profile_leaves_the_terrain_unjudged_and_a_given_profile_judges_it(sil_log):
    from craterhaul.profile import load_profile

    # The ground records the run's profile now: the real SIL climb down is judged on its own plane, every
    # sample within the contact's bound, and a profile given by hand judges it the same.
    carried = review_log(sil_log).invariant_report()["terrain"]
    assert carried["held"] is True and carried["not_judged"] == 0
    review = review_log(sil_log, profile=load_profile(ROOT / "mission_profiles" / "climb_down_15deg.toml"))
    assert review.invariant_report()["terrain"] == carried
    terrain = review.summary()["terrain"]
    assert terrain["profile"] == "given" and 0 < terrain["deepest_robot_m"] < terrain["robot_bound_m"]


def test_the_old_plane_plants_crater_traverse_breaks_it(tmp_path, capsys):
    """The old behaviour: the plant simulated the mean plane under the crater, the straight gait went through
    the cliff band and the ground reported SUCCESS. That truth (the bodies on the mean plane along the straight
    line) breaks the invariant, and the review exits 1 though the summary says SUCCESS."""
    from craterhaul.profile import load_profile

    write_log(tmp_path / "log.mcap", 1500, profile=load_profile(CRATER), relief=False)
    code, out, _ = _review([str(tmp_path / "log.mcap")], capsys)
    assert code == 1 and "SUCCESS" in out and "terrain" in out
    terrain = review_log(tmp_path / "log.mcap").summary()["terrain"]
    assert terrain["too_deep_samples"] > 0 and terrain["deepest_robot_m"] > 0.1  # the relief is metres


class _Stop(Exception):
    pass


def test_the_crater_traverse_flown_straight_cannot_succeed_with_the_invariant_held():
    """The crater traverse without a plan flies the straight gait at the cliff band: the real plant and
    flight software in one process, every frame's truth fed to the same invariant. Either it breaks (and the
    run stops there), or the run ends without SUCCESS before the band: SUCCESS through the band is impossible."""
    import numpy as np

    from craterhaul.app.mission import run_mission
    from craterhaul.profile import load_profile
    from ground.review_terrain import TerrainCheck

    crater = load_profile(CRATER)
    # The straight gait: the shipped profile flies its plan, so the plan is switched off here.
    crater = dataclasses.replace(crater, mavlink=dataclasses.replace(crater.mavlink, upload_plan=False))
    check = TerrainCheck(crater)
    times, robots, payload = [], [], []

    def each_frame(plant, _robots) -> None:
        truth = plant.truth()
        times.append(truth.time_s)
        robots.append(truth.robot_positions)
        payload.append(truth.payload_position)
        if len(times) % 250 == 0 and check.judge(np.array(times[-250:]), np.array(robots[-250:]),
                                                 np.array(payload[-250:])).first_break is not None:
            raise _Stop  # no need to fly the rest: the break is what is judged

    try:
        result = run_mission(crater, each_frame=each_frame)
    except _Stop:
        first = check.judge(np.array(times), np.array(robots), np.array(payload)).first_break
        assert first is not None
        return
    assert not result.summary["success"], result.summary
    assert check.judge(np.array(times), np.array(robots), np.array(payload)).first_break is None


def test_review_takes_the_profile_to_judge_the_terrain_on(tmp_path, capsys):
    write_log(tmp_path / "log.mcap", 300)
    # Without a profile the log (which carries none) leaves the terrain unjudged; with one it is judged.
    code, out, _ = _review([str(tmp_path / "log.mcap"), "--out", str(tmp_path / "plain")], capsys)
    plain = json.loads((tmp_path / "plain" / "review.json").read_text())
    profile = Path(__file__).resolve().parents[1] / "mission_profiles" / "climb_up_15deg.toml"
    code, out, _ = _review([str(tmp_path / "log.mcap"), "--profile", str(profile), "--out", str(tmp_path / "judged")],
                           capsys)
    judged = json.loads((tmp_path / "judged" / "review.json").read_text())
    assert plain["invariants"]["terrain"]["not_judged"] == 1
    assert "give the profile" in plain["invariants"]["terrain"]["not_judged_detail"]
    assert judged["invariants"]["terrain"]["not_judged"] == 0 and judged["invariants"]["terrain"]["held"]


def test_review_refuses_a_bad_profile_before_writing(tmp_path, capsys):
    write_log(tmp_path / "log.mcap", 50)
    (tmp_path / "bad.toml").write_text("[mission]\nname = 3\n")
    code, _, err = _review([str(tmp_path / "log.mcap"), "--profile", str(tmp_path / "bad.toml"),
                            "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_a_review_into_a_folder_of_its_own_moves_an_earlier_review_aside(tmp_path, capsys):
    write_log(tmp_path / "log.mcap", 300)
    out_dir = tmp_path / "reviews"
    assert _review([str(tmp_path / "log.mcap"), "--no-plots", "--out", str(out_dir)], capsys)[0] == 0
    first = (out_dir / "review.json").read_bytes()
    code, _, err = _review([str(tmp_path / "log.mcap"), "--no-plots", "--out", str(out_dir)], capsys)
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("reviews.previous-")]
    assert code == 0 and len(aside) == 1 and (aside[0] / "review.json").read_bytes() == first
    assert "moved it to" in err
