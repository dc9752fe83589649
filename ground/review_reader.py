"""A fast, forgiving MCAP reader for log review: every message it can reach, past damage too.

mcap's own readers parse each record into a dataclass; at a million messages that alone costs
seconds, and the seeking reader refuses a file without its summary section. This one walks the
top-level records (the format is a flat sequence of opcode, u64 length, body), lets mcap's record
classes parse the few records that are not messages (the footer, chunk headers and indexes, channels,
schemas, message indexes), decompresses each chunk whole and yields `(channel_id, log_time_ns, data)`
with one `unpack_from` per message.

Every record carries its own length, so a damaged record whose length is sane (it ends inside the
file and the next record starts with an MCAP opcode) is stepped over: `ReadState.skipped` says which
bytes, and, from the message index records the writer put after a chunk, how many messages and which
log-time span went with it. A length that cannot be followed (past the end of a whole file, or onto
no record) is read past by the summary's chunk index: reading goes on at the next chunk it knows.
Without one, a file that ends mid-record, or such a length, stops the reading cleanly: `ReadState`
says where and why.
"""

from __future__ import annotations

import bisect
import io
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Footer, MessageIndex, Schema

from craterhaul.errors import UserError

MAGIC = b"\x89MCAP0\r\n"
TRAILING_BYTES = "trailing bytes"  # a Skipped part after the closing magic: nothing of the log follows it
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = (Opcode.FOOTER, Opcode.SCHEMA, Opcode.CHANNEL,
                                                        Opcode.MESSAGE, Opcode.CHUNK)
OP_MESSAGE_INDEX, OP_CHUNK_INDEX = Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX
KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
# Opcodes 0x80 and up are private to an application and 0 is none; 0x11-0x7F are kept for future
# MCAP versions (skipped, as the spec asks).
RECORD_SIZE_LIMIT = 4 * 2**30  # mcap's StreamReader's default record_size_limit: longer is not believed
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER_BYTES = 9 + 20  # opcode, length, summary start, summary offset start, summary crc
_PARSE_ERRORS = (ValueError, struct.error, zstandard.ZstdError, UnicodeDecodeError, EndOfFile)


@dataclass
class ChannelInfo:
    id: int
    topic: str
    schema_name: str
    message_encoding: str


@dataclass
class Skipped:
    """A damaged record the reader stepped over, by its own length, to read on from the next one."""

    start_byte: int
    end_byte: int  # exclusive: where the next record starts
    what: str  # "chunk", "record"
    reason: str
    messages: int | None = None  # from the chunk's message index records, when they could be read
    first_log_ns: int | None = None  # from the message index, else the chunk's header
    last_log_ns: int | None = None
    indexed: bool = False  # the count and times come from the message index


@dataclass
class ReadState:
    """How far the file could be read, what was skipped, and why it stopped if it stopped early."""

    size_bytes: int
    good_until_byte: int = 0
    complete: bool = False  # the footer and closing magic were read (`skipped` may still hold parts)
    stop_reason: str = ""
    chunks: int = 0
    partial_chunk_messages: int = 0  # recovered from a cut chunk by streaming decompression
    skipped: list[Skipped] = field(default_factory=list)
    schemas: dict[int, str] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    # The records themselves (schema data, channel metadata), for a copy of the log (`ground/repair.py`).
    schema_records: dict[int, Schema] = field(default_factory=dict)
    channel_records: dict[int, Channel] = field(default_factory=dict)
    # The sink also gets each message's sequence and publish time: sink(channel, log_time, data, sequence, publish).
    full_messages: bool = False


def check_mcap(path: str | Path) -> Path:
    """The path of a readable MCAP file, or a one-line UserError."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such file")
    if path.is_dir():
        raise UserError(f"{path}: is a directory, not an MCAP log")
    try:
        with open(path, "rb") as stream:
            head = stream.read(len(MAGIC))
    except OSError as error:
        raise UserError(f"{path}: cannot read ({error.strerror})") from None
    if head != MAGIC:
        raise UserError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    return path


def nothing_read(path: str | Path, state: ReadState) -> UserError:
    """The one-line error for a log of which no message could be read (nothing to review or export)."""
    why = [f"damaged {skip.what} at byte {skip.start_byte} skipped: {skip.reason}" for skip in state.skipped[:1]]
    why += [state.stop_reason] if state.stop_reason else []
    return UserError(f"{path}: no message could be read: {'; '.join(why) or 'a whole MCAP file without any'}")


def channel_info(state: ReadState, channel: int) -> ChannelInfo:
    """A channel by id; one whose record was lost (a damaged file) is registered under a stand-in topic."""
    info = state.channels.get(channel)
    if info is None:
        info = state.channels[channel] = ChannelInfo(channel, f"(channel {channel}: its record was lost)", "", "")
    return info


def _stream(buffer: bytes | memoryview, start: int, end: int) -> ReadDataStream:
    """mcap's reading stream over one record's body."""
    return ReadDataStream(io.BytesIO(buffer[start:end]))


def _string(buffer: bytes | memoryview, offset: int) -> tuple[str, int]:
    (length,) = struct.unpack_from("<I", buffer, offset)
    offset += 4
    return bytes(buffer[offset:offset + length]).decode("utf-8", "replace"), offset + length


def _decompress(compression: str, data: bytes, size: int) -> tuple[bytes, bool]:
    """The chunk's records; the flag says whether all of them came out."""
    if compression == "":
        return data, True
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size), True
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data), True
    raise ValueError(f"unknown chunk compression {compression!r}")


def _salvage(compression: str, data: bytes) -> bytes:
    """Whatever a cut zstd chunk still decompresses to (whole zstd blocks only)."""
    if compression == "":
        return data
    if compression != "zstd":
        return b""
    try:
        return zstandard.ZstdDecompressor().decompressobj().decompress(data)
    except zstandard.ZstdError:
        return b""


MessageSink = Callable[[int, int, bytes], None]
SkipSink = Callable[[Skipped], None]


def _register(record: Schema | Channel, state: ReadState) -> None:
    if isinstance(record, Schema):
        state.schemas[record.id] = record.name
        state.schema_records[record.id] = record
    else:
        state.channel_records[record.id] = record
        state.channels[record.id] = ChannelInfo(record.id, record.topic, state.schemas.get(record.schema_id, ""),
                                                record.message_encoding)


def _records(buffer: bytes, state: ReadState, sink: MessageSink, base: int, strict: bool) -> int:
    """Parse a run of records (top level or a chunk's inside); returns the number of messages.

    `strict` (the inside of a fully decompressed chunk) raises on a cut record; otherwise a cut
    record ends the run quietly (a salvaged partial chunk).
    """
    unpack_record, unpack_message = _RECORD.unpack_from, _MESSAGE.unpack_from
    offset, end, count, full = 0, len(buffer), 0, state.full_messages
    while offset + 9 <= end:
        opcode, length = unpack_record(buffer, offset)
        body = offset + 9
        if body + length > end:
            if strict:
                raise ValueError(f"record at byte {base + offset} runs past its chunk")
            break
        if opcode == OP_MESSAGE:
            channel, sequence, log_time, publish = unpack_message(buffer, body)
            if full:
                sink(channel, log_time, buffer[body + 22:body + length], sequence, publish)
            else:
                sink(channel, log_time, buffer[body + 22:body + length])
            count += 1
        elif opcode == OP_SCHEMA:
            _register(Schema.read(_stream(buffer, body, body + length)), state)
        elif opcode == OP_CHANNEL:
            _register(Channel.read(_stream(buffer, body, body + length)), state)
        offset = body + length
    return count


@dataclass
class _Summary:
    """What the summary section says about the data section: where each chunk starts (a place to read
    on from when a damaged length hides the next record) and where its message index records are."""

    chunks: dict[int, ChunkIndex] = field(default_factory=dict)  # by chunk start offset
    starts: list[int] = field(default_factory=list)  # the chunk starts in order, then the summary's start
    counted_until: int = 0  # the lost chunks before this offset are accounted for

    def next_start(self, offset: int) -> int | None:
        """The first chunk start (or the summary section) after `offset`."""
        index = bisect.bisect_right(self.starts, offset)
        return self.starts[index] if index < len(self.starts) else None


def _read_summary(data: bytes, state: ReadState) -> _Summary:
    """The schemas, channels and chunk indexes of the summary section, if the file ends with an intact footer.

    Read first, so that a damaged chunk that held a channel record (the writer puts each one in the
    chunk of its first message only) does not make that channel's later messages unreadable."""
    summary = _Summary()
    footer_at = len(data) - len(MAGIC) - _FOOTER_BYTES
    if footer_at < len(MAGIC) or data[-len(MAGIC):] != MAGIC or _RECORD.unpack_from(data, footer_at) != (OP_FOOTER, 20):
        return summary
    footer = Footer.read(_stream(data, footer_at + 9, footer_at + _FOOTER_BYTES))
    offset = footer.summary_start
    if not len(MAGIC) <= offset < footer_at:
        return summary
    summary_start = offset
    while offset + 9 <= footer_at:
        opcode, length = _RECORD.unpack_from(data, offset)
        after = offset + 9 + length
        if after > footer_at:
            break
        try:
            if opcode == OP_SCHEMA:
                _register(Schema.read(_stream(data, offset + 9, after)), state)
            elif opcode == OP_CHANNEL:
                _register(Channel.read(_stream(data, offset + 9, after)), state)
            elif opcode == OP_CHUNK_INDEX:
                index = ChunkIndex.read(_stream(data, offset + 9, after))
                if len(MAGIC) <= index.chunk_start_offset < summary_start:
                    summary.chunks[index.chunk_start_offset] = index
        except _PARSE_ERRORS:
            pass  # a damaged summary record: the data section's own records may still tell
        offset = after
    summary.starts = [*sorted(summary.chunks), summary_start]
    return summary


def read_messages(path: str | Path, sink: MessageSink, state: ReadState | None = None,
                  on_skip: SkipSink | None = None) -> ReadState:
    """Feed every readable message to `sink(channel_id, log_time_ns, data)`, in file order.

    Channels are registered in `state.channels` (pass your own `state` to see them from the sink)
    before their first message reaches the sink, unless the record that announced one was lost in a
    damaged file with a damaged summary too: a sink must allow for an id it does not find
    (`channel_info`). `on_skip(skipped)` is called when a damaged record is stepped over, before any
    message after it reaches the sink (its message count is filled in from the index records that
    follow it).
    """
    path = check_mcap(path)
    data = path.read_bytes()
    state = state if state is not None else ReadState(size_bytes=0)
    state.size_bytes = len(data)
    walk = _Walk(data, state, sink, on_skip)
    while walk.step():
        pass
    return state


class _Walk:
    """One walk over the top-level records of a file, record by record (`step`)."""

    def __init__(self, data: bytes, state: ReadState, sink: MessageSink, on_skip: SkipSink | None):
        self.data, self.view, self.size = data, memoryview(data), len(data)
        self.state, self.sink, self.on_skip = state, sink, on_skip
        self.summary = _read_summary(data, state)
        self.read_chunks: set[int] = set()
        self.offset = state.good_until_byte = len(MAGIC)
        self.last_skip: Skipped | None = None  # the record just skipped: its message index records follow it
        self.resyncing = False  # the previous record was skipped: this one must start like a record

    def step(self) -> bool:
        """Read the record at `offset`; False once the walk is over (`state.stop_reason` says why, if early)."""
        state, offset, size = self.state, self.offset, self.size
        if offset == size:
            state.stop_reason = "the file ends without a footer (the writer did not finish)"
            return False
        if offset + 9 > size:
            state.stop_reason = f"the file ends inside a record header at byte {offset}"
            return False
        opcode, length = _RECORD.unpack_from(self.data, offset)
        body, after = offset + 9, offset + 9 + length
        if self.resyncing and opcode not in KNOWN_OPCODES:
            return self._resync()
        if after > size:
            return self._past_the_end(opcode, length, body, after)
        self.resyncing = False
        if opcode == OP_MESSAGE_INDEX:
            if self.last_skip is not None:
                _count_lost(self.view, body, after, self.last_skip)
            self.offset = state.good_until_byte = after
            return True
        self.last_skip = None
        go_on = self._record(opcode, body, after)
        if go_on:
            self.offset = state.good_until_byte = after
        return go_on

    def _jump(self, point: int) -> bool:
        self.offset = self.state.good_until_byte = point
        self.last_skip, self.resyncing = None, False
        return True

    def _resync(self) -> bool:
        """After a skipped record, bytes that start no record: its length was damaged too."""
        offset, state = self.offset, self.state
        reason = f"no MCAP record starts at byte {offset} after it (its length was damaged too)"
        point = self._read_on(offset, "record", reason)
        if point is None:
            state.stop_reason = (f"{reason}, after the damaged record at byte {state.skipped[-1].start_byte}: "
                                 "the rest cannot be found")
            return False
        return self._jump(point)

    def _past_the_end(self, opcode: int, length: int, body: int, after: int) -> bool:
        """A record whose length runs past the end of the file: a damaged length, or a cut file."""
        offset, size, state = self.offset, self.size, self.state
        what = "chunk" if opcode == OP_CHUNK else "record"
        cut = opcode in KNOWN_OPCODES and length <= RECORD_SIZE_LIMIT
        claim = (f"a {what if cut else 'record'} at byte {offset} (opcode 0x{opcode:02x}) claims {length} bytes, "
                 f"more than the file's {size}")
        # With an intact footer and chunk index the file is whole: the length is damaged, not cut.
        point = self._read_on(offset, what, claim)
        if point is not None:
            return self._jump(point)
        if cut:
            state.stop_reason = f"the file ends inside a {what} at byte {offset} ({after - size} bytes of it missing)"
            if opcode == OP_CHUNK:
                _salvage_chunk(self.view, body, state, self.sink)
        else:  # not a length a writer could have meant: damaged bytes, nothing to step over
            state.stop_reason = f"{claim}: the bytes from there on are not MCAP records"
        return False

    def _record(self, opcode: int, body: int, after: int) -> bool:
        """One whole record: its messages to the sink, or stepped over when damaged; False after the footer."""
        state, view, offset = self.state, self.view, self.offset
        try:
            if opcode == OP_CHUNK:
                chunk = Chunk.read(_stream(view, body, after))
                inner, _ = _decompress(chunk.compression, chunk.data, chunk.uncompressed_size)
                if chunk.uncompressed_crc and zlib.crc32(inner) != chunk.uncompressed_crc:
                    raise ValueError("chunk CRC mismatch")
                _records(inner, state, self.sink, offset, strict=True)
                state.chunks += 1
                self.read_chunks.add(offset)
            elif opcode == OP_FOOTER:
                state.good_until_byte = after
                state.complete = self.data[after:after + len(MAGIC)] == MAGIC
                if not state.complete:
                    state.stop_reason = "the footer is not followed by the closing magic"
                elif len(self.data) > after + len(MAGIC):  # not the log's: appended, or a file written over
                    self._trailing_bytes(after + len(MAGIC))
                return False
            elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                _records(bytes(view[offset:after]), state, self.sink, offset, strict=True)
            elif opcode == 0 or opcode > 0x7F:
                # 0 and the high opcodes are not records of any MCAP version: the bytes are damaged.
                raise ValueError(f"opcode 0x{opcode:02x} is not an MCAP record")
        except _PARSE_ERRORS as error:
            self.last_skip = _skipped(view, offset, after, opcode, error)
            state.skipped.append(self.last_skip)
            self.summary.counted_until = max(self.summary.counted_until, after)  # its own index records count it
            self.resyncing = True
            if self.on_skip is not None:
                self.on_skip(self.last_skip)
        return True

    def _trailing_bytes(self, end: int) -> None:
        """Bytes after the closing magic: the log was read whole, but the file is not only the log (a write
        appended to it, or the rest of a longer file it was written over); a skipped part, so not `complete`."""
        skip = Skipped(end, len(self.data), TRAILING_BYTES, "after the footer and the closing magic, not part "
                       "of the log (appended to it, or left of a longer file written over)", messages=0)
        self.state.skipped.append(skip)
        self.state.good_until_byte = len(self.data)
        if self.on_skip is not None:
            self.on_skip(skip)

    def _read_on(self, at: int, what: str, reason: str) -> int | None:
        """Where to read on after a length that cannot be followed, from the summary's chunk index (None:
        nowhere). Everything up to there is one skipped part (continuing the one just before, if any)."""
        summary, state = self.summary, self.state
        point = summary.next_start(at)
        if point is None:
            return None
        if self.resyncing:  # the record just skipped ran on into these bytes: one part, counted anew from the index
            skip = state.skipped[-1]
            skip.end_byte, skip.reason = point, f"{skip.reason}; then {reason}"
            skip.messages, skip.first_log_ns, skip.last_log_ns, skip.indexed = None, None, None, False
            summary.counted_until = skip.start_byte
        else:
            skip = Skipped(at, point, what, reason)
            state.skipped.append(skip)
            if self.on_skip is not None:
                self.on_skip(skip)
        _count_unread_chunks(self.view, summary, self.read_chunks, skip, point)
        return point


def _skipped(view: memoryview, offset: int, after: int, opcode: int, error: Exception) -> Skipped:
    reason = f"{type(error).__name__}: {error}" if isinstance(error, (EndOfFile, struct.error)) else str(error)
    skip = Skipped(offset, after, "chunk" if opcode == OP_CHUNK else "record", reason)
    if opcode == OP_CHUNK:
        try:  # the header before the compressed data is often intact: the log-time span of its messages
            chunk = Chunk.read(_stream(view, offset + 9, after))
            if chunk.message_start_time <= chunk.message_end_time:
                skip.first_log_ns, skip.last_log_ns = chunk.message_start_time, chunk.message_end_time
        except _PARSE_ERRORS:
            pass
    return skip


def _count_lost(view: memoryview, body: int, after: int, skip: Skipped) -> None:
    """Add one message index record (one channel's messages in the chunk before it) to a skip's count."""
    try:
        index = MessageIndex.read(_stream(view, body, after))
    except _PARSE_ERRORS:
        return
    if not index.records:
        return
    times = [time for time, _ in index.records]
    first, last = min(times), max(times)
    if skip.indexed and skip.first_log_ns is not None and skip.last_log_ns is not None:
        first, last = min(first, skip.first_log_ns), max(last, skip.last_log_ns)
    skip.messages = (skip.messages or 0) + len(index.records)
    skip.first_log_ns, skip.last_log_ns, skip.indexed = first, last, True


def _count_unread_chunks(view: memoryview, summary: _Summary, read_chunks: set[int], skip: Skipped,
                         point: int) -> None:
    """Add the chunks the index places before `point` that were neither read nor counted yet to a skip:
    their messages (from their message index records), their log times, and the skip's first byte."""
    lost = [summary.chunks[start] for start in summary.starts[:-1]
            if summary.counted_until <= start < point and start not in read_chunks]
    summary.counted_until = max(summary.counted_until, point)
    if not lost:
        if skip.messages is None and not skip.indexed:
            skip.messages, skip.indexed = 0, True  # only index or padding bytes went: every chunk was read
        return
    skip.start_byte = min(skip.start_byte, lost[0].chunk_start_offset)
    first, last = min(c.message_start_time for c in lost), max(c.message_end_time for c in lost)
    if skip.indexed and skip.first_log_ns is not None and skip.last_log_ns is not None:
        first, last = min(first, skip.first_log_ns), max(last, skip.last_log_ns)
    skip.first_log_ns, skip.last_log_ns = first, last
    count = 0
    for chunk in lost:
        for offset in chunk.message_index_offsets.values():
            try:
                opcode, length = _RECORD.unpack_from(view, offset)
                if opcode != OP_MESSAGE_INDEX:
                    raise ValueError("no message index record there")
                count += len(MessageIndex.read(_stream(view, offset + 9, offset + 9 + length)).records)
            except _PARSE_ERRORS:
                skip.messages, skip.indexed = None, False  # some of it unknown: say so rather than guess
                return
    skip.messages, skip.indexed = (skip.messages or 0) + count, True


def _salvage_chunk(view: memoryview, body: int, state: ReadState, sink: MessageSink) -> None:
    try:
        compression, at = _string(view, body + 28)
        partial = _salvage(compression, bytes(view[at + 8:]))
        state.partial_chunk_messages = _records(partial, state, sink, body, strict=False)
    except (ValueError, struct.error, UnicodeDecodeError, EndOfFile):
        pass


def iter_messages(path: str | Path) -> Iterator[tuple[ChannelInfo, int, bytes]]:
    """Every readable message with its channel (a convenience for export; the review uses the sink)."""
    collected: list[tuple[int, int, bytes]] = []
    state = read_messages(path, lambda c, t, d: collected.append((c, t, d)))
    for channel, log_time, data in collected:
        yield channel_info(state, channel), log_time, data
