"""Monte Carlo acceptance of the coil driver (make bench-montecarlo): the four Table 2 scenarios over many
seeds, through the bench session (handshake, interlocks, log), on sim:// (the firmware core on the host)
and on emu:// (the AVR binary in simavr).

Each run is a fresh session on a freshly powered device (magnets at the park positions). Seeds vary the
plant's sensor noise (gate jitter, IMU noise). Figures (printed and written to --out as JSON):
  <backend>_<law>_runs, _settled, _aborts, _faults, _other   counts over scenarios x seeds
  <backend>_<law>_settle_s_{min,median,max}                  device-reported settle times (SCENARIO_STATUS)
  <backend>_<law>_failures                                   (scenario, seed, status, reason) of each miss
  <backend>_sim_s_per_wall_s                                 simulated seconds per wall second, whole runs
Targets: the default law settles every run (0 aborts, 0 faults) on both backends; eq. 13 settles I and III.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


@dataclass(slots=True)
class Outcome:
    backend: str
    law: str
    scenario: int
    seed: int
    status: str
    reason: str
    result: str | None
    settle_time_s: float | None
    sim_s: float
    wall_s: float


ELF = ROOT / "firmware_arduino" / "build" / "emass_fw.elf"


def backend_url(backend: str, seed: int, elf: Path = ELF) -> str:
    if backend == "sim":
        return f"sim://?clock=virtual&seed={seed}"
    return f"emu://?elf={elf}&clock=virtual&seed={seed}"


def run_one(backend: str, law: str, scenario: int, seed: int, data_dir: Path,
            timeout_s: float = 20.0, elf: Path = ELF) -> Outcome:
    """One scenario from power-on, through the bench session."""
    from emass.bench.plan import parse_law
    from emass.bench.session import Session, SessionConfig

    law_id = None if law == "default" else parse_law(law, "law")
    cfg = SessionConfig(port=backend_url(backend, seed, elf), data_dir=data_dir, save_rrd=False,
                        install_signal_handlers=False)
    wall0 = time.perf_counter()
    s = Session(cfg)
    s.open()
    t0 = s.transport.clock.monotonic()
    try:
        run_id = s.start_scenario(scenario, law_id)
        res = s.wait_for_run(run_id, timeout_s=timeout_s)
        sim_s = s.transport.clock.monotonic() - t0
    finally:
        s.close()
    return Outcome(backend, law, scenario, seed, res.status, res.reason, res.result, res.settle_time_s, sim_s,
                   time.perf_counter() - wall0)


def run_matrix(backend: str, law: str, scenarios: Iterable[int], seeds: Iterable[int],
               progress: bool = True, elf: Path = ELF) -> list[Outcome]:
    out: list[Outcome] = []
    cases = [(sc, seed) for sc in scenarios for seed in seeds]
    with tempfile.TemporaryDirectory(prefix="emass-mc-") as tmp:
        for k, (sc, seed) in enumerate(cases, 1):
            o = run_one(backend, law, sc, seed, Path(tmp), elf=elf)
            out.append(o)
            if progress:
                mark = "ok" if o.status == "success" else f"{o.status}: {o.reason}"
                print(f"  [{k}/{len(cases)}] {backend} law {law} scenario {sc} seed {seed}: {mark}",
                      file=sys.stderr, flush=True)
    return out


def summarize(prefix: str, runs: list[Outcome]) -> dict[str, object]:
    settles = [o.settle_time_s for o in runs if o.status == "success" and o.settle_time_s is not None]
    misses = [o for o in runs if o.status != "success"]
    return {
        f"{prefix}_runs": len(runs),
        f"{prefix}_settled": sum(1 for o in runs if o.status == "success"),
        f"{prefix}_aborts": sum(1 for o in runs if o.status == "abort"),
        f"{prefix}_faults": sum(1 for o in runs if o.result == "FAULT" or "FAULT" in o.reason),
        f"{prefix}_other": sum(1 for o in misses if o.status != "abort"),
        f"{prefix}_settle_s_min": min(settles) if settles else None,
        f"{prefix}_settle_s_median": statistics.median(settles) if settles else None,
        f"{prefix}_settle_s_max": max(settles) if settles else None,
        f"{prefix}_failures": [(o.scenario, o.seed, o.status, o.reason) for o in misses],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="build/bench/montecarlo.json")
    ap.add_argument("--sim-seeds", type=int, default=50)
    ap.add_argument("--emu-seeds", type=int, default=10)
    ap.add_argument("--eq13-seeds", type=int, default=5, help="seeds of eq. 13 on I and III per backend")
    ap.add_argument("--elf", type=Path, default=ELF, help="the firmware image emu:// runs")
    args = ap.parse_args(argv)

    fig: dict[str, object] = {}
    ok = True
    for backend, n in (("sim", args.sim_seeds), ("emu", args.emu_seeds)):
        if n <= 0:
            continue
        wall0 = time.perf_counter()
        runs = run_matrix(backend, "default", (1, 2, 3, 4), range(1, n + 1), elf=args.elf)
        eq13 = run_matrix(backend, "13", (1, 3), range(1, min(n, args.eq13_seeds) + 1), elf=args.elf)
        wall = time.perf_counter() - wall0
        fig.update(summarize(f"{backend}_default", runs))
        fig.update(summarize(f"{backend}_eq13_I_III", eq13))
        fig[f"{backend}_sim_s_per_wall_s"] = sum(o.sim_s for o in runs + eq13) / wall
        ok &= (fig[f"{backend}_default_settled"] == len(runs)
               and fig[f"{backend}_eq13_I_III_settled"] == len(eq13))
    fig["targets"] = {"default law": "every run settles (0 aborts, 0 faults)", "eq. 13": "I and III settle"}
    fig["load_average_at_end"] = os.getloadavg()
    for k, v in fig.items():
        print(f"{k:34s} {v}")
    p = Path(args.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(fig, indent=2) + "\n")
    print(f"wrote {p}")
    if not ok:
        print("target NOT met: not every run settled (see *_failures)", file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
