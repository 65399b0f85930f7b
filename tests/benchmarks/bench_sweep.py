"""Benchmark of sweeps on Dask (make bench-sweep): throughput per worker against the kernel's own batch,
scaling from 1 to 2 workers, per-task overhead, and the sim:// and emu:// backends.

Figures (printed and written to --out as JSON):
  batch_runs_per_s        the single-process batch rate measured in this run: Model.simulate_batch on as
                          many points as a 1-worker sweep (improved law, motor I, 2 s, force scale x friction
                          in 0.7..1.3 of nominal, as make bench-sim's batch), one call after each sweep, best
                          (batch_runs_per_cpu_s: per CPU second of this process's thread)
  physics_points_per_s_per_worker_{1,2}w  points / wall s / workers of ``emass sweep``'s runner on a
                          LocalCluster of 1 and 2 worker processes (the same kind of points, 2000 a task,
                          results written to Parquet), the workers warmed beforehand (imports, kernel,
                          force tables), best of --repeats sweeps; the two clusters' sweeps alternate
  physics_per_worker_vs_batch_per_cpu_s  the same ratio per CPU second (the tasks' threads; the batch's)
  physics_per_worker_vs_batch  physics_points_per_s_per_worker_1w / batch_runs_per_s      (target >= 0.8)
  scaling_efficiency_1_to_2    rate with 2 workers / (2 x rate with 1 worker)            (target >= 0.8)
  physics_task_cpu_share_{1,2}w  the tasks' CPU time / their wall time: below 1 when other jobs hold the
                          cores (the 2 workers then share them with the scheduler, the client and the rest)
  scaling_efficiency_1_to_2_per_cpu_s  the same ratio in points per CPU second of the tasks: the runner's
                          own scaling, apart from cores other jobs took
  task_overhead_ms        per task: (workers x sweep wall - the tasks' own time) / tasks, from a sweep of
                          1-point physics tasks on 2 workers (scheduling, transfer, result handling)
  sim_points_per_s_per_worker, emu_points_per_s_per_worker  one scenario per point through the bench
                          session (sim:// lockstep; emu:// the firmware in simavr), 2 workers
The machine has 2 cores that other jobs share: the load average is in the provenance.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from pathlib import Path  # noqa: E402

from _targets import check, clear, describe, write_json  # noqa: E402

TARGETS = {"physics_per_worker_vs_batch": (">=", 0.8), "scaling_efficiency_1_to_2": (">=", 0.8)}


def physics_raw(n: int, seed: int = 0, per_task: int = 2000) -> dict:
    mu = 0.05  # the default friction coefficient
    ranges = {"force_scale": [0.7, 1.3], "friction_coefficient": [0.7 * mu, 1.3 * mu]}
    return {"version": 1, "backend": "physics", "scenarios": [1], "laws": ["improved"], "duration_s": 2.0,
            "seed": seed, "points_per_task": per_task,
            "random": {"n": n, "method": "random", "mechanics": ranges}}


class Batch:
    """The single-process batch: Model.simulate_batch on the sweep's kind of points, in this process."""

    def __init__(self, n: int) -> None:
        from emass.sim_backend.physics.config import SCENARIOS, load_config
        from emass.sim_backend.physics.dynamics import LawSpec, Model
        from emass.sweep.spec import parse_spec, points

        pts = points(parse_spec(physics_raw(n, seed=99)))
        self.variants = [{"force_scale": p.params["mechanics.force_scale"],
                          "mu": p.params["mechanics.friction_coefficient"]} for p in pts]
        self.model = Model(load_config())
        sc = SCENARIOS[1]
        self.law = LawSpec("improved", sc.coils, sc.targets_deg)
        self.model.simulate_batch(self.law, 2.0, self.variants[:10])
        self.rates: list[float] = []
        self.cpu_rates: list[float] = []

    def measure(self) -> None:
        """One call on all points: points per wall s and per CPU s (appended)."""
        t, c = time.perf_counter(), time.thread_time()
        self.model.simulate_batch(self.law, 2.0, self.variants)
        self.rates.append(len(self.variants) / (time.perf_counter() - t))
        self.cpu_rates.append(len(self.variants) / (time.thread_time() - c))


@contextlib.contextmanager
def cluster(n_workers: int) -> Iterator[object]:
    """A LocalCluster as ``emass sweep --workers N`` makes it (emass.sweep.runner.make_client)."""
    from emass.sweep.runner import make_client

    client = make_client(n_workers)
    try:
        yield client
    finally:
        c = client.cluster
        client.close()
        c.close()


def sweep_rates(client, raw: dict, tmp: Path, repeats: int, tag: str, batch: Batch,
                only: list[str] | None = None) -> tuple[float, float, object]:
    """Best points/s (wall, and per CPU s of the tasks) over ``repeats`` fresh sweeps (a new seed each:
    nothing cached), each sweep followed by a measurement of the single-process batch on the same number
    of points, so both see the same load of the shared machine."""
    from emass.sweep.runner import run_sweep
    from emass.sweep.spec import parse_spec

    best, best_cpu, best_out = 0.0, 0.0, None
    for k in range(repeats):
        out = run_sweep(parse_spec({**raw, "seed": raw.get("seed", 0) + 1000 + k}), tmp / f"{tag}-{k}",
                        client=client, progress=False, log=open(os.devnull, "w"), only_workers=only)
        batch.measure()
        rate = out.computed / out.submit_s
        best_cpu = max(best_cpu, out.computed / out.task_cpu_s_sum)
        if rate > best:
            best, best_out = rate, out
    return best, best_cpu, best_out


def warm(client, tmp: Path) -> None:
    """Each worker once through a small sweep of its own (imports, the kernel, the force tables)."""
    from emass.sweep.runner import run_sweep
    from emass.sweep.spec import parse_spec

    for k, addr in enumerate(sorted(client.scheduler_info(n_workers=-1)["workers"])):
        run_sweep(parse_spec(physics_raw(100, seed=7 + k, per_task=50)), tmp / f"warm-{k}", client=client,
                  progress=False, log=open(os.devnull, "w"), only_workers=[addr])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="build/bench/sweep.json")
    ap.add_argument("--points", type=int, default=8000, help="physics points per worker per sweep")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--sim-points", type=int, default=12)
    ap.add_argument("--emu-points", type=int, default=4)
    args = ap.parse_args(argv)
    clear(Path(args.out))
    from emass.sweep.device import ELF
    from emass.sweep.runner import run_sweep
    from emass.sweep.spec import parse_spec

    fig: dict[str, object] = {}
    with tempfile.TemporaryDirectory(prefix="emass-bench-sweep-") as tmpd:
        tmp = Path(tmpd)
        batch = Batch(args.points)
        rates: dict[int, float] = {}
        cpu_rates: dict[int, float] = {}
        best: dict[int, object] = {}
        # one cluster of 2 workers; the 1-worker sweeps run on one of them only, alternating with the
        # 2-worker sweeps (1, 2, 1, 2, ...): both see the same drift of the machine's load
        with cluster(2) as client:
            warm(client, tmp / "warm")
            first = sorted(client.scheduler_info(n_workers=-1)["workers"])[:1]
            for k in range(args.repeats):
                for n, only in ((1, first), (2, None)):
                    rate, cpu_rate, out = sweep_rates(client, physics_raw(args.points * n, seed=100 * k),
                                                      tmp, 1, f"p{n}-{k}", batch, only)
                    if rate / n > rates.get(n, 0.0):
                        rates[n], best[n] = rate / n, out
                    cpu_rates[n] = max(cpu_rates.get(n, 0.0), cpu_rate)
            for n in (1, 2):
                out = best[n]
                fig[f"physics_points_per_s_per_worker_{n}w"] = rates[n]
                fig[f"physics_sweep_{n}w"] = {"points": out.computed, "tasks": out.tasks,
                                              "wall_s": out.submit_s, "task_wall_s_sum": out.task_wall_s_sum,
                                              "task_cpu_s_sum": out.task_cpu_s_sum}
                fig[f"physics_task_cpu_share_{n}w"] = out.task_cpu_s_sum / out.task_wall_s_sum
            o = run_sweep(parse_spec(physics_raw(400, seed=5, per_task=1)), tmp / "overhead",
                          client=client, progress=False, log=open(os.devnull, "w"))
            fig["task_overhead_ms"] = (2 * o.submit_s - o.task_wall_s_sum) / o.tasks * 1e3
            fig["overhead_sweep_tasks"] = o.tasks
            sim = run_sweep(parse_spec({"version": 1, "backend": "sim", "scenarios": [1, 2, 3, 4],
                                        "seeds": max(1, args.sim_points // 4)}), tmp / "sim",
                            client=client, progress=False, log=open(os.devnull, "w"))
            fig["sim_points_per_s_per_worker"] = sim.computed / sim.submit_s / 2
            fig["sim_statuses"] = sim.statuses
            if ELF.exists() and args.emu_points > 0:
                emu_raw = {"version": 1, "backend": "emu", "duration_s": 20.0,
                           "scenarios": [1, 2, 3, 4][:min(4, args.emu_points)],
                           "seeds": max(1, args.emu_points // 4)}
                emu = run_sweep(parse_spec(emu_raw), tmp / "emu", client=client, progress=False,
                                log=open(os.devnull, "w"))
                fig["emu_points_per_s_per_worker"] = emu.computed / emu.submit_s / 2
                fig["emu_statuses"] = emu.statuses
            else:
                fig["emu_points_per_s_per_worker"] = None
    fig["batch_runs_per_s"] = max(batch.rates)
    fig["batch_runs_per_s_all"] = batch.rates
    fig["batch_runs_per_cpu_s"] = max(batch.cpu_rates)
    fig["physics_per_worker_vs_batch"] = rates[1] / fig["batch_runs_per_s"]
    fig["physics_per_worker_vs_batch_2w"] = rates[2] / fig["batch_runs_per_s"]
    fig["physics_per_worker_vs_batch_per_cpu_s"] = cpu_rates[1] / fig["batch_runs_per_cpu_s"]
    fig["scaling_efficiency_1_to_2"] = rates[2] / rates[1]
    # points per CPU second of the tasks: what the runner costs apart from cores taken by other jobs
    fig["scaling_efficiency_1_to_2_per_cpu_s"] = cpu_rates[2] / cpu_rates[1]
    fig["cpu_count"] = os.cpu_count()
    fig["targets"] = describe(TARGETS)
    fig["python"] = sys.version.split()[0]
    for k, v in fig.items():
        print(f"{k:40s} {v}")
    write_json(Path(args.out), fig)
    return check(fig, TARGETS)


if __name__ == "__main__":
    raise SystemExit(main())
