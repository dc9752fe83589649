"""The Zenoh bus over real processes on loopback: exchange, presence on SIGKILL and SIGSTOP, receive
timeouts, callback errors, and processes that exit promptly on close and on SIGTERM."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from pathlib import Path

import pytest

from craterhaul.bus import BusConfig, Topics, open_bus, payload_of, robot_role
from craterhaul.messages import ActuatorCommand, SensorFrame, decode, encode

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(60)


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def mission() -> str:
    return f"t{uuid.uuid4().hex[:8]}"


def spawn(code: str, *args: object) -> subprocess.Popen:
    """A child Python process running `code` with argv[1:] = args (stdout piped, for 'ready' lines)."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *map(str, args)],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )


def reap(child: subprocess.Popen) -> None:
    if child.poll() is None:
        child.kill()
    child.wait(timeout=10)
    if child.stdout:
        child.stdout.close()


def wait_line(child: subprocess.Popen, expected: str, timeout_s: float = 60.0) -> None:
    """Read the child's stdout until `expected` (bounded by a deadline via select)."""
    import select

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([child.stdout], [], [], 0.1)
        if ready:
            line = child.stdout.readline()
            if line.strip() == expected:
                return
            if line == "" and child.poll() is not None:
                break
    raise AssertionError(f"child did not print {expected!r} (rc {child.poll()})")


ECHO_ROBOT = """
    import sys
    from craterhaul.bus import BusConfig, open_bus, robot_role
    from craterhaul.messages import ActuatorCommand, SensorFrame, decode, encode
    port, mission = int(sys.argv[1]), sys.argv[2]
    with open_bus(BusConfig.for_process(robot_role(0), port, mission), announce=False) as bus:
        print("session", flush=True)  # open, still looking for its peer
        sensor = bus.subscribe(bus.topics.sensor(0))
        bus.announce()
        while True:
            data = sensor.recv_bytes(10.0)
            if data is None or data == b"stop":
                break
            frame = decode(SensorFrame, data)
            reply = ActuatorCommand(robot=0, frame=frame.frame, thrust=[frame.time_s, 0.0])
            bus.put(bus.topics.command(0), encode(reply))
"""

IDLE_ROBOT = """
    import sys, time
    from craterhaul.bus import BusConfig, open_bus, robot_role
    port, mission = int(sys.argv[1]), sys.argv[2]
    with open_bus(BusConfig.for_process(robot_role(0), port, mission)) as bus:
        print("ready", flush=True)
        time.sleep(30)
"""


def test_topics_are_the_documented_keys() -> None:
    topics = Topics("m1")
    assert topics.sensor(2) == "craterhaul/m1/sensor/2"
    assert topics.command("*") == "craterhaul/m1/command/*"
    assert topics.truth() == "craterhaul/m1/truth"
    assert topics.mavlink_up(1) == "craterhaul/m1/mavlink/up/1"
    assert topics.mavlink_down(1) == "craterhaul/m1/mavlink/down/1"
    assert topics.control() == "craterhaul/m1/control"
    assert topics.lockstep_log() == "craterhaul/m1/log/lockstep"
    assert topics.alive(robot_role(3)) == "craterhaul/m1/alive/robot/3"
    assert topics.role_of("craterhaul/m1/alive/robot/3") == "robot/3"
    assert topics.role_of("craterhaul/other/alive/plant") is None
    with pytest.raises(ValueError):
        Topics("a/b")
    with pytest.raises(ValueError):
        topics.alive("robot/*")


def test_every_topic_of_the_table_has_its_method_and_is_found_by_its_key() -> None:
    from craterhaul.topics import ALIVE, COMMAND, TOPICS, TRUTH

    topics = Topics("m1")
    for topic in TOPICS:
        method, chunk = getattr(topics, topic.name), "robot/3" if topic is ALIVE else 3
        key = method(chunk) if "<" in topic.pattern else method()
        assert key == f"craterhaul/m1/{topic.below_root(chunk)}" == topics.key(topic, chunk)
        assert topics.index.topic_of(key) is (topic if topic is not ALIVE else None)  # liveliness is no data
    assert topics.index.topic_of("craterhaul/m1/command/x") is COMMAND  # an answer key all the same
    assert topics.index.topic_of("craterhaul/m2/truth") is None  # another mission's
    assert topics.index.topic_of("craterhaul/m1/truth/0") is None
    assert topics.index.topic_of(topics.truth()) is TRUTH  # and again, from what it kept
    # Nothing declared that no process publishes (status, goal and event were, and went).
    assert {topic.name for topic in TOPICS} == {"sensor", "command", "truth", "lockstep_log", "lockstep_log_resend",
                                                 "lockstep_event", "pace",
                                                 "stats", "mavlink_up", "mavlink_down", "control", "supervisor_request",
                                                 "supervisor_done", "alive"}
    assert {topic.publisher for topic in TOPICS} == {"plant", "robot", "ground", "plant, robot", "every process",
                                                     "supervisor (`craterhaul sil`)"}


def test_the_documented_table_of_topics_is_the_one_in_the_code() -> None:
    from craterhaul.topics import markdown_table

    document = (REPO / "docs" / "bus.md").read_text()
    assert markdown_table() in document, "docs/bus.md: paste the output of python -m craterhaul.topics"


def test_the_recorder_hears_every_data_key_once_and_the_lockstep_through_the_plants_log() -> None:
    import zenoh

    from craterhaul.topics import TOPICS

    topics = Topics("m1")

    def heard(key: str, expressions: list[str]) -> int:
        return sum(zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(e)) for e in expressions)

    for topic in TOPICS:
        key = topics.key(topic, 2)
        in_log = heard(key, topics.lockstep_keys())
        assert in_log == topic.in_lockstep_log, key
        # Presence is liveliness, not data; the log's resend requests are the ground's own, not the mission's.
        assert in_log + heard(key, topics.recorded()) == (topic.data and topic.recorded), key
    assert [topic.name for topic in TOPICS if not topic.recorded] == ["lockstep_log_resend"]


def test_the_recorder_names_and_types_each_channel_by_the_table(tmp_path) -> None:
    from mcap.reader import make_reader

    from craterhaul.messages import Control
    from ground.recorder import Recorder

    topics = Topics("m1")
    recorder = Recorder(tmp_path / "r.mcap", topics.root, None, scene_rate_hz=0)
    recorder.record(topics.sensor(0), b"{}")
    recorder.record(topics.command(1), b"{}")
    recorder.record(topics.control(), encode(Control("start")))
    recorder.record(topics.lockstep_log(), b"\x01")
    recorder.record(topics.mavlink_down(0), b"\xfd")  # no codec: frames are not recorded
    recorder.record("craterhaul/m1/somewhere/else", b"[1]")
    recorder.close()
    with open(tmp_path / "r.mcap", "rb") as stream:
        summary = make_reader(stream).get_summary()
    schemas = {channel.topic: summary.schemas[channel.schema_id].name for channel in summary.channels.values()}
    assert schemas == {"sensor/0": "RobotInput", "command/1": "RobotOutput", "control": "Control",
                       "log/lockstep": "raw", "somewhere/else": "raw"}


def test_a_lockstep_log_batch_keeps_each_payload_and_a_torn_one_is_named() -> None:
    from craterhaul.messages import pack_records, unpack_records

    records = [("craterhaul/m1/sensor/0", b'{"a":1}', 1_700_000_000_123_456_789),
               ("craterhaul/m1/command/0", b"", 5), ("craterhaul/m1/truth", bytes(range(256)), 0)]
    batch = pack_records(records)
    assert unpack_records(batch) == records
    assert unpack_records(b"") == []
    with pytest.raises(ValueError, match="runs past the end"):
        unpack_records(batch[:-1])
    with pytest.raises(ValueError, match="header cut off at byte 0"):
        unpack_records(b"\x01\x02")


def test_a_message_round_trips_exactly_and_a_malformed_one_names_its_field() -> None:
    from craterhaul.messages import MessageError, RobotInput, RobotStatus

    status = RobotStatus(robot=1, time_s=0.1 + 0.2, mode="GRIPPED", grip_state="ENGAGED", hops_done=2,
                         position=[1.0 / 3.0, -2e-17, 5.0], position_sigma=[0.01, 0.02, 0.03])
    frame = SensorFrame(robot=0, frame=7, time_s=0.07, imu_specific_force=[0.1, -1.62, 1e300],
                        spine_load_n=3.25, tether_tension_n=0.0, tether_direction=[0.6, 0.8], contact=True)
    message = RobotInput(sensors=frame, peers=[status])
    assert decode(RobotInput, encode(message)) == message  # floats to the bit, nested dataclasses rebuilt
    bad = encode(message).replace(b'"frame":7', b'"frame":"7"')
    with pytest.raises(MessageError, match=r"RobotInput: Expected `int`, got `str` - at `\$.sensors.frame`"):
        decode(RobotInput, bad)
    with pytest.raises(MessageError, match="RobotInput"):
        decode(RobotInput, b'{"sensors": {')


def test_an_answer_without_events_ends_as_readers_skipping_it_expect() -> None:
    from craterhaul.messages import NO_EVENTS_SUFFIX, RobotOutput, RobotStatus

    status = RobotStatus(robot=1, time_s=0.3, mode="GRIPPED", grip_state="ENGAGED", hops_done=2,
                         position=[1.0, 2.0, 0.0], position_sigma=[0.01, 0.02, 0.03])
    command = ActuatorCommand(robot=1, frame=30, thrust=[0.0, 0.0, 0.0])
    assert encode(RobotOutput(command=command, status=status)).endswith(NO_EVENTS_SUFFIX)
    assert not encode(RobotOutput(command=command, status=status, events=[["INFO", "x"]])).endswith(NO_EVENTS_SUFFIX)


def test_config_roles_plant_listens_others_connect() -> None:
    plant = BusConfig.for_process("plant", 7500, "m")
    robot = BusConfig.for_process("robot/1", 7500, "m")
    assert plant.listen == ["tcp/127.0.0.1:7500"] and plant.connect == []
    assert robot.listen == ["tcp/127.0.0.1:0"] and robot.connect == ["tcp/127.0.0.1:7500"]
    text = str(robot.to_zenoh())
    assert '"lease":1000' in text.replace(" ", "")


def test_recv_times_out_with_none_and_still_receives_afterwards() -> None:
    with open_bus(BusConfig.for_process("plant", free_port(), mission())) as bus:
        subscription = bus.subscribe(bus.topics.control())
        assert subscription.recv(0) is None
        for timeout_s in (0.02, 0.2):
            started = time.monotonic()
            assert subscription.recv(timeout_s) is None
            # It waited its time out (a busy machine can only make it longer: no upper bound here).
            assert time.monotonic() - started >= timeout_s
        assert subscription.try_recv() is None  # the wake sample never leaks out
        bus.put(bus.topics.control(), b"hello")  # local delivery reaches the session's own subscriber
        sample = subscription.recv(2.0)
        assert sample is not None and payload_of(sample) == b"hello"
        bus.request_stop()
        # A stop ends even an unbounded wait: run it aside, so a hang fails here instead of at the suite's timeout.
        ended = threading.Event()
        results: list[object] = []
        waiter = threading.Thread(target=lambda: (results.append(subscription.recv(None)), ended.set()), daemon=True)
        waiter.start()
        assert ended.wait(60), "recv(None) did not return after request_stop"
        assert results == [None]


def test_callback_exceptions_are_caught_and_counted() -> None:
    with open_bus(BusConfig.for_process("ground", free_port(), mission())) as bus:
        seen: list[bytes] = []
        all_seen = threading.Event()

        def record(sample) -> None:
            seen.append(payload_of(sample))
            if len(seen) == 6:
                all_seen.set()
            if len(seen) % 2 == 0:
                raise ValueError("bad sample")

        recorder = bus.subscribe_callback(bus.topics.everything(), record)
        for index in range(6):
            bus.put(bus.topics.control(), str(index).encode())
        assert all_seen.wait(60), seen
        assert seen == [str(index).encode() for index in range(6)]
        assert recorder.errors == 3 and isinstance(recorder.last_error, ValueError)


@pytest.mark.slow  # processes of their own on the bus
def test_two_processes_exchange_messages_in_order_robot_started_first() -> None:
    port, name = free_port(), mission()
    child = spawn(ECHO_ROBOT, port, name)  # before the plant listens: its connect must retry
    try:
        wait_line(child, "session")  # its session is open before anything listens on the port
        with open_bus(BusConfig.for_process("plant", port, name)) as bus:
            replies = bus.subscribe(bus.topics.command(0))
            presence = bus.presence()
            assert presence.wait_for([robot_role(0)], 15.0), presence.roles()
            assert bus.wait_for_subscribers([bus.topics.sensor(0)], 5.0)
            for frame in range(200):
                message = SensorFrame(0, frame, frame * 0.01, [0.0, 0.0, 9.8], 1.0, 2.0, [1.0, 0.0], True)
                bus.put(bus.topics.sensor(0), encode(message))
                data = replies.recv_bytes(5.0)
                assert data is not None, f"no reply to frame {frame}"
                command = decode(ActuatorCommand, data)
                assert (command.robot, command.frame, command.thrust) == (0, frame, [frame * 0.01, 0.0])
            bus.put(bus.topics.sensor(0), b"stop")
            assert child.wait(timeout=5) == 0
            assert presence.wait_for([robot_role(0)], 2.0, alive=False)
    finally:
        reap(child)


@pytest.mark.slow  # processes of their own on the bus
def test_robot_and_ground_talk_directly_through_the_plants_gossip() -> None:
    """Peers do not route for each other: robot <-> ground works only because both listen too."""
    port, name = free_port(), mission()
    plant = spawn(IDLE_ROBOT.replace("robot_role(0)", '"plant"'), port, name)
    robot = spawn(ECHO_ROBOT, port, name)
    try:
        wait_line(plant, "ready")
        with open_bus(BusConfig.for_process("ground", port, name)) as bus:
            replies = bus.subscribe(bus.topics.command(0))
            assert bus.presence().wait_for(["plant", robot_role(0)], 15.0)
            assert bus.wait_for_subscribers([bus.topics.sensor(0)], 5.0)
            bus.put(bus.topics.sensor(0), encode(SensorFrame(0, 7, 0.5, [0, 0, 0], 0, 0, [1, 0], False)))
            data = replies.recv_bytes(5.0)
            assert data is not None and decode(ActuatorCommand, data).frame == 7
            bus.put(bus.topics.sensor(0), b"stop")
            assert robot.wait(timeout=5) == 0
    finally:
        reap(robot)
        reap(plant)


@pytest.mark.slow  # processes of their own on the bus
def test_presence_sees_a_sigkilled_peer_leave() -> None:
    port, name = free_port(), mission()
    with open_bus(BusConfig.for_process("plant", port, name)) as bus:
        changes: list[tuple[str, bool]] = []
        presence = bus.presence(lambda role, alive: changes.append((role, alive)))
        child = spawn(IDLE_ROBOT, port, name)
        try:
            wait_line(child, "ready")
            assert presence.wait_for([robot_role(0)], 10.0)
            assert presence.alive(robot_role(0)) and presence.roles() == {"plant", robot_role(0)}
            child.send_signal(signal.SIGKILL)
            # How fast (about 2 ms: its TCP link closes) is bench/ material; here only that it is seen.
            assert presence.wait_for([robot_role(0)], 60.0, alive=False)
            assert (robot_role(0), False) in changes and presence.alive("plant")
        finally:
            reap(child)


@pytest.mark.slow  # processes of their own on the bus
def test_presence_drops_a_hung_peer_after_the_lease() -> None:
    port, name = free_port(), mission()
    with open_bus(BusConfig.for_process("plant", port, name)) as bus:
        presence = bus.presence()
        child = spawn(IDLE_ROBOT, port, name)
        try:
            wait_line(child, "ready")
            assert presence.wait_for([robot_role(0)], 10.0)
            child.send_signal(signal.SIGSTOP)
            assert presence.wait_for([robot_role(0)], 60.0, alive=False), "hung peer never dropped"
            # It was the lease, not the link closing: the stopped process is alive, and once it runs again
            # its token (and the same session) comes back.
            assert child.poll() is None
            child.send_signal(signal.SIGCONT)
            assert presence.wait_for([robot_role(0)], 60.0), "the peer did not come back after SIGCONT"
        finally:
            child.send_signal(signal.SIGCONT)
            reap(child)


STOPPABLE = """
    import sys, time
    from craterhaul.bus import BusConfig, install_stop_handlers, open_bus
    port, mission = int(sys.argv[1]), sys.argv[2]
    with open_bus(BusConfig.for_process("ground", port, mission)) as bus:
        stop = install_stop_handlers(bus)
        bus.subscribe_callback(bus.topics.everything(), lambda sample: None)
        bus.presence()
        commands = bus.subscribe(bus.topics.control())
        print("ready", flush=True)
        deadline = time.monotonic() + 30
        while not stop.is_set() and time.monotonic() < deadline:
            commands.recv(None if sys.argv[3] == "forever" else 1.0)
    sys.exit(0 if stop.is_set() else 3)
"""

CRASHING = """
    import sys
    from craterhaul.bus import BusConfig, open_bus
    port, mission = int(sys.argv[1]), sys.argv[2]
    with open_bus(BusConfig.for_process("ground", port, mission)) as bus:
        bus.subscribe_callback(bus.topics.everything(), lambda sample: None)
        bus.presence()
        print("ready", flush=True)
        raise RuntimeError("node crashed")
"""


@pytest.mark.slow  # processes of their own on the bus
@pytest.mark.parametrize("wait", ["forever", "bounded"])
def test_a_subscribing_process_exits_promptly_on_sigterm(wait: str) -> None:
    port, name = free_port(), mission()
    with open_bus(BusConfig.for_process("plant", port, name)) as bus:
        presence = bus.presence()
        child = spawn(STOPPABLE, port, name, wait)
        try:
            wait_line(child, "ready")
            assert presence.wait_for(["ground"], 10.0)
            child.send_signal(signal.SIGTERM)
            assert child.wait(timeout=60) == 0  # a hang guard, not a speed claim (docs/benchmarks.md has those)
            assert presence.wait_for(["ground"], 2.0, alive=False)  # it closed its session, no orphan token
        finally:
            reap(child)


@pytest.mark.slow  # processes of their own on the bus
def test_a_crashing_process_with_a_callback_subscriber_still_exits() -> None:
    port, name = free_port(), mission()
    child = spawn(CRASHING, port, name)
    try:
        wait_line(child, "ready")
        assert child.wait(timeout=5) == 1  # the exception propagated and the process ended
    finally:
        reap(child)


def test_close_is_idempotent() -> None:
    bus = open_bus(BusConfig.for_process("plant", free_port(), mission()))
    subscription = bus.subscribe(bus.topics.truth())
    bus.close()
    bus.close()
    assert bus.session.is_closed()
    assert subscription.recv(0.05) is None


TRUTH_MONITOR = """
    import sys, time
    from craterhaul.bus import BusConfig, open_bus
    port, mission = int(sys.argv[1]), sys.argv[2]
    with open_bus(BusConfig.for_process("monitor", port, mission)) as bus:
        truths = bus.subscribe(bus.topics.truth())
        print("ready", flush=True)
        sys.stdin.readline()  # until the test says go
"""


@pytest.mark.slow  # processes of their own on the bus
def test_has_subscribers_follows_a_monitor_joining_and_leaving() -> None:
    port, name = free_port(), mission()
    with open_bus(BusConfig.for_process("plant", port, name)) as bus:
        key = bus.topics.truth()
        assert not bus.has_subscribers(key)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        child = subprocess.Popen([sys.executable, "-c", textwrap.dedent(TRUTH_MONITOR), str(port), name], env=env,
                                 stdout=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
        try:
            wait_line(child, "ready")
            deadline = time.monotonic() + 60
            while not bus.has_subscribers(key) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert bus.has_subscribers(key)
            child.stdin.close()  # the monitor closes its session and exits
            assert child.wait(timeout=10) == 0
            deadline = time.monotonic() + 60
            while bus.has_subscribers(key) and time.monotonic() < deadline:
                time.sleep(0.01)
            assert not bus.has_subscribers(key)
        finally:
            reap(child)


@pytest.mark.slow  # a CLI process per case
def test_a_port_in_use_or_a_bad_address_is_one_line_and_exit_2(tmp_path) -> None:
    profile = REPO / "mission_profiles" / "climb_up_15deg.toml"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases = {
            ("plant", str(profile), "--port", str(port)): f"tcp/127.0.0.1:{port}: address already in use",
            ("fsw", str(profile), "--robot", "0", "--listen", "tcp/999.1.1.1:7447"): "listen tcp/999.1.1.1:7447",
        }
        for arguments, expected in cases.items():
            result = subprocess.run([sys.executable, "-m", "craterhaul.app.cli", *arguments], capture_output=True,
                                    text=True, timeout=60, cwd=REPO)
            assert result.returncode == 2, result.stderr
            lines = [line for line in result.stderr.splitlines() if "WARNING" not in line]
            assert len(lines) == 1 and expected in lines[0] and "the bus would not open" in lines[0], result.stderr


def test_an_answer_the_plant_could_not_apply_is_not_an_answer() -> None:
    from craterhaul.messages import RobotOutput, RobotStatus, answer_problem

    status = RobotStatus(robot=1, time_s=0.0, mode="GRIPPED", grip_state="ENGAGED", hops_done=0,
                         position=[0.0, 0.0, 0.0], position_sigma=[0.1, 0.1, 0.1])

    def answer(**command: object) -> RobotOutput:
        return RobotOutput(command=ActuatorCommand(**{"robot": 1, "frame": 4, "thrust": [0.0, 0.0, 0.0], **command}),
                           status=status)

    assert answer_problem(answer(), 1) is None
    assert answer_problem(answer(), 2) == "an answer for robot 1 (status of robot 1)"
    assert answer_problem(answer(grip="grab"), 1) == "grip 'grab': not one of keep, engage, release"
    assert answer_problem(answer(thrust=[1.0]), 1) == "thrust [1.0] is not three finite newtons"
