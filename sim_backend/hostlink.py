"""The smallest complete host side of the protocol: commands with retries, heartbeats, frame collection.

Used by the demo (``python -m emass.sim_backend.demo``) and by the conformance suite's helper; the bench
application's full session (logging, clock mapping, interlocks) is ``emass.bench``. Everything here is
timed on ``transport.clock`` (ARCHITECTURE.md "Time (lockstep)"), so against ``sim://?clock=virtual`` it runs
in lockstep with the simulation and against a real board on the wall clock.

Reliability as SPEC §4 asks of a host: a command whose ACK/NACK does not arrive within ``reply_timeout_s``
is retransmitted with the *same* seq, up to ``retries`` times; host seqs are never reused within 8
commands (every frame, heartbeats included, takes the next one); HEARTBEAT goes out every
``heartbeat_period_s`` (at most WATCHDOG_TIMEOUT_S / 3) while the link is being pumped.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from emass.protocol.errors import DeviceTimeout
from emass.protocol.frames import Decoder, Frame, LinkTracker, encode_message
from emass.protocol.messages import Ack, HostHeartbeat, Message, MsgType, Nack


@dataclass(slots=True)
class Received:
    """A frame and the host-clock time it was decoded."""

    t_s: float
    frame: Frame

    @property
    def message(self) -> Message:
        assert self.frame.message is not None
        return self.frame.message


@dataclass(slots=True)
class HostStats:
    """Host-side counters of one link."""

    commands: int = 0
    retransmissions: int = 0
    heartbeats_sent: int = 0
    bytes_sent: int = 0
    replies_unmatched: int = 0


@dataclass(slots=True)
class HostLink:
    """Host side of one link (see the module docstring)."""

    transport: Any
    heartbeat_period_s: float = 0.1
    reply_timeout_s: float = 0.3
    retries: int = 8
    heartbeats: bool = True
    decoder: Decoder = field(default_factory=lambda: Decoder("to_host"))
    tracker: LinkTracker = field(default_factory=LinkTracker)
    stats: HostStats = field(default_factory=HostStats)
    received: list[Received] = field(default_factory=list)
    last_sent_s: float | None = None
    """Host-clock time of the last frame written (the watchdog counts from its arrival)."""
    _seq: int = 0
    _next_heartbeat_s: float = 0.0
    _mark: int = 0

    @property
    def clock(self) -> Any:
        return self.transport.clock

    def now(self) -> float:
        return float(self.clock.monotonic())

    # ------------------------------------------------------------------ sending

    def send(self, msg: Message, seq: int | None = None) -> int:
        """Send one frame (a new seq unless given); returns the seq used."""
        if seq is None:
            seq = self._seq
            self._seq = (self._seq + 1) & 0xFFFF
        wire = encode_message(msg, seq)
        self.transport.write(wire)
        self.stats.bytes_sent += len(wire)
        self.last_sent_s = self.now()
        return seq

    def send_raw(self, wire: bytes) -> None:
        """Send bytes as they are (for tests of the device's handling of bad frames)."""
        self.transport.write(wire)
        self.stats.bytes_sent += len(wire)
        self.last_sent_s = self.now()

    def next_seq(self) -> int:
        """Reserve a seq (for a caller that builds its own frame)."""
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFFFF
        return seq

    def _heartbeat_if_due(self) -> None:
        if not self.heartbeats:
            return
        t = self.now()
        if t >= self._next_heartbeat_s:
            self._next_heartbeat_s = t + self.heartbeat_period_s
            self.send(HostHeartbeat(host_time_ms=int(t * 1000.0) & 0xFFFF_FFFF))
            self.stats.heartbeats_sent += 1

    # ------------------------------------------------------------------ receiving

    def pump(self, timeout_s: float) -> list[Received]:
        """Read what arrives within ``timeout_s`` (heartbeats keep going); returns the new frames."""
        start = len(self.received)
        deadline = self.now() + timeout_s
        while self._read_some(deadline):
            pass
        return self.received[start:]

    def _read_some(self, deadline: float) -> bool:
        """One read, for at most until ``deadline`` or the next heartbeat; False once the deadline passed."""
        self._heartbeat_if_due()
        remaining = deadline - self.now()
        if remaining <= 0:
            return False
        wait = remaining
        if self.heartbeats:
            wait = min(remaining, max(1e-4, self._next_heartbeat_s - self.now()))
        data = self.transport.read(4096, timeout=wait)
        if data:
            self._ingest(data)
        return True

    def _ingest(self, data: bytes) -> None:
        t = self.now()
        for frame in self.decoder.feed(data):
            self.tracker.observe(frame)
            self.received.append(Received(t, frame))

    def wait_for(self, predicate: Callable[[Message], bool], timeout_s: float,
                 since: int | None = None) -> Message | None:
        """The first message (received at index ``since`` or later) for which ``predicate`` holds; returns
        as soon as it has arrived, None after ``timeout_s``."""
        idx = len(self.received) if since is None else since
        deadline = self.now() + timeout_s
        while True:
            while idx < len(self.received):
                m = self.received[idx].frame.message
                idx += 1
                if m is not None and predicate(m):
                    return m
            if not self._read_some(deadline):
                return None

    def received_at(self, msg: Message) -> float:
        """Host-clock time at which ``msg`` (an object from ``received``) was decoded."""
        return next(r.t_s for r in self.received if r.frame.message is msg)

    # ------------------------------------------------------------------ commands

    def command(self, msg: Message, *, retries: int | None = None,
                reply_timeout_s: float | None = None) -> Ack | Nack:
        """Send a command and return its ACK or NACK, retransmitting with the same seq (SPEC §4).

        Raises :class:`~emass.protocol.errors.DeviceTimeout` naming the command when no reply arrives.
        """
        tries = 1 + (self.retries if retries is None else retries)
        timeout = self.reply_timeout_s if reply_timeout_s is None else reply_timeout_s
        seq = self.next_seq()
        self.stats.commands += 1
        for attempt in range(tries):
            if attempt:
                self.stats.retransmissions += 1
            mark = len(self.received)
            self.send(msg, seq)
            reply = self.wait_for(
                lambda m: isinstance(m, Ack | Nack) and m.acked_seq == seq
                and int(m.acked_type) == int(msg.TYPE), timeout, since=mark)
            if reply is not None:
                return reply  # type: ignore[return-value]
        raise DeviceTimeout(f"no ACK/NACK for {MsgType(msg.TYPE).name} (seq {seq}) after {tries} attempts "
                            f"of {timeout:g} s on {getattr(self.transport, 'url', '?')}")

    def mark(self) -> int:
        """Index of the next frame to arrive (for ``messages(since=...)``)."""
        return len(self.received)

    def messages(self, cls: type[Message] | tuple[type[Message], ...], since: int = 0) -> list[Any]:
        """Received messages of a class (or classes), from index ``since``."""
        return [r.frame.message for r in self.received[since:] if isinstance(r.frame.message, cls)]

    def link_summary(self) -> dict[str, Any]:
        """Loss statistics of the device → host direction plus the host's own counters."""
        out = self.tracker.summary(self.decoder.stats)
        out["host"] = {"commands": self.stats.commands, "retransmissions": self.stats.retransmissions,
                       "heartbeats_sent": self.stats.heartbeats_sent}
        return out
