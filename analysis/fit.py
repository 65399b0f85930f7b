"""Model identification from logged runs: least squares on gate times and tilt, with confidence intervals.

Model: the open-loop replay of :mod:`emass.analysis.resim` (the physics of eqs. 3-10 driven by the logged coil
currents). Data: every gate edge the device reported, aligned with the replay as :mod:`.compare` does.

Two stages, because the parameters act on different sensors:

1. *Mechanics and gates* (``mu``, ``b``, ``force_scale``, ``gate_latency_s``, ``mu_static_ratio``): residual
   per measured edge = (predicted - measured time) / ``GATE_SIGMA_S``; a measured edge the replay does not
   produce costs ``match_window_s`` (a bounded penalty, so the problem stays well posed far from the truth),
   and so does each predicted edge that was not measured.
2. *Pendulum* (``pivot_to_cog_m``, ``tilt_damping_ratio``), on the tilt samples with the mechanics fixed;
   the constant offset of each run's tilt (IMU bias minus tare) is removed analytically.

Long sessions (``replay="anchored"``, ``emass fit --replay anchored``): the open-loop replay of a plan
drifts apart on its later runs (resim module docstring), so stage 1 is split: the gate latency (with the
other mechanical parameters as a start) from the open-loop replay of the first EARLY_HORIZON_S of the runs
that start from rest at their segment start, then friction, damping and force scale from the replay
re-anchored at every measured gate edge, with the latency held at that value (re-anchoring shifts anchor
and predicted edge alike, so it cannot see the latency).

Each stage is ``scipy.optimize.least_squares`` (trust-region reflective, within the physics config's ranges)
in parameters scaled to order 1, from the config's values, with a forward-difference Jacobian. Confidence
intervals: covariance s^2 (J^T J)^-1 at the optimum, s^2 = sum(r^2) / (m - n) (the residual variance, so
the assumed sigmas cancel), and Student-t 95% half widths. Validation: the same metrics on held-out runs
(never used in the fit) with the starting and the fitted parameters.

The fitted values are written into a full physics config (:func:`write_config_toml`) that ``load_config``,
``emass sim`` and ``sim://?config=FILE`` accept.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from emass.sim_backend.physics.config import MechanismConfig, load_config, to_dict
from scipy import optimize, stats

from .compare import DEFAULT_MATCH_WINDOW_S, match_edges, run_window_edges
from .errors import ConfigError, FitError
from .resim import ModelParams, Resimulator
from .runlog import RunLog

LOSS = "soft_l1"
F_SCALE = 2.0
GATE_SIGMA_S = 1e-4
"""Nominal gate timing noise used to weight residuals (it cancels out of the confidence intervals)."""
TILT_SIGMA_DEG = 0.05
"""Nominal IMU noise used to weight tilt residuals."""
HORIZONS_S = (0.05, 0.1, 0.2, 0.4, 0.8, 1.6, 3.2)
"""Run-time horizons of the growing-horizon stage (module docstring); the last stage is the whole run."""
REPLAYS = ("open_loop", "anchored")
EARLY_HORIZON_S = 0.4
"""With ``replay="anchored"``: the open-loop stage that estimates the gate latency uses this much of each
run that starts from rest (the open-loop replay is exact there; later it drifts in a long session)."""
MECHANICAL = ("mu", "b", "force_scale", "gate_latency_s", "mu_static_ratio")
PENDULUM = ("pivot_to_cog_m", "tilt_damping_ratio")
SCALE = {
    "mu": 0.05,
    "b": 0.15,
    "force_scale": 1.0,
    "gate_latency_s": 0.001,
    "mu_static_ratio": 1.0,
    "pivot_to_cog_m": 0.15,
    "tilt_damping_ratio": 0.05,
}
"""Typical magnitude of each parameter: the optimiser works on value / scale."""
BOUNDS = {
    "mu": (0.0, 2.0),
    "b": (0.0, 100.0),
    "force_scale": (0.05, 10.0),
    "gate_latency_s": (0.0, 0.1),
    "mu_static_ratio": (1.0, 5.0),
    "pivot_to_cog_m": (0.005, 10.0),
    "tilt_damping_ratio": (0.0, 10.0),
}
"""Search ranges (within the physics config's validated ranges)."""


def parse_param_names(text: str | list[str]) -> tuple[str, ...]:
    """``"mu,b,force_scale"`` -> names, each checked against :class:`ModelParams`."""
    items = text if isinstance(text, list) else text.split(",")
    names = tuple(dict.fromkeys(s.strip() for s in items if s.strip()))
    if not names:
        raise FitError(
            "no parameter to fit (give --params NAME,NAME; known: " + ", ".join(ModelParams.names()) + ")"
        )
    unknown = [n for n in names if n not in ModelParams.names()]
    if unknown:
        raise FitError(f"unknown fit parameter {unknown[0]!r} (known: {', '.join(ModelParams.names())})")
    return names


@dataclass
class RunFitMetrics:
    """How well one run is explained by a parameter set."""

    run_id: str
    gate_rms_ms: float | None
    matched: int
    missing: int
    extra: int
    tilt_rms_deg: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class FitResult:
    """Outcome of :func:`fit_runs`; ``as_dict`` is what ``emass fit`` prints and stores."""

    names: tuple[str, ...]
    values: dict[str, float]
    initial: dict[str, float]
    stderr: dict[str, float | None]
    ci95: dict[str, tuple[float, float] | None]
    params: ModelParams
    config: MechanismConfig
    fit_runs: list[RunFitMetrics]
    validation_runs: list[RunFitMetrics]
    validation_initial: list[RunFitMetrics]
    n_residuals: int
    cost: float
    nfev: int
    success: bool
    message: str
    elapsed_s: float
    stages: list[dict[str, Any]] = field(default_factory=list)
    stderr_jacobian: dict[str, float | None] = field(default_factory=dict)
    stderr_jackknife: dict[str, float | None] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {
            "params": {
                n: {
                    "value": self.values[n],
                    "initial": self.initial[n],
                    "stderr": self.stderr[n],
                    "stderr_jacobian": self.stderr_jacobian.get(n),
                    "stderr_jackknife": self.stderr_jackknife.get(n),
                    "ci95": list(self.ci95[n]) if self.ci95[n] else None,
                }
                for n in self.names
            },
            "fit_runs": [m.as_dict() for m in self.fit_runs],
            "validation": {
                "initial": [m.as_dict() for m in self.validation_initial],
                "fitted": [m.as_dict() for m in self.validation_runs],
            },
            "n_residuals": self.n_residuals,
            "cost": self.cost,
            "nfev": self.nfev,
            "success": self.success,
            "message": self.message,
            "elapsed_s": self.elapsed_s,
            "stages": self.stages,
        }


class _Problem:
    """Residuals of one stage over a set of runs."""

    def __init__(
        self,
        resim: Resimulator,
        runs: list[RunLog],
        names: tuple[str, ...],
        base: ModelParams,
        window_s: float,
        tilt: bool,
    ) -> None:
        self.resim, self.runs, self.names, self.base = resim, runs, names, base
        self.window_s, self.tilt = window_s, tilt
        self.scale = np.array([SCALE[n] for n in names])
        self.nfev = 0
        self.last: list[RunFitMetrics] = []
        # the tilt stage does not move the magnets: replay the paths once
        self._paths = None

    def params_of(self, z: np.ndarray) -> ModelParams:
        return self.base.with_values(**{n: float(v) for n, v in zip(self.names, z * self.scale, strict=True)})

    horizon_s: float | None = None
    anchored: bool = False
    """Gate residuals from the replay re-anchored at every measured edge (one-step-ahead predictions)."""
    max_horizon_s: float | None = None
    """The last solve's horizon (None: the whole run)."""

    def residuals(self, z: np.ndarray) -> np.ndarray:
        self.nfev += 1
        p = self.params_of(z)
        out: list[np.ndarray] = []
        self.last = []
        for run in self.runs:
            if self.tilt:
                r, met = self._tilt_residuals(run, p)
            else:
                r, met = gate_residuals(self.resim, run, p, self.window_s, self.horizon_s, self.anchored)
            out.append(r)
            self.last.append(met)
        return np.concatenate(out) if out else np.zeros(0)

    def _tilt_residuals(self, run: RunLog, p: ModelParams) -> tuple[np.ndarray, RunFitMetrics]:
        if self._paths is None:
            self._paths = {}
        key = run.run_id
        if key not in self._paths:
            t, s, _ = self.resim.integrate(
                run.coil_t_s, run.coil_a, run.segment_start_s, run.run_end_s, run.initial_deg, p,
                driver=self.resim.driver_of(run),
            )
            self._paths[key] = (t, np.degrees(s / self.resim.config.geometry.radius_m))
        t, ang = self._paths[key]
        tg, tilt = self.resim.tilt(t, ang, run.segment_start_s, run.run_end_s, p)
        pred = np.stack([np.interp(run.tilt_t_s, tg, tilt[:, j]) for j in range(2)], axis=-1)
        d = run.tilt_deg - pred
        d = d - d.mean(axis=0)  # the constant IMU bias / tare of the run
        rms = float(np.sqrt(np.mean(d * d))) if d.size else None
        return (d / TILT_SIGMA_DEG).ravel(), RunFitMetrics(run.run_id, None, 0, 0, 0, rms)


def gate_residuals(
    resim: Resimulator,
    run: RunLog,
    p: ModelParams,
    window_s: float = DEFAULT_MATCH_WINDOW_S,
    horizon_s: float | None = None,
    anchored: bool = False,
) -> tuple[np.ndarray, RunFitMetrics]:
    """Residual vector of one run (length = measured edges + 1) and its summary metrics; with
    ``horizon_s`` only the first ``horizon_s`` of the run count (the other entries are 0)."""
    t_end = run.run_end_s
    if horizon_s is not None:
        t_end = min(t_end, run.run_start_s + horizon_s)
    # open loop by default: re-anchoring at measured edges hides the gate latency (it shifts anchor and
    # edge alike), so the anchored form is used only with the latency held fixed (fit_runs, replay)
    trace = resim.simulate(run, p, with_tilt=False, t_end_s=min(run.run_end_s, t_end + 2 * window_s),
                           anchored=anchored)
    in_h = run.gate_t_s <= t_end
    sel = run_window_edges(run, trace)
    sel = sel[trace.edge_t_s[sel] <= t_end + window_s]
    m = match_edges(
        run.gate_t_s[in_h],
        run.gate_index[in_h],
        run.gate_blocked[in_h],
        trace.edge_t_s[sel],
        trace.edge_gate[sel],
        trace.edge_blocked[sel],
        window_s,
    )
    # measured edges beyond the horizon may match predicted ones just inside it: those are not extra
    extra = m.extra[trace.edge_t_s[sel][m.extra] <= t_end] if len(m.extra) else m.extra
    idx = np.nonzero(in_h)[0]
    r = np.zeros(len(run.gate_t_s) + 1)
    r[idx] = window_s / GATE_SIGMA_S
    err = trace.edge_t_s[sel][m.predicted] - run.gate_t_s[idx[m.measured]]
    r[idx[m.measured]] = err / GATE_SIGMA_S
    m.extra = extra
    # predicted edges that were not measured: one term that grows with their number (fixed length)
    r[-1] = math.sqrt(len(m.extra)) * window_s / GATE_SIGMA_S
    rms = float(np.sqrt(np.mean(err * err)) * 1e3) if len(err) else None
    return r, RunFitMetrics(run.run_id, rms, int(len(m.measured)), int(len(m.missing)), int(len(m.extra)))


def starts_from_rest(run: RunLog) -> bool:
    """True if no coil was on in the run's link segment before the run: the magnets start at rest where
    the device believed them, so the open-loop replay is exact at the run's start."""
    before = run.coil_t_s < run.run_start_s
    return not bool(np.any(run.coil_a[before] != 0.0))


def _solve(problem: _Problem, start: ModelParams) -> tuple[Any, dict[str, Any]]:
    names = problem.names
    z0 = np.array([getattr(start, n) for n in names]) / problem.scale
    lo = np.array([BOUNDS[n][0] for n in names]) / problem.scale
    hi = np.array([BOUNDS[n][1] for n in names]) / problem.scale
    z0 = np.clip(z0, lo + 1e-9, hi - 1e-9)
    res = optimize.least_squares(
        problem.residuals,
        z0,
        bounds=(lo, hi),
        method="trf",
        diff_step=1e-4,
        loss=LOSS,
        f_scale=F_SCALE,
        x_scale=1.0,
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
        max_nfev=200,
    )
    m, n = len(res.fun), len(z0)
    dof = max(1, m - n)
    s2 = float(np.sum(res.fun**2)) / dof
    jac = res.jac
    info: dict[str, Any] = {
        "names": list(names),
        "nfev": int(res.nfev),
        "cost": float(res.cost),
        "status": int(res.status),
        "message": str(res.message),
        "m": m,
    }
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
        se = np.sqrt(np.clip(np.diag(cov), 0.0, None)) * problem.scale
        info["stderr"] = se
    except np.linalg.LinAlgError:
        info["stderr"] = None
    info["t95"] = float(stats.t.ppf(0.975, dof))
    return res, info


def _fit_group(prob: _Problem, start: ModelParams) -> tuple[Any, dict[str, Any]]:
    """One stage from ``start``; the gate stage with a growing horizon (the last solve is the whole run)."""
    p = start
    nfev = 0
    if not prob.tilt and not prob.anchored:
        # growing horizon: an open-loop replay from parameters far off drifts away from the measured
        # path within a few gate passages, and the full-run problem has local minima there; the first
        # passages after the start (from rest, known currents) pull the parameters into the right basin
        longest = max(r.duration_s for r in prob.runs)
        for horizon in HORIZONS_S:
            if horizon >= longest or (prob.max_horizon_s is not None and horizon >= prob.max_horizon_s):
                break
            prob.horizon_s = horizon
            res, info = _solve(prob, p)
            p = prob.params_of(res.x)
            nfev += info["nfev"]
        prob.horizon_s = prob.max_horizon_s
    res, info = _solve(prob, p)
    info["nfev"] += nfev
    return res, info


def _jackknife(problem: _Problem, start: ModelParams) -> tuple[np.ndarray, float, int] | None:
    """Leave-one-run-out refits, each from ``start`` like the main fit: (standard errors, t95 for n-1
    degrees of freedom, evaluations).

    The open-loop replay is very sensitive late in a run (small parameter changes move the reversal points
    of a braking magnet), so the cost is rough on a scale the local Jacobian does not see and its standard
    errors come out too small; the scatter of independent fits on subsets of runs shows the real
    uncertainty, local minima included."""
    runs = problem.runs
    estimates = []
    nfev = 0
    for i in range(len(runs)):
        sub = _Problem(
            problem.resim, runs[:i] + runs[i + 1 :], problem.names, start, problem.window_s, problem.tilt
        )
        sub.anchored, sub.max_horizon_s = problem.anchored, problem.max_horizon_s
        res, info = _fit_group(sub, start)
        nfev += info["nfev"]
        estimates.append(res.x * sub.scale)
    est = np.array(estimates)
    n = len(est)
    se = np.sqrt((n - 1) / n * np.sum((est - est.mean(axis=0)) ** 2, axis=0))
    return se, float(stats.t.ppf(0.975, n - 1)), nfev


def _metrics(
    resim: Resimulator, runs: list[RunLog], p: ModelParams, window_s: float, tilt: bool,
    anchored: bool = False,
) -> list[RunFitMetrics]:
    out = []
    for run in runs:
        _, met = gate_residuals(resim, run, p, window_s, anchored=anchored)
        if tilt and len(run.tilt_t_s):
            trace = resim.simulate(run, p, anchored=False)
            pred = trace.tilt_at(run.tilt_t_s)
            d = run.tilt_deg - pred
            d = d - d.mean(axis=0)
            met.tilt_rms_deg = float(np.sqrt(np.mean(d * d)))
        out.append(met)
    return out


def fit_runs(
    runs: list[RunLog],
    names: tuple[str, ...],
    config: MechanismConfig | None = None,
    *,
    validation: list[RunLog] | None = None,
    start: ModelParams | None = None,
    window_s: float = DEFAULT_MATCH_WINDOW_S,
    jackknife: bool = True,
    replay: str = "open_loop",
) -> FitResult:
    """Identify ``names`` from ``runs`` (module docstring); ``validation`` runs are only evaluated.

    ``replay="anchored"`` (long sessions): friction, damping and force scale from the re-anchored replay
    (one-step-ahead gate predictions, which do not drift over a session), with the gate latency, which
    re-anchoring hides, estimated beforehand by the open-loop fit on the first EARLY_HORIZON_S of the runs
    that start from rest at their segment start (or held at its start value if not asked for)."""
    if replay not in REPLAYS:
        raise FitError(f"unknown replay {replay!r} (known: {', '.join(REPLAYS)})")
    if not runs:
        raise FitError("no run to fit")
    for run in runs:
        if len(run.gate_t_s) == 0:
            raise FitError(f"{run.label} of {run.path.name}: no gate events, nothing to fit on")
    t_start = time.perf_counter()
    cfg = config or load_config()
    resim = Resimulator(cfg)
    p = start or ModelParams.from_config(cfg)
    initial = {n: float(getattr(p, n)) for n in names}
    values = dict(initial)
    stderr: dict[str, float | None] = {n: None for n in names}
    stderr_jac: dict[str, float | None] = {n: None for n in names}
    stderr_jk: dict[str, float | None] = {n: None for n in names}
    ci: dict[str, tuple[float, float] | None] = {n: None for n in names}
    stages: list[dict[str, Any]] = []
    nfev, cost, m_total, ok, msgs = 0, 0.0, 0, True, []
    mech = tuple(n for n in names if n in MECHANICAL)
    # (parameters, tilt stage, runs, anchored, last horizon)
    plan: list[tuple[tuple[str, ...], bool, list[RunLog], bool, float | None]] = []
    if replay == "anchored" and mech:
        if "gate_latency_s" in mech:
            fresh = [r for r in runs if starts_from_rest(r)]
            if not fresh:
                raise FitError(
                    "the gate latency needs a run that starts from rest at its link segment's start (the "
                    "first run of a session); none given: leave gate_latency_s out of --params to hold it "
                    "at the config's value"
                )
            plan.append((mech, False, fresh, False, EARLY_HORIZON_S))
        rest = tuple(n for n in mech if n != "gate_latency_s")
        if rest:
            plan.append((rest, False, runs, True, None))
    elif mech:
        plan.append((mech, False, runs, False, None))
    pend = tuple(n for n in names if n in PENDULUM)
    if pend:
        plan.append((pend, True, [r for r in runs if len(r.tilt_t_s)], False, None))
    for group, tilt, stage_runs, anchored, max_horizon in plan:
        if tilt and not stage_runs:
            raise FitError("the pendulum parameters need tilt samples, and the runs have none (no IMU?)")
        prob = _Problem(resim, stage_runs, group, p, window_s, tilt)
        prob.anchored, prob.max_horizon_s = anchored, max_horizon
        start_p = p
        res, info = _fit_group(prob, p)
        p = prob.params_of(res.x)
        se = info.pop("stderr")
        t95 = info.pop("t95")
        jack = _jackknife(prob, start_p) if jackknife and len(prob.runs) >= 3 else None
        for k, n in enumerate(group):
            values[n] = float(getattr(p, n))
            half = None
            if se is not None and math.isfinite(se[k]):
                stderr_jac[n] = float(se[k])
                half = t95 * float(se[k])
            if jack is not None:
                stderr_jk[n] = float(jack[0][k])
                half = max(half or 0.0, jack[1] * float(jack[0][k]))
            if half is not None:
                stderr[n] = max(x for x in (stderr_jac[n], stderr_jk[n]) if x is not None)
                ci[n] = (values[n] - half, values[n] + half)
        info["ci_method"] = "max(jacobian, jackknife over runs)" if jack is not None else "jacobian"
        info["replay"] = "tilt" if tilt else ("anchored" if anchored else "open_loop")
        info["horizon_s"] = max_horizon
        info["runs"] = len(stage_runs)
        if jack is not None:
            nfev += jack[2]
        stages.append(info)
        nfev += info["nfev"]
        cost += info["cost"]
        m_total += info["m"]
        ok = ok and res.status > 0
        msgs.append(info["message"])
    try:
        fitted_cfg = p.to_config(cfg)
        # the fitted config describes the mechanism the runs were made on, so it takes their driver
        drivers = {resim.driver_of(r) for r in runs}
        if len(drivers) == 1:
            fitted_cfg = fitted_cfg.replace(**{"drive.driver": drivers.pop()})
    except ConfigError as exc:
        raise FitError(f"the fitted parameters are not a valid config: {exc}") from exc
    has_tilt = any(n in PENDULUM for n in names)
    anch = replay == "anchored"
    fit_metrics = _metrics(resim, runs, p, window_s, has_tilt, anch)
    val = validation or []
    val_fit = _metrics(resim, val, p, window_s, has_tilt, anch)
    val_init = _metrics(resim, val, start or ModelParams.from_config(cfg), window_s, has_tilt, anch)
    return FitResult(
        names=names,
        values=values,
        initial=initial,
        stderr=stderr,
        ci95=ci,
        params=p,
        config=fitted_cfg,
        fit_runs=fit_metrics,
        validation_runs=val_fit,
        validation_initial=val_init,
        n_residuals=m_total,
        cost=cost,
        nfev=nfev,
        success=ok,
        message="; ".join(msgs),
        elapsed_s=time.perf_counter() - t_start,
        stages=stages,
        stderr_jacobian=stderr_jac,
        stderr_jackknife=stderr_jk,
    )


# ---------------------------------------------------------------- the fitted config


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"cannot write {v!r} ({type(v).__name__}) to TOML")


def config_toml(cfg: MechanismConfig, header: list[str] | None = None) -> str:
    """The full config as TOML text (every key, so the file does not depend on future defaults)."""
    data = to_dict(cfg)
    lines = [f"# {h}" for h in header or []]
    lines.append(f"version = {_toml_value(data.pop('version'))}")
    for section, values in data.items():
        lines.append("")
        lines.append(f"[{section}]")
        for k, v in values.items():
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def write_config_toml(result: FitResult, path: str | Path, sources: list[str]) -> Path:
    """Write the fitted config with a header naming the runs and the estimates; check it loads back."""
    out = Path(path)
    now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    header = [f"E-MASS mechanism config identified by `emass fit` on {now}", "from: " + ", ".join(sources)]
    for n in result.names:
        ci = result.ci95[n]
        tail = f" (95% CI {ci[0]:.6g} .. {ci[1]:.6g})" if ci else " (no confidence interval)"
        header.append(f"{n} = {result.values[n]:.6g}{tail}, key {ModelParams.CONFIG_KEYS[n]}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    tmp.write_text(config_toml(result.config, header))
    load_config(tmp)  # what we write must be what the simulation accepts
    tmp.replace(out)
    return out
