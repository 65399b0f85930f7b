"""Cycle measurements of the real firmware binary in the emulator, all in emulated AVR cycles.

``measure()`` returns the figures ``bench_firmware.py`` writes into ``build/bench/firmware.json``; run this
file directly to print them and write them alone (``--out``). Definitions:

* ``loop_cycles_max`` / ``loop_cycles_mean``: cycles between successive passes of the main loop (every
  interrupt that falls inside a pass included), while scenario 1 runs on the physics with eq. 13
  (``*_improved``: with the improved law, the device's default), host frames arrive
  (heartbeats at 10 Hz, GET_PARAM(all) every 50 ms, which also keeps the transmit buffer busy) and the IMU
  is read. A pass is marked by the loop's ``wdr`` (the main loop is the only place that pets the hardware
  watchdog, emass_fw.ino); the ``wdr`` in ``main`` executed most often is the loop's.
* ``decode_cycles_per_byte``: cycles spent in ``Device::on_byte`` (the frame decoder, and the handling of
  each completed HEARTBEAT) per received byte of a back-to-back stream of valid HEARTBEAT frames; the main
  loop's read of the UART buffer, inlined, is not included. Interrupts inside those calls are included.
* ``gate_timestamp_error_us_max``: largest |GATE_EVENT.device_time_us - device time of the pin edge| over 64
  edges at pseudo-random sub-sample phases. The device clock is read from the firmware's time base (Timer 5
  and its overflow count) to relate device microseconds to cycles exactly.
* ``gate_to_event_us_max``: from the pin edge to the first byte of the frame carrying its GATE_EVENT on
  UART0 at 115200 baud (debounce included).

Targets: ``TARGETS`` below (loop < 4000 cycles, timestamp error <= 20 us, edge to frame <= 3 ms);
tests/emulator/test_firmware_cycles.py asserts ``TARGETS_GATED`` (the timing targets, and regression
ceilings for the loop, whose target is not met with a margin yet).
"""

from __future__ import annotations

import argparse
import bisect
import re
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from _targets import check, clear, describe, write_json
from emass.protocol.errors import ConfigError
from emass.protocol.frames import encode_message
from emass.protocol.messages import (
    GET_PARAM_ALL,
    Arm,
    ControlLaw,
    GateEvent,
    GetParam,
    Hello,
    HostHeartbeat,
    RunScenario,
    Scenario,
)
from emass.sim_backend.emu.board import (
    AVR_FREQUENCY_HZ,
    REPO_ROOT,
    EmulatedBoard,
    UartByte,
    avr_tool,
    elf_symbols,
    function_ranges,
)
from emass.sim_backend.emu.host import ProtocolHost, frames_with_cycles
from emass.sim_backend.emu.pinmap import DEFAULT_PINMAP, PinMap
from emass.sim_backend.emu.transport import DEFAULT_ELF, EmuTransport

F = AVR_FREQUENCY_HZ
TCNT5 = 0x124  # data address of TCNT5L (TCNT5H follows): the firmware's free-running 2 MHz time base
_STAMP = "gate_timestamp_error_us_max"
TARGETS = {
    "loop_cycles_max": ("<", 4000),
    "loop_cycles_max_improved": ("<", 4000),
    "gate_timestamp_error_us_max": ("<=", 20.0),
    "gate_to_event_us_max": ("<=", 3000.0),
}
"""What make bench-firmware checks. The loop budget is not met with a margin: the worst pass (the
estimator's motion-model prediction) measures 3,860-4,060 cycles under eq. 13 and 4,050-4,140 under the
improved law, depending on the build (the commit hash in HELLO_REPLY moves every later UART byte)."""
TARGETS_GATED = {
    "loop_cycles_max": ("<", 4200),
    "loop_cycles_max_improved": ("<", 4300),
    "gate_timestamp_error_us_max": TARGETS["gate_timestamp_error_us_max"],
    "gate_to_event_us_max": TARGETS["gate_to_event_us_max"],
}
"""What tests/emulator/test_firmware_cycles.py asserts in make test: the timing targets, and for the loop a
regression ceiling above today's spread (the 4,000-cycle target itself is the benchmark's, not yet met)."""


def _wdr_addresses_in_main(elf: Path) -> list[int]:
    """Flash byte addresses of the ``wdr`` instructions inside ``main``."""
    dump = subprocess.run(
        [avr_tool("avr-objdump"), "-d", str(elf)], capture_output=True, text=True, check=True
    )
    found, in_main = [], False
    for line in dump.stdout.splitlines():
        head = re.match(r"^[0-9a-f]+ <(.+)>:$", line)
        if head:
            in_main = head.group(1) == "main"
        elif in_main and re.search(r"\twdr\b", line):
            found.append(int(line.split(":")[0].strip(), 16))
    return found


def _data_symbol(elf: Path, pattern: str) -> int | None:
    """SRAM address of the first data/bss symbol matching ``pattern`` (the ELF's 0x800000 offset removed)."""
    out = subprocess.run([avr_tool("avr-nm"), str(elf)], capture_output=True, text=True, check=True).stdout
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[1] in "bBdD" and re.search(pattern, parts[2]):
            return int(parts[0], 16) - 0x800000
    return None


def _hot_functions(elf: Path, spots: list[tuple[int, int]], top: int = 8) -> list[tuple[str, float]]:
    ranges = function_ranges(elf)
    starts = [r[0] for r in ranges]
    by_name: Counter[str] = Counter()
    for addr, cycles in spots:
        i = bisect.bisect_right(starts, addr) - 1
        name = ranges[i][2] if i >= 0 and addr < ranges[i][1] else f"0x{addr:x}"
        by_name[name.split("(")[0]] += cycles
    total = sum(by_name.values()) or 1
    return [(name, round(100.0 * c / total, 1)) for name, c in by_name.most_common(top)]


# ---------------------------------------------------------------- the main loop under load


def measure_loop(elf: Path, pinmap: Path, seconds_s: float = 2.0,
                 law: int = ControlLaw.EQ13) -> dict[str, Any]:
    marks = _wdr_addresses_in_main(elf)
    if not marks:
        raise ConfigError(f"{elf}: no wdr instruction in main, so no main-loop marker to watch")
    url = f"emu://?elf={elf}&pinmap={pinmap}&step_us=500&seed=1"
    with EmuTransport(url) as link:
        host = ProtocolHost(link)
        host.run_for(0.05)
        host.command(Hello(), retries=2)
        host.command(Arm(), retries=2)
        for addr in marks:
            link.board.watch(addr)
        link.board.set_profiling(True)
        host.command(RunScenario(scenario=Scenario.MOTOR_I, law=law), retries=2)
        end = link.clock.monotonic() + seconds_s
        while link.clock.monotonic() < end:
            host.send(GetParam(param=GET_PARAM_ALL))
            host.run_for(0.05)
        stats = link.board.stats()
        hot = _hot_functions(elf, link.board.hot_spots(2000))
        # cross-check: the firmware's own worst loop body, in Timer 5 ticks of 8 cycles (emass_fw.ino)
        own = _data_symbol(elf, r"^emass_loop_ticks_max$")
        own_cycles = int.from_bytes(link.board.read_memory(own, 2), "little") * 8 if own is not None else None
    loop = max(stats, key=lambda s: s.count)
    return {
        "loop_cycles_max": loop.max_cycles,
        "loop_cycles_mean": round(loop.mean_cycles, 1),
        "loop_passes": loop.count,
        "loop_marker": f"wdr at 0x{loop.address:x} in main",
        "firmware_own_loop_body_cycles_max": own_cycles,
        "loop_profile_top_pct": hot,
    }


# ---------------------------------------------------------------- frame decoding cost


def measure_decode(elf: Path) -> dict[str, Any]:
    # the compiler may split on_byte (a ".part" clone called for every byte): profile every copy
    entries = [a for name, a in elf_symbols(elf).items() if name.startswith("emass::fw::Device::on_byte(")]
    if not entries:
        return {"decode_cycles_per_byte": None, "decode_note": "no Device::on_byte symbol in the ELF"}
    frames = b"".join(encode_message(HostHeartbeat(host_time_ms=k), k) for k in range(400))
    with EmulatedBoard(elf) as board:
        board.run_until(F // 20)  # boot
        for address in entries:
            board.profile_function(address)
        board.send_uart(0, frames)
        # 4800 bytes at ~10.7 kB/s arrive within 0.45 s
        board.run_until(board.cycle + int(0.6 * F))
        stats = board.stats()
    calls = sum(s.count for s in stats)
    if calls != len(frames):
        # on_byte inlined into its caller for some bytes: a figure over the others would be too low
        return {"decode_cycles_per_byte": None,
                "decode_note": f"Device::on_byte ran {calls} times for {len(frames)} received bytes"}
    return {
        "decode_cycles_per_byte": round(sum(s.sum_cycles for s in stats) / len(frames), 1),
        "decode_bytes": len(frames),
        "decode_call_cycles_max": max(s.max_cycles for s in stats),
    }


# ---------------------------------------------------------------- gate timing


def _device_time_offset_us(board: EmulatedBoard, elf: Path) -> float:
    """(cycle / 16) - device_time_us at this instant, from Timer 5 (2 MHz) and its overflow count."""
    hi_addr = _data_symbol(elf, r"g_time_hi_us")
    ticks = board.read_io(TCNT5) | (board.read_io(TCNT5 + 1) << 8)
    now_cycle_us = board.cycle / (F / 1e6)
    if hi_addr is not None:
        hi = int.from_bytes(board.read_memory(hi_addr, 4), "little")
        return now_cycle_us - (hi + ticks / 2)
    raise ConfigError(f"{elf}: no g_time_hi_us symbol: cannot relate device time to cycles")


def measure_gates(elf: Path, pinmap_path: Path, edges: int = 64) -> dict[str, Any]:
    pinmap = PinMap.load(pinmap_path)
    rng = np.random.default_rng(64)
    active = pinmap.gate_blocked_level
    with EmulatedBoard(elf) as board:
        # all gates clear, then boot
        for port, mask in pinmap.gate_masks().items():
            board.set_pins(port, mask, (0 if active else 0xFF) & mask, 0)
        board.run_until(F // 20)
        board.send_uart(0, encode_message(Hello(), 0))
        board.run_until(F // 10)
        offset_us = _device_time_offset_us(board, elf)
        schedule: list[tuple[int, int, bool]] = []
        t0 = board.cycle + F // 100
        for k in range(edges // 2):
            gate = (k * 5) % pinmap.gate_count
            on = t0 + k * 7 * F // 1000 + int(rng.integers(0, 320))  # 320 cycles = the 20 us sampling period
            off = on + 3 * F // 1000 + int(rng.integers(0, 320))
            for cycle, blocked in ((on, True), (off, False)):
                pin = pinmap.gates[gate]
                level = active if blocked else 1 - active
                board.set_pins(pin.port, 1 << pin.bit, level << pin.bit, cycle)
                schedule.append((cycle, gate, blocked))
        log: list[UartByte] = []
        end = t0 + (edges // 2 + 2) * 7 * F // 1000
        while board.cycle < end:
            res = board.run_until(board.cycle + F // 100)
            log += [b for b in res.uart_bytes if b.uart == 0]
    pending = {(gate, blocked): [] for _c, gate, blocked in schedule}
    for cycle, gate, blocked in schedule:
        pending[(gate, blocked)].append(cycle)
    stamp_err, to_event = [], []
    for first_cycle, frame in frames_with_cycles(log):
        msg = frame.message
        if not isinstance(msg, GateEvent):
            continue
        queue = pending.get((msg.gate, bool(msg.blocked)))
        if not queue:
            continue
        edge = queue.pop(0)
        truth_us = edge / (F / 1e6) - offset_us
        stamp_err.append(abs(msg.device_time_us - truth_us))
        to_event.append((first_cycle - edge) / (F / 1e6))
    if len(stamp_err) < edges:
        # a figure over some of the edges would hide the lost ones: report none, and say why
        return {
            "gate_timestamp_error_us_max": None,
            "gate_to_event_us_max": None,
            "gate_edges": edges,
            "gate_note": f"only {len(stamp_err)} of {edges} pin edges came back as GATE_EVENT",
        }
    return {
        "gate_timestamp_error_us_max": round(max(stamp_err), 2),
        "gate_timestamp_error_us_median": round(float(np.median(stamp_err)), 2),
        "gate_timestamp_errors_over_target": sum(e > TARGETS[_STAMP][1] for e in stamp_err),
        "gate_to_event_us_max": round(max(to_event), 1),
        "gate_edges": edges,
    }


# ---------------------------------------------------------------- host speed (wall clock, machine-dependent)


def measure_speed(elf: Path, pinmap: Path) -> dict[str, Any]:
    """How fast this machine runs the firmware: free-running emulation, and lockstep with the physics."""
    import time

    out: dict[str, Any] = {}
    with EmulatedBoard(elf) as board:
        t = time.perf_counter()
        board.run_until(2 * F)
        out["free_run_avr_mhz"] = round(2 * F / (time.perf_counter() - t) / 1e6, 1)
    for step_us in (100, 200, 1000):
        with EmuTransport(f"emu://?elf={elf}&pinmap={pinmap}&step_us={step_us}") as link:
            t = time.perf_counter()
            link.clock.sleep(1.0)
            out[f"lockstep_wall_s_per_avr_s_step_{step_us}us"] = round(time.perf_counter() - t, 2)
    return out


# ---------------------------------------------------------------- all of it


def measure(elf: Path | None = None, pinmap: Path | None = None) -> dict[str, Any]:
    """Every cycle figure (the five named ones at top level, the rest in ``emulator_details``)."""
    elf = Path(elf or DEFAULT_ELF)
    pinmap = Path(pinmap or DEFAULT_PINMAP)
    for path, what in ((elf, "firmware ELF (make firmware)"), (pinmap, "firmware pin map")):
        if not path.exists():
            raise ConfigError(f"{what} not found: {path}")
    loop = measure_loop(elf, pinmap)
    improved = measure_loop(elf, pinmap, law=ControlLaw.IMPROVED)
    decode = measure_decode(elf)
    gates = measure_gates(elf, pinmap)
    figures = {
        "loop_cycles_max": loop.pop("loop_cycles_max"),
        "loop_cycles_mean": loop.pop("loop_cycles_mean"),
        "loop_cycles_max_improved": improved["loop_cycles_max"],
        "loop_cycles_mean_improved": improved["loop_cycles_mean"],
        "decode_cycles_per_byte": decode.pop("decode_cycles_per_byte"),
        "gate_timestamp_error_us_max": gates.pop("gate_timestamp_error_us_max"),
        "gate_to_event_us_max": gates.pop("gate_to_event_us_max"),
    }
    figures["emulator_details"] = {
        **loop,
        **decode,
        **gates,
        "targets": describe(TARGETS),
        "elf": str(elf.relative_to(REPO_ROOT) if elf.is_relative_to(REPO_ROOT) else elf),
        "emulator": "simavr 1.6 (firmware_arduino/emulator/emass_emu), atmega2560 at 16 MHz",
    }
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--elf", type=Path, default=None, help=f"firmware ELF (default {DEFAULT_ELF})")
    parser.add_argument("--pinmap", type=Path, default=None, help=f"pin map (default {DEFAULT_PINMAP})")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    parser.add_argument("--speed", action="store_true", help="also time this machine (wall clock)")
    args = parser.parse_args(argv)
    if args.out:
        clear(args.out)
    try:
        figures = measure(args.elf, args.pinmap)
        if args.speed:
            elf, pinmap = Path(args.elf or DEFAULT_ELF), Path(args.pinmap or DEFAULT_PINMAP)
            figures["host_speed"] = measure_speed(elf, pinmap)
    except ConfigError as exc:
        print(f"firmware_cycles: {exc}", file=sys.stderr)
        return 2
    for key, value in figures.items():
        if key not in ("emulator_details", "host_speed"):
            print(f"{key:32s} {value}")
    for key, value in figures["emulator_details"].items():
        print(f"  {key:30s} {value}")
    for key, value in figures.get("host_speed", {}).items():
        print(f"  {key:30s} {value}")
    if args.out:
        write_json(args.out, figures)
    return check(figures, TARGETS)


if __name__ == "__main__":
    sys.exit(main())
