"""How well `emass analyze` explains emu:// runs from their logs alone: gate edges matched, settle times.

    .venv/bin/python tests/analysis/emu_acceptance.py OUT [--seeds 1-5] [--laws default,improved] [--chain]
                                                      [--port-options step_us=25]

Runs `emass run` for each scenario, law and seed on emu://?clock=virtual (the firmware in simavr, lockstep
with the physics), then `emass analyze` on each log, and prints per run the gate edges matched and the settle
time by the device's rule on what the gates show of the replay (``gate_view_rule``) against the device's
report, then the totals. ``--chain``: each seed runs a plan of the scenarios back to back (no neutral), so
every run after the first starts where the previous one ended. A script, not a test: minutes of emulation.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
from pathlib import Path
from typing import Any

from emass.bench.cli import main as emass


def _emass(argv: list[str]) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        emass(argv)
    return buf.getvalue()


def _logs(out: Path, law: str, seed: int, scenarios: list[str], chain: bool, port: str) -> list[str]:
    data = out / f"data_{law}_{seed}"
    if chain:
        plan = out / f"plan_{law}.toml"
        steps = "".join(f"\n[[step]]\nscenario = {s}\n" for s in scenarios)
        law_line = "" if law == "default" else f'law = "{law}"\n'
        plan.write_text(f'version = 1\nname = "chain"\n[defaults]\n{law_line}timeout_s = 30.0\n'
                        f'on_fail = "continue"\n{steps}')
        return [json.loads(_emass(["plan", str(plan), "--port", port, "--data-dir", str(data), "--no-rrd",
                                   "--json"]))["log"]]
    logs = []
    for sc in scenarios:
        argv = ["run", sc, "--port", port, "--data-dir", str(data), "--no-rrd", "--json"]
        logs.append(json.loads(_emass(argv + ([] if law == "default" else ["--law", law])))["log"])
    return logs


def _row(law: str, seed: int, r: dict[str, Any]) -> dict[str, Any]:
    g, st = r["gates"], r["settle"]
    dev, sim = st.get("measured_s"), st.get("gate_view_rule", {}).get("simulated_s")
    return {"law": law, "seed": seed, "scenario": r["run"]["scenario"], "status": r["run"]["status"],
            "measured": g["measured"], "matched": g["matched"], "extra": g["extra"],
            "settle_device_s": dev, "settle_replay_s": sim, "settle_true_angles_s": st.get("simulated_s"),
            "settle_rel": (sim - dev) / dev if dev and sim is not None else None,
            "coil_record_loss": (r["run"].get("coil_record_loss") or {}).get("changes")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seeds", default="1-5")
    ap.add_argument("--laws", default="default,improved")
    ap.add_argument("--scenarios", default="1,2,3,4")
    ap.add_argument("--chain", action="store_true")
    ap.add_argument("--port-options", default="", help="more emu:// options, e.g. step_us=25")
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for law in a.laws.split(","):
        for seed in range(int(lo), int(hi or lo) + 1):
            port = f"emu://?clock=virtual&seed={seed}" + (f"&{a.port_options}" if a.port_options else "")
            for log in _logs(a.out, law, seed, a.scenarios.split(","), a.chain, port):
                out = str(a.out / ("an_" + Path(log).stem))
                m = json.loads(_emass(["analyze", log, "--out", out, "--no-rrd", "--json"]))
                for r in m["runs"]:
                    x = _row(law, seed, r)
                    rows.append(x)
                    rel = "-" if x["settle_rel"] is None else f"{x['settle_rel']:+.3f}"
                    print(f"{law:9s} seed {seed} {x['scenario']:10s} {x['status']:8s} edges {x['matched']}/"
                          f"{x['measured']} (+{x['extra']}) settle device {x['settle_device_s']} replay "
                          f"{x['settle_replay_s']} ({rel}) coil record loss {x['coil_record_loss']}",
                          flush=True)
    (a.out / "rows.json").write_text(json.dumps(rows, indent=1))
    for law in a.laws.split(","):
        rs = [r for r in rows if r["law"] == law]
        meas, mat = sum(r["measured"] for r in rs), sum(r["matched"] for r in rs)
        both = [abs(r["settle_rel"]) for r in rs if r["settle_rel"] is not None]
        print(f"{law}: edges matched {mat}/{meas} = {100 * mat / max(meas, 1):.2f} %; settle within 10 % of "
              f"the device's report: {sum(x <= 0.10 for x in both)}/{len(both)} (runs the device settled), "
              f"worst {max(both, default=0):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
