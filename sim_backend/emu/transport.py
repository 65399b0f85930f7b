"""The ``emu://`` transport: the bench talks to the real firmware binary running in the emulator.

URL form (every option optional but ``elf``)::

    emu://?elf=firmware_arduino/build/emass_fw.elf&clock=virtual&seed=0&imu=1&physics=1
          &pinmap=firmware_arduino/docs/pinmap.json&config=PATH.toml&step_us=25&uart=0

``step_us`` defaults to 25 with ``clock=virtual`` and to 100 with ``clock=wall``.

* ``clock=virtual`` (default): lockstep. ``transport.clock`` is a :class:`VirtualClock` whose time is the
AVR's   (cycle / 16 MHz); the board and the plant advance only while the host sleeps on that clock or waits in
  ``read(timeout=...)``; a read returns as soon as the firmware has sent bytes. Bytes the host writes enter
  the UART receiver at the current AVR cycle, so a host on this clock gives identical runs every time.
* ``clock=wall``: real time. A background thread runs the co-simulation paced to the wall clock.
* ``uart=0`` (USB Serial) or ``uart=1`` (the HC-05 Serial1) is the link the transport speaks on.
* ``physics=0`` runs the board without the plant (pins stay as they are: for firmware tests that need none).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from emass.protocol.clock import WALL_CLOCK, Clock, VirtualClock
from emass.protocol.errors import ConfigError, TransportError
from emass.protocol.transport import BaseTransport

from .board import REPO_ROOT, EmulatedBoard
from .cosim import CoSimConfig, CoSimulation
from .pinmap import PinMap

__all__ = ["EmuTransport", "open_emu", "open_emu_transport", "parse_emu_url", "DEFAULT_ELF"]

DEFAULT_ELF = REPO_ROOT / "firmware_arduino" / "build" / "emass_fw.elf"
_OPTIONS = {"elf", "clock", "seed", "imu", "physics", "pinmap", "config", "step_us", "uart"}


def _flag(value: str, name: str) -> bool:
    if value.lower() in ("1", "true", "yes", "on"):
        return True
    if value.lower() in ("0", "false", "no", "off"):
        return False
    raise ConfigError(f"emu:// option {name}={value!r}: expected 1/0, true/false, on/off")


def parse_emu_url(url: str, **overrides: Any) -> dict[str, Any]:
    """Options of an ``emu://`` URL (``overrides`` win), validated; ConfigError names a bad one."""
    parts = urlsplit(url)
    if parts.scheme != "emu":
        raise ConfigError(f"not an emu:// URL: {url!r}")
    raw = {k: v[-1] for k, v in parse_qs(parts.query, keep_blank_values=True).items()}
    raw.update({k: str(v) for k, v in overrides.items() if v is not None})
    unknown = set(raw) - _OPTIONS
    if unknown:
        raise ConfigError(
            f"emu:// does not know option(s) {', '.join(sorted(unknown))}; "
            f"known: {', '.join(sorted(_OPTIONS))}"
        )
    opts: dict[str, Any] = {}
    elf = Path(raw.get("elf") or DEFAULT_ELF)
    opts["elf"] = elf if elf.is_absolute() else (REPO_ROOT / elf if not elf.exists() else elf)
    opts["clock"] = raw.get("clock", "virtual")
    if opts["clock"] not in ("virtual", "wall"):
        raise ConfigError(f"emu:// clock={opts['clock']!r}: expected virtual or wall")
    try:
        opts["seed"] = int(raw.get("seed", "0"))
        # lockstep: the finer step (the coils act at most 25 us late); paced to the wall clock: the step that
        # keeps the emulation near real time on this class of machine (falling behind is the larger error)
        default_step = "25" if opts["clock"] == "virtual" else "100"
        opts["step_s"] = float(raw.get("step_us", default_step)) * 1e-6
        opts["uart"] = int(raw.get("uart", "0"))
    except ValueError as exc:
        raise ConfigError(f"emu:// option is not a number: {exc}") from exc
    if opts["uart"] not in (0, 1):
        raise ConfigError(f"emu:// uart={opts['uart']}: the host links are UART 0 (USB) and 1 (HC-05)")
    opts["imu"] = _flag(raw.get("imu", "1"), "imu")
    opts["physics"] = _flag(raw.get("physics", "1"), "physics")
    opts["pinmap"] = raw.get("pinmap") or None
    opts["config"] = raw.get("config") or None
    return opts


def make_plant(config_path: str | None, seed: int) -> Any:
    """The physics Plant (ARCHITECTURE.md) from a mechanism TOML (None: the default) and a noise seed."""
    try:
        from emass.sim_backend.physics.config import load_config
        from emass.sim_backend.physics.plant import Plant
    except ImportError as exc:
        raise ConfigError(
            f"emu:// with physics needs emass.sim_backend.physics.plant ({exc}); physics=0 runs without it"
        ) from exc
    return Plant(load_config(config_path), seed=seed)


class EmuTransport(BaseTransport):
    """A byte link to the firmware in the emulator (see the module docstring for the URL)."""

    def __init__(self, url: str, **options: Any) -> None:
        opts = parse_emu_url(url, **options)
        super().__init__(url)
        self._uart = opts["uart"]
        pinmap = PinMap.load(opts["pinmap"])
        plant = make_plant(opts["config"], opts["seed"]) if opts["physics"] else None
        self.board = EmulatedBoard(
            opts["elf"],
            uart0="pipe",
            uart1="pipe",
            imu=opts["imu"],
        )
        try:
            self.cosim = CoSimulation(self.board, pinmap, plant, CoSimConfig(step_s=opts["step_s"]))
        except BaseException:
            self.board.close()  # no emulator process is left behind by a bad configuration
            raise
        self._error: BaseException | None = None
        self._lock = threading.RLock()
        self._data = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self.clock: Clock
        if opts["clock"] == "virtual":
            self._virtual = VirtualClock(0.0)
            self._virtual.add_hook(self._on_advance)
            self.clock = self._virtual
        else:
            self._virtual = None
            self.clock = WALL_CLOCK
            self._thread = threading.Thread(target=self._run_realtime, name="emu-realtime", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------ time

    def _on_advance(self, t_from: float, t_to: float) -> None:
        """VirtualClock hook: run the co-simulation to ``t_to``, stopping early when the firmware talks."""
        with self._lock:
            if self._closed:
                return
            if self.cosim.advance_to(t_to, stop_on_uart=self._uart):
                assert self._virtual is not None
                self._virtual.stop_early(self.cosim.time_s)
            self._trim_other_link()

    def _trim_other_link(self) -> None:
        """Nobody reads the other UART through this transport: keep only its last 64 KiB (for inspection)."""
        other = self.cosim.uart_out.get(1 - self._uart)
        if other is not None and len(other) > 65536:
            del other[: len(other) - 65536]

    def _run_realtime(self) -> None:
        wall0 = time.perf_counter()
        emu0 = self.cosim.time_s
        try:
            while not self._closed:
                with self._lock:
                    if self._closed:
                        break
                    out = self.cosim.step()
                    if out:
                        self._data.notify_all()
                        self._trim_other_link()
                ahead = (self.cosim.time_s - emu0) - (time.perf_counter() - wall0)
                if ahead > 0.002:
                    time.sleep(ahead)
        except BaseException as exc:  # surfaced to the host on its next read/write
            self._error = exc
            with self._lock:
                self._data.notify_all()

    # ------------------------------------------------------------ Transport API

    def _check(self, what: str = "I/O") -> None:
        self._check_open(what)
        err = self._error
        if err is not None:
            raise TransportError(f"{self.url}: emulator failed: {err}") from err

    def read(self, max_bytes: int = 4096, timeout: float | None = 0.1) -> bytes:
        """Up to ``max_bytes`` the firmware sent; waits up to ``timeout`` s on this transport's clock
        (``None``: until something arrives)."""
        self._check("read")
        with self._lock:
            data = self.cosim.take_uart(self._uart, max_bytes)
            if data or (timeout is not None and timeout <= 0):
                return data
        if self._virtual is not None:
            deadline = self._virtual.monotonic() + (timeout if timeout is not None else float("inf"))
            while not data and self._virtual.monotonic() < deadline:
                self._virtual.advance(min(deadline - self._virtual.monotonic(), 1.0))
                with self._lock:
                    data = self.cosim.take_uart(self._uart, max_bytes)
            return data
        with self._lock:
            self._data.wait_for(lambda: self._closed or bool(self.cosim.uart_out.get(self._uart)), timeout)
            self._check("read")
            return self.cosim.take_uart(self._uart, max_bytes)

    def write(self, data: bytes) -> None:
        """Bytes to the firmware's receiver, entering it at the current AVR cycle (paced at its baud rate)."""
        self._check("write")
        with self._lock:
            self.board.send_uart(self._uart, bytes(data))

    @property
    def in_waiting(self) -> int:
        with self._lock:
            return len(self.cosim.uart_out.get(self._uart, b""))

    def close(self) -> None:
        if self._closed:
            return
        with self._lock:
            self._closed = True
            self._data.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            self.board.close()

    def __enter__(self) -> EmuTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_emu_transport(url: str, **options: Any) -> EmuTransport:
    """Factory for ``register_scheme("emu", ...)``."""
    return EmuTransport(url, **options)


# emass.protocol.transport discovers ``open_emu`` in this module for emu:// URLs
open_emu = open_emu_transport
