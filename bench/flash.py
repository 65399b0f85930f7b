"""``emass flash``: write the coil-driver firmware to an Arduino Mega 2560 through its bootloader.

The Mega 2560 ships with the stk500v2 ("wiring") bootloader at 115200 baud in the top 8 KiB of flash
(firmware_arduino/docs/FLASHING.md). avrdude's ``wiring`` programmer speaks STK500v2 and pulses DTR/RTS to
reset the board into the bootloader, exactly as the Arduino IDE does (``boards.txt``: protocol ``wiring``,
speed 115200, ``-D`` because the bootloader erases each page as it writes it).
"""

from __future__ import annotations

import argparse
import os
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from emass.bench.cli import CliError

__all__ = ["FlashPlan", "DEFAULT_HEX", "FLASH_USABLE_BYTES", "hex_image_size", "plan_flash", "register"]

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_HEX = REPO_ROOT / "firmware_arduino" / "build" / "emass_fw.hex"
MCU = "atmega2560"
PROGRAMMER = "wiring"  # STK500v2 over the bootloader, with the DTR/RTS reset pulse
BAUD = 115200
# 256 KiB of flash minus the 8 KiB the bootloader occupies (boards.txt: upload.maximum_size=253952)
FLASH_USABLE_BYTES = 262144 - 8192


@dataclass(frozen=True, slots=True)
class FlashPlan:
    """What ``emass flash`` would run."""

    avrdude: str
    port: str
    hex_path: Path
    baud: int = BAUD
    verify: bool = True

    def command(self) -> list[str]:
        cmd = [self.avrdude, "-p", MCU, "-c", PROGRAMMER, "-P", self.port, "-b", str(self.baud), "-D"]
        if not self.verify:
            cmd.append("-V")
        cmd += ["-U", f"flash:w:{self.hex_path}:i"]
        return cmd


def hex_image_size(path: Path) -> int:
    """Bytes of flash an Intel HEX file occupies (highest address written + 1); errors name the line."""
    try:
        lines = path.read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise CliError(f"cannot read firmware file {path}: {exc}") from exc
    base = 0
    top = 0
    seen_eof = False
    for n, line in enumerate(lines, 1):
        line = line.strip()
        if not line:
            continue
        if not line.startswith(":"):
            raise CliError(f"{path}:{n}: not an Intel HEX record (expected ':'), is this the .hex file?")
        try:
            raw = bytes.fromhex(line[1:])
        except ValueError as exc:
            raise CliError(f"{path}:{n}: bad hex digits in Intel HEX record") from exc
        if len(raw) < 5 or len(raw) != raw[0] + 5:
            raise CliError(f"{path}:{n}: Intel HEX record length does not match its byte count")
        if sum(raw) & 0xFF:
            raise CliError(f"{path}:{n}: Intel HEX checksum mismatch (the file is damaged)")
        count, addr, rtype, data = raw[0], (raw[1] << 8) | raw[2], raw[3], raw[4:-1]
        if rtype == 0x00:
            top = max(top, base + addr + count)
        elif rtype == 0x01:
            seen_eof = True
            break
        elif rtype == 0x02:
            base = ((data[0] << 8) | data[1]) << 4
        elif rtype == 0x04:
            base = ((data[0] << 8) | data[1]) << 16
    if not seen_eof:
        raise CliError(f"{path}: Intel HEX file has no end-of-file record (truncated?)")
    return top


def _available_ports() -> list[str]:
    try:
        from serial.tools import list_ports
    except ImportError:  # pyserial is a dependency; keep the error message useful anyway
        return []
    return sorted(p.device for p in list_ports.comports())


def plan_flash(port: str, hex_path: Path | None = None, *, avrdude: str | None = None, baud: int = BAUD,
               verify: bool = True, check_port: bool = True) -> FlashPlan:
    """Validates the inputs of a flash and returns the plan; raises CliError naming what is wrong."""
    hex_path = Path(hex_path) if hex_path else DEFAULT_HEX
    if not hex_path.is_file():
        hint = " (build it with `make firmware`)" if hex_path == DEFAULT_HEX else ""
        raise CliError(f"firmware file not found: {hex_path}{hint}")
    size = hex_image_size(hex_path)
    if size == 0:
        raise CliError(f"{hex_path}: the Intel HEX file contains no data")
    if size > FLASH_USABLE_BYTES:
        raise CliError(f"{hex_path}: image reaches byte {size}, beyond the {FLASH_USABLE_BYTES} bytes "
                       "below the Mega 2560's bootloader")
    exe = avrdude or "avrdude"
    found = shutil.which(exe)
    if found is None:
        raise CliError(f"avrdude not found ({exe!r} is not on PATH): install it with "
                       "`apt-get install avrdude`")
    if check_port and not os.path.exists(port):
        ports = _available_ports()
        listing = ", ".join(ports) if ports else "none found"
        raise CliError(f"serial port {port} does not exist (serial ports present: {listing})")
    return FlashPlan(avrdude=found, port=port, hex_path=hex_path.resolve(), baud=baud, verify=verify)


def _cmd_flash(args: argparse.Namespace) -> int:
    if args.dry_run:
        # a dry run shows the command even without a board attached, but still checks the file
        plan = plan_flash(args.port, args.hex, avrdude=args.avrdude, baud=args.baud,
                          verify=not args.no_verify, check_port=False)
        print(shlex.join(plan.command()))
        return 0
    plan = plan_flash(args.port, args.hex, avrdude=args.avrdude, baud=args.baud, verify=not args.no_verify)
    print(f"flashing {plan.hex_path} ({hex_image_size(plan.hex_path)} bytes) to {plan.port}", file=sys.stderr)
    try:
        rc = subprocess.run(plan.command(), check=False).returncode
    except OSError as exc:
        raise CliError(f"cannot run {plan.avrdude}: {exc}") from exc
    if rc != 0:
        raise CliError(f"avrdude failed with exit status {rc} (is {plan.port} the Mega 2560, and is no other "
                       "program holding the port?)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds ``emass flash`` to the ``emass`` command line."""
    p = subparsers.add_parser(
        "flash", help="write the coil-driver firmware to an Arduino Mega 2560 (avrdude, stk500v2 bootloader)",
        description="Write firmware_arduino/build/emass_fw.hex to an Arduino Mega 2560 through its stk500v2 "
        f"bootloader: avrdude -p {MCU} -c {PROGRAMMER} -b {BAUD} -D.")
    p.add_argument("--port", required=True, help="the board's serial port, e.g. /dev/ttyACM0")
    p.add_argument("--hex", type=Path, default=None, help=f"Intel HEX file (default {DEFAULT_HEX})")
    p.add_argument("--dry-run", action="store_true", help="print the avrdude command instead of running it")
    p.add_argument("--avrdude", default=None, help="avrdude executable (default: avrdude on PATH)")
    p.add_argument("--baud", type=int, default=BAUD, help=f"bootloader baud rate (default {BAUD})")
    p.add_argument("--no-verify", action="store_true", help="skip avrdude's read-back verification")
    p.set_defaults(func=_cmd_flash)
