"""The sweep specification (TOML), validated, and its points: ids, parameters and per-point seeds.

A spec file::

    version = 1
    backend = "physics"          # physics | sim | emu
    scenarios = [1, 2, 3, 4]     # Table 2 malfunctions
    laws = ["improved", "eq13"]  # physics: kernel laws; sim/emu also "default" (the device's)
    seeds = 1                    # replicates per parameter combination (sim/emu: different noise)
    seed = 0                     # root of every random draw and of the per-point seeds
    duration_s = 3.0             # physics: simulated time of a run; sim/emu: the host's timeout
    config = "mech.toml"         # optional base mechanism config (relative to the spec file)
    points_per_task = 2000       # default: 2000 for physics, 1 for sim/emu

    [physics]
    electrical = false           # true: peak current, energy and coil temperature from a recorded run

    [grid]                       # every combination of the lists
    mechanics.friction_coefficient = [0.03, 0.05, 0.08]
    link.loss = [0.0, 0.01]      # sim/emu: sim:// link impairments (loss, flip, latency, baud)

    [random]                     # n draws within ranges, crossed with the grid
    n = 1000
    method = "lhs"               # "lhs" (Latin hypercube) or "random"
    mechanics.force_scale = [0.7, 1.3]
    masses.magnet_mass_kg = { min = 0.02, max = 0.08, log = true }

Swept keys are ``section.key``: any key of the physics config (``geometry``, ``masses``, ``mechanics``,
``drive``, ``thermal``, ``sensors``, ``simulation``), ``law.*`` (the improved law's tuning and the stepping
law's ``dwell_s``) and ``link.*``. Points are numbered in a fixed order (scenario, law, grid, random draw,
replicate), so a spec always gives the same points with the same ids and seeds: what makes a rerun resumable.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from emass.protocol.errors import ConfigError
from emass.sim_backend.physics.config import MechanismConfig, load_config, to_dict
from emass.sim_backend.physics.dynamics import LAW_CODES, ImprovedParams

SPEC_VERSION = 1
BACKENDS = ("physics", "sim", "emu")
CONFIG_SECTIONS = ("geometry", "masses", "mechanics", "drive", "thermal", "sensors", "simulation")
LAW_KEYS = tuple(f.name for f in dataclasses.fields(ImprovedParams)) + ("dwell_s",)
LINK_KEYS = ("loss", "flip", "latency", "baud")
DEVICE_LAWS = ("default", "eq11", "eq12", "eq13", "stepping", "improved", "11", "12", "13")
TOP_KEYS = ("version", "name", "backend", "scenarios", "laws", "seeds", "seed", "duration_s", "config",
            "points_per_task", "physics", "grid", "random")
PHYSICS_KEYS = ("electrical",)
RANDOM_META = ("n", "method")


@dataclass(frozen=True)
class Range:
    """A ``[random]`` range: uniform (or log-uniform) in [lo, hi]."""

    lo: float
    hi: float
    log: bool = False
    integer: bool = False


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep specification (see the module docstring)."""

    backend: str
    scenarios: tuple[int, ...]
    laws: tuple[str, ...]
    grid: dict[str, tuple[Any, ...]] = field(default_factory=dict)
    random: dict[str, Range] = field(default_factory=dict)
    random_n: int = 0
    random_method: str = "lhs"
    seeds: int = 1
    seed: int = 0
    duration_s: float = 3.0
    name: str = ""
    config_path: str | None = None
    points_per_task: int = 2000
    electrical: bool = False
    base_config: dict[str, Any] = field(default_factory=dict)

    @property
    def parameters(self) -> tuple[str, ...]:
        """The swept keys, grid first, in spec order."""
        return tuple(self.grid) + tuple(k for k in self.random if k not in self.grid)

    @property
    def n_points(self) -> int:
        combos = math.prod(len(v) for v in self.grid.values()) if self.grid else 1
        draws = self.random_n if self.random else 1
        return len(self.scenarios) * len(self.laws) * combos * draws * self.seeds

    def config(self) -> MechanismConfig:
        """The base mechanism config of every point."""
        from emass.sim_backend.physics.config import from_dict

        return from_dict(self.base_config, source="sweep base config")

    def digest(self) -> str:
        """A hash of everything that defines the points and their results (not points_per_task)."""
        d = dataclasses.asdict(self)
        d.pop("points_per_task")
        d.pop("config_path")
        d.pop("name")
        return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SweepSpec:
        d = dict(d)
        d["random"] = {k: Range(**v) for k, v in d["random"].items()}
        d["grid"] = {k: tuple(v) for k, v in d["grid"].items()}
        d["scenarios"] = tuple(d["scenarios"])
        d["laws"] = tuple(d["laws"])
        return cls(**d)


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"mechanics": {"mu": [..]}}`` -> ``{"mechanics.mu": [..]}`` (TOML dotted keys nest)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and not ({"min", "max"} & set(v)):
            out.update(_flatten(v, name + "."))
        else:
            out[name] = v
    return out


def _unknown(where: str, keys: set[str] | list[str], known: tuple[str, ...] | list[str]) -> None:
    bad = sorted(set(keys) - set(known))
    if bad:
        raise ConfigError(f"{where}: unknown key{'s' if len(bad) > 1 else ''} {', '.join(bad)} "
                          f"(known: {', '.join(known)})")


def _config_keys(cfg: MechanismConfig) -> dict[str, Any]:
    d = to_dict(cfg)
    return {f"{s}.{k}": v for s in CONFIG_SECTIONS for k, v in d[s].items()}


def check_parameter(name: str, value: Any, backend: str, base: MechanismConfig, where: str) -> Any:
    """Validate one value of a swept key (raises ConfigError naming it); returns the value as used."""
    section, _, key = name.partition(".")
    if section == "law":
        if key not in LAW_KEYS:
            raise ConfigError(f"{where}: unknown key {name} (law keys: {', '.join(LAW_KEYS)})")
        if backend != "physics":
            raise ConfigError(f"{where}: {name}: law tuning is swept on the physics backend only")
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
            raise ConfigError(f"{where}: {name} = {value!r}: expected a number > 0")
        return float(value)
    if section == "link":
        if key not in LINK_KEYS:
            raise ConfigError(f"{where}: unknown key {name} (link keys: {', '.join(LINK_KEYS)})")
        if backend != "sim":
            raise ConfigError(f"{where}: {name}: link impairments are swept on backend sim only")
        if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
            raise ConfigError(f"{where}: {name} = {value!r}: expected a number >= 0")
        if key in ("loss", "flip") and value > 1:
            raise ConfigError(f"{where}: {name} = {value!r}: a probability must be <= 1")
        return value
    known = _config_keys(base)
    if name not in known:
        sections = ", ".join((*CONFIG_SECTIONS, "law", "link"))
        raise ConfigError(f"{where}: unknown key {name} (keys are section.key with sections {sections})")
    if name == "geometry.n_coils" and backend != "physics":
        raise ConfigError(f"{where}: {name}: the firmware drives 32 coils (a physics-backend sweep only)")
    try:
        cfg = base.replace(**{name: value})
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    section_obj = getattr(cfg, section)
    return getattr(section_obj, key)


def load_spec(path: str | Path) -> SweepSpec:
    """Read and validate a spec file (ConfigError names the first problem, unknown keys in one line)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            raw = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"sweep spec {p} does not exist") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"sweep spec {p} is not valid TOML: {exc}") from exc
    return parse_spec(raw, source=str(p), base_dir=p.parent)


def _int(raw: dict[str, Any], key: str, default: int, lo: int, where: str) -> int:
    v = raw.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise ConfigError(f"{where}: {key} = {v!r}: expected an integer >= {lo}")
    return v


def parse_spec(raw: dict[str, Any], source: str = "sweep spec", base_dir: Path | None = None) -> SweepSpec:
    """Validate a parsed spec document."""
    _unknown(source, set(raw), TOP_KEYS)
    if raw.get("version") != SPEC_VERSION:
        raise ConfigError(f"{source}: version = {raw.get('version')!r}: expected version = {SPEC_VERSION}")
    backend = raw.get("backend", "physics")
    if backend not in BACKENDS:
        raise ConfigError(f"{source}: backend = {backend!r} is not one of {', '.join(BACKENDS)}")
    config_path = raw.get("config")
    if config_path is not None:
        cp = Path(config_path)
        if not cp.is_absolute() and base_dir is not None:
            cp = base_dir / cp
        base = load_config(cp)
        config_path = str(cp)
    else:
        base = load_config()
    if backend != "physics" and config_path is not None:
        pass  # sim/emu take it as the device's physics config (config= of the URL)

    scenarios = raw.get("scenarios", [1, 2, 3, 4])
    if not isinstance(scenarios, list) or not scenarios or any(
            isinstance(s, bool) or s not in (1, 2, 3, 4) for s in scenarios):
        raise ConfigError(f"{source}: scenarios = {scenarios!r}: expected a list of 1, 2, 3, 4")
    default_law = "improved" if backend == "physics" else "default"
    laws = raw.get("laws", [default_law])
    known_laws = tuple(k for k in LAW_CODES if k != "external") if backend == "physics" else DEVICE_LAWS
    if not isinstance(laws, list) or not laws:
        raise ConfigError(f"{source}: laws = {laws!r}: expected a list of {', '.join(known_laws)}")
    laws = [str(x) for x in laws]
    _unknown(f"{source}: laws", set(laws), known_laws)

    seeds = _int(raw, "seeds", 1, 1, source)
    seed = _int(raw, "seed", 0, 0, source)
    if backend == "physics" and seeds > 1:
        raise ConfigError(f"{source}: seeds = {seeds}: the physics backend is deterministic (replicates "
                          "would be "
                          "identical); sweep a parameter instead")
    duration = raw.get("duration_s", 3.0 if backend == "physics" else 20.0)
    if isinstance(duration, bool) or not isinstance(duration, int | float) or not 0 < duration <= 3600:
        raise ConfigError(f"{source}: duration_s = {duration!r}: expected a number in (0, 3600]")
    ppt = _int(raw, "points_per_task", 2000 if backend == "physics" else 1, 1, source)

    phys = raw.get("physics", {})
    if not isinstance(phys, dict):
        raise ConfigError(f"{source}: [physics] must be a table")
    _unknown(f"{source}: [physics]", set(phys), PHYSICS_KEYS)
    electrical = phys.get("electrical", False)
    if not isinstance(electrical, bool):
        raise ConfigError(f"{source}: physics.electrical = {electrical!r}: expected true or false")

    grid_raw = raw.get("grid", {})
    if not isinstance(grid_raw, dict):
        raise ConfigError(f"{source}: [grid] must be a table")
    grid: dict[str, tuple[Any, ...]] = {}
    flat = _flatten(grid_raw)
    _check_names(flat, backend, base, f"{source}: [grid]")
    for name, values in flat.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{source}: [grid] {name}: expected a non-empty list of values")
        grid[name] = tuple(check_parameter(name, v, backend, base, f"{source}: [grid]") for v in values)

    rnd_raw = raw.get("random", {})
    if not isinstance(rnd_raw, dict):
        raise ConfigError(f"{source}: [random] must be a table")
    rnd_raw = dict(rnd_raw)
    meta = {k: rnd_raw.pop(k) for k in RANDOM_META if k in rnd_raw}
    ranges: dict[str, Range] = {}
    flat = _flatten(rnd_raw)
    _check_names(flat, backend, base, f"{source}: [random]")
    for name, r in flat.items():
        ranges[name] = _range(name, r, backend, base, f"{source}: [random]")
        if name in grid:
            raise ConfigError(f"{source}: {name} is in both [grid] and [random]")
    method = meta.get("method", "lhs")
    if method not in ("lhs", "random"):
        raise ConfigError(f"{source}: random.method = {method!r}: expected \"lhs\" or \"random\"")
    n = meta.get("n", 0)
    if ranges and (isinstance(n, bool) or not isinstance(n, int) or n < 1):
        raise ConfigError(f"{source}: random.n = {n!r}: expected an integer >= 1 with ranges given")
    if n and not ranges:
        raise ConfigError(f"{source}: random.n = {n} without any range to draw")

    spec = SweepSpec(backend=backend, scenarios=tuple(scenarios), laws=tuple(laws), grid=grid, random=ranges,
                     random_n=int(n), random_method=method, seeds=seeds, seed=seed,
                     duration_s=float(duration),
                     name=str(raw.get("name", "")), config_path=config_path, points_per_task=ppt,
                     electrical=electrical, base_config=to_dict(base))
    if spec.n_points > 50_000_000:
        raise ConfigError(f"{source}: {spec.n_points} points: more than 50 million")
    return spec


def _check_names(flat: dict[str, Any], backend: str, base: MechanismConfig, where: str) -> None:
    """All unknown swept keys in one line."""
    known = set(_config_keys(base)) | {f"law.{k}" for k in LAW_KEYS} | {f"link.{k}" for k in LINK_KEYS}
    bad = sorted(set(flat) - known)
    if bad:
        sections = ", ".join((*CONFIG_SECTIONS, "law", "link"))
        raise ConfigError(f"{where}: unknown key{'s' if len(bad) > 1 else ''} {', '.join(bad)} "
                          f"(keys are section.key with sections {sections})")


def _range(name: str, r: Any, backend: str, base: MechanismConfig, where: str) -> Range:
    log = False
    if isinstance(r, dict):
        _unknown(f"{where} {name}", set(r), ("min", "max", "log"))
        if "min" not in r or "max" not in r:
            raise ConfigError(f"{where} {name}: expected {{ min = .., max = .. }}")
        lo, hi, log = r["min"], r["max"], bool(r.get("log", False))
    elif isinstance(r, list) and len(r) == 2:
        lo, hi = r
    else:
        raise ConfigError(f"{where} {name} = {r!r}: expected [min, max] or {{ min = .., max = .. }}")
    for v in (lo, hi):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(f"{where} {name}: bound {v!r} is not a number")
    if not lo < hi:
        raise ConfigError(f"{where} {name}: min {lo} must be < max {hi}")
    if log and lo <= 0:
        raise ConfigError(f"{where} {name}: a log range needs min > 0")
    # the config's ranges are intervals: both bounds valid means every value between is
    lo_v = check_parameter(name, lo, backend, base, where)
    check_parameter(name, hi, backend, base, where)
    integer = isinstance(lo_v, int) and not isinstance(lo_v, bool)
    return Range(float(lo), float(hi), log, integer)


# ---------------------------------------------------------------- points


_M64 = (1 << 64) - 1


def point_seed(root: int, point_id: int) -> int:
    """The seed of one point (uint32): SplitMix64 of the spec's root seed and the point id, nothing else (so a
    point has its seed whatever task, worker or rerun computes it)."""
    z = ((root << 32) + point_id + 0x9E3779B97F4A7C15) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return (z ^ (z >> 31)) >> 32


class Draws:
    """The ``[random]`` draws of a spec as one array (n x parameters; the same for a spec, every time), a
    draw's parameters built when asked (a million draws stay a few MB)."""

    def __init__(self, spec: SweepSpec) -> None:
        self.names = list(spec.random)
        self.integer = [spec.random[n].integer for n in self.names]
        if not self.names:
            self.values = np.zeros((1, 0))
            return
        rng = np.random.default_rng(np.random.SeedSequence(entropy=spec.seed, spawn_key=(2**31 - 1,)))
        if spec.random_method == "lhs":
            from scipy.stats import qmc

            u = qmc.LatinHypercube(d=len(self.names), rng=rng).random(spec.random_n)
        else:
            u = rng.random((spec.random_n, len(self.names)))
        cols = []
        for k, name in enumerate(self.names):
            r = spec.random[name]
            if r.log:
                col = np.exp(math.log(r.lo) + u[:, k] * (math.log(r.hi) - math.log(r.lo)))
            else:
                col = r.lo + u[:, k] * (r.hi - r.lo)
            cols.append(np.round(col) if r.integer else col)
        self.values = np.column_stack(cols)

    def __len__(self) -> int:
        return len(self.values)

    def __getitem__(self, k: int) -> dict[str, float | int]:
        row = self.values[k].tolist()
        return {n: int(v) if i else v for n, v, i in zip(self.names, row, self.integer, strict=True)}


def random_draws(spec: SweepSpec) -> Draws:
    """The ``[random]`` draws (one empty draw without ranges)."""
    return Draws(spec)


@dataclass(frozen=True, slots=True)
class Point:
    """One point of a sweep."""

    point_id: int
    scenario: int
    law: str
    replicate: int
    seed: int
    params: dict[str, Any]


_LAYOUTS: dict[str, tuple[list[str], list[tuple[Any, ...]], Draws]] = {}


def _layout(spec: SweepSpec) -> tuple[list[str], list[tuple[Any, ...]], Draws]:
    """The grid's names and combinations and the random draws (cached per spec: a worker draws them once,
    then builds any task's points from their ids)."""
    key = spec.digest()
    if key not in _LAYOUTS:
        _LAYOUTS.clear()
        grid_names = list(spec.grid)
        combos = list(itertools.product(*spec.grid.values())) if grid_names else [()]
        _LAYOUTS[key] = (grid_names, combos, random_draws(spec))
    return _LAYOUTS[key]


def points(spec: SweepSpec, ids: Iterable[int] | None = None) -> list[Point]:
    """The points of a spec (all, or those with the given ids, in the order given)."""
    grid_names, combos, draws = _layout(spec)
    per_law = len(combos) * len(draws) * spec.seeds
    per_scenario = per_law * len(spec.laws)
    want = range(spec.n_points) if ids is None else ids
    out = []
    for pid in want:
        if not 0 <= pid < spec.n_points:
            raise ValueError(f"point id {pid} out of range 0..{spec.n_points - 1}")
        s, rest = divmod(pid, per_scenario)
        law, rest = divmod(rest, per_law)
        c, rest = divmod(rest, len(draws) * spec.seeds)
        d, rep = divmod(rest, spec.seeds)
        params = dict(zip(grid_names, combos[c], strict=True))
        params.update(draws[d])
        out.append(Point(int(pid), spec.scenarios[s], spec.laws[law], rep, point_seed(spec.seed, int(pid)),
                         params))
    return out
