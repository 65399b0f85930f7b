"""The emulated Arduino Mega 2560: a client of the ``emass_emu`` process (firmware_arduino/emulator/).

``EmulatedBoard`` starts the emulator on an AVR ``.elf`` and speaks its line protocol (documented at the
top of ``emass_emu.c``): run to a cycle, drive input pins and UART receivers at given cycles, feed the
MPU-6050 registers, and collect what the firmware did (output-port levels, UART bytes, resets), each
stamped with its AVR cycle. It knows nothing of coils or magnets: :mod:`emass.sim_backend.emu.cosim` adds
the physics.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from emass.protocol.errors import ConfigError, DeviceError

__all__ = [
    "AVR_FREQUENCY_HZ",
    "EmulatorError",
    "EmulatorNotAvailable",
    "PortChange",
    "UartByte",
    "RunResult",
    "CycleStats",
    "EmulatedBoard",
    "emulator_binary",
    "REPO_ROOT",
]

AVR_FREQUENCY_HZ = 16_000_000
REPO_ROOT = Path(__file__).resolve().parents[2]
_DEFAULT_BINARY = REPO_ROOT / "firmware_arduino" / "emulator" / "build" / "emass_emu"
_PORTS = "ABCDEFGHJKL"


class EmulatorError(DeviceError):
    """The emulator process failed, refused a command or exited."""


class EmulatorNotAvailable(ConfigError):
    """The emulator binary or the firmware ELF is missing (message says what to build)."""


@dataclass(frozen=True, slots=True)
class PortChange:
    """The output level (PORTx & DDRx) of an I/O port changed at ``cycle``."""

    port: str
    value: int
    cycle: int


@dataclass(frozen=True, slots=True)
class UartByte:
    """The firmware sent ``byte`` on UART ``uart`` (pipe mode); ``cycle`` is when simavr emitted it."""

    uart: int
    byte: int
    cycle: int


@dataclass(slots=True)
class RunResult:
    """Everything the board did during one ``run_until``."""

    cycle: int
    port_changes: list[PortChange] = field(default_factory=list)
    uart_bytes: list[UartByte] = field(default_factory=list)
    resets: list[int] = field(default_factory=list)
    i2c_starts: list[tuple[int, str, int, int]] = field(default_factory=list)  # (addr, 'r'/'w', reg, cycle)
    stopped: str | None = None


@dataclass(frozen=True, slots=True)
class CycleStats:
    """Cycle counts gathered at a watched flash address (kind 'w': between passes, 'f': call to return)."""

    kind: str
    address: int
    count: int
    min_cycles: int
    max_cycles: int
    sum_cycles: int

    @property
    def mean_cycles(self) -> float:
        return self.sum_cycles / self.count if self.count else 0.0


def emulator_binary() -> Path:
    """Path of the ``emass_emu`` executable (``EMASS_EMU_BIN`` overrides); raises if it is not built."""
    path = Path(os.environ.get("EMASS_EMU_BIN", _DEFAULT_BINARY))
    if not path.is_file() or not os.access(path, os.X_OK):
        raise EmulatorNotAvailable(
            f"board emulator not built: {path} is missing (run `make -C firmware_arduino/emulator`)"
        )
    return path


class EmulatedBoard:
    """One emulated ATmega2560 running ``elf``; use as a context manager or call :meth:`close`.

    ``uart0`` / ``uart1`` are ``"pipe"`` (bytes through this object: cycle-deterministic), ``"pty"``,
    ``"tcp:PORT"`` (127.0.0.1; port 0 picks a free one) or ``"none"``; :attr:`uart_paths` says where a pty or
    socket ended up. ``imu`` says whether an MPU-6050 answers at 0x68.
    """

    def __init__(
        self,
        elf: str | os.PathLike[str],
        *,
        uart0: str = "pipe",
        uart1: str = "none",
        imu: bool = True,
        frequency_hz: int = AVR_FREQUENCY_HZ,
    ) -> None:
        elf_path = Path(elf)
        if not elf_path.is_file():
            raise EmulatorNotAvailable(f"firmware ELF not found: {elf_path} (run `make firmware`?)")
        for name, mode in (("uart0", uart0), ("uart1", uart1)):
            if mode not in ("pipe", "pty", "none") and not (mode.startswith("tcp:") and mode[4:].isdigit()):
                raise ConfigError(f"{name}={mode!r}: expected pipe, pty, tcp:PORT or none")
        self.elf = elf_path
        self.frequency_hz = frequency_hz
        self._imu_fitted = imu
        cmd = [
            str(emulator_binary()),
            "--elf", str(elf_path),
            "--freq", str(frequency_hz),
            "--uart0", uart0,
            "--uart1", uart1,
            "--imu", "on" if imu else "off",
        ]  # fmt: skip
        self._proc = subprocess.Popen(
            cmd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1 << 16,
        )
        self._closed = False
        self._pending: list[str] = []
        self.cycle = 0
        hello = self._readline()
        if not hello.startswith("hello emass_emu "):
            raise EmulatorError(f"emulator did not start: {hello!r} {self._stderr_tail()}")
        fields = dict(f.split("=", 1) for f in hello.split()[3:] if "=" in f)
        self.uart_paths = {0: fields.get("uart0", "none"), 1: fields.get("uart1", "none")}
        self._expect_k(RunResult(cycle=0))

    # ------------------------------------------------------------ process plumbing

    def _stderr_tail(self) -> str:
        """The end of the emulator's error output, once it has exited (it says why)."""
        try:
            self._proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            return ""
        if self._proc.stderr is None:
            return ""
        return self._proc.stderr.read()[-500:].strip()

    def _readline(self) -> str:
        assert self._proc.stdout is not None
        line = self._proc.stdout.readline()
        if not line:
            raise EmulatorError(f"emulator exited (code {self._proc.poll()}): {self._stderr_tail()}")
        return line.rstrip("\n")

    def _send(self, line: str, *, flush: bool = False) -> None:
        """Queue a command line; ``flush`` sends everything queued in one write.

        Commands without a reply (pins, UART bytes, IMU values) wait for the next run or query, so that one
        lockstep step costs one write and one wake-up of the emulator, not one per command.
        """
        if self._closed:
            raise EmulatorError("emulated board is closed")
        self._pending.append(line)
        if not flush:
            return
        assert self._proc.stdin is not None
        data = "\n".join(self._pending) + "\n"
        self._pending.clear()
        try:
            self._proc.stdin.write(data)
            self._proc.stdin.flush()
        except BrokenPipeError as exc:
            raise EmulatorError(f"emulator exited: {self._stderr_tail()}") from exc

    def _expect_k(self, result: RunResult) -> RunResult:
        """Read event lines up to the closing ``k CYCLE`` into ``result``."""
        while True:
            line = self._readline()
            tag, _, rest = line.partition(" ")
            if tag == "k":
                result.cycle = self.cycle = int(rest)
                return result
            parts = rest.split()
            if tag == "p":
                result.port_changes.append(PortChange(parts[0], int(parts[1], 16), int(parts[2])))
            elif tag == "u":
                result.uart_bytes.append(UartByte(int(parts[0]), int(parts[1], 16), int(parts[2])))
            elif tag == "R":
                result.resets.append(int(parts[0]))
            elif tag == "t":
                result.i2c_starts.append((int(parts[0], 16), parts[1], int(parts[2], 16), int(parts[3])))
            elif tag == "x":
                result.stopped = parts[0]
            elif tag == "e":
                raise EmulatorError(f"emulator refused a command: {rest}")
            else:
                raise EmulatorError(f"unexpected line from the emulator: {line!r}")

    # ------------------------------------------------------------ commands

    def run_until(self, cycle: int) -> RunResult:
        """Run the AVR until its cycle counter reaches ``cycle`` (it may end a few cycles later)."""
        self._send(f"r {int(cycle)}", flush=True)
        return self._expect_k(RunResult(cycle=self.cycle))

    def set_pins(self, port: str, mask: int, value: int, cycle: int | None = None) -> None:
        """Drive the input pins ``mask`` of ``port`` to ``value`` from ``cycle`` on (default: now)."""
        if port not in _PORTS or len(port) != 1:
            raise ConfigError(f"no I/O port {port!r} on the ATmega2560 (ports {', '.join(_PORTS)})")
        if not (0 <= mask <= 0xFF and 0 <= value <= 0xFF):
            raise ConfigError(f"pin mask/value must be 0..0xFF, got {mask:#x}/{value:#x}")
        at = self.cycle if cycle is None else max(int(cycle), self.cycle)
        self._send(f"i {port} {mask:02x} {value:02x} {at}")

    def send_uart(self, uart: int, data: bytes, cycle: int | None = None) -> None:
        """Queue ``data`` for UART ``uart`` (pipe mode) from ``cycle`` on, paced at its baud rate."""
        if not data:
            return
        at = self.cycle if cycle is None else max(int(cycle), self.cycle)
        # one command per 2 KiB keeps the emulator's line buffer and schedule entries small
        for off in range(0, len(data), 2048):
            self._send(f"s {int(uart)} {data[off:off + 2048].hex()} {at}")

    def set_imu_raw(self, accel: tuple[int, int, int], temp: int, gyro: tuple[int, int, int]) -> None:
        """Set the MPU-6050 measurement registers (raw signed counts, as the sensor would report them)."""
        self._send("m " + " ".join(str(int(v)) for v in (*accel, temp, *gyro)))

    @property
    def imu_fitted(self) -> bool:
        return self._imu_fitted

    def set_imu_fitted(self, fitted: bool) -> None:
        """Fit or remove the IMU: when removed its address is NACKed, as on a bus with nothing at 0x68."""
        self._send("m on" if fitted else "m off")
        self._imu_fitted = fitted

    def watch(self, address: int) -> None:
        """Count cycles between successive executions of the instruction at flash byte ``address``."""
        self._send(f"w {address:x}")

    def profile_function(self, address: int) -> None:
        """Count cycles from each entry of the function at ``address`` to its return (ISRs included)."""
        self._send(f"f {address:x}")

    def stats(self) -> list[CycleStats]:
        """Statistics of every watch and profile, in the order they were added."""
        self._send("S", flush=True)
        stats: list[CycleStats] = []
        while True:
            line = self._readline()
            parts = line.split()
            if parts[0] == "k":
                self.cycle = int(parts[1])
                return stats
            if parts[0] in ("ws", "fs"):
                stats.append(
                    CycleStats(parts[0][0], int(parts[1], 16), *(int(p) for p in parts[2:6]))
                )
            elif parts[0] == "e":
                raise EmulatorError(f"emulator refused a command: {line[2:]}")

    def _mem_reply(self) -> bytes:
        line = self._readline()
        if line.startswith("e "):
            raise EmulatorError(f"emulator refused a command: {line[2:]}")
        if not line.startswith("mem "):
            raise EmulatorError(f"unexpected line from the emulator: {line!r}")
        return bytes.fromhex(line[4:])

    def read_memory(self, address: int, length: int) -> bytes:
        """``length`` raw bytes of the data space (SRAM, registers) from ``address`` (0x200.. is SRAM)."""
        self._send(f"M {address:x} {int(length)}", flush=True)
        return self._mem_reply()

    def read_io(self, address: int) -> int:
        """One I/O register (data address) read as the CPU reads it: timer counters are up to date."""
        self._send(f"I {address:x}", flush=True)
        return self._mem_reply()[0]

    def set_profiling(self, enabled: bool) -> None:
        """Start or stop counting the cycles spent at each flash address (see :meth:`hot_spots`)."""
        self._send("H on" if enabled else "H off")

    def hot_spots(self, count: int = 40) -> list[tuple[int, int]]:
        """The ``count`` flash byte addresses with the most cycles while profiling: (address, cycles)."""
        self._send(f"H {int(count)}", flush=True)
        spots: list[tuple[int, int]] = []
        while True:
            parts = self._readline().split()
            if parts[0] == "k":
                self.cycle = int(parts[1])
                return spots
            if parts[0] == "h":
                spots.append((int(parts[1], 16), int(parts[2])))
            elif parts[0] == "e":
                raise EmulatorError(f"emulator refused a command: {' '.join(parts[1:])}")

    def seconds(self, cycle: int | None = None) -> float:
        """AVR time in seconds at ``cycle`` (default: now)."""
        return (self.cycle if cycle is None else cycle) / self.frequency_hz

    def cycles(self, seconds: float) -> int:
        return round(seconds * self.frequency_hz)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._proc.stdin is not None:
                self._proc.stdin.write("q\n")
                self._proc.stdin.close()
        except (BrokenPipeError, ValueError):
            pass
        try:
            self._proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        for stream in (self._proc.stdout, self._proc.stderr):
            if stream is not None:
                stream.close()

    def __enter__(self) -> EmulatedBoard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # a forgotten board must not leave an emulator process behind
        if not getattr(self, "_closed", True):
            self.close()


def avr_tool(name: str) -> str:
    """Path of an AVR binutils program (avr-nm, avr-gcc); raises a clear error if absent."""
    path = shutil.which(name)
    if path is None:
        raise EmulatorNotAvailable(f"{name} not found: install the Debian packages gcc-avr and binutils-avr")
    return path


def function_ranges(elf: str | os.PathLike[str]) -> list[tuple[int, int, str]]:
    """(start, end, name) of every sized text symbol of an AVR ELF, sorted by start (for cycle profiles)."""
    out = subprocess.run(
        [avr_tool("avr-nm"), "--defined-only", "-C", "-S", str(elf)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    ranges = []
    for line in out.splitlines():
        parts = line.split(maxsplit=3)
        if len(parts) == 4 and parts[2] in "tTwW":
            start = int(parts[0], 16)
            ranges.append((start, start + int(parts[1], 16), parts[3]))
    return sorted(ranges)


def elf_symbols(elf: str | os.PathLike[str]) -> dict[str, int]:
    """Text symbols of an AVR ELF (name -> flash byte address), read with avr-nm."""
    out = subprocess.run(
        [avr_tool("avr-nm"), "--defined-only", "-C", str(elf)], capture_output=True, text=True, check=True
    ).stdout
    symbols: dict[str, int] = {}
    for line in out.splitlines():
        parts = line.split(maxsplit=2)
        if len(parts) == 3 and parts[1] in "tTwW":
            symbols.setdefault(parts[2], int(parts[0], 16))
    return symbols
