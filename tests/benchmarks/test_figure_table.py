"""The README figure table generated from benchmark outputs (figure_table.py): values and targets from the
JSONs, unmeasured and missed figures shown as such, --check red when the file differs."""

from __future__ import annotations

import json
from pathlib import Path

import _targets
import figure_table
import pytest

FIRMWARE_TARGETS = {"flash_pct": ("<=", 50.0), "ram_pct": ("<=", 50.0), "loop_cycles_max": ("<", 4000),
                    "gate_timestamp_error_us_max": ("<=", 20.0), "gate_to_event_us_max": ("<=", 3000.0)}
README = "# x\n\nbefore\n\n<!-- figures:begin -->\nold table\n<!-- figures:end -->\n\nafter\n"


def _firmware(bench_dir: Path, **changes: object) -> None:
    figures = {"flash_bytes": 38264, "flash_pct": 15.07, "ram_bytes": 3014, "ram_pct": 36.79,
               "loop_cycles_max": 3881, "loop_cycles_mean": 1376.8, "gate_timestamp_error_us_max": 11.81,
               "gate_to_event_us_max": 2559.0, "targets": _targets.describe(FIRMWARE_TARGETS)}
    figures.update(changes)
    _targets.write_json(bench_dir / "firmware.json", figures)


def _row(table: str, label: str) -> list[str]:
    (line,) = [ln for ln in table.splitlines() if ln.startswith(f"| {label} |")]
    return [cell.strip() for cell in line.strip("|").split("|")]


def test_values_and_targets_come_from_the_json(tmp_path: Path) -> None:
    _firmware(tmp_path)
    table = figure_table.table(figure_table.load(tmp_path))
    assert _row(table, "firmware main loop, worst / mean (emulated cycles), eq. 13")[1:] == [
        "3,881 / 1,377 cycles", "< 4,000 cycles", "`make bench-firmware`"]
    assert _row(table, "gate timestamp error / gate edge to GATE_EVENT")[1:3] == [
        "11.8 us / 2.56 ms", "<= 20 us / <= 3 ms"]
    assert _row(table, "bench ingest with live view")[1:3] == ["not measured", "?"]
    assert "Measured at commit " in table.splitlines()[-1]
    assert table == figure_table.table(figure_table.load(tmp_path))  # the same JSONs, the same table


def test_a_missed_target_and_an_unmeasured_figure_show(tmp_path: Path) -> None:
    _firmware(tmp_path, loop_cycles_max=5031, gate_to_event_us_max=None)
    table = figure_table.table(figure_table.load(tmp_path))
    assert _row(table, "firmware main loop, worst / mean (emulated cycles), eq. 13")[1] == (
        "5,031 / 1,377 cycles (target NOT met)")
    assert _row(table, "gate timestamp error / gate edge to GATE_EVENT")[1] == "not measured"


def test_write_then_check_and_check_fails_when_a_figure_changes(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(README)
    bench = tmp_path / "bench"
    _firmware(bench)
    args = ["--bench-dir", str(bench), "--file", str(readme)]
    assert figure_table.main([*args, "--check"]) == 1
    assert figure_table.main([*args, "--write"]) == 0
    text = readme.read_text()
    assert text.startswith("# x\n\nbefore\n\n<!-- figures:begin -->\n| figure | value |")
    assert text.endswith("<!-- figures:end -->\n\nafter\n")
    assert figure_table.main([*args, "--check"]) == 0
    data = json.loads((bench / "firmware.json").read_text())
    data["loop_cycles_max"] = 3900
    (bench / "firmware.json").write_text(json.dumps(data))
    capsys.readouterr()
    assert figure_table.main([*args, "--check"]) == 1
    diff = capsys.readouterr().out
    assert "+| firmware main loop, worst / mean (emulated cycles), eq. 13 | 3,900 / 1,377 cycles" in diff


def test_a_file_without_the_markers_is_refused(tmp_path: Path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text("# no table here\n")
    with pytest.raises(SystemExit, match="figures:begin"):
        figure_table.main(["--bench-dir", str(tmp_path), "--file", str(readme), "--check"])


def test_the_readme_table_is_what_the_kept_figures_give() -> None:
    """README.md's table regenerates identically from docs/figures/*.json (make figures writes both)."""
    assert figure_table.main(["--check"]) == 0
