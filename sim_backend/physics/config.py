"""Mechanism parameters (Table 1 of the paper plus model options), validated, and the scenario table.

``load_config(path)`` reads a versioned TOML file (``default.toml`` beside this module when ``path`` is None)
into a frozen :class:`MechanismConfig`. Unknown sections or keys and out-of-range values raise
:class:`emass.protocol.errors.ConfigError` naming the key (``mechanics.friction_coefficient``).

Conventions (ARCHITECTURE.md): r = 0.2 m; angles in degrees from the y axis (0 deg) towards the x axis
(90 deg); coil index i (0-based) centred at i * 11.25 deg; gate g between coils g and g+1 at
g * 11.25 + 5.625 deg; motors I..IV at 0, 90, 180, 270 deg; magnet polarity +1 (magnet 1) and -1 (magnet 2).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from emass.protocol.errors import ConfigError
from emass.protocol.messages import SCENARIOS as PROTOCOL_SCENARIOS

CONFIG_VERSION = 1
DEFAULT_CONFIG_PATH = Path(__file__).with_name("default.toml")
MU0 = 4e-7 * math.pi


def _rng(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> dict[str, Any]:
    return {"lo": lo, "hi": hi, "lo_open": lo_open}


def _choice(*options: str) -> dict[str, Any]:
    return {"choices": options}


@dataclass(frozen=True, slots=True)
class Geometry:
    """Table 1 geometry; lengths in metres."""

    radius_m: float = field(default=0.2, metadata=_rng(0.01, 2.0))
    n_coils: int = field(default=32, metadata=_rng(4, 64))
    coil_length_m: float = field(default=0.03927, metadata=_rng(0.001, 0.5))
    coil_inner_diameter_m: float = field(default=0.020, metadata=_rng(0.001, 0.2))
    coil_turns: int = field(default=46, metadata=_rng(1, 2000))
    wire_diameter_m: float = field(default=0.00085, metadata=_rng(1e-5, 0.01))
    tube_inner_diameter_m: float = field(default=0.017, metadata=_rng(0.001, 0.2))
    magnet_diameter_m: float = field(default=0.015, metadata=_rng(0.001, 0.2))
    magnet_length_m: float = field(default=0.030, metadata=_rng(0.001, 0.5))
    magnet_remanence_t: float = field(default=1.19, metadata=_rng(0.01, 2.0))

    @property
    def coil_pitch_deg(self) -> float:
        return 360.0 / self.n_coils

    @property
    def circumference_m(self) -> float:
        return 2.0 * math.pi * self.radius_m

    @property
    def coil_winding_radius_m(self) -> float:
        """Radius of the wire centre line of the single-layer winding."""
        return 0.5 * self.coil_inner_diameter_m + 0.5 * self.wire_diameter_m

    @property
    def magnet_arc_deg(self) -> float:
        """Arc covered by a magnet body (30 mm = 8.594 deg at r = 0.2 m)."""
        return math.degrees(self.magnet_length_m / self.radius_m)


@dataclass(frozen=True, slots=True)
class Masses:
    magnet_mass_kg: float = field(default=0.040, metadata=_rng(0.001, 1.0))
    coils_and_tube_mass_kg: float = field(default=0.5, metadata=_rng(0.0, 10.0))
    drone_mass_kg: float = field(default=2.0, metadata=_rng(0.0, 50.0))
    non_moving_mass_kg: float = field(default=2.5, metadata=_rng(0.0, 60.0))


@dataclass(frozen=True, slots=True)
class Mechanics:
    friction_coefficient: float = field(default=0.05, metadata=_rng(0.0, 2.0))
    static_friction_ratio: float = field(default=1.0, metadata=_rng(1.0, 5.0))
    damping_n_s_per_m: float = field(default=0.15, metadata=_rng(0.0, 100.0))
    gravity_m_s2: float = field(default=9.81, metadata=_rng(0.0, 30.0))
    force_scale: float = field(default=1.0, metadata=_rng(0.0, 10.0, lo_open=True))
    initial_deg: tuple[float, float] = (90.0, 270.0)


@dataclass(frozen=True, slots=True)
class Drive:
    max_current_a: float = field(default=10.0, metadata=_rng(0.0, 100.0, lo_open=True))
    coupling: str = field(default="machine", metadata=_choice("machine", "paper"))
    driver: str = field(default="bidirectional", metadata=_choice("bidirectional", "unidirectional"))
    electrical: str = field(default="ideal", metadata=_choice("ideal", "rl"))
    supply_voltage_v: float = field(default=14.8, metadata=_rng(0.0, 100.0, lo_open=True))
    switch_drop_v: float = field(default=0.3, metadata=_rng(0.0, 10.0))
    copper_resistivity_ohm_m: float = field(default=1.72e-8, metadata=_rng(1e-9, 1e-6))
    copper_temp_coeff_per_k: float = field(default=0.00393, metadata=_rng(0.0, 0.1))


@dataclass(frozen=True, slots=True)
class Thermal:
    ambient_c: float = field(default=25.0, metadata=_rng(-60.0, 100.0))
    thermal_resistance_k_per_w: float = field(default=20.0, metadata=_rng(0.01, 1000.0))
    max_coil_temperature_c: float = field(default=120.0, metadata=_rng(0.0, 400.0))


@dataclass(frozen=True, slots=True)
class Sensors:
    gate_latency_s: float = field(default=0.0002, metadata=_rng(0.0, 1.0))
    gate_jitter_s: float = field(default=0.00005, metadata=_rng(0.0, 1.0))
    pivot_to_cog_m: float = field(default=0.15, metadata=_rng(0.001, 10.0))
    tilt_damping_ratio: float = field(default=0.05, metadata=_rng(0.0, 10.0))
    imu_noise_deg: float = field(default=0.05, metadata=_rng(0.0, 10.0))
    imu_bias_deg: tuple[float, float] = (0.1, -0.1)
    hanging_mass_kg: float = field(default=2.5, metadata=_rng(0.01, 100.0))


@dataclass(frozen=True, slots=True)
class Simulation:
    dt_s: float = field(default=0.0002, metadata=_rng(1e-7, 0.01))
    dead_band_fraction: float = field(default=0.01, metadata=_rng(0.0, 0.5))
    settle_tolerance_m: float = field(default=0.002, metadata=_rng(0.0, 0.1, lo_open=True))


@dataclass(frozen=True, slots=True)
class Forces:
    """Where f(z) and F_r(d) come from: empty = the filament model of forces.py; else a CSV file (e.g.
    exported from an FEM tool, as the paper did with COMSOL), relative paths from the config file's folder.
    Coil profile columns: z_m, f_n_per_a (force on a +1 magnet per ampere, z = magnet minus coil centre);
    repulsion columns: d_m, force_n (centre distance, positive = apart)."""

    coil_profile_csv: str = ""
    repulsion_csv: str = ""


@dataclass(frozen=True, slots=True)
class MechanismConfig:
    """All parameters of the mechanism model; build with :func:`load_config` or :meth:`replace`."""

    version: int = CONFIG_VERSION
    geometry: Geometry = Geometry()
    masses: Masses = Masses()
    mechanics: Mechanics = Mechanics()
    drive: Drive = Drive()
    thermal: Thermal = Thermal()
    sensors: Sensors = Sensors()
    simulation: Simulation = Simulation()
    forces: Forces = Forces()

    @property
    def total_mass_kg(self) -> float:
        """m_1 + m_2 + M, the denominator of eqs. 1-2."""
        return 2.0 * self.masses.magnet_mass_kg + self.masses.non_moving_mass_kg

    @property
    def dead_band_deg(self) -> float:
        """Delta-phi of eqs. 12-13 (0.1125 deg for 1% of 11.25 deg)."""
        return self.simulation.dead_band_fraction * self.geometry.coil_pitch_deg

    def replace(self, **changes: Any) -> MechanismConfig:
        """A copy with dotted keys changed, validated: ``cfg.replace(**{"drive.coupling": "paper"})``."""
        data = to_dict(self)
        for dotted, value in changes.items():
            section, _, key = dotted.partition(".")
            if not key:
                raise ConfigError(f"config key {dotted!r}: expected 'section.key'")
            if section not in data or not isinstance(data[section], dict):
                raise ConfigError(f"unknown config section {section!r} (in {dotted!r})")
            data[section][key] = value
        return from_dict(data, source="replace()")


_SECTION_TYPES = {"geometry": Geometry, "masses": Masses, "mechanics": Mechanics, "drive": Drive,
                  "thermal": Thermal, "sensors": Sensors, "simulation": Simulation, "forces": Forces}


def _check_value(name: str, f: dataclasses.Field, value: Any, default: Any) -> Any:
    meta = f.metadata
    if isinstance(default, tuple):
        if not isinstance(value, list | tuple) or len(value) != len(default):
            raise ConfigError(f"config key {name}: expected a list of {len(default)} numbers, got {value!r}")
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"config key {name}: {v!r} is not a finite number")
            out.append(float(v))
        return tuple(out)
    if isinstance(default, str) and "choices" not in meta:
        if not isinstance(value, str):
            raise ConfigError(f"config key {name}: expected a string, got {value!r}")
        return value
    if "choices" in meta:
        if value not in meta["choices"]:
            raise ConfigError(f"config key {name}: {value!r} is not one of {', '.join(meta['choices'])}")
        return value
    if isinstance(default, int) and not isinstance(default, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key {name}: expected an integer, got {value!r}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ConfigError(f"config key {name}: expected a finite number, got {value!r}")
        value = float(value)
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        bound = f"> {lo}" if meta.get("lo_open") else f">= {lo}"
        raise ConfigError(f"config key {name}: {value!r} is out of range (must be {bound})")
    if hi is not None and value > hi:
        raise ConfigError(f"config key {name}: {value!r} is out of range (must be <= {hi})")
    return value


def _build_section(section: str, raw: Any, source: str) -> Any:
    cls = _SECTION_TYPES[section]
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: [{section}] must be a table")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ConfigError(f"{source}: unknown config key {section}.{unknown[0]} "
                          f"(known in [{section}]: {', '.join(known)})")
    defaults = cls()
    values = {k: _check_value(f"{section}.{k}", known[k], v, getattr(defaults, k)) for k, v in raw.items()}
    return cls(**values)


def _cross_checks(cfg: MechanismConfig, source: str) -> None:
    g = cfg.geometry
    if g.magnet_diameter_m >= g.tube_inner_diameter_m:
        raise ConfigError(f"{source}: config key geometry.magnet_diameter_m ({g.magnet_diameter_m}) must be "
                          f"smaller than geometry.tube_inner_diameter_m ({g.tube_inner_diameter_m})")
    if g.tube_inner_diameter_m >= g.coil_inner_diameter_m:
        raise ConfigError(f"{source}: config key geometry.tube_inner_diameter_m must be smaller than "
                          "geometry.coil_inner_diameter_m (the tube runs inside the coils)")
    if 2.0 * g.magnet_length_m >= g.circumference_m:
        raise ConfigError(f"{source}: config key geometry.magnet_length_m: two magnets do not fit on the "
                          "circle")
    a, b = cfg.mechanics.initial_deg
    gap = abs((b - a + 180.0) % 360.0 - 180.0)
    if math.radians(gap) * g.radius_m < g.magnet_length_m:
        raise ConfigError(f"{source}: config key mechanics.initial_deg: the magnets overlap ({a}, {b} deg)")


def from_dict(data: dict[str, Any], source: str = "config") -> MechanismConfig:
    """Validate a parsed TOML document (a dict of sections) into a :class:`MechanismConfig`."""
    if "version" not in data:
        raise ConfigError(f"{source}: config key version is missing (expected version = {CONFIG_VERSION})")
    if data["version"] != CONFIG_VERSION:
        raise ConfigError(f"{source}: config key version = {data['version']!r} is not supported "
                          f"(this build reads version {CONFIG_VERSION})")
    unknown = sorted(set(data) - set(_SECTION_TYPES) - {"version"})
    if unknown:
        raise ConfigError(f"{source}: unknown config key {unknown[0]} "
                          f"(sections: {', '.join(_SECTION_TYPES)})")
    sections = {name: _build_section(name, data.get(name, {}), source) for name in _SECTION_TYPES}
    cfg = MechanismConfig(version=CONFIG_VERSION, **sections)
    _cross_checks(cfg, source)
    return cfg


def to_dict(cfg: MechanismConfig) -> dict[str, Any]:
    """The config as plain TOML-like data (tuples as lists)."""
    out: dict[str, Any] = {"version": cfg.version}
    for name in _SECTION_TYPES:
        sec = getattr(cfg, name)
        out[name] = {f.name: (list(v) if isinstance(v := getattr(sec, f.name), tuple) else v)
                     for f in fields(sec)}
    return out


def load_config(path: str | Path | None = None) -> MechanismConfig:
    """Read and validate a TOML config file (the packaged ``default.toml`` when ``path`` is None)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    try:
        with p.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file {p} does not exist") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {p} is not valid TOML: {exc}") from exc
    cfg = from_dict(data, source=str(p))
    # CSV tables named relative to the config file
    changes = {}
    for key in ("coil_profile_csv", "repulsion_csv"):
        name = getattr(cfg.forces, key)
        if name:
            path = (p.parent / name).resolve()
            if not path.is_file():
                raise ConfigError(f"{p}: config key forces.{key}: file {path} does not exist")
            changes[f"forces.{key}"] = str(path)
    return cfg.replace(**changes) if changes else cfg


# ---------------------------------------------------------------- geometry helpers


def coil_centre_deg(index: int, n_coils: int = 32) -> float:
    """Centre of 0-based coil ``index`` (paper coil k = index + 1 sits at (k-1) * 11.25 deg)."""
    return (index % n_coils) * 360.0 / n_coils


def gate_deg(index: int, n_coils: int = 32) -> float:
    """Beam of 0-based gate ``index``, between coils ``index`` and ``index + 1``."""
    return ((index % n_coils) + 0.5) * 360.0 / n_coils


def wrap_deg(angle: float) -> float:
    """An angle difference wrapped into [-180, 180)."""
    return (angle + 180.0) % 360.0 - 180.0


MOTOR_DEG: dict[str, float] = {"I": 0.0, "II": 90.0, "III": 180.0, "IV": 270.0}
POLARITY: tuple[int, int] = (1, -1)


@dataclass(frozen=True, slots=True)
class Scenario:
    """A motor-malfunction scenario: Table 2 targets and the Section 3.4 coil sets (0-based coil indices)."""

    number: int
    failed_motor: str
    targets_deg: tuple[float, float]
    coils: tuple[tuple[int, ...], tuple[int, ...]]

    @property
    def paper_coils(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """The coil sets in the paper's 1-based numbering."""
        return tuple(tuple(i + 1 for i in s) for s in self.coils)  # type: ignore[return-value]


# Table 2 and the Section 3.4 coil sets are defined once, with the protocol's scenario ids
# (emass.protocol.messages.SCENARIOS); the physics only views them in its own terms.
SCENARIOS: dict[int, Scenario] = {
    int(spec.scenario): Scenario(int(spec.scenario), spec.motor, (spec.target1_deg, spec.target2_deg),
                                 (spec.coils1, spec.coils2))
    for spec in PROTOCOL_SCENARIOS.values()
}
