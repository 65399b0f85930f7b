"""``emass flight trim``: the three-rotor trim of the S500 against the CoG shift.

Nothing heavy is imported at registration (the command line's start stays fast)."""

from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("flight", help="the S500 on three rotors: trim against the CoG shift, flight model",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    fsub = p.add_subparsers(dest="flight_command", metavar="ACTION")
    t = fsub.add_parser("trim", help="hover trims on three rotors against the CoG shift (static, spinning)")
    t.add_argument("--config", metavar="FILE",
                   help="mechanism config TOML (default: the packaged default.toml)")
    t.add_argument("--motor", choices=("I", "II", "III", "IV"), action="append",
                   help="failed motor (repeatable; default all four)")
    t.add_argument("--max-thrust-n", type=float, metavar="N",
                   help="largest thrust of one rotor (default 8.55 N, PX4's x500 model)")
    t.add_argument("--arm-m", type=float, metavar="M", help="arm length (default 0.24 m, S500)")
    t.add_argument("--shift-mm", type=float, action="append", metavar="MM",
                   help="CoG shifts towards the opposite motor to tabulate (repeatable; default 0..L/2)")
    t.add_argument("--no-relaxed", action="store_true", help="skip the tilted (relaxed-hover) solutions")
    t.add_argument("--json", action="store_true", help="one JSON document on stdout")
    t.set_defaults(func=cmd_trim)

    p.set_defaults(func=lambda args: _usage(p))


def _usage(p: argparse.ArgumentParser) -> int:
    p.print_help()
    return 2


def _vehicle(args: argparse.Namespace):  # noqa: ANN202 - the import is deferred
    from dataclasses import replace

    from .vehicle import S500

    v = S500()
    if getattr(args, "arm_m", None):
        v = replace(v, arm_m=args.arm_m)
    if args.max_thrust_n:
        v = v.with_max_thrust(args.max_thrust_n)
    return v


def cmd_trim(args: argparse.Namespace) -> int:
    from emass.sim_backend.physics.config import load_config

    from .trim import MOTORS, analyse, format_report

    cfg = load_config(args.config)
    shifts = tuple(x / 1000.0 for x in args.shift_mm) if args.shift_mm else None
    motors = tuple(args.motor) if args.motor else MOTORS
    result = analyse(cfg, _vehicle(args), shifts, relaxed=not args.no_relaxed, motors=motors)
    if args.json:
        json.dump(result, sys.stdout, default=float)
        sys.stdout.write("\n")
    else:
        print(format_report(result))
    return 0
