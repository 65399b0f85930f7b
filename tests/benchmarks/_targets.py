"""Targets of the benchmarks: each figure compared with its target, met / NOT met printed, the exit code
returned (non-zero if any target is missed or its figure was not measured); and the output JSON written
fresh (a failed run leaves no figure of an earlier one) with the commit and load it was measured at."""

from __future__ import annotations

import datetime
import json
import operator
import os
import subprocess
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TextIO

ROOT = Path(__file__).resolve().parents[2]
Target = tuple[str, float]  # (comparison, value): ("<", 4000) means the figure must be below 4000

COMPARISONS: dict[str, Callable[[Any, Any], bool]] = {
    "<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge,
}  # fmt: skip


def describe(targets: Mapping[str, Target]) -> dict[str, str]:
    """The targets as text for the JSON, e.g. {"loop_cycles_max": "< 4000"}."""
    return {name: f"{op} {value:g}" for name, (op, value) in targets.items()}


def check(figures: Mapping[str, Any], targets: Mapping[str, Target], out: TextIO | None = None) -> int:
    """Print one line per target (met / NOT met / not measured) and return 0 if all are met, else 1."""
    out = out or sys.stdout
    missed = []
    for name, (op, target) in targets.items():
        if op not in COMPARISONS:
            raise ValueError(f"target {name}: unknown comparison {op!r}")
        value = figures.get(name)
        if value is None:
            verdict = "NOT met (not measured)"
        elif COMPARISONS[op](value, target):
            verdict = "met"
        else:
            verdict = "NOT met"
        if verdict != "met":
            missed.append(name)
        shown = "-" if value is None else f"{value:g}" if isinstance(value, float) else str(value)
        print(f"target {name} {op} {target:g}: {shown} {verdict}", file=out)
    if missed:
        print(f"targets missed: {', '.join(missed)}", file=out)
        return 1
    return 0


def clear(path: Path) -> None:
    """Remove an earlier output before measuring: a run that fails half-way must not leave its figures."""
    Path(path).unlink(missing_ok=True)


def _git(*args: str) -> str | None:
    try:
        res = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return res.stdout.strip() if res.returncode == 0 else None


def provenance() -> dict[str, Any]:
    """The commit measured (and whether the working tree differed from it), the date and the load."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "commit": _git("rev-parse", "--short=12", "HEAD"),
        "uncommitted_changes": None if status is None else bool(status),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d"),
        "load_average_1_5_15_at_end": [round(x, 2) for x in os.getloadavg()],
    }


def write_json(path: Path, result: Mapping[str, Any]) -> None:
    """Write the whole result with its ``provenance`` (never merged into an earlier file), via a temporary
    file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({**result, "provenance": provenance()}, indent=2) + "\n")
    tmp.replace(path)
