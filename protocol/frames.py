"""Framing of the E-MASS protocol (SPEC §2): COBS, CRC-16/XMODEM, a streaming decoder, loss tracking.

``encode_frame`` / ``encode_message`` give the wire bytes of one frame including its 0x00 delimiter.
:class:`Decoder` takes arbitrary chunks of a byte stream and returns the valid frames in them, counting
every rejected frame exactly as SPEC §2.1 says (the C++ ``FrameDecoder`` keeps the same counters; both are
checked against ``protocol/vectors/streams.json``). :class:`LinkTracker` turns device ``seq`` gaps and
per-stream ``counter`` gaps into lost-frame counts for the host statistics (SPEC §4).
"""

from __future__ import annotations

from binascii import crc_hqx
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, Literal

from cobs import cobs
from emass.protocol.errors import FrameError, MessageError
from emass.protocol.messages import (
    MAX_PAYLOAD,
    MESSAGES_TO_DEVICE,
    MESSAGES_TO_HOST,
    PROTOCOL_VERSION,
    STREAM_TYPES,
    TO_DEVICE,
    TO_HOST,
    Direction,
    Message,
    MsgType,
)

HEADER_LEN = 4
CRC_LEN = 2
MIN_FRAME = HEADER_LEN + CRC_LEN
"""Smallest decoded frame: header + CRC, empty payload (SPEC §2)."""
MAX_FRAME = HEADER_LEN + MAX_PAYLOAD + CRC_LEN
"""Largest decoded frame, 102 bytes."""
MAX_ENCODED = MAX_FRAME + 1
"""Largest COBS encoding of a frame, 103 bytes (COBS adds one byte to blocks under 254 bytes)."""
MAX_WIRE = MAX_ENCODED + 1
"""Largest frame on the wire with its delimiter, 104 bytes."""
DELIMITER = b"\x00"

RejectReason = Literal["unknown_type", "bad_length"]
RejectCallback = Callable[[int, int, RejectReason], None]
"""``on_reject(type, seq, reason)``: a CRC-valid frame was dropped; a device NACKs it (SPEC §4)."""


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no xorout) of ``data`` (SPEC §2)."""
    return crc_hqx(data, 0)


def cobs_encode(data: bytes) -> bytes:
    """COBS encoding of ``data`` (no delimiter)."""
    return cobs.encode(data)


def cobs_decode(data: bytes) -> bytes:
    """COBS decoding; :class:`FrameError` if a code byte points past the end or a 0x00 is present."""
    try:
        return cobs.decode(data)
    except cobs.DecodeError as exc:
        raise FrameError(f"bad COBS block {bytes(data[:16]).hex()}...: {exc}") from None


def encode_frame(msg_type: int, seq: int, payload: bytes = b"", *, version: int = PROTOCOL_VERSION) -> bytes:
    """Wire bytes of one frame: ``COBS(version type seq payload crc) 0x00`` (SPEC §2).

    ``version`` can be overridden only to produce test input for receivers (they drop other versions).
    """
    if not 0 <= msg_type <= 0xFF:
        raise FrameError(f"message type {msg_type!r} does not fit in a u8")
    if not 0 <= seq <= 0xFFFF:
        raise FrameError(f"seq {seq!r} does not fit in a u16")
    if not 0 <= version <= 0xFF:
        raise FrameError(f"version {version!r} does not fit in a u8")
    if len(payload) > MAX_PAYLOAD:
        raise FrameError(f"payload of {len(payload)} bytes exceeds MAX_PAYLOAD = {MAX_PAYLOAD}")
    body = bytes((version, msg_type, seq & 0xFF, seq >> 8)) + payload
    crc = crc_hqx(body, 0)
    return cobs.encode(body + bytes((crc & 0xFF, crc >> 8))) + DELIMITER


def encode_message(msg: Message, seq: int) -> bytes:
    """Wire bytes of ``msg`` sent with sequence number ``seq``."""
    return encode_frame(msg.TYPE, seq, msg.to_payload())


@dataclass(slots=True)
class Frame:
    """One valid frame as received."""

    type: int
    seq: int
    payload: bytes
    message: Message | None
    """The decoded message (None only from a Decoder made with ``decode_messages=False``)."""
    raw: bytes
    """The wire bytes of the frame, COBS-encoded, including the 0x00 delimiter."""


@dataclass(slots=True)
class DecoderStats:
    """Outcome counters of a receiver (SPEC §2.1); each dropped frame increments exactly one of them."""

    frames: int = 0
    bad_cobs: int = 0
    too_short: int = 0
    bad_crc: int = 0
    bad_version: int = 0
    unknown_type: int = 0
    bad_length: int = 0
    oversize: int = 0
    bytes_discarded: int = 0
    """Non-delimiter wire bytes that belonged to dropped frames."""
    bytes_received: int = 0
    """Every byte fed, delimiters included."""

    ERROR_COUNTERS: ClassVar[tuple[str, ...]] = (
        "bad_cobs",
        "too_short",
        "bad_crc",
        "bad_version",
        "unknown_type",
        "bad_length",
        "oversize",
    )

    @property
    def resyncs(self) -> int:
        """Dropped frames: the sum of the error counters."""
        return (
            self.bad_cobs
            + self.too_short
            + self.bad_crc
            + self.bad_version
            + self.unknown_type
            + self.bad_length
            + self.oversize
        )

    def as_dict(self) -> dict[str, int]:
        out = asdict(self)
        out["resyncs"] = self.resyncs
        return out


class Decoder:
    """Streaming frame decoder for one direction of a link.

    ``feed(chunk)`` accepts any split of the byte stream and returns the frames completed by that chunk.
    It never raises on bad input; it counts (``stats``) and resynchronises at the next delimiter. The
    partial frame kept between calls is at most ``MAX_ENCODED`` bytes: a longer one is dropped as
    ``oversize`` at once and the rest of it is skipped without buffering.

    ``direction`` ("to_host" on the host, "to_device" in a device) selects the HEARTBEAT layout and which
    types are known. ``on_reject(type, seq, reason)`` is called for CRC-valid frames dropped as
    ``unknown_type`` or ``bad_length``, so a device can NACK them.
    """

    __slots__ = ("direction", "stats", "on_reject", "_classes", "_partial", "_skipping", "_decode_messages")

    def __init__(
        self,
        direction: Direction,
        on_reject: RejectCallback | None = None,
        *,
        decode_messages: bool = True,
    ) -> None:
        if direction == TO_HOST:
            self._classes: dict[int, type[Message]] = MESSAGES_TO_HOST
        elif direction == TO_DEVICE:
            self._classes = MESSAGES_TO_DEVICE
        else:
            raise FrameError(f"Decoder direction must be 'to_host' or 'to_device', not {direction!r}")
        self.direction: Direction = direction
        self.stats = DecoderStats()
        self.on_reject = on_reject
        self._partial = b""
        self._skipping = False  # inside an oversize frame: discard until the next delimiter
        self._decode_messages = decode_messages

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete frame held for the next ``feed`` (at most ``MAX_ENCODED``)."""
        return len(self._partial)

    def reset(self) -> None:
        """Forget any partial frame (statistics are kept)."""
        self._partial = b""
        self._skipping = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Process a chunk of the stream; return the valid frames it completed, in order."""
        stats = self.stats
        stats.bytes_received += len(data)
        data = bytes(data)
        if DELIMITER not in data:
            self._accumulate(data)
            return []
        parts = data.split(DELIMITER)
        out: list[Frame] = []
        first = parts[0]
        if self._skipping:
            stats.bytes_discarded += len(first)
            self._skipping = False
        else:
            if self._partial:
                first = self._partial + first
            if first:
                self._chunk(first, out)
        self._partial = b""
        chunk = self._chunk
        for i in range(1, len(parts) - 1):
            part = parts[i]
            if part:
                chunk(part, out)
        self._accumulate(parts[-1])
        return out

    def _accumulate(self, data: bytes) -> None:
        """Keep bytes of an unfinished frame; drop it as ``oversize`` once it exceeds MAX_ENCODED."""
        if not data:
            return
        stats = self.stats
        if self._skipping:
            stats.bytes_discarded += len(data)
            return
        partial = self._partial + data
        if len(partial) > MAX_ENCODED:
            # SPEC §2.1: discarded as soon as the 104th byte arrives, the rest skipped unbuffered
            stats.oversize += 1
            stats.bytes_discarded += len(partial)
            self._partial = b""
            self._skipping = True
        else:
            self._partial = partial

    def _chunk(self, enc: bytes, out: list[Frame]) -> None:
        """Handle the encoded bytes of one delimited frame (non-empty)."""
        stats = self.stats
        n = len(enc)
        if n > MAX_ENCODED:
            stats.oversize += 1
            stats.bytes_discarded += n
            return
        try:
            frame = cobs.decode(enc)
        except cobs.DecodeError:
            stats.bad_cobs += 1
            stats.bytes_discarded += n
            return
        if len(frame) < MIN_FRAME:
            stats.too_short += 1
            stats.bytes_discarded += n
            return
        if crc_hqx(frame[:-2], 0) != frame[-2] | frame[-1] << 8:
            stats.bad_crc += 1
            stats.bytes_discarded += n
            return
        if frame[0] != PROTOCOL_VERSION:
            stats.bad_version += 1
            stats.bytes_discarded += n
            return
        msg_type = frame[1]
        seq = frame[2] | frame[3] << 8
        cls = self._classes.get(msg_type)
        if cls is None:
            stats.unknown_type += 1
            stats.bytes_discarded += n
            if self.on_reject is not None:
                self.on_reject(msg_type, seq, "unknown_type")
            return
        payload = frame[4:-2]
        message: Message | None = None
        if self._decode_messages or len(payload) < cls.MIN_PAYLOAD:
            try:
                message = cls.from_payload(payload)
            except MessageError:
                stats.bad_length += 1
                stats.bytes_discarded += n
                if self.on_reject is not None:
                    self.on_reject(msg_type, seq, "bad_length")
                return
            if not self._decode_messages:
                message = None
        stats.frames += 1
        out.append(Frame(msg_type, seq, payload, message, enc + DELIMITER))


def decode_frame(wire: bytes, direction: Direction) -> Frame:
    """Decode exactly one frame (with or without its trailing delimiter); :class:`FrameError` if invalid."""
    if wire.endswith(DELIMITER):
        wire = wire[:-1]
    if DELIMITER in wire:
        raise FrameError("decode_frame() takes one frame; found a 0x00 delimiter inside it")
    rejects: list[str] = []
    dec = Decoder(direction, on_reject=lambda t, s, r: rejects.append(f"type 0x{t:02x} seq {s}: {r}"))
    frames = dec.feed(wire + DELIMITER)
    if frames:
        return frames[0]
    reason = rejects[0] if rejects else next(k for k in DecoderStats.ERROR_COUNTERS if getattr(dec.stats, k))
    raise FrameError(f"invalid frame {wire[:24].hex()}{'...' if len(wire) > 24 else ''}: {reason}")


# ---------------------------------------------------------------- loss accounting (SPEC §4)


def seq_gap(previous: int, current: int, modulus: int = 1 << 16) -> int:
    """Messages missing between two consecutive counter values (mod 2^16); 0 when ``current`` follows."""
    return (current - previous - 1) % modulus


@dataclass(slots=True)
class CounterTracker:
    """Loss accounting of one 16-bit counter (the device's frame ``seq`` or a stream ``counter``).

    A jump of 2^15 or more is not plausible as loss at our rates (it would mean more than 32767 frames
    vanished between two that arrived); it is counted as ``jumps`` (the device was reset, or frames were
    replayed) and the tracker restarts from the new value, so it never inflates ``lost``.
    """

    received: int = 0
    lost: int = 0
    duplicates: int = 0
    jumps: int = 0
    last: int | None = None

    def observe(self, value: int) -> int:
        """Record one received value; return how many were lost just before it."""
        self.received += 1
        last = self.last
        self.last = value
        if last is None:
            return 0
        if value == last:
            self.duplicates += 1
            return 0
        gap = (value - last - 1) & 0xFFFF
        if gap >= 0x8000:
            self.jumps += 1
            return 0
        self.lost += gap
        return gap

    def reset(self) -> None:
        """Forget the last value (after a device reset), keeping the totals."""
        self.last = None


@dataclass(slots=True)
class StreamCounters:
    """Per-stream ``counter`` trackers of the device streams (GATE_EVENT, TILT_SAMPLE, COIL_STATE,
    MAGNET_STATE)."""

    streams: dict[MsgType, CounterTracker] = field(
        default_factory=lambda: {t: CounterTracker() for t in sorted(STREAM_TYPES)}
    )

    def observe(self, msg: Message) -> int:
        """Record a stream message (others are ignored); return the number of that stream's messages lost."""
        tracker = self.streams.get(msg.TYPE)
        if tracker is None:
            return 0
        return tracker.observe(msg.counter)  # type: ignore[attr-defined]

    @property
    def lost(self) -> int:
        return sum(t.lost for t in self.streams.values())

    def reset(self) -> None:
        for t in self.streams.values():
            t.reset()


@dataclass(slots=True)
class LinkTracker:
    """Host-side loss statistics of the device→host direction.

    ``seq`` gaps count every lost device frame (whatever its type); the stream counters say which streams
    the losses hit. ``decoder`` statistics (if given to :meth:`summary`) count frames that arrived damaged.
    """

    seq: CounterTracker = field(default_factory=CounterTracker)
    streams: StreamCounters = field(default_factory=StreamCounters)

    def observe(self, frame: Frame) -> None:
        """Record one valid received frame."""
        self.seq.observe(frame.seq)
        if frame.message is not None and frame.type in STREAM_TYPES:
            self.streams.observe(frame.message)

    def reset(self) -> None:
        """The device was reset (FAULT RESET or a new HELLO_REPLY): counters restart from anything."""
        self.seq.reset()
        self.streams.reset()

    def summary(self, decoder: DecoderStats | None = None) -> dict[str, Any]:
        """JSON-able statistics: frames received / lost / duplicated and per-stream losses."""
        out: dict[str, Any] = {
            "frames_received": self.seq.received,
            "frames_lost": self.seq.lost,
            "seq_duplicates": self.seq.duplicates,
            "seq_jumps": self.seq.jumps,
            "streams": {
                MsgType(t).name: {"received": c.received, "lost": c.lost, "jumps": c.jumps}
                for t, c in self.streams.streams.items()
            },
        }
        if decoder is not None:
            out["decoder"] = decoder.as_dict()
        return out
