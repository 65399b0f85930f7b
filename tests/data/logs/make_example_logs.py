#!/usr/bin/env python3
"""Regenerate the shared example run logs (python-can style shared data) and their MANIFEST.json.

    .venv/bin/python tests/data/logs/make_example_logs.py

Each log is a real session against the simulated coil driver in lockstep (``sim://?clock=virtual``,
seeded), so the files are reproducible up to wall-clock timestamps and run ids. ``MANIFEST.json`` records
what a reader must find in each file (record kinds, runs and their outcome, table sizes);
``tests/bench/test_example_logs.py`` checks every later emass against it, which is how "a newer emass reads
older logs" is tested. Do not regenerate the files of an older format version: add new ones next to them.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

# (file, port, [(scenario, law)], params): small on purpose (stream rates lowered)
EXAMPLES = [
    (
        "scenario1_neutral_v1.emlog",
        "sim://?clock=virtual&seed=1",
        [(1, 2), (5, 2)],
        {"TILT_RATE_HZ": 20, "COIL_STATE_RATE_HZ": 5, "MAGNET_STATE_RATE_HZ": 10},
    ),
    (
        "scenario3_lossy_link_v1.emlog",
        "sim://?clock=virtual&seed=2&loss=0.002&flip=0.002",
        [(3, 2)],
        {"TILT_RATE_HZ": 20, "COIL_STATE_RATE_HZ": 5, "MAGNET_STATE_RATE_HZ": 10},
    ),
]


def summarise(path: Path) -> dict:
    from emass.bench.log import verify
    from emass.bench.tables import read_tables

    rep = verify(path)
    tables = read_tables(path)
    results = tables["scenario_results"]
    return {
        "format_version": rep.format_version,
        "records": rep.records,
        "kinds": rep.kinds,
        "runs": [
            {
                "status": r["status"],
                "result": r["result"],
                "final_angle1_deg": r["final_angle1_deg"],
                "final_angle2_deg": r["final_angle2_deg"],
            }
            for _, r in results.iterrows()
        ],
        "table_rows": {name: len(df) for name, df in tables.items()},
    }


def main() -> int:
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    from emass.bench.session import Session, SessionConfig

    manifest: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, port, runs, params in EXAMPLES:
            out = HERE / name
            out.unlink(missing_ok=True)
            cfg = SessionConfig(
                port=port,
                data_dir=tmp,
                log_path=out,
                save_rrd=False,
                params=params,
                operator_note="example log (tests/data/logs/make_example_logs.py)",
                install_signal_handlers=False,
            )
            with Session(cfg) as s:
                for scenario, law in runs:
                    r = s.wait_for_run(s.start_scenario(scenario, law), 30.0)
                    print(f"{name}: scenario {scenario}: {r.status} ({r.reason})")
            manifest[name] = summarise(out)
            print(f"{name}: {out.stat().st_size} bytes, {manifest[name]['records']} records")
    (HERE / "MANIFEST.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
