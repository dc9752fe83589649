"""The multi-process SIL, for real: separate processes over Zenoh on loopback (and across namespaces)."""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from conftest import (
    PROFILES,
    PYTHON,
    ROOT,
    half_descent,
    lockstep_payloads,
    log_tails,
    profile_copy,
    run_sil,
    start_cli,
    start_team,
    stop_all,
    text_of,
    wait_for,
)
from mcap.reader import make_reader

from craterhaul.app.commands.sil import free_port, free_ports
from craterhaul.bus import PACE_WINDOW_FRAMES

pytestmark = pytest.mark.slow


def _ours_running(mission_key: str) -> list[str]:
    result = subprocess.run(["pgrep", "-af", f"mission-key {mission_key}"], capture_output=True, text=True)
    return [line for line in result.stdout.splitlines() if "pgrep" not in line]


def _messages_so_far(path: Path) -> int:
    """How many messages a recording still being written holds (the non-seeking reader, up to its break)."""
    from mcap.stream_reader import StreamReader

    count = 0
    try:
        with open(path, "rb") as stream:
            for record in StreamReader(stream, skip_magic=False).records:
                count += type(record).__name__ == "Message"
    except Exception:  # noqa: BLE001 - not there yet, or cut where the writer is: what came so far counts
        pass
    return count


def test_sil_climb_matches_the_in_process_run(descent_run):
    from craterhaul.app.mission import run_mission
    from craterhaul.profile import load_profile

    sil = descent_run.result
    assert sil.returncode == 0, sil.stdout + sil.stderr
    # The summary `simulate` writes as summary.json (without its process start and figures).
    in_process = run_mission(load_profile(descent_run.profile)).summary
    multi = descent_run.summary
    assert multi["success"] and in_process["success"]
    assert multi["hops"] == in_process["hops"]
    distance = sum((a - b) ** 2 for a, b in zip(multi["payload_final"], in_process["payload_final"], strict=True))
    assert distance**0.5 < 0.05
    with open(descent_run.mcap, "rb") as stream:
        summary = make_reader(stream).get_summary()
    topics = {channel.topic for channel in summary.channels.values()}
    assert {"truth", "sensor/0", "command/2", "mavlink/down/0/HEARTBEAT", "mavlink/down/1/LOCAL_POSITION_NED"} <= topics
    assert all(summary.schemas[c.schema_id].encoding == "jsonschema" for c in summary.channels.values())


def test_with_a_command_delay_the_sil_reproduces_the_in_process_run_exactly(short_climb_runs):
    """Two frames in flight in the SIL, one delay line in process: the same world, to the bit."""
    from craterhaul.app.mission import run_mission
    from craterhaul.profile import load_profile

    run = short_climb_runs(1)
    assert load_profile(run.profile).simulation.command_delay_frames == 1
    in_process = run_mission(load_profile(run.profile), record_every=10)
    assert run.result.returncode == 1, run.result.stdout + run.result.stderr  # the time limit ends it
    truths = {}
    with open(run.mcap, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            if channel.topic == "truth":
                truth = json.loads(message.data)
                truths[truth["frame"]] = truth
    compared = 0
    for time_s, payload, robots in zip(in_process.times, in_process.payload_positions,
                                       in_process.robot_positions, strict=True):
        frame = round(time_s / 0.02)
        if frame in truths:
            assert truths[frame]["payload_position"] == payload.tolist(), frame
            assert truths[frame]["robot_positions"] == robots.tolist(), frame
            compared += 1
    assert compared >= 55
    plant_log = (run.out / "logs" / "plant.log").read_text()
    stats = json.loads(next(line for line in plant_log.splitlines() if line.startswith("plant-stats "))[12:])
    assert stats["lost_frames"] == 0 and stats["repeated_replies"] == 0


@pytest.mark.parametrize("delay", [0, 1])
def test_two_lockstep_runs_with_the_same_seed_record_identical_payloads(tmp_path, short_climb_runs, delay):
    """The run ends on the frame the ground names (the frame it judged the end at plus the pace window), so
    the trailing frames are the same too: every lockstep channel byte for byte, the same counts. The first
    run is the session's shared one (other tests read it too), the second this test's own."""
    shared = short_climb_runs(delay)
    again = run_sil(shared.profile, tmp_path / "again")
    runs, summaries = [], []
    for result, out in ((shared.result, shared.out), (again, tmp_path / "again")):
        assert result.returncode == 1, result.stdout + result.stderr  # the time limit ends it: a failure
        runs.append(lockstep_payloads(out / "run.mcap"))
        summaries.append(json.loads((out / "summary.json").read_text()))
    first, second = runs
    assert set(first) == set(second) and len(first) == 7
    # A lockstep batch that never reached the ground shows as frames missing from one log (truths_missed; the
    # ground's WARNING names them): said with the counts, as it is the recording that lost them.
    said = [[line for line in result.stderr.splitlines() if "WARNING: truths" in line or "batch dropped" in line]
            for result in (shared.result, again)]
    missed = [summary.get("truths_missed") for summary in summaries]
    assert {topic: len(payloads) for topic, payloads in first.items()} == {
        topic: len(payloads) for topic, payloads in second.items()}, (missed, said)
    for topic in first:
        assert len(first[topic]) > 600
        assert first[topic] == second[topic], topic
    assert summaries[0]["end"] == summaries[1]["end"] == "time limit"
    assert summaries[0]["final_frame"] == summaries[1]["final_frame"] == 600
    assert summaries[0]["lockstep"]["plant"]["last_frame"] == 600 + PACE_WINDOW_FRAMES


# The plant's process with a bus that loses one lockstep log batch (its 4th) the first time it is put, as
# Zenoh once did under load (docs/bus.md): what reaches the ground is every batch but that one, until asked.
_PLANT_LOSING_A_BATCH = """
import sys

import sim_hil.node as node

flush, lost = node.LockstepLog.flush, []


class Nowhere:
    def put(self, *args, **kwargs):
        lost.append(args[0])


def flush_losing_one(self):
    if self._records and self.sequence == 3 and not lost:
        bus, self._bus = self._bus, Nowhere()
        try:
            flush(self)
        finally:
            self._bus = bus
        return
    flush(self)


node.LockstepLog.flush = flush_losing_one
from craterhaul.app.cli import main

sys.exit(main(sys.argv[1:]))
"""


def test_a_lockstep_batch_lost_on_the_bus_is_sent_again_and_the_log_has_every_frame(tmp_path):
    from craterhaul.app.commands.sil import explicit_mesh, free_port

    profile = profile_copy(tmp_path, time_limit_s="3.0")
    port, key = free_port(), f"lose{os.getpid()}"
    _, mesh = explicit_mesh(["plant", "ground", "robot/0", "robot/1", "robot/2"], port)
    common = ["--port", str(port), "--mission-key", key]
    plant = subprocess.Popen([PYTHON[0], "-c", _PLANT_LOSING_A_BATCH, "plant", str(profile), *common, *mesh["plant"]],
                             stdout=open(tmp_path / "plant.log", "wb"), stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, cwd=ROOT)
    processes = {"plant": plant}
    for robot in range(3):
        processes[f"robot{robot}"] = start_cli(["fsw", str(profile), "--robot", str(robot), *common,
                                                *mesh[f"robot/{robot}"]], tmp_path / f"robot{robot}.log")
    processes["ground"] = start_cli(["ground", str(profile), "--out", str(tmp_path / "out"), *common,
                                     *mesh["ground"]], tmp_path / "ground.log")
    try:
        assert processes["ground"].wait(timeout=300) == 1, log_tails(tmp_path)  # the time limit ends it
    finally:
        stop_all(processes.values())
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["end"] == "time limit", log_tails(tmp_path)
    assert summary["lockstep_log_resend_requests"] >= 1 and summary["lockstep"]["plant"]["log_batches_resent"] >= 1
    assert summary["truths_missed"] == 0  # the lost batch came again, in its turn
    with open(tmp_path / "out" / "run.mcap", "rb") as stream:
        frames = [json.loads(message.data)["frame"] for _, channel, message in
                  make_reader(stream).iter_messages(log_time_order=False) if channel.topic == "truth"]
    assert frames == list(range(len(frames))) and frames[-1] >= 150, frames[:40]


@pytest.mark.parametrize("delay", [0, 1])
def test_killing_a_robot_mid_climb_the_others_hold_and_the_run_fails_cleanly(tmp_path, delay):
    # With a command delay the plant has two frames in flight when the robot dies.
    profile = profile_copy(tmp_path, command_delay_frames=str(delay))
    processes = start_team(profile, tmp_path, f"kill{os.getpid()}_{delay}", tmp_path / "out")
    try:
        # Wait for the climb to be under way (hops reported on the ground's progress line).
        wait_for(lambda: any(int(hops) >= 4 for hops in re.findall(r"hops +(\d+)", text_of(tmp_path / "ground.log"))),
                 "the climb under way", 120, lambda: log_tails(tmp_path), every_s=0.2)
        killed_at = time.time()
        processes["robot1"].send_signal(signal.SIGKILL)
        assert processes["ground"].wait(timeout=120) == 1
    finally:
        stop_all(processes.values())
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["success"] is False and summary["robots_lost"] == [1]
    # Seen after the kill (how soon, in sim time, is issue 16's campaign figure, not a stopwatch here).
    assert summary["loss_detected_unix_s"]["1"] >= killed_at
    assert summary["payload_y_at_loss"] - summary["payload_lowest_y_after_loss"] < 0.5
    # The survivors went to HOLD: gripped, no hop.
    assert summary["final_modes"]["0"] == "HOLD" and summary["final_modes"]["2"] == "HOLD"
    # The lockstep held for it, then lost it; the plant stopped on the frame the ground named, not minutes on.
    lockstep = summary["lockstep"]
    # (Under heavy load a link may also drop and re-form: a gone and back of its own, or a batch lost with it.)
    lost = [e for e in lockstep["events"] if e["event"] == "lost"]
    assert [e["robot"] for e in lost] == [1] and lockstep["events"][-1]["event"] == "end"
    assert summary["end"] == "robot lost"
    lost_frame = lost[0]["frame"]
    # Judged from the first frame stepped without it, for sil.loss_watch_s (5 s: 250 frames, give or take the
    # rounding of the sim time).
    assert abs(summary["final_frame"] - (lost_frame + 1) - 250) <= 1
    assert lockstep["plant"]["last_frame"] == summary["final_frame"] + PACE_WINDOW_FRAMES


_SILENT_TEAM = """
import sys, time
from craterhaul.bus import Bus, BusConfig, robot_role
with Bus(BusConfig.for_process("plant", int(sys.argv[1]), sys.argv[2])) as bus:
    control = bus.subscribe(bus.topics.control())  # the ground waits for the plant's control subscriber
    tokens = [bus.session.liveliness().declare_token(bus.topics.alive(robot_role(i))) for i in range(3)]
    print("ready", flush=True)
    time.sleep(60)
"""


def test_a_plant_that_is_alive_but_sends_no_frames_ends_the_run_in_failure(tmp_path, monkeypatch):
    """The bus links are broken (the plant and the team are on the bus, no truth comes): one line, a
    failed summary, no hang."""
    import ground.node
    from craterhaul.bus import BusConfig
    from craterhaul.profile import load_profile

    monkeypatch.setattr(ground.node, "PLANT_SILENCE_S", 1.0)
    port, key = free_port(), f"silent{os.getpid()}"
    team = subprocess.Popen([*PYTHON[:1], "-c", _SILENT_TEAM, str(port), key], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT, stdin=subprocess.DEVNULL)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert team.stdout.readline().strip() == "ready"
        result = ground.node.run_ground_node(load_profile(PROFILES / "climb_up_15deg.toml"),
                                             BusConfig.for_process("ground", port, key), tmp_path, progress=False)
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        team.kill()
        team.wait(timeout=10)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert result == 1 and summary["success"] is False
    assert summary["end"] == "plant silent"  # not the 60 s wait for the team: no hang
    # The plant may wait sil.robot_lost_after_s (6 s) for a robot on top of the silence the ground allows.
    assert summary["end_message"] == "no frames from the plant for 7 s"


@pytest.mark.parametrize("how", ["sigterm", "ctrl-c"])
def test_sigterm_or_ctrl_c_stops_every_process_and_leaves_a_finished_log(tmp_path, how):
    profile = PROFILES / "climb_up_15deg.toml"
    # In a session of its own, so that Ctrl-C can be sent the way a terminal does: to the whole group.
    sil = subprocess.Popen([*PYTHON, "sil", str(profile), "--out", str(tmp_path), "--quiet"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
                           start_new_session=True)
    key = f"m{sil.pid}"
    # Let the mission run a while: until the recording being written holds a few hundred messages.
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and _messages_so_far(tmp_path / "run.mcap") < 300:
        time.sleep(0.2)
    assert len(_ours_running(key)) == 5  # plant, 3 robots, ground
    if how == "sigterm":
        sil.send_signal(signal.SIGTERM)
    else:
        os.killpg(sil.pid, signal.SIGINT)
    # A deadline against a hang, not a duration: the ground finishing its log (below) is what shows a
    # clean stop; one killed after the grace period leaves no finished file.
    sil.wait(timeout=60)
    assert sil.returncode == (143 if how == "sigterm" else 130)
    assert _ours_running(key) == []
    with open(tmp_path / "run.mcap", "rb") as stream:
        summary = make_reader(stream).get_summary()  # the seeking reader: needs a finished file
    assert summary is not None and summary.statistics.message_count > 100
    # Stopped by the operator: not a mission that lost its team.
    result = json.loads((tmp_path / "summary.json").read_text())
    assert result["robots_lost"] == [] and result["end"].startswith("interrupted") and result["success"] is False
    assert b"LOST" not in sil.stderr.read()


@functools.cache  # asked by the skip's condition and its reason: one probe
def _netns_available() -> str | None:
    if shutil.which("ip") is None:
        return "no ip command"
    if os.geteuid() != 0:
        return "not root"
    # A name of this process's own: both xdist workers collect this module at once, and with one shared name the
    # loser's "File exists" skipped the test (seen in hog runs: 1 skipped).
    name = f"chprobe{os.getpid()}"
    probe = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"the machine refuses network namespaces ({probe.stderr.strip()})"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return None


@pytest.mark.skipif(_netns_available() is not None, reason=str(_netns_available()))
def test_robots_in_network_namespaces_climb_across_a_real_network(tmp_path):
    """Each robot in its own namespace behind a veth pair: the team really crosses a network."""
    tag = f"{os.getpid() % 10000}"
    # A subnet of this session's own: two suites at once on one machine must not give two veths one address.
    net = f"10.{100 + os.getpid() % 150}"
    namespaces, links = [], []

    def ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True)

    processes: list[subprocess.Popen] = []
    try:
        subprocess.run(["sysctl", "-qw", "net.ipv4.ip_forward=1"], check=True, capture_output=True)
        for robot in range(3):
            ns, host_end, robot_end = f"ch{tag}r{robot}", f"ch{tag}h{robot}", f"ch{tag}n{robot}"
            ip("netns", "add", ns)
            namespaces.append(ns)
            ip("link", "add", host_end, "type", "veth", "peer", "name", robot_end)
            links.append(host_end)
            ip("link", "set", robot_end, "netns", ns)
            ip("addr", "add", f"{net}.{robot}.1/24", "dev", host_end)
            ip("link", "set", host_end, "up")
            ip("netns", "exec", ns, "ip", "addr", "add", f"{net}.{robot}.2/24", "dev", robot_end)
            ip("netns", "exec", ns, "ip", "link", "set", robot_end, "up")
            ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
            ip("netns", "exec", ns, "ip", "route", "add", "default", "via", f"{net}.{robot}.1")
        profile = half_descent(tmp_path)  # a whole mission, to its goal: what crosses the network is the point
        # An explicit mesh across the network, as `craterhaul sil` links its processes on one host: each
        # process listens on an address of its own and links to every process before it (plant, ground,
        # robot 0, 1, 2); the plant listens on the host's end of every robot's link.
        port, ground_port, key = *free_ports(2), f"netns{tag}"
        robot_ports = [7500 + robot for robot in range(3)]  # each robot has a namespace of its own
        ground_at = f"tcp/{net}.0.1:{ground_port}"
        plant_listen = [a for robot in range(3) for a in ("--listen", f"tcp/{net}.{robot}.1:{port}")]
        processes.append(start_cli(["plant", str(profile), "--port", str(port), "--mission-key", key, "--no-gossip",
                                 *plant_listen], tmp_path / "plant.log"))
        ground = start_cli(["ground", str(profile), "--out", str(tmp_path / "out"), "--mission-key", key, "--no-gossip",
                         "--listen", ground_at, "--connect", f"tcp/{net}.0.1:{port}"], tmp_path / "ground.log")
        processes.append(ground)
        for robot in range(3):
            earlier = [f"tcp/{net}.{other}.2:{robot_ports[other]}" for other in range(robot)]
            links = [a for at in (f"tcp/{net}.{robot}.1:{port}", ground_at, *earlier) for a in ("--connect", at)]
            command = ["ip", "netns", "exec", namespaces[robot], *PYTHON, "fsw", str(profile), "--robot", str(robot),
                       "--mission-key", key, "--no-gossip", "--listen", f"tcp/{net}.{robot}.2:{robot_ports[robot]}",
                       *links]
            processes.append(subprocess.Popen(command, stdout=open(tmp_path / f"robot{robot}.log", "wb"),
                                              stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL))
        assert ground.wait(timeout=600) == 0, log_tails(tmp_path)
        summary = json.loads((tmp_path / "out" / "summary.json").read_text())
        assert summary["success"] and summary["max_released_at_once"] == 1
    finally:
        stop_all(processes)
        for ns in namespaces:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        for link in links:
            subprocess.run(["ip", "link", "del", link], capture_output=True)


def _one_line_exit_2(arguments: list[str], expected: str) -> None:
    result = subprocess.run([*PYTHON, *arguments], capture_output=True, text=True, timeout=60, cwd=ROOT,
                            stdin=subprocess.DEVNULL)
    lines = [line for line in result.stderr.splitlines() if "WARNING" not in line]
    assert result.returncode == 2 and len(lines) == 1 and expected in lines[0], result.stderr


def test_sil_refuses_a_taken_port_a_missing_key_and_a_bad_bridge_before_starting_anything(tmp_path):
    import socket

    out = tmp_path / "out"
    missing_key = tmp_path / "nokey.toml"
    missing_key.write_text((PROFILES / "climb_up_15deg.toml").read_text() + '\n[mavlink]\nkey_file = "no_such.key"\n')
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        _one_line_exit_2(["sil", str(PROFILES / "climb_up_15deg.toml"), "--out", str(out), "--port", str(port)],
                         f"--port {port}: cannot listen on 127.0.0.1 (address already in use)")
    _one_line_exit_2(["sil", str(PROFILES / "climb_up_15deg.toml"), "--out", str(out), "--port", "70000"],
                     "--port 70000: must be 1-65535")
    _one_line_exit_2(["sil", str(missing_key), "--out", str(out)], "[mavlink] key_file: signing key file")
    _one_line_exit_2(["sil", str(PROFILES / "climb_up_15deg.toml"), "--out", str(out), "--mavlink-out", "bad"],
                     "--mavlink-out 'bad': a pymavlink connection string")
    _one_line_exit_2(["ground", str(PROFILES / "climb_up_15deg.toml"), "--out", str(out), "--mavlink-out", "bad"],
                     "--mavlink-out 'bad': a pymavlink connection string")
    assert not out.exists()  # nothing started, nothing written


def test_a_process_that_stops_on_bad_input_ends_the_sil_at_once_naming_it(tmp_path, monkeypatch):
    """A port taken between choosing it and binding it: the robot says so, and the run does not wait for it."""
    import argparse
    import socket

    from craterhaul.app.commands import sil
    from craterhaul.errors import UserError

    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    taken_endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
    choose = sil.explicit_mesh

    def mesh_with_a_taken_port(roles, port):
        endpoints, mesh = choose(roles, port)
        mesh["robot/1"][mesh["robot/1"].index("--listen") + 1] = taken_endpoint
        return endpoints, mesh

    monkeypatch.setattr(sil, "explicit_mesh", mesh_with_a_taken_port)
    args = argparse.Namespace(profile=str(PROFILES / "climb_up_15deg.toml"), out=str(tmp_path / "out"),
                              realtime=False, port=0, quiet=True, mavlink_out="", mavlink_unsigned_gcs=False,
                              foxglove=None)
    try:
        expected = f"robot/1 stopped on bad input: .*{taken_endpoint}: address already in use"
        with pytest.raises(UserError, match=expected):
            sil.run(args)
    finally:
        taken.close()
    # The ground left when told, before the kill: its log is a finished file (the seeking reader needs one),
    # and its summary says it was stopped before the start (after its own 60 s wait for the team it would
    # write none).
    with open(tmp_path / "out" / "run.mcap", "rb") as stream:
        assert make_reader(stream).get_summary() is not None
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["end"] == "interrupted before the start"


def test_the_sils_ports_are_free_different_and_outside_the_kernels_ephemeral_range():
    """No process's outgoing connection can take a port the SIL chose before its child listens on it."""
    import socket

    from craterhaul.app.commands.sil import _ephemeral_range

    low, high = _ephemeral_range()
    ports = free_ports(8)
    assert len(set(ports)) == 8 and not any(low <= port <= high for port in ports), (ports, low, high)
    for port in ports:
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", port))  # free: nothing of the choosing is left holding it


def test_the_mesh_never_hands_the_plants_port_to_another_process(monkeypatch):
    """The plant's port is chosen first and its probe closed before the mesh is drawn: a draw that offers it again
    (here, first) must pass it by, or a robot fails to listen with "address already in use" (seen under load)."""
    from craterhaul.app.commands import sil

    plant_port = sil.free_port()
    draw = sil._port_draw.sample
    monkeypatch.setattr(sil._port_draw, "sample", lambda population, k: [plant_port, *draw(population, k)])
    endpoints, _ = sil.explicit_mesh(["plant", "ground", "robot/0", "robot/1"], plant_port)
    ports = [int(endpoint.rsplit(":", 1)[1]) for endpoint in endpoints.values()]
    assert ports[0] == plant_port and len(set(ports)) == 4, endpoints


def test_a_port_whose_last_connections_linger_in_time_wait_is_free_to_run_on_again():
    """Rerunning `sil --port P` straight after a run: Zenoh can listen there, so the check must agree."""
    import socket

    from craterhaul.app.commands.sil import _check_port_free

    with socket.socket() as listener:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as Zenoh's listener does
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        port = listener.getsockname()[1]
        client = socket.create_connection(("127.0.0.1", port))
        server, _ = listener.accept()
        server.close()  # the side that closes first keeps the port in TIME_WAIT
        client.close()
    _check_port_free(port)  # no error
