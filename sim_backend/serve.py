"""``emass sim serve``: the simulated coil driver on a pty or a TCP port, for any serial program.

``emass sim serve --pty`` prints the path of a pseudo-terminal (``/dev/pts/N``) to open like the Arduino's
``/dev/ttyACM0``; ``emass sim serve --tcp PORT`` listens on 127.0.0.1:PORT (0 = any free port; the port is
printed) for one client at a time, like a serial-to-TCP bridge. The first line on stdout is the path or
``127.0.0.1:PORT``, so scripts can read it.

Time is paced to the wall clock: the peer is a real program that keeps its own time (heartbeats, timeouts),
so running faster than real time is not meaningful here (in-process tests use ``sim://?clock=virtual``).
The device keeps running while no client is connected, like a board whose cable was pulled: it sees no
heartbeats and, if it was armed, its watchdog switches the coils off.
"""

from __future__ import annotations

import argparse
import errno
import os
import select
import signal
import socket
import sys
import time
import tty
from typing import TYPE_CHECKING, TextIO

from emass.protocol.errors import ConfigError, TransportError

if TYPE_CHECKING:
    from emass.sim_backend.transport_sim import SimEngine

# The device (firmware library, physics) is imported when a device is started, not when the command line is
# built: `emass --help` registers this command. The help's default is the device's DEFAULT_BAUD (a test
# checks they agree).
HELP_DEFAULT_BAUD = 115200


def add_device_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by everything that starts a simulated device (impairments SITL-style, named)."""
    p.add_argument("--seed", type=int, default=0,
                   help="seed of sensor noise and link impairments (default 0)")
    p.add_argument("--loss", type=float, default=0.0, metavar="P",
                   help="SIM_LINK_LOSS: probability that a byte is lost, per direction (default 0)")
    p.add_argument("--flip", type=float, default=0.0, metavar="P",
                   help="SIM_LINK_FLIP: probability that a byte gets one bit flipped (default 0)")
    p.add_argument("--baud", type=int, default=None, metavar="BAUD",
                   help="SIM_LINK_BAUD: the UART rate of the link and the firmware, 8N1 (9600, 115200; "
                        f"0 = unlimited; default {HELP_DEFAULT_BAUD})")
    p.add_argument("--latency", type=float, default=0.0, metavar="S",
                   help="SIM_LINK_LATENCY_S: one-way delay of every byte (default 0)")
    p.add_argument("--disconnect", type=float, default=0.0, metavar="S",
                   help="SIM_LINK_DISCONNECT_S: the link goes down S seconds after start (default never)")
    p.add_argument("--down", type=float, default=0.0, metavar="S",
                   help="SIM_LINK_DOWN_S: how long it stays down (default for good)")
    p.add_argument("--no-imu", action="store_true", help="a device without IMU (no TILT_SAMPLE, NACK NO_IMU)")
    p.add_argument("--bidirectional", action="store_true",
                   help="H-bridge coil drivers (capability BIDIRECTIONAL) instead of the prototype's one-way "
                        "switches")
    p.add_argument("--unidirectional", action="store_true", help=argparse.SUPPRESS)  # the default
    p.add_argument("--ideal-sensing", action="store_true",
                   help="scenarios use the true magnet positions instead of the gate estimate")
    p.add_argument("--config", metavar="TOML",
                   help="physics configuration file (default: the physics default)")


def engine_from_args(args: argparse.Namespace) -> SimEngine:
    """The simulated device and its link as the options of :func:`add_device_arguments` describe."""
    from emass.sim_backend.device import DEFAULT_BAUD, DeviceOptions
    from emass.sim_backend.link import LinkImpairments
    from emass.sim_backend.transport_sim import SimEngine

    baud = DEFAULT_BAUD if args.baud is None else args.baud
    imp = LinkImpairments(loss=args.loss, flip=args.flip, baud=baud, latency_s=args.latency,
                          disconnect_s=args.disconnect, down_s=args.down, seed=args.seed)
    opts = DeviceOptions(imu=not args.no_imu, bidirectional=args.bidirectional and not args.unidirectional,
                         seed=args.seed,
                         ideal_sensing=args.ideal_sensing, mechanism_path=args.config)
    return SimEngine(opts, imp)


class _Endpoint:
    """One byte endpoint (pty master or TCP) the server shuttles to and from."""

    def fileno_for_select(self) -> list[int]:
        raise NotImplementedError

    def service(self, readable: list[int]) -> bytes:
        raise NotImplementedError

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


class PtyEndpoint(_Endpoint):
    """A raw pseudo-terminal; the slave side stays open here so the master never sees EIO between clients."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # cfmakeraw before any output: no echo, no CR/LF mangling
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)

    def fileno_for_select(self) -> list[int]:
        return [self.master]

    def service(self, readable: list[int]) -> bytes:
        if self.master not in readable:
            return b""
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except BlockingIOError:
            pass  # nobody reads the pty and its buffer is full: the bytes are lost, as on a real line

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpEndpoint(_Endpoint):
    """A listening socket on 127.0.0.1 with at most one client at a time."""

    def __init__(self, port: int) -> None:
        if not 0 <= port <= 65535:
            raise ConfigError(f"--tcp PORT must be within 0..65535, got {port}")
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.server.bind(("127.0.0.1", port))
        except OSError as exc:
            raise TransportError(f"cannot listen on 127.0.0.1:{port}: {exc.strerror}") from exc
        self.server.listen(1)
        self.server.setblocking(False)
        self.port = self.server.getsockname()[1]
        self.client: socket.socket | None = None

    def fileno_for_select(self) -> list[int]:
        return [self.client.fileno() if self.client else self.server.fileno()]

    def service(self, readable: list[int]) -> bytes:
        if self.client is None:
            if self.server.fileno() in readable:
                try:
                    self.client, _ = self.server.accept()
                except BlockingIOError:
                    return b""
                self.client.setblocking(False)
                self.client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            return b""
        if self.client.fileno() not in readable:
            return b""
        try:
            data = self.client.recv(4096)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:  # the client went away; wait for the next one
            self.client.close()
            self.client = None
        return data

    def write(self, data: bytes) -> None:
        if self.client is None:
            return
        try:
            self.client.sendall(data)
        except (BlockingIOError, OSError):
            self.client.close()
            self.client = None

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.server.close()


def serve(engine: SimEngine, endpoint: _Endpoint, duration_s: float = 0.0, period_s: float = 0.001) -> None:
    """Shuttle bytes between ``endpoint`` and the device, paced to the wall clock, for ``duration_s``
    (0 = until interrupted)."""
    t0 = time.monotonic()
    stop = False

    def _stop(signum: int, frame: object) -> None:
        nonlocal stop
        stop = True

    old = signal.signal(signal.SIGTERM, _stop)
    try:
        while not stop:
            now = time.monotonic() - t0
            if duration_s and now >= duration_s:
                break
            behind = engine.t_s < time.monotonic() - t0 - period_s
            readable, _, _ = select.select(endpoint.fileno_for_select(), [], [], 0.0 if behind else period_s)
            data = endpoint.service(readable)
            if data:
                # the bytes enter at the simulation's time: if this process was starved of CPU the simulation
                # runs behind the wall clock for a while (SimEngine.pace) and must not see a silence the
                # host did not make (a false watchdog)
                engine.host_write(data, engine.t_s)
            t_sim = engine.pace(time.monotonic() - t0)
            out = engine.host_read(t_sim)
            if out:
                endpoint.write(out)
    finally:
        signal.signal(signal.SIGTERM, old)


def _serve_command(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    from emass.protocol.errors import UsageError as CliError

    try:
        engine = engine_from_args(args)
        endpoint: _Endpoint = PtyEndpoint() if args.pty else TcpEndpoint(args.tcp)
    except (ConfigError, TransportError) as exc:
        raise CliError(str(exc)) from exc
    if isinstance(endpoint, PtyEndpoint):
        where = endpoint.path
    else:
        assert isinstance(endpoint, TcpEndpoint)
        where = f"127.0.0.1:{endpoint.port}"
    print(where, file=out, flush=True)
    try:
        serve(engine, endpoint, duration_s=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        endpoint.close()
    return 0


def register_sim_commands(sim_subparsers: argparse._SubParsersAction) -> None:
    """``emass sim serve`` (called by emass.sim_backend.cli)."""
    p = sim_subparsers.add_parser(
        "serve", help="run the simulated coil driver on a pty or TCP port",
        description=__doc__.split("\n\n")[0] + " The first line printed is the pty path or 127.0.0.1:PORT.")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="create a pseudo-terminal and print its path")
    where.add_argument("--tcp", type=int, metavar="PORT", help="listen on 127.0.0.1:PORT (0: any free port)")
    p.add_argument("--realtime", action="store_true",
                   help="pace the simulation to the wall clock (the default, and the only mode here: "
                        "the peer keeps wall-clock time)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S",
                   help="stop after S seconds of wall-clock time (default: run until interrupted)")
    add_device_arguments(p)
    p.set_defaults(func=_serve_command)


def main(argv: list[str] | None = None) -> int:
    """``python -m emass.sim_backend.serve --pty``: the same as ``emass sim serve``, without the rest of the
    command line."""
    from emass.protocol.errors import UsageError as CliError

    parser = argparse.ArgumentParser(prog="python -m emass.sim_backend.serve")
    sub = parser.add_subparsers(dest="cmd", required=True)
    register_sim_commands(sub)
    args = parser.parse_args(["serve", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args))
    except CliError as exc:
        print(f"emass sim serve: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
