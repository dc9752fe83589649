"""`--export TOPIC`: one channel (or one MAVLink message type on every link) as CSV, nested fields flattened."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import orjson

from craterhaul.errors import UserError
from ground.review_reader import ReadState, channel_info, nothing_read, read_messages


def flatten(value: Any, prefix: str = "", into: dict[str, Any] | None = None) -> dict[str, Any]:
    """{"status": {"position": [1, 2]}} -> {"status.position.0": 1, "status.position.1": 2}."""
    into = {} if into is None else into
    if isinstance(value, dict):
        for key, item in value.items():
            flatten(item, f"{prefix}.{key}" if prefix else str(key), into)
    elif isinstance(value, list):
        if not value:
            into[prefix] = ""
        for index, item in enumerate(value):
            flatten(item, f"{prefix}.{index}" if prefix else str(index), into)
    else:
        into[prefix or "value"] = value
    return into


def _matches(topic: str, wanted: str) -> bool:
    # A bare MAVLink type (HEARTBEAT) selects mavlink/<up|down>/<i>/HEARTBEAT on every robot's link.
    if topic == wanted:
        return True
    parts = topic.split("/")
    return "/" not in wanted and parts[0] == "mavlink" and len(parts) == 4 and parts[3] == wanted


def export_csv(path: str | Path, wanted: str) -> tuple[str, int, ReadState]:
    """The CSV text of every message on `wanted`, in file order; (text, rows, read state)."""
    state = ReadState(size_bytes=0)
    selected: dict[int, str | None] = {}
    rows: list[tuple[int, str, dict[str, Any]]] = []
    read = [0]

    def sink(channel: int, log_time_ns: int, data: bytes) -> None:
        read[0] += 1
        topic = selected.get(channel, "")
        if topic == "":
            info = channel_info(state, channel)
            topic = selected[channel] = info.topic if _matches(info.topic, wanted) else None
        if topic is not None:
            try:
                value = orjson.loads(data)
            except orjson.JSONDecodeError:
                value = {"raw": data.hex()}
            rows.append((log_time_ns, topic, flatten(value)))

    read_messages(path, sink, state)
    if not read[0]:
        raise nothing_read(path, state)
    if not rows:
        topics = sorted({info.topic for info in state.channels.values()})
        hint = ", ".join(topics[:8]) + (", ..." if len(topics) > 8 else "")
        raise UserError(f"--export {wanted}: no such channel or MAVLink message type in the log (channels: {hint})")
    columns: dict[str, None] = {}
    for _, _, fields in rows:
        for name in fields:
            columns.setdefault(name, None)
    several = len({topic for _, topic, _ in rows}) > 1
    header = ["log_time_ns", *(["topic"] if several else []), *columns]
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    for log_time_ns, topic, fields in rows:
        writer.writerow([log_time_ns, *([topic] if several else []), *(fields.get(c, "") for c in columns)])
    return text.getvalue(), len(rows), state
