#!/usr/bin/env python3
"""Speed of the offline analysis: `emass analyze` on an hour of log, and the identification self-check.

    .venv/bin/python tests/benchmarks/bench_analysis.py --out build/bench/analysis.json  # make bench-analysis

* ``analyze_s_per_hour_of_log``: an hour-long synthetic log (emass.analysis.synth: one stepping run, both
  magnets moving the whole hour, GATE_EVENTs, 100 Hz TILT_SAMPLE, 20 Hz MAGNET_STATE, a COIL_STATE per
  step) analysed as ``emass analyze`` does it: read the log, replay it through the physics, align and
  compare, write metrics.json, report.html with its plots and analysis.rrd. Wall time (time.perf_counter)
  and the process's CPU time are both given: on a shared machine the CPU time is the steadier figure.
  ``--minutes`` shortens the log (the figure is scaled to an hour and says so).
* ``fit_s``: the self-check of tests/analysis/test_fit.py: four runs recorded from the simulated driver with
  mu = 0.08, b = 0.2, force scale 0.8, gate latency 2 ms, pendulum 0.2 m / 0.08, identified from the default
  config (six parameters, no leave-one-out refits), and its relative errors; with ``--with-ci`` also
  ``fit_with_ci_s`` (the leave-one-run-out intervals too) and whether the truth is inside them.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _targets import check, clear, describe, write_json

# the fit's target covers mu, b, force_scale and gate_latency_s (fit_max_rel_error_mechanics)
TARGETS = {"analyze_s_per_hour_of_log": ("<=", 30.0), "fit_max_rel_error_mechanics": ("<=", 0.05)}
TRUTH = {"mu": 0.08, "b": 0.2, "force_scale": 0.8, "gate_latency_s": 0.002, "pivot_to_cog_m": 0.2,
         "tilt_damping_ratio": 0.08}
TRUTH_TOML = """version = 1
[mechanics]
friction_coefficient = 0.08
damping_n_s_per_m = 0.2
force_scale = 0.8
[sensors]
gate_latency_s = 0.002
pivot_to_cog_m = 0.2
tilt_damping_ratio = 0.08
"""


def machine() -> dict[str, Any]:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    return {"cpu": cpu, "cpus_online": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform(), "load_average_1min_at_start": load}


def bench_analyze(work: Path, minutes: float) -> dict[str, Any]:
    from emass.analysis.compare import compare_run
    from emass.analysis.report import write_report
    from emass.analysis.resim import Resimulator
    from emass.analysis.runlog import load_runs
    from emass.analysis.synth import write_synthetic_log

    t = time.perf_counter()
    info = write_synthetic_log(work / "hour.emlog", minutes * 60.0, seed=1)
    gen_s = time.perf_counter() - t
    phases: dict[str, float] = {}
    cpu0, t0 = time.process_time(), time.perf_counter()
    (run,) = load_runs(info.path)
    phases["read_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    trace = Resimulator().simulate(run)
    phases["replay_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    comp = compare_run(run, trace)
    phases["compare_s"] = time.perf_counter() - t1
    t1 = time.perf_counter()
    metrics = write_report([comp], work / "report", config_label="default")
    phases["report_s"] = time.perf_counter() - t1
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    scale = 60.0 / minutes
    g = metrics["runs"][0]["gates"]
    return {
        "analyze_s_per_hour_of_log": wall * scale,
        "analyze_cpu_s_per_hour_of_log": cpu * scale,
        "log_minutes": minutes,
        "scaled_to_an_hour": scale != 1.0,
        "phases_s": phases,
        "log": {"bytes": info.path.stat().st_size, "records": info.records, "gate_events": info.gate_events,
                "tilt_samples": info.tilt_samples, "coil_states": info.coil_states,
                "generate_s": gen_s},
        "replay_steps": int(len(trace.t_s)),
        "gates_matched": g["matched"], "gates_missing": g["missing"], "gates_extra": g["extra"],
        "gate_error_rms_ms": g["time_error"]["rms_ms"],
    }


def _record(data: Path, scenario: int, seed: int, cfg: Path) -> str:
    from emass.bench.cli import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["run", str(scenario), "--law", "improved", "--port",
                   f"sim://?clock=virtual&seed={seed}&config={cfg}", "--data-dir", str(data), "--no-rrd",
                   "--json"])
    out = json.loads(buf.getvalue())
    if rc != 0:
        raise SystemExit(f"recording scenario {scenario} failed: {out.get('reason')}")
    return out["log"]


def bench_fit(work: Path, with_ci: bool) -> dict[str, Any]:
    from emass.analysis.fit import fit_runs
    from emass.analysis.runlog import load_runs

    cfg = work / "truth.toml"
    cfg.write_text(TRUTH_TOML)
    logs = [_record(work / "data", s, 10 + s, cfg) for s in (1, 2, 3, 4)]
    runs = [r for log in logs for r in load_runs(log)]
    names = tuple(TRUTH)
    out: dict[str, Any] = {"truth": TRUTH, "runs": len(runs)}
    t = time.perf_counter()
    res = fit_runs(runs, names, jackknife=False)
    out["fit_s"] = time.perf_counter() - t
    out["fit_nfev"] = res.nfev
    out["fit_values"] = res.values
    out["fit_rel_error"] = {n: res.values[n] / TRUTH[n] - 1.0 for n in names}
    out["fit_max_rel_error_mechanics"] = max(abs(out["fit_rel_error"][n]) for n in names[:4])
    if with_ci:
        t = time.perf_counter()
        res = fit_runs(runs, names, jackknife=True)
        out["fit_with_ci_s"] = time.perf_counter() - t
        out["ci95"] = {n: list(res.ci95[n]) if res.ci95[n] else None for n in names}
        out["truth_inside_ci95"] = {n: bool(res.ci95[n] and res.ci95[n][0] <= TRUTH[n] <= res.ci95[n][1])
                                    for n in names}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("build/bench/analysis.json"))
    ap.add_argument("--minutes", type=float, default=60.0, help="length of the synthetic log (default 60)")
    ap.add_argument("--with-ci", action="store_true",
                    help="also time the fit with leave-one-out confidence intervals (5 fits; minutes)")
    args = ap.parse_args(argv)
    clear(args.out)
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    with tempfile.TemporaryDirectory(prefix="emass_bench_analysis_") as tmp:
        work = Path(tmp)
        os.environ.setdefault("XDG_CONFIG_HOME", str(work / "xdg"))
        result: dict[str, Any] = {"machine": machine(), "targets": describe(TARGETS)}
        result.update(bench_analyze(work, args.minutes))
        result.update(bench_fit(work, args.with_ci))
    write_json(args.out, result)
    phases = ", ".join(f"{k} {v:.1f}" for k, v in result["phases_s"].items())
    print(f"analyze_s_per_hour_of_log {result['analyze_s_per_hour_of_log']:.1f} s "
          f"(CPU {result['analyze_cpu_s_per_hour_of_log']:.1f} s); phases {phases}")
    lg = result["log"]
    print(f"  log: {lg['records']} records, {lg['gate_events']} gate events, {lg['tilt_samples']} tilt "
          f"samples; replay {result['replay_steps']} steps; gates matched {result['gates_matched']}, missing "
          f"{result['gates_missing']}, extra {result['gates_extra']}")
    print(f"fit_s {result['fit_s']:.1f} s ({result['fit_nfev']} evaluations); max relative error of mu, b, "
          f"force_scale, gate_latency_s {100 * result['fit_max_rel_error_mechanics']:.2f}%")
    if "fit_with_ci_s" in result:
        print(f"fit_with_ci_s {result['fit_with_ci_s']:.1f} s; truth inside 95% CI: "
              f"{result['truth_inside_ci95']}")
    print(f"machine: {result['machine']['cpu']}, load {result['machine']['load_average_1min_at_start']}; "
          f"written to {args.out}")
    return check(result, TARGETS)


if __name__ == "__main__":
    sys.exit(main())
