"""Backend "physics": many points in one call of the C kernel (the laws on true positions).

A task's points are grouped by what needs a model of their own (geometry, force tables, coil resistivity
and electrical model, initial positions: a :class:`Model` each, cached per worker process); within a group
every other parameter only changes the kernel's per-run struct, so the whole group is one
``em_simulate_batch`` call. With ``[physics] electrical = true`` each run is recorded at every step instead
(no batch, no fast-forward: about 5x slower) and the coil currents give the peak current, the Joule energy
and each coil's temperature (first-order model of the config's ``[thermal]`` section, resistance at ambient).
"""

from __future__ import annotations

import copy
import ctypes as C
import dataclasses
import math
import time
from collections import OrderedDict
from typing import Any

import numpy as np
from emass.protocol.errors import ConfigError
from emass.sim_backend.physics import kernel as K
from emass.sim_backend.physics.config import SCENARIOS, MechanismConfig
from emass.sim_backend.physics.dynamics import ImprovedParams, LawSpec, Model, RunResult
from emass.sim_backend.physics.forces import coil_heat_capacity_j_per_k

from .results import empty_row, mechanism_mass_kg
from .spec import Point, SweepSpec

MODEL_KEYS_PREFIX = ("geometry.", "forces.")
MODEL_KEYS = ("drive.copper_resistivity_ohm_m", "drive.electrical", "mechanics.initial_deg")
_MODELS: OrderedDict[tuple, Model] = OrderedDict()
_MODEL_CACHE = 16


def _is_model_key(name: str) -> bool:
    return name.startswith(MODEL_KEYS_PREFIX) or name in MODEL_KEYS


def model_for(base: MechanismConfig, changes: tuple[tuple[str, Any], ...]) -> Model:
    """The (cached) model of ``base`` with the model-level ``changes`` (validated, cross-checks included)."""
    key = (id(base), changes)
    m = _MODELS.get(key)
    if m is None:
        m = Model(base.replace(**dict(changes)) if changes else base)
        _MODELS[key] = m
        while len(_MODELS) > _MODEL_CACHE:
            _MODELS.popitem(last=False)
    else:
        _MODELS.move_to_end(key)
    return m


def _fast_config(cfg: MechanismConfig, params: dict[str, Any]) -> MechanismConfig:
    """``cfg`` with per-run keys changed, without re-validating (the spec checked every value's range)."""
    by_section: dict[str, dict[str, Any]] = {}
    for name, v in params.items():
        section, _, key = name.partition(".")
        if section in ("law", "link") or _is_model_key(name):
            continue
        by_section.setdefault(section, {})[key] = v
    if not by_section:
        return cfg
    return dataclasses.replace(cfg, **{s: dataclasses.replace(getattr(cfg, s), **kv)
                                       for s, kv in by_section.items()})


# config and law keys that set one field of the kernel's per-run struct (as Model.run_struct does)
RUN_FIELDS = {
    "masses.magnet_mass_kg": "mass_kg", "mechanics.friction_coefficient": "mu",
    "mechanics.static_friction_ratio": "mu_static_ratio", "mechanics.damping_n_s_per_m": "b",
    "mechanics.gravity_m_s2": "g", "mechanics.force_scale": "force_scale",
    "simulation.settle_tolerance_m": "settle_tol_m", "drive.supply_voltage_v": "supply_v",
    "drive.switch_drop_v": "switch_drop_v", "law.brake_decel_m_s2": "brake_decel_m_s2",
    "law.switch_ahead_m": "switch_ahead_m", "law.hold_enter_m": "hold_enter_m",
    "law.hold_enter_v_m_s": "hold_enter_v", "law.hold_exit_m": "hold_exit_m", "law.dwell_s": "dwell_s",
}
_LIMITS = ("drive.max_current_a", "law.hold_current_a")  # i_max, and the holding current capped by it
_NO_RUN = ("masses.coils_and_tube_mass_kg", "masses.non_moving_mass_kg", "masses.drone_mass_kg",
           "drive.copper_temp_coeff_per_k")


def _no_run_effect(name: str) -> bool:
    """Keys the kernel does not read (they change only the row: CoG denominator, mass, thermal limits)."""
    return name in _NO_RUN or name.startswith(("thermal.", "sensors."))


def _apply_run_fields(run: K.Run, params: dict[str, Any]) -> None:
    """Set a copied base run's fields for the point's per-run keys (the fast path of run_struct)."""
    for name, v in params.items():
        field = RUN_FIELDS.get(name)
        if field is not None:
            setattr(run, field, v)
    if "drive.max_current_a" in params or "law.hold_current_a" in params:
        i_max = params.get("drive.max_current_a", run.i_max)
        hold = params.get("law.hold_current_a", ImprovedParams().hold_current_a)
        run.i_max = i_max
        run.hold_current_a = min(hold, i_max)


def coil_sets(scenario: int, n_coils: int = 32) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """The Section 3.4 coil sets of a scenario on a ring of ``n_coils``: each coil of the 32-coil set maps
    to the coil nearest its centre angle (repeats dropped); the identity for 32 coils."""
    sc = SCENARIOS[scenario]
    if n_coils == 32:
        return sc.coils
    out = []
    for s in sc.coils:
        mapped: list[int] = []
        for c in s:
            j = int(round(c * 11.25 * n_coils / 360.0)) % n_coils
            if j not in mapped:
                mapped.append(j)
        out.append(tuple(mapped))
    return out[0], out[1]


def law_for(kind: str, scenario: int, params: dict[str, Any], n_coils: int = 32) -> LawSpec:
    sc = SCENARIOS[scenario]
    tuning = {k[4:]: v for k, v in params.items() if k.startswith("law.")}
    dwell = tuning.pop("dwell_s", 1.0)
    return LawSpec(kind, coil_sets(scenario, n_coils), sc.targets_deg, dwell_s=dwell,
                   improved=ImprovedParams(**tuning))


_BASES: dict[str, MechanismConfig] = {}


def _base_config(spec: SweepSpec) -> MechanismConfig:
    key = spec.digest()
    if key not in _BASES:
        _BASES.clear()
        _BASES[key] = spec.config()
    return _BASES[key]


def run_points(spec: SweepSpec, pts: list[Point]) -> list[dict[str, Any]]:
    """Rows (see :mod:`.results`) of the given points, in the order given."""
    base = _base_config(spec)
    groups: dict[tuple, list[int]] = {}
    for k, p in enumerate(pts):
        mkey = tuple(sorted((n, v) for n, v in p.params.items() if _is_model_key(n)))
        groups.setdefault((mkey, p.law, p.scenario), []).append(k)
    rows: list[dict[str, Any] | None] = [None] * len(pts)
    for (mkey, law_kind, scenario), idx in groups.items():
        t0 = time.perf_counter()
        try:
            model = model_for(base, mkey)
        except (ConfigError, ValueError) as exc:
            for k in idx:
                rows[k] = _error_row(spec, pts[k], base, f"invalid: {exc}")
            continue
        runs: list[tuple[int, K.Run, MechanismConfig]] = []
        base_run = None
        for k in idx:
            p = pts[k]
            try:
                fast = all(_is_model_key(n) or n in RUN_FIELDS or n in _LIMITS or _no_run_effect(n)
                           for n in p.params)
                cfg = _fast_config(model.cfg, p.params) if any(
                    n.startswith(("masses.", "thermal.")) for n in p.params) else model.cfg
                if fast:
                    if base_run is None:
                        view = copy.copy(model)
                        law0 = law_for(law_kind, scenario, {}, model.cfg.geometry.n_coils)
                        base_run = view.run_struct(law0, spec.duration_s)
                    run = K.Run.from_buffer_copy(base_run)
                    _apply_run_fields(run, p.params)
                else:
                    view = copy.copy(model)
                    view.cfg = _fast_config(model.cfg, p.params)
                    run = view.run_struct(law_for(law_kind, scenario, p.params, model.cfg.geometry.n_coils),
                                          spec.duration_s)
            except (ConfigError, ValueError, TypeError) as exc:
                rows[k] = _error_row(spec, p, model.cfg, f"invalid: {exc}")
                continue
            runs.append((k, run, cfg))
        if spec.electrical:
            results = [_recorded(model, run, cfg) for _, run, cfg in runs]
        else:
            results = [(r, None) for r in _batch(model, [run for _, run, _ in runs])]
        wall = (time.perf_counter() - t0) / max(1, len(idx))
        for (k, _run, cfg), (res, elec) in zip(runs, results, strict=True):
            rows[k] = _row(spec, pts[k], cfg, res, elec, wall)
    return [r for r in rows if r is not None]


def _batch(model: Model, runs: list[K.Run]) -> list[RunResult]:
    n = len(runs)
    if n == 0:
        return []
    arr = (K.Run * n)()
    states = (K.State * n)()
    st0 = model.initial_state()
    size_r, size_s = C.sizeof(K.Run), C.sizeof(K.State)
    for k, run in enumerate(runs):
        C.memmove(C.addressof(arr) + k * size_r, C.addressof(run), size_r)
        C.memmove(C.addressof(states) + k * size_s, C.addressof(st0), size_s)
    model.lib.em_simulate_batch(C.byref(model.handle.struct), arr, states, n)
    return [model.result(arr[k], states[k]) for k in range(n)]


_REC_BUFFERS: dict[tuple[int, int], np.ndarray] = {}


def _record_buffer(rows: int, width: int) -> np.ndarray:
    """A record array reused across runs: Dask's nanny sets MALLOC_TRIM_THRESHOLD_ low, so a fresh 4 MB
    array per run costs its page faults every time (measured 3x slower)."""
    buf = _REC_BUFFERS.get((rows, width))
    if buf is None:
        _REC_BUFFERS.clear()
        buf = _REC_BUFFERS[(rows, width)] = np.empty((rows, width))
    return buf


def _recorded(model: Model, run: K.Run, cfg: MechanismConfig) -> tuple[RunResult, dict[str, float]]:
    """One run recorded at every step: the motion result and the electrical figures."""
    run.record_every = 1
    n = int(run.n_steps)
    rec = _record_buffer(n, K.REC_FIXED + cfg.geometry.n_coils)
    st = model.initial_state()
    rows = model.lib.em_simulate(C.byref(model.handle.struct), C.byref(run), C.byref(st),
                                 rec.ctypes.data_as(C.POINTER(C.c_double)), n)
    cur = rec[:rows, K.REC_FIXED:]
    return model.result(run, st), electrical_figures(cur, run.dt, model.coil_r_ohm, cfg)


def electrical_figures(currents: np.ndarray, dt: float, r_ohm: float,
                       cfg: MechanismConfig) -> dict[str, float]:
    """Peak |current|, Joule energy and peak coil temperature of a run's currents (rows = steps, each held
    for ``dt``). The currents are cut into intervals of constant currents; over each, every coil's
    temperature follows the exact first-order response (``[thermal]``: T_ss = ambient + R_th P, time
    constant R_th C); a coil's peak is at the end of an interval."""
    th = cfg.thermal
    if not currents.size:
        return {"peak_current_a": 0.0, "energy_j": 0.0, "peak_coil_temp_c": th.ambient_c}
    sub = currents[:, np.flatnonzero(np.count_nonzero(currents, axis=0))]  # the coils ever energised
    if not sub.shape[1]:
        return {"peak_current_a": 0.0, "energy_j": 0.0, "peak_coil_temp_c": th.ambient_c}
    starts = np.concatenate(([0], np.flatnonzero(np.any(sub[1:] != sub[:-1], axis=1)) + 1))
    dur = np.diff(np.append(starts, len(sub))) * dt
    seg = sub[starts]
    power = seg * seg * r_ohm  # W per coil, per interval
    rth = th.thermal_resistance_k_per_w
    tau = rth * coil_heat_capacity_j_per_k(cfg.geometry)
    decay = np.exp(-dur / tau)
    ss = rth * power
    t_end = np.cumsum(dur)
    if t_end[-1] / tau < 50.0:
        # x_n = a_n x_(n-1) + b_n in closed form: x_n = e^(-T_n/tau) sum_(j<=n) b_j e^(T_j/tau)
        grow = np.exp(t_end / tau)[:, None]
        rise = np.cumsum(ss * (1.0 - decay)[:, None] * grow, axis=0) / grow
        peak = float(rise.max())
    else:  # a run much longer than the coil's time constant: step through the intervals
        x = np.zeros(seg.shape[1])
        peak = 0.0
        for k in range(len(seg)):
            x = ss[k] + (x - ss[k]) * decay[k]
            peak = max(peak, float(x.max()))
    return {
        "peak_current_a": float(np.abs(seg).max()),
        "energy_j": float((power.sum(axis=1) * dur).sum()),
        "peak_coil_temp_c": float(th.ambient_c + peak),
    }


def _error_row(spec: SweepSpec, p: Point, cfg: MechanismConfig, error: str) -> dict[str, Any]:
    row = empty_row(spec, p)
    row.update(status="invalid", error=error[:500], mechanism_mass_kg=mechanism_mass_kg(cfg))
    return row


def _row(spec: SweepSpec, p: Point, cfg: MechanismConfig, res: RunResult, elec: dict[str, float] | None,
         wall_s: float) -> dict[str, Any]:
    row = empty_row(spec, p)
    settle = res.settle_s()
    r = cfg.geometry.radius_m
    a, b = (math.radians(x) for x in res.final_deg)
    m1 = cfg.masses.magnet_mass_kg
    tot = cfg.total_mass_kg
    target = SCENARIOS[p.scenario].targets_deg
    err = [abs((res.final_deg[j] - target[j] + 180.0) % 360.0 - 180.0) for j in range(2)]
    faults = []
    if elec is not None and elec["peak_coil_temp_c"] > cfg.thermal.max_coil_temperature_c:
        faults.append("OVER_TEMPERATURE")
    row.update(
        status="settled" if settle is not None else "not_settled",
        settle_time_s=settle,
        final_deg_1=res.final_deg[0], final_deg_2=res.final_deg[1],
        final_error_deg=max(err),
        cog_x_m=m1 * r * (math.sin(a) + math.sin(b)) / tot,
        cog_y_m=m1 * r * (math.cos(a) + math.cos(b)) / tot,
        overshoot_deg=math.degrees(max(res.max_overshoot_m) / r),
        contacts=res.contacts,
        faults=",".join(faults),
        mechanism_mass_kg=mechanism_mass_kg(cfg),
        wall_s=wall_s,
    )
    row["cog_shift_m"] = math.hypot(row["cog_x_m"], row["cog_y_m"])
    if elec is not None:
        row.update(elec)
    return row
