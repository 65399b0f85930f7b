"""The bench commands of ``emass``: devices, run, step, coil, monitor, plan, runs, log, replay.

Length: over 800 lines, one handler per subcommand; the seam to split along is one module per command
group (runs/log/replay, plan, device commands), with the subcommand registry, not yet made.

One ``--port URL`` convention everywhere (a serial device such as /dev/ttyACM0 or /dev/rfcomm0,
socket://host:port, sim://?clock=virtual, the emulated firmware emu://...; ``$EMASS_PORT`` is the default).
Every run is logged (``DATA_DIR/logs``), catalogued (``DATA_DIR/runs.sqlite``) and gets an ``.rrd`` next to
its log; DATA_DIR is ``--data-dir``, else ``$EMASS_DATA_DIR``, else ``~/.local/share/emass``.
Exit status: 0 success, 1 a run did not succeed (aborted or failed), 2 a usage or device error
(printed as ``emass: error: ...`` saying what was wrong and what to do).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from emass.bench.errors import EmassError

# ---------------------------------------------------------------------------------------------- helpers


def _cli_error(text: str) -> Exception:
    from emass.bench.cli import CliError

    return CliError(text)


def _emit(args: argparse.Namespace, obj: Any, text: str | None = None) -> None:
    """``--json``: one JSON document on stdout; otherwise the human text."""
    if getattr(args, "json", False):
        print(json.dumps(obj, default=str, indent=None))
    elif text is not None:
        print(text)


def _handler(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Turn the project's errors into user-facing CLI errors (what was wrong and what to do)."""

    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except EmassError as exc:
            raise _cli_error(f"{exc}") from exc

    run.__doc__ = fn.__doc__
    return run


def _add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="machine-readable output: one JSON document on stdout")


def _add_data_dir(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data-dir",
        metavar="DIR",
        help="where logs and the run catalogue live (default $EMASS_DATA_DIR, else ~/.local/share/emass)",
    )


def _add_session_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("connection and session")
    g.add_argument(
        "--port",
        metavar="URL",
        default=os.environ.get("EMASS_PORT"),
        help="the coil driver: serial device (/dev/ttyACM0, /dev/rfcomm0), socket://host:port, "
        "sim://?clock=virtual (simulated driver), emu://... (emulated firmware); "
        "default $EMASS_PORT. `emass devices` lists what is there",
    )
    g.add_argument(
        "--baud", type=int, metavar="N", help="serial baud rate (default 115200; an HC-05 may be set to 9600)"
    )
    _add_data_dir(g)  # type: ignore[arg-type]
    g.add_argument("--note", metavar="TEXT", help="operator note stored with the run")
    g.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a device parameter (SPEC §3.4 name, e.g. I_MAX_A=8) after the handshake; repeatable",
    )
    g.add_argument("--view", action="store_true", help="open the rerun live viewer")
    g.add_argument("--no-rrd", action="store_true", help="do not save a .rrd recording next to the log")
    g.add_argument(
        "--clear-faults",
        action="store_true",
        help="send CLEAR_FAULTS after the handshake (after the cause of a latched fault is fixed)",
    )
    g.add_argument(
        "--ack-timeout",
        type=float,
        default=0.25,
        metavar="S",
        help="time to wait for an ACK before retransmitting with the same seq (default 0.25 s)",
    )
    g.add_argument(
        "--link-timeout",
        type=float,
        default=1.0,
        metavar="S",
        help="the link counts as lost after this long without a valid device frame (default 1 s)",
    )
    g.add_argument("--no-reconnect", action="store_true", help="fail at once when the link is lost")
    i = p.add_argument_group("host-side interlocks (each trips to coils-off with the reason logged)")
    i.add_argument(
        "--tilt-limit", type=float, metavar="DEG", help="abort beyond this roll/pitch (default 30)"
    )
    i.add_argument(
        "--coil-temp-limit",
        type=float,
        metavar="C",
        help="abort when a coil's estimated temperature exceeds this (default 80 C)",
    )
    i.add_argument(
        "--max-stream-gap",
        type=int,
        metavar="N",
        help="abort when a device stream loses more than N messages at once (default 10)",
    )
    i.add_argument(
        "--disable-interlock",
        action="append",
        default=[],
        metavar="NAME",
        choices=["tilt", "coil_temperature", "magnet_lost", "stream_gap"],
        help="switch an interlock off (explicit, and logged): tilt, coil_temperature, magnet_lost, "
        "stream_gap; repeatable",
    )
    _add_json(p)


def _parse_params(items: list[str]) -> dict[str, float]:
    from emass.protocol.messages import param_spec

    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise _cli_error(f"--param {item!r}: expected NAME=VALUE, e.g. --param I_MAX_A=8")
        try:
            v = float(value)
        except ValueError:
            raise _cli_error(f"--param {item!r}: {value!r} is not a number") from None
        spec = param_spec(name.strip())
        spec.check(v)
        out[spec.name] = v
    return out


def _session_config(args: argparse.Namespace, interlocks: Any | None = None) -> Any:
    from emass.bench.interlocks import InterlockConfig
    from emass.bench.session import SessionConfig

    if not args.port:
        raise _cli_error(
            "no port given: use --port URL (a serial device such as /dev/ttyACM0, "
            "socket://host:port, or sim://?clock=virtual for the simulated driver) or set "
            "EMASS_PORT; `emass devices` lists the ports found"
        )
    ilk = interlocks or InterlockConfig()
    over: dict[str, Any] = {}
    if args.tilt_limit is not None:
        over["tilt_limit_deg"] = args.tilt_limit
    if args.coil_temp_limit is not None:
        over["coil_temp_limit_c"] = args.coil_temp_limit
    if args.max_stream_gap is not None:
        over["max_stream_gap"] = args.max_stream_gap
    disabled = frozenset(ilk.disabled | set(args.disable_interlock))
    ilk = InterlockConfig(
        **{**{k: getattr(ilk, k) for k in ilk.__dataclass_fields__}, **over, "disabled": disabled}
    )
    opts: dict[str, Any] = {}
    if args.baud:
        opts["baudrate"] = args.baud
    return SessionConfig(
        port=args.port,
        data_dir=args.data_dir,
        operator_note=args.note,
        ack_timeout_s=args.ack_timeout,
        link_timeout_s=args.link_timeout,
        reconnect=not args.no_reconnect,
        interlocks=ilk,
        params=_parse_params(args.param),
        view=args.view,
        save_rrd=not args.no_rrd,
        transport_options=opts,
    )


def _open_session(args: argparse.Namespace, interlocks: Any | None = None, plan: str | None = None) -> Any:
    if args.port and (args.view or not args.no_rrd):
        from emass.bench.view import prestart_writer

        prestart_writer()  # the view's writer imports rerun while the session and the device start
    from emass.bench.session import Session

    cfg = _session_config(args, interlocks)
    s = Session(cfg, plan=plan)
    try:
        s.open()
    except EmassError as exc:
        raise _cli_error(f"cannot start a session on {cfg.port}: {exc}") from exc
    if args.clear_faults:
        s.clear_faults()
    return s


class _StatusLine:
    """A one-line progress display on stderr (only on a terminal, at most 5 updates a second)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self._next = 0.0
        self._shown = False

    def show(self, snap: Any, label: str) -> None:
        if not self.enabled or time.monotonic() < self._next:
            return
        self._next = time.monotonic() + 0.2
        ang = f"m1 {snap.angles_deg[0]:7.2f} m2 {snap.angles_deg[1]:7.2f} deg" if snap.angles_deg else ""
        cog = f"CoG ({snap.cog_m[0] * 1e3:+6.2f}, {snap.cog_m[1] * 1e3:+6.2f}) mm" if snap.cog_m else ""
        sys.stderr.write(
            f"\r{label} {snap.state:8s} {snap.progress_pct:3d}% {snap.elapsed_s:6.2f} s  {ang}  "
            f"{cog}  link {snap.link}\033[K"
        )
        sys.stderr.flush()
        self._shown = True

    def done(self) -> None:
        if self._shown:
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()
            self._shown = False


def _wait_run(session: Any, run_id: str, timeout_s: float, label: str, status: _StatusLine) -> Any:
    deadline = session.clock.monotonic() + timeout_s
    try:
        while True:
            remaining = deadline - session.clock.monotonic()
            if remaining <= 0:
                return session.wait_for_run(run_id, 0.0, waited_s=timeout_s)
            result = session.wait_run_done(run_id, min(0.2, remaining))
            if result is not None:
                return result
            status.show(session.scenario_state(), label)
    finally:
        status.done()


def _rrd_line(session: Any) -> str:
    """Where the session's recording is: complete once the session is closed (the view waits for it)."""
    return f"\nrrd {session.rrd_path}" if session.rrd_path else ""


def _result_text(r: Any, label: str) -> str:
    parts = [f"{label}: {r.status.upper()} ({r.reason})"]
    if r.settle_time_s is not None:
        parts.append(f"settle time {r.settle_time_s:.3f} s")
    if r.final_angles_deg:
        parts.append(f"final angles {r.final_angles_deg[0]:.2f} / {r.final_angles_deg[1]:.2f} deg")
    if r.cog_m:
        parts.append(f"CoG x {r.cog_m[0] * 1e3:+.2f} mm, y {r.cog_m[1] * 1e3:+.2f} mm")
    parts.append(f"run {r.number} ({r.run_id[:8]})")
    return "; ".join(parts)


# ---------------------------------------------------------------------------------------------- devices
@_handler
def cmd_devices(args: argparse.Namespace) -> int:
    """List serial ports and simulated backends."""
    from serial.tools import list_ports

    ports = [{"port": p.device, "description": p.description, "hwid": p.hwid} for p in list_ports.comports()]
    rfcomm = sorted(str(p) for p in Path("/dev").glob("rfcomm*"))
    for r in rfcomm:
        if not any(p["port"] == r for p in ports):
            ports.append({"port": r, "description": "Bluetooth RFCOMM (HC-05)", "hwid": ""})
    simulated = [
        {"port": "sim://?clock=virtual", "description": "simulated coil driver, in-process, lockstep (fast)"},
        {"port": "sim://?clock=wall", "description": "simulated coil driver, in-process, real time"},
        {"port": "(emass sim serve --pty)", "description": "simulated coil driver on a pty for any program"},
    ]
    try:
        from emass.protocol.transport import registered_schemes

        schemes = registered_schemes()
    except ImportError:
        schemes = []
    if getattr(args, "json", False):
        _emit(args, {"serial": ports, "simulated": simulated, "schemes": schemes})
        return 0
    print("serial ports:" if ports else "serial ports: none found (is the board plugged in? see dmesg)")
    for p in ports:
        print(f"  {p['port']:24s} {p['description']}")
    print("simulated backends:")
    for p in simulated:
        print(f"  {p['port']:24s} {p['description']}")
    return 0


# ---------------------------------------------------------------------------------------------- run
def _scenario_from_args(args: argparse.Namespace) -> tuple[Any, tuple[float, float] | None]:
    from emass.bench.plan import parse_scenario
    from emass.protocol.messages import Scenario

    scen = parse_scenario(args.scenario, "SCENARIO")
    targets = None
    if scen == Scenario.CUSTOM:
        if not args.targets:
            raise _cli_error("a custom scenario needs --targets ANGLE1 ANGLE2 (degrees)")
        targets = (args.targets[0], args.targets[1])
        bad = [a for a in targets if not 0.0 <= a <= 360.0]
        if bad:
            raise _cli_error(
                f"--targets {bad[0]:g}: target angles are 0..360 deg (from the y axis towards x), "
                f"got {targets[0]:g} {targets[1]:g}"
            )
    elif args.targets or args.coils1 or args.coils2:
        raise _cli_error(
            "--targets/--coils1/--coils2 are only for the custom scenario: the paper's scenarios "
            "have fixed targets (Table 2) and coil sets (Section 3.4)"
        )
    return scen, targets


@_handler
def cmd_run(args: argparse.Namespace) -> int:
    """Handshake, arm, run one scenario, wait for the result, disarm."""
    from emass.bench.plan import parse_law

    scen, targets = _scenario_from_args(args)
    if not args.timeout > 0:
        raise _cli_error(f"--timeout must be > 0 s, got {args.timeout:g}")
    law = parse_law(args.law, "--law") if args.law is not None else None
    s = _open_session(args)
    try:
        run_id = s.start_scenario(
            scen,
            law,
            targets_deg=targets,
            coils1=tuple(args.coils1 or ()),
            coils2=tuple(args.coils2 or ()),
            ideal_sensing=args.ideal_sensing,
            note=args.note,
        )
        label = f"run {run_id[:8]} {scen.name}"
        result = _wait_run(s, run_id, args.timeout, label, _StatusLine(not args.json))
    finally:
        s.close()  # ESTOP + DISARM
    _emit(
        args,
        {**result.as_dict(), "log": str(s.log_path), "rrd": str(s.rrd_path) if s.rrd_path else None},
        _result_text(result, scen.name) + f"\nlog {s.log_path}" + _rrd_line(s),
    )
    return 0 if result.status == "success" else 1


@_handler
def cmd_step(args: argparse.Namespace) -> int:
    """Move one magnet by N coils (STEP_MAGNET)."""
    if not args.settle >= 0:
        raise _cli_error(f"--settle must be >= 0 s, got {args.settle:g}")
    s = _open_session(args)
    try:
        run_id = s.step_magnet(args.magnet - 1, args.steps)
        s.wait(args.settle)
        snap = s.scenario_state()
        result = s.end_run("success", f"stepped magnet {args.magnet} by {args.steps} coil(s)")
    finally:
        s.close()
    _emit(
        args,
        {"run_id": run_id, "angles_deg": snap.angles_deg, "result": result.as_dict() if result else None},
        f"magnet {args.magnet} stepped by {args.steps}; angles now "
        f"{snap.angles_deg if snap.angles_deg else 'unknown'}; run {run_id[:8]}",
    )
    return 0


@_handler
def cmd_coil(args: argparse.Namespace) -> int:
    """Energise one coil for a limited time (manual jog)."""
    if not 0 <= args.coil <= 31:
        raise _cli_error(f"coil {args.coil} does not exist: coils are 0..31 (0-based; paper coil k is k-1)")
    if args.on_time <= 0:
        raise _cli_error("--on-time must be > 0 s")
    s = _open_session(args)
    try:
        i_max = s.params.get("I_MAX_A", 10.0)
        max_on = s.params.get("COIL_MAX_ON_S", 5.0)
        if abs(args.current) > i_max:
            raise _cli_error(f"--current {args.current} A exceeds the device's I_MAX_A of {i_max:g} A")
        if args.on_time > max_on:
            raise _cli_error(f"--on-time {args.on_time} s exceeds the device's COIL_MAX_ON_S of {max_on:g} s")
        run_id = s.set_coil(args.coil, args.current, args.on_time)
        s.wait(args.on_time)
        from emass.protocol.messages import SetCoil

        s.command(SetCoil(coil=args.coil, current_ma=0, max_on_ms=0), check=False)
        snap = s.scenario_state()
        result = s.end_run("success", f"coil {args.coil} at {args.current:g} A for {args.on_time:g} s")
    finally:
        s.close()
    _emit(
        args,
        {"run_id": run_id, "angles_deg": snap.angles_deg, "result": result.as_dict() if result else None},
        f"coil {args.coil}: {args.current:g} A for {args.on_time:g} s; angles now {snap.angles_deg}; "
        f"run {run_id[:8]}",
    )
    return 0


@_handler
def cmd_monitor(args: argparse.Namespace) -> int:
    """Show and log the live streams without sending any command beyond the handshake."""
    if args.duration is not None and not args.duration > 0:
        raise _cli_error(f"--duration must be > 0 s, got {args.duration:g}")
    s = _open_session(args)
    counts: dict[str, int] = {}
    t_end = None if args.duration is None else s.clock.monotonic() + args.duration
    try:
        run_id = s.begin_monitor_run(args.note)
        status = _StatusLine(not args.json)
        try:
            while t_end is None or s.clock.monotonic() < t_end:
                s.wait(0.2)
                status.show(s.scenario_state(), f"monitor {run_id[:8]}")
        except KeyboardInterrupt:
            pass
        finally:
            status.done()
        summary = s.link_summary()
        s.end_run("success", "monitor ended")
    finally:
        s.close()
    counts = {k: v["received"] for k, v in summary["streams"].items()}
    _emit(
        args,
        {"run_id": run_id, "link": summary},
        f"monitor run {run_id[:8]}: {summary['frames_received']} frames, {summary['frames_lost']} lost; "
        + ", ".join(f"{k} {v}" for k, v in counts.items()),
    )
    return 0


# ---------------------------------------------------------------------------------------------- plan
@_handler
def cmd_plan(args: argparse.Namespace) -> int:
    """Run a TOML test plan: each scenario step (each repeat) becomes a run."""
    from emass.bench.plan import ParamStep, ScenarioStep, WaitStep, load_plan

    plan = load_plan(args.file)
    if args.check:
        _emit(
            args,
            {"plan": plan.name, "steps": len(plan.steps), "runs": plan.run_count},
            f"plan {plan.name!r}: {len(plan.steps)} steps, {plan.run_count} runs: OK",
        )
        return 0
    if plan.operator_note and not args.note:
        args.note = plan.operator_note
    s = _open_session(args, interlocks=plan.interlocks, plan=plan.name)
    results: list[dict[str, Any]] = []
    stopped = None
    try:
        for name, value in plan.params.items():
            s.set_param(name, value)
        for step in plan.steps:
            if stopped:
                break
            if isinstance(step, WaitStep):
                s.wait(step.wait_s)
                continue
            if isinstance(step, ParamStep):
                for name, value in step.params.items():
                    s.set_param(name, value)
                continue
            assert isinstance(step, ScenarioStep)
            for name, value in step.params.items():
                s.set_param(name, value)
            for rep in range(step.repeats):
                if s.device_faults and step.on_fail == "continue":
                    s.clear_faults()  # the plan said to go on after a failure: explicit and logged
                run_id = s.start_scenario(
                    step.scenario,
                    step.law,
                    targets_deg=step.targets_deg,
                    coils1=step.coils1,
                    coils2=step.coils2,
                    ideal_sensing=step.ideal_sensing,
                    note=step.note,
                    plan_step=step.index,
                    max_settle_time_s=step.max_settle_time_s,
                )
                label = f"step {step.index} {step.scenario.name} #{rep + 1}"
                r = _wait_run(s, run_id, step.timeout_s, label, _StatusLine(not args.json))
                results.append({"step": step.index, "repeat": rep + 1, **r.as_dict()})
                if not args.json:
                    print(_result_text(r, label))
                if r.status != "success" and step.on_fail == "stop":
                    stopped = f"step {step.index} {r.status}: {r.reason}"
                    break
    finally:
        s.close()
    ok = sum(1 for r in results if r["status"] == "success")
    _emit(
        args,
        {"plan": plan.name, "runs": results, "succeeded": ok, "stopped": stopped, "log": str(s.log_path)},
        f"plan {plan.name!r}: {ok}/{len(results)} runs succeeded"
        + (f"; stopped at {stopped}" if stopped else "")
        + f"\nlog {s.log_path}" + _rrd_line(s),
    )
    return 0 if ok == len(results) and not stopped else 1


# ---------------------------------------------------------------------------------------------- runs
def _catalogue(args: argparse.Namespace) -> Any:
    """The catalogue, read-only; runs a killed session left ``running`` are first marked from their logs."""
    from emass.bench.catalogue import Catalogue, default_data_dir, reconcile

    data_dir = Path(args.data_dir) if args.data_dir else default_data_dir()
    for r in reconcile(data_dir):
        print(f"emass: run {r.run_id[:8]} marked {r.status}: {r.reason}", file=sys.stderr)
    return Catalogue(data_dir, readonly=True)


@_handler
def cmd_runs_list(args: argparse.Namespace) -> int:
    """List the runs in the catalogue, newest first."""
    from emass.bench.plan import law_name

    cat = _catalogue(args)
    rows = cat.list_runs(limit=args.limit, status=args.status)
    if args.json:
        _emit(args, [r.as_dict() for r in rows])
        return 0
    if not rows:
        print(f"no runs in {cat.path}")
    for r in rows:
        settle = f"{r.settle_time_s:7.3f} s" if r.settle_time_s is not None else "      -  "
        print(
            f"{r.number:5d} {r.run_id[:8]} {r.started_wall[:19]} {r.kind:8s} "
            f"{'' if r.scenario is None else r.scenario!s:>2} {law_name(r.law):8s} {r.status:8s} {settle}  "
            f"{r.reason or ''}"
        )
    return 0


@_handler
def cmd_runs_show(args: argparse.Namespace) -> int:
    """Show one run's metadata and results."""
    from emass.bench.plan import law_name

    r = _catalogue(args).get_run(args.id)
    if args.json:
        _emit(args, r.as_dict())
        return 0
    for k, v in r.as_dict().items():
        if k in ("start", "stop"):
            continue
        if k == "law" and v is not None:
            v = f"{v} ({law_name(v)})"
        print(f"{k:18s} {v}")
    params = (r.start or {}).get("params") or {}
    if params:
        print("params            " + ", ".join(f"{k}={v:g}" for k, v in sorted(params.items())))
    clock_map = (r.stop or {}).get("clock_map")
    if clock_map:
        print(
            f"clock map         offset {clock_map['offset_s']:.6f} s, drift {clock_map['drift_ppm']:.1f} "
            f"ppm, "
            f"{clock_map['samples']} samples"
        )
    return 0


# ---------------------------------------------------------------------------------------------- log
def _log_path(args: argparse.Namespace, what: str) -> tuple[Path, str | None]:
    """A log file path, or a run id / number from the catalogue (then only that run)."""
    p = Path(what)
    if p.exists():
        return p, None
    if p.suffix == ".emlog" or "/" in what:
        raise _cli_error(f"log file {what} does not exist")
    row = _catalogue(args).get_run(what)
    return Path(row.log_path), row.run_id


@_handler
def cmd_log_verify(args: argparse.Namespace) -> int:
    """Check every record of a log."""
    from emass.bench.log import verify

    path, _ = _log_path(args, args.file)
    rep = verify(path)
    if args.json:
        _emit(args, rep.as_dict())
    elif rep.ok:
        print(
            f"{path}: OK, format {rep.format_version}, {rep.records} records, {rep.file_bytes} bytes; "
            + ", ".join(f"{k} {v}" for k, v in sorted(rep.kinds.items()))
        )
    else:
        where = "torn tail" if rep.torn_tail else f"valid records resume at offset {rep.resumable_offset}"
        print(
            f"{path}: DAMAGED at offset {rep.bad_offset}: {rep.problem} ({where}); {rep.records} good "
            f"records "
            f"before it. Repair with: emass log recover {path}"
        )
    return 0 if rep.ok else 1


@_handler
def cmd_log_recover(args: argparse.Namespace) -> int:
    """Repair a log in place (the original is kept as FILE.damaged)."""
    from emass.bench.log import recover

    path, _ = _log_path(args, args.file)
    rep = recover(path, backup=not args.no_backup)
    runs = _reconcile_log(args, path)
    _emit(
        args,
        {**rep.as_dict(), "runs_reconciled": [{"run_id": r.run_id, "status": r.status} for r in runs]},
        f"{path}: kept {rep.kept_records} records ({rep.salvaged_records} after damage), removed "
        f"{rep.removed_bytes} bytes"
        + (f"; original kept as {rep.backup_path}" if rep.backup_path else "")
        + "".join(f"\ncatalogue: run {r.run_id[:8]} {'added, ' if r.added else ''}{r.status}" for r in runs),
    )
    return 0


def _reconcile_log(args: argparse.Namespace, path: Path) -> list[Any]:
    """After a recovery: the catalogue gets what the log says of its runs (if the catalogue is there)."""
    from emass.bench.catalogue import Catalogue, default_data_dir

    data_dir = Path(args.data_dir) if args.data_dir else default_data_dir()
    if not (data_dir / Catalogue.FILENAME).exists():
        return []
    cat = Catalogue(data_dir)
    try:
        return cat.reconcile_log(path.resolve())
    finally:
        cat.close()


def _check_readable(path: Path, salvage: bool) -> None:
    """Damage in the middle of a log stops a reading command (LogDamaged) unless ``--salvage``."""
    from emass.bench.log import check_readable

    warning = check_readable(path, salvage=salvage)
    if warning:
        print(f"emass: warning: {warning}", file=sys.stderr)


def _add_salvage(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--salvage",
        action="store_true",
        help="read a log damaged in the middle by skipping the damaged stretches (warned on stderr); "
        "without it such a log is an error",
    )


@_handler
def cmd_log_export(args: argparse.Namespace) -> int:
    """Export the decoded tables of a log (or of one run) to CSV or Parquet."""
    from emass.bench.tables import export_tables

    path, run_id = _log_path(args, args.file)
    _check_readable(path, args.salvage)
    out = Path(args.out) if args.out else path.with_suffix("")
    files = export_tables(path, out, args.format, run_id=args.run or run_id, salvage=args.salvage)
    _emit(args, {"files": [str(f) for f in files]}, "\n".join(str(f) for f in files) or "no data to export")
    return 0


@_handler
def cmd_replay(args: argparse.Namespace) -> int:
    """Replay a run's device traffic through the live view and/or to a port."""
    from emass.bench.player import replay

    path, run_id = _log_path(args, args.id)
    _check_readable(path, args.salvage)
    view = None
    if args.view or args.rrd:
        from emass.bench.view import LiveView

        view = LiveView(args.rrd, spawn=args.view)
    try:
        stats = replay(
            path,
            run_id=run_id,
            speed=0.0 if args.fast else args.speed,
            to_url=args.to,
            view=view,
            salvage=args.salvage,
        )
    finally:
        if view is not None:
            view.close()
    _emit(
        args,
        stats.as_dict(),
        f"replayed {stats.frames} frames ({stats.records} records) of "
        f"{run_id[:8] if run_id else path}" + (f" to {args.to}" if args.to else ""),
    )
    return 0


# ---------------------------------------------------------------------------------------------- register
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the bench commands to ``emass``."""

    p = subparsers.add_parser(
        "devices",
        help="list serial ports and simulated backends",
        description="List the serial ports found (pyserial) and the simulated backends.",
    )
    _add_json(p)
    p.set_defaults(func=cmd_devices)

    p = subparsers.add_parser(
        "run",
        help="run one malfunction scenario",
        description="Connect, handshake (version check), arm, run a scenario, show progress, wait for the "
        "result, then ESTOP + DISARM. SCENARIO: 1..4 = malfunction of motor I..IV (paper Table 2), "
        "'neutral' (park positions), or 'custom' with --targets. Exit status 0 on success, 1 if "
        "the run aborted or failed.",
    )
    p.add_argument("scenario", metavar="SCENARIO", help="1..4 (motor I..IV), I..IV, neutral, or custom")
    p.add_argument(
        "--law",
        help="control law: eq11, eq12, eq13, stepping, improved (default: the device's "
        "CONTROL_LAW parameter)",
    )
    p.add_argument(
        "--targets",
        type=float,
        nargs=2,
        metavar=("DEG1", "DEG2"),
        help="custom scenario: target angles of magnet 1 and 2 (deg from the y axis)",
    )
    p.add_argument(
        "--coils1",
        type=int,
        nargs="+",
        metavar="I",
        help="custom scenario: coil sequence (0-based) for magnet 1",
    )
    p.add_argument(
        "--coils2", type=int, nargs="+", metavar="I", help="custom scenario: coil sequence for magnet 2"
    )
    p.add_argument("--ideal-sensing", action="store_true", help="simulated driver only: use true positions")
    p.add_argument(
        "--timeout", type=float, default=60.0, metavar="S", help="host-side limit for the run (default 60 s)"
    )
    _add_session_options(p)
    p.set_defaults(func=cmd_run)

    p = subparsers.add_parser(
        "step",
        help="step one magnet by N coils",
        description="Arm and move one magnet by N coils (STEP_MAGNET), then disarm.",
    )
    p.add_argument("magnet", type=int, choices=[1, 2], help="magnet 1 or 2")
    p.add_argument("steps", type=int, help="coils to move (negative: towards smaller angles), -128..127")
    p.add_argument(
        "--settle", type=float, default=2.0, metavar="S", help="time to wait after the command (default 2 s)"
    )
    _add_session_options(p)
    p.set_defaults(func=cmd_step)

    p = subparsers.add_parser(
        "coil",
        help="energise one coil (manual jog, with limits)",
        description="Arm and energise one coil at a current for a limited time, then "
        "switch it off and disarm. The current is limited by I_MAX_A and the "
        "on-time by COIL_MAX_ON_S (the device also enforces both).",
    )
    p.add_argument("coil", type=int, metavar="N", help="coil index 0..31 (0-based: paper coil k is N = k-1)")
    p.add_argument(
        "--current",
        type=float,
        default=1.0,
        metavar="A",
        help="coil current in A (default 1; negative needs an H-bridge driver)",
    )
    p.add_argument(
        "--on-time", type=float, default=0.5, metavar="S", help="how long the coil stays on (default 0.5 s)"
    )
    _add_session_options(p)
    p.set_defaults(func=cmd_coil)

    p = subparsers.add_parser(
        "monitor",
        help="show and log the live streams",
        description="Handshake, then log and show the device streams without commanding "
        "anything, until --duration or Ctrl-C.",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after this long (default: until Ctrl-C)")
    _add_session_options(p)
    p.set_defaults(func=cmd_monitor)

    p = subparsers.add_parser(
        "plan",
        help="run a TOML test plan (each scenario step becomes a run)",
        description="Run a test plan: scenarios, repeats, parameter changes, waits and "
        "abort conditions (format: bench/plan.py, example: "
        "tests/data/plans/four_scenarios.toml).",
    )
    p.add_argument("file", metavar="FILE.toml")
    p.add_argument("--check", action="store_true", help="only validate the plan")
    _add_session_options(p)
    p.set_defaults(func=cmd_plan)

    runs = subparsers.add_parser(
        "runs",
        help="the run catalogue: list, show",
        description="The SQLite run catalogue (readable while a run writes).",
    )
    rsub = runs.add_subparsers(dest="runs_command", metavar="RUNS_COMMAND")
    runs.set_defaults(func=lambda a: runs.print_help() or 0)
    p = rsub.add_parser("list", help="list runs, newest first")
    p.add_argument("--limit", type=int, default=50, help="at most this many (default 50)")
    p.add_argument(
        "--status",
        choices=["running", "success", "abort", "fail", "interrupted"],
        help="only runs with this status (interrupted: its session was killed or crashed)",
    )
    _add_data_dir(p)
    _add_json(p)
    p.set_defaults(func=cmd_runs_list)
    p = rsub.add_parser("show", help="one run's metadata and results")
    p.add_argument("id", metavar="ID", help="run number, UUID, or a unique UUID prefix (4+ characters)")
    _add_data_dir(p)
    _add_json(p)
    p.set_defaults(func=cmd_runs_show)

    lg = subparsers.add_parser(
        "log",
        help="run logs: verify, recover, export",
        description="Check, repair and export run logs (format: bench/docs/LOG_FORMAT.md).",
    )
    lsub = lg.add_subparsers(dest="log_command", metavar="LOG_COMMAND")
    lg.set_defaults(func=lambda a: lg.print_help() or 0)
    p = lsub.add_parser("verify", help="check every record; exit status 1 if damaged")
    p.add_argument("file", metavar="FILE|ID", help="a .emlog file, or a run id/number")
    _add_data_dir(p)
    _add_json(p)
    p.set_defaults(func=cmd_log_verify)
    p = lsub.add_parser("recover", help="repair a torn tail or damaged stretch in place (keeps FILE.damaged)")
    p.add_argument("file", metavar="FILE|ID")
    p.add_argument("--no-backup", action="store_true", help="do not keep the original as FILE.damaged")
    _add_data_dir(p)
    _add_json(p)
    p.set_defaults(func=cmd_log_recover)
    p = lsub.add_parser("export", help="decoded tables to CSV or Parquet, one file per table")
    p.add_argument("file", metavar="FILE|ID")
    p.add_argument("--format", choices=["csv", "parquet"], default="csv", help="output format (default csv)")
    p.add_argument("--out", metavar="DIR", help="output directory (default: next to the log, without suffix)")
    p.add_argument("--run", metavar="RUN_ID", help="only this run of the log")
    _add_salvage(p)
    _add_data_dir(p)
    _add_json(p)
    p.set_defaults(func=cmd_log_export)

    p = subparsers.add_parser(
        "replay",
        help="replay a run through the live view or to a port",
        description="Replay the device->host traffic of a run as recorded (python-can "
        "style player): into the rerun view (--view, --rrd) and/or written "
        "to a port (--to URL) as if the device were there.",
    )
    p.add_argument("id", metavar="ID|FILE", help="run number / UUID prefix, or a .emlog file")
    p.add_argument(
        "--speed", type=float, default=1.0, help="playback speed factor (default 1.0: as recorded)"
    )
    p.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--to", metavar="URL", help="write the recorded device bytes to this port")
    p.add_argument("--view", action="store_true", help="open the rerun viewer")
    p.add_argument("--rrd", metavar="FILE", help="save the replay as a rerun recording")
    _add_salvage(p)
    _add_data_dir(p)
    _add_json(p)
    p.set_defaults(func=cmd_replay)
