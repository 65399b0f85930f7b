"""``emass sim reproduce`` and ``emass sim run``: the physics model from the command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from emass.protocol.errors import ConfigError


def _cli_error(message: str) -> Exception:
    from emass.protocol.errors import UsageError

    return UsageError(message)


def _load(path: str | None):  # noqa: ANN202 - MechanismConfig, imported lazily to keep --help fast
    from .config import load_config

    try:
        return load_config(path)
    except ConfigError as exc:
        raise _cli_error(str(exc)) from exc


def cmd_reproduce(args: argparse.Namespace) -> int:
    from .reproduce import run_reproduction

    cfg = _load(args.config)
    t0 = time.perf_counter()
    try:
        data = run_reproduction(Path(args.out), cfg, plots=not args.no_plots)
    except ConfigError as exc:
        raise _cli_error(str(exc)) from exc
    except OSError as exc:
        raise _cli_error(f"cannot write the report to {args.out}: {exc}") from exc
    out = Path(args.out)
    print(f"wrote {out / 'reproduction.json'} and {out / 'report.md'} in {time.perf_counter() - t0:.1f} s")
    for n in range(1, 5):
        e, im = data[f"malfunction_{n}"], data["improved"][f"malfunction_{n}"]
        print(f"  malfunction {n}: eq. 13 settle {e['settle_s']} s, improved {im['settle_s']} s")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from .config import SCENARIOS
    from .dynamics import LawSpec, Model
    from .geometry import cog_xy_m

    cfg = _load(args.config)
    changes = {}
    if args.coupling:
        changes["drive.coupling"] = args.coupling
    if args.driver:
        changes["drive.driver"] = args.driver
    if args.electrical:
        changes["drive.electrical"] = args.electrical
    try:
        cfg = cfg.replace(**changes) if changes else cfg
        if args.scenario not in SCENARIOS:
            raise ConfigError(f"--scenario must be 1..4 (Table 2), got {args.scenario}")
        if args.duration <= 0:
            raise ConfigError(f"--duration must be > 0 s, got {args.duration}")
        sc = SCENARIOS[args.scenario]
        model = Model(cfg)
        law = LawSpec(args.law, sc.coils, sc.targets_deg, dwell_s=args.dwell)
        t0 = time.perf_counter()
        res = model.simulate(law, args.duration)
        wall = time.perf_counter() - t0
    except ConfigError as exc:
        raise _cli_error(str(exc)) from exc
    import numpy as np

    x, y = cog_xy_m(cfg, np.array(res.final_deg))
    out = {"scenario": sc.number, "failed_motor": sc.failed_motor, "law": args.law,
           "coupling": cfg.drive.coupling, "driver": cfg.drive.driver, "duration_s": res.duration_s,
           "settle_s": res.settle_s(), "final_deg": list(res.final_deg), "targets_deg": list(sc.targets_deg),
           "cog_m": [float(x), float(y)], "max_overshoot_m": list(res.max_overshoot_m), "wall_s": wall}
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        print()
    else:
        settle = "does not settle" if out["settle_s"] is None else f"settles in {out['settle_s']:.3f} s"
        print(f"malfunction {sc.number} (motor {sc.failed_motor}), law {args.law}, "
              f"{cfg.drive.coupling} coupling: {settle}; "
              f"final {res.final_deg[0]:.2f} / {res.final_deg[1]:.2f} deg (targets "
              f"{sc.targets_deg[0]} / {sc.targets_deg[1]}), CoG ({x * 1000:.2f}, {y * 1000:.2f}) mm; "
              f"{res.duration_s:.1f} s simulated in {wall * 1000:.1f} ms")
    return 0


def register_sim_commands(sim_subparsers: argparse._SubParsersAction) -> None:
    """Add ``reproduce`` and ``run`` to ``emass sim``."""
    p = sim_subparsers.add_parser("reproduce", help="paper-vs-model reproduction report",
                                  description="Run the paper's simulation tests (Sections 3.3-3.4) and our "
                                  "improved law; write reproduction.json, report.md and PNG plots to --out.")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--config", help="mechanism config TOML (default: the packaged default.toml)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots (faster)")
    p.set_defaults(func=cmd_reproduce)

    r = sim_subparsers.add_parser("run", help="simulate one malfunction scenario",
                                  description="Simulate one Table 2 malfunction scenario with a control law.")
    r.add_argument("--scenario", type=int, required=True, help="1..4: the failed motor (Table 2)")
    r.add_argument("--law", choices=["eq13", "improved", "stepping"], default="eq13")
    r.add_argument("--coupling", choices=["machine", "paper"], help="override drive.coupling")
    r.add_argument("--driver", choices=["bidirectional", "unidirectional"], help="override drive.driver")
    r.add_argument("--electrical", choices=["ideal", "rl"], help="override drive.electrical")
    r.add_argument("--duration", type=float, default=4.0, help="simulated seconds (default 4)")
    r.add_argument("--dwell", type=float, default=1.0, help="stepping law: seconds per coil (default 1)")
    r.add_argument("--config", help="mechanism config TOML")
    r.add_argument("--json", action="store_true", help="print the result as JSON")
    r.set_defaults(func=cmd_run)
