"""Scenarios that start where the previous one ended (a plan without the return to neutral), on sim:// over
several seeds: the device picks for each magnet the way round that does not run into the other magnet
(fw_laws.cpp travel_dirs), so every Table 2 target is reached from every other one. The same on emu:// in
tests/emulator/test_chained_emu.py."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import pytest
from emass.bench.cli import main

TARGETS = {1: (157.5, 202.5), 2: (247.5, 292.5), 3: (22.5, 337.5), 4: (67.5, 112.5)}
ORDERS = ((1, 2, 3, 4), (4, 3, 2, 1), (2, 4, 1, 3))


def run_chain(port: str, order: tuple[int, ...], data: Path) -> list[dict]:
    plan = data / "chain.toml"
    data.mkdir(parents=True, exist_ok=True)
    steps = "".join(f"\n[[step]]\nscenario = {s}\n" for s in order)
    plan.write_text('version = 1\nname = "chain"\n[defaults]\ntimeout_s = 30.0\non_fail = "continue"\n'
                    + steps)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        main(["plan", str(plan), "--port", port, "--data-dir", str(data), "--no-rrd", "--json"])
    return json.loads(buf.getvalue())["runs"]


def assert_chain_settles(runs: list[dict], order: tuple[int, ...]) -> None:
    assert [(r["status"], r["reason"]) for r in runs] == [("success", r["reason"]) for r in runs]
    for r, sc in zip(runs, order, strict=True):
        for got, want in zip(r["final_angles_deg"], TARGETS[sc], strict=True):
            assert abs((got - want + 180.0) % 360.0 - 180.0) < 1.0, (sc, r["final_angles_deg"])


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("order", ORDERS)
def test_every_target_is_reached_from_the_previous_one(order: tuple[int, ...], seed: int,
                                                       tmp_path: Path) -> None:
    runs = run_chain(f"sim://?clock=virtual&seed={seed}", order, tmp_path)
    assert len(runs) == len(order)
    assert_chain_settles(runs, order)
