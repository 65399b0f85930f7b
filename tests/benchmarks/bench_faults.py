#!/usr/bin/env python3
"""Faults: completion against byte loss, and spurious faults under CPU load.

    .venv/bin/python tests/benchmarks/bench_faults.py --out build/bench/faults.json     # make bench-faults

* ``loss_curve``: for each byte loss rate (0.5 to 20 %, both directions, ``sim://?clock=virtual&loss=P``):
  the share of handshakes that complete (``--seeds`` seeds), and up to 5 % the share of four-scenario plans
  (``tests/data/plans/four_scenarios.toml``, 8 runs each) whose every run succeeds, with why the others
  did not (a device WATCHDOG fault, an interlock, a host timeout).
* ``load``: four-scenario plans on the simulated driver on the wall clock (``sim://?clock=wall``) while
  busy loops keep twice as many processes as cores running: the runs that fail by a fault nothing but the
  load caused (WATCHDOG, a stream gap, a host timeout) are spurious.

Targets: every handshake at 5 % loss, every plan at 2 % loss, no spurious fault under load.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _targets import check, clear, describe, write_json

ROOT = Path(__file__).resolve().parents[2]
PLAN = ROOT / "tests" / "data" / "plans" / "four_scenarios.toml"
LOSSES = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2)
PLAN_LOSSES = (0.005, 0.01, 0.02, 0.05)
TARGETS = {
    "handshake_completion_at_5pct": (">=", 1.0),
    "plan_completion_at_2pct": (">=", 1.0),
    "spurious_faults_under_load": ("<=", 0),
}

_HANDSHAKES = """
import json, sys
from emass.bench.session import Session, SessionConfig
from emass.protocol.errors import EmassError
loss, seeds, data = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
out = []
for seed in range(seeds):
    cfg = SessionConfig(port=f"sim://?clock=virtual&seed={seed}&loss={loss}", data_dir=data, save_rrd=False,
                        install_signal_handlers=False)
    try:
        with Session(cfg):
            out.append(None)
    except EmassError as exc:
        out.append(str(exc)[:120])
print(json.dumps(out))
"""


def _handshakes(loss: float, seeds: int, tmp: Path) -> dict[str, Any]:
    t0 = time.monotonic()
    res = subprocess.run(
        [sys.executable, "-c", _HANDSHAKES, str(loss), str(seeds), str(tmp / f"hs-{loss}")],
        capture_output=True,
        text=True,
        check=True,
    )
    errors = json.loads(res.stdout)
    why = collections.Counter(e.split(" from ")[0] for e in errors if e)
    return {
        "completed": sum(1 for e in errors if e is None),
        "tried": len(errors),
        "failures": dict(why),
        "seconds": round(time.monotonic() - t0, 1),
    }


def _plan(port: str, data: Path, timeout_s: float = 900) -> tuple[bool, list[str]]:
    """Run the four-scenario plan; (all runs succeeded, why the others did not)."""
    res = subprocess.run(
        [sys.executable, "-m", "emass", "plan", str(PLAN), "--port", port, "--no-rrd", "--json",
         "--data-dir", str(data)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )  # fmt: skip
    reasons: list[str] = []
    try:
        doc = json.loads(res.stdout.strip().splitlines()[-1])
        reasons = [r["reason"] for r in doc["runs"] if r["status"] != "success"]
    except (ValueError, IndexError, KeyError):
        reasons = [res.stderr.strip().splitlines()[-1] if res.stderr.strip() else f"exit {res.returncode}"]
    return res.returncode == 0, reasons


def _kind(reason: str) -> str:
    for key in ("WATCHDOG", "stream_gap", "host timeout", "link lost", "interlock", "not accepted"):
        if key in reason:
            return key
    return reason[:60]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="build/bench/faults.json")
    ap.add_argument("--seeds", type=int, default=10, help="handshakes per loss rate")
    ap.add_argument("--plans", type=int, default=6, help="plans per loss rate (up to 5 %%)")
    ap.add_argument("--load-plans", type=int, default=20, help="plans under CPU load")
    args = ap.parse_args()
    clear(Path(args.out))
    load_before = os.getloadavg()
    curve: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        for loss in LOSSES:
            row: dict[str, Any] = {"loss": loss, "handshake": _handshakes(loss, args.seeds, tmp)}
            if loss in PLAN_LOSSES:
                ok, why = 0, collections.Counter()
                for seed in range(args.plans):
                    done, reasons = _plan(
                        f"sim://?clock=virtual&seed={seed}&loss={loss}", tmp / f"p{loss}-{seed}"
                    )
                    ok += done
                    why.update(_kind(r) for r in reasons)
                row["plans"] = {"completed": ok, "tried": args.plans, "failed_runs": dict(why)}
            curve.append(row)
            hs = row["handshake"]
            plans = row.get("plans")
            print(
                f"loss {loss * 100:5.1f} %: handshake {hs['completed']}/{hs['tried']}"
                + (f", plans {plans['completed']}/{plans['tried']} {plans['failed_runs']}" if plans else "")
            )
        cores = len(os.sched_getaffinity(0))
        burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2 * cores)]
        spurious, why, ok = 0, collections.Counter(), 0
        try:
            time.sleep(1.0)
            load_during = os.getloadavg()[0]
            for i in range(args.load_plans):
                done, reasons = _plan(f"sim://?clock=wall&seed={i}", tmp / f"load-{i}")
                ok += done
                kinds = [_kind(r) for r in reasons]
                spurious += sum(
                    1 for k in kinds if k in ("WATCHDOG", "stream_gap", "host timeout", "link lost")
                )
                why.update(kinds)
            load_end = os.getloadavg()[0]
        finally:
            for b in burners:
                b.kill()
        print(
            f"under load ({2 * cores} busy loops on {cores} cores, load {load_during:.1f}-{load_end:.1f}): "
            f"plans {ok}/{args.load_plans}, spurious faults {spurious} {dict(why)}"
        )

    def rate(loss: float, what: str) -> float | None:
        row = next(r for r in curve if r["loss"] == loss)
        part = row.get(what)
        return None if part is None else round(part["completed"] / part["tried"], 3)

    result = {
        "handshake_completion_at_5pct": rate(0.05, "handshake"),
        "plan_completion_at_2pct": rate(0.02, "plans"),
        "spurious_faults_under_load": spurious,
        "targets": describe(TARGETS),
        "loss_curve": curve,
        "load": {"cores": cores, "busy_loops": 2 * cores, "load_average_1min": [load_during, load_end],
                 "plans": args.load_plans, "plans_completed": ok, "failed_runs": dict(why)},
        "machine": {"load_average_1_5_15_before": [round(x, 2) for x in load_before]},
        "command": "make bench-faults",
    }  # fmt: skip
    write_json(Path(args.out), result)
    print(f"written {args.out}")
    return check(result, TARGETS)


if __name__ == "__main__":
    raise SystemExit(main())
