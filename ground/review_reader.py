"""A fast, forgiving MCAP reader for log review: every message up to the last good byte.

mcap's own readers parse each record into a dataclass; at a million messages that alone costs
seconds, and the seeking reader refuses a file without its summary section. This one walks the
records itself (the format is a flat sequence of opcode, u64 length, body), decompresses each
chunk whole and yields `(channel_id, log_time_ns, data)` with one `unpack_from` per message.
A file that ends or breaks mid-record stops cleanly: `ReadState` says where and why.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import zstandard

from craterhaul.errors import UserError

MAGIC = b"\x89MCAP0\r\n"
OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x02, 0x03, 0x04, 0x05, 0x06
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc


@dataclass
class ChannelInfo:
    id: int
    topic: str
    schema_name: str
    message_encoding: str


@dataclass
class ReadState:
    """How far the file could be read, and why it stopped if it stopped early."""

    size_bytes: int
    good_until_byte: int = 0
    complete: bool = False  # the footer and closing magic were read
    stop_reason: str = ""
    chunks: int = 0
    partial_chunk_messages: int = 0  # recovered from a cut chunk by streaming decompression
    schemas: dict[int, str] = field(default_factory=dict)
    channels: dict[int, ChannelInfo] = field(default_factory=dict)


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


def _records(buffer: bytes, state: ReadState, sink: MessageSink, base: int, strict: bool) -> int:
    """Parse a run of records (top level or a chunk's inside); returns the number of messages.

    `strict` (the inside of a fully decompressed chunk) raises on a cut record; otherwise a cut
    record ends the run quietly (a salvaged partial chunk).
    """
    unpack_record, unpack_message = _RECORD.unpack_from, _MESSAGE.unpack_from
    offset, end, count = 0, len(buffer), 0
    while offset + 9 <= end:
        opcode, length = unpack_record(buffer, offset)
        body = offset + 9
        if body + length > end:
            if strict:
                raise ValueError(f"record at byte {base + offset} runs past its chunk")
            break
        if opcode == OP_MESSAGE:
            channel, _sequence, log_time, _publish = unpack_message(buffer, body)
            sink(channel, log_time, buffer[body + 22:body + length])
            count += 1
        elif opcode == OP_SCHEMA:
            (schema_id,) = struct.unpack_from("<H", buffer, body)
            name, _ = _string(buffer, body + 2)
            state.schemas[schema_id] = name
        elif opcode == OP_CHANNEL:
            channel_id, schema_id = struct.unpack_from("<HH", buffer, body)
            topic, at = _string(buffer, body + 4)
            encoding, _ = _string(buffer, at)
            state.channels[channel_id] = ChannelInfo(channel_id, topic, state.schemas.get(schema_id, ""), encoding)
        offset = body + length
    return count


def read_messages(path: str | Path, sink: MessageSink, state: ReadState | None = None) -> ReadState:
    """Feed every readable message to `sink(channel_id, log_time_ns, data)`, in file order.

    Channels are registered in `state.channels` (pass your own `state` to see them from the sink)
    before their first message reaches the sink.
    """
    path = check_mcap(path)
    data = path.read_bytes()
    state = state if state is not None else ReadState(size_bytes=0)
    state.size_bytes = len(data)
    view = memoryview(data)
    offset = len(MAGIC)
    state.good_until_byte = offset
    while True:
        if offset == len(data):
            state.stop_reason = "the file ends without a footer (the writer did not finish)"
            break
        if offset + 9 > len(data):
            state.stop_reason = f"the file ends inside a record header at byte {offset}"
            break
        opcode, length = _RECORD.unpack_from(data, offset)
        body, after = offset + 9, offset + 9 + length
        if after > len(data):
            state.stop_reason = (f"the file ends inside a {'chunk' if opcode == OP_CHUNK else 'record'} "
                                 f"at byte {offset} ({after - len(data)} bytes of it missing)")
            if opcode == OP_CHUNK:
                _salvage_chunk(view, body, state, sink)
            break
        try:
            if opcode == OP_CHUNK:
                _, _, size, crc = _CHUNK_HEAD.unpack_from(data, body)
                compression, at = _string(view, body + 28)
                (records_length,) = struct.unpack_from("<Q", data, at)
                records = bytes(view[at + 8:at + 8 + records_length])
                inner, _ = _decompress(compression, records, size)
                if crc and zlib.crc32(inner) != crc:
                    raise ValueError("chunk CRC mismatch")
                _records(inner, state, sink, offset, strict=True)
                state.chunks += 1
            elif opcode == OP_FOOTER:
                state.good_until_byte = after
                state.complete = data[after:after + len(MAGIC)] == MAGIC
                if not state.complete:
                    state.stop_reason = "the footer is not followed by the closing magic"
                break
            elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                _records(bytes(view[offset:after]), state, sink, offset, strict=True)
            elif opcode == 0 or opcode > 0x7F:
                # 0 and the high opcodes are not records of any MCAP version: the bytes are damaged.
                raise ValueError(f"opcode 0x{opcode:02x} is not an MCAP record")
        except (ValueError, struct.error, zstandard.ZstdError, UnicodeDecodeError) as error:
            state.stop_reason = f"damaged record at byte {offset}: {error}"
            break
        offset = after
        state.good_until_byte = offset
    return state


def _salvage_chunk(view: memoryview, body: int, state: ReadState, sink: MessageSink) -> None:
    try:
        compression, at = _string(view, body + 28)
        partial = _salvage(compression, bytes(view[at + 8:]))
        state.partial_chunk_messages = _records(partial, state, sink, body, strict=False)
    except (ValueError, struct.error, UnicodeDecodeError):
        pass


def iter_messages(path: str | Path) -> Iterator[tuple[ChannelInfo, int, bytes]]:
    """Every readable message with its channel (a convenience for export; the review uses the sink)."""
    collected: list[tuple[int, int, bytes]] = []
    state = read_messages(path, lambda c, t, d: collected.append((c, t, d)))
    for channel, log_time, data in collected:
        yield state.channels[channel], log_time, data
