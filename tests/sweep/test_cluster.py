"""Sweeps on a real Dask cluster: a LocalCluster of 2 worker processes, and a scheduler with workers started
as separate ``dask`` processes over TCP; a worker killed mid-sweep; resuming; every point exactly once."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from emass.sweep.results import done_ids, part_files, read_results, write_part
from emass.sweep.runner import run_sweep
from emass.sweep.spec import parse_spec, points
from sweep_helpers import TcpCluster, dataset_ids, small_spec

pytestmark = pytest.mark.filterwarnings("ignore::ResourceWarning", "ignore::DeprecationWarning",
                                         "ignore:Port .* is already in use:UserWarning")


def heavy_spec(n: int = 50, per_task: int = 50) -> dict:
    """600 recorded points (~5 ms each) in tasks of 50: long enough to kill a worker inside a task."""
    return small_spec(points_per_task=per_task, physics={"electrical": True},
                      random={"n": n, "method": "random", "mechanics": {"force_scale": [0.8, 1.2]}})


def _kill_busy_worker_when_started(out: Path, kill, busy) -> threading.Thread:
    """Once the first part file exists, kill a worker that is processing a task."""

    def watch() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not part_files(out):
            time.sleep(0.01)
        while time.monotonic() < deadline:
            w = busy()
            if w is not None:
                kill(w)
                return
            time.sleep(0.005)

    th = threading.Thread(target=watch, daemon=True)
    th.start()
    return th


def test_local_cluster_sweep_and_resume(local_client, tmp_path: Path) -> None:
    spec = parse_spec(small_spec())
    out = tmp_path / "sw"
    res = run_sweep(spec, out, client=local_client, progress=False)
    assert res.computed == 240 and res.tasks == 6 and res.statuses == {"settled": 240}
    assert sorted(dataset_ids(out)) == list(range(240))
    df = read_results(out)
    assert list(df["point_id"]) == list(range(240))
    assert {"mechanics.friction_coefficient", "mechanics.force_scale", "seed", "settle_time_s",
            "cog_x_m", "peak_coil_temp_c", "faults"} <= set(df.columns)
    assert len({f for f in (out / "points").iterdir()}) == 6
    # resume: drop two task files; the rerun computes exactly their points
    files = part_files(out)
    lost = set()
    for f in files[1:3]:
        lost |= set(__import__("pyarrow.parquet").parquet.read_table(f).column("point_id").to_pylist())
        f.unlink()
    again = run_sweep(spec, out, client=local_client, progress=False, points_per_task=1000)
    assert again.already_done == 240 - len(lost) and again.computed == len(lost) == 80 and again.tasks == 1
    assert sorted(dataset_ids(out)) == list(range(240))
    assert read_results(out).drop(columns="wall_s").equals(df.drop(columns="wall_s"))
    # nothing left: no task at all
    assert run_sweep(spec, out, client=local_client, progress=False).computed == 0


def test_other_spec_into_the_same_directory_is_refused(local_client, tmp_path: Path) -> None:
    from emass.protocol.errors import ConfigError

    spec = parse_spec(small_spec(scenarios=[1], random={}))
    run_sweep(spec, tmp_path, client=local_client, progress=False)
    with pytest.raises(ConfigError, match="holds a sweep of another spec"):
        run_sweep(parse_spec(small_spec(scenarios=[2], random={})), tmp_path, client=local_client)


def test_task_written_twice_is_one_file(tmp_path: Path) -> None:
    spec = parse_spec(small_spec())
    pts = points(spec, list(range(10)))
    from emass.sweep.physics import run_points

    rows = run_points(spec, pts)
    a = write_part(tmp_path, spec, [p.point_id for p in pts], rows)
    b = write_part(tmp_path, spec, [p.point_id for p in pts], rows)
    assert a == b and part_files(tmp_path) == [a] and done_ids(tmp_path) == set(range(10))
    with pytest.raises(RuntimeError, match="do not match"):
        write_part(tmp_path, spec, list(range(11)), rows)


def test_local_cluster_worker_killed_mid_sweep(local_client, tmp_path: Path) -> None:
    spec = parse_spec(heavy_spec())
    out = tmp_path / "sw"
    pids = local_client.run(os.getpid)
    killed: list[str] = []

    def busy() -> str | None:
        for addr, keys in local_client.processing().items():
            if keys and addr in pids:
                return addr
        return None

    def kill(addr: str) -> None:
        killed.append(addr)
        os.kill(pids[addr], signal.SIGKILL)

    th = _kill_busy_worker_when_started(out, kill, busy)
    res = run_sweep(spec, out, client=local_client, progress=False)
    th.join(5)
    assert killed, "no worker was killed"
    ids = dataset_ids(out)
    assert len(ids) == spec.n_points == 600 and Counter(ids) == Counter(range(600))
    assert res.computed == 600


def test_tcp_scheduler_and_worker_processes_one_killed(tmp_path: Path, capsys) -> None:
    """``emass sweep SPEC --scheduler tcp://...`` against `dask scheduler` and 2 `dask worker` processes; one
    worker process is killed while it runs a task."""
    import tomllib

    from emass.sweep.__main__ import main

    cluster = TcpCluster(2, tmp_path)
    try:
        cluster.wait_workers(2)
        raw = heavy_spec()
        spec_path = tmp_path / "spec.toml"
        spec_path.write_text(_toml(raw))
        assert tomllib.loads(spec_path.read_text()) == raw
        spec = parse_spec(raw)
        out = tmp_path / "sw"
        # (no second Client in this process: its futures would share state with the sweep's client)
        killed: list[int] = []

        def busy() -> int | None:
            return 0  # both workers are busy throughout: 12 tasks of 50 recorded points each

        def kill(k: int) -> None:
            killed.append(k)
            cluster.kill_worker(k)

        th = _kill_busy_worker_when_started(out, kill, busy)
        rc = main([str(spec_path), "--out", str(out), "--scheduler", cluster.address, "--json"])
        th.join(5)
        assert rc == 0
        res = json.loads(capsys.readouterr().out)
        assert killed, "no worker was killed"
        assert [p.poll() is not None for p in cluster.workers].count(True) == 1
        ids = dataset_ids(out)
        assert Counter(ids) == Counter(range(spec.n_points)) and res["computed"] == spec.n_points
        assert res["scheduler"] == cluster.address and res["workers"] == 2
        # the same sweep again resumes with nothing to do
        again = run_sweep(spec, out, scheduler=cluster.address, progress=False)
        assert again.computed == 0 and again.already_done == spec.n_points
    finally:
        cluster.close()


def _toml(raw: dict, prefix: str = "") -> str:
    """A spec dict as TOML (scalars and lists first, then tables)."""
    lines, tables = [], []
    for k, v in raw.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    text = "\n".join(lines) + "\n"
    for k, v in tables:
        text += f"[{prefix}{k}]\n" + _toml(v, f"{prefix}{k}.")
    return text


def test_failed_task_is_reported_and_retried_by_a_rerun(tmp_path: Path, monkeypatch) -> None:
    """A task that raises (after Dask's retries) leaves its points missing, the others are written; the
    outcome names it, the CLI exits 1, and a rerun computes just those points."""
    from distributed import Client, LocalCluster
    from emass.sweep import runner

    real = runner.write_part

    def flaky(out_dir, spec, ids, rows):
        if ids[0] == 80:
            raise OSError("disk full (test)")
        return real(out_dir, spec, ids, rows)

    spec = parse_spec(small_spec())
    out = tmp_path / "sw"
    with LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster, Client(cluster) as c:
        monkeypatch.setattr(runner, "write_part", flaky)
        res = run_sweep(spec, out, client=c, progress=False)
        assert len(res.failed_tasks) == 1 and "disk full (test)" in res.failed_tasks[0]
        assert res.computed == 200 and sorted(dataset_ids(out)) == [*range(80), *range(120, 240)]
        monkeypatch.setattr(runner, "write_part", real)
        again = run_sweep(spec, out, client=c, progress=False)
    assert again.computed == 40 and not again.failed_tasks and sorted(dataset_ids(out)) == list(range(240))
