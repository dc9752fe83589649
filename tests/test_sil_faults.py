"""The profile's [[faults]] in the multi-process SIL: applied at their sim time by the plant, the links and the
supervisor (`craterhaul sil` signals the robots' processes), reproducibly, and as in one process."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import lockstep_payloads
from mcap.reader import make_reader

from craterhaul.app.mission import run_mission
from craterhaul.profile import load_profile

ROOT = Path(__file__).resolve().parents[1]
PYTHON = [sys.executable, "-m", "craterhaul.app.cli"]
FRAME_S = 0.02  # climb_up_15deg's fsw_rate_hz = 50

pytestmark = pytest.mark.slow

HUNG_AND_DELAYED = """
[[faults]]
kind = "robot_hung"
target = 1
start_s = 5.0
duration_s = 3.0

[[faults]]
kind = "link_delayed"
target = 2
peer = 0
start_s = 2.0
duration_s = 4.0
magnitude = 0.1

[[faults]]
kind = "beacon_bias"
target = 0
start_s = 1.0
duration_s = 9.0
magnitude = 0.05

[[faults]]
kind = "grip_capacity_drop"
target = 2
start_s = 3.0
duration_s = 0.5
magnitude = 0.99
"""

KILLED_AND_DROPPED = """
[[faults]]
kind = "robot_killed"
target = 0
start_s = 3.5

[[faults]]
kind = "robot_hung"
target = 2
start_s = 3.0
duration_s = 20.0

[[faults]]
kind = "link_dropped"
target = 2
peer = 1
start_s = 1.0
duration_s = 4.0
magnitude = 0.3
"""


def _profile(directory: Path, name: str, faults: str, sil: str = "", **overrides: str) -> Path:
    """climb_up_15deg with `faults` before it, some `key = value` lines replaced, and `sil` as its [sil] table."""
    lines = (ROOT / "mission_profiles" / "climb_up_15deg.toml").read_text().splitlines()
    lines = [f"{line.split('=')[0].strip()} = {overrides[line.split('=')[0].strip()]}"
             if "=" in line and line.split("=")[0].strip() in overrides else line for line in lines]
    text = faults + "\n" + "\n".join(lines) + "\n" + (f"\n[sil]\n{sil}\n" if sil else "")
    path = directory / f"{name}.toml"
    path.write_text(text)
    load_profile(path)  # a profile this test can run
    return path


def _sil(profile: Path, out: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*PYTHON, "sil", str(profile), "--out", str(out), "--quiet"], capture_output=True,
                          text=True, timeout=600, stdin=subprocess.DEVNULL)


def _truths(path: Path) -> dict[int, dict]:
    with open(path, "rb") as stream:
        return {truth["frame"]: truth for truth in (json.loads(m.data) for _, c, m in
                                                   make_reader(stream).iter_messages(log_time_order=False)
                                                   if c.topic == "truth")}


@pytest.fixture(scope="module")
def hung_runs(tmp_path_factory):
    """Robot 1 hung 5-8 s, a late link, a biased beacon and a slip; two SIL runs and the in-process run."""
    directory = tmp_path_factory.mktemp("hung")
    profile = _profile(directory, "hung", HUNG_AND_DELAYED, time_limit_s="14.0", command_delay_frames="1")
    runs = {name: _sil(profile, directory / name) for name in ("a", "b")}
    return directory, load_profile(profile), runs


def test_a_hung_robot_is_stopped_by_the_supervisor_the_team_holds_and_resumes_as_in_one_process(hung_runs):
    directory, profile, runs = hung_runs
    result = runs["a"]
    assert result.returncode == 1, result.stdout + result.stderr  # the time limit ends it
    # The supervisor really stopped and continued robot 1's process, at the plant's request.
    assert re.search(r"supervisor: hang robot/1 \(pid \d+\) done", result.stderr), result.stderr
    assert re.search(r"supervisor: resume robot/1 \(pid \d+\) done", result.stderr), result.stderr
    summary = json.loads((directory / "a" / "summary.json").read_text())
    [outage] = summary["outages"]
    assert outage["robot"] == 1 and outage["action"] == "hang"
    assert outage["since_s"] == pytest.approx(5.0) and outage["back_s"] == pytest.approx(8.0)
    assert 0 < summary["detection_latency_s"] <= 1.0 and summary["hold_latency_s"] <= 1.0
    assert summary["robots_lost"] == [] and summary["end"] == "time limit" and summary["truths_missed"] == 0, \
        result.stderr
    assert summary["bus_callback_errors"] == 0 and summary["bus_callback_last_error"] is None

    in_process = run_mission(profile, record_every=1)
    # The same world, frame by frame, to the bit: the faults acted on the same frames in both drivers.
    truths = _truths(directory / "a" / "run.mcap")
    compared = 0
    for time_s, payload, robots in zip(in_process.times, in_process.payload_positions, in_process.robot_positions,
                                       strict=True):
        frame = round(time_s / FRAME_S)
        if frame in truths:
            assert truths[frame]["payload_position"] == payload.tolist(), frame
            assert truths[frame]["robot_positions"] == robots.tolist(), frame
            compared += 1
    assert compared >= 600
    for key in ("hops", "detection_latency_s", "hold_latency_s", "robots_lost", "status_drops"):
        assert summary[key] == in_process.summary[key], key
    # robot 2's grip cut to 1% at 3 s: it slipped in both (the SIL's ground counts the statuses saying so, the
    # in-process runner the robots' own grip sensing)
    assert summary["slips"] == in_process.summary["slips"] >= 1
    # The review knows the outage from the plant's log: the frames robot 1 was not sent break no counter.
    from ground.review import review_log

    review = review_log(directory / "a" / "run.mcap", keep_series=False)
    assert review.invariants["frame_counters"].held and review.invariants["single_release"].held
    assert [(o["robot"], o["action"], o["since_s"], o["back_s"]) for o in review.summary()["scheduled_outages"]] == [
        (1, "hang", 5.0, 8.0)]
    # The hung robot counts the frames it missed; after it, every robot answers again.
    robot_log = (directory / "a" / "logs" / "robot_1.log").read_text()
    stats = json.loads(next(line for line in robot_log.splitlines() if line.startswith("robot-stats "))[12:])
    assert stats["frame_gaps"] == round(3.0 / FRAME_S)


def test_same_seed_sil_runs_with_faults_record_identical_lockstep_payloads(hung_runs):
    directory, _, runs = hung_runs
    assert [run.returncode for run in runs.values()] == [1, 1]
    channels = ("sensor/", "command/", "truth", "lockstep/event")
    first, second = (lockstep_payloads(directory / name / "run.mcap", channels) for name in ("a", "b"))
    assert set(first) == set(second) and len(first) == 8
    # A robot gone from the bus and back ("gone", "back") is what its link's lease saw in wall time: a hung
    # robot's link may drop while the plant holds it (any frame of the outage) or, on a starved machine, only
    # once it is continued. Every other event is the lockstep's own, stamped with its frame: byte for byte.
    for run in (first, second):
        run["lockstep/event"] = [event for event in run["lockstep/event"]
                                 if json.loads(event)["event"] not in ("gone", "back")]
    assert [json.loads(event)["event"] for event in first["lockstep/event"]][-1] == "end"
    for topic in first:
        assert first[topic] == second[topic], topic


def test_robots_killed_or_hung_past_the_limit_are_lost_as_in_one_process_and_no_process_is_left(tmp_path):
    """Robot 0 killed at 3.5 s, robot 2 hung from 3 s for 20 s (past sil.robot_lost_after_s = 2 s: lost while
    hung at 5.02 s, then continued by the supervisor so that it can stop), a link dropping statuses meanwhile;
    robot 0 is lost at 5.52 s, and the mission ends sil.loss_watch_s after the first loss. (The link's drops
    end before the mission does: the SIL's plant counts the statuses it drops on every frame it steps, the
    trailing frames to the ground's named last frame too.)"""
    profile = _profile(tmp_path, "killed", KILLED_AND_DROPPED, sil="robot_lost_after_s = 2.0\nloss_watch_s = 1.0",
                       time_limit_s="30.0")
    result = _sil(profile, tmp_path / "sil")
    assert result.returncode == 1, result.stdout + result.stderr
    killed = re.search(r"supervisor: kill robot/0 \(pid (\d+)\) done", result.stderr)
    assert killed, result.stderr
    assert re.search(r"supervisor: hang robot/2 \(pid \d+\) done", result.stderr), result.stderr
    assert re.search(r"supervisor: resume robot/2 \(pid \d+\) done", result.stderr), result.stderr
    with pytest.raises(ProcessLookupError):
        os.kill(int(killed.group(1)), 0)
    mission_key = json.loads((tmp_path / "sil" / "bus.json").read_text())["mission_key"]
    left = subprocess.run(["pgrep", "-af", f"mission-key {mission_key}"], capture_output=True, text=True).stdout
    assert [line for line in left.splitlines() if "pgrep" not in line] == []
    summary = json.loads((tmp_path / "sil" / "summary.json").read_text())
    in_process = run_mission(load_profile(profile)).summary
    assert summary["end"] == in_process["end"] == "robot lost"
    assert summary["robots_lost"] == in_process["robots_lost"] == [0, 2] and summary["robots_lost_after_end"] == []
    for key in ("hops", "payload_final", "detection_latency_s", "hold_latency_s", "status_drops", "sim_time_s"):
        assert summary[key] == in_process[key], key
    assert summary["status_drops"] > 0  # the dropped link drew and dropped statuses, the same ones
    assert summary["detection_latency_s"] <= 1.0
