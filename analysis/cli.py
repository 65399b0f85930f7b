"""``emass analyze``, ``emass fit`` and ``emass summary``: the analysis part's commands.

A RUN argument is a ``.emlog`` file (every scenario run in it), or a run number / UUID prefix from the run
catalogue (``--data-dir``, default as for ``emass runs``), which selects that run of its log.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from .errors import RunDataError


def _cli_error(text: str) -> Exception:
    from emass.bench.cli import CliError

    return CliError(text)


def _data_dir(args: argparse.Namespace) -> Path:
    from emass.bench.catalogue import default_data_dir

    return Path(args.data_dir) if args.data_dir else default_data_dir()


def resolve_runs(
    items: list[str], data_dir: Path, salvage: bool = False
) -> tuple[list[Any], list[str]]:
    """RUN arguments -> RunLog objects (log order within a file), and what was skipped and why.

    A log damaged in the middle stops the command (one line naming the file, the offset and the record)
    unless ``salvage``: then the damaged stretches are skipped, with a warning on stderr."""
    from emass.bench.catalogue import Catalogue
    from emass.bench.log import check_readable

    from .runlog import load_runs

    def checked(path: str | Path) -> str | Path:
        warning = check_readable(path, salvage=salvage)
        if warning:
            print(f"emass: warning: {warning}", file=sys.stderr)
        return path

    runs: list[Any] = []
    skipped: list[str] = []
    cat = None
    try:
        for item in items:
            p = Path(item)
            if p.exists():
                if p.is_dir():
                    raise _cli_error(f"{item} is a directory; give a .emlog file or a run id")
                runs.extend(load_runs(checked(p), skipped=skipped, salvage=salvage))
                continue
            if p.suffix == ".emlog" or "/" in item:
                raise _cli_error(f"log file {item} does not exist")
            if cat is None:
                cat = Catalogue(data_dir, readonly=True)
            row = cat.get_run(item)
            if not Path(row.log_path).exists():
                raise RunDataError(f"run {item}: its log {row.log_path} does not exist")
            runs.extend(load_runs(checked(row.log_path), [row.run_id], salvage=salvage))
    finally:
        if cat is not None:
            cat.close()
    seen: set[str] = set()
    unique = [r for r in runs if not (r.run_id in seen or seen.add(r.run_id))]
    if not unique:
        raise RunDataError("no run to analyse: " + ("; ".join(skipped) if skipped else "none given"))
    return unique, skipped


def _load_config(path: str | None) -> tuple[Any, str]:
    from emass.sim_backend.physics.config import DEFAULT_CONFIG_PATH, load_config

    return load_config(path), str(path or DEFAULT_CONFIG_PATH)


def cmd_analyze(args: argparse.Namespace) -> int:
    """Re-simulate each run, compare, write metrics.json, report.html, plots and analysis.rrd."""
    from .compare import compare_run
    from .report import write_report
    from .resim import Resimulator

    if args.match_window <= 0:
        raise _cli_error(f"--match-window must be > 0 ms, got {args.match_window}")
    cfg, label = _load_config(args.config)
    runs, skipped = resolve_runs(args.runs, _data_dir(args), args.salvage)
    resim = Resimulator(cfg)
    comps = [compare_run(r, resim.simulate(r, anchored=not args.open_loop), args.match_window / 1e3)
             for r in runs]
    metrics = write_report(comps, args.out, config_label=label, rrd=not args.no_rrd,
                           replay="open_loop" if args.open_loop else "anchored")
    metrics["skipped"] = skipped
    if args.json:
        json.dump(metrics, sys.stdout, default=str)
        print()
        return 0
    for s in skipped:
        print(f"skipped: {s}")
    print(
        f"{'run':22s} {'scenario':10s} {'status':8s} {'edges':>5s} {'match':>5s} {'miss':>4s} {'extra':>5s} "
        f"{'err mean':>9s} {'err rms':>8s} {'settle meas':>11s} {'settle sim':>10s} {'entry meas':>10s} "
        f"{'entry sim':>9s}"
    )
    for c, m in zip(comps, metrics["runs"], strict=True):
        g, te, st = m["gates"], m["gates"]["time_error"], m["settle"]
        print(
            f"{c.run.label:22s} {str(m['run']['scenario']):10s} {str(m['run']['status']):8s} "
            f"{g['measured']:5d} {g['matched']:5d} {g['missing']:4d} {g['extra']:5d} "
            f"{_ms(te['mean_ms']):>9s} {_ms(te['rms_ms']):>8s} {_s(st.get('measured_s')):>11s} "
            f"{_settle_sim(st):>10s} {_s(st.get('measured_entry_s')):>10s} "
            f"{_s(st.get('simulated_entry_s')):>9s}"
        )
    print(SETTLE_LEGEND)
    for c, m in zip(comps, metrics["runs"], strict=True):
        for note in m["notes"]:
            if note.startswith("the replay follows only"):  # the comparison itself is in doubt: say so here
                print(f"note: {c.run.label}: {note}")
    print(f"report {metrics['files']['html']}\nmetrics {metrics['files']['metrics']}")
    if metrics["files"].get("rrd"):
        print(f"rrd {metrics['files']['rrd']}")
    return 0


SETTLE_LEGEND = (
    "settle: the device's rule (SPEC 3.3: both magnets in the SETTLE_TOL_DEG band for SETTLE_TIME_S), "
    "meas = the device's report, sim = the same rule on the replay; 'cut' = the replay entered the band "
    "later than the device and the next run moved the magnets before SETTLE_TIME_S had passed.\n"
    "entry: the last entry into the band within the run window, meas = the device's report minus "
    "SETTLE_TIME_S (or its MAGNET_STATE estimates), sim = the replay; metrics.json has both rules in full.")


FOLLOW_RMS_MS = 2.0
"""`emass fit` warns when a run's gate timing rms at the fitted values is above this (a replay that follows
a run is within the gates' jitter and a coil driver's loop period: the simulated driver 0.03 ms, the
emulated firmware driven by its pin record 0.3 ms)."""


def _settle_sim(st: dict[str, Any]) -> str:
    """The simulated settle time, or 'cut' when what followed the run censored it (settle_metrics)."""
    status = str((st.get("device_rule") or {}).get("simulated_status", ""))
    if st.get("simulated_s") is None and status.startswith("cut"):
        return "cut"
    return _s(st.get("simulated_s"))


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}ms"


def _s(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}s"


def _split(items: list[str]) -> list[str]:
    return [x for item in items for x in item.split(",") if x]


def cmd_fit(args: argparse.Namespace) -> int:
    """Identify model parameters from runs; write the fitted config TOML and a JSON report beside it."""
    from .fit import fit_runs, parse_param_names, write_config_toml

    names = parse_param_names(args.params)
    cfg, label = _load_config(args.config)
    data_dir = _data_dir(args)
    runs, skipped = resolve_runs(args.runs, data_dir, args.salvage)
    validation = resolve_runs(_split(args.validate), data_dir, args.salvage)[0] if args.validate else []
    val_ids = {r.run_id for r in validation}
    runs = [r for r in runs if r.run_id not in val_ids]
    if args.holdout:
        if args.holdout >= len(runs):
            raise _cli_error(f"--holdout {args.holdout} leaves no run to fit ({len(runs)} given)")
        validation = validation + runs[-args.holdout :]
        runs = runs[: -args.holdout]
    if not runs:
        raise _cli_error("every run given is a validation run: nothing left to fit")
    result = fit_runs(runs, names, cfg, validation=validation, jackknife=not args.no_jackknife,
                      replay=args.replay.replace("-", "_"))
    out = Path(args.out)
    sources = [f"{r.path.name}:{r.run_id[:8]}" for r in runs]
    write_config_toml(result, out, sources)
    report = {
        "config_in": label,
        "config_out": str(out),
        "fit_runs": [r.summary() for r in runs],
        "validation_runs": [r.summary() for r in validation],
        "skipped": skipped,
        **result.as_dict(),
    }
    side = out.with_suffix(".fit.json")
    side.write_text(json.dumps(report, indent=1, default=str))
    if args.json:
        json.dump(report, sys.stdout, default=str)
        print()
        return 0 if result.success else 1
    print(
        f"fitted on {len(runs)} run(s), {result.n_residuals} residuals, {result.nfev} model evaluations, "
        f"{result.elapsed_s:.1f} s"
    )
    for n in names:
        ci = result.ci95[n]
        ci_txt = f"95% CI [{ci[0]:.6g}, {ci[1]:.6g}]" if ci else "no CI"
        print(f"  {n:20s} {result.values[n]:12.6g}   (start {result.initial[n]:.6g})  {ci_txt}")
    for title, mets in (
        ("fit runs", result.fit_runs),
        ("held-out, start values", result.validation_initial),
        ("held-out, fitted", result.validation_runs),
    ):
        for m in mets:
            print(
                f"  {title:24s} {m.run_id[:8]} gate rms {_ms(m.gate_rms_ms)} matched {m.matched} missing "
                f"{m.missing} extra {m.extra}"
                + (f" tilt rms {m.tilt_rms_deg:.3f} deg" if m.tilt_rms_deg is not None else "")
            )
    for m in result.fit_runs:
        if m.matched < 0.9 * (m.matched + m.missing) or (m.gate_rms_ms or 0.0) > FOLLOW_RMS_MS:
            # the model cannot follow the run even at the fitted values: the estimates and their intervals
            # (which assume it can) are not to be used
            print(f"warning: run {m.run_id[:8]}: the fitted replay follows {m.matched} of "
                  f"{m.matched + m.missing} measured gate edges, rms {_ms(m.gate_rms_ms)} (see `emass "
                  "analyze` of it: the logged COIL_STATEs may not be the coils' input); do not use these "
                  "estimates")
    print(f"config {out}\nreport {side}")
    return 0 if result.success else 1


def cmd_summary(args: argparse.Namespace) -> int:
    """Summary of the run catalogue, per scenario / law / backend, filtered."""
    import pandas as pd

    from .summary import RunFilter, group_summary, runs_table

    flt = RunFilter.parse(args.scenario, args.backend, args.status, args.since, args.until)
    df = runs_table(_data_dir(args), flt)
    groups = group_summary(df)
    if args.csv:
        (df if args.runs else groups).drop(columns=["started"], errors="ignore").to_csv(args.csv, index=False)
    if args.json:
        table = df.drop(columns=["started"]) if args.runs else groups
        print(table.to_json(orient="records"))
        return 0
    if df.empty:
        print("no runs match")
        return 0
    with pd.option_context("display.width", 160, "display.max_columns", 30, "display.precision", 4):
        if args.runs:
            print(
                df[
                    [
                        "number",
                        "run_id",
                        "started_wall",
                        "scenario",
                        "law_name",
                        "status",
                        "backend",
                        "settle_time_s",
                        "final_angle1_deg",
                        "final_angle2_deg",
                    ]
                ].to_string(index=False)
            )
            print()
        print(groups.to_string(index=False))
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``analyze``, ``fit`` and ``summary`` to the ``emass`` command line."""
    data_help = "where the run catalogue lives (default $EMASS_DATA_DIR, else ~/.local/share/emass)"
    salvage_help = ("read a log damaged in the middle by skipping the damaged stretches (warned on stderr); "
                    "without it such a log is an error")
    cfg_help = (
        "physics config TOML of the model (default: the packaged default.toml; e.g. a file written by "
        "`emass fit`)"
    )
    p = subparsers.add_parser(
        "analyze",
        help="compare runs with their re-simulation: metrics.json, HTML report, .rrd",
        description="Re-simulate each run from its logged coil currents and initial state, align it with the "
        "log by device time and gate sequence, and write DIR/metrics.json, DIR/report.html (plots of "
        "measured "
        "vs simulated angles, CoG, tilt, gate errors) and DIR/analysis.rrd.",
    )
    p.add_argument("runs", nargs="+", metavar="RUN", help="a .emlog file (all its runs) or a run number / id")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    p.add_argument("--config", metavar="FILE", help=cfg_help)
    p.add_argument("--data-dir", metavar="DIR", help=data_help)
    p.add_argument("--no-rrd", action="store_true", help="do not write analysis.rrd")
    p.add_argument("--open-loop", action="store_true",
                   help="replay the logged currents open loop from the segment start, never re-anchored at "
                   "the measured gate edges (exact while it lasts; long sessions drift apart, see "
                   "emass.analysis.resim)")
    p.add_argument(
        "--match-window",
        type=float,
        default=20.0,
        metavar="MS",
        help="a predicted gate edge pairs with a measured one within this many ms (default 20)",
    )
    p.add_argument("--json", action="store_true", help="print metrics as one JSON document")
    p.add_argument("--salvage", action="store_true", help=salvage_help)
    p.set_defaults(func=cmd_analyze)

    p = subparsers.add_parser(
        "fit",
        help="identify friction, damping, force scale, gate latency, pendulum from runs",
        description="Least-squares identification of model parameters from runs (scipy.optimize), with 95% "
        "confidence intervals and validation on held-out runs; writes a complete physics config TOML that "
        "`sim://?config=FILE` and the simulation accept, and FILE.fit.json with the details.",
    )
    p.add_argument("runs", nargs="+", metavar="RUN", help="a .emlog file (all its runs) or a run number / id")
    p.add_argument(
        "--params",
        default="mu,b,force_scale,gate_latency_s",
        metavar="LIST",
        help="comma-separated parameters to fit: mu, b, force_scale, gate_latency_s, mu_static_ratio, "
        "pivot_to_cog_m, tilt_damping_ratio (default mu,b,force_scale,gate_latency_s)",
    )
    p.add_argument("--out", required=True, metavar="FILE", help="the fitted config TOML to write")
    p.add_argument(
        "--validate",
        action="append",
        default=[],
        metavar="RUN",
        help="a held-out run (file or id), evaluated but not fitted; repeatable",
    )
    p.add_argument(
        "--holdout",
        type=int,
        default=0,
        metavar="N",
        help="hold out the last N of the given runs for validation",
    )
    p.add_argument("--config", metavar="FILE", help=cfg_help + "; the start values and all other parameters")
    p.add_argument("--data-dir", metavar="DIR", help=data_help)
    p.add_argument(
        "--replay",
        choices=["open-loop", "anchored"],
        default="open-loop",
        help="open-loop: every parameter from the open-loop replay (exact while it lasts: runs that start "
        "from rest); anchored: for long sessions, friction, damping and force scale from the replay "
        "re-anchored at every measured gate edge, the gate latency (which re-anchoring hides) from the "
        "first 0.4 s of the runs that start from rest, open loop (default open-loop)",
    )
    p.add_argument(
        "--no-jackknife",
        action="store_true",
        help="skip the leave-one-run-out refits (faster; CIs from the Jacobian only)",
    )
    p.add_argument("--json", action="store_true", help="print the fit report as one JSON document")
    p.add_argument("--salvage", action="store_true", help=salvage_help)
    p.set_defaults(func=cmd_fit)

    p = subparsers.add_parser(
        "summary",
        help="summary table across runs from the catalogue",
        description="Runs of the catalogue grouped by scenario, law and backend: counts, success rate, "
        "settle "
        "time statistics, mean final angles and CoG. Filters combine.",
    )
    p.add_argument("--data-dir", metavar="DIR", help=data_help)
    p.add_argument("--scenario", metavar="S", help="1..4 (motor I..IV), I..IV, neutral or custom")
    p.add_argument(
        "--backend", metavar="NAME", help="backend (SIMULATED, ...) or port scheme (sim, emu, /dev/)"
    )
    p.add_argument(
        "--status", choices=["success", "abort", "fail", "running"], help="only runs with this status"
    )
    p.add_argument("--since", metavar="DATE", help="runs started at or after this ISO date/time (UTC)")
    p.add_argument("--until", metavar="DATE", help="runs started at or before this ISO date/time (UTC)")
    p.add_argument("--runs", action="store_true", help="also list the individual runs")
    p.add_argument("--csv", metavar="FILE", help="write the table (groups, or runs with --runs) as CSV")
    p.add_argument("--json", action="store_true", help="print the table as JSON records")
    p.set_defaults(func=cmd_summary)
