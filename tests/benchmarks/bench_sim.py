"""Benchmark of the physics model (make bench-sim): one malfunction in real time terms, batches, scipy.

Figures (all printed and written to --out as JSON):
  scenario_wall_s   wall time of one malfunction (motor I, eq. 13, paper coupling), 2 s simulated, both
                    magnets, 32 coils, at the config's converged step (median of repeats, one core)
  realtime_factor   2 s / scenario_wall_s                                   (target >= 1000)
  batch_runs_per_s  parameter variants per second, 1000 variants (force scale x friction) of the improved
                    law on motor I, 2 s each, in one call, Python set-up included, best of 3 calls
                    (the median is reported too)                                (target >= 1000).
                    The kernel stops integrating a run that has reached a fixed point (magnets at rest
                    under an unchanging command; exact, see kernel.c); batch_runs_per_s_every_step is the
                    same batch with that off. scenario_wall_s is not helped by it: eq. 13 keeps
                    switching the target coil at the dead band's edge.
  scipy_ratio       wall time of the solve_ivp implementation of the same model and scenario / ours
  warmup_s          building/loading the C kernel and the force tables (outside the timed regions)
  lockstep_sim_s_per_wall_s  a full sim:// session through the protocol (the firmware core against the
                    Plant, link at 115200 baud): HELLO, ARM, then each Table 2 scenario and the return to
                    neutral with the default law, heartbeats throughout; simulated s per wall s, the device
                    opened beforehand (session_open_s: opening it, force tables cached); best of 5
                    sessions (the machine is shared: a session can lose its core), the median and the
                    rate per CPU second of the process (lockstep_sim_s_per_cpu_s) beside it (target >= 50)
  plant_lockstep_sim_s_per_wall_s  Plant alone driven at 1 kHz through its lockstep API with the kernel's
                    improved law
  plant_advance_us_100us, plant_advance_us_1ms
                    mean wall time of one Plant.advance call at 100 us steps (the emulator co-simulation)
                    and 1 ms steps (the simulated driver's loop), improved law on motor I, 0.5 s simulated,
                    the law's time excluded
"""

from __future__ import annotations

import os

# numpy's BLAS pool spins on the other core after every call; the kernel is single-threaded anyway
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from _targets import check, clear, describe, write_json  # noqa: E402

TARGETS = {"realtime_factor": (">=", 1000), "batch_runs_per_s": (">=", 1000),
           "lockstep_sim_s_per_wall_s": (">=", 50)}


def plant_advance_us(step_s: float, sim_s: float = 0.5) -> float:
    """Mean wall time (us) of Plant.advance(step_s) in the lockstep loop of the simulated driver."""
    from emass.sim_backend.physics.config import SCENARIOS, load_config
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sim_backend" / "physics"))
    from emass.sim_backend.physics.plant import Plant
    from kernel_laws import scenario_law

    cfg = load_config()
    plant = Plant(cfg, seed=0)
    law = scenario_law("improved", SCENARIOS[1], cfg)
    calls = int(round(sim_s / step_s))
    spent = 0.0
    for _ in range(calls):
        plant.set_coil_currents(law.currents(plant.time_s, plant.angles_deg, plant.velocities_deg_s))
        t = time.perf_counter()
        plant.advance(step_s)
        spent += time.perf_counter() - t
    return spent / calls * 1e6


def sim_session() -> tuple[float, float, float, float]:
    """(simulated s, wall s, open s, CPU s) of a full sim:// session through the protocol (module
    docstring)."""
    import emass.sim_backend.transport_sim  # noqa: F401  (registers sim://)
    from emass.protocol.messages import Arm, Hello, RunScenario, ScenarioResult, ScenarioState, ScenarioStatus
    from emass.protocol.transport import open_transport
    from emass.sim_backend.hostlink import HostLink

    t = time.perf_counter()
    tr = open_transport("sim://?clock=virtual&seed=1")
    open_s = time.perf_counter() - t
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    link = HostLink(tr, reply_timeout_s=0.3, retries=15)
    t0 = link.now()
    link.command(Hello())
    link.command(Arm())
    for sc in (1, 5, 2, 5, 3, 5, 4, 5):
        mark = link.mark()
        link.command(RunScenario.predefined(sc))
        end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING,
                            10.0, since=mark)
        assert end is not None and end.result == ScenarioResult.OK, (sc, end)
    sim_s = link.now() - t0
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    tr.close()
    return sim_s, wall, open_s, cpu


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="build/bench/sim.json")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--no-scipy", action="store_true", help="skip the (slow, ~10 s) scipy comparison")
    args = ap.parse_args(argv)
    clear(Path(args.out))
    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})  # one core, as the target says

    t0 = time.perf_counter()
    from emass.sim_backend.physics import kernel
    from emass.sim_backend.physics.config import SCENARIOS, load_config
    from emass.sim_backend.physics.dynamics import LawSpec, Model
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "sim_backend" / "physics"))
    from emass.sim_backend.physics.plant import Plant
    from emass.sim_backend.physics.reference import simulate_reference
    from kernel_laws import scenario_law

    cfg = load_config().replace(**{"drive.coupling": "paper"})
    model = Model(cfg)
    kernel.lib()
    sc = SCENARIOS[1]
    law = LawSpec("eq13", sc.coils, sc.targets_deg)
    model.simulate(law, 0.1)
    warmup = time.perf_counter() - t0

    walls = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        res = model.simulate(law, 2.0)
        walls.append(time.perf_counter() - t)
    scenario_wall = statistics.median(walls)
    assert res.n_magnets == 2

    machine = Model(load_config())
    n = args.batch
    variants = [{"force_scale": 0.7 + 0.6 * (k % 40) / 39, "mu": cfg.mechanics.friction_coefficient
                 * (0.7 + 0.6 * (k // 40) / max(1, (n - 1) // 40))} for k in range(n)]
    batch_walls = []
    for _ in range(3):  # best of 3 calls: the machine is shared, a call can lose its core for a while
        t = time.perf_counter()
        batch = machine.simulate_batch(LawSpec("improved", sc.coils, sc.targets_deg), 2.0, variants)
        batch_walls.append(time.perf_counter() - t)
    batch_wall = min(batch_walls)
    settled = sum(1 for r in batch if r.settle_s() is not None)
    # the same without the kernel's fixed-point fast-forward (every step integrated), for transparency
    t = time.perf_counter()
    full = machine.simulate_batch(LawSpec("improved", sc.coils, sc.targets_deg), 2.0,
                                  [dict(v, no_fast_forward=1) for v in variants])
    batch_full_wall = time.perf_counter() - t
    assert [r.final_deg for r in full] == [r.final_deg for r in batch], "fast-forward must change nothing"

    scipy_wall = None
    if not args.no_scipy:
        t = time.perf_counter()
        ref = simulate_reference(cfg, law, 2.0)
        scipy_wall = time.perf_counter() - t
        del ref

    plant = Plant(load_config(), seed=0)
    plaw = scenario_law("improved", sc, plant.config)
    t = time.perf_counter()
    for _ in range(1000):
        plant.set_coil_currents(plaw.currents(plant.time_s, plant.angles_deg, plant.velocities_deg_s))
        plant.advance(0.001)
    lockstep_wall = time.perf_counter() - t
    sessions = [sim_session() for _ in range(5)]
    session_sim_s, session_wall_s, session_open_s, session_cpu_s = min(sessions, key=lambda x: x[1])
    assert len({x[0] for x in sessions}) == 1, "the virtual clock makes every session the same"
    advance_100us = plant_advance_us(1e-4)
    advance_1ms = plant_advance_us(1e-3)

    out = {
        "scenario": "malfunction 1 (motor I), eq. 13, paper coupling, 2 s simulated, 2 magnets, 32 coils",
        "dt_s": cfg.simulation.dt_s,
        "steps": int(round(2.0 / cfg.simulation.dt_s)),
        "scenario_wall_s": scenario_wall,
        "scenario_wall_min_s": min(walls),
        "realtime_factor": 2.0 / scenario_wall,
        "ns_per_step": scenario_wall / (2.0 / cfg.simulation.dt_s) * 1e9,
        "batch_variants": n,
        "batch_wall_s": batch_wall,
        "batch_runs_per_s": n / batch_wall,
        "batch_runs_per_s_median": n / statistics.median(batch_walls),
        "batch_runs_per_s_every_step": n / batch_full_wall,
        "batch_settled": settled,
        "scipy_wall_s": scipy_wall,
        "scipy_ratio": (scipy_wall / scenario_wall) if scipy_wall else None,
        "warmup_s": warmup,
        "lockstep_sim_s_per_wall_s": session_sim_s / session_wall_s,
        "lockstep_sim_s_per_wall_s_median": session_sim_s / statistics.median(x[1] for x in sessions),
        "lockstep_sim_s_per_cpu_s": session_sim_s / session_cpu_s,
        "session_sim_s": session_sim_s,
        "session_wall_s": session_wall_s,
        "session_open_s": session_open_s,
        "plant_lockstep_sim_s_per_wall_s": 1.0 / lockstep_wall,
        "plant_advance_us_100us": advance_100us,
        "plant_advance_us_1ms": advance_1ms,
        "targets": describe(TARGETS),
        "load_average_at_end": os.getloadavg(),
        "python": sys.version.split()[0],
    }
    for k, v in out.items():
        print(f"{k:28s} {v}")
    write_json(Path(args.out), out)
    return check(out, TARGETS)


if __name__ == "__main__":
    raise SystemExit(main())
