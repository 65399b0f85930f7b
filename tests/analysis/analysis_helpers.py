"""Helpers of the analysis tests: record runs with `emass run` against the simulated coil driver.

The runs are real: the bench application (emass.bench) talks the protocol to the simulated driver
(sim://, lockstep virtual clock), which runs the physics plant with the config given in the URL and closes
its loop on gate estimates; the analysis only ever sees the log.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from emass.bench.cli import main

# Known perturbed parameters of the self-check, plus perturbed pendulum parameters
TRUTH = {
    "mechanics": {"friction_coefficient": 0.08, "damping_n_s_per_m": 0.2, "force_scale": 0.8},
    "sensors": {"gate_latency_s": 0.002, "pivot_to_cog_m": 0.2, "tilt_damping_ratio": 0.08},
}
TRUTH_PARAMS = {"mu": 0.08, "b": 0.2, "force_scale": 0.8, "gate_latency_s": 0.002, "pivot_to_cog_m": 0.2,
                "tilt_damping_ratio": 0.08}


# How close a replay of a sim:// run comes (test_resim.py says why): the simulated driver is the firmware in
# a co-simulation whose plant steps on another partition of the time line than the replay, which the open
# loop amplifies under the improved law's 1 ms switching; re-anchored at every measured edge, what is left is
# the gates' jitter, the firmware's 20 us gate sampling and one passage of that spread, which is large for
# the slow passages of a magnet reversing in a beam (a small position error is a long time there).
OPEN_LOOP_RMS_MS = 2.0
ANCHORED_RMS_MS = 1.0
SIM_GATE_STAMP_S = 25e-6
"""What a fitted gate latency can be off by on sim:// runs: the simulated board, like the Mega, stamps a gate
edge at the middle of the 20 us sampling period that saw it (+-10 us), and the co-simulation steps the plant
on another partition of the time line than the replay (the fits here came within 18 us)."""
SIM_SYSTEMATIC_REL = 0.005
"""The systematic part (gate stamps, plant partition) a fit of sim:// runs carries beyond its intervals."""


def write_config(path: Path, sections: dict[str, dict[str, float]]) -> Path:
    lines = ["version = 1"]
    for name, values in sections.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {v!r}" for k, v in values.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def record_run(data_dir: Path, scenario: str, law: str, seed: int, config: Path | None = None,
               capsys: pytest.CaptureFixture[str] | None = None, url_extra: str = "") -> dict:
    """`emass run SCENARIO --law LAW` against sim:// (in-process); returns its JSON result."""
    url = f"sim://?clock=virtual&seed={seed}" + (f"&config={config}" if config else "") + url_extra
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["run", scenario, "--law", law, "--port", url, "--data-dir", str(data_dir), "--no-rrd",
                   "--json"])
    out = json.loads(buf.getvalue())
    assert rc in (0, 1), out
    return out


