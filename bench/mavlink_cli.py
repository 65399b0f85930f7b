"""``emass mavlink``: join a MAVLink network and run the E-MASS scenario of whichever motor fails."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from emass.bench.mavlink_link import TlogWriter
from emass.bench.mavlink_trigger import (
    MAV_AUTOPILOT_GENERIC,
    MAV_AUTOPILOT_INVALID,
    MAV_COMP_ID_ONBOARD_COMPUTER,
    MAV_RESULT_NAMES,
    MOTOR_MAP_PRESETS,
    MavlinkTrigger,
    MotorMap,
    TriggerConfig,
    parse_signing_key,
)
from emass.bench.mavlink_watchers import WATCHER_NAMES, WatcherConfig
from emass.protocol.errors import EmassError

MAV_AUTOPILOT_PX4 = 12
_AUTOPILOT_CHOICES = {"invalid": MAV_AUTOPILOT_INVALID, "generic": MAV_AUTOPILOT_GENERIC,
                      "px4": MAV_AUTOPILOT_PX4}

_EPILOG = """\
examples:
  emass mavlink --mav udpin:0.0.0.0:14550 --port /dev/ttyUSB0 --enable-injection
  emass mavlink --mav udpout:127.0.0.1:14540 --port 'sim://?clock=wall' --compid 1 --autopilot generic
  mavproxy.py --master=udpout:127.0.0.1:14550 --cmd="long INJECT_FAILURE 101 1 1"   # motor 1 off
  emass mavlink --mav udpin:127.0.0.1:14540 --port /dev/ttyUSB0 --follow-autopilot   # PX4's onboard link
    (PX4 forwards INJECT_FAILURE addressed to the whole vehicle, target 1/0, to this link; one addressed
    to its component 1 alone it keeps, and the bridge cannot know the motor: make test-sitl)

MAV_CMD_INJECT_FAILURE (420), FAILURE_UNIT_SYSTEM_MOTOR (101): FAILURE_TYPE_OFF (1) of autopilot motor N
starts the scenario of paper motor MAP[N]; FAILURE_TYPE_OK (0) returns the magnets to neutral. Injection
needs SYS_FAILURE_EN=1 (--enable-injection, or PARAM_SET from a ground station). Default motor map
(PX4 and ArduPilot quad-X): 1=I,2=III,3=IV,4=II (see emass.bench.mavlink_requests.MotorMap).

recovery: while the coil driver has a latched fault (WATCHDOG, OVER_TEMPERATURE, ...) or is unreachable,
our HEARTBEAT says MAV_STATE_CRITICAL and a STATUSTEXT names the fault; failures are refused (FAILED).
INJECT_FAILURE OK (e.g. `long INJECT_FAILURE 101 0 0`) clears WATCHDOG, OVER_TEMPERATURE and COIL_ON_TIME
(CLEAR_FAULTS) and returns the magnets to neutral; other faults and ESTOP need the operator at the bench.
A failure during a neutral return pre-empts it.

Every MAVLink frame is also written to a .tlog beside the run log (MAVProxy/QGC can replay it).
"""


def _cli_error(message: str) -> Exception:
    from emass.bench.cli import CliError

    return CliError(message)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "mavlink", help="MAVLink fault trigger: a motor failure on the vehicle's network starts its scenario",
        description="Join a MAVLink network as a companion component (HEARTBEAT as MAV_TYPE_ONBOARD_"
        "CONTROLLER) and react to MAV_CMD_INJECT_FAILURE and, optionally, to real ESC faults by running the "
        "E-MASS scenario of the failed motor on the coil driver. Every MAVLink message received, sent or "
        "rejected goes into the session's run log.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mav", required=True, metavar="URL",
                   help="pymavlink connection string: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                   "tcpin:HOST:PORT or a serial device (/dev/ttyACM0,57600)")
    p.add_argument("--port", required=True, metavar="URL",
                   help="coil-driver link: serial device, /dev/rfcomm0, socket://HOST:PORT, sim://")
    p.add_argument("--sysid", type=int, default=1, help="our MAVLink system id (the vehicle's; default 1)")
    p.add_argument("--compid", type=int, default=MAV_COMP_ID_ONBOARD_COMPUTER,
                   help="our MAVLink component id (default 191, MAV_COMP_ID_ONBOARD_COMPUTER)")
    p.add_argument("--autopilot", choices=sorted(_AUTOPILOT_CHOICES), default="invalid",
                   help="HEARTBEAT autopilot field: 'invalid' for a companion (default); 'generic' or 'px4' "
                   "with --compid 1 to pose as the autopilot of a bench without one (MAVSDK talks only to "
                   "autopilots)")
    p.add_argument("--enable-injection", action="store_true",
                   help="start with SYS_FAILURE_EN=1 (default 0: every INJECT_FAILURE is DENIED until a "
                   "peer sets the parameter)")
    p.add_argument("--motor-map", default="quad-x", metavar="MAP",
                   help=f"autopilot motor -> paper motor: a preset ({', '.join(sorted(MOTOR_MAP_PRESETS))}) "
                   "or pairs like 1=I,2=III,3=IV,4=II (default quad-x)")
    p.add_argument("--signing-key", metavar="KEY",
                   help="require MAVLink 2 signing: 64 hex digits, or a passphrase (key = sha256, as "
                   "MAVProxy's `signing key`, which uses only the first word). Unsigned or wrongly signed "
                   "messages are rejected and logged")
    p.add_argument("--signing-key-file", metavar="FILE", help="read --signing-key from a file")
    p.add_argument("--follow-autopilot", action="store_true",
                   help="also react to INJECT_FAILURE addressed to our system's autopilot (component 1) once "
                   "the autopilot ACKs it ACCEPTED (its motor is then off); we send no ACK for those")
    p.add_argument("--watch", default="", metavar="LIST",
                   help=f"real-fault watchers to enable (default none): {','.join(WATCHER_NAMES)} or all")
    p.add_argument("--rpm-collapse-fraction", type=float, default=0.25,
                   help="rpm watchers: a motor below this fraction of the others' median trips (0.25)")
    p.add_argument("--rpm-min", type=float, default=1000.0,
                   help="rpm watchers: the others must spin at least this fast (rpm, 1000)")
    p.add_argument("--rpm-hold-s", type=float, default=0.2, help="rpm watchers: for this long (s, 0.2)")
    p.add_argument("--output-range", default="1000:2000", metavar="MIN:MAX",
                   help="motor-output watcher: the range of a motor output (PWM us, 1000:2000)")
    p.add_argument("--output-saturation", type=float, default=0.95,
                   help="motor-output watcher: one output at or above this fraction of the range ... (0.95)")
    p.add_argument("--output-others-max", type=float, default=0.75,
                   help="... while the others' median is at most this fraction (0.75) ...")
    p.add_argument("--output-hold-s", type=float, default=0.3, help="... for this long (s, 0.3)")
    p.add_argument("--autopilot-compid", type=int, default=1,
                   help="our vehicle's autopilot component: the only one whose HEARTBEAT, telemetry and "
                   "ACKs the watchers and --follow-autopilot trust (default 1)")
    p.add_argument("--no-tlog", action="store_true", help="do not write the .tlog beside the run log")
    p.add_argument("--telemetry-rate", type=float, default=4.0, metavar="HZ",
                   help="NAMED_VALUE_FLOAT/INT rate (CoG, magnet angles, scenario state; 0 = off; 4)")
    p.add_argument("--no-pre-arm", action="store_true",
                   help="do not arm the coil driver at start (the first trigger then waits for ARM, "
                   "adding up to a device heartbeat period of latency)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="coil-driver parameter set after the handshake (protocol/SPEC.md §3.4), repeatable, "
                   "e.g. --param CONTROL_LAW=12 --param WATCHDOG_TIMEOUT_S=1")
    p.add_argument("--duration", type=float, default=0.0, metavar="S",
                   help="exit after S seconds (default 0: until Ctrl-C / SIGTERM)")
    p.add_argument("--data-dir", metavar="DIR", help="runs, logs and catalogue directory")
    p.add_argument("--note", help="operator note for the session's runs")
    p.add_argument("--json", action="store_true", help="print decisions and the summary as JSON lines")
    p.set_defaults(func=_run)


def build_trigger_config(args: argparse.Namespace) -> TriggerConfig:
    """TriggerConfig from the parsed options (raises ConfigError with the option named)."""
    key = None
    if args.signing_key_file:
        try:
            with open(args.signing_key_file, encoding="utf-8") as fh:
                key = parse_signing_key(fh.read().strip())
        except OSError as exc:
            raise _cli_error(f"--signing-key-file {args.signing_key_file}: {exc.strerror}") from exc
    elif args.signing_key:
        key = parse_signing_key(args.signing_key)
    low, sep, high = args.output_range.partition(":")
    try:
        output_min, output_max = float(low), float(high)
    except ValueError:
        sep = ""
    if not sep:
        raise _cli_error(f"--output-range {args.output_range!r}: expected MIN:MAX, e.g. 1000:2000")
    watchers = WatcherConfig.parse(args.watch, rpm_collapse_fraction=args.rpm_collapse_fraction,
                                   rpm_min_spinning=args.rpm_min, rpm_hold_s=args.rpm_hold_s,
                                   output_min=output_min, output_max=output_max,
                                   output_saturation=args.output_saturation,
                                   output_others_max=args.output_others_max, output_hold_s=args.output_hold_s)
    return TriggerConfig(mav_url=args.mav, system_id=args.sysid, component_id=args.compid,
                         heartbeat_autopilot=_AUTOPILOT_CHOICES[args.autopilot],
                         failure_enabled=args.enable_injection, motor_map=MotorMap.parse(args.motor_map),
                         signing_key=key, watchers=watchers, telemetry_rate_hz=args.telemetry_rate,
                         follow_autopilot=args.follow_autopilot, autopilot_component=args.autopilot_compid)


def parse_params(items: list[str]) -> dict[str, float]:
    """``["CONTROL_LAW=12", ...]`` -> {"CONTROL_LAW": 12.0} (names and ranges checked by the session)."""
    params: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            params[name.strip().upper()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise _cli_error(f"--param {item!r}: expected NAME=VALUE, e.g. --param CONTROL_LAW=12")
    return params


def coil_driver_url(port: str) -> str:
    """The session URL for ``--port``: MAVLink peers live on the wall clock, so a simulated coil driver must
    too (``sim://`` and ``emu://`` default to the lockstep virtual clock, which only advances while the host
    waits)."""
    if not port.startswith(("sim://", "emu://")):
        return port
    query = port.split("?", 1)[1] if "?" in port else ""
    options = dict(item.split("=", 1) for item in query.split("&") if "=" in item)
    if options.get("clock", "virtual") == "wall":
        return port
    if "clock" in options:
        raise _cli_error(f"--port {port}: MAVLink peers run on the wall clock; use clock=wall "
                         f"(e.g. {port.split('://', 1)[0]}://?clock=wall)")
    return port + ("&" if "?" in port else "?") + "clock=wall"


def _run(args: argparse.Namespace) -> int:
    from emass.bench.mavlink_session import SessionFaultTarget
    from emass.bench.session import Session, SessionConfig

    try:
        config = build_trigger_config(args)
        # generate/import the 1.7 MB dialect module *before* the session arms the device: importing it holds
        # the GIL for a few hundred ms, which would starve the session's heartbeats (device WATCHDOG fault)
        from emass.bench.mavlink_dialect import load_dialect
        from pymavlink import mavutil  # noqa: F401

        load_dialect()
    except EmassError as exc:
        raise _cli_error(str(exc)) from exc

    def say(obj: dict[str, Any]) -> None:
        if args.json:
            print(json.dumps(obj), flush=True)
        else:
            print(f"{time.strftime('%H:%M:%S')} {obj.get('text', '')}", flush=True)

    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    target = SessionFaultTarget()
    try:
        # the MAVLink connection first: a bad --mav fails before the coil driver is touched
        endpoint = MavlinkTrigger(config, target)
    except EmassError as exc:
        raise _cli_error(f"--mav {args.mav}: {exc}") from exc
    try:
        port = coil_driver_url(args.port)
        session_cfg = SessionConfig(port=port, data_dir=args.data_dir, operator_note=args.note,
                                    params=parse_params(args.param), install_signal_handlers=False)
        with Session(session_cfg) as session:
            target.session = session
            if not args.no_tlog and session.log_path is not None:
                endpoint.tlog = TlogWriter(Path(session.log_path).with_suffix(".tlog"))
            if not args.no_pre_arm:
                session.arm()  # a trigger must not wait for ARM (up to one 200 ms device heartbeat)
            endpoint.on_decision = lambda source, result, text: say(
                {"event": "decision", "source": source, "result": MAV_RESULT_NAMES.get(result, result),
                 "text": f"{source}: {MAV_RESULT_NAMES.get(result, result)} ({text})"})
            say({"event": "ready", "mav": args.mav, "port": port, "sysid": config.system_id,
                 "compid": config.component_id, "motor_map": config.motor_map.describe(),
                 "injection_enabled": config.failure_enabled, "signing": config.signing_key is not None,
                 "watchers": sorted(config.watchers.enabled),
                 "text": f"listening on {args.mav} as {config.system_id}/{config.component_id}, coil driver "
                 f"{port}, motor map {config.motor_map.describe()}, SYS_FAILURE_EN="
                 f"{int(config.failure_enabled)}"})
            endpoint.start()  # subscribes to the session's status and starts answering MAVLink
            try:
                deadline = time.monotonic() + args.duration if args.duration > 0 else None
                while not stop.is_set():
                    if deadline is not None and time.monotonic() >= deadline:
                        break
                    if endpoint.fatal is not None:
                        raise _cli_error(f"the MAVLink endpoint stopped: {endpoint.fatal!r}")
                    stop.wait(0.1)
            finally:
                endpoint.stop()
                if endpoint.tlog is not None:
                    endpoint.tlog.close()
                s = endpoint.stats
                say({"event": "summary", "received": s.received, "sent": s.sent, "commands": s.commands,
                     "duplicates": s.duplicates, "rejected_signature": s.rejected_signature,
                     "acks": s.acks, "scenarios_started": s.scenarios_started, "runs": target.run_ids,
                     "watcher_trips": s.watcher_trips, "log_errors": s.log_errors,
                     "faults_cleared": s.faults_cleared, "preempted": s.preempted,
                     "ftp_refused": s.ftp_refused, "rejected_replay": s.rejected_replay,
                     "log": str(session.log_path) if session.log_path else None,
                     "tlog": str(endpoint.tlog.path) if endpoint.tlog else None,
                     "text": f"{s.commands} INJECT_FAILURE ({s.duplicates} duplicates), "
                     f"{s.rejected_signature} rejected by signing, {s.scenarios_started} scenarios started, "
                     f"acks {s.acks}; log {session.log_path}"})
    except EmassError as exc:
        raise _cli_error(str(exc)) from exc
    finally:
        endpoint.stop()  # idempotent: closes the MAVLink socket on every path
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0


if __name__ == "__main__":  # pragma: no cover - `emass mavlink` is the entry point
    from emass.bench.cli import main

    sys.exit(main(["mavlink", *sys.argv[1:]]))
