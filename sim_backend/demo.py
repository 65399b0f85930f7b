"""``python -m emass.sim_backend.demo`` (what ``make demo`` runs): the four motor malfunctions of the paper's
Table 2, end to end through the protocol against the simulated coil driver.

For each scenario a fresh simulated device (``sim://?clock=virtual``, lockstep, seeded) is opened through
the ordinary transport interface; the host says HELLO, checks the protocol version, arms, sends
RUN_SCENARIO and waits for the final SCENARIO_STATUS while sending heartbeats. The device is the firmware
(its core compiled for this machine, against the physics), whose laws see only its gates (unless
``--ideal-sensing``). The table shows, per scenario: the Table 2 targets,
the final angles the device reports (its estimate) and the true ones (the simulator's), the settle time
(device-reported elapsed time minus SETTLE_TIME_S, i.e. when the magnets entered the 2 mm band for good)
beside the physics model's own run of the same law, the CoG of eqs. 1-2 and the link statistics.

Exit status 0 only if all four scenarios reached their targets (result OK, reported angles within
SETTLE_TOL_DEG of Table 2).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from emass.protocol.errors import EmassError
from emass.protocol.messages import (
    PARAM_SPECS,
    PROTOCOL_VERSION,
    SCENARIOS,
    Ack,
    Arm,
    ControlLaw,
    Disarm,
    Estop,
    Hello,
    HelloReply,
    Param,
    RunFlags,
    RunScenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetParam,
    to_f32,
)
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink
from emass.sim_backend.physics.config import wrap_deg

LAWS = {"improved": ControlLaw.IMPROVED, "eq13": ControlLaw.EQ13, "stepping": ControlLaw.STEPPING}
SETTLE_TIME_S = to_f32(PARAM_SPECS[Param.SETTLE_TIME_S].default)
SETTLE_TOL_DEG = to_f32(PARAM_SPECS[Param.SETTLE_TOL_DEG].default)
HOLD_CURRENT_A = 2.0
"""Holding current after SETTLED (parameter HOLD_CURRENT_A): 20% PWM duty, within the default duty limit."""
HOLD_CHECK_S = 0.5
"""How long after the end the true positions are read (with the holding current on)."""


@dataclass
class ScenarioOutcome:
    """One row of the demo table (also written as JSON)."""

    scenario: int
    motor: str
    targets_deg: tuple[float, float]
    result: str
    reported_deg: tuple[float, float] | None = None
    true_deg: tuple[float, float] | None = None
    settle_s: float | None = None
    physics_settle_s: float | None = None
    cog_mm: tuple[float, float] | None = None
    cog_direction_deg: float | None = None
    link: dict[str, Any] = field(default_factory=dict)
    link_time_s: float = 0.0
    """Time on the link's clock the session took (simulated time on sim://?clock=virtual)."""
    wall_s: float = 0.0
    cpu_s: float = 0.0
    """Wall-clock and CPU time of this process for the session (device construction included)."""
    reached: bool = False
    error: str | None = None


def physics_settle_s(scenario: int, law: str) -> float | None:
    """Settle time of the same law in the physics model alone (true positions, all coils available)."""
    from emass.sim_backend.physics import config as pconfig
    from emass.sim_backend.physics.dynamics import LawSpec, Model

    cfg = pconfig.load_config(None)
    spec = pconfig.SCENARIOS[scenario]
    res = Model(cfg).simulate(LawSpec(law, spec.coils, spec.targets_deg), 12.0)
    return res.settle_s()


def run_one(url: str, scenario: int, law: str, ideal: bool, timeout_s: float) -> ScenarioOutcome:
    """One scenario on a fresh device at ``url``; errors of the link or the device end up in the row."""
    spec = SCENARIOS[scenario]
    out = ScenarioOutcome(scenario, spec.motor, (spec.target1_deg, spec.target2_deg), "NOT RUN")
    wall0, cpu0 = time.perf_counter(), time.process_time()
    with open_transport(url) as tr:
        link = HostLink(tr, reply_timeout_s=0.3, retries=15)
        link_t0 = link.now()
        try:
            _run_on(link, out, scenario, law, ideal, timeout_s)
        except EmassError as exc:
            out.error = str(exc)
        finally:
            # SPEC §6: the host ends with ESTOP then DISARM
            link.send(Estop())
            link.send(Disarm())
        if out.cog_mm is None and out.reported_deg is not None:
            # a real link: the CoG (eqs. 1-2) of the reported angles
            from emass.sim_backend.physics.config import load_config
            from emass.sim_backend.physics.geometry import cog_xy_m

            x, y = cog_xy_m(load_config(None), out.reported_deg)
            out.cog_mm = (float(x) * 1000.0, float(y) * 1000.0)
        if out.cog_mm is not None:
            # direction of the CoG shift, in the paper's convention (from the y axis towards the x axis)
            out.cog_direction_deg = math.degrees(math.atan2(out.cog_mm[0], out.cog_mm[1])) % 360.0
        s = link.link_summary()
        out.link = {"frames": s["frames_received"], "lost": s["frames_lost"],
                    "damaged": s["decoder"]["resyncs"], "retries": s["host"]["retransmissions"]}
        out.link_time_s = link.now() - link_t0
    out.wall_s = time.perf_counter() - wall0
    out.cpu_s = time.process_time() - cpu0
    return out


def _run_on(link: HostLink, out: ScenarioOutcome, scenario: int, law: str, ideal: bool,
            timeout_s: float) -> None:
    reply = link.command(Hello())
    hello = link.wait_for(lambda m: isinstance(m, HelloReply), 1.0, since=0)
    if not isinstance(reply, Ack) or not isinstance(hello, HelloReply):
        raise EmassError(f"{link.transport.url}: no HELLO_REPLY")
    if hello.protocol != PROTOCOL_VERSION:
        raise EmassError(f"the device speaks protocol {hello.protocol}, this host {PROTOCOL_VERSION}")
    # keep the target coils on after SETTLED, or the magnets' repulsion pushes them apart again
    for msg in (SetParam(param=Param.HOLD_CURRENT_A, value=HOLD_CURRENT_A), Arm()):
        reply = link.command(msg)
        if not isinstance(reply, Ack):
            raise EmassError(f"{type(msg).__name__} was refused (error {reply.error})")
    mark = link.mark()
    flags = RunFlags.IDEAL_SENSING if ideal else RunFlags.NONE
    reply = link.command(RunScenario.predefined(scenario, law=LAWS[law], flags=flags))
    if not isinstance(reply, Ack):
        raise EmassError(f"RUN_SCENARIO was refused (error {reply.error})")
    end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING,
                        timeout_s, since=mark)
    if not isinstance(end, ScenarioStatus):
        raise EmassError(f"no end of the scenario within {timeout_s} s")
    out.result = ScenarioResult(end.result).name
    out.reported_deg = (end.angle1_cdeg / 100.0, end.angle2_cdeg / 100.0)
    if end.result == ScenarioResult.OK:
        out.settle_s = max(0.0, end.elapsed_us / 1e6 - SETTLE_TIME_S)
    out.reached = end.result == ScenarioResult.OK and all(
        abs(wrap_deg(a - t)) <= SETTLE_TOL_DEG + 1e-6
        for a, t in zip(out.reported_deg, out.targets_deg, strict=True))
    link.pump(HOLD_CHECK_S)
    device = getattr(link.transport, "device", None)
    if device is not None:
        # in-process only: what the simulator knows beyond the protocol, after the hold
        a = device.plant.angles_deg
        out.true_deg = (float(a[0]), float(a[1]))
        x, y = device.plant.cog_m()
        out.cog_mm = (x * 1000.0, y * 1000.0)


def _fmt_pair(p: tuple[float, float] | None, digits: int = 2) -> str:
    return "-" if p is None else f"{p[0]:.{digits}f}/{p[1]:.{digits}f}"


def _fmt_s(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def table(rows: list[ScenarioOutcome], law: str) -> str:
    head = ["scenario", "targets deg", "reported deg", f"true deg +{HOLD_CHECK_S:g}s", "settle s",
            f"physics {law} s",
            "CoG x/y mm", "CoG dir", "frames/lost/damaged/retries", "result"]
    lines = []
    for r in rows:
        lines.append([f"{r.scenario} motor {r.motor}", _fmt_pair(r.targets_deg, 1), _fmt_pair(r.reported_deg),
                      _fmt_pair(r.true_deg), _fmt_s(r.settle_s), _fmt_s(r.physics_settle_s),
                      _fmt_pair(r.cog_mm, 1),
                      "-" if r.cog_direction_deg is None else f"{round(r.cog_direction_deg) % 360}",
                      "/".join(str(r.link.get(k, "-")) for k in ("frames", "lost", "damaged", "retries")),
                      ("reached" if r.reached else "NOT reached") + f" ({r.result})"
                      + (f": {r.error}" if r.error else "")])
    widths = [max(len(h), *(len(row[i]) for row in lines)) for i, h in enumerate(head)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    out = [fmt.format(*head), fmt.format(*("-" * w for w in widths))]
    out += [fmt.format(*row) for row in lines]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m emass.sim_backend.demo",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--url", default="sim://?clock=virtual&seed=1",
                        help="device URL (default: the simulated driver in-process, lockstep, seed 1); e.g. "
                             "sim://?clock=virtual&loss=0.01&flip=0.001 for a lossy link, or a serial port")
    parser.add_argument("--law", choices=sorted(LAWS), default="improved",
                        help="control law (default improved: eq. 13 does not settle motors II and IV)")
    parser.add_argument("--ideal-sensing", action="store_true", help="the controller uses the true positions")
    parser.add_argument("--timeout", type=float, default=15.0, help="per-scenario limit (s of link time)")
    parser.add_argument("--json", metavar="PATH", help="also write the rows as JSON")
    args = parser.parse_args(argv)

    print(f"E-MASS demo: the paper's four motor malfunctions (Table 2) through the protocol, law {args.law}, "
          f"{'ideal sensing' if args.ideal_sensing else 'positions estimated from the optical gates'}, "
          f"device {args.url}\n")
    rows: list[ScenarioOutcome] = []
    for scenario in (1, 2, 3, 4):
        try:
            row = run_one(args.url, scenario, args.law, args.ideal_sensing, args.timeout)
        except EmassError as exc:
            print(f"emass demo: error: {exc}", file=sys.stderr)
            return 2
        row.physics_settle_s = physics_settle_s(scenario, args.law)
        rows.append(row)
    print(table(rows, args.law))
    ok = all(r.reached for r in rows)
    print(f"\ntrue deg: the simulator's magnet positions {HOLD_CHECK_S:g} s after the end, holding current "
          f"{HOLD_CURRENT_A:g} A. CoG: eqs. 1-2; dir: deg from the y axis towards x (the failed motor "
          f"sits at 0/90/180/270 for I/II/III/IV).\nsettle s: when both magnets entered the "
          f"{SETTLE_TOL_DEG:.3f} deg band for good (device) / last exit from the 2 mm band (physics model "
          f"alone, true positions).")
    link_s = sum(r.link_time_s for r in rows)
    wall_s = sum(r.wall_s for r in rows)
    cpu_s = sum(r.cpu_s for r in rows)
    print(f"\nsessions: {link_s:.2f} s on the link's clock, {wall_s:.2f} s wall, {cpu_s:.2f} s CPU "
          f"({link_s / cpu_s:.1f}x real time per CPU second; firmware control tick 1 kHz, physics step "
          f"{physics_step_ms():g} ms)")
    print("\nall four scenarios reached their targets" if ok
          else "\nNOT all scenarios reached their targets")
    if args.json:
        Path(args.json).write_text(json.dumps([asdict(r) for r in rows], indent=2))
    return 0 if ok else 1


def physics_step_ms() -> float:
    """The plant's integration step (the physics config's ``simulation.dt_s``), in ms."""
    from emass.sim_backend.physics.config import load_config

    return load_config().simulation.dt_s * 1e3


if __name__ == "__main__":
    raise SystemExit(main())
