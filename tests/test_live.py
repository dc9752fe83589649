"""The live view (issue 17): run.mcap's channels and schemas served over Foxglove's WebSocket protocol, checked
with a plain WebSocket client that subscribes (subprotocol foxglove.websocket.v1) and receives messages."""

from __future__ import annotations

import asyncio
import json
import re
import signal
import struct
import subprocess
import threading
import time
from pathlib import Path

import jsonschema
import pytest
import websockets
from conftest import PYTHON, ROOT, profile_copy, wait_for
from mcap.reader import make_reader

from craterhaul.mavlink.codec import MavlinkCodec
from craterhaul.mavlink.dialect import load_dialect
from craterhaul.messages import PlantTruth, encode
from ground.live import FoxgloveOutput, LiveFeed, start_foxglove_server
from ground.recorder import Recorder, SceneGeometry

# What the Foxglove app offers: the protocol's old name and its new one. foxglove-sdk 0.30 takes only the new
# one (a client offering foxglove.websocket.v1 alone gets HTTP 400); the messages are the same.
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
MESSAGE_DATA = 0x01  # server -> client binary opcode: subscription id (u32), log time (u64), payload
DEADLINE_S = 60.0
ROOT_KEY = "craterhaul/m"


def _truth(frame: int) -> bytes:
    return encode(PlantTruth(frame=frame, time_s=0.02 * frame, robot_positions=[[1.0, 2.0, 0.0], [3.0, 2.5, 0.0]],
                             robot_velocities=[[0.0, 0.0, 0.0]] * 2, payload_position=[2.0, 1.0, 0.0],
                             payload_velocity=[0.0, 0.0, 0.0], payload_phi=0.1, hold=[True, False],
                             tensions_n=[5.0, 6.0], grip_loads_n=[1.0, 2.0], capacities_n=[10.0, 10.0]))


def _heartbeat() -> bytes:
    dialect = load_dialect()
    return MavlinkCodec(1, 1).encode(dialect.MAVLink_heartbeat_message(10, 0, 0, 3, 4, 3))


class Client:
    """A Foxglove WebSocket client: the advertised channels, subscriptions, and the messages received."""

    def __init__(self, socket) -> None:
        self.socket = socket
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.subscribed: dict[int, str] = {}  # subscription id -> topic
        self.received: dict[str, list[tuple[int, bytes]]] = {}

    async def read_one(self, timeout_s: float) -> None:
        frame = await asyncio.wait_for(self.socket.recv(), timeout_s)
        if isinstance(frame, str):
            message = json.loads(frame)
            if message.get("op") == "advertise":
                self.channels.update({channel["topic"]: channel for channel in message["channels"]})
        elif frame[0] == MESSAGE_DATA:
            subscription, log_time = struct.unpack_from("<IQ", frame, 1)
            topic = self.subscribed[subscription]
            self.received.setdefault(topic, []).append((log_time, bytes(frame[13:])))

    async def until(self, condition, on_each=None) -> None:
        """Read until `condition()` holds, calling `on_each()` between reads (a deadline, no fixed sleeps)."""
        deadline = time.monotonic() + DEADLINE_S
        while not condition():
            if time.monotonic() >= deadline:  # a guard against a hang, not a duration
                counts = {topic: len(got) for topic, got in sorted(self.received.items())}
                raise TimeoutError(f"advertised {sorted(self.channels)}, got {counts}")
            if on_each is not None:
                on_each()
            try:
                await self.read_one(0.2)
            except TimeoutError:
                pass

    async def subscribe(self, topics: list[str]) -> None:
        subscriptions = []
        for topic in topics:
            subscription = len(self.subscribed) + 1
            self.subscribed[subscription] = topic
            subscriptions.append({"id": subscription, "channelId": self.channels[topic]["id"]})
        await self.socket.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))


def _since(start: float) -> str:
    return f"{time.monotonic() - start:.1f} s after its start"


def _mcap_schemas(path: Path) -> dict[str, tuple[str, str]]:
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    return {channel.topic: (summary.schemas[channel.schema_id].name, summary.schemas[channel.schema_id].data.decode())
            for channel in summary.channels.values()}


def _check_messages(client: Client, topics: list[str]) -> None:
    """Every message received validates against the schema its channel advertised."""
    for topic in topics:
        schema = json.loads(client.channels[topic]["schema"])
        for _, payload in client.received[topic]:
            jsonschema.validate(json.loads(payload), schema)


def test_the_live_view_serves_the_channels_and_schemas_of_run_mcap(tmp_path):
    context, server = start_foxglove_server(0, "test")
    live = Recorder(None, ROOT_KEY, MavlinkCodec(255, 190), output=FoxgloveOutput(context), signing_key=None,
                    scene=SceneGeometry())
    filed = Recorder(tmp_path / "run.mcap", ROOT_KEY, MavlinkCodec(255, 190), signing_key=None, scene=SceneGeometry())
    frames = iter(range(1, 10**6))

    def feed() -> None:  # one frame of a mission into both: a truth (a scene every 5th) and a heartbeat
        frame = next(frames)
        for recorder in (live, filed):
            recorder.record(f"{ROOT_KEY}/truth", _truth(frame))
            recorder.record(f"{ROOT_KEY}/mavlink/down/0", _heartbeat())

    wanted = ["truth", "foxglove/scene", "foxglove/tf", "mavlink/down/0/HEARTBEAT"]

    async def watch() -> Client:
        async with websockets.connect(f"ws://127.0.0.1:{server.port}", subprotocols=SUBPROTOCOLS,
                                      close_timeout=1) as socket:
            assert socket.subprotocol == "foxglove.sdk.v1"
            client = Client(socket)
            await client.until(lambda: all(topic in client.channels for topic in wanted), feed)
            await client.subscribe(wanted)
            await client.until(lambda: all(len(client.received.get(topic, [])) >= 2 for topic in wanted), feed)
            return client

    try:
        client = asyncio.run(watch())
    finally:
        live.close()
        filed.close()
        server.stop()
    on_file = _mcap_schemas(tmp_path / "run.mcap")
    for topic in wanted:
        channel = client.channels[topic]
        assert (channel["schemaName"], channel["schema"]) == on_file[topic], topic
        assert channel["encoding"] == "json" and channel["schemaEncoding"] == "jsonschema"
    assert client.channels["foxglove/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert client.channels["foxglove/tf"]["schemaName"] == "foxglove.FrameTransform"
    _check_messages(client, wanted)
    scene = json.loads(client.received["foxglove/scene"][-1][1])
    assert {entity["id"] for entity in scene["entities"]} >= {"slope", "payload", "robot/0", "robot/1", "tethers"}


def test_the_feed_takes_the_truth_straight_and_the_rest_of_the_lockstep_log(tmp_path):
    from craterhaul.bus import Topics
    from craterhaul.messages import Control, pack_records

    topics = Topics("m")
    recorder = Recorder(tmp_path / "r.mcap", topics.root, None, scene_rate_hz=0)
    feed = LiveFeed(topics, recorder)
    assert topics.truth() in feed.keys() and topics.lockstep_log() in feed.keys()
    batch = pack_records([(topics.sensor(0), b'{"a": 1}', 5), (topics.truth(), _truth(1), 6),
                          (topics.command(0), b'{"b": 2}', 7)])
    feed.inbox.extend([(topics.lockstep_log(), batch, 8), (topics.truth(), _truth(1), 9),
                       (topics.control(), encode(Control(action="stop")), 10)])
    assert feed.drain() == 3 and feed.stopped
    recorder.close()
    with open(tmp_path / "r.mcap", "rb") as stream:
        got = [(channel.topic, message.log_time) for _, channel, message in make_reader(stream).iter_messages()
               if not channel.topic.startswith("foxglove/")]
    assert got == [("sensor/0", 5), ("command/0", 7), ("truth", 9), ("control", 10)]


def test_a_taken_port_is_one_line_and_exit_2(tmp_path):
    _, server = start_foxglove_server(0, "holder")
    try:
        result = subprocess.run([*PYTHON, "live", str(ROOT / "mission_profiles" / "climb_up_15deg.toml"),
                                 "--foxglove", str(server.port)], capture_output=True, text=True, timeout=120)
    finally:
        server.stop()
    assert result.returncode == 2
    assert re.fullmatch(r"craterhaul live: --foxglove \d+: .*in use.*\n", result.stderr), result.stderr
    bad = subprocess.run([*PYTHON, "live", str(ROOT / "mission_profiles" / "climb_up_15deg.toml"), "--foxglove",
                          "70000"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "0-65535" in bad.stderr


@pytest.mark.slow
def test_craterhaul_live_on_a_running_sil_streams_the_scene_and_telemetry(tmp_path):
    # Paced to the wall clock, so the mission outlasts the viewer's start on a busy machine (run as fast as it can
    # go under two CPU hogs, it had ended and taken the stream down before two HEARTBEATs came); stopped below.
    profile, out = profile_copy(tmp_path, time_limit_s="600.0"), tmp_path / "sil"
    started = time.monotonic()
    sil = subprocess.Popen([*PYTHON, "sil", str(profile), "--out", str(out), "--quiet", "--realtime"],
                           stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    live = None
    try:
        wait_for(lambda: (out / "bus.json").exists() or sil.poll() is not None, "bus.json", DEADLINE_S)
        assert sil.poll() is None
        # bus.json is written atomically (write_json): once it exists it is whole, no settling sleep
        bus = json.loads((out / "bus.json").read_text())
        mesh = [part for endpoint in bus["endpoints"].values() for part in ("--connect", endpoint)]
        live = subprocess.Popen([*PYTHON, "live", str(profile), "--foxglove", "0", "--port", str(bus["port"]),
                                 "--mission-key", bus["mission_key"], "--no-gossip", *mesh],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        line = live.stderr.readline()
        port = int(re.search(r"ws://127\.0\.0\.1:(\d+)", line).group(1))
        # The rest of its stderr is read as it comes: a pipe left unread fills at 64 KiB (a warning a message
        # under load) and then blocks the live view's next write, and with it the stream.
        live_said: list[str] = []
        reader = threading.Thread(target=lambda: live_said.extend(live.stderr), daemon=True)
        reader.start()
        wanted = ["foxglove/scene", "foxglove/tf", "truth", "sensor/0", "command/2", "mavlink/down/1/HEARTBEAT"]

        async def watch() -> Client:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                          close_timeout=1) as socket:
                client = Client(socket)
                await client.until(lambda: all(topic in client.channels for topic in wanted))
                await client.subscribe(wanted)
                await client.until(lambda: all(len(client.received.get(topic, [])) >= 2 for topic in wanted))
                return client

        try:
            client = asyncio.run(watch())
        except TimeoutError as error:  # what the SIL and the live view said is the clue to a stream that stopped
            sil_state = f"SIL {'running' if sil.poll() is None else f'ended {sil.returncode}'} at {_since(started)}"
            live.send_signal(signal.SIGTERM)
            live.wait(timeout=60)
            reader.join(timeout=10)
            logs = {log.name: log.read_text(errors="replace").splitlines()[-3:] for log in (out / "logs").glob("*.log")}
            pytest.fail(f"{error}; {sil_state}; live's stderr: {live_said[-20:]}; logs: {logs}")
        _check_messages(client, wanted)
        live.send_signal(signal.SIGTERM)
        assert live.wait(timeout=60) == 0, live_said[-20:]
    finally:
        for process in (live, sil):
            if process is not None and process.poll() is None:
                process.send_signal(signal.SIGTERM)
                try:
                    process.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
