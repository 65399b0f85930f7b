"""The board emulator (emass_emu) on a small AVR test program: UARTs, pins, I2C, resets, cycle statistics."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import pytest
import serial
from emass.protocol.errors import ConfigError
from emass.sim_backend.emu.board import (
    EmulatedBoard,
    EmulatorError,
    EmulatorNotAvailable,
    elf_symbols,
)

MS = 16_000  # cycles per millisecond at 16 MHz
# simavr paces a UART byte at 11 bit times; Arduino's 115200 setting (U2X, UBRR 16) is 117647 baud
BYTE_CYCLES = 16_000_000 * 11 / 117_647


def test_boot_banner_reports_power_on_reset(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf) as board:
        res = board.run_until(2 * MS)
        assert [b.byte for b in res.uart_bytes] == [ord("B"), 0x01]  # MCUSR.PORF
        assert res.resets == []


def test_uart0_echo_is_paced_at_the_baud_rate(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf) as board:
        board.run_until(2 * MS)
        board.send_uart(0, b"hello", cycle=3 * MS)
        res = board.run_until(10 * MS)
        assert bytes(b.byte for b in res.uart_bytes) == b"hello"
        cycles = [b.cycle for b in res.uart_bytes]
        assert cycles[0] > 3 * MS
        gaps = [b - a for a, b in zip(cycles, cycles[1:], strict=False)]
        for gap in gaps:
            assert gap == pytest.approx(BYTE_CYCLES, rel=0.02)


def test_uart1_is_separate_from_uart0(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf, uart1="pipe") as board:
        board.run_until(2 * MS)
        board.send_uart(1, b"AB")
        res = board.run_until(6 * MS)
        assert [(b.uart, b.byte) for b in res.uart_bytes] == [(1, ord("B")), (1, ord("C"))]


def test_input_pins_reach_the_program_at_the_scheduled_cycle(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf) as board:
        board.run_until(1 * MS)
        board.set_pins("K", 0xFF, 0x5A, cycle=1 * MS + 1000)
        board.set_pins("K", 0x0F, 0x03, cycle=1 * MS + 2000)
        res = board.run_until(2 * MS)
        changes = [(c.port, c.value) for c in res.port_changes]
        assert changes == [("A", 0x5A), ("A", 0x53)]
        # the program copies PINK to PORTA in a loop of a few dozen cycles
        assert 0 <= res.port_changes[0].cycle - (1 * MS + 1000) < 100
        assert 0 <= res.port_changes[1].cycle - (1 * MS + 2000) < 100


def test_imu_answers_who_am_i_and_accelerometer(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf) as board:
        board.set_imu_raw((-1234, 200, 16000), 0, (1, 2, 3))
        board.run_until(2 * MS)
        board.send_uart(0, b"I")
        res = board.run_until(10 * MS)
        reply = bytes(b.byte for b in res.uart_bytes)
        assert reply[:2] == b"I\x00"  # status ok
        assert reply[2] == 0x68  # WHO_AM_I
        assert int.from_bytes(reply[3:5], "big", signed=True) == -1234
        assert reply[5] == 0x18  # SLA+W ACK as on silicon (simavr alone says 0x28)
        assert {(a, rw) for a, rw, _reg, _c in res.i2c_starts} == {(0x68, "w"), (0x68, "r")}


def test_absent_imu_is_nacked_and_does_not_hang(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf, imu=False) as board:
        board.run_until(2 * MS)
        board.send_uart(0, b"I")
        res = board.run_until(10 * MS)
        reply = bytes(b.byte for b in res.uart_bytes)
        assert reply[0:1] == b"I"
        assert reply[1] == 0x20  # SLA+W NACK as on silicon, not a bus timeout
        board.set_imu_fitted(True)
        board.send_uart(0, b"I")
        reply = bytes(b.byte for b in board.run_until(20 * MS).uart_bytes)
        assert reply[:3] == b"I\x00\x68"


def test_watchdog_reset_is_reported_and_the_program_restarts(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf) as board:
        board.set_pins("K", 0xFF, 0x0F)  # mirrored on port A: outputs high when the reset comes
        board.run_until(2 * MS)
        board.send_uart(0, b"W")
        res = board.run_until(40 * MS)
        assert len(res.resets) == 1
        # the reset drops every output at once (PORTx/DDRx cleared); the program then mirrors K again
        drops = [c for c in res.port_changes if c.port == "A" and c.value == 0]
        assert drops and drops[0].cycle == res.resets[0]
        assert 2 * MS + 15 * MS <= res.resets[0] < 2 * MS + 25 * MS  # WDTO_15MS after the command
        # after the reset the banner comes again, with MCUSR.WDRF (bit 3)
        assert [b.byte for b in res.uart_bytes][-2:] == [ord("B"), 0x08]


def _scripted_run(elf: Path) -> list[tuple]:
    with EmulatedBoard(elf, uart1="pipe") as board:
        for k in range(20):
            board.set_pins("K", 0xFF, (k * 37) & 0xFF, cycle=k * 777 + 5000)
            board.send_uart(k % 2, bytes([k + 48]), cycle=k * 3001 + 20000)
        events: list[tuple] = []
        for step in range(1, 40):
            res = board.run_until(step * 1600 * 3)
            events += [("p", c.port, c.value, c.cycle) for c in res.port_changes]
            events += [("u", b.uart, b.byte, b.cycle) for b in res.uart_bytes]
        return events


def test_scheduled_input_gives_cycle_identical_runs(echo_elf: Path) -> None:
    first, second = _scripted_run(echo_elf), _scripted_run(echo_elf)
    assert len(first) > 30
    assert first == second


def test_watch_counts_cycles_between_passes(echo_elf: Path) -> None:
    symbols = elf_symbols(echo_elf)
    with EmulatedBoard(echo_elf) as board:
        board.watch(symbols["loop_marker"])
        board.profile_function(symbols["loop_marker"])
        board.run_until(5 * MS)
        watch, profile = board.stats()
        assert watch.kind == "w" and profile.kind == "f"
        assert watch.count > 1000  # the loop runs every few dozen cycles
        assert 10 < watch.min_cycles <= watch.mean_cycles <= watch.max_cycles
        # call + ret of an empty function: ret is 5 cycles on a 3-byte-PC AVR
        assert profile.count >= watch.count
        assert 4 <= profile.min_cycles <= 10


def test_pty_link_carries_bytes_both_ways(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf, uart0="pty") as board:
        path = board.uart_paths[0]
        assert path.startswith("/dev/pts/")
        with serial.Serial(path, 115200, timeout=0) as port:
            board.run_until(2 * MS)
            port.write(b"xyz")
            got = b""
            deadline = time.monotonic() + 5
            cycle = 2 * MS
            while len(got) < 3 and time.monotonic() < deadline:
                cycle += MS
                board.run_until(cycle)
                got += port.read(64)
            assert got.endswith(b"xyz")


def test_tcp_link_carries_bytes_both_ways(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf, uart0="tcp:0") as board:
        host, port = board.uart_paths[0].split(":")
        assert host == "127.0.0.1"
        with socket.create_connection((host, int(port)), timeout=5) as sock:
            sock.setblocking(False)
            board.run_until(2 * MS)  # accepts the client (the banner went out before it connected)
            sock.sendall(b"tcp")
            got = b""
            deadline = time.monotonic() + 5
            cycle = 2 * MS
            while len(got) < 3 and time.monotonic() < deadline:
                cycle += MS
                board.run_until(cycle)
                try:
                    got += sock.recv(64)
                except BlockingIOError:
                    pass
            assert got.endswith(b"tcp")


def test_missing_elf_names_the_file(tmp_path: Path) -> None:
    with pytest.raises(EmulatorNotAvailable, match="nowhere.elf"):
        EmulatedBoard(tmp_path / "nowhere.elf")


def test_file_that_is_not_an_elf_is_refused(tmp_path: Path, emulator_built: Path) -> None:
    junk = tmp_path / "junk.elf"
    junk.write_bytes(os.urandom(256))
    with pytest.raises(EmulatorError, match="not a readable AVR ELF"):
        EmulatedBoard(junk)


def test_bad_arguments_are_named(echo_elf: Path) -> None:
    with pytest.raises(ConfigError, match="uart0"):
        EmulatedBoard(echo_elf, uart0="usb")
    with EmulatedBoard(echo_elf) as board:
        with pytest.raises(ConfigError, match="port 'I'"):
            board.set_pins("I", 1, 1)
        with pytest.raises(ConfigError, match="0..0xFF"):
            board.set_pins("A", 0x100, 0)
        board.send_uart(1, b"x")  # UART1 is not in pipe mode here: the emulator refuses
        with pytest.raises(EmulatorError, match="pipe mode"):
            board.run_until(1000)


def test_memory_and_io_reads(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf) as board:
        board.run_until(1 * MS)
        board.set_pins("K", 0xFF, 0xA5)
        board.run_until(2 * MS)
        assert board.read_io(0x106) == 0xA5  # PINK as the CPU reads it
        assert board.read_memory(0x22, 1) == b"\xa5"  # PORTA, mirrored by the program
        with pytest.raises(EmulatorError, match="inside the data space"):
            board.read_memory(0x21FF, 2)


def test_cycle_profile_finds_the_busy_function(echo_elf: Path) -> None:
    from emass.sim_backend.emu.board import function_ranges

    ranges = function_ranges(echo_elf)
    with EmulatedBoard(echo_elf) as board:
        board.set_profiling(True)
        board.run_until(5 * MS)
        spots = board.hot_spots(50)
    assert spots and sum(c for _a, c in spots) <= 5 * MS
    by_name: dict[str, int] = {}
    for addr, cycles in spots:
        for start, end, name in ranges:
            if start <= addr < end:
                by_name[name] = by_name.get(name, 0) + cycles
    # the test program spends its time in main's polling loop (loop_marker is a 5-cycle call)
    assert max(by_name, key=lambda n: by_name[n]) == "main"
    assert "loop_marker" in by_name


def test_injected_input_levels_survive_pull_up_writes(echo_elf: Path) -> None:
    with EmulatedBoard(echo_elf) as board:
        board.run_until(1 * MS)
        board.set_pins("K", 0xFF, 0x00)
        board.send_uart(0, b"P")  # the program writes PORTK = 0xFF (pull-ups) and answers 'P'
        res = board.run_until(5 * MS)
        assert bytes(b.byte for b in res.uart_bytes).endswith(b"P")
        assert board.read_io(0x106) == 0x00  # PINK still reads the driven level, not the pull-ups
        assert all(c.value == 0 for c in res.port_changes if c.port == "A")


def test_unix_socket_control_channel(echo_elf: Path, emulator_built: Path, tmp_path: Path) -> None:
    import subprocess

    sock_path = tmp_path / "emu.sock"
    proc = subprocess.Popen(
        [str(emulator_built), "--elf", str(echo_elf), "--control", f"unix:{sock_path}"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 5
        while not sock_path.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(sock_path))
            s.settimeout(5)
            s.sendall(b"r 32000\nq\n")
            data = b""
            while not data.endswith(b"\n") or b"\nk 32" not in data:
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
        lines = data.decode().splitlines()
        assert lines[0].startswith("hello emass_emu 1 ")
        assert "u 0 42 " in data.decode()  # the boot banner 'B'
        assert lines[-1].startswith("k 32")
    finally:
        proc.wait(timeout=5)
