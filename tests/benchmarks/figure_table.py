#!/usr/bin/env python3
"""The README's figure table, generated from the benchmarks' outputs.

    make figures                                                 # make bench, keep its JSONs, write it
    .venv/bin/python tests/benchmarks/figure_table.py            # print the table
    .venv/bin/python tests/benchmarks/figure_table.py --write    # replace it in README.md
    .venv/bin/python tests/benchmarks/figure_table.py --check    # exit 1 if README.md differs (make test)

The JSONs are the kept copies in docs/figures/ (``make figures`` copies build/bench/*.json there), so the
table regenerates identically on a fresh clone; ``--bench-dir build/bench`` shows the latest runs instead.

The table sits between ``<!-- figures:begin -->`` and ``<!-- figures:end -->`` in the file. Values and
targets both come from the JSONs (a benchmark's ``targets`` are the ones it checks); a figure that is null
or absent shows as "not measured", one that misses its target says so. The line under the table gives the
commit, date and load of the runs.
"""

from __future__ import annotations

import argparse
import difflib
import json
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from _targets import COMPARISONS

ROOT = Path(__file__).resolve().parents[2]
BEGIN, END = "<!-- figures:begin -->", "<!-- figures:end -->"
NOT_MEASURED = "not measured"

Figures = Mapping[str, Any]


@dataclass(frozen=True)
class Row:
    label: str
    bench: str  # build/bench/<bench>.json, make bench-<bench>
    value: Callable[[Figures], str]
    targets: tuple[tuple[str, float, str], ...] = ()  # (figure, scale, unit) shown from the JSON's targets


def _n(x: float, digits: int = 0) -> str:
    return f"{x:,.{digits}f}"


ROWS = (
    Row("protocol decode (Python, gate + tilt stream)", "protocol",
        lambda f: f"{_n(f['decode_frames_per_s'])} frames/s, {f['decode_mb_per_s']:.1f} MB/s",
        (("decode_frames_per_s", 1, "frames/s"),)),
    Row("protocol encode (Python)", "protocol", lambda f: f"{_n(f['encode_frames_per_s'])} frames/s"),
    Row("physics: one malfunction, 2 s simulated", "sim",
        lambda f: f"{f['scenario_wall_s'] * 1e3:.2f} ms wall, realtime factor {_n(f['realtime_factor'])}",
        (("realtime_factor", 1, ""),)),
    Row("physics: 1000 parameter variants in one batch", "sim",
        lambda f: f"{_n(f['batch_runs_per_s'])} runs/s ({_n(f['batch_runs_per_s_every_step'])} runs/s "
                  f"integrating every step)",
        (("batch_runs_per_s", 1, "runs/s"),)),
    Row("physics: one run against scipy solve_ivp", "sim", lambda f: f"{_n(f['scipy_ratio'])}x faster"),
    Row("sim:// session through the protocol (the firmware core against the physics, 115200 baud)", "sim",
        lambda f: f"{f['lockstep_sim_s_per_wall_s']:.1f} simulated s per wall s (best of 5; median "
                  f"{f['lockstep_sim_s_per_wall_s_median']:.1f}; "
                  f"{f['lockstep_sim_s_per_cpu_s']:.1f} per CPU s)",
        (("lockstep_sim_s_per_wall_s", 1, ""),)),
    Row("Monte Carlo: Table 2 scenarios from power-on through the bench session, default law / eq. 13 "
        "(I, III)", "montecarlo",
        lambda f: f"sim:// {f['sim_default_settled']}/{f['sim_default_runs']} and "
                  f"{f['sim_eq13_I_III_settled']}/{f['sim_eq13_I_III_runs']} settled, emu:// "
                  f"{f['emu_default_settled']}/{f['emu_default_runs']} and "
                  f"{f['emu_eq13_I_III_settled']}/{f['emu_eq13_I_III_runs']}; "
                  f"{f['sim_default_aborts'] + f['emu_default_aborts']} aborts, "
                  f"{f['sim_default_faults'] + f['emu_default_faults']} faults"),
    Row("firmware flash / static RAM", "firmware",
        lambda f: f"{_n(f['flash_bytes'])} B ({f['flash_pct']:.1f} %) / {_n(f['ram_bytes'])} B "
                  f"({f['ram_pct']:.1f} %)",
        (("flash_pct", 1, "%"), ("ram_pct", 1, "%"))),
    Row("firmware main loop, worst / mean (emulated cycles), eq. 13", "firmware",
        lambda f: f"{_n(f['loop_cycles_max'])} / {_n(f['loop_cycles_mean'])} cycles",
        (("loop_cycles_max", 1, "cycles"),)),
    Row("firmware main loop, worst / mean, improved law (the default)", "firmware",
        lambda f: f"{_n(f['loop_cycles_max_improved'])} / {_n(f['loop_cycles_mean_improved'])} cycles",
        (("loop_cycles_max_improved", 1, "cycles"),)),
    Row("firmware frame decoding (Device::on_byte)", "firmware",
        lambda f: f"{f['decode_cycles_per_byte']:.0f} cycles per received byte"),
    Row("coil record, worst link use at 115200 / 9600 baud, dropped changes", "firmware",
        lambda f: f"{f['coil_record_worst_link_pct_115200']:.1f} % / "
                  f"{f['coil_record_worst_link_pct_9600']:.1f} % (buffered), "
                  f"{f['coil_record_dropped_changes_115200'] + f['coil_record_dropped_changes_9600']}",
        (("coil_record_dropped_changes_115200", 1, "dropped"),)),
    Row("gate timestamp error / gate edge to GATE_EVENT", "firmware",
        lambda f: f"{f['gate_timestamp_error_us_max']:.1f} us / {f['gate_to_event_us_max'] / 1e3:.2f} ms",
        (("gate_timestamp_error_us_max", 1, "us"), ("gate_to_event_us_max", 1e-3, "ms"))),
    Row("bench ingest with live view", "bench", lambda f: f"{_n(f['ingest_frames_per_s'])} frames/s",
        (("ingest_frames_per_s", 1, "frames/s"),)),
    Row("host CPU at 115200 baud", "bench", lambda f: f"{f['cpu_percent_at_115200']:.2f} % of one core",
        (("cpu_percent_at_115200", 1, "%"),)),
    Row("frame arrival to durable on disk, p99", "bench", lambda f: f"{f['frame_to_durable_ms_p99']:.1f} ms",
        (("frame_to_durable_ms_p99", 1, "ms"),)),
    Row("MAVLink trigger to RUN_SCENARIO on the link, p50 / p99", "mavlink",
        lambda f: f"{f['trigger_to_command_ms_p50']:.2f} / {f['trigger_to_command_ms_p99']:.2f} ms",
        (("trigger_to_command_ms_p99", 1, "ms (p99)"),)),
    Row("emass --help / emass run 1 --port sim:// (with its .rrd) / emass sim reproduce", "cli",
        lambda f: f"{f['help_wall_s']:.2f} / {f['run_wall_s']:.2f} / {f['reproduce_wall_s']:.1f} s wall",
        (("help_wall_s", 1, "s"), ("run_wall_s", 1, "s"), ("reproduce_wall_s", 1, "s"))),
    Row("sweeps on Dask: physics points per worker vs the batch, scaling 1 -> 2 workers", "sweep",
        lambda f: f"{f['physics_per_worker_vs_batch']:.2f}, {f['scaling_efficiency_1_to_2']:.2f} "
                  f"({f['scaling_efficiency_1_to_2_per_cpu_s']:.2f} per CPU s)",
        (("physics_per_worker_vs_batch", 1, ""), ("scaling_efficiency_1_to_2", 1, ""))),
    Row("analysis of an hour of log", "analysis", lambda f: f"{f['analyze_s_per_hour_of_log']:.1f} s",
        (("analyze_s_per_hour_of_log", 1, "s"),)),
    Row("model identification self-check (mu, b, force scale, gate latency)", "analysis",
        lambda f: f"{f['fit_s']:.1f} s, largest error {100 * f['fit_max_rel_error_mechanics']:.1f} %",
        (("fit_max_rel_error_mechanics", 100, "%"),)),
)  # fmt: skip


def load(bench_dir: Path) -> dict[str, dict[str, Any]]:
    """Every build/bench/<name>.json that exists, by name."""
    return {p.stem: json.loads(p.read_text()) for p in sorted(bench_dir.glob("*.json"))}


def _target(figures: Figures | None, name: str) -> tuple[str, float] | None:
    """(comparison, value) of a figure's target as its benchmark wrote it, None if it wrote none."""
    text = (figures or {}).get("targets", {}).get(name)
    if not isinstance(text, str) or len(text.split()) != 2 or text.split()[0] not in COMPARISONS:
        return None
    op, value = text.split()
    return op, float(value)


def _value(row: Row, figures: Figures | None) -> str:
    if figures is None:
        return NOT_MEASURED
    try:
        shown = row.value(figures)
    except (KeyError, TypeError, ValueError):  # a figure absent or null
        return NOT_MEASURED
    for name, _scale, _unit in row.targets:
        target = _target(figures, name)
        if target is not None and not COMPARISONS[target[0]](figures[name], target[1]):
            shown += " (target NOT met)"
            break
    return shown


def _targets(row: Row, figures: Figures | None) -> str:
    shown = []
    for name, scale, unit in row.targets:
        target = _target(figures, name)
        if target is None:
            shown.append("?")  # the benchmark did not say (not run, or not its target)
        else:
            shown.append(f"{target[0]} {target[1] * scale:,g} {unit}".rstrip())
    return " / ".join(shown)


def _provenance(results: Mapping[str, Mapping[str, Any]]) -> str:
    provs = [r["provenance"] for r in results.values() if "provenance" in r]
    if not results:
        return "Not measured yet: `make bench`."
    if not provs:
        return "Commit and load of these figures not recorded."
    commits = sorted({p["commit"] or "unknown" for p in provs})
    dirty = any(p.get("uncommitted_changes") for p in provs)
    dates = sorted({p["date"] for p in provs})
    loads = [p["load_average_1_5_15_at_end"][0] for p in provs]
    old = sorted(set(results) - {n for n, r in results.items() if "provenance" in r})
    return (f"Measured at commit {', '.join(commits)}{' with uncommitted changes' if dirty else ''}, "
            f"{' to '.join([dates[0], dates[-1]] if len(dates) > 1 else dates)}, load average (1 min) "
            f"{min(loads):.1f}-{max(loads):.1f} at the end of the runs"
            + (f"; without provenance: {', '.join(old)}" if old else "") + ".")  # fmt: skip


def table(results: Mapping[str, Mapping[str, Any]]) -> str:
    lines = ["| figure | value | target | command |", "|---|---|---|---|"]
    for row in ROWS:
        figures = results.get(row.bench)
        lines.append(f"| {row.label} | {_value(row, figures)} | {_targets(row, figures)} | "
                     f"`make bench-{row.bench}` |")  # fmt: skip
    lines += ["", _provenance(results)]
    return "\n".join(lines)


def replace_block(text: str, block: str, name: str = "README.md") -> str:
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise SystemExit(f"figure_table: {name} needs one {BEGIN} ... {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{block}\n{END}{tail}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench-dir", type=Path, default=ROOT / "docs" / "figures")
    ap.add_argument("--file", type=Path, default=ROOT / "README.md", help="the file holding the table")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="replace the table in --file")
    mode.add_argument("--check", action="store_true", help="exit 1 if the table in --file differs")
    args = ap.parse_args(argv)
    block = table(load(args.bench_dir))
    if not (args.write or args.check):
        print(block)
        return 0
    text = args.file.read_text()
    new = replace_block(text, block, args.file.name)
    if args.write:
        if new != text:
            args.file.write_text(new)
        return 0
    if new == text:
        return 0
    sys.stdout.writelines(difflib.unified_diff(text.splitlines(True), new.splitlines(True),
                                               str(args.file), "generated"))  # fmt: skip
    print(f"figure_table: the table in {args.file} differs from {args.bench_dir}/*.json", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
