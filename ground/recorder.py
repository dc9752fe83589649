"""MCAP recording of everything on the bus, with a JSON schema for every channel.

Channels are named by the bus key below the mission (`sensor/0`, `command/1`, `truth`, ...); MAVLink
frames are decoded and recorded per message type (`mavlink/down/0/HEARTBEAT`), each with the schema
of its fields. Chunks are small and the file is flushed every second, so a killed run leaves a file
readable (by the non-seeking reader) up to its last second or so; a clean stop writes the index.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from craterhaul.messages import Control, PlantTruth, RobotInput, RobotOutput, json_schema

CHUNK_BYTES = 64 * 1024
FLUSH_EVERY_S = 1.0

# Which message class each bus key carries (by its first segment below the mission).
KEY_CLASSES = {"sensor": RobotInput, "command": RobotOutput, "truth": PlantTruth, "control": Control}

_MAVLINK_TYPES = {"char": {"type": "string"}, "float": {"type": "number"}, "double": {"type": "number"}}


def mavlink_schema(message: Any) -> dict:
    """A JSON schema from a pymavlink message's declared fields."""
    properties: dict[str, Any] = {"mavpackettype": {"type": "string"}, "sysid": {"type": "integer"}}
    for name, kind, length in zip(message.fieldnames, message.fieldtypes, message.array_lengths, strict=True):
        scalar = _MAVLINK_TYPES.get(kind, {"type": "integer"})
        properties[name] = {"type": "array", "items": scalar} if length and kind != "char" else scalar
    return {"title": f"mavlink.{message.get_type()}", "type": "object", "properties": properties}


class Recorder:
    """Thread-safe MCAP writer: `record(key, payload)` from any Zenoh callback thread."""

    def __init__(self, path: str | Path, mission_root: str, mavlink_codec=None):
        self.path = Path(path)
        self._stream = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._stream, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="craterhaul")
        self._prefix = mission_root + "/"
        self._codec = mavlink_codec
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence = 0
        self._lock = threading.Lock()
        self._last_flush = time.monotonic()
        self.messages = 0
        self.closed = False

    def _schema_id(self, name: str, schema: dict) -> int:
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        return self._schemas[name]

    def _channel_id(self, topic: str, schema_name: str, schema: dict) -> int:
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=self._schema_id(schema_name, schema))
        return self._channels[topic]

    def _write(self, topic: str, schema_name: str, schema: dict, data: bytes, log_time_ns: int) -> None:
        channel = self._channel_id(topic, schema_name, schema)
        self._sequence += 1
        self._writer.add_message(channel_id=channel, log_time=log_time_ns, data=data,
                                 publish_time=log_time_ns, sequence=self._sequence)
        self.messages += 1

    def record(self, key: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """Record one bus sample (its key expression and payload)."""
        log_time_ns = time.time_ns() if log_time_ns is None else log_time_ns
        topic = key[len(self._prefix):] if key.startswith(self._prefix) else key
        head = topic.split("/", 1)[0]
        with self._lock:
            if self.closed:
                return
            if head == "mavlink":
                self._record_mavlink(topic, payload, log_time_ns)
            elif head in KEY_CLASSES:
                cls = KEY_CLASSES[head]
                self._write(topic, cls.__name__, json_schema(cls), payload, log_time_ns)
            else:
                self._write(topic, "raw", {"type": "object"}, payload if payload[:1] in b"{[" else
                            json.dumps({"hex": payload.hex()}).encode(), log_time_ns)
            self._maybe_flush()

    def record_json(self, topic: str, schema_name: str, schema: dict, value: Any) -> None:
        """Record a value the ground station itself produced (events, summaries)."""
        with self._lock:
            if not self.closed:
                self._write(topic, schema_name, schema, json.dumps(value).encode(), time.time_ns())

    def _record_mavlink(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        if self._codec is None:
            return
        for message in self._codec.decode(payload):
            name = message.get_type()
            data = message.to_dict()
            data["sysid"] = message.get_srcSystem()
            self._write(f"{topic}/{name}", f"mavlink.{name}", mavlink_schema(message),
                        json.dumps(data, default=_jsonable).encode(), log_time_ns)

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= FLUSH_EVERY_S:
            self._stream.flush()
            self._last_flush = now

    def close(self) -> None:
        """Finish the file: the summary and index sections a seeking reader needs."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.finish()
            self._stream.close()


def _jsonable(value: Any) -> Any:
    if isinstance(value, bytes | bytearray):
        return value.hex()
    return str(value)
