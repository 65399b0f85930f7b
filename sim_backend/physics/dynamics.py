"""Simulation runs of the mechanism: law specification, one run with records, batches of variants.

The integration itself is the C kernel (``kernel.c``, described there: semi-implicit Euler with
Moreau-type stick-slip on eq. 3, eqs. 4-7 for the normal force, fixed step ``simulation.dt_s``). This module
turns a :class:`~.config.MechanismConfig` and a :class:`LawSpec` into kernel structs and the kernel's output
into :class:`RunResult`.
"""

from __future__ import annotations

import ctypes as C
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from emass.protocol.errors import ConfigError

from . import kernel as K
from .config import POLARITY, MechanismConfig, wrap_deg
from .forces import coil_resistance_ohm, coil_self_inductance_h, tables_for_config

LAW_CODES = {"external": K.LAW_EXTERNAL, "eq11": K.LAW_EQ11, "eq12": K.LAW_EQ12, "eq13": K.LAW_EQ13,
             "stepping": K.LAW_STEPPING, "improved": K.LAW_IMPROVED}

# Settle time needs the run to continue at least this long after the last excursion.
SETTLE_WINDOW_S = 1.0


@dataclass(frozen=True)
class ImprovedParams:
    """Tuning of the kernel's improved law (kernel.c law_improved)."""

    brake_decel_m_s2: float = 9.0
    switch_ahead_m: float = 0.003
    hold_enter_m: float = 0.001
    hold_enter_v_m_s: float = 0.05
    hold_exit_m: float = 0.004
    # Holding current: below the coil's largest continuous current (6.2 A with the default thermal figures,
    # reproduce.thermal_limits) and still ~0.07 N of restoring force at 1 mm, > repulsion + friction.
    hold_current_a: float = 4.0


@dataclass(frozen=True)
class LawSpec:
    """Which control law drives the coils, over which coil sets (0-based), towards which targets."""

    kind: str
    coil_sets: tuple[tuple[int, ...], tuple[int, ...]] = ((), ())
    targets_deg: tuple[float, float] = (0.0, 0.0)
    dwell_s: float = 1.0
    improved: ImprovedParams = ImprovedParams()
    external_currents_a: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in LAW_CODES:
            raise ConfigError(f"law kind {self.kind!r} is not one of {', '.join(LAW_CODES)}")
        for s in self.coil_sets:
            if len(s) > K.MAX_SET:
                raise ConfigError(f"coil set of {len(s)} coils exceeds {K.MAX_SET}")
        if self.kind == "stepping" and self.dwell_s <= 0:
            raise ConfigError(f"stepping law: dwell_s must be > 0, got {self.dwell_s}")


@dataclass
class RunResult:
    """Outcome of one run; ``record`` holds time series when recording was asked for."""

    duration_s: float
    final_deg: tuple[float, float]
    final_velocity_m_s: tuple[float, float]
    last_out_s: tuple[float, float]
    max_overshoot_m: tuple[float, float]
    contacts: int
    n_magnets: int
    record: dict[str, np.ndarray] = field(default_factory=dict)

    def settle_s(self, magnet: int | None = None) -> float | None:
        """Last instant out of the settle band (per magnet, or the later of both); None if not settled."""
        idx = range(self.n_magnets) if magnet is None else [magnet]
        worst = 0.0
        for j in idx:
            t = self.last_out_s[j]
            if self.duration_s - t < SETTLE_WINDOW_S - 1e-12:
                return None
            worst = max(worst, t)
        return worst


class Model:
    """Everything the kernel needs that depends only on the config (tables, coil constants)."""

    def __init__(self, cfg: MechanismConfig) -> None:
        self.cfg = cfg
        g = cfg.geometry
        self.tables = tables_for_config(cfg)
        t = self.tables
        self.handle = K.TablesHandle(t.f_n_per_a, t.z0_m, t.dz_m, t.repulsion_n, t.d0_m, t.dd_m, t.support_m,
                                     g.n_coils, g.radius_m)
        self.coil_r_ohm = coil_resistance_ohm(g, cfg.drive.copper_resistivity_ohm_m)
        self.coil_l_h = coil_self_inductance_h(g) if cfg.drive.electrical == "rl" else 1e-5
        self.lib = K.lib()

    def deg_to_m(self, deg: float) -> float:
        return math.radians(deg) * self.cfg.geometry.radius_m

    def m_to_deg(self, s: float) -> float:
        return math.degrees(s / self.cfg.geometry.radius_m)

    def run_struct(self, law: LawSpec, duration_s: float, n_magnets: int = 2,
                   initial_deg: Sequence[float] | None = None, record_every: int = 0) -> K.Run:
        cfg = self.cfg
        g = cfg.geometry
        if n_magnets not in (1, 2):
            raise ConfigError(f"n_magnets must be 1 or 2, got {n_magnets}")
        if duration_s <= 0:
            raise ConfigError(f"duration_s must be > 0, got {duration_s}")
        r = K.Run()
        r.mass_kg = cfg.masses.magnet_mass_kg
        r.mu = cfg.mechanics.friction_coefficient
        r.mu_static_ratio = cfg.mechanics.static_friction_ratio
        r.b = cfg.mechanics.damping_n_s_per_m
        r.g = cfg.mechanics.gravity_m_s2
        r.force_scale = cfg.mechanics.force_scale
        r.clearance_m = 0.5 * (g.tube_inner_diameter_m - g.magnet_diameter_m)
        r.magnet_length_m = g.magnet_length_m
        r.n_magnets = n_magnets
        r.polarity[0], r.polarity[1] = POLARITY
        r.i_max = cfg.drive.max_current_a
        r.coupling = 0 if cfg.drive.coupling == "machine" else 1
        r.driver = 0 if cfg.drive.driver == "bidirectional" else 1
        r.electrical = 0 if cfg.drive.electrical == "ideal" else 1
        for c in range(g.n_coils):
            r.coil_r_ohm[c] = self.coil_r_ohm
        r.coil_r_nominal_ohm = self.coil_r_ohm
        r.coil_l_h = self.coil_l_h
        r.supply_v = cfg.drive.supply_voltage_v
        r.switch_drop_v = cfg.drive.switch_drop_v
        r.law = LAW_CODES[law.kind]
        init = tuple(initial_deg) if initial_deg is not None else cfg.mechanics.initial_deg
        for j in range(2):
            cs = law.coil_sets[j] if j < len(law.coil_sets) else ()
            r.set_len[j] = len(cs)
            for n, c in enumerate(cs):
                if not 0 <= c < g.n_coils:
                    raise ConfigError(f"coil index {c} out of range 0..{g.n_coils - 1}")
                r.set[j][n] = c
            r.target_m[j] = self.deg_to_m(law.targets_deg[j])
            r.travel_dir[j] = 1.0 if wrap_deg(law.targets_deg[j] - init[j]) >= 0 else -1.0
        r.dead_band_m = self.deg_to_m(cfg.dead_band_deg)
        r.dwell_s = law.dwell_s
        ip = law.improved
        r.brake_decel_m_s2 = ip.brake_decel_m_s2
        r.switch_ahead_m = ip.switch_ahead_m
        r.hold_enter_m = ip.hold_enter_m
        r.hold_enter_v = ip.hold_enter_v_m_s
        r.hold_exit_m = ip.hold_exit_m
        r.hold_current_a = min(ip.hold_current_a, cfg.drive.max_current_a)
        for c, i in enumerate(law.external_currents_a[: g.n_coils]):
            r.ext_current[c] = float(i)
        r.dt = cfg.simulation.dt_s
        r.n_steps = int(round(duration_s / cfg.simulation.dt_s))
        r.settle_tol_m = cfg.simulation.settle_tolerance_m
        r.record_every = record_every
        return r

    def initial_state(self, initial_deg: Sequence[float] | None = None) -> K.State:
        init = tuple(initial_deg) if initial_deg is not None else self.cfg.mechanics.initial_deg
        st = K.State()
        for j in range(2):
            st.s[j] = self.deg_to_m(init[j] if j < len(init) else init[0] + 180.0)
            st.stuck[j] = 1
        return st

    def result(self, run: K.Run, st: K.State, record: dict[str, np.ndarray] | None = None) -> RunResult:
        n = run.n_magnets
        final = tuple(self.m_to_deg(st.s[j]) % 360.0 for j in range(2))
        return RunResult(
            duration_s=run.n_steps * run.dt,
            final_deg=final,  # type: ignore[arg-type]
            final_velocity_m_s=(st.v[0], st.v[1]),
            last_out_s=(st.last_out_t[0], st.last_out_t[1]),
            max_overshoot_m=(st.max_overshoot_m[0], st.max_overshoot_m[1]),
            contacts=int(st.contacts),
            n_magnets=n,
            record=record or {},
        )

    def simulate(self, law: LawSpec, duration_s: float, *, n_magnets: int = 2,
                 initial_deg: Sequence[float] | None = None, record_dt_s: float | None = None) -> RunResult:
        """One run from rest; with ``record_dt_s`` the time series are returned in ``result.record``."""
        every = 0
        if record_dt_s is not None:
            every = max(1, int(round(record_dt_s / self.cfg.simulation.dt_s)))
        run = self.run_struct(law, duration_s, n_magnets, initial_deg, every)
        st = self.initial_state(initial_deg)
        rec_arr = None
        rows_cap = 0
        if every:
            rows_cap = run.n_steps // every + 1
            width = K.REC_FIXED + self.cfg.geometry.n_coils
            rec_arr = np.zeros((rows_cap, width))
        ptr = rec_arr.ctypes.data_as(C.POINTER(C.c_double)) if rec_arr is not None else None
        rows = self.lib.em_simulate(C.byref(self.handle.struct), C.byref(run), C.byref(st), ptr, rows_cap)
        record = None
        if rec_arr is not None:
            record = _split_record(rec_arr[:rows], self.cfg.geometry.radius_m)
        return self.result(run, st, record)

    def simulate_batch(self, law: LawSpec, duration_s: float, variants: Sequence[dict[str, float]], *,
                       n_magnets: int = 2) -> list[RunResult]:
        """Many independent runs in one kernel call; each variant overrides Run fields by name
        (``force_scale``, ``mu``, ``b``, ``mass_kg``, ``i_max``, ``brake_decel_m_s2``...)."""
        base = self.run_struct(law, duration_s, n_magnets)
        n = len(variants)
        runs = (K.Run * n)()
        states = (K.State * n)()
        st0 = self.initial_state()
        size_r, size_s = C.sizeof(K.Run), C.sizeof(K.State)
        names = {f[0] for f in K.Run._fields_}
        for k, var in enumerate(variants):
            C.memmove(C.addressof(runs) + k * size_r, C.addressof(base), size_r)
            C.memmove(C.addressof(states) + k * size_s, C.addressof(st0), size_s)
            for key, val in var.items():
                if key not in names:
                    raise ConfigError(f"batch variant key {key!r} is not a run parameter")
                setattr(runs[k], key, val)
        self.lib.em_simulate_batch(C.byref(self.handle.struct), runs, states, n)
        return [self.result(runs[k], states[k]) for k in range(n)]


def _split_record(a: np.ndarray, radius_m: float) -> dict[str, np.ndarray]:
    out = {"t_s": a[:, 0]}
    for j in range(2):
        out[f"s{j + 1}_m"] = a[:, 1 + j]
        out[f"angle{j + 1}_deg"] = np.degrees(a[:, 1 + j] / radius_m) % 360.0
        out[f"v{j + 1}_m_s"] = a[:, 3 + j]
        out[f"a{j + 1}_m_s2"] = a[:, 5 + j]
        out[f"f_coil{j + 1}_n"] = a[:, 7 + j]
        out[f"f_friction{j + 1}_n"] = a[:, 9 + j]
        out[f"f_damping{j + 1}_n"] = a[:, 11 + j]
        out[f"f_repulsion{j + 1}_n"] = a[:, 13 + j]
        out[f"f_normal{j + 1}_n"] = a[:, 15 + j]
    out["currents_a"] = a[:, K.REC_FIXED:]
    return out

