"""Commanding the SIL over MAVLink 2 (issue 5): signing, the console, the bridge and plan upload.

The process tests run real `craterhaul sil` missions; the first part checks the same pieces without
processes (the robot link against a ground client, the console's parsing).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

os.environ.setdefault("MAVLINK20", "1")  # before mavutil: MAVLink 2 framing

from conftest import PROFILES, PYTHON, free_udp_port, log_tails, profile_copy, wait_for  # noqa: E402

from craterhaul.mavlink.codec import MavlinkCodec, SigningKey, write_signing_key  # noqa: E402
from craterhaul.mavlink.interfaces import Command, HopPoint, Result  # noqa: E402
from craterhaul.messages import ActuatorCommand, RobotInput, RobotOutput, RobotStatus, SensorFrame, encode  # noqa: E402
from craterhaul.modes import Mode  # noqa: E402
from craterhaul.profile import load_profile  # noqa: E402
from craterhaul.statics import initial_robot_positions  # noqa: E402
from fsw.flight_software import RobotFlightSoftware  # noqa: E402
from fsw.link import RobotLink, UploadedRoute, route_from_mission  # noqa: E402
from ground.gcs import BusConsole, TeamConsole, parse_command, plan_items  # noqa: E402
from ground.ground_client import CommandState, GroundClient, UploadState  # noqa: E402

# ------------------------------------------------------------------------------------------------
# Without processes


def _robot_and_ground(key: SigningKey | None = None):
    profile = load_profile(PROFILES / "climb_up_15deg.toml")
    fsw = RobotFlightSoftware(profile, 1, initial_robot_positions(profile)[1])
    link = RobotLink(fsw, key, start_timestamp=1000)
    ground = GroundClient(MavlinkCodec(255, 190, key, sign_outgoing=key is not None, initial_timestamp=2000), 2)
    return fsw, link, ground


def _exchange(link: RobotLink, ground: GroundClient, frames: list[bytes], now: float = 0.0) -> None:
    """Deliver frames both ways until both sides are quiet."""
    for _ in range(1000):
        if not frames:
            return
        replies = [reply for frame in frames for reply in link.handle(frame, now)]
        frames = []
        for reply in replies:
            frames += ground.handle(reply, now)[1]


def test_run_plan_flies_the_uploaded_items_in_the_team_order():
    key = SigningKey(bytes(range(32)))
    fsw, link, ground = _robot_and_ground(key)
    _exchange(link, ground, [ground.send_command(Command.RUN_PLAN, (0,))])
    assert ground.command_state(Command.RUN_PLAN).result == Result.DENIED  # nothing uploaded yet
    landings = [[[0, 0], [1, 1]], [[2, 2], [2.5, 2.6], [3.0, 3.1]], [[4, 4], [4.5, 4.5]]]
    hop_order = [[1, 1], [0, 1], [2, 1], [1, 2]]
    points, params = plan_items(landings, hop_order)[1]
    _exchange(link, ground, [ground.upload_mission(points, 0.0, params)])
    assert ground.upload.state is UploadState.ACCEPTED
    assert link.endpoint.mission_params == ((0.0, 4.0), (3.0, 4.0))
    _exchange(link, ground, [ground.send_command(Command.RUN_PLAN, (0,))])
    assert ground.command_state(Command.RUN_PLAN).result == Result.ACCEPTED
    route = fsw.gait
    assert isinstance(route, UploadedRoute)
    assert route.landing(1, 1).tolist() == pytest.approx([2.5, 2.6], abs=1e-4)
    assert route.landing(1, 2).tolist() == pytest.approx([3.0, 3.1], abs=1e-4)
    assert route.is_turn(1, [0, 0, 0]) and not route.is_turn(1, [0, 1, 0])
    assert not route.finished([1, 1, 1]) and route.finished([1, 2, 1])


def test_route_from_mission_refuses_items_that_make_no_hop_order():
    points = [HopPoint(1, 1), HopPoint(2, 2)]
    for params, why in ([((0, 4), (0, 4)), "rise"], [((0, 4), (1, 5)), "disagree"], [((0, 2), (2, 2)), "rise"],
                        [((0.5, 2), (1, 2)), "whole"]):
        with pytest.raises(ValueError, match=why):
            route_from_mission(3, 0, [0, 0], points, params)
    with pytest.raises(ValueError, match="no plan"):
        route_from_mission(3, 0, [0, 0], [], [])


def test_hop_to_refused_in_flight_and_unsigned_commands_never_run():
    key = SigningKey(bytes(range(32)))
    fsw, link, ground = _robot_and_ground(key)
    fsw.mode = "THRUSTING"
    _exchange(link, ground, [ground.hop_to(HopPoint(3.0, 4.0), 0.0)])
    assert ground.command_state(Command.HOP_TO).result == Result.DENIED
    assert any("THRUSTING" in text for _, text in ground.statustexts)
    fsw.mode = "GRIPPED"
    unsigned = GroundClient(MavlinkCodec(255, 190), 2)
    forged = GroundClient(MavlinkCodec(255, 190, SigningKey(bytes(32)), sign_outgoing=True), 2)
    for client in (unsigned, forged):
        assert link.handle(client.send_command(Command.HOLD), 0.0) == []
    assert not fsw.operator_holding
    assert link.endpoint.counters()["frames_rejected_signing"] == 2


def test_hop_to_reports_progress_then_exactly_one_final_ack():
    fsw, link, ground = _robot_and_ground()
    acks = []

    def deliver(frames):
        for frame in frames:
            ground.handle(frame, 0.0)
            acks.extend(m.result for m in ground.codec.decode(frame) if m.get_type() == "COMMAND_ACK")

    deliver(link.handle(ground.hop_to(HopPoint(3.0, 4.5), 0.0), 0.0))
    assert ground.command_state(Command.HOP_TO).state is CommandState.IN_PROGRESS
    for mode, progress in (("GRIPPED", None), ("RELEASING", 5), ("RELEASING", None), ("GRIP_ATTEMPT", 90)):
        fsw.mode = mode
        before = len(acks)
        deliver(link.after_step(None))
        assert (acks[before:] == [Result.IN_PROGRESS]) == (progress is not None)
        if progress is not None:
            assert ground.command_state(Command.HOP_TO).progress == progress
    fsw.mode = "SAFE"  # the grip attempts ran out
    deliver(link.after_step(None))
    deliver(link.after_step(None))
    assert ground.command_state(Command.HOP_TO).result == Result.FAILED
    assert acks.count(Result.FAILED) == 1 and acks[-1] == Result.FAILED
    # Landed and gripped: the final ACK is ACCEPTED.
    fsw.mode, fsw.aborted = "GRIPPED", False
    deliver(link.handle(ground.hop_to(HopPoint(3.0, 4.5), 1.0), 1.0))
    fsw.manual_target = None
    fsw.grip.state = "ENGAGED"
    deliver(link.after_step(None))
    assert ground.command_state(Command.HOP_TO).result == Result.ACCEPTED


def test_console_parses_commands_and_refuses_bad_ones():
    assert parse_command("hop_to", ["1.5", "2"]) == (Command.HOP_TO, (1.5, 2.0))
    assert parse_command("HOLD", []) == (Command.HOLD, ())
    assert parse_command("31199", ["1"]) == (31199, (1.0,))
    for name, arguments in (("hop_to", ["1"]), ("hold", ["1"]), ("jump", []), ("hop_to", ["a", "b"]),
                            ("hop_to", ["nan", "1"])):
        with pytest.raises(ValueError):
            parse_command(name, arguments)


@pytest.mark.parametrize("arguments", [["--from", "/nonexistent", "status"], ["--robots", "3", "cmd", "5", "hold"],
                                       ["--robots", "3", "cmd", "0", "hop_to", "1"],
                                       ["--robots", "3", "cmd", "x", "hold"], ["--key", "/nonexistent", "status"],
                                       ["--robots", "3", "cmd", "0", "fly"]])
def test_gcs_bad_input_is_one_line_and_exit_2(arguments):
    result = subprocess.run([*PYTHON, "gcs", *arguments], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert result.stderr.startswith("craterhaul gcs: "), result.stderr  # the command's name, not the word given


def test_gcs_bad_mission_files_and_timeouts_are_one_line_and_exit_2(tmp_path):
    binary, not_finite = tmp_path / "garbage.bin", tmp_path / "nan.csv"
    binary.write_bytes(bytes(range(256)) * 4)
    not_finite.write_text("x,y\n1,2\nnan,3\n")
    cases = {("mission", "upload", "0", str(binary)): "not text",
             ("mission", "upload", "0", str(not_finite)): "is not finite",
             ("--timeout", "-1", "status"): "--timeout -1: must be"}
    for arguments, expected in cases.items():
        result = subprocess.run([*PYTHON, "gcs", "--robots", "3", *arguments], capture_output=True, text=True,
                                timeout=60)
        assert result.returncode == 2 and expected in result.stderr, result.stdout + result.stderr
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_keygen_writes_a_private_key_and_never_overwrites(tmp_path):
    path = tmp_path / "mission.key"
    first = subprocess.run([*PYTHON, "gcs", "keygen", str(path)], capture_output=True, text=True, timeout=60)
    assert first.returncode == 0 and path.stat().st_mode & 0o777 == 0o600
    secret = path.read_text().strip()
    assert secret not in first.stdout + first.stderr  # only the fingerprint is shown
    again = subprocess.run([*PYTHON, "gcs", "keygen", str(path)], capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and path.read_text().strip() == secret


# ------------------------------------------------------------------------------------------------
# Real SIL processes


def _start_sil(profile: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*PYTHON, "sil", str(profile), "--out", str(out), "--quiet", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _gcs(out: Path, *arguments: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*PYTHON, "gcs", "--from", str(out), *arguments], capture_output=True, text=True,
                          timeout=timeout)


def _status(out: Path) -> list[dict]:
    result = _gcs(out, "status", "--json")
    return json.loads(result.stdout) if result.stdout.strip() else []


# A hang guard, not a duration: under two CPU hogs and a second test worker a realtime team took 48 s to come
# up (three robot processes importing and building their hop solvers), past the 60 s this guard once was.
HANG_GUARD_S = 300.0


def _wait_for_team(out: Path, sil: subprocess.Popen, timeout_s: float = HANG_GUARD_S) -> list[dict]:
    rows: list[dict] = []

    def team_on_the_console() -> bool:
        assert sil.poll() is None, sil.stdout.read()
        if not (out / "bus.json").exists():
            return False
        rows[:] = _status(out)  # a console process each time, which paces the polling
        return bool(rows) and all(row["link_age_s"] is not None and row["grip"] != "?" for row in rows)

    wait_for(team_on_the_console, "the team on the console", timeout_s, on_fail=lambda: log_tails(out / "logs"))
    return rows


def _stop(sil: subprocess.Popen) -> str:
    if sil.poll() is None:
        sil.send_signal(signal.SIGINT)
    output, _ = sil.communicate(timeout=30)
    return output


@pytest.mark.slow
def test_a_mission_commanded_by_hand_in_realtime(tmp_path):
    """HOLD, an operator HOP_TO, RESUME, a refused RELEASE, and unsigned/forged commands counted and ignored."""
    write_signing_key(tmp_path / "mission.key")
    write_signing_key(tmp_path / "other.key")
    profile = profile_copy(tmp_path, name="hand", mavlink='key_file = "mission.key"', time_limit_s="300.0")
    out = tmp_path / "run"
    sil = _start_sil(profile, out, "--realtime")
    try:
        _wait_for_team(out, sil)
        # Unsigned and forged: no answer, counted by the robot as signing rejections, not executed.
        for how in (["--unsigned"], ["--key", str(tmp_path / "other.key")]):
            refused = _gcs(out, *how, "--timeout", "2.5", "cmd", "2", "hold")
            assert refused.returncode == 1 and "HOLD NO ANSWER" in refused.stdout, refused.stdout + refused.stderr
        rows = _status(out)
        assert rows[2]["counters"]["frames_rejected_signing"] >= 2
        assert rows[2]["mode"] != "HOLD" and rows[2]["counters"]["commands_accepted"] == 0

        held = _gcs(out, "cmd", "all", "hold")
        assert held.returncode == 0, held.stdout + held.stderr
        assert held.stdout.count("HOLD ACCEPTED") == 3
        deadline = time.monotonic() + HANG_GUARD_S  # a robot mid-hop lands first, slowly on a busy machine
        rows = _status(out)
        while not all(row["mode"] == "HOLD" for row in rows):
            assert time.monotonic() < deadline, rows
            rows = _status(out)
        x, y, _ = rows[0]["position"]
        target = (round(x - 0.3, 2), round(y + 0.2, 2))
        hop = _gcs(out, "cmd", "0", "hop_to", str(target[0]), str(target[1]), timeout=120)
        assert hop.returncode == 0, hop.stdout + hop.stderr
        lines = hop.stdout.splitlines()
        assert "IN_PROGRESS" in lines[0] and lines[-1] == "robot 0: HOP_TO ACCEPTED"
        rows = _status(out)
        assert rows[0]["mode"] == "HOLD" and rows[0]["grip"] == "ENGAGED"
        assert abs(rows[0]["position"][0] - target[0]) < 0.1 and abs(rows[0]["position"][1] - target[1]) < 0.1
        assert all(row["mode"] == "HOLD" for row in rows[1:])  # the others never moved

        release = _gcs(out, "cmd", "1", "release")
        assert release.returncode == 1 and "RELEASE DENIED (release only as part of a hop" in release.stdout
        resumed = _gcs(out, "cmd", "all", "resume")
        assert resumed.returncode == 0 and resumed.stdout.count("RESUME ACCEPTED") == 3
        assert _status(out)[2]["counters"]["frames_rejected_signing"] == rows[2]["counters"]["frames_rejected_signing"]
    finally:
        output = _stop(sil)
    assert "NOT signed" not in output


@pytest.mark.slow
def test_every_command_is_answered_exactly_once(tmp_path):
    """One console on the bus sends every kind of command; each gets one final ACK, even after waiting."""
    from craterhaul.bus import Bus, BusConfig

    profile = profile_copy(tmp_path, name="once", mavlink="", time_limit_s="300.0")
    out = tmp_path / "run"
    sil = _start_sil(profile, out)
    try:
        _wait_for_team(out, sil)
        info = json.loads((out / "bus.json").read_text())
        with Bus(BusConfig.joining(info, "gcs"), announce=False) as bus:
            link = BusConsole(bus, TeamConsole(3))
            bus.wait_for_subscribers([bus.topics.mavlink_up(i) for i in range(3)], 5.0)
            # HOLD last: the team then stays put, so the climb cannot finish before the checks below.
            sent = [(Command.GRIP, ()), (Command.RELEASE, ()), (Command.RUN_PLAN, (0,)), (31199, ()),
                    (Command.RESUME, ()), (Command.HOLD, ())]
            for command_id, params in sent:
                results = link.command(range(3), command_id, params, timeout_s=10.0)
                assert all(result is not None for result in results.values()), (command_id, results)
            link.run_until(lambda: False, 1.5)  # late or duplicate answers would arrive now
            for view in link.console.views:
                assert {command: view.final_acks[command] for command, _ in sent} == \
                    {command: 1 for command, _ in sent}, view.final_acks
                assert all(client.command_state(c).state is CommandState.DONE
                           for client in link.console.clients for c, _ in sent)
            results = {c: link.console.command_result(0, c) for c, _ in sent}
            assert results[Command.RELEASE] == Result.DENIED and results[31199] == Result.UNSUPPORTED
            assert results[Command.RUN_PLAN] == Result.DENIED and results[Command.HOLD] == Result.ACCEPTED
            # A torn batch on the lockstep log's key (not our plant's): one line from the ground, the run goes on.
            bus.put(bus.topics.lockstep_log(), b"\x01\x02")
            # Payloads that are not what their keys carry: each is dropped with one line, the run goes on.
            bus.put(bus.topics.command(0), b'{"not": "an answer"}')
            status = RobotStatus(robot=2, time_s=0.0, mode="GRIPPED", grip_state="ENGAGED", hops_done=0,
                                 position=[0.0, 0.0, 0.0], position_sigma=[0.1, 0.1, 0.1])
            bus.put(bus.topics.command(0), encode(RobotOutput(ActuatorCommand(2, 10**9, [0.0, 0.0, 0.0]), status)))
            status.robot = 7  # no robot of this team
            bus.put(bus.topics.command(7), encode(RobotOutput(ActuatorCommand(7, 10**9, [0.0, 0.0, 0.0]), status)))
            forged = SensorFrame(robot=0, frame=10**9, time_s=0.0, imu_specific_force=[0.0, 0.0, 0.0], spine_load_n=0.0,
                                 tether_tension_n=0.0, tether_direction=[1.0, 0.0], contact=True)
            bus.put(bus.topics.sensor(1), encode(RobotInput(sensors=forged, peers=[status])))
            bus.put(bus.topics.sensor(1), b"[1, 2]")
            bus.put(bus.topics.control(), b"not a control")
        listed = _gcs(out, "params", "0")
        assert listed.returncode == 0 and {"HOP_SETTLE_S", "HOP_ATTEMPTS", "ROBOT_ID"} <= set(listed.stdout.split())
        changed = _gcs(out, "params", "1", "hop_settle_s", "0.5")
        assert changed.returncode == 0 and changed.stdout.strip() == "robot 1: HOP_SETTLE_S = 0.5"
        refused = _gcs(out, "params", "1", "HOP_SETTLE_S", "99")
        assert refused.returncode == 1 and "refused" in refused.stdout and "HOP_SETTLE_S = 0.5" in refused.stdout
        unknown = _gcs(out, "--timeout", "2", "params", "1", "NO_SUCH_PARAM")
        assert unknown.returncode == 1 and "NO_SUCH_PARAM: no such parameter (the robot answers" in unknown.stdout
    finally:
        output = _stop(sil)
    assert "NOT signed" in output  # an unsigned profile says so
    assert output.count("ground: lockstep log: record header cut off at byte 0 of 2; batch dropped") == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["lockstep_log_batches_dropped"] == 1
    # The team held: the robots' statuses and what the console heard over MAVLink say the same Mode word.
    assert summary["final_modes"] == {robot: report["mode"] for robot, report in summary["mavlink"]["robots"].items()}
    assert set(summary["final_modes"].values()) == {"HOLD"}
    # The ground reads the plant's copy: the malformed answer and the one on robot 7's key it always reads; the
    # well-formed one for robot 2 only if no later answer of robot 0 follows it in the same batch (it then needs
    # no status of it).
    assert summary["bad_messages_not_judged"] in (2, 3)
    assert "/command/0: RobotOutput: Object missing required field `command`; not judged" in output
    plant_log = (out / "logs" / "plant.log").read_text()
    assert "/command/0: RobotOutput: Object missing required field `command`; dropped" in plant_log
    assert "/command/0: an answer for robot 2 (status of robot 2); dropped" in plant_log
    assert "/command/7: an answer for robot 7 (status of robot 7); dropped" in plant_log
    assert '"bad_answers": 3' in plant_log
    assert "robot 1: " in (robot_log := (out / "logs" / "robot_1.log").read_text())
    assert "/sensor/1: RobotInput: Expected `object`, got `array`; dropped" in robot_log
    assert f"/sensor/1: frame {10**9} for robot 0 after frame" in robot_log


@pytest.mark.slow
def test_a_standard_mavlink_client_sees_every_robot_and_commands_one(tmp_path):
    from pymavlink import mavutil

    key = write_signing_key(tmp_path / "mission.key")
    profile = profile_copy(tmp_path, name="bridge", mavlink='key_file = "mission.key"', time_limit_s="300.0")
    port = free_udp_port()
    client = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250, source_component=190)
    out = tmp_path / "run"
    sil = _start_sil(profile, out, "--mavlink-out", f"udpout:127.0.0.1:{port}")
    seen: dict[int, set[str]] = {}
    acks = []
    sent_at = None
    try:
        deadline = time.monotonic() + HANG_GUARD_S  # the team's start-up included
        while time.monotonic() < deadline and sil.poll() is None:
            message = client.recv_match(blocking=True, timeout=0.5)
            if message is None:
                continue
            seen.setdefault(message.get_srcSystem(), set()).add(message.get_type())
            if message.get_type() == "COMMAND_ACK" and message.target_system == 250:
                acks.append((message.get_srcSystem(), message.command, message.result))
            if sent_at is None and all({"HEARTBEAT", "LOCAL_POSITION_NED"} <= seen.get(s, set()) for s in (1, 2, 3)):
                # Unsigned first: the bridge must stop it (it never signs for the peer); then signed.
                client.mav.command_long_send(2, 1, int(Command.ABORT), 0, 0, 0, 0, 0, 0, 0, 0)
                client.setup_signing(key.secret, sign_outgoing=True)
                client.mav.command_long_send(2, 1, int(Command.HOLD), 0, 0, 0, 0, 0, 0, 0, 0)
                sent_at = time.monotonic()
            # Once the HOLD's answer is in, a little longer for any answer the ABORT should never get; on a
            # starved machine the answer may take long (the loop's deadline is the hang guard).
            if sent_at is not None and acks and time.monotonic() - sent_at > 3.0:
                break
    finally:
        _stop(sil)
        client.close()
    assert all({"HEARTBEAT", "LOCAL_POSITION_NED"} <= seen.get(system, set()) for system in (1, 2, 3)), seen
    assert acks == [(2, int(Command.HOLD), int(Result.ACCEPTED))]  # the signed HOLD only, answered once
    bridge = json.loads((out / "summary.json").read_text())["mavlink"]["bridge"]
    assert bridge["rejected_unsigned"] == 1 and bridge["frames_up"] == 1


@pytest.mark.slow
def test_the_ground_uploads_its_plan_and_the_robots_fly_it(crater_plan_run):
    """The crater traverse, signed, with plan upload, cut to 40 s of sim time (the session's shared run)."""
    result, out = crater_plan_run.result, crater_plan_run.out
    assert result.returncode == 1, result.stdout + result.stderr  # the short time limit ends it
    summary = crater_plan_run.summary
    modes = {*summary["final_modes"].values(), *(robot["mode"] for robot in summary["mavlink"]["robots"].values())}
    assert modes <= set(Mode), modes  # one vocabulary in summary.json: the executive's modes, not MAVLink's
    report = summary["mavlink"]["plan_upload"]
    assert report["ok"] and set(report["uploads"].values()) == {"accepted"}, report
    assert set(report["run_plan"].values()) == {"ACCEPTED"}
    assert summary["hops"] >= 6 and summary["failed_grips"] == 0
    plan = json.loads((out / "plan.json").read_text())
    flown = []
    with open(crater_plan_run.mcap, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            if channel.topic.startswith("command/"):
                flown += [text for _, text in json.loads(message.data)["events"] if " to [" in text]
    expected = []
    for robot, index in plan["hop_order"][:6]:
        x, y = plan["landings"][robot][index]
        expected.append(f"robot {robot}: hop {index} to [{x:.2f}, {y:.2f}]")
    assert flown[:6] == expected
