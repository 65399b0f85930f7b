"""The pin map reader: Arduino pin numbers through the Arduino core's own table, checks, coil signs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from emass.protocol.errors import ConfigError
from emass.sim_backend.emu.pinmap import AvrPin, PinMap, arduino_mega_pins, parse_pin


def test_arduino_mega_pin_numbers_follow_the_core_variant() -> None:
    pins = arduino_mega_pins()
    assert len(pins) == 70  # D0..D53 and A0..A15
    assert pins[0] == AvrPin("E", 0)  # RX0
    assert pins[13] == AvrPin("B", 7)  # the LED
    assert pins[22] == AvrPin("A", 0)
    assert pins[62] == AvrPin("K", 0)  # A8
    assert pins[20] == AvrPin("D", 1)  # SDA


def test_parse_pin_accepts_numbers_and_port_names() -> None:
    assert parse_pin(22, "x") == AvrPin("A", 0)
    assert parse_pin("pc7", "x") == AvrPin("C", 7)
    for bad in (70, -1, "PI0", "PA8", "A0", True, 1.5):
        with pytest.raises(ConfigError, match="x"):
            parse_pin(bad, "x")


def _map(**over: object) -> dict:
    data: dict = {"coils": ["PA0", "PA1", "PA2"], "gates": ["PK0", "PK1"], "gate_blocked_level": 0}
    data.update(over)
    return data


def test_coil_signs_with_and_without_direction_pins() -> None:
    pm = PinMap.from_dict(_map(coil_direction=[None, "PC0", "PC1"]))
    assert pm.coil_signs({"A": 0b111, "C": 0b10}) == [1, 1, -1]
    assert pm.coil_signs({"A": 0b010}) == [0, 1, 0]
    low = PinMap.from_dict(_map(coil_active_level=0))
    assert low.coil_signs({"A": 0b110}) == [1, 0, 0]


def test_gate_levels_follow_the_blocked_level() -> None:
    pm = PinMap.from_dict(_map())
    assert pm.gate_masks() == {"K": 0b11}
    assert pm.gate_levels([True, False]) == {"K": 0b10}
    assert PinMap.from_dict(_map(gate_blocked_level=1)).gate_levels([True, False]) == {"K": 0b01}


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (_map(coils=[]), "'coils' must be a non-empty list"),
        (_map(gates=["PA0"]), "PA0 is used twice"),
        (_map(coil_direction=[None]), "1 coil_direction entries, 3 coils"),
        (_map(gate_blocked_level=2), "gate_blocked_level must be 0 or 1"),
        (_map(coils=["PA0", "nope", "PA2"]), r"coils\[1\]"),
    ],
)
def test_bad_pin_maps_are_refused_with_the_reason(data: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        PinMap.from_dict(data)


def test_load_reads_json_and_reports_missing_or_broken_files(tmp_path: Path) -> None:
    good = tmp_path / "map.json"
    good.write_text(json.dumps(_map()))
    assert PinMap.load(good).coil_count == 3
    with pytest.raises(ConfigError, match="not found"):
        PinMap.load(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ConfigError, match="not valid JSON"):
        PinMap.load(bad)
