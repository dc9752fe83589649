"""How a run ends (issue 16): a hung robot that comes back, every ending's name, message and exit code."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from conftest import (
    HALF_DESCENT_HOPS,
    PROFILES,
    PYTHON,
    ROOT,
    lockstep_payloads,
    log_tails,
    start_team,
    stop_all,
    text_of,
    wait_for,
)

from craterhaul.app.commands.sil import free_port
from craterhaul.messages import PlantTruth, RobotStatus
from craterhaul.modes import GripState, Mode
from craterhaul.profile import load_profile
from ground.judge import ENDINGS


@pytest.mark.slow
def test_a_robot_hung_for_3_s_mid_descent_the_team_holds_resumes_and_the_mission_succeeds(tmp_path, descent_run):
    profile = descent_run.profile  # the climb down to its halfway goal; its calm run is the session's shared one
    processes = start_team(profile, tmp_path, f"hang{os.getpid()}", tmp_path / "out")
    tails = lambda: log_tails(tmp_path)  # noqa: E731
    try:
        wait_for(lambda: any(int(h) >= 6 for h in re.findall(r"hops +(\d+)", text_of(tmp_path / "ground.log"))),
                 "the climb under way", on_fail=tails)
        processes["robot1"].send_signal(signal.SIGSTOP)
        # The lease drops it from the bus: the plant holds the lockstep for it.
        wait_for(lambda: "robot 1 gone from the bus" in text_of(tmp_path / "plant.log"), "the plant holding",
                 on_fail=tails)
        time.sleep(3.0)  # the scenario: a robot hung for 3 s (not a wait for anything)
        processes["robot1"].send_signal(signal.SIGCONT)
        assert processes["ground"].wait(timeout=300) == 0, tails()
    finally:
        stop_all(processes.values())
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["success"] is True and summary["end"] == "complete" and summary["hops"] == HALF_DESCENT_HOPS
    assert summary["robots_lost"] == []
    lockstep = summary["lockstep"]
    plant = lockstep["plant"]
    # (Under heavy load another link may drop and re-form too: more departures, each one back.)
    assert plant["departures"] >= 1 and plant["robots_lost"] == 0
    # Every departure came back (the plant looks at the team again once the answers are in: 9c02866).
    assert plant["returns"] == plant["departures"]
    # Whether a frame had to go again depends on when the stop fell (a robot that had answered its frame owes
    # none), so no count of resends is asserted: the byte-for-byte equality below shows nothing was lost.
    robots = lockstep["robots"]
    assert all(robots[str(i)]["frames"] == plant["last_frame"] and robots[str(i)]["frame_gaps"] == 0 for i in range(3))
    robot_1 = [e["event"] for e in lockstep["events"] if e.get("robot") == 1]
    assert robot_1[:2] == ["gone", "back"] and "lost" not in robot_1 and lockstep["events"][-1]["event"] == "end"
    assert "robot 1 back at frame" in text_of(tmp_path / "ground.log")
    # The world froze while it was gone: the run records what a run without the hang records, byte for byte.
    calm = descent_run.result
    assert calm.returncode == 0, calm.stdout + calm.stderr
    hung = lockstep_payloads(tmp_path / "out" / "run.mcap")
    assert hung == lockstep_payloads(descent_run.mcap) and len(hung) == 7


def _truth(frame: int, payload_speed: float = 0.0) -> PlantTruth:
    return PlantTruth(frame=frame, time_s=frame * 0.02, robot_positions=[], robot_velocities=[],
                      payload_position=[3.0, 8.4, 0.0], payload_velocity=[payload_speed, 0.0, 0.0], payload_phi=0.0,
                      hold=[True, True, True], tensions_n=[], grip_loads_n=[], capacities_n=[])


def _statuses(mode: Mode) -> dict[int, RobotStatus]:
    return {i: RobotStatus(robot=i, time_s=0.0, mode=mode, grip_state=GripState.ENGAGED, position=[0.0, 0.0, 0.0],
                           position_sigma=[0.1, 0.1, 0.1], hops_done=22) for i in range(3)}


def test_a_robot_lost_after_every_robot_was_done_leaves_the_mission_complete():
    from ground.node import Judging

    profile = load_profile(PROFILES / "climb_up_15deg.toml")
    judging = Judging(profile)
    done = _statuses(Mode.DONE)
    judging.observe([(_truth(k), done, frozenset()) for k in range(10)])
    assert judging.judge.finished and not judging.judge.over
    # Robot 1 is lost while the payload settles: noted, and the mission still completes.
    judging.observe([(_truth(k), {i: s for i, s in done.items() if i != 1}, frozenset({1})) for k in range(10, 200)])
    assert judging.judge.over and judging.judge.reason == "complete"
    assert judging.lost_after_complete == {1} and judging.loss_time_s is None


def test_a_robot_lost_mid_mission_ends_it_after_the_loss_watch():
    from ground.node import Judging

    profile = load_profile(PROFILES / "climb_up_15deg.toml")
    judging = Judging(profile)
    gripped = _statuses(Mode.GRIPPED)
    survivors = {i: s for i, s in gripped.items() if i != 1}
    judging.observe([(_truth(k), gripped, frozenset()) for k in range(10)])
    judging.observe([(_truth(k), survivors, frozenset({1})) for k in range(10, 1000)])
    assert judging.judge.over and judging.judge.reason == "robot lost"
    assert judging.loss_time_s == pytest.approx(10 * 0.02)
    assert judging.final.time_s - judging.loss_time_s == pytest.approx(profile.sil.loss_watch_s)


_ROBOT_THAT_LEAVES = """
import sys
from craterhaul.bus import Bus, BusConfig, robot_role
with Bus(BusConfig.for_process("plant", int(sys.argv[1]), sys.argv[2])) as bus:
    control = bus.subscribe(bus.topics.control())
    token = bus.session.liveliness().declare_token(bus.topics.alive(robot_role(2)))
    presence = bus.presence()
    assert presence.wait_for(["ground"], 60.0)
    token.undeclare()  # robot 2 leaves before the team is complete
    print("left", flush=True)
    assert control.recv(timeout_s=60.0) is not None  # the ground's stop
"""


def test_a_robot_lost_before_the_start_ends_the_run_at_once(tmp_path):
    """Not after the 60 s wait for the team: the robot was seen and stayed away, so the ground ends the run."""
    import ground.node
    from craterhaul.bus import BusConfig

    port, key = free_port(), f"before{os.getpid()}"
    team = subprocess.Popen([sys.executable, "-c", _ROBOT_THAT_LEAVES, str(port), key], stdout=subprocess.PIPE,
                            text=True, cwd=ROOT, stdin=subprocess.DEVNULL)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = ground.node.run_ground_node(load_profile(PROFILES / "climb_up_15deg.toml"),
                                             BusConfig.for_process("ground", port, key), tmp_path, progress=False)
        assert team.wait(timeout=60) == 0  # it got the ground's stop
    finally:
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
        if team.poll() is None:
            team.kill()
            team.wait(timeout=10)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert result == 1 and summary["success"] is False
    assert summary["end"] == "robot lost before start" and summary["robots_lost"] == [2]
    assert "robot 2 left the bus before the start" in summary["end_message"]


@pytest.mark.slow
def test_a_killed_ground_station_ends_the_sil_with_a_summary_saying_so(tmp_path):
    sil = subprocess.Popen([*PYTHON, "sil", str(PROFILES / "climb_up_15deg.toml"), "--out", str(tmp_path), "--quiet"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    try:
        bus_info = tmp_path / "bus.json"
        wait_for(lambda: bus_info.exists() and (tmp_path / "run.mcap").exists()
                  and (tmp_path / "run.mcap").stat().st_size > 100_000, "the mission under way")
        ground = subprocess.run(["pgrep", "-f", f"craterhaul.app.cli ground .*--mission-key m{sil.pid}"],
                                capture_output=True, text=True).stdout.split()
        assert len(ground) == 1
        os.kill(int(ground[0]), signal.SIGKILL)
        out, err = sil.communicate(timeout=120)
    finally:
        if sil.poll() is None:
            sil.kill()
            sil.wait()
    assert sil.returncode == 1
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary == {"success": False, "end": "ground lost", "end_message": summary["end_message"]}
    assert "killed by signal 9" in summary["end_message"] and "the ground station died" in err
    left = subprocess.run(["pgrep", "-f", f"mission-key m{sil.pid}"], capture_output=True, text=True).stdout.split()
    assert left == []


def test_every_ending_is_listed_in_the_readme_and_docs_with_its_exit_code():
    readme = (ROOT / "README.md").read_text()
    endings_doc = (ROOT / "docs" / "endings.md").read_text()
    for name, (code, _) in ENDINGS.items():
        row = f"| `{name}` | {code} |"
        assert row in readme, row
        assert row in endings_doc, row


def _team_that_answers(port: int, key: str, ready, events: list[dict], silent: tuple[int, int] | None = None) -> None:
    """Stands in for the ground and three idle robots on one session: starts the plant, answers its frames,
    and stops it once its log says how the lockstep ended. `silent` (robot, frame): from that frame on, that
    robot stays on the bus (its token up) and answers nothing; the plant is stopped 10 frames after it drops it."""
    from craterhaul.bus import PACE_WINDOW_FRAMES, Bus, BusConfig, pace_payload, payload_of, robot_role
    from craterhaul.messages import (
        ActuatorCommand,
        Control,
        RobotInput,
        RobotOutput,
        decode,
        encode,
        unpack_records,
    )

    with Bus(BusConfig.for_process("ground", port, key)) as bus:
        topics = bus.topics
        sensors = bus.subscribe(topics.sensor("*"))
        log = bus.subscribe(topics.lockstep_log())
        tokens = [bus.session.liveliness().declare_token(topics.alive(robot_role(i))) for i in range(3)]
        assert bus.presence().wait_for(["plant"], 60.0)
        bus.wait_for_subscribers([topics.control(), topics.pace()], timeout_s=60.0)
        bus.put(topics.pace(), pace_payload(PACE_WINDOW_FRAMES))
        bus.put(topics.control(), encode(Control(action="start")))
        ready.set()
        newest = -1  # the newest frame the plant sent
        give_up_at = time.monotonic() + 120.0  # a hang guard: the plant is stopped and the test's asserts say why
        while not any(e["event"] == "end" for e in events) and time.monotonic() < give_up_at:
            lost_at = next((e["frame"] for e in events if e["event"] == "lost"), None)
            if lost_at is not None and newest >= lost_at + 10:
                break
            if (sample := sensors.recv(timeout_s=0.05)) is not None:
                frame = decode(RobotInput, payload_of(sample)).sensors
                newest = max(newest, frame.frame)
                if silent is not None and frame.robot == silent[0] and frame.frame >= silent[1]:
                    continue
                status = _statuses(Mode.GRIPPED)[frame.robot]
                status.time_s = frame.time_s
                answer = RobotOutput(command=ActuatorCommand(robot=frame.robot, frame=frame.frame, thrust=[0.0] * 3),
                                     status=status, events=[])
                bus.put(topics.command(frame.robot), encode(answer))
            while (batch := log.try_recv()) is not None:
                events += [json.loads(p) for k, p, _ in unpack_records(payload_of(batch)) if k.endswith("/event")]
        bus.put(topics.control(), encode(Control(action="stop", reason="diverged")))
        del tokens


def test_a_plant_whose_state_turns_non_finite_ends_the_run_at_once(monkeypatch):
    """The node checks the state after every step: at the first non-finite one it logs `diverged`, sends no
    truth with NaN in it (JSON has none) and exits 1."""
    import threading

    import sim_hil.node
    from craterhaul.bus import Bus, BusConfig
    from sim_hil.plant import Plant

    profile = load_profile(PROFILES / "climb_up_15deg.toml")
    plant = Plant(profile)
    step = plant.step

    def step_that_diverges(commands):
        frames = step(commands)
        if plant.frame == 5:
            plant.dynamics.state[0, 0] = float("nan")
        return frames

    monkeypatch.setattr(plant, "step", step_that_diverges)
    port, key = free_port(), f"diverge{os.getpid()}"
    ready, events = threading.Event(), []
    team = threading.Thread(target=_team_that_answers, args=(port, key, ready, events), daemon=True)
    with Bus(BusConfig.for_process("plant", port, key), announce=False) as bus:
        team.start()
        node = sim_hil.node.PlantNode(profile, plant, bus, threading.Event(), realtime=False)
        assert node.run() == 1
    team.join(timeout=60)
    assert not team.is_alive()
    assert [(e["event"], e["frame"]) for e in events] == [("team", 0), ("diverged", 5), ("end", 5)]
    assert node.ending == "diverged" and node.counters.frames == 5


def test_a_robot_on_the_bus_that_stops_answering_is_lost_and_the_lockstep_steps_on():
    """A robot whose process is stuck with its Zenoh threads alive keeps its token: the plant resends it its
    frames and, past sil.robot_lost_after_s without an answer, loses it as one gone from the bus, instead of
    waiting for it for ever (the ground would end the run "plant silent")."""
    import dataclasses
    import threading

    import sim_hil.node
    from craterhaul.bus import Bus, BusConfig
    from sim_hil.plant import Plant

    profile = load_profile(PROFILES / "climb_up_15deg.toml")
    profile = dataclasses.replace(profile, sil=dataclasses.replace(profile.sil, robot_lost_after_s=3.0))
    port, key = free_port(), f"silent{os.getpid()}"
    ready, events = threading.Event(), []
    team = threading.Thread(target=_team_that_answers, args=(port, key, ready, events, (2, 20)), daemon=True)
    with Bus(BusConfig.for_process("plant", port, key), announce=False) as bus:
        team.start()
        node = sim_hil.node.PlantNode(profile, plant := Plant(profile), bus, threading.Event(), realtime=False)
        node.run()
    team.join(timeout=60)
    assert not team.is_alive()
    [lost] = [e for e in events if e["event"] == "lost"]
    assert (lost["robot"], lost["members"], lost["frame"], lost["cause"]) == (2, [0, 1], 20, "silent")
    assert node.counters.robots_lost == 1 and node.counters.lost_frames >= 1  # resent to before it was dropped
    assert plant.frame >= 30  # the lockstep went on without it

    # The robot wakes and answers a frame still in flight, sent to it before it was lost: dropped, not applied.
    from types import SimpleNamespace

    from craterhaul.messages import ActuatorCommand, RobotOutput, encode
    from sim_hil.node import FrameInFlight

    node.in_flight[plant.frame] = FrameInFlight(payloads={0: b"", 1: b""}, sent_at=0.0)
    status = _statuses(Mode.GRIPPED)[2]
    late = RobotOutput(command=ActuatorCommand(robot=2, frame=plant.frame, thrust=[1.0, 0.0, 0.0]), status=status,
                       events=[])
    before = node.counters.repeated_replies
    node._take_answer(SimpleNamespace(key_expr=bus.topics.command(2),
                                      payload=SimpleNamespace(to_bytes=lambda: encode(late))))
    assert node.in_flight[plant.frame].answers == {} and node.counters.repeated_replies == before + 1
