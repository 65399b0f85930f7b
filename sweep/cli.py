"""``emass sweep SPEC.toml --out DIR`` and ``emass sweep report DIR``: sweeps and Monte Carlo on Dask.

``--workers N`` starts a local cluster of N worker processes (default: one per core); ``--scheduler URL``
uses a running one (``dask scheduler`` and ``dask worker tcp://HOST:8786`` on the machines; every worker
needs this package installed and the output directory on a shared file system).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="run a parameter sweep / Monte Carlo on Dask (or: sweep report DIR)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", metavar="SPEC.toml", help="the sweep spec; or 'report' followed by DIR")
    p.add_argument("report_dir", nargs="?", metavar="DIR", help="(with 'report') the sweep directory")
    p.add_argument("--out", metavar="DIR", help="output directory (a rerun computes only missing points); "
                   "with 'report': the HTML file (default DIR/report.html)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="N", help="local cluster of N worker processes")
    g.add_argument("--scheduler", metavar="URL", help="an existing Dask scheduler (tcp://HOST:8786)")
    p.add_argument("--points-per-task", type=int, metavar="N", help="override the spec's points_per_task")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.set_defaults(func=cmd_sweep)

    d = sub.add_parser("design", help="the lightest swept mechanism that reaches a CoG shift in time",
                       description=(__import__("emass.sweep.design", fromlist=["x"]).__doc__ or ""),
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    d.add_argument("sweeps", nargs="+", metavar="DIR", help="sweep directories (emass sweep --out DIR)")
    d.add_argument("--total-mass", type=float, required=True, metavar="KG", help="the UAV's total mass")
    d.add_argument("--arm-m", type=float, required=True, metavar="M", help="arm length: the magnet circle's "
                   "radius must not exceed it")
    d.add_argument("--shift-mm", type=float, required=True, metavar="X", help="CoG shift needed")
    d.add_argument("--time-s", type=float, required=True, metavar="T", help="within this settle time")
    d.add_argument("--min-margin-c", type=float, default=0.0, metavar="C",
                   help="coil temperature margin below thermal.max_coil_temperature_c (default 0)")
    d.add_argument("--worst-over", action="append", default=[], metavar="KEY",
                   help="a swept key that is a condition, not a choice (e.g. "
                   "mechanics.friction_coefficient): qualify at all its values (repeatable)")
    d.add_argument("--top", type=int, default=10, metavar="N")
    d.add_argument("--json", action="store_true", help="one JSON document on stdout")
    d.set_defaults(func=cmd_design)


def cmd_design(args: argparse.Namespace) -> int:
    from .design import design

    found, counts = design([Path(x) for x in args.sweeps], args.total_mass, args.arm_m, args.shift_mm,
                           args.time_s, args.min_margin_c, args.top, tuple(args.worst_over))
    if args.json:
        print(json.dumps({"candidates": [c.as_dict() for c in found], "counts": counts}, default=str))
        return 0 if found else 1
    print(f"design: {counts.get('configurations', 0)} configurations ({counts['points']} points), "
          f"{counts.get('qualifying', 0)} reach {args.shift_mm:g} mm on {args.total_mass:g} kg within "
          f"{args.time_s:g} s")
    for k, c in enumerate(found, 1):
        margin = "unknown (no coil temperatures in the sweep)" if c.coil_temp_margin_c is None else \
            f"{c.coil_temp_margin_c:.1f} C"
        params = ", ".join(f"{n}={v:.4g}" if isinstance(v, float) else f"{n}={v}"
                           for n, v in c.params.items())
        print(f"{k:2d}. {c.mechanism_mass_kg * 1e3:.0f} g added, settles in {c.settle_time_s:.3f} s, shift "
              f"{c.shift_mm:.2f} mm, coil margin {margin}; law {c.law}; {params or 'base config'}")
    return 0 if found else 1


def cmd_sweep(args: argparse.Namespace) -> int:
    from emass.protocol.errors import UsageError as CliError

    if args.spec == "report":
        if not args.report_dir:
            raise CliError("sweep report: give the sweep directory (emass sweep report DIR)")
        from .report import write_report

        out = write_report(Path(args.report_dir), Path(args.out) if args.out else None)
        if args.json:
            print(json.dumps({"report": str(out)}))
        else:
            print(f"report {out}")
        return 0
    if args.report_dir:
        raise CliError(f"unexpected argument {args.report_dir!r} (emass sweep SPEC.toml --out DIR)")
    if not args.out:
        raise CliError("sweep: --out DIR is required")
    if args.workers is not None and args.workers < 1:
        raise CliError("--workers must be >= 1")
    from .runner import run_sweep
    from .spec import load_spec

    spec = load_spec(args.spec)
    outcome = run_sweep(spec, args.out, workers=args.workers, scheduler=args.scheduler,
                        progress=not args.no_progress and not args.json, points_per_task=args.points_per_task)
    if args.json:
        print(json.dumps(outcome.as_dict(), default=str))
    else:
        st = ", ".join(f"{k} {v}" for k, v in sorted(outcome.statuses.items())) or "nothing to compute"
        rate = f", {outcome.points_per_s:,.0f} points/s" if outcome.points_per_s else ""
        print(f"sweep: {outcome.computed} points computed ({st}), {outcome.already_done} were done, "
              f"{outcome.wall_s:.1f} s{rate}; results in {outcome.out_dir}/points", file=sys.stdout)
    if outcome.failed_tasks:
        print(f"sweep: {len(outcome.failed_tasks)} tasks failed (their points are missing; a rerun retries "
              f"them), the first: {outcome.failed_tasks[0]}", file=sys.stderr)
        return 1
    return 0
