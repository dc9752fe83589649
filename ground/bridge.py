"""MAVLink bridge: every robot's telemetry out to a standard ground station, its commands in.

`craterhaul sil PROFILE --mavlink-out udpout:127.0.0.1:14550` (any pymavlink connection string) makes
the ground station open the connection with `mavutil.mavlink_connection`. Each frame a robot sends
on `mavlink_down(i)` goes out as one datagram, unchanged (signed frames too: a receiver without the
key accepts them). Frames from the peer addressed to a robot (target_system = robot id + 1, or 0 for
every robot) go up on `mavlink_up(i)`.

On a signed mission signing holds end to end: the bridge never signs for the peer. What goes up must
arrive signed with the mission key (MAVProxy's `signing key` and QGroundControl sign) and goes up
unchanged; unsigned, wrongly signed and replayed frames are rejected at the bridge and counted, with
one log line at most every LOG_EVERY_S. Only untargeted frames (the peer's HEARTBEAT) may be unsigned:
they never go up. The explicit opt-out, `unsigned_gcs` (`--mavlink-unsigned-gcs`; until `sil` passes
that flag, the environment variable CRATERHAUL_MAVLINK_UNSIGNED_GCS=1), re-signs the peer's frames
with the mission key under its own ids on link id BRIDGE_LINK_ID, with a warning: then whoever
reaches the bridge's port commands the team.

`UplinkGate` is the decision (bytes and a time in, where they go out), `MavlinkBridge` the sockets.
"""

from __future__ import annotations

import importlib.util
import ipaddress
import os
import re
import select
import socket
import sys
import threading
import time
from collections import Counter

from craterhaul.errors import UserError
from craterhaul.mavlink.codec import SECURITY_REASONS, MavlinkCodec, SigningKey, signing_timestamp

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported anywhere: MAVLink 2 framing
BRIDGE_LINK_ID = 2
MAX_BUFFER = 1 << 16
LOG_EVERY_S = 10.0  # at most one "rejected" line this often
UNSIGNED_GCS_ENV = "CRATERHAUL_MAVLINK_UNSIGNED_GCS"


RESOLVE_TIMEOUT_S = 3.0  # a host name that takes longer to resolve is refused before anything starts
# pymavlink's network connection strings (udp is udpin); anything else it opens as a serial port.
_NETWORK = re.compile(r"^(udpin|udpout|udp|udpbcast|tcp|tcpin):([^:\s]+):([0-9]+)$")
_SERIAL = re.compile(r"^(/dev/\S+|COM[0-9]+)(,[0-9]+)?$")
_LISTENING = ("udpin", "udp", "tcpin")


def _resolve(host: str, port: int, kind: int, timeout_s: float) -> str | None:
    """Why `host` does not resolve within `timeout_s` (getaddrinfo has no timeout of its own: a thread
    asks, we wait for it a bounded time), or None when it does."""
    if host == "localhost":
        return None
    try:
        ipaddress.ip_address(host)
        return None
    except ValueError:
        pass
    answer: list[str | None] = []

    def ask() -> None:
        try:
            socket.getaddrinfo(host, port, socket.AF_INET, kind)
            answer.append(None)
        except (OSError, UnicodeError) as error:
            answer.append(f"host {host!r} does not resolve ({getattr(error, 'strerror', None) or error})")

    asking = threading.Thread(target=ask, name="mavlink-out-resolve", daemon=True)
    asking.start()
    asking.join(timeout_s)
    return answer[0] if answer else f"host {host!r} did not resolve in {timeout_s:g} s"


def _bind_problem(host: str, port: int, kind: int) -> str | None:
    """Why a listening connection cannot take (host, port) now, or None."""
    with socket.socket(socket.AF_INET, kind) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as error:
            return f"cannot listen on {host}:{port} ({(error.strerror or str(error)).lower()})"
    return None


def check_connection(connection: str, flag: str = "--mavlink-out",
                     resolve_timeout_s: float = RESOLVE_TIMEOUT_S) -> None:
    """A pymavlink connection string the bridge can open, checked before any process starts; UserError
    (one line naming `flag` and the value) otherwise: a port outside 1-65535, a host that does not resolve
    within `resolve_timeout_s`, an address we cannot listen on, a serial port without pyserial or absent."""
    named = f"{flag} {connection!r}"
    network = _NETWORK.match(connection)
    if network is None:
        if _SERIAL.match(connection):
            _check_serial(connection, named)
            return
        raise UserError(f"{named}: a pymavlink connection string like udpout:127.0.0.1:14550, "
                        "udpin:0.0.0.0:14550, tcp:HOST:PORT or /dev/ttyUSB0")
    scheme, host, port_text = network.groups()
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise UserError(f"{named}: port {port_text} must be 1-65535")
    kind = socket.SOCK_STREAM if scheme.startswith("tcp") else socket.SOCK_DGRAM
    problem = _resolve(host, port, kind, resolve_timeout_s)
    if problem is None and scheme in _LISTENING:
        problem = _bind_problem(host, port, kind)
    if problem is not None:
        raise UserError(f"{named}: {problem}")


def _check_serial(connection: str, named: str) -> None:
    if importlib.util.find_spec("serial") is None:
        raise UserError(f"{named}: a serial link needs pyserial, which is not installed (pip install pyserial); "
                        "or bridge over the network, e.g. udpout:127.0.0.1:14550")
    device = connection.split(",", 1)[0]
    if device.startswith("/dev/") and not os.path.exists(device):
        raise UserError(f"{named}: no such serial device {device}")


def split_frames(buffer: bytearray) -> list[bytes]:
    """Complete MAVLink 2 frames from the front of a byte stream (removed from `buffer`); a partial
    frame at the end stays for the next read. Bytes that cannot start a frame are discarded."""
    frames: list[bytes] = []
    while True:
        start = buffer.find(b"\xfd")
        if start < 0:
            buffer.clear()
            return frames
        if start:
            del buffer[:start]
        if len(buffer) < 3:
            return frames
        length = 12 + buffer[1] + (13 if buffer[2] & 0x01 else 0)
        if len(buffer) < length:
            if len(buffer) > MAX_BUFFER:
                del buffer[:1]
                continue
            return frames
        frames.append(bytes(buffer[:length]))
        del buffer[:length]


class UplinkGate:
    """What the bridge lets up to the robots, as a pure object: a frame and the wall time in, the robots
    and the bytes to send them out (or nothing, counted in `counts`)."""

    def __init__(self, robots: int, key: SigningKey | None, wall_time_s: float, unsigned_gcs: bool = False,
                 system_id: int = 255, log_every_s: float = LOG_EVERY_S) -> None:
        self.robots, self.key, self.unsigned_gcs = robots, key, unsigned_gcs and key is not None
        self.log_every_s = log_every_s
        checking = key is not None and not self.unsigned_gcs
        # With the key, the reader verifies as a robot does; untargeted messages may come unsigned.
        self.reader = MavlinkCodec(system_id, 190, signing_key=key if checking else None,
                                   initial_timestamp=signing_timestamp(wall_time_s),
                                   allow_unsigned_callback=self._untargeted if checking else None)
        self.signers: dict[tuple[int, int], MavlinkCodec] = {}
        self.counts: Counter[str] = Counter()
        self._logged_s: float | None = None
        self._logged_rejections = 0

    def _untargeted(self, msg_id: int) -> bool:
        cls = self.reader.dialect.mavlink_map.get(msg_id)
        return cls is not None and "target_system" not in cls.fieldnames

    @property
    def rejections(self) -> int:
        return sum(self.counts[f"rejected_{reason}"] for reason in SECURITY_REASONS)

    def admit(self, frame: bytes, wall_time_s: float) -> tuple[list[int], bytes]:
        """The robots (0-based) this frame goes up to and the bytes to send them; ([], b"") for none."""
        before = {reason: self.reader.dropped[reason] for reason in SECURITY_REASONS}
        messages = self.reader.decode(frame)
        for reason in SECURITY_REASONS:
            self.counts[f"rejected_{reason}"] += self.reader.dropped[reason] - before[reason]
        if not messages:
            if not any(self.reader.dropped[reason] > before[reason] for reason in SECURITY_REASONS):
                self.counts["frames_in_dropped"] += 1
            return [], b""
        message = messages[0]
        self.counts["frames_in"] += 1
        target = getattr(message, "target_system", None)
        if target is None:
            self.counts["frames_in_untargeted"] += 1  # the peer's HEARTBEAT and the like: not for robots
            return [], b""
        robots = list(range(self.robots)) if target == 0 else [target - 1] if 1 <= target <= self.robots else []
        if not robots:
            self.counts["frames_in_other_target"] += 1
            return [], b""
        data = self._resign(message, wall_time_s) if self.unsigned_gcs else frame
        self.counts["frames_up"] += len(robots)
        return robots, data

    def _resign(self, message, wall_time_s: float) -> bytes:
        source = (message.get_srcSystem(), message.get_srcComponent())
        signer = self.signers.get(source)
        if signer is None:
            signer = self.signers[source] = MavlinkCodec(
                source[0], source[1], signing_key=self.key, sign_outgoing=True,
                initial_timestamp=signing_timestamp(wall_time_s), link_id=BRIDGE_LINK_ID)
        signer.advance_signing_clock(signing_timestamp(wall_time_s))
        signer.mav.seq = message.get_seq()  # keep the peer's sequence numbers (its loss accounting)
        return signer.encode(message)

    def log_line(self, now_s: float) -> str | None:
        """One line on frames rejected since the last line, at most every `log_every_s`; else None."""
        total = self.rejections
        if total == self._logged_rejections:
            return None
        if self._logged_s is not None and now_s - self._logged_s < self.log_every_s:
            return None
        self._logged_s, new = now_s, total - self._logged_rejections
        self._logged_rejections = total
        parts = ", ".join(f"{reason} {self.counts[f'rejected_{reason}']}" for reason in SECURITY_REASONS)
        return (f"ground: MAVLink bridge rejected {new} frame(s) from the peer not signed with the mission key "
                f"(total: {parts})")


class MavlinkBridge:
    """One pymavlink connection joined to the robots' MAVLink topics on the bus."""

    def __init__(self, bus, connection: str, robots: int, key: SigningKey | None, system_id: int = 255,
                 unsigned_gcs: bool | None = None) -> None:
        from pymavlink import mavutil  # only when a bridge is asked for

        if unsigned_gcs is None:
            unsigned_gcs = os.environ.get(UNSIGNED_GCS_ENV, "") not in ("", "0")
        self.bus, self.robots, self.key = bus, robots, key
        self.connection_string = connection
        self.gate = UplinkGate(robots, key, time.time(), unsigned_gcs, system_id)
        self.counts = self.gate.counts
        if self.gate.unsigned_gcs:
            _log("ground: WARNING: --mavlink-unsigned-gcs: the bridge signs whatever reaches "
                 f"{connection} with the mission key: anyone who can reach it commands the team")
        self.connection = mavutil.mavlink_connection(connection, source_system=system_id, source_component=190,
                                                     dialect="common", autoreconnect=True)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        bus.subscribe_callback(bus.topics.mavlink_down("*"), self._on_down)
        self._thread = threading.Thread(target=self._read_loop, name="mavlink-bridge", daemon=True)
        self._thread.start()

    # -- robots -> peer --------------------------------------------------------------------------------
    def _on_down(self, sample) -> None:
        payload = bytes(sample.payload.to_bytes())
        buffer = bytearray(payload)
        with self._lock:
            for frame in split_frames(buffer):
                self.connection.write(frame)
                self.counts["frames_out"] += 1

    # -- peer -> robots --------------------------------------------------------------------------------
    def _read_loop(self) -> None:
        buffer = bytearray()
        fd = getattr(self.connection, "fd", None)
        while not self._stop.is_set():
            try:
                if fd is not None:
                    ready, _, _ = select.select([fd], [], [], 0.1)
                    if not ready:
                        continue
                else:
                    time.sleep(0.005)
                data = self.connection.recv(4096)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                self.counts["read_errors"] += 1
                time.sleep(0.1)
                continue
            if not data:
                continue
            buffer.extend(data if isinstance(data, bytes | bytearray) else str(data).encode("latin-1"))
            for frame in split_frames(buffer):
                self._forward_up(frame)

    def _forward_up(self, frame: bytes) -> None:
        robots, data = self.gate.admit(frame, time.time())
        for robot in robots:
            self.bus.put(self.bus.topics.mavlink_up(robot), data)
        line = self.gate.log_line(time.monotonic())
        if line:
            _log(line)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        try:
            self.connection.close()
        except OSError:
            pass


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)
