"""Seeded campaigns on Dask (issue 16): the draws, the refusals, a real loopback cluster, --sil runs."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import psutil
import pytest
from conftest import wait_for

from craterhaul.app.campaign import (
    RUN_MARK,
    RunSpec,
    check_campaign,
    draw_runs,
    payload_fall_back,
    run_profile,
    run_sil,
)
from craterhaul.app.cli import main
from craterhaul.app.commands.sil import free_port
from craterhaul.faults import MISMATCH_QUANTITIES
from craterhaul.profile import (
    Fault,
    ProfileError,
    _check_faults_in_time,
    dump_toml,
    load_profile,
    profile_from_dict,
    profile_to_dict,
)

ROOT = Path(__file__).resolve().parents[1]
CLIMB = ROOT / "mission_profiles" / "climb_up_15deg.toml"
DASK = Path(sys.executable).parent / "dask"
TEST_MARK = "CRATERHAUL_TEST_CLUSTER"


def short_campaign(tmp_path: Path, **campaign) -> Path:
    """The paper's climb with runs cut to a few seconds of sim time (what a test can afford)."""
    data = profile_to_dict(load_profile(CLIMB))
    data["campaign"] = {**data["campaign"], "time_limit_s": 6.0, "start_s": [0.0, 3.0], **campaign}
    path = tmp_path / "campaign.toml"
    path.write_text(dump_toml(profile_to_dict(profile_from_dict(data))))
    return path


def rows_of(out: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO((out / "campaign.csv").read_text())))


def without_wall_times(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall_time_s"} for row in rows]


def marked(name: str, mark: str) -> list[psutil.Process]:
    found = []
    for process in psutil.process_iter():
        try:
            if process.environ().get(name) == mark:
                found.append(process)
        except (psutil.Error, OSError):
            continue
    return found


def carrying(name: str, test_mark: str) -> list[psutil.Process]:
    """Live processes with `name` in their environment (whatever its value) that this test started (they
    carry its TEST_MARK): another campaign on the machine is not this test's to judge."""
    found = []
    for process in psutil.process_iter():
        try:
            environment = process.environ()
            if name in environment and environment.get(TEST_MARK) == test_mark \
                    and process.status() != psutil.STATUS_ZOMBIE:
                found.append(process)
        except (psutil.Error, OSError):
            continue
    return found


# ------------------------------------------------------------------------------------------------
# Draws


def test_draws_are_reproducible_within_the_ranges_and_a_prefix_of_a_longer_campaign(tmp_path):
    profile = load_profile(short_campaign(tmp_path, seeds=[10, 20], magnitude=[0.2, 0.3], faults_per_run=2,
                                          targets=[1, 2], sensor_noise_scale=[0.5, 2.0],
                                          fault_kinds=["none", "thruster_weak", "link_dropped", "model_mismatch"]))
    runs = draw_runs(profile, 200, seed=5)
    assert runs == draw_runs(profile, 200, seed=5)
    assert runs[:7] == draw_runs(profile, 7, seed=5)
    assert runs != draw_runs(profile, 200, seed=6)
    assert all(10 <= r.seed <= 20 and 0.5 <= r.sensor_noise_scale <= 2.0 for r in runs)
    faults = [f for r in runs for f in r.faults]
    assert {f["kind"] for f in faults} == {"thruster_weak", "link_dropped", "model_mismatch"}  # 'none' adds none
    assert {f["target"] for f in faults} == {1, 2}
    links = [f for f in faults if f["kind"] == "link_dropped"]
    assert {f["peer"] for f in links} == {-1, 0, 1, 2} and all(f["peer"] != f["target"] for f in links)
    assert {f["quantity"] for f in faults if f["kind"] == "model_mismatch"} == set(MISMATCH_QUANTITIES)
    assert all(("peer" in f) == (f["kind"] == "link_dropped") for f in faults)
    assert all(0.0 <= f["start_s"] <= 3.0 and 0.2 <= f["magnitude"] <= 0.3 for f in faults)
    assert {len(r.faults) for r in runs} == {0, 1, 2}


def test_a_run_profile_carries_its_draw(tmp_path):
    profile = load_profile(short_campaign(tmp_path))
    spec = RunSpec(3, seed=77, surface_seed=5, sensor_noise_scale=2.0,
                   faults=({"kind": "thruster_weak", "target": 0, "start_s": 1.0, "duration_s": 1.0,
                            "magnitude": 0.25},))
    run = run_profile(profile, spec)
    assert (run.mission.seed, run.surface.seed, run.mission.time_limit_s) == (77, 5, 6.0)
    assert run.sensors.beacon_noise_m == pytest.approx(2.0 * profile.sensors.beacon_noise_m)
    assert run.faults == [Fault(kind="thruster_weak", target=0, start_s=1.0, duration_s=1.0, magnitude=0.25)]
    # The loader checks a drawn fault as any [[faults]] entry: a hang of no duration is refused.
    hung = dataclasses.replace(spec, faults=({"kind": "robot_hung", "target": 0, "start_s": 1.0, "duration_s": 0.0,
                                              "magnitude": 0.0},))
    with pytest.raises(ProfileError, match="robot_hung fault must last"):
        run_profile(profile, hung)


def test_fall_back_is_the_largest_retreat_along_the_climb_after_the_fault():
    profile = load_profile(CLIMB)  # climbs from y = 2 to y = 8.4 (x nearly fixed)
    times = np.arange(6.0)
    y = np.array([2.0, 2.5, 3.0, 2.6, 3.2, 2.9])
    positions = np.column_stack([np.full(6, 3.0), y, np.zeros(6)])
    direction = np.array([0.1, 6.4]) / np.hypot(0.1, 6.4)
    assert payload_fall_back(positions, times, profile, since_s=0.0) == pytest.approx(0.4 * direction[1])
    assert payload_fall_back(positions, times, profile, since_s=4.0) == pytest.approx(0.3 * direction[1])
    assert payload_fall_back(positions[:3], times[:3], profile, since_s=0.0) == 0.0


# ------------------------------------------------------------------------------------------------
# Refusals: one line, exit 2, nothing written


@pytest.mark.parametrize("flags, message", [
    (["--runs", "0"], "--runs 0: must be 1-"),
    (["--runs", "2", "--workers", "0"], "--workers 0: must be 1-"),
    (["--runs", "2", "--seed", "-1"], "--seed -1: must be 0-"),
    (["--runs", "2", "--scheduler", "http://127.0.0.1:1"], "--scheduler http://127.0.0.1:1: must be tcp://HOST:PORT"),
    (["--runs", "2", "--scheduler", "tcp://127.0.0.1:8786", "--workers", "2"], "--workers 2: only for the local"),
])
def test_bad_flags_are_refused_in_one_line(tmp_path, capsys, flags, message):
    out = tmp_path / "out"
    assert main(["campaign", str(CLIMB), "--out", str(out), *flags]) == 2
    error = capsys.readouterr().err
    assert message in error and len(error.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("campaign, message", [
    ({"seeds": [5, 1]}, "campaign.seeds = [5, 1]: must be [low, high]"),
    ({"fault_kinds": ["none", "no_such_fault"]}, "campaign.fault_kinds[1] = 'no_such_fault': not a fault kind"),
    ({"fault_kinds": ["robot_hung"], "duration_s": [0.0, 2.0]}, "campaign.fault_kinds 'robot_hung' with"),
    ({"fault_kinds": []}, "campaign.fault_kinds = []"),
    ({"targets": [3]}, "campaign.targets[0] = 3: must be below robots.count = 3"),
    ({"magnitude": [0.5, 1.5], "fault_kinds": ["grip_fail"]}, "campaign.fault_kinds 'grip_fail' with"),
    ({"time_limit_s": -1.0}, "campaign.time_limit_s = -1.0"),
    # Faults drawn past the runs' end never act, and the run would count as one that survived them.
    ({"time_limit_s": 100.0}, "campaign.start_s = [20.0, 150.0]: a fault drawn to start at 150 s never acts in runs "
                              "of campaign.time_limit_s = 100 s"),
    ({"time_limit_s": 40.0, "start_s": [0.0, 10.0], "faults": [{"kind": "robot_hung", "start_s": 50.0,
                                                                 "duration_s": 1.0}]},
     "faults[0].start_s = 50.0: at or after campaign.time_limit_s = 40 s"),
])
def test_bad_campaign_values_are_refused_in_one_line(tmp_path, capsys, campaign, message):
    data = profile_to_dict(load_profile(CLIMB))
    campaign = dict(campaign)
    data["faults"] = campaign.pop("faults", data["faults"])
    data["campaign"].update(campaign)
    path = tmp_path / "bad.toml"
    path.write_text(dump_toml(data))
    out = tmp_path / "out"
    assert main(["campaign", str(path), "--runs", "2", "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert message in error and len(error.strip().splitlines()) == 1, error
    assert not out.exists()


def test_a_campaign_of_untimed_faults_may_outlast_its_runs_and_its_sil_runs_load():
    """model_mismatch acts from the start: its start_s range is unused, so a short run limit is no error; and a
    drawn run of a checked campaign is a file the loader (what `--sil` runs start from) accepts."""
    data = profile_to_dict(load_profile(CLIMB))
    data["campaign"].update({"time_limit_s": 100.0, "fault_kinds": ["none", "model_mismatch"]})
    profile = profile_from_dict(data)
    check_campaign(profile)
    data["campaign"].update({"fault_kinds": ["none", "robot_hung"], "start_s": [20.0, 99.0], "faults_per_run": 3})
    profile = profile_from_dict(data)
    check_campaign(profile)
    for spec in draw_runs(profile, 20, 1):
        _check_faults_in_time(run_profile(profile, spec))  # what load_profile asks of each --sil run's file


def test_an_out_holding_a_campaign_is_refused_untouched(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "campaign.csv").write_text("earlier\n")
    assert main(["campaign", str(CLIMB), "--runs", "1", "--out", str(out)]) == 2
    assert "holds a campaign already (campaign.csv); refused" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["campaign.csv"]
    assert (out / "campaign.csv").read_text() == "earlier\n"


def test_an_unreachable_scheduler_is_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    from craterhaul.app import cluster

    # Nothing listens on the port: how long the client tries (20 s in the product) is not what is tested here.
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT_S", 3.0)
    out = tmp_path / "out"
    code = main(["campaign", str(CLIMB), "--runs", "1", "--out", str(out),
                 "--scheduler", f"tcp://127.0.0.1:{free_port()}"])
    error = capsys.readouterr().err
    assert code == 2 and "cannot connect" in error and len(error.strip().splitlines()) == 1, error
    assert not out.exists()


# ------------------------------------------------------------------------------------------------
# A real cluster: a scheduler and two workers as processes on loopback


@pytest.fixture(scope="module")
def loopback_cluster():
    """`dask scheduler` and `dask worker --nworkers 2 --nthreads 1` from the venv, shared by the module's
    cluster tests (each campaign on it is its own: a second one on the same cluster is part of the check);
    every process they started is gone after the module (checked with a deadline)."""
    from distributed import Client

    port, mark = free_port(), uuid.uuid4().hex
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, TEST_MARK: mark}
    common = {"stdin": subprocess.DEVNULL, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL,
              "start_new_session": True, "env": env}
    scheduler = subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                  "--no-dashboard", "--dashboard-address", "127.0.0.1:0"], **common)
    workers = subprocess.Popen([str(DASK), "worker", address, "--nworkers", "2", "--nthreads", "1",
                                "--no-dashboard", "--memory-limit", "0"], **common)
    try:
        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address
    finally:
        for process in (workers, scheduler):
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process in (workers, scheduler):
            try:
                process.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait(30)
        wait_for(lambda: not marked(TEST_MARK, mark), "every scheduler and worker process ended", 60)


def test_a_campaign_on_a_loopback_cluster_equals_the_local_one_and_repeats(tmp_path, loopback_cluster, capsys):
    profile = short_campaign(tmp_path, fault_kinds=["none", "thruster_weak", "link_partitioned", "robot_hung"])
    remote, again, local = tmp_path / "remote", tmp_path / "again", tmp_path / "local"
    assert main(["campaign", str(profile), "--runs", "4", "--out", str(remote), "--scheduler", loopback_cluster,
                 "--seed", "9", "--quiet"]) == 0
    summary = json.loads((remote / "campaign.json").read_text())
    assert summary["worker_threads"] == 2 and summary["scheduler"] == loopback_cluster
    rows = rows_of(remote)
    assert [int(r["run"]) for r in rows] == [0, 1, 2, 3]
    assert [int(r["seed"]) for r in rows] == [s.seed for s in draw_runs(load_profile(profile), 4, 9)]
    assert all(r["end"] not in ("", "error") and r["error"] == "" and float(r["sim_time_s"]) > 0 for r in rows), rows
    assert all(int(r["max_released_at_once"]) <= 1 and r["payload_fall_back_m"] != "" for r in rows)
    for name in ("success_by_fault.png", "fall_back.png", "detection_latency_cdf.png"):
        assert (remote / name).stat().st_size > 0
    assert main(["campaign", str(profile), "--runs", "4", "--out", str(again), "--scheduler", loopback_cluster,
                 "--seed", "9", "--quiet"]) == 0
    assert main(["campaign", str(profile), "--runs", "4", "--out", str(local), "--workers", "2", "--seed", "9",
                 "--quiet"]) == 0
    assert without_wall_times(rows_of(again)) == without_wall_times(rows) == without_wall_times(rows_of(local))
    capsys.readouterr()


def test_optimize_on_the_loopback_cluster_finds_the_local_front(tmp_path, loopback_cluster, capsys):
    data = {"mission": {"name": "short_climb", "seed": 3, "time_limit_s": 12.0},
            "payload": {"start": [3.0, 2.0, 0.0], "goal": [3.0, 3.2, 0.0]},
            "optimizer": {"node_angle_deg": 30.0, "fuel_budget_n_s": 30.0, "time_limit_s": 20.0, "workers": 1}}
    path = tmp_path / "short.toml"
    path.write_text(dump_toml(profile_to_dict(profile_from_dict(data))))
    flags = ["--generations", "2", "--population", "8", "--quiet"]
    assert main(["optimize", str(path), "--out", str(tmp_path / "remote"), "--scheduler", loopback_cluster,
                 *flags]) == 0
    assert main(["optimize", str(path), "--out", str(tmp_path / "local"), *flags]) == 0
    assert (tmp_path / "remote" / "pareto.csv").read_text() == (tmp_path / "local" / "pareto.csv").read_text()
    assert main(["optimize", str(path), "--out", str(tmp_path / "bad"), "--scheduler", "tcp://nowhere",
                 *flags]) == 2
    assert not (tmp_path / "bad").exists()
    capsys.readouterr()


# ------------------------------------------------------------------------------------------------
# --sil runs


@pytest.mark.slow
def test_sil_runs_leave_no_process_and_a_run_past_its_wall_limit_is_stopped(tmp_path, capsys, monkeypatch):
    mark = uuid.uuid4().hex
    monkeypatch.setenv(TEST_MARK, mark)  # inherited by the workers and every process of their runs
    profile = short_campaign(tmp_path, fault_kinds=["none", "thruster_weak"])
    out = tmp_path / "sil"
    assert main(["campaign", str(profile), "--runs", "2", "--out", str(out), "--sil", "--workers", "2",
                 "--quiet"]) == 0
    rows = rows_of(out)
    assert all(r["end"] == "time limit" and r["error"] == "" for r in rows), rows
    runs = json.loads((out / "campaign.json").read_text())["runs"]
    assert all(r["exit_code"] in (0, 1) and r["left_behind_killed"] == 0 for r in runs)
    assert len({r["port"] for r in runs}) == 2 and all(isinstance(r["port"], int) for r in runs)  # a port each
    assert [int(r["seed"]) for r in rows] == [s.seed for s in draw_runs(load_profile(profile), 2, 1)]
    # A run with a wall limit far below its length is stopped at the limit and leaves nothing behind.
    long_run = profile_to_dict(load_profile(profile))
    long_run["campaign"].update({"time_limit_s": 0.0, "wall_limit_s": 1.0})
    stopped = run_sil(profile_from_dict(long_run), draw_runs(profile_from_dict(long_run), 1, 1)[0])
    assert stopped["error"].startswith(("stopped at the wall limit", "killed 10 s past")), stopped
    assert stopped["success"] is False and stopped["left_behind_killed"] >= 0
    assert not carrying(RUN_MARK, mark)  # no process of any of its --sil runs is left
    capsys.readouterr()
