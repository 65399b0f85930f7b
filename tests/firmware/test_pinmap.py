"""The firmware's pin map file (firmware_arduino/docs/pinmap.json) against the firmware's own sources.

The emulator drives and observes pins from pinmap.json; the firmware drives them from board_mega.cpp and
samples them in its gate ISR. These tests read the C sources and fail if the two disagree, so the JSON
cannot silently drift from what is flashed.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FW = ROOT / "firmware_arduino"
PINMAP = FW / "docs" / "pinmap.json"
RESERVED = {"PE0", "PE1", "PD2", "PD3", "PD0", "PD1"}  # UART0 (USB), UART1 (HC-05), TWI (MPU-6050)


@pytest.fixture(scope="module")
def pinmap() -> dict:
    return json.loads(PINMAP.read_text())


def test_32_distinct_coils_and_gates_on_free_pins(pinmap: dict) -> None:
    coils, gates = pinmap["coils"], pinmap["gates"]
    assert len(coils) == 32 and len(gates) == 32
    pins = coils + gates
    assert len(set(pins)) == 64, "a pin is used twice"
    assert not RESERVED & set(pins), "UART0, UART1 and I2C must stay free"
    assert "PB7" not in coils, "the bootloader drives PB7 (LED) high after reset: no coil there"


def test_coil_pins_match_write_coils(pinmap: dict) -> None:
    src = (FW / "arduino" / "board_mega.cpp").read_text()
    # coils 0-15 are whole ports: PORTF = energised, PORTK = energised >> 8
    assert re.search(r"PORTF = static_cast<uint8_t>\(energised\);", src)
    assert re.search(r"PORTK = static_cast<uint8_t>\(energised >> 8\);", src)
    from_src = {i: f"PF{i}" for i in range(8)} | {8 + i: f"PK{i}" for i in range(8)}
    # coils 16-31: `if (b2 & 0x01) e |= _BV(PE4);` -> coil 16 + 8 * (byte - 2) + bit
    line = re.compile(r"if \(b([23]) & 0x([0-9a-fA-F]{2})\) \w \|= _BV\((P[A-L][0-7])\);")
    for byte, mask, port in line.findall(src):
        bit = int(mask, 16).bit_length() - 1
        from_src[16 + 8 * (int(byte) - 2) + bit] = port
    assert [from_src.get(i) for i in range(32)] == pinmap["coils"]
    # the .init3 switch-off covers exactly these pins
    pins_h = (FW / "arduino" / "pins_mega.h").read_text()
    for port in "EGHJD":
        m = re.search(rf"#define EMASS_COIL_MASK_{port} \((.*)\)", pins_h)
        assert m, port
        in_mask = {f"P{port}{b}" for b in re.findall(rf"_BV\(P{port}([0-7])\)", m.group(1))}
        assert in_mask == {p for p in pinmap["coils"] if p[1] == port}, port
    assert pinmap["coil_active_level"] == 1


def test_gate_pins_match_the_sampling_isr(pinmap: dict) -> None:
    src = (FW / "arduino" / "board_mega.cpp").read_text()
    # gate_bits(a, c, l, b): bits 0-7 PINA, 8-15 PINC, 16-23 PINL, 24-31 PINB
    assert "return gate_bits(PINA, PINC, PINL, PINB);" in src
    order = re.findall(r'"(?:in|lds) r24, %\[pin([a-z])\]', src)
    assert order == ["a", "c", "l", "b"], order
    expected = [f"P{p}{b}" for p in "ACLB" for b in range(8)]
    assert pinmap["gates"] == expected
    pins_h = (FW / "arduino" / "pins_mega.h").read_text()
    active_low = re.search(r"#define EMASS_GATE_ACTIVE_LOW (\d)", pins_h)
    assert active_low and pinmap["gate_blocked_level"] == (0 if active_low.group(1) == "1" else 1)
