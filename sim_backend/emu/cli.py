"""``emass emu serve``: the firmware binary in the emulator, with the physics, on a pty or a TCP port.

Any serial program (``emass`` itself with the printed path, minicom, a MAVLink bridge) then talks to the
emulated board as to a Mega on a USB cable. The board runs in real time (paced to the wall clock); the first
line on stdout is the pty path (or ``127.0.0.1:PORT``), so a script can read it and connect.
Also ``python -m emass.sim_backend.emu serve ...``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from emass.protocol.errors import ConfigError, EmassError

# The emulator, the pin map and the physics are imported by `serve`, not here: `emass --help` registers this
# command and must not load them.

__all__ = ["register", "serve", "main"]


def serve(args: argparse.Namespace) -> int:
    """Run until ``--duration`` seconds have passed or SIGINT/SIGTERM arrives."""
    from .board import EmulatedBoard
    from .cosim import CoSimConfig, CoSimulation
    from .pinmap import DEFAULT_PINMAP, PinMap
    from .transport import DEFAULT_ELF, make_plant

    if args.tcp is not None and not 0 <= args.tcp <= 65535:
        raise ConfigError(f"--tcp {args.tcp}: a TCP port is 0..65535")
    mode = "pty" if args.tcp is None else f"tcp:{args.tcp}"
    links = {0: "pipe", 1: "pipe"}
    links[args.uart] = mode
    pinmap = PinMap.load(args.pinmap or DEFAULT_PINMAP)
    plant = None if args.no_physics else make_plant(args.config, args.seed)
    board = EmulatedBoard(args.elf or DEFAULT_ELF, uart0=links[0], uart1=links[1], imu=not args.no_imu)
    stop = False

    def _stop(*_: Any) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    try:
        cosim = CoSimulation(board, pinmap, plant, CoSimConfig(step_s=args.step_us * 1e-6))
        print(board.uart_paths[args.uart], flush=True)
        wall0 = time.monotonic()
        while not stop and (args.duration is None or time.monotonic() - wall0 < args.duration):
            # one wall-clock slice at a time, paced: the emulated board keeps real time
            cosim.advance_to(cosim.time_s + 0.02, realtime=True)
            cosim.take_uart(1 - args.uart)  # the other link has no listener here
        lag = cosim.time_s - (time.monotonic() - wall0)
        print(f"emu serve: stopped at {cosim.time_s:.3f} s of AVR time ({lag:+.3f} s against the wall clock)",
              file=sys.stderr)
    finally:
        board.close()
    return 0


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--elf", type=Path, default=None,
                   help="firmware ELF (default firmware_arduino/build/emass_fw.elf in the checkout)")
    p.add_argument("--pinmap", type=Path, default=None,
                   help="the firmware's pin map JSON (default firmware_arduino/docs/pinmap.json)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pty (default); prints its path")
    where.add_argument("--tcp", type=int, metavar="PORT", help="serve on 127.0.0.1:PORT (0: any free port)")
    p.add_argument("--uart", type=int, choices=(0, 1), default=0, help="0: USB Serial (default), 1: HC-05")
    p.add_argument("--no-imu", action="store_true", help="no MPU-6050 on the bus")
    p.add_argument("--no-physics", action="store_true", help="no plant: gate inputs stay clear")
    p.add_argument("--config", default=None, help="mechanism TOML (default: the physics default)")
    p.add_argument("--seed", type=int, default=0, help="plant noise seed")
    p.add_argument("--step-us", type=float, default=100.0, help="lockstep step in AVR microseconds")
    p.add_argument("--duration", type=float, default=None, help="stop after this many wall-clock seconds")
    p.set_defaults(func=serve)


def register(subparsers: Any) -> None:
    """Add ``emass emu serve`` (called by bench/cli.py)."""
    emu = subparsers.add_parser("emu", help="the firmware binary in the simavr emulator, with the physics")
    sub = emu.add_subparsers(dest="emu_command", metavar="COMMAND")
    _add_arguments(sub.add_parser("serve", help="serve the emulated board on a pty or TCP port"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m emass.sim_backend.emu")
    sub = parser.add_subparsers(dest="emu_command", metavar="COMMAND", required=True)
    _add_arguments(sub.add_parser("serve", help="serve the emulated board on a pty or TCP port"))
    args = parser.parse_args(argv)
    try:
        return serve(args)
    except EmassError as exc:
        print(f"emass emu: error: {exc}", file=sys.stderr)
        return 2
