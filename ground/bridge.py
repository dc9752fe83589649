"""MAVLink bridge: every robot's telemetry out to a standard ground station, its commands in.

`craterhaul sil PROFILE --mavlink-out udpout:127.0.0.1:14550` (any pymavlink connection string) makes
the ground station open the connection with `mavutil.mavlink_connection`. Each frame a robot sends
on `mavlink_down(i)` goes out as one datagram, unchanged (signed frames too: a receiver without the
key accepts them). Frames from the peer addressed to a robot (target_system = robot id + 1, or 0 for
every robot) go up on `mavlink_up(i)`; when the mission is signed, the bridge re-signs them with the
mission key under the peer's own system and component ids, on link id BRIDGE_LINK_ID. So the peer
needs no key, and whoever can reach the bridge's port can command the robots: keep it on loopback
or a trusted link.
"""

from __future__ import annotations

import os
import select
import threading
import time
from collections import Counter

from craterhaul.mavlink.codec import MavlinkCodec, SigningKey, signing_timestamp

os.environ.setdefault("MAVLINK20", "1")  # before mavutil is imported anywhere: MAVLink 2 framing
BRIDGE_LINK_ID = 2
MAX_BUFFER = 1 << 16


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


class MavlinkBridge:
    """One pymavlink connection joined to the robots' MAVLink topics on the bus."""

    def __init__(self, bus, connection: str, robots: int, key: SigningKey | None, system_id: int = 255) -> None:
        from pymavlink import mavutil  # only when a bridge is asked for

        self.bus, self.robots, self.key = bus, robots, key
        self.connection_string = connection
        self.connection = mavutil.mavlink_connection(connection, source_system=system_id, source_component=190,
                                                     dialect="common", autoreconnect=True)
        self.reader = MavlinkCodec(system_id, 190)  # no key: reads signed or unsigned frames from the peer
        self.signers: dict[tuple[int, int], MavlinkCodec] = {}
        self.counts: Counter[str] = Counter()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._down_prefix = bus.topics.mavlink_down("")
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
        messages = self.reader.decode(frame)
        if not messages:
            self.counts["frames_in_dropped"] += 1
            return
        message = messages[0]
        self.counts["frames_in"] += 1
        target = getattr(message, "target_system", None)
        if target is None:
            self.counts["frames_in_untargeted"] += 1  # the peer's HEARTBEAT and the like: not for robots
            return
        robots = range(self.robots) if target == 0 else [target - 1] if 1 <= target <= self.robots else []
        if not robots:
            self.counts["frames_in_other_target"] += 1
            return
        data = frame if self.key is None else self._resign(message)
        for robot in robots:
            self.bus.put(self.bus.topics.mavlink_up(robot), data)
            self.counts["frames_up"] += 1

    def _resign(self, message) -> bytes:
        source = (message.get_srcSystem(), message.get_srcComponent())
        signer = self.signers.get(source)
        if signer is None:
            signer = self.signers[source] = MavlinkCodec(
                source[0], source[1], signing_key=self.key, sign_outgoing=True,
                initial_timestamp=signing_timestamp(time.time()), link_id=BRIDGE_LINK_ID)
        signer.advance_signing_clock(signing_timestamp(time.time()))
        signer.mav.seq = message.get_seq()  # keep the peer's sequence numbers (its loss accounting)
        return signer.encode(message)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        try:
            self.connection.close()
        except OSError:
            pass
