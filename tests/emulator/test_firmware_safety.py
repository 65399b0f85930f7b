"""Safety and determinism of the real firmware binary in the emulator, with the physics in lockstep.

Skipped (with the reason) until firmware_arduino/build/emass_fw.elf and its pin map exist.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from emass.protocol.messages import (
    Arm,
    DeviceHeartbeat,
    Fault,
    FaultCode,
    Hello,
    HelloReply,
    SetCoil,
)
from emass.sim_backend.emu.host import ProtocolHost, frames_with_cycles
from emass.sim_backend.emu.transport import EmuTransport

F = 16_000_000
BYTE_CYCLES = F * 11 / 117_647  # simavr's pace of one received byte at Arduino's 115200 setting
LOOP_BUDGET_CYCLES = 4000  # the main loop's worst case (250 us)
WATCHDOG_S = 0.5  # SPEC §3.4 default


def _open(firmware: tuple[Path, Path], **extra: str) -> EmuTransport:
    elf, pinmap = firmware
    query = "&".join([f"elf={elf}", f"pinmap={pinmap}", *(f"{k}={v}" for k, v in extra.items())])
    return EmuTransport(f"emu://?{query}")


def _armed_with_coil_on(host: ProtocolHost, coil: int) -> None:
    host.run_for(0.05)  # boot
    assert host.command(Hello()).acked
    assert host.command(Arm()).acked
    assert host.command(SetCoil(coil=coil, current_ma=3000, max_on_ms=0)).acked
    host.run_for(0.02)
    assert host.link.cosim.coil_signs[coil] != 0, "SET_COIL was ACKed but the coil pin did not go on"


def test_hello_reply_describes_the_mega(firmware: tuple[Path, Path]) -> None:
    with _open(firmware) as link:
        host = ProtocolHost(link)
        host.run_for(0.05)
        assert host.command(Hello()).acked
        host.run_for(0.02)
        replies = host.messages(HelloReply)
        assert replies, "no HELLO_REPLY after the ACK"
        reply = replies[-1][1]
        assert reply.protocol == 1
        assert reply.board == 1  # the emulator runs the flashed binary: it says Mega 2560 (SPEC §3.2)
        assert (reply.coil_count, reply.gate_count) == (32, 32)


def test_heartbeat_stop_switches_every_coil_off_within_watchdog_plus_one_loop(
    firmware: tuple[Path, Path],
) -> None:
    # 1 ms lockstep steps: the coil pins' switching cycles are exact whatever the step (port-change events)
    with _open(firmware, step_us="1000") as link:
        host = ProtocolHost(link)
        _armed_with_coil_on(host, coil=5)
        link.cosim.keep_uart_log = True
        host.heartbeats = False
        # the last host frame (a heartbeat or the SET_COIL) is fully received one byte time per byte after it
        # entered the receiver (simavr paces received bytes; nothing else is queued on the link then)
        last_frame = host.last_sent_cycle + host.last_sent_bytes * BYTE_CYCLES
        host.run_for(WATCHDOG_S + 0.3)
        cosim = link.cosim
        assert cosim.coils_on == 0
        off = [e for e in cosim.coil_events if e.coil == 5 and e.sign == 0]
        assert off, "coil 5 never went off"
        delay_cycles = off[-1].cycle - last_frame
        assert delay_cycles <= WATCHDOG_S * F + LOOP_BUDGET_CYCLES
        assert delay_cycles >= WATCHDOG_S * F - BYTE_CYCLES  # and not early
        faults = [m.code for _t, m in host.messages(Fault)]
        assert FaultCode.WATCHDOG in faults
        # SPEC §3.6: every coil is off before the FAULT frame is sent - on the pins, before its first byte
        fault_cycle = next(
            c for c, f in frames_with_cycles(cosim.uart_log)
            if isinstance(f.message, Fault) and f.message.code == FaultCode.WATCHDOG
        )  # fmt: skip
        assert off[-1].cycle < fault_cycle
        assert cosim.resets == []


def test_random_flood_on_uart0_neither_resets_nor_leaves_a_coil_on(firmware: tuple[Path, Path]) -> None:
    rng = np.random.default_rng(6)
    # no physics: this is about the firmware's input path, and 10 s of plant would only cost time
    with _open(firmware, step_us="1000", physics="0") as link:
        host = ProtocolHost(link)
        _armed_with_coil_on(host, coil=9)
        host.heartbeats = False
        flood_start = link.board.cycle
        # 10 s of AVR time at full rate: ~1050 bytes per 0.1 s reach the receiver, so 1100 keeps it busy
        for _ in range(100):
            link.write(rng.integers(0, 256, 1100, dtype=np.uint8).tobytes())
            host.run_for(0.1, step_s=0.1)
        cosim = link.cosim
        assert cosim.resets == [], f"the MCU reset at cycles {cosim.resets}"
        assert cosim.stopped is None
        assert cosim.coils_on == 0
        on_after = [e for e in cosim.coil_events if e.sign != 0 and e.cycle > flood_start]
        assert on_after == [], f"coils switched on during the flood: {on_after[:5]}"
        off = [e for e in cosim.coil_events if e.coil == 9 and e.sign == 0]
        assert off and off[-1].cycle - flood_start <= WATCHDOG_S * F + LOOP_BUDGET_CYCLES
        # still alive and counting the garbage it dropped
        host.run_for(0.5)  # let the queued rest of the flood drain
        host.heartbeats = True
        # the flood ended mid-frame: the retransmission starts with a 0x00 (SPEC §2)
        assert host.command(Hello(), retries=2).acked
        host.run_for(0.3)
        beats = host.messages(DeviceHeartbeat)
        assert beats and beats[-1][1].rx_errors > 0
        assert FaultCode.RESET not in [m.code for _t, m in host.messages(Fault)][1:]


def _scripted_session(firmware: tuple[Path, Path]) -> tuple[list, list]:
    with _open(firmware, seed="3", step_us="500") as link:
        host = ProtocolHost(link)
        host.run_for(0.05)
        host.command(Hello())
        host.command(Arm())
        host.command(SetCoil(coil=8, current_ma=2000, max_on_ms=300))
        host.run_for(0.6)
        return [(t, f.raw) for t, f in host.log], list(link.cosim.coil_events)


def test_two_runs_give_identical_logs(firmware: tuple[Path, Path]) -> None:
    first = _scripted_session(firmware)
    assert len(first[0]) >= 4 and first[1]
    assert first == _scripted_session(firmware)


@pytest.mark.slow
def test_long_flood_on_uart1_too(firmware: tuple[Path, Path]) -> None:
    rng = np.random.default_rng(7)
    with _open(firmware, step_us="1000", uart="1", physics="0") as link:
        host = ProtocolHost(link)
        host.run_for(0.05)
        for _ in range(100):
            link.write(rng.integers(0, 256, 1100, dtype=np.uint8).tobytes())
            host.run_for(0.1, step_s=0.1)
        assert link.cosim.resets == []
        assert link.cosim.coils_on == 0
