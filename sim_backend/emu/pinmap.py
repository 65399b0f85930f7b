"""Which AVR pins are coils and gates: read from the firmware's pin map, never restated here.

The firmware documents its wiring in one JSON file (default ``firmware_arduino/docs/pinmap.json``; a test
program ships its own). Pins are Arduino Mega pin numbers (``22``) or AVR port pins (``"PA0"``); Arduino
numbers are translated with the Arduino core's own table (``variants/mega/pins_arduino.h``), so that table is
not copied either. Schema::

    {
      "coils": [22, 23, ...],                 # 32 entries, coil index 0..31 (paper coil k = index k-1)
      "coil_direction": [null, ...],          # optional: per coil, the H-bridge direction pin (or null)
      "coil_active_level": 1,                 # the pin level that switches a coil on
      "coil_direction_negative_level": 1,     # direction-pin level that makes the current negative
      "gates": [62, 63, ...],                 # 32 entries, gate index 0..31
      "gate_blocked_level": 0,                # the level a gate's input reads while its beam is blocked
      "loop_debug_pin": 13                    # optional: toggled once per main-loop pass
    }
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from emass.protocol.errors import ConfigError

from .board import REPO_ROOT

__all__ = ["AvrPin", "PinMap", "DEFAULT_PINMAP", "arduino_mega_pins", "parse_pin"]

DEFAULT_PINMAP = REPO_ROOT / "firmware_arduino" / "docs" / "pinmap.json"
_MEGA_VARIANT = Path("/usr/share/arduino/hardware/arduino/avr/variants/mega/pins_arduino.h")
_PORT_PIN = re.compile(r"^P([A-L])([0-7])$")


@dataclass(frozen=True, slots=True)
class AvrPin:
    """One pin of the ATmega2560: port letter and bit."""

    port: str
    bit: int

    def __str__(self) -> str:
        return f"P{self.port}{self.bit}"


@lru_cache(maxsize=1)
def arduino_mega_pins(variant: Path = _MEGA_VARIANT) -> tuple[AvrPin, ...]:
    """Arduino Mega pin number -> AVR pin, from the Arduino core's variant header."""
    try:
        text = variant.read_text()
    except OSError as exc:
        raise ConfigError(
            f"cannot read the Arduino Mega pin table {variant}: {exc} (install arduino-core-avr)"
        ) from exc

    def array(name: str) -> list[str]:
        m = re.search(name + r"\[\]\s*=\s*\{(.*?)\};", text, re.S)
        if not m:
            raise ConfigError(f"{variant}: no {name} table")
        body = re.sub(r"//[^\n]*", "", m.group(1))
        return [item.strip() for item in body.split(",") if item.strip()]

    ports = array("digital_pin_to_port_PGM")
    bits = array("digital_pin_to_bit_mask_PGM")
    pins = []
    for port, bit in zip(ports, bits, strict=True):
        mp = re.fullmatch(r"P([A-L])", port)
        mb = re.fullmatch(r"_BV\(\s*([0-7])\s*\)", bit)
        if not (mp and mb):
            raise ConfigError(f"{variant}: cannot read pin entry {port!r} / {bit!r}")
        pins.append(AvrPin(mp.group(1), int(mb.group(1))))
    return tuple(pins)


def parse_pin(value: object, what: str) -> AvrPin:
    """An Arduino pin number or ``"PXn"`` -> :class:`AvrPin` (``what`` names the entry in errors)."""
    if isinstance(value, bool):
        raise ConfigError(f"{what}: {value!r} is not a pin")
    if isinstance(value, int):
        table = arduino_mega_pins()
        if not 0 <= value < len(table):
            raise ConfigError(f"{what}: Arduino Mega pin {value} does not exist (0..{len(table) - 1})")
        return table[value]
    if isinstance(value, str):
        m = _PORT_PIN.match(value.strip().upper())
        if m and m.group(1) != "I":
            return AvrPin(m.group(1), int(m.group(2)))
    raise ConfigError(f"{what}: {value!r} is neither an Arduino pin number nor a port pin like 'PA0'")


def _level(data: dict, key: str, default: int) -> int:
    level = data.get(key, default)
    if level not in (0, 1):
        raise ConfigError(f"pin map: {key} must be 0 or 1, got {level!r}")
    return int(level)


@dataclass(frozen=True, slots=True)
class PinMap:
    """Coil and gate channels of the board, as AVR pins."""

    coils: tuple[AvrPin, ...]
    coil_direction: tuple[AvrPin | None, ...]
    gates: tuple[AvrPin, ...]
    coil_active_level: int = 1
    coil_direction_negative_level: int = 1
    gate_blocked_level: int = 0
    loop_debug_pin: AvrPin | None = None
    source: str = ""

    @classmethod
    def from_dict(cls, data: dict, source: str = "") -> PinMap:
        where = f"pin map {source}" if source else "pin map"
        if not isinstance(data, dict):
            raise ConfigError(f"{where}: expected a JSON object")
        for key in ("coils", "gates"):
            if not isinstance(data.get(key), list) or not data[key]:
                raise ConfigError(f"{where}: '{key}' must be a non-empty list of pins")
        coils = tuple(parse_pin(p, f"{where} coils[{i}]") for i, p in enumerate(data["coils"]))
        gates = tuple(parse_pin(p, f"{where} gates[{i}]") for i, p in enumerate(data["gates"]))
        directions_raw = data.get("coil_direction") or [None] * len(coils)
        if len(directions_raw) != len(coils):
            raise ConfigError(f"{where}: {len(directions_raw)} coil_direction entries, {len(coils)} coils")
        directions = tuple(
            None if p is None else parse_pin(p, f"{where} coil_direction[{i}]")
            for i, p in enumerate(directions_raw)
        )
        used: dict[AvrPin, str] = {}
        for name, pins in (("coil", coils), ("gate", gates), ("coil direction", directions)):
            for i, pin in enumerate(pins):
                if pin is None:
                    continue
                if pin in used and not (name == "coil direction" and used[pin].startswith("coil direction")):
                    raise ConfigError(f"{where}: {pin} is used twice ({used[pin]} and {name} {i})")
                used.setdefault(pin, f"{name} {i}")
        debug = data.get("loop_debug_pin")
        return cls(
            coils=coils,
            coil_direction=directions,
            gates=gates,
            coil_active_level=_level(data, "coil_active_level", 1),
            coil_direction_negative_level=_level(data, "coil_direction_negative_level", 1),
            gate_blocked_level=_level(data, "gate_blocked_level", 0),
            loop_debug_pin=None if debug is None else parse_pin(debug, f"{where} loop_debug_pin"),
            source=source,
        )

    @classmethod
    def load(cls, path: str | Path | None = None) -> PinMap:
        """Read the pin map JSON (default: the firmware's ``firmware_arduino/docs/pinmap.json``)."""
        p = Path(path) if path is not None else DEFAULT_PINMAP
        try:
            data = json.loads(p.read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"pin map not found: {p}") from exc
        except json.JSONDecodeError as exc:
            raise ConfigError(f"pin map {p} is not valid JSON: {exc}") from exc
        return cls.from_dict(data, str(p))

    @property
    def coil_count(self) -> int:
        return len(self.coils)

    @property
    def gate_count(self) -> int:
        return len(self.gates)

    def gate_masks(self) -> dict[str, int]:
        """Input pins the gates occupy, per port (bit mask)."""
        masks: dict[str, int] = {}
        for pin in self.gates:
            masks[pin.port] = masks.get(pin.port, 0) | (1 << pin.bit)
        return masks

    def gate_levels(self, blocked: list[bool] | tuple[bool, ...]) -> dict[str, int]:
        """Pin levels per port for the given gate states (only gate bits are meaningful)."""
        levels: dict[str, int] = {}
        for pin, b in zip(self.gates, blocked, strict=True):
            level = self.gate_blocked_level if b else 1 - self.gate_blocked_level
            levels[pin.port] = levels.get(pin.port, 0) | (level << pin.bit)
        return levels

    def coil_signs(self, port_levels: dict[str, int]) -> list[int]:
        """Per coil: 0 off, +1 / -1 on with that current direction, from the output level of every port."""
        signs = []
        for pin, direction in zip(self.coils, self.coil_direction, strict=True):
            on = ((port_levels.get(pin.port, 0) >> pin.bit) & 1) == self.coil_active_level
            if not on:
                signs.append(0)
                continue
            if direction is not None:
                d = (port_levels.get(direction.port, 0) >> direction.bit) & 1
                signs.append(-1 if d == self.coil_direction_negative_level else 1)
            else:
                signs.append(1)
        return signs
