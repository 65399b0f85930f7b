#!/usr/bin/env python3
"""Wall time of the commands a user waits for: ``emass --help``, ``emass run 1 --port sim://`` (with its
``.rrd``), ``emass sim reproduce`` (with its plots).

    .venv/bin/python tests/benchmarks/bench_cli.py --out build/bench/cli.json     # make bench-cli

Each command runs as a user runs it (the ``emass`` console script next to this Python, a fresh process),
``--repeat`` times, interleaved with its baseline measured in the same run, so that the machine's load
shifts both alike; the medians are the figures, with min and max:

* ``help_wall_s``: ``emass --help`` (baseline: ``python -c pass``, the interpreter's own start).
* ``run_wall_s``: ``emass run 1 --port sim://`` writing its log and ``.rrd``; the ``.rrd`` is checked
  complete (``rerun rrd verify``) right after the command returned. Baseline ``run_no_rrd_wall_s``
  (``--no-rrd``). ``run_split`` times the same command from inside (this script as the driver, the session's
  and the view's methods wrapped): the interpreter's start, imports and the command line, the session's
  start (link, device, handshake), the run, the close (``close_view_s``: waiting for the ``.rrd`` writer;
  ``close_rest_s``: link, log and catalogue) and the process exit, so that the part of the device and the
  part of the host are told apart while either changes.
* ``reproduce_wall_s``: ``emass sim reproduce --out DIR`` with all plots (baseline ``--no-plots``).

Each command's CPU time (it and the processes it waited for: the ``.rrd`` writer, the plot workers) is
reported too (``cpu_s_median``): on a loaded machine the wall time stretches, the CPU time much less.

Targets: ``TARGETS`` below (help <= 0.2 s, run <= 1.0 s, reproduce <= 3 s).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from _targets import check, clear, describe, write_json

TARGETS = {
    "help_wall_s": ("<=", 0.2),
    "run_wall_s": ("<=", 1.0),
    "reproduce_wall_s": ("<=", 3.0),
}
RUN_ARGS = ["run", "1", "--port", "sim://"]


def _emass() -> list[str]:
    script = Path(sys.executable).with_name("emass")
    return [str(script)] if script.exists() else [sys.executable, "-m", "emass"]


def _wall(cmd: list[str], env: dict[str, str]) -> tuple[float, float]:
    """Wall time of the command, and the CPU time of it and every process it waited for (the .rrd writer,
    the plot workers): the CPU time shows what the command costs when the load stretches the wall time."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def _stats(values: list[float]) -> dict[str, float]:
    return {
        "median": round(statistics.median(values), 3),
        "min": round(min(values), 3),
        "max": round(max(values), 3),
        "n": len(values),
    }


def _interleaved(
    repeat: int, cases: dict[str, Callable[[int], tuple[float, float]]]
) -> dict[str, dict[str, Any]]:
    """Each case ``repeat`` times, the cases taking turns; per case the wall-time statistics and the median
    CPU time (``cpu_s_median``)."""
    walls: dict[str, list[float]] = {name: [] for name in cases}
    cpus: dict[str, list[float]] = {name: [] for name in cases}
    for i in range(repeat):
        for name, case in cases.items():
            wall, cpu = case(i)
            walls[name].append(wall)
            cpus[name].append(cpu)
    return {name: {**_stats(walls[name]), "cpu_s_median": round(statistics.median(cpus[name]), 3)}
            for name in cases}


def _rrd_complete(path: Path, env: dict[str, str]) -> bool:
    rerun = Path(sys.executable).with_name("rerun")
    cmd = [str(rerun)] if rerun.exists() else [sys.executable, "-m", "rerun"]
    res = subprocess.run([*cmd, "rrd", "verify", str(path)], env=env, capture_output=True, text=True)
    return res.returncode == 0


def _measure_run(repeat: int, tmp: Path, env: dict[str, str]) -> dict[str, Any]:
    emass = _emass()
    rrd_ok: list[bool] = []

    def with_rrd(i: int) -> tuple[float, float]:
        data = tmp / f"run{i}"
        measured = _wall([*emass, *RUN_ARGS, "--data-dir", str(data)], env)
        rrds = sorted((data / "logs").glob("*.rrd"))
        rrd_ok.append(len(rrds) == 1 and _rrd_complete(rrds[0], env))  # right after the command returned
        return measured

    def without_rrd(i: int) -> tuple[float, float]:
        return _wall([*emass, *RUN_ARGS, "--data-dir", str(tmp / f"norrd{i}"), "--no-rrd"], env)

    walls = _interleaved(repeat, {"run": with_rrd, "run_no_rrd": without_rrd})
    splits = [_split(tmp / f"split{i}", env) for i in range(repeat)]
    split = {k: round(statistics.median(s[k] for s in splits), 3) for k in splits[0]}
    return {"wall_s": walls, "rrd_complete_on_return": all(rrd_ok), "split_median_s": split}


def _split(data: Path, env: dict[str, str]) -> dict[str, float]:
    """One ``emass run`` with this script as the driver; the phases in seconds."""
    t0 = time.time()
    res = subprocess.run(
        [sys.executable, __file__, "--driver", *RUN_ARGS, "--data-dir", str(data)],
        env={**env, "EMASS_BENCH_T0": repr(t0)},
        check=True,
        capture_output=True,
        text=True,
    )
    end = time.time()
    phases: dict[str, float] = json.loads(res.stdout.strip().splitlines()[-1])
    phases["exit_s"] = end - phases.pop("_returned_at")
    phases["total_s"] = end - t0
    return phases


def _driver(argv: list[str]) -> int:
    """Run ``emass ARGV`` in this process with its phases timed; print them as JSON on the last line."""
    started = time.time()
    t0 = float(os.environ["EMASS_BENCH_T0"])
    marks: dict[str, float] = {}

    import emass.bench.commands as commands
    from emass.bench import view
    from emass.bench.cli import main
    from emass.bench.session import Session

    def timed(owner: Any, name: str, key: str) -> None:
        inner = getattr(owner, name)

        def wrapper(*a: Any, **k: Any) -> Any:
            marks.setdefault(f"{key}_start", time.time())
            try:
                return inner(*a, **k)
            finally:
                marks[f"{key}_end"] = time.time()

        setattr(owner, name, wrapper)

    timed(commands, "_open_session", "command")
    timed(Session, "open", "open")
    timed(Session, "close", "close")
    timed(view.LiveView, "close", "view_close")
    marks["main"] = time.time()
    rc = main(argv)
    returned = time.time()
    view_s = marks.get("view_close_end", 0.0) - marks.get("view_close_start", 0.0)
    close_s = marks["close_end"] - marks["close_start"]
    print(
        json.dumps(
            {
                "interpreter_start_s": started - t0,
                "imports_and_command_line_s": marks["command_start"] - started,
                "session_start_s": marks["open_end"] - marks["command_start"],
                "run_s": marks["close_start"] - marks["open_end"],
                "close_view_s": view_s,
                "close_rest_s": close_s - view_s,
                "after_close_s": returned - marks["close_end"],
                "_returned_at": returned,
            }
        )
    )
    return rc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="build/bench/cli.json")
    ap.add_argument("--repeat", type=int, default=5, help="runs of each command (the median is the figure)")
    ap.add_argument("--driver", action="store_true", help=argparse.SUPPRESS)
    args, rest = ap.parse_known_args()
    if args.driver:
        return _driver(rest)
    clear(Path(args.out))
    load_before = os.getloadavg()  # other work on the machine shifts every figure: recorded with them
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        env = {**os.environ, "RERUN_ANALYTICS": "0", "XDG_CONFIG_HOME": str(tmp / "xdg")}
        emass = _emass()
        help_ = _interleaved(
            args.repeat * 2,
            {
                "help": lambda i: _wall([*emass, "--help"], env),
                "python_start": lambda i: _wall([sys.executable, "-c", "pass"], env),
            },
        )
        run = _measure_run(args.repeat, tmp, env)
        repro = _interleaved(
            max(1, args.repeat // 2),
            {
                "reproduce": lambda i: _wall([*emass, "sim", "reproduce", "--out", str(tmp / f"r{i}")], env),
                "reproduce_no_plots": lambda i: _wall(
                    [*emass, "sim", "reproduce", "--out", str(tmp / f"rn{i}"), "--no-plots"], env
                ),
            },
        )
    result = {
        "help_wall_s": help_["help"]["median"],
        "run_wall_s": run["wall_s"]["run"]["median"] if run["rrd_complete_on_return"] else None,
        "reproduce_wall_s": repro["reproduce"]["median"],
        "targets": describe(TARGETS),
        "help": help_,
        "run": run,
        "reproduce": repro,
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "load_average_1_5_15_before": [round(x, 2) for x in load_before],
            "load_average_1_5_15_after": [round(x, 2) for x in os.getloadavg()],
        },
        "command": "make bench-cli",
    }
    write_json(Path(args.out), result)
    for name, stats in (*help_.items(), *run["wall_s"].items(), *repro.items()):
        print(f"{name:22s} median {stats['median']:.3f} s (min {stats['min']:.3f}, max {stats['max']:.3f}); "
              f"CPU {stats['cpu_s_median']:.3f} s")
    print(f"run: .rrd complete when the command returned: {run['rrd_complete_on_return']}")
    print("run split (median s): " + ", ".join(f"{k} {v:.3f}" for k, v in run["split_median_s"].items()))
    print(f"load average (1/5/15 min) before {result['machine']['load_average_1_5_15_before']}, "
          f"after {result['machine']['load_average_1_5_15_after']} on {os.cpu_count()} CPUs")
    print(f"written {args.out}")
    return check(result, TARGETS)


if __name__ == "__main__":
    raise SystemExit(main())
