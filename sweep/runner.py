"""Running a sweep on Dask: a ``LocalCluster`` of worker processes, or an existing scheduler.

The client computes the points (ids, parameters, seeds), leaves out those already in the output directory,
cuts the rest into tasks of ``points_per_task`` and submits one Dask task each. A task computes its points
and writes its own Parquet file (atomically, named by its point ids: :mod:`.results`), and returns a small
summary; rows never travel through the scheduler. If a worker dies, the scheduler runs its tasks again
elsewhere; a task that ran twice wrote the same file twice, so every point is in the dataset exactly once.
"""

from __future__ import annotations

import os
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from .results import done_ids, open_store, write_part
from .spec import Point, SweepSpec, points


@dataclass
class TaskSummary:
    """What a task reports back (its rows are in its file)."""

    first_id: int
    n_points: int
    statuses: dict[str, int]
    wall_s: float
    compute_s: float
    worker: str
    path: str
    cpu_s: float = 0.0  # CPU time of the task's thread: below wall_s when the machine's cores are shared


@dataclass
class SweepOutcome:
    """The result of :func:`run_sweep`."""

    out_dir: str
    n_points: int
    already_done: int
    computed: int
    tasks: int
    wall_s: float
    statuses: dict[str, int] = field(default_factory=dict)
    dashboard: str | None = None
    scheduler: str | None = None
    workers: int = 0
    points_per_s: float | None = None
    task_compute_s_mean: float | None = None
    task_wall_s_sum: float = 0.0  # the tasks' own time (compute + writing their file), summed
    task_cpu_s_sum: float = 0.0  # their threads' CPU time, summed
    submit_s: float = 0.0  # from the first submission to the last result
    failed_tasks: list[str] = field(default_factory=list)  # tasks that did not complete: rerun to retry

    def as_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)


def compute_points(spec: SweepSpec, pts: list[Point]) -> list[dict[str, Any]]:
    """The rows of some points on the spec's backend (in this process)."""
    if spec.backend == "physics":
        from .physics import run_points

        return run_points(spec, pts)
    from .device import run_points as run_device_points

    return run_device_points(spec, pts)


def run_task(spec_dict: dict[str, Any], ids: list[int], out_dir: str) -> TaskSummary:
    """One Dask task: build its points from their ids, compute them, write their file, return a summary."""
    t0 = time.perf_counter()
    c0 = time.thread_time()
    spec = SweepSpec.from_dict(spec_dict)
    pts = points(spec, ids)
    rows = compute_points(spec, pts)
    t1 = time.perf_counter()
    path = write_part(Path(out_dir), spec, list(ids), rows)
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    try:
        from distributed import get_worker

        worker = get_worker().address
    except (ImportError, ValueError):
        worker = f"pid {os.getpid()}"
    return TaskSummary(ids[0], len(pts), statuses, time.perf_counter() - t0, t1 - t0, worker,
                       str(path), time.thread_time() - c0)


def plan_tasks(spec: SweepSpec, out_dir: Path, points_per_task: int | None = None) -> tuple[list[list[int]],
                                                                                           int]:
    """The tasks still to run (lists of point ids) and how many points are already done."""
    done = done_ids(out_dir)
    todo = [i for i in range(spec.n_points) if i not in done]
    size = points_per_task or spec.points_per_task
    return [todo[k:k + size] for k in range(0, len(todo), size)], len(done)


class Progress:
    """A one-line text progress bar on stderr (redrawn at most 10 times a second)."""

    def __init__(self, total: int, out: TextIO | None = None, enabled: bool = True) -> None:
        self.total, self.done, self.out, self.enabled = total, 0, out or sys.stderr, enabled
        self.t0 = time.perf_counter()
        self.last = 0.0
        self.drawn = -1

    def update(self, n: int, final: bool = False) -> None:
        self.done += n
        now = time.perf_counter()
        if not self.enabled or (not final and now - self.last < 0.1 and self.done < self.total):
            return
        if final and self.drawn == self.done:
            print(file=self.out, flush=True)
            return
        self.last, self.drawn = now, self.done
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac)
        rate = self.done / max(now - self.t0, 1e-9)
        end = "\n" if final else ""
        if final:
            self.drawn = -1
        print(f"\r[{bar:<30}] {self.done}/{self.total} points {rate:,.0f}/s", end=end, file=self.out,
              flush=True)


def make_client(workers: int | None = None, scheduler: str | None = None, dashboard: bool = True) -> Any:
    """A Dask client: of an existing scheduler, else of a new ``LocalCluster`` of worker processes."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler, timeout="20s")
    try:
        import bokeh  # noqa: F401

        addr: str | None = "127.0.0.1:0" if dashboard else None
    except ImportError:
        addr = None
    import dask

    n = workers or max(1, (os.cpu_count() or 1))
    # the workers' statistical profiler samples every thread's stack 100 times a second: CPU the kernel's
    # batch needs more than the dashboard's profile page (the nanny keeps this setting across restarts)
    with dask.config.set({"distributed.worker.profile.enabled": False}):
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=addr,
                               host="127.0.0.1")
    return Client(cluster)


def run_sweep(spec: SweepSpec, out_dir: str | Path, *, workers: int | None = None,
              scheduler: str | None = None,
              client: Any = None, progress: bool = True, points_per_task: int | None = None,
              log: TextIO | None = None, only_workers: list[str] | None = None) -> SweepOutcome:
    """Run (or resume) a sweep into ``out_dir``; returns counts and rates. ``only_workers``: run the tasks
    on these workers (addresses) of the cluster only (benchmarks)."""
    from distributed import as_completed

    log = log or sys.stderr
    out = Path(out_dir).resolve()
    open_store(out, spec)
    tasks, done = plan_tasks(spec, out, points_per_task)
    own = client is None
    t0 = time.perf_counter()
    if not tasks:
        print(f"sweep: all {spec.n_points} points already in {out}", file=log)
        return SweepOutcome(str(out), spec.n_points, done, 0, 0, time.perf_counter() - t0)
    if own:
        client = make_client(workers, scheduler)
    try:
        dash = client.dashboard_link if _has_dashboard(client) else None
        n_workers = len(only_workers) if only_workers else _n_workers(client)
        address = client.scheduler.address
        print(f"sweep: {spec.n_points} points, {done} already in {out}, {sum(map(len, tasks))} to compute in "
              f"{len(tasks)} tasks on {n_workers} workers ({address})", file=log)
        if dash:
            print(f"sweep: Dask dashboard at {dash}", file=log)
        if not n_workers:
            print("sweep: no worker is connected yet: the tasks wait for one (dask worker "
                  f"{address})", file=log)
        spec_dict = spec.as_dict()
        digest = spec.digest()
        t_submit = time.perf_counter()
        placement = {"workers": only_workers, "allow_other_workers": False} if only_workers else {}
        run_token = uuid.uuid4().hex[:8]  # a rerun's tasks are new tasks (a failed one's key may linger)
        futures = [client.submit(run_task, spec_dict, t, str(out), pure=False, retries=2,
                                 key=f"sweep-{digest}-{t[0]}-{t[-1]}-{len(t)}-{run_token}", **placement)
                   for t in tasks]
        bar = Progress(sum(map(len, tasks)), log, progress)
        statuses: dict[str, int] = {}
        computes: list[float] = []
        task_walls = task_cpu = 0.0
        failed: list[str] = []
        for fut in as_completed(futures):
            if fut.status != "finished":  # raised after its retries, or its workers kept dying
                try:
                    fut.result()
                except Exception as exc:  # noqa: BLE001 - reported with the outcome; its points stay missing
                    failed.append(f"{fut.key}: {type(exc).__name__}: {exc}"[:300])
                bar.update(0)
                continue
            s: TaskSummary = fut.result()
            computes.append(s.compute_s)
            task_walls += s.wall_s
            task_cpu += s.cpu_s
            for k, v in s.statuses.items():
                statuses[k] = statuses.get(k, 0) + v
            bar.update(s.n_points)
        bar.update(0, final=True)
        submit_s = time.perf_counter() - t_submit
        _remove_stale_temporaries(out)
    finally:
        if own:
            cluster = getattr(client, "cluster", None)
            client.close()
            if cluster is not None:
                cluster.close()
    wall = time.perf_counter() - t0
    computed = sum(statuses.values())
    return SweepOutcome(str(out), spec.n_points, done, computed, len(tasks), wall, statuses, dash,
                        address, n_workers,
                        computed / wall if computed else None,
                        sum(computes) / len(computes) if computes else None, task_walls, task_cpu, submit_s,
                        failed)


def _remove_stale_temporaries(out: Path, age_s: float = 60.0) -> None:
    """Temporary files of killed tasks (never renamed into place: they hold no counted point)."""
    now = time.time()
    for f in (out / "points").glob(".tmp-*"):
        try:
            if now - f.stat().st_mtime > age_s:
                f.unlink()
        except OSError:
            pass


def _n_workers(client: Any) -> int:
    try:
        info = client.scheduler_info(n_workers=-1)  # newer distributed lists only some workers by default
    except TypeError:
        info = client.scheduler_info()
    return len(info.get("workers", {}))


def _has_dashboard(client: Any) -> bool:
    try:
        return bool(client.scheduler_info().get("services", {}).get("dashboard"))
    except Exception:  # noqa: BLE001 - the dashboard is optional
        return False
