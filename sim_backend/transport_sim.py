"""``sim://``: the simulated coil driver (the firmware core against the physics) as a transport.

``open_transport("sim://?clock=virtual&seed=1&loss=0.01")`` gives a transport whose far end is a
:class:`~emass.sim_backend.device.SimDevice`: the firmware of ``firmware_arduino/core`` compiled for this
machine. URL query options (all optional):

==================  ==========  ====================================================================
option              default     meaning
==================  ==========  ====================================================================
``clock``           ``virtual`` ``virtual``: lockstep (simulated time advances only while the host sleeps
                                on ``transport.clock`` or waits in ``read(timeout)``); ``wall``: the
                                device runs in a thread paced to the wall clock (``realtime=1`` too)
``seed``            0           seed of the plant's sensor noise and of the link impairments
``loss`` ``flip``   0           SIM_LINK_LOSS / SIM_LINK_FLIP per byte (:mod:`emass.sim_backend.link`)
``baud``            115200      SIM_LINK_BAUD: the UART rate of the link and the firmware (0 = unlimited)
``latency``         0           SIM_LINK_LATENCY_S
``disconnect``      0           SIM_LINK_DISCONNECT_S, with ``down`` = SIM_LINK_DOWN_S
``imu``             1           the device has an IMU (capability bit IMU)
``bidirectional``   0           H-bridge drivers (capability BIDIRECTIONAL); 0 = the prototype's switches
``ideal_sensing``   0           every scenario uses the true magnet positions
``config``          (default)   a physics TOML file
``loop_us``         20          device time one firmware main-loop pass takes
``step_us``         1000        co-simulation window of firmware and physics
``record_tx``       0           keep a log of every frame the device sends (tests)
==================  ==========  ====================================================================

The lockstep engine (:class:`SimEngine`) is shared with ``emass sim serve``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qsl, urlsplit

from emass.protocol.clock import VirtualClock, WallClock
from emass.protocol.errors import ConfigError
from emass.protocol.transport import BaseTransport, register_scheme
from emass.sim_backend.device import DEFAULT_BAUD, DeviceOptions, SimDevice
from emass.sim_backend.link import TIME_EPS_S, ImpairedLink, LinkImpairments

DEVICE_TICK_S = 1e-6
"""The device's time resolution (its clock counts microseconds)."""
MAX_CATCHUP_S = 0.02
"""Real-time pacing: the most simulated time one pacing step may run (see :meth:`SimEngine.pace`)."""
_MAX_BLOCK_S = 3600.0
"""A read with ``timeout=None`` gives up after this much simulated silence (a device sends 5 Hz heartbeats,
so this only ends reads on a link that is down for good)."""


class SimEngine:
    """A simulated device and its impaired link on one simulation time line."""

    def __init__(self, options: DeviceOptions | None = None, impairments: LinkImpairments | None = None,
                 start_s: float = 0.0) -> None:
        impairments = impairments or LinkImpairments(baud=DEFAULT_BAUD)
        options = options or DeviceOptions()
        options.baud = impairments.baud  # one UART rate: the link's and the firmware's
        self.link = ImpairedLink(impairments)
        self.device = SimDevice(self.link, options, start_s=start_s)

    @property
    def t_s(self) -> float:
        return self.device.t_s

    def host_write(self, data: bytes, t_s: float) -> None:
        """Bytes the host writes at ``t_s`` enter the host → device channel."""
        self.link.to_device.send(bytes(data), t_s)

    def host_read(self, t_s: float, max_bytes: int | None = None) -> bytes:
        """Bytes that have reached the host by ``t_s``."""
        return self.link.to_host.receive(t_s, max_bytes)

    def pace(self, wall_s: float) -> float:
        """Advance towards wall-clock time ``wall_s`` (s since start), by at most MAX_CATCHUP_S per call;
        returns the simulation time reached.

        A starved process (a busy machine) then runs the simulation slower than real time for a while
        instead of jumping: host bytes read after a stall are taken in at the simulation time they find,
        so the device never sees a silence the host did not make (no false watchdog), and the simulation
        stays causal. The device's clock then lags the wall clock, which a host's clock mapping absorbs.
        """
        self.run_until(min(wall_s, self.t_s + MAX_CATCHUP_S))
        return self.t_s

    def run_until(self, t_s: float, stop_on_output: bool = False, t_from: float | None = None) -> float:
        """Advance to ``t_s`` and return the time reached.

        With ``stop_on_output``, stop when device bytes newly reach the host (so that a host waiting in
        ``read`` gets them at once): the device runs to the pass that sends a frame, then on to the arrival
        of its last byte.
        Bytes already waiting at the host's time ``t_from`` do not stop it: the host is not reading, the
        bytes queue as in an OS serial buffer.
        """
        dev = self.device
        to_host = self.link.to_host
        first = to_host.next_arrival_s()
        waiting = first is not None and first <= (dev.t_s if t_from is None else t_from) + TIME_EPS_S
        if not stop_on_output or waiting:
            dev.run_until(t_s)
            return t_s
        while True:
            # the host takes the bytes of a write (a frame) when its last byte has arrived
            done = to_host.next_complete_s()
            if done is not None and done <= dev.t_s + DEVICE_TICK_S:
                return min(t_s, done)  # (the device counts whole microseconds)
            end = t_s if done is None else min(t_s, done)
            reached = dev.run_until(end, stop_on_tx=done is None)
            if reached >= t_s:
                return t_s


@dataclass(slots=True)
class SimOptions:
    """The parsed ``sim://`` URL."""

    clock: str = "virtual"
    device: DeviceOptions | None = None
    impairments: LinkImpairments | None = None


_BOOL = {"1": True, "0": False, "true": True, "false": False, "yes": True, "no": False, "on": True,
         "off": False}


def parse_sim_url(url: str, **overrides: Any) -> SimOptions:
    """Parse ``sim://?k=v&...`` (see the module docstring); :class:`ConfigError` names a bad option."""
    parts = urlsplit(url)
    if parts.scheme != "sim":
        raise ConfigError(f"not a sim:// URL: {url!r}")
    if parts.netloc or parts.path not in ("", "/"):
        raise ConfigError(f"sim:// takes its options in the query (sim://?clock=virtual&seed=1), got {url!r}")
    raw = dict(parse_qsl(parts.query, keep_blank_values=True, strict_parsing=False))
    raw.update({k: str(v) for k, v in overrides.items()})

    def num(key: str, kind: type, default: Any) -> Any:
        if key not in raw:
            return default
        value = raw.pop(key)
        try:
            return kind(value)
        except ValueError:
            what = "a whole number" if kind is int else "a number"
            raise ConfigError(f"sim:// option {key}={value!r} must be {what}") from None

    def flag(key: str, default: bool) -> bool:
        if key not in raw:
            return default
        v = raw.pop(key).lower()
        if v not in _BOOL:
            raise ConfigError(f"sim:// option {key}={v!r}: expected 1/0, true/false, yes/no or on/off")
        return _BOOL[v]

    clock = raw.pop("clock", "virtual")
    if flag("realtime", False):
        clock = "wall"
    if clock not in ("virtual", "wall"):
        raise ConfigError(f"sim:// option clock={clock!r}: expected 'virtual' or 'wall'")
    seed = num("seed", int, 0)
    imp = LinkImpairments(loss=num("loss", float, 0.0), flip=num("flip", float, 0.0),
                          baud=num("baud", int, DEFAULT_BAUD), latency_s=num("latency", float, 0.0),
                          disconnect_s=num("disconnect", float, 0.0), down_s=num("down", float, 0.0),
                          seed=seed)
    dev = DeviceOptions(imu=flag("imu", True), bidirectional=flag("bidirectional", False), seed=seed,
                        loop_us=num("loop_us", int, 20), step_s=num("step_us", float, 1000.0) * 1e-6,
                        baud=imp.baud, ideal_sensing=flag("ideal_sensing", False),
                        mechanism_path=raw.pop("config", None) or None, record_tx=flag("record_tx", False))
    if raw:
        known = "clock, realtime, seed, loss, flip, baud, latency, disconnect, down, imu, bidirectional, " \
                "ideal_sensing, config, loop_us, step_us, record_tx"
        raise ConfigError(f"unknown sim:// option {sorted(raw)[0]!r} (known: {known})")
    return SimOptions(clock=clock, device=dev, impairments=imp)


class SimTransport(BaseTransport):
    """A transport whose far end is the simulated coil driver (``sim://``)."""

    clock: VirtualClock | WallClock

    def __init__(self, url: str = "sim://", **options: Any) -> None:
        parsed = parse_sim_url(url, **options)
        super().__init__(url, VirtualClock() if parsed.clock == "virtual" else WallClock())
        self.options = parsed
        self.engine = SimEngine(parsed.device, parsed.impairments)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        if isinstance(self.clock, VirtualClock):
            self.clock.add_hook(self._advance_hook)
        else:
            self._t0 = time.monotonic()
            self._data = threading.Condition(self._lock)
            self._thread = threading.Thread(target=self._realtime_loop, name="sim-device", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ lockstep

    def _advance_hook(self, t_from: float, t_to: float) -> None:
        reached = self.engine.run_until(t_to, stop_on_output=True, t_from=t_from)
        if reached < t_to:
            self.clock.stop_early(reached)  # type: ignore[union-attr]

    # ------------------------------------------------------------------ real time

    def _now(self) -> float:
        return time.monotonic() - self._t0

    def _realtime_loop(self) -> None:
        period = self.engine.device.options.step_s
        while not self._closed:
            with self._lock:
                behind = self.engine.pace(self._now()) < self._now() - period
                if self.engine.link.to_host.next_arrival_s() is not None:
                    self._data.notify_all()
            if not behind:
                time.sleep(period)

    # ------------------------------------------------------------------ Transport interface

    def read(self, max_bytes: int = 4096, timeout: float | None = 0.1) -> bytes:
        """Up to ``max_bytes`` device bytes; waits up to ``timeout`` s of the transport's clock for them."""
        self._check_open("read")
        if isinstance(self.clock, VirtualClock):
            clock = self.clock
            data = self.engine.host_read(clock.monotonic(), max_bytes)
            if data or timeout == 0:
                return data
            deadline = clock.monotonic() + (_MAX_BLOCK_S if timeout is None else timeout)
            while not data and clock.monotonic() < deadline:
                clock.advance(deadline - clock.monotonic())
                data = self.engine.host_read(clock.monotonic(), max_bytes)
            return data
        with self._lock:
            deadline = time.monotonic() + (_MAX_BLOCK_S if timeout is None else timeout)
            while True:
                t = self.engine.pace(self._now())
                data = self.engine.host_read(t, max_bytes)
                remaining = deadline - time.monotonic()
                if data or remaining <= 0:
                    return data
                self._data.wait(min(remaining, 0.005))

    def write(self, data: bytes) -> None:
        self._check_open("write")
        with self._lock:
            # on the wall clock the bytes enter at the simulation's time (see SimEngine.pace)
            t = self.clock.monotonic() if isinstance(self.clock, VirtualClock) else self.engine.t_s
            self.engine.host_write(data, t)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if isinstance(self.clock, VirtualClock):
            self.clock.remove_hook(self._advance_hook)
        if self._thread is not None:
            self._thread.join(timeout=1.0)

    @property
    def device(self) -> SimDevice:
        """The simulated device (in-process only: for tests and the demo to look behind the protocol)."""
        return self.engine.device


def open_sim(url: str, **options: Any) -> SimTransport:
    """Factory for ``register_scheme("sim", ...)``."""
    return SimTransport(url, **options)


register_scheme("sim", open_sim)
