"""The emu:// transport on the AVR test program (physics off): lockstep and wall clocks, URL errors."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from emass.protocol.clock import WALL_CLOCK, VirtualClock
from emass.protocol.errors import ConfigError, TransportClosed
from emass.sim_backend.emu.transport import EmuTransport, parse_emu_url


def _url(elf: Path, pinmap: Path, **extra: str) -> str:
    q = "&".join(f"{k}={v}" for k, v in {"elf": elf, "physics": 0, "pinmap": pinmap, **extra}.items())
    return f"emu://?{q}"


def test_virtual_clock_is_the_avr_clock_and_reads_return_when_bytes_arrive(
    echo_elf: Path, echo_pinmap: Path
) -> None:
    with EmuTransport(_url(echo_elf, echo_pinmap)) as link:
        assert isinstance(link.clock, VirtualClock)
        assert link.clock.monotonic() == 0.0
        got = link.read(timeout=1.0)
        while len(got) < 2:
            got += link.read(timeout=1.0)
        assert got == b"B\x01"
        # the read ended when the banner came out (~0.2 ms), not after the 1 s timeout
        assert link.clock.monotonic() < 0.01
        link.write(b"ping")
        echo = b""
        while len(echo) < 4:
            echo += link.read(timeout=0.1)
        assert echo == b"ping"
        t = link.clock.monotonic()
        link.clock.sleep(0.05)
        assert link.clock.monotonic() == pytest.approx(t + 0.05)
        assert link.board.cycle >= round((t + 0.05) * 16e6)
        assert link.read(timeout=0) == b""


def _session(elf: Path, pinmap: Path) -> list[tuple[float, bytes]]:
    log: list[tuple[float, bytes]] = []
    with EmuTransport(_url(elf, pinmap)) as link:
        for k in range(30):
            link.write(bytes([65 + k % 26]) * (k % 4 + 1))
            link.clock.sleep(0.0007 * (k % 5))
            data = link.read(timeout=0.002)
            log.append((link.clock.monotonic(), data))
    return log


def test_lockstep_sessions_are_identical(echo_elf: Path, echo_pinmap: Path) -> None:
    first = _session(echo_elf, echo_pinmap)
    assert sum(len(d) for _t, d in first) > 40
    assert first == _session(echo_elf, echo_pinmap)


def test_wall_clock_mode_runs_in_real_time(echo_elf: Path, echo_pinmap: Path) -> None:
    with EmuTransport(_url(echo_elf, echo_pinmap, clock="wall")) as link:
        assert link.clock is WALL_CLOCK
        t0 = time.monotonic()
        got = b""
        while len(got) < 2 and time.monotonic() - t0 < 5:
            got += link.read(timeout=0.5)
        assert got == b"B\x01"
        link.write(b"abc")
        echo = b""
        while len(echo) < 3 and time.monotonic() - t0 < 5:
            echo += link.read(timeout=0.5)
        assert echo == b"abc"
        time.sleep(0.2)
        emulated = link.cosim.time_s
        wall = time.monotonic() - t0
        # paced to the wall clock: never ahead of it by more than the pacing slack
        assert emulated <= wall + 0.05
    with pytest.raises(TransportClosed):
        link.read()


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("emu://?elf=x.elf&speed=2", "does not know option"),
        ("emu://?elf=x.elf&clock=fast", "clock='fast'"),
        ("emu://?elf=x.elf&imu=maybe", "imu='maybe'"),
        ("emu://?elf=x.elf&uart=2", "uart=2"),
        ("emu://?elf=x.elf&seed=abc", "not a number"),
        ("sim://?x=1", "not an emu:// URL"),
    ],
)
def test_bad_urls_name_the_option(url: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_emu_url(url)


def test_missing_firmware_is_reported(tmp_path: Path, echo_pinmap: Path, emulator_built: Path) -> None:
    with pytest.raises(ConfigError, match="firmware ELF not found"):
        EmuTransport(_url(tmp_path / "none.elf", echo_pinmap))


def test_open_transport_finds_the_emu_scheme(echo_elf: Path, echo_pinmap: Path) -> None:
    from emass.protocol.transport import open_transport

    with open_transport(_url(echo_elf, echo_pinmap)) as link:
        assert isinstance(link, EmuTransport)
        assert link.read(timeout=1.0).startswith(b"B")


def test_serve_on_a_pty_for_any_serial_program(echo_elf: Path, echo_pinmap: Path) -> None:
    import subprocess
    import sys

    import serial

    proc = subprocess.Popen(
        [sys.executable, "-m", "emass.sim_backend.emu", "serve", "--elf", str(echo_elf), "--pinmap",
         str(echo_pinmap), "--no-physics", "--pty", "--duration", "20"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/"), proc.stderr.read() if proc.stderr else path
        with serial.Serial(path, 115200, timeout=0.2) as port:
            port.write(b"serve")
            got = b""
            deadline = time.monotonic() + 10
            while not got.endswith(b"serve") and time.monotonic() < deadline:
                got += port.read(64)
            assert got.endswith(b"serve")
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert proc.returncode == 0
    assert proc.stderr is not None and "stopped at" in proc.stderr.read()


def test_bad_configuration_leaves_no_emulator_behind(
    echo_elf: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import json

    from emass.sim_backend.emu import transport as emu_transport
    from emass.sim_backend.emu.board import EmulatedBoard

    started: list[EmulatedBoard] = []

    class Recorded(EmulatedBoard):
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)  # type: ignore[arg-type]
            started.append(self)

    monkeypatch.setattr(emu_transport, "EmulatedBoard", Recorded)
    pinmap = tmp_path / "map.json"
    pinmap.write_text(json.dumps({"coils": ["PA0"], "gates": ["PK0"]}))  # 1 gate; the plant has 32
    with pytest.raises(ConfigError, match="gates but the pin map"):
        EmuTransport(f"emu://?elf={echo_elf}&pinmap={pinmap}")
    assert len(started) == 1
    assert started[0]._proc.poll() is not None  # the emulator process has exited
