"""Byte links to a coil driver, chosen by URL (ARCHITECTURE.md "Python API contracts").

    with open_transport("/dev/ttyUSB0", baudrate=115200) as t:
        t.write(wire_bytes)
        data = t.read(4096, timeout=0.1)

URLs:

* a device path (``/dev/ttyUSB0``, ``/dev/ttyACM0``, ``/dev/rfcomm0``, ``COM3``) or a pyserial URL
  (``socket://host:port``, ``loop://``, ``rfc2217://host:port``, ``hwgrep://...``): pyserial's
  ``serial_for_url``. Options: ``baudrate`` (default 115200), ``write_timeout_s`` (default 2.0), and any
  other pyserial keyword (``parity``, ``rtscts``, ...).
* ``spy://<inner-url>?file=PATH``: the inner transport, with both directions hexdumped to PATH (default
  stderr) with monotonic timestamps of the inner transport's clock (simulated time on ``sim://``).
  The spy's own options are taken from the *last* ``?`` of the URL when all its keys are spy options
  (``file``, ``append``), so ``spy://sim://?clock=virtual?file=x.log`` works.
* ``pty://[?link=PATH]``: a new pseudo-terminal pair in raw mode; this transport is the master side and
  ``transport.slave_path`` (and the symlink ``link``) is the port an external program opens.
* the schemes other parts and packages provide (``sim://``, ``emu://``), as python-can's backends: an entry
  point of the group ``emass.transports`` (pyproject.toml) names the factory, ``"module:function"``,
  imported on first use; or anything added with :func:`register_scheme`.

Every transport has ``read(max_bytes=4096, timeout=0.1) -> bytes`` (waits up to ``timeout`` seconds of
its clock for the first byte, then returns what is there; ``b""`` on timeout; ``timeout=None`` waits
indefinitely), ``write(data)``, ``close()``, ``url``, ``clock`` (:data:`~emass.protocol.clock.WALL_CLOCK`
for real links) and works as a context manager. Errors are :class:`~emass.protocol.errors.TransportError`
subclasses naming the port and the reason.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import importlib
import os
import re
import select
import socket
import sys
import threading
import time
import tty
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Protocol, runtime_checkable
from urllib.parse import parse_qsl

import serial
import serial.tools.list_ports
from emass.protocol.clock import WALL_CLOCK, Clock
from emass.protocol.errors import ConfigError, PortNotFound, TransportClosed, TransportError

DEFAULT_BAUDRATE = 115200
DEFAULT_WRITE_TIMEOUT_S = 2.0


@runtime_checkable
class Transport(Protocol):
    """What every transport offers (structural: backends need not inherit from anything)."""

    url: str
    clock: Clock

    def read(self, max_bytes: int = 4096, timeout: float | None = 0.1) -> bytes:
        """Up to ``max_bytes`` received bytes; waits up to ``timeout`` s for the first one."""
        ...

    def write(self, data: bytes) -> None:
        """Send all of ``data``."""
        ...

    def close(self) -> None:
        """Release the link (idempotent)."""
        ...

    def __enter__(self) -> Any: ...

    def __exit__(self, *exc: object) -> None: ...


TransportFactory = Callable[..., Transport]
"""``factory(url, **options) -> Transport``."""


class BaseTransport(ABC):
    """Common behaviour of the built-in transports: closed checks, context manager, repr."""

    def __init__(self, url: str, clock: Clock = WALL_CLOCK) -> None:
        self.url = url
        self.clock = clock
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise TransportClosed(f"{self.url}: {what} on a closed transport")

    @abstractmethod
    def read(self, max_bytes: int = 4096, timeout: float | None = 0.1) -> bytes: ...

    @abstractmethod
    def write(self, data: bytes) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> BaseTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.url} {state}>"


# ---------------------------------------------------------------- pyserial


def available_ports() -> list[str]:
    """Serial ports present on this machine (USB, ACM, on-board, Bluetooth rfcomm)."""
    found = {p.device for p in serial.tools.list_ports.comports()}
    found.update(glob.glob("/dev/rfcomm*"))
    return sorted(found)


def _ports_hint() -> str:
    ports = available_ports()
    return f"serial ports present: {', '.join(ports)}" if ports else "no serial ports found on this machine"


class SerialTransport(BaseTransport):
    """A pyserial port: a device path or a pyserial URL (socket://, loop://, rfc2217://, ...)."""

    def __init__(self, url: str, **options: Any) -> None:
        super().__init__(url)
        baudrate = options.pop("baudrate", DEFAULT_BAUDRATE)
        write_timeout = options.pop("write_timeout_s", DEFAULT_WRITE_TIMEOUT_S)
        try:
            self._ser = serial.serial_for_url(
                url, baudrate=baudrate, timeout=0, write_timeout=write_timeout, **options
            )
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"invalid option for port {url}: {exc}") from None
        except serial.SerialException as exc:
            raise _open_error(url, exc) from None
        sock = getattr(self._ser, "_socket", None)
        if isinstance(sock, socket.socket) and sock.family in (socket.AF_INET, socket.AF_INET6):
            # socket://: frames are small and latency-bound (commands, ACKs); pyserial leaves Nagle on.
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._timeout: float | None = 0.0

    @property
    def serial(self) -> serial.SerialBase:
        """The underlying pyserial object (for DTR/RTS and the like)."""
        return self._ser

    def _set_timeout(self, timeout: float | None) -> None:
        if timeout != self._timeout:  # pyserial reconfigures the port on every change: only when needed
            self._ser.timeout = timeout
            self._timeout = timeout

    def read(self, max_bytes: int = 4096, timeout: float | None = 0.1) -> bytes:
        self._check_open("read")
        ser = self._ser
        try:
            # in_waiting is only a "readable" flag on some URL handlers (socket:// returns 1), so the
            # bytes are fetched with a non-blocking read of max_bytes rather than read(in_waiting).
            if ser.in_waiting:
                self._set_timeout(0)
                return ser.read(max_bytes)
            if timeout is not None and timeout <= 0:
                return b""
            self._set_timeout(timeout)
            data = ser.read(1)
            if data and max_bytes > 1 and ser.in_waiting:
                self._set_timeout(0)
                data += ser.read(max_bytes - 1)
            return data
        except serial.SerialException as exc:
            raise TransportError(f"{self.url}: read failed: {exc}") from None
        except OSError as exc:
            raise TransportError(f"{self.url}: read failed: {exc.strerror or exc}") from None

    def write(self, data: bytes) -> None:
        self._check_open("write")
        try:
            self._ser.write(data)
        except serial.SerialTimeoutException:
            raise TransportError(f"{self.url}: write timed out (nobody is reading the other end?)") from None
        except serial.SerialException as exc:
            raise TransportError(f"{self.url}: write failed: {exc}") from None
        except OSError as exc:
            raise TransportError(f"{self.url}: write failed: {exc.strerror or exc}") from None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):  # closing a port whose device vanished may fail; it is closed
            self._ser.close()


def _open_error(url: str, exc: serial.SerialException) -> TransportError:
    """A TransportError naming the port, the OS reason and (for device paths) the ports that exist."""
    code = getattr(exc, "errno", None)
    if not isinstance(code, int):  # pyserial's URL handlers put "[Errno N] text" into the message
        m = re.search(r"\[Errno (\d+)\]", str(exc))
        code = int(m.group(1)) if m else None
    reason = f"{os.strerror(code)} [errno {code}]" if isinstance(code, int) else str(exc)
    if "://" in url:
        return TransportError(f"cannot open {url}: {reason}")
    if code == errno.ENOENT or not os.path.exists(url):
        why = reason if code == errno.ENOENT else f"{os.strerror(errno.ENOENT)} [errno {errno.ENOENT}]"
        return PortNotFound(f"cannot open port {url}: no such device ({why}); {_ports_hint()}")
    if code == errno.EACCES:
        return TransportError(
            f"cannot open port {url}: permission denied (add yourself to the 'dialout' group); "
            f"{_ports_hint()}"
        )
    return TransportError(f"cannot open port {url}: {reason}; {_ports_hint()}")


def open_serial(url: str, **options: Any) -> SerialTransport:
    """Factory of device paths and pyserial URLs."""
    return SerialTransport(url, **options)


# ---------------------------------------------------------------- pty


class PtyTransport(BaseTransport):
    """The master side of a new pseudo-terminal pair in raw mode (``pty://[?link=PATH]``).

    An external program (the emulated firmware, another ``emass``, socat, minicom) opens
    :attr:`slave_path`. The slave side is kept open here too, so the master does not see EIO while the
    external program is not (yet) connected.
    """

    def __init__(self, url: str = "pty://", *, link: str | None = None,
                 write_timeout_s: float = DEFAULT_WRITE_TIMEOUT_S) -> None:  # fmt: skip
        super().__init__(url)
        self._write_timeout_s = float(write_timeout_s)
        master, slave = os.openpty()
        try:
            tty.setraw(slave)  # no echo, no line discipline: an 8-bit clean byte pipe
            tty.setraw(master)
            os.set_blocking(master, False)
        except OSError:
            os.close(master)
            os.close(slave)
            raise
        self._master = master
        self._slave = slave
        self.slave_path = os.ttyname(slave)
        self.link_path: str | None = None
        if link:
            try:
                if os.path.islink(link):
                    os.unlink(link)
                os.symlink(self.slave_path, link)
            except OSError as exc:
                self.close()
                raise TransportError(f"{url}: cannot create the link {link} -> {self.slave_path}: "
                                     f"{exc.strerror}") from None  # fmt: skip
            self.link_path = link

    def fileno(self) -> int:
        return self._master

    def read(self, max_bytes: int = 4096, timeout: float | None = 0.1) -> bytes:
        self._check_open("read")
        try:
            ready, _, _ = select.select([self._master], [], [], timeout)
            if not ready:
                return b""
            return os.read(self._master, max_bytes)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise TransportError(f"{self.url} ({self.slave_path}): read failed: {exc.strerror}") from None

    def write(self, data: bytes) -> None:
        self._check_open("write")
        view = memoryview(bytes(data))
        deadline = time.monotonic() + self._write_timeout_s
        while view:
            try:
                n = os.write(self._master, view)
                view = view[n:]
                continue
            except BlockingIOError:
                pass
            except OSError as exc:
                raise TransportError(
                    f"{self.url} ({self.slave_path}): write failed: {exc.strerror}"
                ) from None
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TransportError(
                    f"{self.url}: write timed out after {self._write_timeout_s:g} s: "
                    f"nobody reads {self.slave_path}"
                )
            select.select([], [self._master], [], remaining)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.link_path:
            with contextlib.suppress(OSError):
                if os.path.islink(self.link_path) and os.readlink(self.link_path) == self.slave_path:
                    os.unlink(self.link_path)


def open_pty(url: str, **options: Any) -> PtyTransport:
    query = dict(parse_qsl(url.partition("?")[2], keep_blank_values=True))
    unknown = set(query) - {"link"}
    if unknown:
        raise ConfigError(f"unknown pty:// option {sorted(unknown)[0]!r} in {url} (known: link)")
    if "link" in query:
        options.setdefault("link", query["link"])
    return PtyTransport(url, **options)


# ---------------------------------------------------------------- spy


def hexdump_lines(data: bytes, width: int = 16) -> Iterator[tuple[int, str, str]]:
    """``(offset, hex, ascii)`` rows of ``data``."""
    for off in range(0, len(data), width):
        row = data[off : off + width]
        hexpart = " ".join(f"{b:02x}" for b in row)
        text = "".join(chr(b) if 0x20 <= b < 0x7F else "." for b in row)
        yield off, hexpart, text


_SPY_OPTIONS = {"file", "append"}


class SpyTransport(BaseTransport):
    """Wraps a transport and hexdumps both directions, like pyserial's ``spy://``.

    Line format (one per 16 bytes): ``<seconds since open, 6 decimals> <TX|RX> <offset>  <hex>  <ascii>``,
    timestamps from the inner transport's clock; ``#`` lines are comments (open/close). See
    :func:`read_spy_log`.
    """

    def __init__(self, url: str, inner: Transport, output: IO[str], *, owns_output: bool) -> None:
        super().__init__(url, getattr(inner, "clock", WALL_CLOCK))
        self.inner = inner
        self._out = output
        self._owns_output = owns_output
        self._lock = threading.Lock()
        self._t0 = self.clock.monotonic()
        self._comment(f"spy open {getattr(inner, 'url', url)} at {time.strftime('%Y-%m-%dT%H:%M:%S%z')}")

    def _comment(self, text: str) -> None:
        with self._lock:
            self._out.write(f"# {text}\n")
            self._out.flush()

    def _dump(self, label: str, data: bytes) -> None:
        t = self.clock.monotonic() - self._t0
        with self._lock:
            for off, hexpart, text in hexdump_lines(data):
                self._out.write(f"{t:012.6f} {label} {off:04x}  {hexpart:<47}  {text}\n")
            self._out.flush()

    def read(self, max_bytes: int = 4096, timeout: float | None = 0.1) -> bytes:
        self._check_open("read")
        data = self.inner.read(max_bytes, timeout)
        if data:
            self._dump("RX", data)
        return data

    def write(self, data: bytes) -> None:
        self._check_open("write")
        self._dump("TX", bytes(data))
        self.inner.write(data)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.inner.close()
        finally:
            with contextlib.suppress(Exception):
                self._comment("spy close")
                if self._owns_output:
                    self._out.close()

    def __getattr__(self, name: str) -> Any:
        # slave_path, device, serial ... of the inner transport stay reachable through the spy
        if name.startswith("_") or name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


def split_spy_url(url: str) -> tuple[str, dict[str, str]]:
    """``spy://<inner>[?file=..]`` -> (inner url, spy options)."""
    rest = url[len("spy://") :]
    inner, sep, query = rest.rpartition("?")
    if sep:
        opts = dict(parse_qsl(query, keep_blank_values=True))
        if opts and set(opts) <= _SPY_OPTIONS:
            return inner, opts
    return rest, {}


def open_spy(url: str, **options: Any) -> SpyTransport:
    inner_url, opts = split_spy_url(url)
    if not inner_url:
        raise ConfigError(f"{url}: spy:// needs an inner URL, e.g. spy:///dev/ttyUSB0?file=spy.log")
    path = opts.get("file")
    output: IO[str]
    if path:
        try:
            output = open(path, "a" if opts.get("append") not in (None, "0") else "w", encoding="utf-8")
        except OSError as exc:
            raise TransportError(f"{url}: cannot open the spy file {path}: {exc.strerror}") from None
    else:
        output = sys.stderr
    try:
        inner = open_transport(inner_url, **options)
    except BaseException:
        if path:
            output.close()
        raise
    return SpyTransport(url, inner, output, owns_output=bool(path))


@dataclass(frozen=True, slots=True)
class SpyRecord:
    """One direction's bytes at one instant of a spy log."""

    t_s: float
    direction: str
    """``"TX"`` (host wrote) or ``"RX"`` (host read)."""
    data: bytes


def read_spy_log(path: str | Path) -> list[SpyRecord]:
    """Parse a spy log back into records (consecutive rows of one read/write are merged)."""
    records: list[SpyRecord] = []
    with open(path, encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, 1):
            if not line.strip() or line.startswith("#"):
                continue
            try:
                # "<t> <TX|RX> <offset>  <hex padded to 47>  <ascii>"
                t_txt, label, off_txt, rest = line.rstrip("\n").split(" ", 3)
                data = bytes.fromhex(rest[1:48])
                t_s = float(t_txt)
                off = int(off_txt, 16)
            except ValueError:
                raise ConfigError(f"{path}:{lineno}: not a spy log line: {line.strip()[:60]!r}") from None
            if label not in ("TX", "RX"):
                raise ConfigError(f"{path}:{lineno}: direction {label!r} is neither TX nor RX")
            if off and records and records[-1].direction == label:
                prev = records.pop()
                data = prev.data + data
            records.append(SpyRecord(t_s, label, data))
    return records


# ---------------------------------------------------------------- registry

_SCHEMES: dict[str, TransportFactory | str] = {}
_PYSERIAL_SCHEMES = ("loop", "socket", "rfc2217", "hwgrep", "alt", "cp2110")
ENTRY_POINT_GROUP = "emass.transports"
_registry_lock = threading.RLock()


def register_scheme(scheme: str, factory: TransportFactory | str, *, replace: bool = True) -> None:
    """Make ``open_transport("<scheme>://...")`` call ``factory(url, **options)``.

    ``factory`` may be a ``"package.module:function"`` string, imported on first use.
    """
    scheme = scheme.lower().rstrip(":/")
    if not scheme.isidentifier() and not scheme.replace("+", "").replace("-", "").isalnum():
        raise ConfigError(f"invalid URL scheme {scheme!r}")
    if isinstance(factory, str) and ":" not in factory:
        raise ConfigError(f"factory string {factory!r} must be 'module:function'")
    with _registry_lock:
        if not replace and scheme in _SCHEMES:
            raise ConfigError(f"URL scheme {scheme}:// is already registered")
        _SCHEMES[scheme] = factory


def registered_schemes() -> list[str]:
    """Schemes :func:`open_transport` knows: those registered, and those installed packages declare."""
    with _registry_lock:
        names = set(_SCHEMES)
    return sorted(names | set(_entry_point_names()))


def _resolve(scheme: str) -> TransportFactory:
    with _registry_lock:
        factory = _SCHEMES.get(scheme)
    if factory is None:
        factory = _discover(scheme)
    if isinstance(factory, str):
        module_name, _, attr = factory.partition(":")
        try:
            module = importlib.import_module(module_name)
            resolved = getattr(module, attr)
        except (ImportError, AttributeError) as exc:
            raise TransportError(
                f"{scheme}:// is registered as {factory}, which cannot be loaded: {exc}"
            ) from None
        with _registry_lock:
            if _SCHEMES.get(scheme) == factory:
                _SCHEMES[scheme] = resolved
        return resolved
    return factory


def _discover(scheme: str) -> TransportFactory | str:
    """The factory an installed package declares for ``scheme`` (entry point group ENTRY_POINT_GROUP)."""
    from importlib.metadata import entry_points

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name == scheme:
            register_scheme(scheme, ep.value)
            return ep.value
    known = ", ".join(f"{s}://" for s in registered_schemes())
    raise TransportError(
        f"unknown URL scheme {scheme}:// (known: {known}, or a device path like /dev/ttyUSB0)"
    )


def _entry_point_names() -> list[str]:
    from importlib.metadata import entry_points

    return [ep.name for ep in entry_points(group=ENTRY_POINT_GROUP)]


def open_transport(url: str, **options: Any) -> Transport:
    """Open the link named by ``url`` (see the module docstring); options go to the backend."""
    if not isinstance(url, str) or not url.strip():
        raise ConfigError(
            f"a port URL is required (e.g. /dev/ttyUSB0, socket://host:port, sim://), got {url!r}"
        )
    url = url.strip()
    scheme, sep, _ = url.partition("://")
    if not sep:
        return open_serial(url, **options)  # a device path
    factory = _resolve(scheme.lower())
    return factory(url, **options)


for _s in _PYSERIAL_SCHEMES:
    register_scheme(_s, open_serial)
register_scheme("spy", open_spy)
register_scheme("pty", open_pty)
