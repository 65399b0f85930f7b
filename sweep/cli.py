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


def cmd_sweep(args: argparse.Namespace) -> int:
    from emass.bench.cli import CliError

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
    return 0
