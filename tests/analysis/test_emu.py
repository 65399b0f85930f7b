"""Logs of the emulated firmware (emu://: the flashed AVR binary in simavr against the physics plant).

The checked-in log ``tests/data/logs/emu/scenario1_improved_emu.emlog`` comes with what only the emulator
knows (``.truth.json``: every coil pin change and every gate edge the plant put on a pin), recorded by
``tests/data/logs/emu/make_emu_logs.py``. That lets the tests tell the two inputs of a replay apart:

* the model of the device (physics, one-way driver read from HELLO_REPLY): driven by the pin record, the
  replay must reproduce every gate edge the run produced, whatever the run's outcome;
* the log's COIL_STATE timestamps: when they are not the times the outputs changed, no replay can follow
  the run, and the analysis must say so instead of reporting a model error.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from analysis_helpers import ANCHORED_RMS_MS, record_run
from emass.analysis.compare import compare_run
from emass.analysis.resim import ModelParams, Resimulator
from emass.analysis.runlog import RunLog, driver_info, load_runs

EMU_DIR = Path(__file__).resolve().parents[1] / "data" / "logs" / "emu"
EMU_LOG = EMU_DIR / "scenario1_improved_emu.emlog"
ELF = Path(__file__).resolve().parents[2] / "firmware_arduino" / "build" / "emass_fw.elf"


def _device_clock(run: RunLog, plant_edges: np.ndarray) -> np.ndarray:
    """(rate, offset) of AVR time - device time as a line, from the plant's edges and the logged
    GATE_EVENTs paired per gate and direction in order (the firmware's clock runs ~190 ppm off the AVR's)."""
    pairs = []
    for g in range(32):
        for b in (False, True):
            avr = plant_edges[(plant_edges[:, 1] == g) & (plant_edges[:, 2] == b), 0]
            dev = run.gate_t_s[(run.gate_index == g) & (run.gate_blocked == b)]
            n = min(len(avr), len(dev))
            pairs += list(zip(avr[:n], avr[:n] - dev[:n], strict=True))
    p = np.array(pairs)
    fit = np.polyfit(p[:, 0], p[:, 1], 1)
    # the pairing is right only if the line explains every pair to the gate timestamp error (20 us target)
    assert np.abs(np.polyval(fit, p[:, 0]) - p[:, 1]).max() < 1e-4
    return fit


def with_pin_record(run: RunLog, truth: dict) -> RunLog:
    """``run`` with its coil input taken from the emulator's pin record instead of the COIL_STATEs."""
    edges = np.array(truth["plant_edges"], float)
    fit = _device_clock(run, edges)
    current_a = float(run.params.get("I_MAX_A", 10.0))
    state = np.zeros(32)
    times, rows = [], []
    for t_avr, coil, sign in truth["pin_changes"]:
        state[int(coil)] = current_a * sign
        times.append(t_avr - np.polyval(fit, t_avr))
        rows.append(state.copy())
    t = np.array(times)
    last = np.append(np.diff(t) > 0, True)  # changes in the same instant: the state after the last
    return dataclasses.replace(run, coil_t_s=t[last], coil_a=np.array(rows)[last])


@pytest.fixture(scope="module")
def emu_run() -> tuple[RunLog, dict]:
    return load_runs(EMU_LOG)[0], json.loads(EMU_LOG.with_suffix(".truth.json").read_text())


def test_the_driver_is_read_from_the_logged_hello_reply(emu_run: tuple[RunLog, dict]) -> None:
    run, _ = emu_run
    d = run.driver
    assert d.driver == "unidirectional" and "BIDIRECTIONAL" not in d.capabilities
    assert d.board == "ARDUINO_MEGA_2560" and "HELLO_REPLY" in d.source
    assert Resimulator().driver_of(run) == "unidirectional"
    assert run.summary()["driver"]["driver"] == "unidirectional"
    # every COIL_STATE current of a one-way board is >= 0 (a positive current pushes magnet 2)
    assert run.coil_a.min() >= 0.0 and run.coil_a.max() > 0.0


@pytest.mark.parametrize("anchored", [False, True])
def test_replay_of_the_emulated_firmware_matches_every_gate_edge_from_its_pin_record(
    emu_run: tuple[RunLog, dict], anchored: bool
) -> None:
    run, truth = emu_run
    truth_run = with_pin_record(run, truth)
    c = compare_run(truth_run, Resimulator().simulate(truth_run, anchored=anchored)).as_dict()
    g = c["gates"]
    assert g["measured"] > 100
    assert g["matched"] == g["measured"] and g["missing"] == 0 and g["extra"] == 0, g
    # +-50 us gate jitter, the co-simulation's 100 us step and the device clock fitted from the edges
    assert g["time_error"]["rms_ms"] < 1.0 and g["time_error"]["max_abs_ms"] < 2.5
    assert not any("follows only" in n for n in c["notes"])


def test_a_log_whose_coil_states_are_not_the_input_is_flagged(emu_run: tuple[RunLog, dict]) -> None:
    """The replay from the logged COIL_STATEs: either it follows the run, or the metrics say why not."""
    run, truth = emu_run
    c = compare_run(run, Resimulator().simulate(run)).as_dict()
    g = c["gates"]
    flagged = any("COIL_STATE" in n and ("follows only" in n or "re-anchored" in n or "need not be" in n)
                  for n in c["notes"])
    if g["matched"] < 0.9 * g["measured"]:
        assert flagged, (g["matched"], g["measured"], c["notes"])
    lag = coil_state_lag(run, truth)
    if lag["unreported_states"] or lag["lag_ms_max"] > 1.0:
        # this log's firmware stamped COIL_STATE when the frame was built and withdrew states replaced before
        # they went out (tests/data/logs/emu/MANIFEST.json): then the replay cannot follow
        assert flagged


def coil_state_lag(run: RunLog, truth: dict) -> dict[str, float | int]:
    """How the logged COIL_STATEs relate to the pin record: states never reported, and the delay from an
    output change to the first COIL_STATE showing it (device clock)."""
    pins = with_pin_record(run, truth)
    on_pins = pins.coil_a != 0
    on_log = run.coil_a != 0
    lags, unreported = [], 0
    for k in range(len(pins.coil_t_s)):
        t0 = pins.coil_t_s[k]
        t1 = pins.coil_t_s[k + 1] if k + 1 < len(pins.coil_t_s) else math.inf
        same = np.nonzero(np.all(on_log == on_pins[k], axis=1) & (run.coil_t_s >= t0 - 1e-4))[0]
        if len(same) == 0 or run.coil_t_s[same[0]] >= t1:
            unreported += 1
        else:
            lags.append(run.coil_t_s[same[0]] - t0)
    return {"states": len(pins.coil_t_s), "unreported_states": unreported,
            "lag_ms_max": float(np.max(lags) * 1e3) if lags else 0.0}


def test_driver_info_takes_hello_reply_over_the_port_url() -> None:
    hb = {"board": "SIMULATED", "capabilities": ["IMU", "BIDIRECTIONAL", "SIMULATED"]}
    assert driver_info({"device": hb, "port": "sim://?clock=virtual"}).driver == "bidirectional"
    one_way = {"board": "ARDUINO_MEGA_2560", "capabilities": ["IMU"]}
    d = driver_info({"device": one_way, "port": "sim://?bidirectional=1"})
    assert d.driver == "unidirectional" and any("HELLO_REPLY is used" in n for n in d.notes)
    # no HELLO_REPLY recorded: the port URL's option, else unknown (the model config decides)
    assert driver_info({"port": "sim://?clock=virtual&bidirectional=0"}).driver == "unidirectional"
    d = driver_info({"port": "/dev/ttyACM0"})
    assert d.driver is None and "model config" in d.source


def test_the_driver_reaches_the_kernel() -> None:
    """A negative current (only an H-bridge can carry it) moves magnet 1 on a bidirectional driver and
    nothing on a one-way one, where the kernel clips it to 0."""
    resim = Resimulator()
    coil_a = np.zeros((1, 32))
    coil_a[0, 9] = -10.0  # coil 9 (at 101.25 deg) repels magnet 1 at 90 deg with a negative current
    moved = {}
    for driver in ("bidirectional", "unidirectional"):
        _, s, _ = resim.integrate(np.array([0.0]), coil_a, 0.0, 0.2, (90.0, 270.0), ModelParams(), driver)
        moved[driver] = abs(math.degrees(s[-1, 0] / 0.2) - 90.0)
    assert moved["bidirectional"] > 1.0 and moved["unidirectional"] == 0.0


def test_a_one_way_simulated_driver_replays(tmp_path: Path) -> None:
    """sim://...&bidirectional=0: the simulated driver without BIDIRECTIONAL (one-way switches, also the
    default now), replayed as a one-way driver from its HELLO_REPLY, every edge within the replay's spread
    (analysis_helpers: the firmware in a co-simulation is not replayed to the microsecond)."""
    rec = record_run(tmp_path, "3", "improved", 7, url_extra="&bidirectional=0")
    run = load_runs(rec["log"])[0]
    assert run.driver.driver == "unidirectional" and "HELLO_REPLY" in run.driver.source
    g = compare_run(run, Resimulator().simulate(run)).as_dict()["gates"]
    assert g["measured"] > 20 and g["matched"] == g["measured"] and g["extra"] == 0
    assert g["time_error"]["rms_ms"] < ANCHORED_RMS_MS


@pytest.mark.slow
@pytest.mark.skipif(not ELF.is_file(), reason="firmware not built (make firmware)")
def test_a_fresh_emulator_run_replays(tmp_path: Path) -> None:
    """Record a run from the current firmware build (~25 s wall): the model must reproduce every gate edge
    from the pin record; from the log alone it can only once the firmware's COIL_STATE is the input."""
    sys.path.insert(0, str(EMU_DIR))
    from make_emu_logs import record

    record("fresh.emlog", "1", "improved", ELF, 8.0, out_dir=tmp_path)
    run = load_runs(tmp_path / "fresh.emlog")[0]
    truth = json.loads((tmp_path / "fresh.truth.json").read_text())
    truth_run = with_pin_record(run, truth)
    g = compare_run(truth_run, Resimulator().simulate(truth_run)).as_dict()["gates"]
    assert g["matched"] == g["measured"] >= 10, g  # a settling run of scenario 1 crosses ~14 gate edges
    g = compare_run(run, Resimulator().simulate(run)).as_dict()["gates"]
    if g["matched"] < 0.95 * g["measured"]:
        pytest.xfail(f"COIL_STATE is not the coils' input yet ({coil_state_lag(run, truth)}): "
                     f"{g['matched']} of {g['measured']} edges")


def test_fit_and_analyze_on_the_emulated_firmware(emu_run: tuple[RunLog, dict], tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """Driven by the pin record, the fit finds the emulator plant's force scale (default.toml: 1.0) and
    writes a one-way driver into the config; `emass analyze` on the log names the doubt on its console."""
    from emass.analysis.fit import fit_runs, write_config_toml
    from emass.bench.cli import main
    from emass.sim_backend.physics.config import load_config

    run, truth = emu_run
    result = fit_runs([with_pin_record(run, truth)], ("force_scale",), jackknife=False)
    assert result.values["force_scale"] == pytest.approx(1.0, rel=0.02)
    assert result.fit_runs[0].matched == len(run.gate_t_s) and result.fit_runs[0].extra == 0
    cfg = load_config(write_config_toml(result, tmp_path / "fitted.toml", ["emu"]))
    assert cfg.drive.driver == "unidirectional"
    assert main(["analyze", str(EMU_LOG), "--out", str(tmp_path / "a"), "--no-rrd"]) == 0
    out = capsys.readouterr().out
    metrics = json.loads((tmp_path / "a" / "metrics.json").read_text())["runs"][0]
    assert metrics["run"]["driver"]["driver"] == "unidirectional"
    flagged = metrics["gates"]["matched"] < 0.9 * metrics["gates"]["measured"]
    assert ("note: run 1" in out and "follows only" in out) == flagged


def test_fit_on_a_log_the_replay_cannot_follow_warns(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from emass.bench.cli import main

    out = tmp_path / "f.toml"
    assert main(["fit", str(EMU_LOG), "--params", "force_scale", "--out", str(out), "--no-jackknife"]) == 0
    text = capsys.readouterr().out
    report = json.loads(out.with_suffix(".fit.json").read_text())
    m = report["fit_runs"][0]
    follows = m["matched"] >= 0.9 * (m["matched"] + m["missing"]) and (m["gate_rms_ms"] or 0.0) <= 2.0
    assert ("warning: run" in text and "do not use these estimates" in text) == (not follows), text
    assert 'driver = "unidirectional"' in out.read_text()
