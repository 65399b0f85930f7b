"""A minimal protocol host for the emulated firmware, on the transport's (virtual) clock.

It exists for tests and cycle measurements that must control every byte and every instant (which command
goes out at which AVR cycle, when heartbeats stop); the bench application (``emass.bench.session``) is the
full host. Everything received is kept in :attr:`ProtocolHost.log` as ``(clock_s, Frame)``.
"""

from __future__ import annotations

from dataclasses import dataclass

from emass.protocol.errors import DeviceTimeout, ProtocolError
from emass.protocol.frames import Decoder, Frame, decode_frame, encode_message
from emass.protocol.messages import Ack, HostHeartbeat, Message, Nack

from .board import UartByte
from .transport import EmuTransport

__all__ = ["ProtocolHost", "Reply", "split_wire", "frames_with_cycles"]


@dataclass(frozen=True, slots=True)
class Reply:
    """The ACK or NACK of a command, and the AVR cycle at which the command's first byte was queued."""

    frame: Frame
    sent_cycle: int

    @property
    def acked(self) -> bool:
        return isinstance(self.frame.message, Ack)

    @property
    def error(self) -> int | None:
        msg = self.frame.message
        return msg.error if isinstance(msg, Nack) else None


class ProtocolHost:
    """Sends commands and heartbeats on an :class:`EmuTransport`, decodes and logs what comes back."""

    def __init__(self, link: EmuTransport, heartbeat_period_s: float = 0.1) -> None:
        self.link = link
        self.clock = link.clock
        self.decoder = Decoder("to_host")
        self.log: list[tuple[float, Frame]] = []
        self.heartbeats = True
        self.heartbeat_period_s = heartbeat_period_s
        self._seq = 0
        self._next_heartbeat = self.clock.monotonic()
        self.last_sent_cycle = 0
        self.last_sent_bytes = 0

    def send(self, msg: Message, seq: int | None = None, *, resync: bool = False) -> int:
        """Send one message (a new seq unless given); ``resync`` puts a 0x00 first (SPEC §2) so that a
        receiver left mid-frame by noise starts afresh. Returns the seq."""
        if seq is None:
            seq = self._seq
            self._seq = (self._seq + 1) & 0xFFFF
        wire = (b"\x00" if resync else b"") + encode_message(msg, seq)
        self.last_sent_cycle = self.link.board.cycle
        self.last_sent_bytes = len(wire)
        self.link.write(wire)
        return seq

    def _heartbeat_if_due(self) -> None:
        now = self.clock.monotonic()
        if self.heartbeats and now >= self._next_heartbeat:
            self.send(HostHeartbeat(host_time_ms=int(now * 1000) & 0xFFFFFFFF))
            self._next_heartbeat = now + self.heartbeat_period_s

    def poll(self, timeout_s: float) -> list[Frame]:
        """Read for up to ``timeout_s`` (heartbeating meanwhile); returns the frames that arrived."""
        self._heartbeat_if_due()
        data = self.link.read(timeout=timeout_s)
        frames = self.decoder.feed(data) if data else []
        now = self.clock.monotonic()
        self.log.extend((now, f) for f in frames)
        return frames

    def run_for(self, seconds: float, step_s: float = 0.01) -> list[Frame]:
        """Keep the link going for ``seconds`` of clock time; returns every frame received."""
        end = self.clock.monotonic() + seconds
        got: list[Frame] = []
        while self.clock.monotonic() < end:
            got += self.poll(min(step_s, end - self.clock.monotonic()))
        return got

    def command(self, msg: Message, timeout_s: float = 0.5, retries: int = 0) -> Reply:
        """Send a command and wait for its ACK/NACK (SPEC §4), retransmitting it ``retries`` times with the
        same seq (after a 0x00, SPEC §2); raises DeviceTimeout naming it."""
        seq: int | None = None
        for attempt in range(retries + 1):
            seq = self.send(msg, seq, resync=attempt > 0)
            sent = self.last_sent_cycle
            end = self.clock.monotonic() + timeout_s
            while self.clock.monotonic() < end:
                for f in self.poll(min(0.01, end - self.clock.monotonic())):
                    m = f.message
                    if isinstance(m, Ack | Nack) and m.acked_seq == seq and m.acked_type == msg.TYPE:
                        return Reply(f, sent)
        raise DeviceTimeout(
            f"no ACK/NACK for {type(msg).__name__} (seq {seq}) within {retries + 1} x {timeout_s} s"
        )

    def messages(self, kind: type[Message]) -> list[tuple[float, Message]]:
        """Every received message of ``kind`` with its receive time."""
        return [(t, f.message) for t, f in self.log if isinstance(f.message, kind)]


def split_wire(uart_bytes: list[UartByte]) -> list[tuple[int, bytes]]:
    """Split a UART byte log at each 0x00: (cycle of the frame's first byte, wire bytes incl. the 0x00)."""
    out: list[tuple[int, bytes]] = []
    cur = bytearray()
    first = 0
    for b in uart_bytes:
        if not cur:
            first = b.cycle
        cur.append(b.byte)
        if b.byte == 0:
            if len(cur) > 1:  # a lone delimiter is no frame
                out.append((first, bytes(cur)))
            cur = bytearray()
    return out


def frames_with_cycles(uart_bytes: list[UartByte], direction: str = "to_host") -> list[tuple[int, Frame]]:
    """The valid frames in a UART byte log, each with the AVR cycle at which its first byte went out."""
    frames = []
    for cycle, wire in split_wire(uart_bytes):
        try:
            frames.append((cycle, decode_frame(wire, direction)))  # type: ignore[arg-type]
        except ProtocolError:
            continue
    return frames
