"""Stock tools against the product (issue 17): the bridge's uplink gate, and the robots driven the way
MAVProxy drives them, through pymavlink's `mavutil` in a process of its own (MAVLINK20=1 before import).

The robots here are real flight software with their `RobotLink`, joined to a real `MavlinkBridge` by an
in-memory bus; `bench/interop_mavproxy.sh` runs the same checks with MAVProxy against a live SIL.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import PYTHON, ROOT, free_udp_port
from hypothesis import given, settings
from hypothesis import strategies as st

from craterhaul.mavlink.codec import BAD_SIGNATURE, REPLAY, UNSIGNED, MavlinkCodec, SigningKey, signing_timestamp
from craterhaul.mavlink.interfaces import Command, CustomMode, HopPoint, Result
from craterhaul.profile import load_profile
from craterhaul.statics import initial_robot_positions
from fsw.flight_software import RobotFlightSoftware
from fsw.link import RobotLink
from ground.bridge import BRIDGE_LINK_ID, MavlinkBridge, UplinkGate

KEY = SigningKey(bytes(range(7, 39)))
OTHER_KEY = SigningKey(bytes(range(70, 102)))
WALL = 1_800_000_000.0  # a fixed wall time for the pure gate
PEER = (255, 230)  # MAVProxy's ids


def _peer(key: SigningKey | None = None, timestamp_s: float = WALL) -> MavlinkCodec:
    return MavlinkCodec(*PEER, key, sign_outgoing=key is not None, initial_timestamp=signing_timestamp(timestamp_s))


def _command(codec: MavlinkCodec, target: int, command: int, confirmation: int = 0) -> bytes:
    return codec.encode(codec.dialect.MAVLink_command_long_message(target, 1, command, confirmation, *(0.0,) * 7))


# ------------------------------------------------------------------------------------------------
# The uplink gate (pure)


def test_signed_mission_gate_passes_only_frames_signed_with_the_mission_key_unchanged():
    gate = UplinkGate(3, KEY, WALL)
    signed = _command(_peer(KEY), 2, Command.HOLD)
    assert gate.admit(signed, WALL) == ([1], signed)  # unchanged: the bridge never signs for the peer
    assert gate.admit(signed, WALL) == ([], b"")  # the same frame again is a replay
    wrong = _command(_peer(OTHER_KEY), 2, Command.HOLD)
    unsigned = _command(_peer(), 2, Command.HOLD)
    assert gate.admit(wrong, WALL) == ([], b"") and gate.admit(unsigned, WALL) == ([], b"")
    stale = _command(_peer(KEY, WALL - 120.0), 2, Command.HOLD)  # a stream two minutes behind: a capture
    assert gate.admit(stale, WALL) == ([], b"")
    assert (gate.counts[f"rejected_{UNSIGNED}"], gate.counts[f"rejected_{BAD_SIGNATURE}"],
            gate.counts[f"rejected_{REPLAY}"]) == (1, 1, 2)
    assert gate.rejections == 4 and gate.counts["frames_up"] == 1


def test_a_garbled_mission_count_zero_to_every_robot_is_rejected_unsigned():
    # A datagram whose CRC happens to pass: MISSION_COUNT 0 to target 0 would clear every robot's plan.
    peer = _peer()
    garbled = peer.encode(peer.dialect.MAVLink_mission_count_message(0, 0, 0, 0))
    gate = UplinkGate(3, KEY, WALL)
    assert gate.admit(garbled, WALL) == ([], b"") and gate.counts[f"rejected_{UNSIGNED}"] == 1
    unsigned_mission = UplinkGate(3, None, WALL)  # no key on the mission: nothing to check it with
    assert unsigned_mission.admit(garbled, WALL) == ([0, 1, 2], garbled)


def test_untargeted_peer_frames_may_be_unsigned_and_never_go_up():
    peer = _peer()
    heartbeat = peer.encode(peer.dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    gate = UplinkGate(3, KEY, WALL)
    assert gate.admit(heartbeat, WALL) == ([], b"")
    assert gate.counts["frames_in_untargeted"] == 1 and gate.rejections == 0


def test_unsigned_gcs_opt_out_re_signs_under_the_peers_ids():
    gate = UplinkGate(3, KEY, WALL, unsigned_gcs=True)
    robots, data = gate.admit(_command(_peer(), 0, Command.HOLD), WALL)
    assert robots == [0, 1, 2]
    robot = MavlinkCodec(1, 1, KEY, initial_timestamp=signing_timestamp(WALL))
    (message,) = robot.decode(data)
    assert message.get_signed() and message._link_id == BRIDGE_LINK_ID
    assert (message.get_srcSystem(), message.get_srcComponent()) == PEER


def test_rejections_are_logged_at_most_once_per_window():
    gate = UplinkGate(3, KEY, WALL, log_every_s=10.0)
    unsigned = _peer()
    assert gate.log_line(0.0) is None
    gate.admit(_command(unsigned, 1, Command.ABORT), WALL)
    line = gate.log_line(0.0)
    assert line is not None and "rejected 1 frame" in line and "unsigned 1" in line
    for _ in range(5):
        gate.admit(_command(unsigned, 1, Command.ABORT), WALL)
    assert gate.log_line(5.0) is None  # inside the window: counted, not logged
    assert "rejected 5 frame" in gate.log_line(10.0) and gate.log_line(30.0) is None


# ------------------------------------------------------------------------------------------------
# mavutil through a real bridge


class _Sample:
    def __init__(self, data: bytes) -> None:
        self.payload = self
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Topics:
    @staticmethod
    def mavlink_up(robot) -> str:
        return f"up/{robot}"

    @staticmethod
    def mavlink_down(robot) -> str:
        return f"down/{robot}"


class InMemoryTeam:
    """Robots' flight software and links behind the bus calls the bridge makes: a put on `up/i` is handled
    by robot i at once, its replies and telemetry go to the bridge's down callback."""

    def __init__(self, key: SigningKey, robots: int = 2) -> None:
        profile = load_profile(ROOT / "mission_profiles" / "climb_up_15deg.toml")
        starts = initial_robot_positions(profile)
        self.fsws = [RobotFlightSoftware(profile, i, starts[i]) for i in range(robots)]
        self.links = [RobotLink(fsw, key, start_timestamp=signing_timestamp(time.time())) for fsw in self.fsws]
        self.topics = _Topics()
        self.lock = threading.Lock()
        self.down = None
        self.began = time.monotonic()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._telemetry, daemon=True)

    def subscribe_callback(self, key: str, callback) -> None:
        self.down = callback

    def put(self, key: str, data: bytes) -> None:
        robot = int(key.split("/")[1])
        with self.lock:
            replies = self.links[robot].handle(bytes(data), time.monotonic() - self.began)
        self._send(replies)

    def _send(self, frames: list[bytes]) -> None:
        for frame in frames:
            self.down(_Sample(frame))

    def _telemetry(self) -> None:
        while not self.stop.wait(0.05):
            with self.lock:
                now = time.monotonic() - self.began
                frames = [f for link in self.links for f in link.telemetry(now, link.snapshot(True, "", None, []))]
            self._send(frames)


CLIENT = r'''
import json, os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil

port, key_hex = int(sys.argv[1]), sys.argv[2]
conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=230)
out = {"acks": [], "texts": []}

def wait(kind, test=lambda m: True, seconds=30.0):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.5)
        if m is None:
            continue
        if m.get_type() == "COMMAND_ACK" and m.target_system == 255:
            out["acks"].append([m.get_srcSystem(), m.command, m.result])
        if m.get_type() == "STATUSTEXT":
            out["texts"].append(m.text)
        if m.get_type() == kind and m.get_srcSystem() == 1 and test(m):
            return m
    return None

heartbeat = wait("HEARTBEAT")
out["mode_string"] = mavutil.mode_string_v10(heartbeat)
out["flightmode"] = conn.flightmode
out["custom_mode"] = heartbeat.custom_mode
out["mode_mapping"] = conn.mode_mapping()
conn.target_system, conn.target_component = 1, 1
# Unsigned first: an ABORT and the garbled MISSION_COUNT 0 to every robot. Neither may get in.
conn.mav.command_long_send(1, 1, 31105, 0, 0, 0, 0, 0, 0, 0, 0)
conn.mav.mission_count_send(0, 0, 0, 0)
conn.setup_signing(bytes.fromhex(key_hex), sign_outgoing=True)  # what MAVProxy's `signing key` does
conn.param_set_send("HOP_ATTEMPTS", 7)  # mavutil sends REAL32, as MAVProxy's `param set`
value = wait("PARAM_VALUE", lambda m: m.param_id == "HOP_ATTEMPTS")
out["param"] = [value.param_value, value.param_type] if value else None
conn.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0, 0, 0, 0)
home = wait("HOME_POSITION")
out["home"] = [home.x, home.y, home.z] if home else None
conn.set_mode(int(sys.argv[3]))  # `mode N` with no table: DO_SET_MODE with the custom mode
wait("COMMAND_ACK", lambda m: m.command == 176)
conn.set_mode(int(sys.argv[4]))
wait("COMMAND_ACK", lambda m: m.command == 176 and len([a for a in out["acks"] if a[1] == 176]) == 2)
conn.mav.set_mode_send(1, 1, int(sys.argv[5]))  # the SET_MODE message, as older stations send it
wait("COMMAND_ACK", lambda m: m.command == 11)
conn.mav.command_long_send(1, 1, 31103, 0, 0, 0, 0, 0, 0, 0, 0)  # HOLD, signed
wait("COMMAND_ACK", lambda m: m.command == 31103)
print(json.dumps(out))
'''


@pytest.mark.slow
def test_mavutil_drives_the_robots_through_the_signed_bridge_as_mavproxy_does(tmp_path):
    team = InMemoryTeam(KEY)
    team.links[0].endpoint._set_mission((HopPoint(1.0, 2.0),))  # a plan the garbled MISSION_COUNT must not clear
    port = free_udp_port()
    (tmp_path / "client.py").write_text(CLIENT)
    environment = {**os.environ, "MAVLINK20": "1"}
    client = subprocess.Popen([sys.executable, str(tmp_path / "client.py"), str(port), KEY.secret.hex(),
                               str(int(CustomMode.HOLD)), str(int(CustomMode.HOP)), str(int(CustomMode.CLIMB))],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=environment)
    bridge = MavlinkBridge(team, f"udpout:127.0.0.1:{port}", 2, KEY, unsigned_gcs=False)
    team.thread.start()
    try:
        stdout, stderr = client.communicate(timeout=180)
    finally:
        team.stop.set()
        bridge.close()
    assert client.returncode == 0, stderr
    out = json.loads(stdout.strip().splitlines()[-1])
    # Mode names: no table for our HEARTBEAT, so the custom mode shows as a number, never a rover's name.
    assert out["mode_mapping"] is None
    assert out["mode_string"] == out["flightmode"] == f"Mode({int(CustomMode.CLIMB)})" == f"Mode({out['custom_mode']})"
    # Unsigned frames were stopped at the bridge: no ABORT ran, the plan stands.
    assert bridge.counts[f"rejected_{UNSIGNED}"] == 2
    assert not team.fsws[0].aborted and team.links[0].endpoint.mission == (HopPoint(1.0, 2.0),)
    assert all(ack[1] != Command.ABORT for ack in out["acks"])
    # REAL32 set of an integer parameter, answered with its own type.
    assert out["param"] == [7.0, 6] and team.links[0].endpoint.params.get("HOP_ATTEMPTS") == 7
    assert team.fsws[0].commander.max_attempts == 7
    assert out["home"] is not None and [1, 410, Result.ACCEPTED] in out["acks"]
    # Mode changes: HOLD works, HOP is refused with a reason, SET_MODE CLIMB resumes; the signed HOLD runs.
    assert [ack[2] for ack in out["acks"] if ack[1] == 176] == [Result.ACCEPTED, Result.DENIED]
    assert any("HOP needs a target" in text for text in out["texts"])
    assert [1, 11, Result.ACCEPTED] in out["acks"] and [1, int(Command.HOLD), Result.ACCEPTED] in out["acks"]
    assert team.fsws[0].operator_holding


MODE_NAMES = r'''
import json, os, sys
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
heartbeat = mavutil.mavlink.MAVLink_heartbeat_message(int(sys.argv[1]), int(sys.argv[2]), 1, 2, 4, 3)
print(json.dumps([mavutil.mode_string_v10(heartbeat), mavutil.mode_mapping_byname(int(sys.argv[1]))]))
'''


def _mode_names(tmp_path: Path, home: Path, heartbeat_type: int, autopilot: int = 8):
    script = tmp_path / "modes.py"
    script.write_text(MODE_NAMES)
    result = subprocess.run([sys.executable, str(script), str(heartbeat_type), str(autopilot)], capture_output=True,
                            text=True, env={**os.environ, "HOME": str(home)}, timeout=60, check=True)
    return json.loads(result.stdout)


def test_pymavlink_names_our_modes_only_with_the_mode_map_we_print(tmp_path):
    from craterhaul.mavlink.interfaces import MAV_TYPE_GENERIC, pymavlink_mode_map

    bare = tmp_path / "bare"
    bare.mkdir()
    # What went wrong: a GROUND_ROVER (10) that is not PX4 gets ArduRover's names; CLIMB (2) read LEARNING.
    assert _mode_names(tmp_path, bare, 10)[0] == "LEARNING"
    assert _mode_names(tmp_path, bare, MAV_TYPE_GENERIC) == ["Mode(2)", None]  # no name rather than a wrong one
    printed = subprocess.run([*PYTHON, "gcs", "mode-map"], capture_output=True, text=True, timeout=60, check=True)
    assert json.loads(printed.stdout) == pymavlink_mode_map()
    mapped = tmp_path / "mapped"
    (mapped / ".pymavlink").mkdir(parents=True)
    (mapped / ".pymavlink" / "custom_mode_map.json").write_text(printed.stdout)
    name, by_name = _mode_names(tmp_path, mapped, MAV_TYPE_GENERIC)
    assert name == "CLIMB" and by_name["HOLD"] == int(CustomMode.HOLD)  # so MAVProxy's `mode HOLD` sends 1


def test_keygen_from_a_passphrase_is_the_key_mavproxy_signs_with(tmp_path):
    import hashlib

    from craterhaul.mavlink.codec import load_signing_key

    subprocess.run([*PYTHON, "gcs", "keygen", str(tmp_path / "k"), "--passphrase-stdin"], input="crater wall\n",
                   capture_output=True, text=True, timeout=60, check=True)
    assert load_signing_key(tmp_path / "k").secret == hashlib.sha256(b"crater wall").digest()


def test_unsigned_gcs_is_an_explicit_opt_out_with_a_warning(monkeypatch, capsys):
    from ground.bridge import UNSIGNED_GCS_ENV

    team = InMemoryTeam(KEY, robots=1)
    bridge = MavlinkBridge(team, f"udpout:127.0.0.1:{free_udp_port()}", 1, KEY)
    bridge.close()
    assert not bridge.gate.unsigned_gcs and "WARNING" not in capsys.readouterr().err  # the default checks
    monkeypatch.setenv(UNSIGNED_GCS_ENV, "1")  # how `sil` reaches the bridge until it passes the flag
    bridge = MavlinkBridge(team, f"udpout:127.0.0.1:{free_udp_port()}", 1, KEY)
    bridge.close()
    assert bridge.gate.unsigned_gcs and "WARNING: --mavlink-unsigned-gcs" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# The gate under fuzzing: whatever reaches the bridge's port, nothing unsigned or forged goes up


def _signed_frames() -> list[bytes]:
    peer = _peer(KEY)
    dialect = peer.dialect
    commands = [_command(peer, target, command)
                for target in (0, 1, 2, 3) for command in (Command.HOLD, Command.RESUME)]
    return commands + [
        peer.encode(dialect.MAVLink_mission_count_message(1, 1, 0, 0)),
        peer.encode(dialect.MAVLink_param_set_message(2, 1, b"HOP_ATTEMPTS", 7.0, 9)),
    ]


_SIGNED = _signed_frames()


@settings(max_examples=400, deadline=None)
@given(data=st.data())
def test_fuzzed_datagrams_on_a_signed_mission_never_raise_and_never_go_up_unsigned(data):
    gate = UplinkGate(3, KEY, WALL)
    base = bytearray(data.draw(st.sampled_from(_SIGNED)))
    kind = data.draw(st.sampled_from(["flip", "cut", "random", "strip_signature"]))
    if kind == "flip":  # a byte changed anywhere: header, payload, CRC or signature
        for _ in range(data.draw(st.integers(1, 4))):
            index = data.draw(st.integers(0, len(base) - 1))
            base[index] ^= data.draw(st.integers(1, 255))
    elif kind == "cut":
        base = base[:data.draw(st.integers(0, len(base) - 1))]
    elif kind == "random":
        base = bytearray(data.draw(st.binary(max_size=300)))
    else:  # the same frame with its signature cut off and the signed flag cleared: an unsigned forgery
        base = base[:-13]
        base[2] &= ~0x01
    robots, forwarded = gate.admit(bytes(base), WALL)
    assert gate.counts["frames_up"] == len(robots)  # counted per robot it goes up to
    if robots:  # only a frame whose signature still checks with the mission key goes up, unchanged
        assert forwarded == bytes(base) and kind == "flip"
        receiver = MavlinkCodec(1, 1, KEY, initial_timestamp=signing_timestamp(WALL - 10.0))
        assert receiver.decode(forwarded), "a frame went up that a keyed robot would reject"
