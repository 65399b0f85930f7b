"""Pieces of the cycle measurements (tests/benchmarks/firmware_cycles.py) on the AVR test program, and the
whole measurement on the real firmware against firmware_cycles.TARGETS_GATED: the gate timing targets, and
regression ceilings for the main loop (make bench-firmware checks the 4,000-cycle target itself)."""

from __future__ import annotations

import io
from pathlib import Path

import _targets
import firmware_cycles as fc
from emass.protocol.frames import encode_message
from emass.protocol.messages import Ack, MsgType
from emass.sim_backend.emu.board import EmulatedBoard, UartByte
from emass.sim_backend.emu.host import frames_with_cycles, split_wire


def test_frames_are_split_at_delimiters_with_their_first_byte_cycle() -> None:
    stream = [(0, 5), (3, 10), (1, 11), (0, 12), (0, 13), (7, 20), (0, 21), (9, 30)]
    log = [UartByte(0, b, c) for b, c in stream]
    assert split_wire(log) == [(10, b"\x03\x01\x00"), (20, b"\x07\x00")]


def test_frames_with_cycles_decodes_and_skips_garbage() -> None:
    wire = encode_message(Ack(acked_seq=7, acked_type=MsgType.HELLO), 3)
    log = [UartByte(0, b, 100 + k) for k, b in enumerate(b"\x05junk\x00" + wire)]
    ((cycle, frame),) = frames_with_cycles(log)
    assert cycle == 106 and frame.message == Ack(acked_seq=7, acked_type=MsgType.HELLO)


def test_the_loop_marker_is_found_and_counts_loop_passes(echo_elf: Path) -> None:
    # the test program calls wdt_disable() (a wdr) once in main before its loop; 'W' enables the watchdog
    marks = fc._wdr_addresses_in_main(echo_elf)
    assert marks
    with EmulatedBoard(echo_elf) as board:
        for addr in marks:
            board.watch(addr)
        board.run_until(2_000_000)
        stats = board.stats()
    assert [s.address for s in stats] == marks


def test_the_firmware_meets_its_cycle_and_timing_budgets(firmware: tuple[Path, Path]) -> None:
    figures = fc.measure(*firmware)
    for key in ("loop_cycles_max", "loop_cycles_mean", "decode_cycles_per_byte"):
        assert figures[key] is not None and figures[key] > 0, (key, figures["emulator_details"])
    assert figures["loop_cycles_mean"] <= figures["loop_cycles_max"]
    report = io.StringIO()
    assert _targets.check(figures, fc.TARGETS_GATED, report) == 0, report.getvalue()
