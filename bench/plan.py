"""Test plans: a TOML file of scenarios, repeats, parameter changes, waits and abort conditions.

Like a test-stand script or a Bluesky plan, each scenario step (each repeat) becomes one run in the
catalogue. Example (``tests/data/plans/four_scenarios.toml``)::

    version = 1
    name = "four malfunction scenarios"
    operator_note = "Table 2 of the paper, eq. 13"

    [defaults]            # apply to every scenario step unless the step overrides them
    law = "eq13"          # eq11 | eq12 | eq13 | stepping | improved | default, or the SPEC number
    timeout_s = 30.0      # host-side limit for one run (device SCENARIO_TIMEOUT_S still applies)
    on_fail = "stop"      # stop | continue: what the plan does after a run that did not succeed
    ideal_sensing = false

    [params]              # SET_PARAM before the first step (SPEC §3.4 names)
    SETTLE_TIME_S = 0.3

    [interlocks]          # host-side interlocks (bench/interlocks.py)
    tilt_limit_deg = 30.0
    disable = []          # e.g. ["coil_temperature"]: explicit, and logged

    [[step]]
    scenario = 1          # 1..4 = motor I..IV, "neutral", or "custom" with targets_deg (+ coils1/coils2)
    repeats = 2
    max_settle_time_s = 5.0   # abort condition: a slower settle counts as a failed run

    [[step]]
    wait_s = 1.0

    [[step]]
    set_params = { DEAD_BAND_DEG = 0.2 }

Unknown keys are errors (a typo must not silently change a test).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from emass.bench.errors import PlanError
from emass.bench.interlocks import INTERLOCK_NAMES, InterlockConfig
from emass.protocol.errors import ConfigError
from emass.protocol.messages import ControlLaw, Scenario, param_spec

PLAN_VERSION = 1

LAW_NAMES: dict[str, ControlLaw] = {
    "default": ControlLaw.DEFAULT,
    "stepping": ControlLaw.STEPPING,
    "improved": ControlLaw.IMPROVED,
    "eq11": ControlLaw.EQ11,
    "eq12": ControlLaw.EQ12,
    "eq13": ControlLaw.EQ13,
}


def law_name(value: int | None) -> str:
    """The name of a SPEC §3.3 law number as ``--law`` takes it (``-`` for none)."""
    if value is None:
        return "-"
    for name, law in LAW_NAMES.items():
        if law == value:
            return name
    return f"law {value}"


def parse_law(value: Any, where: str = "law") -> ControlLaw:
    """A control law from its name (eq11, eq12, eq13, stepping, improved, default) or SPEC number."""
    if isinstance(value, bool):
        raise PlanError(f"{where}: {value!r} is not a control law")
    if isinstance(value, int):
        try:
            return ControlLaw(value)
        except ValueError:
            pass
    elif isinstance(value, str):
        key = value.strip().lower().replace("eq.", "eq").replace(" ", "")
        if key.isdigit():
            return parse_law(int(key), where)
        if key in LAW_NAMES:
            return LAW_NAMES[key]
    raise PlanError(
        f"{where}: unknown control law {value!r}; use one of {', '.join(LAW_NAMES)} "
        f"or {', '.join(str(int(v)) for v in ControlLaw)}"
    )


def parse_scenario(value: Any, where: str = "scenario") -> Scenario:
    """A scenario from 1..4 (motor I..IV), "motor1".."motor4", "I".."IV", "neutral" or "custom"."""
    roman = {"i": 1, "ii": 2, "iii": 3, "iv": 4}
    if isinstance(value, bool):
        raise PlanError(f"{where}: {value!r} is not a scenario")
    if isinstance(value, int) and 1 <= value <= 4:
        return Scenario(value)
    if isinstance(value, str):
        key = value.strip().lower().replace("motor", "").replace("_", "").replace(" ", "")
        if key.isdigit() and 1 <= int(key) <= 4:
            return Scenario(int(key))
        if key in roman:
            return Scenario(roman[key])
        if key == "neutral":
            return Scenario.NEUTRAL
        if key == "custom":
            return Scenario.CUSTOM
    raise PlanError(
        f'{where}: unknown scenario {value!r}; use 1..4 (motor I..IV of Table 2), "neutral" or "custom"'
    )


def check_params(values: Any, where: str) -> dict[str, float]:
    """Validate a table of SPEC §3.4 parameter names and values against their ranges."""
    if not isinstance(values, dict):
        raise PlanError(f"{where}: must be a table of PARAMETER = value")
    out: dict[str, float] = {}
    for name, value in values.items():
        try:
            spec = param_spec(str(name))
            spec.check(value)
        except ConfigError as exc:
            raise PlanError(f"{where}: {exc}") from None
        out[spec.name] = float(value)
    return out


@dataclass(slots=True)
class ScenarioStep:
    """Run a scenario (each repeat is one run)."""

    index: int
    scenario: Scenario
    law: ControlLaw
    repeats: int = 1
    timeout_s: float = 30.0
    on_fail: str = "stop"
    ideal_sensing: bool = False
    params: dict[str, float] = field(default_factory=dict)
    targets_deg: tuple[float, float] | None = None
    coils1: tuple[int, ...] = ()
    coils2: tuple[int, ...] = ()
    max_settle_time_s: float | None = None
    note: str | None = None


@dataclass(slots=True)
class WaitStep:
    index: int
    wait_s: float


@dataclass(slots=True)
class ParamStep:
    index: int
    params: dict[str, float]


Step = ScenarioStep | WaitStep | ParamStep


@dataclass(slots=True)
class Plan:
    """A parsed, validated test plan."""

    name: str
    path: str | None
    steps: list[Step]
    params: dict[str, float] = field(default_factory=dict)
    interlocks: InterlockConfig = field(default_factory=InterlockConfig)
    operator_note: str | None = None

    @property
    def run_count(self) -> int:
        return sum(s.repeats for s in self.steps if isinstance(s, ScenarioStep))


_TOP_KEYS = {"version", "name", "operator_note", "defaults", "params", "interlocks", "step"}
_DEFAULT_KEYS = {"law", "timeout_s", "on_fail", "ideal_sensing", "max_settle_time_s"}
_SCEN_KEYS = _DEFAULT_KEYS | {"scenario", "repeats", "params", "targets_deg", "coils1", "coils2", "note"}
_INTERLOCK_KEYS = {
    "tilt_limit_deg",
    "coil_temp_limit_c",
    "max_stream_gap",
    "stream_silence_s",
    "magnet_gate_margin_deg",
    "max_magnet_speed_deg_s",
    "coil_thermal_resistance_k_w",
    "disable",
}


def _unknown(keys: Any, allowed: set[str], where: str) -> None:
    extra = sorted(set(keys) - allowed)
    if extra:
        raise PlanError(f"{where}: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}")


def _positive(value: Any, where: str, allow_zero: bool = False) -> float:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value < 0
        or (value == 0 and not allow_zero)
    ):
        raise PlanError(
            f"{where}: must be a {'non-negative' if allow_zero else 'positive'} number, got {value!r}"
        )
    return float(value)


def _coils(value: Any, where: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(isinstance(c, int) and not isinstance(c, bool) for c in value):
        raise PlanError(f"{where}: must be a list of 0-based coil indices")
    bad = [c for c in value if not 0 <= c <= 31]
    if bad:
        raise PlanError(f"{where}: coil indices {bad} are outside 0..31 (0-based: paper coil k is k-1)")
    return tuple(value)


def parse_plan(data: dict[str, Any], path: str | None = None) -> Plan:
    """Validate a plan given as the dict of a TOML file."""
    _unknown(data, _TOP_KEYS, "plan")
    version = data.get("version", PLAN_VERSION)
    if version != PLAN_VERSION:
        raise PlanError(
            f"plan: version {version!r} is not supported (this emass reads version {PLAN_VERSION})"
        )
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        raise PlanError("plan: [defaults] must be a table")
    _unknown(defaults, _DEFAULT_KEYS, "[defaults]")
    params = check_params(data.get("params", {}), "[params]")
    ilk = data.get("interlocks", {})
    if not isinstance(ilk, dict):
        raise PlanError("plan: [interlocks] must be a table")
    _unknown(ilk, _INTERLOCK_KEYS, "[interlocks]")
    disable = ilk.get("disable", [])
    if not isinstance(disable, list) or any(d not in INTERLOCK_NAMES for d in disable):
        raise PlanError(
            f"[interlocks] disable: must list interlock names from {', '.join(INTERLOCK_NAMES)}, "
            f"got {disable!r}"
        )
    try:
        ilk_cfg = InterlockConfig(
            **{k: v for k, v in ilk.items() if k != "disable"}, disabled=frozenset(disable)
        )
    except (ConfigError, TypeError) as exc:
        raise PlanError(f"[interlocks]: {exc}") from None
    raw_steps = data.get("step", [])
    if not isinstance(raw_steps, list) or not raw_steps:
        raise PlanError("plan: no [[step]] given; a plan needs at least one step")
    steps: list[Step] = []
    for i, raw in enumerate(raw_steps, start=1):
        where = f"step {i}"
        if not isinstance(raw, dict):
            raise PlanError(f"{where}: must be a table")
        kinds = [k for k in ("scenario", "wait_s", "set_params") if k in raw]
        if len(kinds) != 1:
            raise PlanError(
                f"{where}: needs exactly one of scenario, wait_s, set_params (got {kinds or 'none'})"
            )
        if kinds[0] == "wait_s":
            _unknown(raw, {"wait_s"}, where)
            steps.append(WaitStep(i, _positive(raw["wait_s"], f"{where} wait_s", allow_zero=True)))
            continue
        if kinds[0] == "set_params":
            _unknown(raw, {"set_params"}, where)
            steps.append(ParamStep(i, check_params(raw["set_params"], f"{where} set_params")))
            continue
        _unknown(raw, _SCEN_KEYS, where)
        merged = {**defaults, **raw}
        scen = parse_scenario(raw["scenario"], f"{where} scenario")
        law = parse_law(merged.get("law", "default"), f"{where} law")
        repeats = merged.get("repeats", 1)
        if isinstance(repeats, bool) or not isinstance(repeats, int) or not 1 <= repeats <= 1000:
            raise PlanError(f"{where} repeats: must be an integer 1..1000, got {repeats!r}")
        on_fail = merged.get("on_fail", "stop")
        if on_fail not in ("stop", "continue"):
            raise PlanError(f'{where} on_fail: must be "stop" or "continue", got {on_fail!r}')
        ideal = merged.get("ideal_sensing", False)
        if not isinstance(ideal, bool):
            raise PlanError(f"{where} ideal_sensing: must be true or false, got {ideal!r}")
        targets = None
        coils1: tuple[int, ...] = ()
        coils2: tuple[int, ...] = ()
        if scen == Scenario.CUSTOM:
            t = raw.get("targets_deg")
            if not (
                isinstance(t, list)
                and len(t) == 2
                and all(isinstance(a, int | float) and not isinstance(a, bool) for a in t)
            ):
                raise PlanError(f"{where}: a custom scenario needs targets_deg = [angle1, angle2] in degrees")
            if not all(0 <= a < 360 for a in t):
                raise PlanError(f"{where} targets_deg: angles must be in 0..360 deg, got {t}")
            targets = (float(t[0]), float(t[1]))
            coils1 = _coils(raw.get("coils1", []), f"{where} coils1")
            coils2 = _coils(raw.get("coils2", []), f"{where} coils2")
            if len(coils1) + len(coils2) > 64:
                raise PlanError(f"{where}: at most 64 coils in coils1 + coils2 (SPEC §3.3)")
        elif any(k in raw for k in ("targets_deg", "coils1", "coils2")):
            raise PlanError(
                f'{where}: targets_deg/coils1/coils2 are only for scenario = "custom" '
                f"(the paper's scenarios have fixed targets and coil sets)"
            )
        mst = merged.get("max_settle_time_s")
        note = raw.get("note")
        if note is not None and not isinstance(note, str):
            raise PlanError(f"{where} note: must be a string")
        steps.append(
            ScenarioStep(
                index=i,
                scenario=scen,
                law=law,
                repeats=repeats,
                timeout_s=_positive(merged.get("timeout_s", 30.0), f"{where} timeout_s"),
                on_fail=on_fail,
                ideal_sensing=ideal,
                params=check_params(raw.get("params", {}), f"{where} params"),
                targets_deg=targets,
                coils1=coils1,
                coils2=coils2,
                max_settle_time_s=None if mst is None else _positive(mst, f"{where} max_settle_time_s"),
                note=note,
            )
        )
    name = data.get("name") or (Path(path).stem if path else "plan")
    note = data.get("operator_note")
    if note is not None and not isinstance(note, str):
        raise PlanError("plan operator_note: must be a string")
    return Plan(str(name), path, steps, params, ilk_cfg, note)


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan file; :class:`PlanError` says what is wrong and where."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlanError(f"plan file {p} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlanError(f"cannot read plan file {p}: {exc}") from None
    try:
        data = tomllib.loads(text)
        return parse_plan(data, str(p))
    except tomllib.TOMLDecodeError as exc:
        raise PlanError(f"plan file {p} is not valid TOML: {exc}") from None
    except RecursionError:
        raise PlanError(f"plan file {p} nests tables or arrays too deeply to be a test plan") from None
