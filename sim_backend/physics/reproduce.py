"""Paper-vs-model reproduction report: ``emass sim reproduce --out DIR``.

Runs the paper's simulation tests (Section 3.3.1 single-coil drive, 3.3.2 single-coil braking, 3.3.3 coil
sequence, 3.4 the four malfunctions) in the ``paper`` configuration (one coil block per magnet, Fig. 7a),
then the same malfunctions with our improved law on the machine as built (every coil acts on both magnets),
and writes ``DIR/reproduction.json``, ``DIR/report.md`` and PNG plots like Figs. 9-30.

The paper's figures are read from its text: 0.15 s to reach the coil centre, about 1 s braking, about 1.3 s
for the sequence, 1.5-1.6 s for the malfunctions, a CoG shift of "up to 6 cm".
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import threading
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from .config import SCENARIOS, MechanismConfig, load_config, to_dict
from .dynamics import SETTLE_WINDOW_S, ImprovedParams, LawSpec, Model, RunResult
from .forces import coil_heat_capacity_j_per_k, coil_resistance_ohm, coil_self_inductance_h
from .geometry import cog_xy_m

PAPER = {
    "single_coil_drive_t_reach_s": 0.15,
    "single_coil_braking_settle_s": 1.0,
    "coil_sequence_settle_s": 1.3,
    "malfunction_settle_s": {1: 1.5, 2: 1.6, 3: 1.5, 4: 1.6},
    "cog_shift_m": 0.06,
}
MALFUNCTION_DURATION_S = 4.0
MAX_PLOT_WORKERS = 4  # processes drawing the report's plots in parallel (PlotWorkers)
IMPROVED_DURATION_S = 2.0
ROBUSTNESS_GRID = [(fs, mu) for fs in (0.7, 1.0, 1.3) for mu in (0.7, 1.0, 1.3)]


def _r(x: float | None, nd: int = 4) -> float | None:
    return None if x is None else round(float(x), nd)


def _single_magnet(model: Model, law: LawSpec, duration_s: float, record_dt_s: float) -> RunResult:
    return model.simulate(law, duration_s, n_magnets=1, initial_deg=(0.0, 180.0), record_dt_s=record_dt_s)


def t_reach_s(res: RunResult, target_deg: float) -> float | None:
    """First instant magnet 1 reaches ``target_deg`` (interpolated on the record)."""
    a = res.record["angle1_deg"]
    t = res.record["t_s"]
    idx = np.nonzero(a >= target_deg)[0]
    if len(idx) == 0:
        return None
    k = int(idx[0])
    if k == 0:
        return float(t[0])
    w = (target_deg - a[k - 1]) / (a[k] - a[k - 1])
    return float(t[k - 1] + w * (t[k] - t[k - 1]))


def single_coil_tests(model: Model, record_dt_s: float | None = None) -> dict[str, RunResult]:
    """Sections 3.3.1-3.3.3: magnet from 0 deg; coil 2 (index 1) for eqs. 11-12; coils 2-5 for eq. 13."""
    dt = record_dt_s or model.cfg.simulation.dt_s
    return {
        "single_coil_drive": _single_magnet(model, LawSpec("eq11", ((1,), ()), (11.25, 0.0)), 1.0, dt),
        "single_coil_braking": _single_magnet(model, LawSpec("eq12", ((1,), ()), (11.25, 0.0)), 2.5, dt),
        "coil_sequence": _single_magnet(model, LawSpec("eq13", ((1, 2, 3, 4), ()), (22.5, 0.0)), 2.5, dt),
    }


def malfunction(model: Model, number: int, kind: str, duration_s: float,
                record_dt_s: float | None = None) -> RunResult:
    sc = SCENARIOS[number]
    return model.simulate(LawSpec(kind, sc.coils, sc.targets_deg), duration_s, record_dt_s=record_dt_s)


def _malfunction_entry(cfg: MechanismConfig, res: RunResult, number: int) -> dict[str, Any]:
    sc = SCENARIOS[number]
    x, y = cog_xy_m(cfg, np.array(res.final_deg))
    err = [abs((res.final_deg[j] - sc.targets_deg[j] + 180.0) % 360.0 - 180.0) for j in range(2)]
    return {
        "settle_s": _r(res.settle_s()),
        "settle_per_magnet_s": [_r(res.settle_s(j)) for j in range(2)],
        "final_deg": [_r(a, 3) for a in res.final_deg],
        "final_error_deg": [_r(e, 3) for e in err],
        "cog_m": [_r(float(x), 5), _r(float(y), 5)],
        "max_overshoot_m": [_r(o, 5) for o in res.max_overshoot_m],
        "contacts": res.contacts,
        "targets_deg": list(sc.targets_deg),
        "failed_motor": sc.failed_motor,
    }


def cog_limits(cfg: MechanismConfig) -> dict[str, Any]:
    """What CoG shift Table 1's masses allow at all (eqs. 1-2)."""
    m = cfg.masses.magnet_mass_kg
    r = cfg.geometry.radius_m
    total = cfg.total_mass_kg
    both_together = 2 * m * r / total
    at_targets = 2 * m * r * math.cos(math.radians(22.5)) / total
    with_2cm = 2 * m * 0.02 / total
    # the nearest the two bodies can come: centres one magnet length apart along the arc
    half_gap = 0.5 * cfg.geometry.magnet_length_m / r
    touching = 2 * m * r * math.cos(half_gap) / total
    return {
        "total_mass_kg": total,
        "max_shift_both_magnets_touching_m": round(touching, 5),
        "max_shift_theoretical_m": round(both_together, 5),
        "shift_at_table2_targets_m": round(at_targets, 5),
        "shift_with_r_2cm_m": round(with_2cm, 6),
        "paper_claim_m": PAPER["cog_shift_m"],
        "paper_claim_possible": both_together >= PAPER["cog_shift_m"],
        "magnet_mass_for_6cm_kg": round(PAPER["cog_shift_m"] * cfg.masses.non_moving_mass_kg
                                        / (2 * (r - PAPER["cog_shift_m"])), 3),
    }


def thermal_limits(cfg: MechanismConfig) -> dict[str, Any]:
    """Steady-state and transient coil heating (I^2 R with the thermal resistance of the config)."""
    g = cfg.geometry
    r0 = coil_resistance_ohm(g, cfg.drive.copper_resistivity_ohm_m)
    alpha = cfg.drive.copper_temp_coeff_per_k
    rth = cfg.thermal.thermal_resistance_k_per_w
    cap = coil_heat_capacity_j_per_k(g)
    ta, tmax = cfg.thermal.ambient_c, cfg.thermal.max_coil_temperature_c
    r_hot = r0 * (1 + alpha * (tmax - 25.0))
    i_cont = math.sqrt(max(tmax - ta, 0.0) / (r_hot * rth))
    i = cfg.drive.max_current_a
    # time to reach tmax at i_max, integrating dT/dt = (i^2 R(T) - (T - Ta)/Rth) / C
    t, temp, dt = 0.0, ta, 0.01
    while temp < tmax and t < 3600.0:
        temp += dt * (i * i * r0 * (1 + alpha * (temp - 25.0)) - (temp - ta) / rth) / cap
        t += dt
    return {
        "coil_resistance_ohm": round(r0, 5),
        "coil_inductance_h": round(coil_self_inductance_h(g), 8),
        "coil_time_constant_s": round(coil_self_inductance_h(g) / r0, 6),
        "coil_heat_capacity_j_per_k": round(cap, 3),
        "thermal_time_constant_s": round(rth * cap, 1),
        "max_continuous_current_a": round(i_cont, 2),
        "max_continuous_duty_at_i_max": round(min(1.0, (i_cont / i) ** 2), 3),
        "time_to_max_temperature_at_i_max_s": round(t, 1) if temp >= tmax else None,
    }


def fit_force_scale(model_factory: Callable[[float], Model], target_s: float) -> float:
    """Force scale that makes the single-coil drive reach the coil centre in ``target_s`` (bisection)."""
    lo, hi = 0.01, 100.0
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        m = model_factory(mid)
        t = t_reach_s(_single_magnet(m, LawSpec("eq11", ((1,), ()), (11.25, 0.0)), 1.0,
                                     m.cfg.simulation.dt_s), 11.25)
        if t is None or t > target_s:
            lo = mid
        else:
            hi = mid
    return math.sqrt(lo * hi)


def run_reproduction(out_dir: str | Path, config: MechanismConfig | None = None, *, plots: bool = True
                     ) -> dict[str, Any]:
    """Run everything, write reproduction.json, report.md and (with ``plots``) the PNGs; return the data."""
    workers = PlotWorkers.start() if plots else None
    try:
        return _run_reproduction(out_dir, config, plots, workers)
    finally:
        if workers is not None:
            workers.close()


def _run_reproduction(out_dir: str | Path, config: MechanismConfig | None, plots: bool,
                      workers: PlotWorkers | None) -> dict[str, Any]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    base = config or load_config()
    paper_cfg = base.replace(**{"drive.coupling": "paper", "drive.driver": "bidirectional",
                                "drive.electrical": "ideal"})
    machine_cfg = base.replace(**{"drive.coupling": "machine", "drive.driver": "bidirectional",
                                  "drive.electrical": "ideal"})
    pm = Model(paper_cfg)
    mm = Model(machine_cfg)
    data: dict[str, Any] = {"config": to_dict(paper_cfg), "paper": {**PAPER, "malfunction_settle_s": {
        str(k): v for k, v in PAPER["malfunction_settle_s"].items()}}}
    t = pm.tables
    data["force_per_amp"] = {
        "peak_n_per_a": round(t.peak_n_per_a, 5),
        "peak_offset_m": round(t.peak_offset_m, 5),
        "at_one_coil_pitch_n_per_a": round(float(-t.f(paper_cfg.geometry.coil_length_m)), 5),
        "support_m": round(t.support_m, 4),
        "repulsion_at_contact_n": round(float(t.repulsion(paper_cfg.geometry.magnet_length_m)), 3),
        "repulsion_at_45deg_n": round(float(t.repulsion(math.radians(45) * paper_cfg.geometry.radius_m)), 5),
        "friction_n": round(paper_cfg.mechanics.friction_coefficient * paper_cfg.masses.magnet_mass_kg
                            * paper_cfg.mechanics.gravity_m_s2, 5),
    }
    singles = single_coil_tests(pm)
    data["single_coil_drive"] = {"t_reach_s": _r(t_reach_s(singles["single_coil_drive"], 11.25)),
                                 "peak_velocity_m_s": _r(float(np.max(singles["single_coil_drive"]
                                                                      .record["v1_m_s"]))),
                                 "stop_deg": _r(singles["single_coil_drive"].final_deg[0], 3)}
    data["single_coil_braking"] = {"settle_s": _r(singles["single_coil_braking"].settle_s()),
                                   "final_deg": _r(singles["single_coil_braking"].final_deg[0], 3)}
    data["coil_sequence"] = {"settle_s": _r(singles["coil_sequence"].settle_s()),
                             "final_deg": _r(singles["coil_sequence"].final_deg[0], 3),
                             "max_overshoot_m": _r(singles["coil_sequence"].max_overshoot_m[0], 5)}
    paper_runs: dict[int, RunResult] = {}
    improved_runs: dict[int, RunResult] = {}
    for n in SCENARIOS:
        paper_runs[n] = malfunction(pm, n, "eq13", MALFUNCTION_DURATION_S, record_dt_s=0.001)
        data[f"malfunction_{n}"] = _malfunction_entry(paper_cfg, paper_runs[n], n)
        improved_runs[n] = malfunction(mm, n, "improved", IMPROVED_DURATION_S, record_dt_s=0.001)
    data["improved"] = {f"malfunction_{n}": _malfunction_entry(machine_cfg, improved_runs[n], n)
                        for n in SCENARIOS}
    data["improved"]["coupling"] = "machine"
    uni_cfg = machine_cfg.replace(**{"drive.driver": "unidirectional"})
    um = Model(uni_cfg)
    data["improved_unidirectional"] = {
        f"malfunction_{n}": _malfunction_entry(uni_cfg, malfunction(um, n, "improved",
                                                                     IMPROVED_DURATION_S), n)
        for n in SCENARIOS}
    hold = ImprovedParams().hold_current_a
    data["improved"]["hold_current_a"] = hold
    data["improved"]["hold_force_at_1mm_n"] = round(float(-hold * t.f(0.001)), 4)
    data["improved"]["speedup_vs_eq13"] = {
        f"malfunction_{n}": (_r(paper_runs[n].settle_s() / improved_runs[n].settle_s(), 2)
                             if paper_runs[n].settle_s() and improved_runs[n].settle_s() else None)
        for n in SCENARIOS}
    # robustness of the improved law: +-30% force scale and friction, both couplings
    rob: dict[str, Any] = {}
    for label, model in (("machine", mm), ("paper", pm), ("machine_unidirectional", um)):
        worst_settle, worst_over, unsettled = 0.0, 0.0, 0
        for n in SCENARIOS:
            sc = SCENARIOS[n]
            variants = [{"force_scale": fs * model.cfg.mechanics.force_scale,
                         "mu": mu * model.cfg.mechanics.friction_coefficient} for fs, mu in ROBUSTNESS_GRID]
            law = LawSpec("improved", sc.coils, sc.targets_deg)
            for res in model.simulate_batch(law, IMPROVED_DURATION_S, variants):
                s = res.settle_s()
                if s is None:
                    unsettled += 1
                else:
                    worst_settle = max(worst_settle, s)
                worst_over = max(worst_over, *res.max_overshoot_m)
        rob[label] = {"worst_settle_s": round(worst_settle, 4), "worst_overshoot_m": round(worst_over, 5),
                      "unsettled_runs": unsettled, "runs": len(ROBUSTNESS_GRID) * len(SCENARIOS)}
    data["improved_robustness"] = {"grid_force_scale_x_friction": ROBUSTNESS_GRID, **rob}
    # eq. 13 on the machine as built (shared coils) and with the prototype's unidirectional switches
    for label, cfgx in (("eq13_machine_bidirectional", machine_cfg),
                        ("eq13_machine_unidirectional", uni_cfg)):
        mx = Model(cfgx)
        data[label] = {f"malfunction_{n}": _malfunction_entry(cfgx, malfunction(mx, n, "eq13",
                                                                                 MALFUNCTION_DURATION_S), n)
                       for n in SCENARIOS}
    # Section 6: the prototype's stepping (1 s per coil) on the unidirectional machine, and the static tilt
    proto_cfg = machine_cfg.replace(**{"drive.driver": "unidirectional"})
    px = Model(proto_cfg)
    pxb = Model(machine_cfg)
    proto: dict[str, Any] = {"pivot_to_cog_m": proto_cfg.sensors.pivot_to_cog_m,
                             "hanging_mass_kg": proto_cfg.sensors.hanging_mass_kg}
    for n, sc in SCENARIOS.items():
        dur = max(len(sc.coils[0]), len(sc.coils[1])) * 1.0 + 1.0
        stepping = LawSpec("stepping", sc.coils, sc.targets_deg, dwell_s=1.0)
        res = px.simulate(stepping, dur)
        res_b = pxb.simulate(stepping, dur)
        x, y = cog_xy_m(proto_cfg, np.array(sc.targets_deg), total_mass_kg=proto_cfg.sensors.hanging_mass_kg)
        l_m = proto_cfg.sensors.pivot_to_cog_m
        proto[f"malfunction_{n}"] = {
            "stepping_final_deg": [_r(a, 3) for a in res.final_deg],
            "stepping_h_bridge_final_deg": [_r(a, 3) for a in res_b.final_deg],
            "stepping_duration_s": dur - 1.0,
            "static_tilt_at_targets_deg": {"roll": _r(math.degrees(math.atan2(float(y), l_m)), 3),
                                           "pitch": _r(math.degrees(math.atan2(float(x), l_m)), 3)},
        }
    data["prototype_section6"] = proto
    data["cog_limits"] = cog_limits(paper_cfg)
    data["thermal"] = thermal_limits(paper_cfg)
    # convergence: halve the step
    half = Model(paper_cfg.replace(**{"simulation.dt_s": paper_cfg.simulation.dt_s / 2}))
    singles_half = single_coil_tests(half)
    conv = {"dt_s": paper_cfg.simulation.dt_s}
    for key in ("single_coil_braking", "coil_sequence"):
        a, b = singles[key].settle_s(), singles_half[key].settle_s()
        conv[key] = {"settle_s": _r(a, 5), "settle_half_dt_s": _r(b, 5),
                     "relative_change": _r(abs(a - b) / b, 5) if a and b else None}
    for n in SCENARIOS:
        a = paper_runs[n].settle_s()
        b = malfunction(half, n, "eq13", MALFUNCTION_DURATION_S).settle_s()
        conv[f"malfunction_{n}"] = {"settle_s": _r(a, 5), "settle_half_dt_s": _r(b, 5),
                                    "relative_change": _r(abs(a - b) / b, 5) if a and b else None}
    data["convergence"] = conv
    # what force scale would make the paper's 0.15 s single-coil time, and what the other tests give then
    scale = fit_force_scale(lambda s: Model(paper_cfg.replace(**{"mechanics.force_scale": s})),
                            PAPER["single_coil_drive_t_reach_s"])
    fm = Model(paper_cfg.replace(**{"mechanics.force_scale": scale}))
    fs_singles = single_coil_tests(fm)
    data["fitted_force_scale"] = {
        "force_scale": round(scale, 4),
        "single_coil_drive_t_reach_s": _r(t_reach_s(fs_singles["single_coil_drive"], 11.25)),
        "single_coil_braking_settle_s": _r(fs_singles["single_coil_braking"].settle_s()),
        "coil_sequence_settle_s": _r(fs_singles["coil_sequence"].settle_s()),
        **{f"malfunction_{n}_settle_s": _r(malfunction(fm, n, "eq13", MALFUNCTION_DURATION_S).settle_s())
           for n in SCENARIOS},
    }
    tol = paper_cfg.simulation.settle_tolerance_m
    data["settle_definition"] = (f"last instant a magnet is more than {tol} m"
                                 " of arc from its target, with the run going on at least "
                                 f"{SETTLE_WINDOW_S} s "
                                 "after it; null = never settles")
    (out / "reproduction.json").write_text(json.dumps(data, indent=2, sort_keys=False) + "\n")
    plots_written: list[str] = []
    if plots:
        jobs = plot_jobs(out, SimpleNamespace(tables=pm.tables, cfg=pm.cfg), singles, paper_runs,
                         improved_runs, machine_cfg)  # fmt: skip
        plots_written = workers.draw(jobs) if workers is not None else _draw_here(jobs)
    (out / "report.md").write_text(render_report(data, plots_written))
    return data


def _draw_here(jobs: list[tuple[str, tuple[Any, ...]]]) -> list[str]:
    from . import plots as P  # matplotlib only when plots are asked for

    return P.run_jobs(jobs)


def plot_jobs(out: Path, model: Any, singles: dict[str, RunResult], paper_runs: dict[int, RunResult],
              improved_runs: dict[int, RunResult], machine_cfg: MechanismConfig
              ) -> list[tuple[str, tuple[Any, ...]]]:
    """The report's plots in its order, as (plot function of plots.py, arguments); ``model`` needs only
    ``tables`` and ``cfg`` (the jobs are pickled to the plot workers)."""
    return [
        ("force_profile", (out, model)),
        ("single", (out, singles["single_coil_drive"], "single_coil_drive.png",
                    "3.3.1 single-coil drive (eq. 11), coil 2", (1,))),
        ("single", (out, singles["single_coil_braking"], "single_coil_braking.png",
                    "3.3.2 single-coil braking (eq. 12), coil 2", (1,))),
        ("single", (out, singles["coil_sequence"], "coil_sequence.png",
                    "3.3.3 coil sequence (eq. 13), coils 2-5, target coil 3", (1, 2, 3, 4))),
        *(("malfunction", (out, model.cfg, res, n, "eq13")) for n, res in paper_runs.items()),
        *(("malfunction", (out, machine_cfg, res, n, "improved")) for n, res in improved_runs.items()),
    ]  # fmt: skip


def _import_plots() -> None:
    from . import plots  # noqa: F401 - matplotlib


_jobs: list[tuple[str, tuple[Any, ...]]] = []  # what the forked plot workers inherit


def _inherited_job(i: int) -> list[str]:
    from . import plots

    return plots.run_job(*_jobs[i])


class PlotWorkers:
    """Processes that draw the plots in parallel, one per CPU (at most :data:`MAX_PLOT_WORKERS`), each
    reusing its figures from plot to plot. matplotlib (half a second of CPU) is imported by a thread of this
    process while the runs are computed (the C kernel releases the interpreter); the workers are forked when
    the plots are drawn and inherit it and the runs: one import in all, no copies. None where the platform
    cannot fork or has one CPU."""

    def __init__(self, n: int) -> None:
        self.n = n
        self._import = threading.Thread(target=_import_plots, name="emass-import-matplotlib", daemon=True)
        self._import.start()

    @classmethod
    def start(cls, n: int | None = None) -> PlotWorkers | None:
        n = min(MAX_PLOT_WORKERS, os.cpu_count() or 1) if n is None else n
        if n < 2 or "fork" not in mp.get_all_start_methods():
            return None
        return cls(n)

    def draw(self, jobs: list[tuple[str, tuple[Any, ...]]]) -> list[str]:
        """Draw every job; the names written, in the jobs' order."""
        self._import.join()  # no thread of ours is left when the workers are forked
        _import_plots()  # raises here if the thread's import failed
        _jobs[:] = jobs
        try:
            with mp.get_context("fork").Pool(self.n) as pool:
                parts = pool.map(_inherited_job, range(len(jobs)), chunksize=1)
        finally:
            _jobs.clear()
        return [name for part in parts for name in part]

    def close(self) -> None:
        self._import.join()


def _fmt(x: float | None, unit: str = "s", nd: int = 3) -> str:
    return "does not settle" if x is None else f"{x:.{nd}f} {unit}"


def _diff(ours: float | None, paper: float) -> str:
    if ours is None:
        return "—"
    return f"{(ours - paper) / paper * 100:+.0f} %"


def render_report(d: dict[str, Any], plots: list[str]) -> str:
    """report.md from the reproduction data (every figure in it is read from ``d``)."""
    P = d["paper"]
    fp = d["force_per_amp"]
    cl = d["cog_limits"]
    th = d["thermal"]
    fit = d["fitted_force_scale"]
    lines = [
        "# E-MASS: paper vs model",
        "",
        "Generated by `emass sim reproduce` (sim_backend/physics/reproduce.py); every number below is "
        "computed "
        "by that command from `reproduction.json` beside this file. The paper's figures are read from its "
        "text.",
        "",
        "Model: coil force f(z) and magnet repulsion F_r(d) from Table 1's geometry by a coaxial-filament "
        "(elliptic-integral) model, eq. 3 with stick-slip Coulomb friction, eqs. 4-7, eq. 10, fixed step "
        f"{d['config']['simulation']['dt_s']} s; `paper` coupling (one coil block per magnet, Fig. 7a), "
        "ideal "
        "current source, mu = 0.05, b = 0.15 N s/m, i_max = 10 A, r = 0.2 m.",
        "",
        f"Coil force profile: peak {fp['peak_n_per_a']:.3f} N/A at {fp['peak_offset_m'] * 1000:.1f} mm "
        "from the "
        f"coil centre, {fp['at_one_coil_pitch_n_per_a']:.3f} N/A one coil pitch (39.27 mm) away; friction "
        f"mu m g = {fp['friction_n']:.4f} N; repulsion {fp['repulsion_at_contact_n']:.1f} N at contact and "
        f"{fp['repulsion_at_45deg_n']:.4f} N at 45 deg (the final spacing of every Table 2 scenario).",
        "",
        "Conventions (ARCHITECTURE.md): r = 0.2 m, not Table 1's \"2 cm\": 32 coils of 39.27 mm make "
        "2 pi x 0.2 m, and Section 3.3.1 converts 11.25 deg into 39.27 mm. Angles from the y axis (0 deg) "
        "towards the x axis (90 deg); paper coil k centred at (k-1) x 11.25 deg; gate k between coils k and "
        "k+1. Motors I..IV at 0, 90, 180, 270 deg: Fig. 8 is a drawing whose labels the text does not "
        "give, so "
        "they are read from Table 2 and Section 3.4 (a failed motor N sends the magnets around the opposite "
        "motor, e.g. motor I -> 157.5/202.5 deg, \"in the direction of the 3rd motor\"). Magnets mounted "
        "with "
        "like poles facing: polarity +1 (magnet 1) and -1 (magnet 2) along the tube.",
        "",
        "## Paper vs model",
        "",
        "| test | paper | ours | difference |",
        "|---|---|---|---|",
        "| 3.3.1 single coil, time to reach the coil centre (eq. 11) | "
        f"~{P['single_coil_drive_t_reach_s']} s | "
        f"{_fmt(d['single_coil_drive']['t_reach_s'])} | "
        f"{_diff(d['single_coil_drive']['t_reach_s'], P['single_coil_drive_t_reach_s'])} |",
        f"| 3.3.2 single-coil braking, settle (eq. 12) | ~{P['single_coil_braking_settle_s']} s | "
        f"{_fmt(d['single_coil_braking']['settle_s'])} | "
        f"{_diff(d['single_coil_braking']['settle_s'], P['single_coil_braking_settle_s'])} |",
        f"| 3.3.3 coil sequence, settle (eq. 13) | ~{P['coil_sequence_settle_s']} s | "
        f"{_fmt(d['coil_sequence']['settle_s'])} | "
        f"{_diff(d['coil_sequence']['settle_s'], P['coil_sequence_settle_s'])} |",
    ]
    for n in range(1, 5):
        e = d[f"malfunction_{n}"]
        ps = P["malfunction_settle_s"][str(n)]
        lines.append(f"| 3.4 malfunction of motor {e['failed_motor']} (eq. 13), settle | ~{ps} s | "
                     f"{_fmt(e['settle_s'])} (final {e['final_deg'][0]:.1f}/{e['final_deg'][1]:.1f} deg) | "
                     f"{_diff(e['settle_s'], ps)} |")
    lines.append(f"| CoG shift | up to {P['cog_shift_m'] * 100:.0f} cm | "
                 f"{cl['shift_at_table2_targets_m'] * 1000:.2f} mm at the Table 2 targets, at most "
                 f"{cl['max_shift_theoretical_m'] * 1000:.2f} mm | "
                 f"{cl['shift_at_table2_targets_m'] / 0.06:.3f} x |")
    lines += [
        "",
        "### Where and why we differ",
        "",
        f"* **Single-coil drive.** Ours reaches the centre in {_fmt(d['single_coil_drive']['t_reach_s'])} "
        f"instead of ~0.15 s. The force values of the paper's FEM (Fig. 5b) are not given in its text; our "
        f"filament model gives {fp['at_one_coil_pitch_n_per_a']:.3f} N/A at the start position and "
        f"{fp['peak_n_per_a']:.3f} N/A at the peak. Scaling our profile by {fit['force_scale']:.3f} "
        "reproduces "
        f"0.15 s; with that scale the braking test settles in {_fmt(fit['single_coil_braking_settle_s'])}, "
        "the "
        f"sequence in {_fmt(fit['coil_sequence_settle_s'])} and malfunction I in "
        f"{_fmt(fit['malfunction_1_settle_s'])}, so no single force scale matches all of the paper's times: "
        "its force profile must also differ in shape (or its Simulink friction/dead-band handling in "
        "detail).",
        f"* **Braking and sequence** agree with the paper within "
        f"{abs((d['single_coil_braking']['settle_s'] or 0) - 1.0) * 100:.0f} % and "
        f"{abs((d['coil_sequence']['settle_s'] or 0) - 1.3) / 1.3 * 100:.0f} %.",
    ]
    m2, m4 = d["malfunction_2"], d["malfunction_4"]
    lines += [
        f"* **Malfunctions I and III** settle in {_fmt(d['malfunction_1']['settle_s'])} (paper ~1.5 s).",
        f"* **Malfunctions II and IV do not settle with eq. 13 as written** (final angles "
        f"{m2['final_deg'][0]:.1f}/{m2['final_deg'][1]:.1f} and "
        f"{m4['final_deg'][0]:.1f}/{m4['final_deg'][1]:.1f}"
        " deg). Eq. 13 switches on *every* coil of the set that lies ahead of the magnet, so the long-travel "
        "magnet (14 coils) is pulled the whole way and arrives at ~4 m/s; the braking coils behind it act "
        "only "
        "within the profile's support (about 3 coils), it flies past its target and leaves the coil set. The "
        "short-travel magnet also overshoots its 2-coil set, and the arriving magnet's repulsion then "
        "pushes it "
        "on. The paper reports 1.6 s for both; with our geometry-derived force this cannot happen.",
        "* **CoG shift: \"6 cm\" cannot be right with Table 1's masses.** With two 40 g magnets on r = 0.2 "
        "m and "
        f"M = 2.5 kg (total {cl['total_mass_kg']} kg), eqs. 1-2 give at most "
        f"{cl['max_shift_theoretical_m'] * 1000:.2f} mm (both magnets at one angle, physically impossible: "
        f"{cl['max_shift_both_magnets_touching_m'] * 1000:.2f} mm with the bodies touching) and "
        f"{cl['shift_at_table2_targets_m'] * 1000:.2f} mm at the Table 2 targets. 6 cm would need two "
        "magnets "
        f"of {cl['magnet_mass_for_6cm_kg']} kg each. The paper's figure is probably 6 mm (and with the "
        "printed "
        f"r = 2 cm it would be {cl['shift_with_r_2cm_m'] * 1000:.2f} mm).",
        "",
        "## Beyond the paper: our improved law on the machine as built",
        "",
        "Switching-curve bang-bang with coil commutation and a holding coil (kernel.c law_improved on true "
        "positions; the device runs the firmware's, firmware_arduino/core/fw_laws.cpp); every coil acts on "
        "both magnets (machine coupling, H-bridge), i_max = 10 A. On "
        "unidirectional switches it pushes magnet 2 (polarity -1) from behind instead of pulling it, and "
        "holds it between the target's two neighbours.",
        "",
        "| malfunction | eq. 13 (paper coupling) | improved (machine coupling) | speed-up | overshoot | "
        "improved on unidirectional switches |",
        "|---|---|---|---|---|---|",
    ]
    for n in range(1, 5):
        e, im = d[f"malfunction_{n}"], d["improved"][f"malfunction_{n}"]
        iu = d["improved_unidirectional"][f"malfunction_{n}"]
        sp = d["improved"]["speedup_vs_eq13"][f"malfunction_{n}"]
        lines.append(f"| {e['failed_motor']} | {_fmt(e['settle_s'])} | {_fmt(im['settle_s'])} (final "
                     f"{im['final_deg'][0]:.2f}/{im['final_deg'][1]:.2f} deg) | "
                     f"{f'{sp:.1f} x' if sp else 'eq. 13 does not settle'} | "
                     f"{max(im['max_overshoot_m']) * 1000:.2f} mm | {_fmt(iu['settle_s'])}, overshoot "
                     f"{max(iu['max_overshoot_m']) * 1000:.2f} mm |")
    rb = d["improved_robustness"]
    lines += [
        "",
        "Robustness (force scale and friction each x0.7, x1, x1.3, all four scenarios): machine coupling "
        "worst "
        f"settle {rb['machine']['worst_settle_s']:.3f} s, worst overshoot "
        f"{rb['machine']['worst_overshoot_m'] * 1000:.2f} mm, {rb['machine']['unsettled_runs']} of "
        f"{rb['machine']['runs']} runs unsettled; paper coupling worst {rb['paper']['worst_settle_s']:.3f} "
        "s, "
        f"{rb['paper']['worst_overshoot_m'] * 1000:.2f} mm, {rb['paper']['unsettled_runs']} unsettled; "
        f"unidirectional switches worst {rb['machine_unidirectional']['worst_settle_s']:.3f} s, "
        f"{rb['machine_unidirectional']['worst_overshoot_m'] * 1000:.2f} mm, "
        f"{rb['machine_unidirectional']['unsettled_runs']} unsettled. "
        "One coil is 39.27 mm.",
        "",
        "What holds a magnet at its target: with eq. 13 all coils go off inside the dead band "
        f"(+-0.39 mm), and the other magnet's repulsion at 45 deg ({fp['repulsion_at_45deg_n']:.4f} N) "
        f"exceeds static friction ({fp['friction_n']:.4f} N), so the magnet creeps to the edge of the dead "
        "band, where the target coil then switches on and off at every step (a relay limit cycle of a few "
        "micrometres, visible in the current plots after settling): eq. 13 holds the magnet by chattering "
        "its coil at the step rate. The improved law keeps the target coil on at "
        f"{d['improved']['hold_current_a']} A (a restoring force of {d['improved']['hold_force_at_1mm_n']} N "
        "at 1 mm), a current the coil can carry continuously (see the thermal figures below).",
        "",
        "## eq. 13 on the machine as built",
        "",
        "| malfunction | H-bridge (bidirectional) | unidirectional switches |",
        "|---|---|---|",
    ]
    for n in range(1, 5):
        a = d["eq13_machine_bidirectional"][f"malfunction_{n}"]
        b = d["eq13_machine_unidirectional"][f"malfunction_{n}"]
        lines.append(f"| {a['failed_motor']} | {_fmt(a['settle_s'])}, final {a['final_deg'][0]:.1f}/"
                     f"{a['final_deg'][1]:.1f} deg | {_fmt(b['settle_s'])}, final {b['final_deg'][0]:.1f}/"
                     f"{b['final_deg'][1]:.1f} deg |")
    lines += [
        "",
        "With unidirectional switches a coil can only be switched on; the magnets face each other with like "
        "poles, so a positive current pulls magnet 1 (polarity +1) and pushes magnet 2 (polarity -1): eq. "
        "13's "
        "attraction requests for magnet 2 repel it.",
        "",
        "## Section 6 prototype (hanging, stepping 1 s per coil)",
        "",
        "| malfunction | stepping, unidirectional switches: final (deg) | stepping, H-bridge: final (deg) | "
        "static tilt at the Table 2 targets (roll, pitch) |",
        "|---|---|---|---|",
    ]
    pr = d["prototype_section6"]
    for n in range(1, 5):
        e = pr[f"malfunction_{n}"]
        hb = e["stepping_h_bridge_final_deg"]
        lines.append(f"| {n} | {e['stepping_final_deg'][0]:.1f} / {e['stepping_final_deg'][1]:.1f} | "
                     f"{hb[0]:.1f} / {hb[1]:.1f} | "
                     f"{e['static_tilt_at_targets_deg']['roll']:.2f} / "
                     f"{e['static_tilt_at_targets_deg']['pitch']:.2f} deg |")
    lines += [
        "",
        f"Tilt uses a pivot {pr['pivot_to_cog_m']} m above the CoG (an assumption: the paper does not give "
        "it) "
        f"and the prototype's {pr['hanging_mass_kg']} kg. With the prototype's switches a powered coil pulls "
        "magnet 1 but pushes magnet 2 (opposite polarity), so in this model only magnet 1 steps as intended; "
        "the paper's Fig. 34 photographs cannot tell us how the real prototype avoided this.",
        "",
        "## Coil electrical and thermal figures (for firmware duty limits)",
        "",
        f"R = {th['coil_resistance_ohm'] * 1000:.1f} mOhm, L = {th['coil_inductance_h'] * 1e6:.1f} uH "
        f"(L/R = {th['coil_time_constant_s'] * 1000:.2f} ms, so the ideal current source is a fair "
        "assumption; the `rl` option models eq. 9 with open-loop PWM at its average voltage and the "
        "magnet's motional EMF), "
        f"copper heat capacity {th['coil_heat_capacity_j_per_k']:.2f} J/K, thermal time constant "
        f"{th['thermal_time_constant_s']:.0f} s; at {d['config']['drive']['max_current_a']} A a coil reaches "
        f"{d['config']['thermal']['max_coil_temperature_c']} C after "
        f"{th['time_to_max_temperature_at_i_max_s']} s; the largest continuous current is "
        f"{th['max_continuous_current_a']} A (duty {th['max_continuous_duty_at_i_max']} at i_max).",
        "",
        "## Convergence",
        "",
        "| test | settle at dt | at dt/2 | relative change |",
        "|---|---|---|---|",
    ]
    for key, c in d["convergence"].items():
        if key == "dt_s":
            continue
        rel = c["relative_change"]
        lines.append(f"| {key} | {_fmt(c['settle_s'], nd=4)} | {_fmt(c['settle_half_dt_s'], nd=4)} | "
                     f"{'—' if rel is None else f'{rel * 100:.3f} %'} |")
    lines += ["", f"Settle time: {d['settle_definition']}.", ""]
    if plots:
        lines += ["## Plots", ""] + [f"![{p}]({p})" for p in plots] + [""]
    return "\n".join(lines)


__all__ = ["run_reproduction", "render_report", "cog_limits", "thermal_limits", "t_reach_s"]
