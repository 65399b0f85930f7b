"""Link impairments between host and simulated coil driver, in the style of ArduPilot SITL's SIM_UART_*.

All impairments are off by default and seeded, so an impaired run is reproducible. They act per direction
on a :class:`LinkChannel`, on the simulation's time line (virtual or wall clock):

=========================  ============  ===========================================================
name                       URL option    meaning
=========================  ============  ===========================================================
``SIM_LINK_LOSS``          ``loss``      probability that a byte is lost (0..1)
``SIM_LINK_FLIP``          ``flip``      probability that a byte arrives with one random bit flipped (0..1)
``SIM_LINK_BAUD``          ``baud``      UART rate limit, 8N1 = 10 bit times a byte (0 = unlimited). An
                                         HC-05 runs at 9600 (factory default) up to 115200.
``SIM_LINK_LATENCY_S``     ``latency``   constant one-way delay added to every byte (s)
``SIM_LINK_DISCONNECT_S``  ``disconnect`` the link goes down at this time after start (s, 0 = never)
``SIM_LINK_DOWN_S``        ``down``      and stays down this long (s, 0 = for good); bytes sent while it
                                         is down are lost
=========================  ============  ===========================================================

The baud limit really paces the bytes: a byte written at time t is delivered when the previous bytes and
itself have been clocked out, plus the latency. The sender sees how many bytes are still waiting in its
transmit buffer (:meth:`LinkChannel.backlog_bytes`), which is what makes a 9600-baud device drop stream
frames (SPEC HEARTBEAT ``tx_dropped``) rather than queue them for ever.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, fields

from emass.protocol.errors import ConfigError

BITS_PER_BYTE_8N1 = 10
TIME_EPS_S = 1e-9
"""Times closer than this are the same instant (the clock and the device loop add floats differently)."""


@dataclass(slots=True)
class LinkImpairments:
    """The impairments of one link (both directions alike); see the module docstring for the names."""

    loss: float = 0.0
    flip: float = 0.0
    baud: int = 0
    latency_s: float = 0.0
    disconnect_s: float = 0.0
    down_s: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "flip"):
            v = getattr(self, name)
            if not (0.0 <= v <= 1.0) or math.isnan(v):
                raise ConfigError(f"link impairment SIM_LINK_{name.upper()} must be within 0..1, got {v!r}")
        if self.baud < 0 or int(self.baud) != self.baud:
            raise ConfigError("link impairment SIM_LINK_BAUD must be a non-negative integer, "
                              f"got {self.baud!r}")
        self.baud = int(self.baud)
        for name, sim_name in (("latency_s", "LATENCY_S"), ("disconnect_s", "DISCONNECT_S"),
                               ("down_s", "DOWN_S")):
            v = getattr(self, name)
            if not (0.0 <= v < math.inf):
                raise ConfigError(f"link impairment SIM_LINK_{sim_name} must be a finite time >= 0 s, "
                                  f"got {v!r}")

    @property
    def active(self) -> bool:
        """True if any impairment is switched on."""
        return bool(self.loss or self.flip or self.baud or self.latency_s or self.disconnect_s)

    def byte_time_s(self) -> float:
        """Time one byte occupies the wire (0 if unlimited)."""
        return BITS_PER_BYTE_8N1 / self.baud if self.baud else 0.0

    def is_down(self, t_s: float) -> bool:
        """Whether the link is disconnected at simulation time ``t_s``."""
        if not self.disconnect_s or t_s < self.disconnect_s:
            return False
        return self.down_s == 0.0 or t_s < self.disconnect_s + self.down_s

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]


@dataclass(slots=True)
class ChannelStats:
    """What a channel did to the bytes given to it (every byte is counted once)."""

    bytes_in: int = 0
    bytes_lost: int = 0
    bytes_flipped: int = 0
    bytes_disconnected: int = 0
    bytes_delivered: int = 0


class LinkChannel:
    """One direction of an impaired byte link on a simulation time line."""

    def __init__(self, impairments: LinkImpairments, name: str) -> None:
        self.impairments = impairments
        self.name = name
        self.stats = ChannelStats()
        # a separate stream of random numbers per direction, derived from the one seed
        self._rng = random.Random(f"{impairments.seed}:{name}")
        self._byte_time = impairments.byte_time_s()
        # chunks in flight: (delivery time of the first byte, time between bytes, data)
        self._chunks: deque[tuple[float, float, bytearray]] = deque()
        self._wire_free_s = -math.inf  # when the transmitter finishes the bytes already queued

    def send(self, data: bytes, t_s: float) -> None:
        """Hand ``data`` to the link's transmitter at time ``t_s``."""
        if not data:
            return
        imp = self.impairments
        self.stats.bytes_in += len(data)
        start = max(t_s, self._wire_free_s)
        out = bytearray()
        first_t: float | None = None
        if not (imp.loss or imp.flip or imp.disconnect_s):
            out = bytearray(data)
            first_t = start + self._byte_time
        else:
            for k, b in enumerate(data):
                t_byte = start + (k + 1) * self._byte_time
                if imp.is_down(t_byte):
                    self.stats.bytes_disconnected += 1
                    continue
                if imp.loss and self._rng.random() < imp.loss:
                    self.stats.bytes_lost += 1
                    continue
                if imp.flip and self._rng.random() < imp.flip:
                    b ^= 1 << self._rng.randrange(8)
                    self.stats.bytes_flipped += 1
                if first_t is None:
                    first_t = t_byte
                    out.append(b)
                elif self._byte_time:
                    # keep byte pacing exact across dropped bytes: start a new chunk at its own time
                    expected = first_t + len(out) * self._byte_time
                    if abs(expected - t_byte) > 1e-12:
                        self._push(first_t, out)
                        first_t, out = t_byte, bytearray()
                    out.append(b)
                else:
                    out.append(b)
        # the transmitter is busy for every byte, lost or not (loss happens on the wire)
        self._wire_free_s = start + len(data) * self._byte_time
        if out and first_t is not None:
            self._push(first_t, out)

    def _push(self, first_t: float, data: bytearray) -> None:
        if data:
            self._chunks.append((first_t + self.impairments.latency_s, self._byte_time, data))

    def receive(self, t_s: float, max_bytes: int | None = None) -> bytes:
        """Bytes that have arrived at the far end by time ``t_s`` (at most ``max_bytes``)."""
        out = bytearray()
        while self._chunks:
            t0, dt, data = self._chunks[0]
            if t0 > t_s + TIME_EPS_S:
                break
            ready = len(data) if dt == 0.0 else min(len(data), int((t_s - t0 + TIME_EPS_S) / dt) + 1)
            if max_bytes is not None:
                ready = min(ready, max_bytes - len(out))
            out += data[:ready]
            if ready == len(data):
                self._chunks.popleft()
            else:
                self._chunks[0] = (t0 + ready * dt, dt, data[ready:])
            if max_bytes is not None and len(out) >= max_bytes:
                break
        self.stats.bytes_delivered += len(out)
        return bytes(out)

    def receive_chunks(self, t_s: float) -> list[tuple[float, float, bytes]]:
        """What :meth:`receive` would return by ``t_s``, as (arrival of the first byte, time between bytes,
        bytes) runs: for a receiver that needs each byte's arrival time."""
        out: list[tuple[float, float, bytes]] = []
        while self._chunks:
            t0, dt, data = self._chunks[0]
            if t0 > t_s + TIME_EPS_S:
                break
            ready = len(data) if dt == 0.0 else min(len(data), int((t_s - t0 + TIME_EPS_S) / dt) + 1)
            out.append((t0, dt, bytes(data[:ready])))
            if ready == len(data):
                self._chunks.popleft()
            else:
                self._chunks[0] = (t0 + ready * dt, dt, data[ready:])
            self.stats.bytes_delivered += ready
        return out

    def next_complete_s(self) -> float | None:
        """Time the last byte of the next chunk in flight (one write: a frame, as a rule) arrives, or None."""
        if not self._chunks:
            return None
        t0, dt, data = self._chunks[0]
        return t0 + (len(data) - 1) * dt

    def next_arrival_s(self) -> float | None:
        """Time the next byte arrives at the far end, or None if nothing is in flight."""
        return self._chunks[0][0] if self._chunks else None

    def backlog_bytes(self, t_s: float) -> int:
        """Bytes handed to the transmitter that are not yet on the wire at ``t_s`` (its buffer fill)."""
        if not self._byte_time or self._wire_free_s <= t_s:
            return 0
        return int(math.ceil((self._wire_free_s - t_s) / self._byte_time - 1e-9))


class ImpairedLink:
    """Both directions of a link: host → device and device → host, with shared settings and seed."""

    def __init__(self, impairments: LinkImpairments | None = None) -> None:
        self.impairments = impairments or LinkImpairments()
        self.to_device = LinkChannel(self.impairments, "to_device")
        self.to_host = LinkChannel(self.impairments, "to_host")
