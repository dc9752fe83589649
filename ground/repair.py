"""A finalized, indexed copy of a crashed or damaged MCAP log (`craterhaul review LOG --repair OUT.mcap`).

A writer that was killed leaves no summary section: mcap's seeking reader (`make_reader`) then raises at
once, and its `NonSeekingReader` only reads such a file with `log_time_order=False`. The copy is read with
the review's own reader (`ground/review_reader.py`: every message up to the break, past damaged chunks, and
the whole zstd blocks of a cut chunk) and written anew by mcap's writer, footer, summary and indexes
included, so any MCAP tool opens it. Schemas, channels, sequences and times are kept; a channel whose
record was lost with the damage is written under a stand-in topic. The copy is written beside OUT under
a temporary name and renamed into place when it is complete: a failure never leaves half a file at OUT.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Header
from mcap.writer import CompressionType, Writer

from craterhaul.errors import UserError
from ground.review_reader import MAGIC, ReadState, _stream, channel_info, check_mcap, nothing_read, read_messages

REPAIR_METADATA = "craterhaul.repair"


@dataclass
class RepairReport:
    """What the copy holds and where the original broke."""

    source: Path
    out: Path
    saved: int
    channels: int
    state: ReadState
    lost_channels: list[int] = field(default_factory=list)  # channel ids whose record was lost

    def where_it_broke(self) -> str:
        """In words: where reading stopped and the damaged parts stepped over; "whole" for an intact log."""
        state = self.state
        parts = [f"damaged {skip.what} at bytes {skip.start_byte}-{skip.end_byte} skipped ({skip.reason}"
                 + (f", {skip.messages} messages lost)" if skip.messages is not None else ")")
                 for skip in state.skipped]
        if not state.complete:
            parts.append(f"broke at byte {state.good_until_byte} of {state.size_bytes}: {state.stop_reason}"
                         + (f" ({state.partial_chunk_messages} messages salvaged from the cut chunk)"
                            if state.partial_chunk_messages else ""))
        return "; ".join(parts) or "the log was whole (footer and index intact)"


def check_target(log: Path, out: str | Path, overwrite: bool) -> Path:
    """Where the copy may go, or a one-line UserError: never the log itself, an existing file only with
    `overwrite`, never a directory, and into a directory that exists."""
    if str(out) == "":  # before Path, which reads '' as '.'
        raise UserError("--repair '': name the file for the repaired copy")
    out = Path(out)
    if out.exists() and (out.resolve() == log.resolve() or os.path.samefile(out, log)):
        raise UserError(f"--repair {out}: that is the log itself; write the copy to another file (the crashed log "
                        "is the evidence)")
    if out.is_dir():
        raise UserError(f"--repair {out}: is a directory; name the file for the repaired copy")
    if out.exists() and not overwrite:
        raise UserError(f"--repair {out}: already exists; add --overwrite to replace it")
    if not out.parent.is_dir():
        raise UserError(f"--repair {out}: directory {out.parent} does not exist")
    if not os.access(out.parent, os.W_OK | os.X_OK):  # the copy is made beside its name, then renamed onto it
        raise UserError(f"--repair {out}: directory {out.parent} is not writable")
    return out


def _header(data: bytes) -> tuple[str, str]:
    """The profile and library of the original's header record, if it is intact."""
    try:
        if data[len(MAGIC)] == 0x01:
            length = int.from_bytes(data[len(MAGIC) + 1:len(MAGIC) + 9], "little")
            header = Header.read(_stream(data, len(MAGIC) + 9, len(MAGIC) + 9 + length))
            return header.profile, header.library
    except Exception:  # noqa: BLE001 - a damaged header: the copy gets a plain one
        pass
    return "", ""


def repair_log(log: str | Path, out: str | Path, overwrite: bool = False) -> RepairReport:
    """Write a finalized, indexed copy of `log` to `out` with every message that can be read."""
    log = check_mcap(log)
    out = check_target(log, out, overwrite)
    messages: list[tuple[int, int, bytes, int, int]] = []
    state = ReadState(size_bytes=0, full_messages=True)
    read_messages(log, lambda channel, time, data, sequence, publish:
                  messages.append((channel, time, bytes(data), sequence, publish)), state)
    if not messages:
        raise nothing_read(log, state)
    with open(log, "rb") as stream:
        profile, library = _header(stream.read(64 * 1024))
    try:
        descriptor, temporary = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".partial")
    except OSError as error:
        raise UserError(f"--repair {out}: cannot write in {out.parent} ({error.strerror})") from None
    try:
        with os.fdopen(descriptor, "wb") as stream:
            report = _write_copy(stream, log, out, messages, state, profile, library)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, out)
    except OSError as error:  # a full disk, a quota: no half copy is left, the log is untouched
        Path(temporary).unlink(missing_ok=True)
        raise UserError(f"--repair {out}: cannot write the copy ({error.strerror})") from None
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return report


def _write_copy(stream, log: Path, out: Path, messages: list[tuple[int, int, bytes, int, int]], state: ReadState,
                profile: str, library: str) -> RepairReport:
    writer = Writer(stream, compression=CompressionType.ZSTD)
    writer.start(profile=profile, library=f"craterhaul repair of {library or 'an unknown writer'}")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    lost: list[int] = []
    for channel, log_time, data, sequence, publish in messages:
        new_id = channels.get(channel)
        if new_id is None:
            new_id = channels[channel] = _register_channel(writer, state, channel, schemas, lost)
        writer.add_message(channel_id=new_id, log_time=log_time, data=data, publish_time=publish, sequence=sequence)
    report = RepairReport(log, out, len(messages), len(channels), state, lost)
    writer.add_metadata(REPAIR_METADATA, {"source": str(log), "source_bytes": str(state.size_bytes),
                                          "messages_saved": str(len(messages)),
                                          "where_it_broke": report.where_it_broke()})
    writer.finish()
    return report


def _register_channel(writer: Writer, state: ReadState, channel: int, schemas: dict[int, int], lost: list[int]) -> int:
    record = state.channel_records.get(channel)
    if record is None:  # lost with the damage: its messages are kept under a stand-in topic, without a schema
        lost.append(channel)
        return writer.register_channel(topic=channel_info(state, channel).topic, message_encoding="",
                                       schema_id=0, metadata={REPAIR_METADATA: "the channel record was lost"})
    schema_id = 0
    schema = state.schema_records.get(record.schema_id) if record.schema_id else None
    if schema is not None:
        schema_id = schemas.get(schema.id) or writer.register_schema(schema.name, schema.encoding, schema.data)
        schemas[schema.id] = schema_id
    return writer.register_channel(topic=record.topic, message_encoding=record.message_encoding, schema_id=schema_id,
                                   metadata=dict(record.metadata))
