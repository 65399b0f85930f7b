"""Helpers of the sweep tests: small specs, a dataset's point ids, scheduler and worker processes over TCP."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

DASK = str(Path(sys.executable).with_name("dask"))


def small_spec(**over: Any) -> dict[str, Any]:
    """A physics spec of 2 scenarios x 6 friction values x 20 draws = 240 points, 40 per task."""
    raw: dict[str, Any] = {
        "version": 1, "backend": "physics", "scenarios": [1, 3], "laws": ["improved"], "duration_s": 2.0,
        "points_per_task": 40,
        "grid": {"mechanics": {"friction_coefficient": [0.03, 0.04, 0.05, 0.06, 0.07, 0.08]}},
        "random": {"n": 20, "method": "lhs", "mechanics": {"force_scale": [0.8, 1.2]}},
    }
    raw.update(over)
    return raw


def dataset_ids(out: Path) -> list[int]:
    """Every point id of every part file (duplicates kept: a test counts them)."""
    ids: list[int] = []
    for f in sorted((out / "points").glob("part-*.parquet")):
        ids.extend(pq.read_table(f, columns=["point_id"]).column(0).to_pylist())
    return ids


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class TcpCluster:
    """``dask scheduler`` and ``dask worker`` as separate processes on 127.0.0.1 (no nanny: killing a worker
    process kills the worker)."""

    def __init__(self, n_workers: int, tmp: Path) -> None:
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", DASK_DISTRIBUTED__WORKER__DAEMON="False")
        self.scheduler = subprocess.Popen(
            [DASK, "scheduler", "--host", "127.0.0.1", "--port", str(self.port), "--no-dashboard"],
            stdout=open(tmp / "scheduler.log", "w"), stderr=subprocess.STDOUT, env=env,
            start_new_session=True)
        self.workers = [
            subprocess.Popen([DASK, "worker", self.address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
                              "--host", "127.0.0.1", "--name", f"w{k}"],
                             stdout=open(tmp / f"worker{k}.log", "w"), stderr=subprocess.STDOUT, env=env,
                             start_new_session=True)
            for k in range(n_workers)]

    def wait_workers(self, n: int, timeout_s: float = 60.0) -> None:
        from distributed import Client

        with Client(self.address, timeout="30s") as c:
            c.wait_for_workers(n, timeout=timeout_s)

    def kill_worker(self, k: int) -> None:
        self.workers[k].send_signal(signal.SIGKILL)
        self.workers[k].wait(10)

    def close(self) -> None:
        for p in [*self.workers, self.scheduler]:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 1.0
        for p in [*self.workers, self.scheduler]:
            try:
                p.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
