"""MAVLink 2 framing, signing and robust decoding, with no transport and no clock of its own.

One Zenoh sample may hold one or several frames. `MavlinkCodec.decode` splits a sample into frames with its
own framer rather than pymavlink's stateful parser, for three reasons:

* a sample is a complete unit: a frame cut at the end of one sample must be dropped, not glued onto the start
  of the next sample (which would cost that sample's first, valid frame);
* every dropped frame is counted by reason, and nothing raises;
* pymavlink's signature check records a stream's timestamp *before* it checks the signature, so one forged
  frame with a huge timestamp would make every later genuine frame of that stream look like a replay, and a
  wrongly signed frame is accepted as "unsigned" when the unsigned callback allows its id. Here the
  signature is verified first, then the timestamp, and a bad signature is always a rejection.

Encoding uses pymavlink's generated `pack` (CRC and, with a key, the signature block).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import sys
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from craterhaul.profile import Profile
from typing import Any

from fastcrc import crc16

from craterhaul.mavlink.dialect import load_dialect

mcrf4xx = crc16.mcrf4xx

SIGNING_KEY_BYTES = 32
# MAVLink signing timestamps count 10 us units since 2015-01-01 00:00:00 UTC.
SIGNING_EPOCH_UNIX_S = 1420070400
# A stream never seen before is accepted only if its timestamp is at most one minute behind ours (spec).
NEW_STREAM_TOLERANCE = 60 * 100_000

STX_V2 = 0xFD
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
MIN_FRAME_LEN = HEADER_LEN + CRC_LEN

# Drop reasons (keys of MavlinkCodec.dropped).
# GARBAGE: a run of bytes before a frame start (MAVLink 1 frames land here too: they cannot be signed).
GARBAGE = "garbage"
TRUNCATED = "truncated"  # a frame start whose declared length runs past the end of the sample
BAD_CRC = "bad_crc"
UNKNOWN_MESSAGE_ID = "unknown_message_id"
BAD_INCOMPAT_FLAGS = "bad_incompat_flags"
BAD_PAYLOAD = "bad_payload"
UNSIGNED = "unsigned"
BAD_SIGNATURE = "bad_signature"
REPLAY = "replay"
SECURITY_REASONS = (UNSIGNED, BAD_SIGNATURE, REPLAY)

# Messages that change the robot's state: with a key they must be signed, whatever the unsigned callback says.
MUST_SIGN_NAMES = frozenset(
    {"COMMAND_LONG", "COMMAND_INT", "PARAM_SET", "PARAM_EXT_SET", "SET_MODE", "SETUP_SIGNING"}
)


def signing_timestamp(unix_time_s: float) -> int:
    """The MAVLink signing timestamp (10 us units since 2015-01-01) for a Unix time: seed codecs with it."""
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * 100_000))


class SigningKeyError(ValueError):
    """A signing key file is missing, malformed or too open; the message is one line naming the file."""


class SigningKey:
    """A 32-byte MAVLink signing secret whose repr and str never show it."""

    __slots__ = ("_secret",)

    def __init__(self, secret: bytes) -> None:
        if not isinstance(secret, bytes | bytearray) or len(secret) != SIGNING_KEY_BYTES:
            raise SigningKeyError(f"a MAVLink signing key is {SIGNING_KEY_BYTES} bytes")
        self._secret = bytes(secret)

    @property
    def secret(self) -> bytes:
        return self._secret

    def fingerprint(self) -> str:
        """A short digest that tells keys apart without revealing them (compare both ends' fingerprints)."""
        return hashlib.sha256(b"craterhaul-key-fingerprint" + self._secret).hexdigest()[:12]

    def __repr__(self) -> str:
        return f"SigningKey(fingerprint={self.fingerprint()})"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SigningKey) and hmac.compare_digest(self._secret, other._secret)

    def __hash__(self) -> int:
        return hash(self.fingerprint())


def passphrase_key(passphrase: str) -> SigningKey:
    """The key MAVProxy's `signing key PASSPHRASE` signs with (SHA-256 of the ASCII passphrase), so a
    mission key made from a passphrase can be typed into MAVProxy."""
    if not passphrase or not passphrase.isascii():
        raise SigningKeyError("a signing passphrase is 1 or more ASCII characters")
    return SigningKey(hashlib.sha256(passphrase.encode("ascii")).digest())


def load_signing_key(path: str | os.PathLike[str]) -> SigningKey:
    """Read a key file: 64 hex digits (as write_signing_key writes) or 32 raw bytes, mode 0600 or tighter."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except FileNotFoundError:
        raise SigningKeyError(f"signing key file {path}: not found") from None
    except OSError as error:
        raise SigningKeyError(f"signing key file {path}: cannot read ({error.strerror})") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(
            f"signing key file {path}: readable by others (mode {stat.S_IMODE(mode):04o}); chmod 600 it"
        )
    if len(data) == SIGNING_KEY_BYTES:
        return SigningKey(data)
    text = data.strip()
    if len(text) == 2 * SIGNING_KEY_BYTES:
        try:
            return SigningKey(bytes.fromhex(text.decode("ascii")))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(
        f"signing key file {path}: {len(data)} bytes; expected {2 * SIGNING_KEY_BYTES} hex digits or "
        f"{SIGNING_KEY_BYTES} raw bytes"
    )


def signing_key_for(profile: Profile, warn=None) -> SigningKey | None:
    """The profile's signing key ([mavlink] key_file, relative to the profile), or None (unsigned).

    Raises SigningKeyError (one line naming the file) when the file is named but unusable. An unsigned
    profile prints one loud warning through `warn` (default: stderr); the key itself is never printed."""
    name = profile.mavlink.key_file
    if not name:
        (warn or _stderr)("WARNING: [mavlink] key_file is empty: MAVLink commands are NOT signed; "
                          "anyone on the bus can command the robots (craterhaul gcs keygen FILE)")
        return None
    try:
        return load_signing_key(profile.key_file_path())
    except SigningKeyError as error:
        raise SigningKeyError(f"[mavlink] key_file: {error}") from None


def _stderr(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def write_signing_key(path: str | os.PathLike[str], key: SigningKey | None = None) -> SigningKey:
    """Write a new random key (or the given one) as hex to a file created with mode 0600; never overwrites."""
    path = Path(path)
    key = key or SigningKey(secrets.token_bytes(SIGNING_KEY_BYTES))
    try:
        descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"signing key file {path}: already exists; not overwriting") from None
    except OSError as error:
        raise SigningKeyError(f"signing key file {path}: cannot create ({error.strerror})") from None
    with os.fdopen(descriptor, "w") as handle:
        handle.write(key.secret.hex() + "\n")
    return key


class _Decoder:
    """Per-message-type constants for turning a payload into a pymavlink message object."""

    __slots__ = ("cls", "unpacker", "size", "orders", "lengths", "has_arrays", "crc_extra")

    def __init__(self, cls: Any) -> None:
        self.cls = cls
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        self.orders = tuple(cls.orders)
        self.lengths = tuple(cls.lengths)
        self.has_arrays = sum(cls.lengths) != len(cls.lengths)
        self.crc_extra = bytes([cls.crc_extra])


class MavlinkCodec:
    """Encode message objects to MAVLink 2 frames and decode samples of frames, counting what is dropped.

    With a signing key every received frame must carry a valid signature with a fresh timestamp, except
    message types for which `allow_unsigned_callback(msg_id)` returns True; command, parameter-set and mission
    messages need a signature regardless. `initial_timestamp` seeds the signing clock: pass
    `signing_timestamp(time.time())` (0 would let a restarted sender's frames look like replays).
    """

    def __init__(
        self,
        system_id: int,
        component_id: int,
        signing_key: SigningKey | bytes | None = None,
        sign_outgoing: bool = False,
        initial_timestamp: int = 0,
        allow_unsigned_callback: Callable[[int], bool] | None = None,
        link_id: int = 0,
    ) -> None:
        self.dialect = load_dialect()
        if signing_key is not None and not isinstance(signing_key, SigningKey):
            signing_key = SigningKey(signing_key)
        if sign_outgoing and signing_key is None:
            raise SigningKeyError("sign_outgoing needs a signing key")
        self.system_id = system_id
        self.component_id = component_id
        self._key: SigningKey | None = signing_key
        self.allow_unsigned_callback = allow_unsigned_callback
        # The pymavlink object is used for encoding only (its *_encode helpers, seq, signing block).
        self.mav = self.dialect.MAVLink(None, system_id, component_id)
        self.mav.signing.link_id = link_id
        self.mav.signing.timestamp = int(initial_timestamp)
        if signing_key is not None and sign_outgoing:
            self.mav.signing.secret_key = signing_key.secret
            self.mav.signing.sign_outgoing = True
        self._stream_timestamps: dict[tuple[int, int, int], int] = {}
        self._decoders: dict[int, _Decoder] = {}
        self._map = self.dialect.mavlink_map
        self.must_sign_ids = frozenset(
            msg_id
            for msg_id, cls in self._map.items()
            if cls.msgname in MUST_SIGN_NAMES or cls.msgname.startswith("MISSION_")
        )
        self.dropped: Counter[str] = Counter()
        self.decoded_count = 0
        self.encoded_count = 0

    def __repr__(self) -> str:
        key = self._key.fingerprint() if self._key else None
        return (
            f"MavlinkCodec(system_id={self.system_id}, component_id={self.component_id}, "
            f"key_fingerprint={key}, sign_outgoing={self.mav.signing.sign_outgoing})"
        )

    # -- signing clock -------------------------------------------------------------------------------------

    @property
    def has_key(self) -> bool:
        return self._key is not None

    @property
    def signing_timestamp(self) -> int:
        return self.mav.signing.timestamp

    def advance_signing_clock(self, timestamp: int) -> None:
        """Move the signing clock forward (never back), e.g. from a wall clock the caller owns."""
        self.mav.signing.timestamp = max(self.mav.signing.timestamp, int(timestamp))

    # -- counters ------------------------------------------------------------------------------------------

    @property
    def dropped_total(self) -> int:
        return sum(self.dropped.values())

    @property
    def security_rejections(self) -> int:
        return sum(self.dropped[reason] for reason in SECURITY_REASONS)

    # -- encoding ------------------------------------------------------------------------------------------

    def encode(self, message: Any) -> bytes:
        """One MAVLink 2 frame for a pymavlink message object (signed if sign_outgoing)."""
        frame = message.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF
        self.encoded_count += 1
        return frame

    def encode_many(self, messages: Iterable[Any]) -> bytes:
        """Several frames in one buffer: one transport sample."""
        return b"".join(self.encode(message) for message in messages)

    # -- decoding ------------------------------------------------------------------------------------------

    def _decoder(self, msg_id: int) -> _Decoder | None:
        decoder = self._decoders.get(msg_id)
        if decoder is None:
            cls = self._map.get(msg_id)
            if cls is None:
                return None
            decoder = self._decoders[msg_id] = _Decoder(cls)
        return decoder

    def decode(self, sample: bytes | bytearray | memoryview) -> list[Any]:
        """Every valid frame in one sample, in order; anything else is counted in `dropped` and skipped."""
        data = bytes(sample)
        size = len(data)
        messages: list[Any] = []
        position = 0
        dropped = self.dropped
        while position < size:
            start = data.find(b"\xfd", position)
            if start < 0:
                dropped[GARBAGE] += 1
                break
            if start > position:
                dropped[GARBAGE] += 1
            if size - start < MIN_FRAME_LEN:
                dropped[TRUNCATED] += 1
                break
            payload_len = data[start + 1]
            flags = data[start + 2]
            if flags & ~IFLAG_SIGNED:
                # An unknown incompatibility flag means we cannot parse it; it may also be a stray 0xFD.
                dropped[BAD_INCOMPAT_FLAGS] += 1
                position = start + 1
                continue
            signed = flags & IFLAG_SIGNED
            crc_end = start + HEADER_LEN + payload_len
            end = crc_end + CRC_LEN + (SIGNATURE_LEN if signed else 0)
            if end > size:
                # Resync one byte on: the length byte may be the corrupted one and a whole frame may follow.
                dropped[TRUNCATED] += 1
                position = start + 1
                continue
            msg_id = data[start + 7] | (data[start + 8] << 8) | (data[start + 9] << 16)
            decoder = self._decoders.get(msg_id) or self._decoder(msg_id)
            if decoder is None:
                # Without its CRC_EXTRA the frame cannot be checked, so its length cannot be trusted either
                # (it may be a stray 0xFD): rescan from the next byte, as after a bad CRC.
                dropped[UNKNOWN_MESSAGE_ID] += 1
                position = start + 1
                continue
            crc = mcrf4xx(decoder.crc_extra, mcrf4xx(data[start + 1 : crc_end], 0xFFFF))
            if crc != data[crc_end] | (data[crc_end + 1] << 8):
                dropped[BAD_CRC] += 1
                position = start + 1
                continue
            position = end
            if self._key is not None:
                if signed:
                    reason = self._check_signature(data, start, end)
                    if reason is not None:
                        dropped[reason] += 1
                        if reason == BAD_SIGNATURE:
                            # A cut signed frame glued to the next one passes the CRC (which precedes the
                            # signature) but not the signature: rescan so the next frame is not lost.
                            position = start + 1
                        continue
                elif not self._unsigned_allowed(msg_id):
                    dropped[UNSIGNED] += 1
                    continue
            message = self._build(decoder, data, start, crc_end, end, msg_id, flags, crc)
            if message is None:
                dropped[BAD_PAYLOAD] += 1
                continue
            if self._key is not None and signed:
                message._signed = True
                message._link_id = data[end - SIGNATURE_LEN]
            messages.append(message)
        self.decoded_count += len(messages)
        return messages

    def _unsigned_allowed(self, msg_id: int) -> bool:
        if msg_id in self.must_sign_ids or self.allow_unsigned_callback is None:
            return False
        try:
            return bool(self.allow_unsigned_callback(msg_id))
        except Exception:
            return False

    def _check_signature(self, data: bytes, start: int, end: int) -> str | None:
        """None if the signature is valid and fresh, else the drop reason. Signature first, then time."""
        assert self._key is not None
        signature_start = end - 6
        expected = hashlib.sha256(self._key.secret + data[start:signature_start]).digest()[:6]
        if not hmac.compare_digest(expected, data[signature_start:end]):
            return BAD_SIGNATURE
        block = end - SIGNATURE_LEN
        link_id = data[block]
        timestamp = int.from_bytes(data[block + 1 : block + 7], "little")
        stream = (link_id, data[start + 5], data[start + 6])
        last = self._stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                return REPLAY
        elif timestamp + NEW_STREAM_TOLERANCE < self.mav.signing.timestamp:
            return REPLAY
        self._stream_timestamps[stream] = timestamp
        self.mav.signing.timestamp = max(self.mav.signing.timestamp, timestamp)
        return None

    def _build(
        self,
        decoder: _Decoder,
        data: bytes,
        start: int,
        crc_end: int,
        end: int,
        msg_id: int,
        flags: int,
        crc: int,
    ) -> Any | None:
        payload = data[start + HEADER_LEN : crc_end]
        # MAVLink 2 trims trailing zeros; a newer sender may also add extension fields we do not know.
        if len(payload) < decoder.size:
            payload = payload + bytes(decoder.size - len(payload))
        elif len(payload) > decoder.size:
            payload = payload[: decoder.size]
        try:
            values = decoder.unpacker.unpack(payload)
            if not decoder.has_arrays:
                fields = [values[order] for order in decoder.orders]
            else:
                fields = []
                lengths = decoder.lengths
                for order in decoder.orders:
                    length = lengths[order]
                    first = sum(lengths[:order])
                    field = values[first]
                    fields.append(
                        field
                        if length == 1 or isinstance(field, bytes)
                        else list(values[first : first + length])
                    )
            for index, field in enumerate(fields):
                if isinstance(field, bytes):
                    fields[index] = field.rstrip(b"\x00")
            message = decoder.cls(*fields)
        except (struct.error, TypeError, ValueError):
            return None
        message._msgbuf = bytearray(data[start:end])
        message._payload = data[start + HEADER_LEN : crc_end]
        message._crc = crc
        message._header = self.dialect.MAVLink_header(
            msg_id, flags, data[start + 3], data[start + 1], data[start + 4], data[start + 5], data[start + 6]
        )
        return message
