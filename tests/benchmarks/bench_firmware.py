#!/usr/bin/env python3
"""Size and cycle figures of the coil-driver firmware for the ATmega2560.

    .venv/bin/python tests/benchmarks/bench_firmware.py --out build/bench/firmware.json  # make bench-firmware

* ``flash_bytes`` / ``ram_bytes``: from ``avr-size -A`` of firmware_arduino/build/emass_fw.elf (built here
  with ``make -C firmware_arduino all``): flash = .text + .data, static RAM = .data + .bss + .noinit, against
  the 253,952 bytes of flash below the 8 KiB bootloader and the 8,192 bytes of SRAM.
* ``gate_isr_cycles``: cycles of one pass of the 50 kHz gate-sampling interrupt when no gate changed (the
  common case), counted from the disassembly of its vector (interrupt response and vector jump included),
  and the CPU share that costs (``gate_isr_cpu_pct``).
* The emulator's cycle figures (``loop_cycles_max``, ``loop_cycles_mean``, ``decode_cycles_per_byte``,
  ``gate_timestamp_error_us_max``, ``gate_to_event_us_max``) come from ``firmware_cycles.measure()`` next
  to this file; ``--no-emulator`` skips them (and their targets).
* The coil record's worst link use at 115200 and 9600 baud (bytes/s, % of the link) and its dropped
  changes under the improved law come from ``coil_record_figures.measure()`` (emulator too).

The output file is written fresh: a figure this run could not measure is null (with a note), never left
from an earlier run. The exit status is non-zero if a target (``TARGETS``) is missed or not measured.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import coil_record_figures
import firmware_cycles
from _targets import check, clear, describe, write_json

ROOT = Path(__file__).resolve().parents[2]
FW = ROOT / "firmware_arduino"
ELF = FW / "build" / "emass_fw.elf"
FLASH_USABLE_BYTES = 262144 - 8192
RAM_BYTES = 8192
F_CPU_HZ = 16_000_000
GATE_SAMPLE_HZ = 50_000
GATE_ISR_VECTOR = "__vector_13"  # TIMER2_COMPA on the ATmega2560

# AVR instruction cycles on the ATmega2560 (3-byte PC) for what the gate ISR uses; branches: not taken / taken
CYCLES = {"push": 2, "pop": 2, "in": 1, "out": 1, "lds": 2, "sts": 2, "cp": 1, "mov": 1, "inc": 1, "andi": 1,
          "clr": 1, "lsl": 1, "subi": 1, "sbci": 1, "st": 2, "rjmp": 2, "reti": 5}
INTERRUPT_RESPONSE = 5 + 3  # PC push and jump into the vector table (5), the table's jmp (3)
SIZE_TARGETS = {"flash_pct": ("<=", 50.0), "ram_pct": ("<=", 50.0)}  # firmware_arduino/Makefile size-check
# the coil record (SPEC 3.2.1): every output change of the four malfunctions reaches the host, at both rates
RECORD_TARGETS = {f"coil_record_dropped_changes_{b}": ("<=", 0) for b in coil_record_figures.BAUDS}
TARGETS = {**SIZE_TARGETS, **firmware_cycles.TARGETS, **RECORD_TARGETS}
EMULATOR_FIGURES = ("loop_cycles_max", "loop_cycles_mean", "decode_cycles_per_byte",
                    "gate_timestamp_error_us_max", "gate_to_event_us_max")


def build() -> None:
    subprocess.run(["make", "-s", "-C", str(FW), "all"], check=True, stdout=subprocess.DEVNULL)


def sizes(elf: Path) -> dict[str, Any]:
    out = subprocess.run(["avr-size", "-A", str(elf)], capture_output=True, text=True, check=True).stdout
    rows = (line.split() for line in out.splitlines())
    sec = {p[0]: int(p[1]) for p in rows if len(p) >= 2 and p[1].isdigit()}
    flash = sec.get(".text", 0) + sec.get(".data", 0)
    ram = sec.get(".data", 0) + sec.get(".bss", 0) + sec.get(".noinit", 0)
    return {
        "flash_bytes": flash,
        "ram_bytes": ram,
        "flash_usable_bytes": FLASH_USABLE_BYTES,
        "ram_total_bytes": RAM_BYTES,
        "flash_pct": round(100.0 * flash / FLASH_USABLE_BYTES, 2),
        "ram_pct": round(100.0 * ram / RAM_BYTES, 2),
    }


def gate_isr_cycles(elf: Path) -> int:
    """Cycles of the no-change path: entry to the last port compare's taken ``breq``, its target to reti."""
    dis = subprocess.run(["avr-objdump", "-d", str(elf)], capture_output=True, text=True, check=True).stdout
    m = re.search(rf"<{GATE_ISR_VECTOR}>:\n(.*?)\n\n", dis, re.S)
    if not m:
        raise SystemExit(f"bench_firmware: no {GATE_ISR_VECTOR} in {elf}")
    insns = []
    for line in m.group(1).splitlines():
        f = re.match(r"\s*([0-9a-f]+):\s+(?:[0-9a-f]{2} )+\s*(\w+)\s*(.*)", line)
        if f:
            insns.append((int(f.group(1), 16), f.group(2), f.group(3)))
    total = INTERRUPT_RESPONSE
    i = 0
    while i < len(insns):
        addr, op, arg = insns[i]
        if op == "breq":  # the fourth port matched: jump to the epilogue
            total += 2
            target = int(re.search(r";\s*0x([0-9a-f]+)", arg).group(1), 16)
            i = next(k for k, ins in enumerate(insns) if ins[0] == target)
            continue
        if op in ("brne",):
            total += 1  # not taken: the port matched
        elif op == "reti":
            return total + CYCLES["reti"]
        else:
            if op not in CYCLES:
                raise SystemExit(f"bench_firmware: no cycle count for {op!r} in {GATE_ISR_VECTOR}")
            total += CYCLES[op]
        i += 1
    raise SystemExit(f"bench_firmware: no reti found in {GATE_ISR_VECTOR}")


def emulator_figures(elf: Path) -> dict[str, Any]:
    try:
        return firmware_cycles.measure(elf)
    except Exception as exc:  # noqa: BLE001 - a failed emulator run must not lose the size figures
        note = f"emulator figures not measured: {type(exc).__name__}: {exc}"
        return {**dict.fromkeys(EMULATOR_FIGURES), "emulator_note": note}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "build" / "bench" / "firmware.json")
    parser.add_argument("--no-emulator", action="store_true", help="only the size and static cycle figures")
    args = parser.parse_args(argv)
    clear(args.out)
    build()
    figures: dict[str, Any] = sizes(ELF)
    isr = gate_isr_cycles(ELF)
    figures["gate_isr_cycles"] = isr
    figures["gate_isr_cpu_pct"] = round(100.0 * isr * GATE_SAMPLE_HZ / F_CPU_HZ, 2)
    figures["gate_sample_hz"] = GATE_SAMPLE_HZ
    targets = SIZE_TARGETS if args.no_emulator else TARGETS
    if not args.no_emulator:
        figures.update(emulator_figures(ELF))
        try:
            figures.update(coil_record_figures.measure(ELF))
        except Exception as exc:  # noqa: BLE001 - as emulator_figures: the other figures stay
            figures["coil_record_note"] = f"coil record figures not measured: {type(exc).__name__}: {exc}"
    figures["targets"] = describe(targets)
    for key, value in figures.items():
        if not isinstance(value, dict):
            print(f"{key:30s} {value}")
    write_json(args.out, figures)
    print(f"written {args.out}")
    return check(figures, targets)


if __name__ == "__main__":
    sys.exit(main())
