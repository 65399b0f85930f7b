"""``emass flight trim``: the three-rotor trim of the S500 against the CoG shift; ``emass flight sim``: the
RotorPy flight model with a motor failing.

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

    s = fsub.add_parser("sim", help="fly the S500 on RotorPy: a motor fails, E-MASS shifts the CoG")
    s.add_argument("--config", metavar="FILE", help="mechanism config TOML")
    s.add_argument("--motor", choices=("I", "II", "III", "IV"), default="I", help="the motor that fails")
    s.add_argument("--fail-at", type=float, default=1.0, metavar="S", help="failure time (s)")
    s.add_argument("--duration", type=float, default=6.0, metavar="S", help="simulated time (s)")
    s.add_argument("--controller", choices=("se3", "relaxed"), default="relaxed",
                   help="after the failure: RotorPy's SE(3) controller (no fault tolerance) or Mueller & "
                   "D'Andrea's relaxed-hover controller")
    s.add_argument("--emass", choices=("off", "physics", "ideal"), default="physics",
                   help="the magnets after the failure: stay (off), move as the physics model moves them "
                   "(physics), or jump to Table 2's targets (ideal)")
    s.add_argument("--law", choices=("improved", "eq13"), default="improved",
                   help="the coil law of --emass physics: the project's improved law or the paper's eq. 13")
    s.add_argument("--detect-delay", type=float, default=0.0, metavar="S",
                   help="time from the failure to the controller switch and the magnets' start")
    s.add_argument("--max-thrust-n", type=float, metavar="N", help="largest thrust of one rotor")
    s.add_argument("--port", metavar="URL",
                   help="take the magnets' angles from this coil driver (sim://?clock=virtual, emu://, a "
                   "serial port): its scenario for --motor starts at the switch (overrides --emass)")
    s.add_argument("--data-dir", metavar="DIR", help="where the coil driver's run log goes (with --port)")
    s.add_argument("--mav", metavar="URL",
                   help="the closed loop over MAVLink: be the vehicle's autopilot on this link to `emass "
                   "mavlink` (e.g. udpout:127.0.0.1:14560 to its --mav udpin:...; it needs "
                   "--enable-injection and a --telemetry-rate of 20 or more), send MAV_CMD_INJECT_FAILURE "
                   "at the switch, take the magnets from its EMASS_A1/A2 telemetry; paced to the wall clock")
    s.add_argument("--json", action="store_true", help="one JSON document on stdout")
    s.set_defaults(func=cmd_sim)
    r = fsub.add_parser("report", help="HTML + rerun report: the paper's magnets, sized for 60 mm, for d*")
    r.add_argument("--out", required=True, metavar="DIR", help="output directory (created)")
    r.add_argument("--config", metavar="FILE", help="mechanism config TOML")
    r.add_argument("--no-flights", action="store_true", help="trims only (seconds instead of minutes)")
    r.add_argument("--duration", type=float, default=8.0, metavar="S", help="length of each flight (s)")
    r.add_argument("--no-rrd", action="store_true", help="do not write flight.rrd")
    r.set_defaults(func=cmd_report)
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


def cmd_sim(args: argparse.Namespace) -> int:
    from emass.sim_backend.physics.config import load_config

    from .model import FlightSpec, fly

    cfg = load_config(args.config)
    spec = FlightSpec(motor=args.motor, fail_at_s=args.fail_at, duration_s=args.duration,
                      controller=args.controller, emass=args.emass, detect_delay_s=args.detect_delay,
                      law=args.law)
    if args.port and args.mav:
        raise SystemExit("emass flight sim: --port and --mav exclude each other")
    if args.mav:
        from .mavlink_loop import MavlinkMagnets

        start = args.fail_at + args.detect_delay
        with MavlinkMagnets(args.mav, args.motor, start, tuple(cfg.mechanics.initial_deg)) as mav:
            out = fly(cfg, spec, _vehicle(args), magnets=mav)
        summary = out.summary()
        summary.update({"emass": f"mavlink {args.mav}", "inject_failure_sent": mav.sent,
                        "inject_failure_ack": mav.ack_result, "telemetry_values": mav.telemetry,
                        "max_lag_s": round(mav.max_lag_s, 3)})
    elif args.port:
        from .device import DeviceMagnets

        start = args.fail_at + args.detect_delay
        with DeviceMagnets(args.port, args.motor, start, args.data_dir,
                           initial_deg=tuple(cfg.mechanics.initial_deg)) as dev:
            out = fly(cfg, spec, _vehicle(args), magnets=dev)
        summary = out.summary()
        summary["emass"] = f"device {args.port}"
        summary["device_run_id"] = dev.run_id
    else:
        out = fly(cfg, spec, _vehicle(args))
        summary = out.summary()
    if args.json:
        json.dump(summary, sys.stdout, default=float)
        sys.stdout.write("\n")
    else:
        for k, v in summary.items():
            print(f"{k:>28}: {v}")
    return 0 if summary.get("held_altitude") else 1


def cmd_report(args: argparse.Namespace) -> int:
    from emass.sim_backend.physics.config import load_config

    from .report import write_report

    metrics = write_report(load_config(args.config), args.out, flights=not args.no_flights,
                           duration_s=args.duration, rrd=not args.no_rrd)
    print(f"{args.out}/report.html: {len(metrics['trims'])} designs, {len(metrics['flights'])} flights")
    return 0
