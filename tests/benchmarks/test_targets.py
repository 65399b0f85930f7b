"""The benchmarks' target check (_targets.py) and fresh output: a missed or unmeasured target gives a non-zero
exit status and names the figure; a failed measurement leaves no figure of an earlier run."""

from __future__ import annotations

import io
import json
import subprocess
from pathlib import Path

import _targets
import bench_firmware
import bench_protocol
import firmware_cycles
import pytest

TARGETS = {"loop_cycles_max": ("<", 4000), "ingest_frames_per_s": (">=", 50_000)}


def _check(figures: dict) -> tuple[int, str]:
    out = io.StringIO()
    return _targets.check(figures, TARGETS, out), out.getvalue()


def test_all_targets_met_exit_0() -> None:
    rc, text = _check({"loop_cycles_max": 3999, "ingest_frames_per_s": 50_000})
    assert rc == 0
    assert "target loop_cycles_max < 4000: 3999 met" in text
    assert "NOT met" not in text


def test_a_missed_target_exits_non_zero_and_says_which() -> None:
    rc, text = _check({"loop_cycles_max": 4000, "ingest_frames_per_s": 133_440})
    assert rc == 1
    assert "target loop_cycles_max < 4000: 4000 NOT met" in text
    assert "ingest_frames_per_s >= 50000: 133440 met" in text
    assert text.splitlines()[-1] == "targets missed: loop_cycles_max"


@pytest.mark.parametrize("figures", [{"ingest_frames_per_s": 60_000},
                                     {"loop_cycles_max": None, "ingest_frames_per_s": 60_000}])
def test_an_unmeasured_figure_is_not_met(figures: dict) -> None:
    rc, text = _check(figures)
    assert rc == 1
    assert "loop_cycles_max < 4000: - NOT met (not measured)" in text


def test_nan_is_not_met() -> None:
    assert _check({"loop_cycles_max": float("nan"), "ingest_frames_per_s": 60_000})[0] == 1


def test_unknown_comparison_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown comparison"):
        _targets.check({"x": 1}, {"x": ("==", 1)}, io.StringIO())


def test_targets_are_described_for_the_json() -> None:
    assert _targets.describe(TARGETS) == {"loop_cycles_max": "< 4000", "ingest_frames_per_s": ">= 50000"}


def test_a_benchmark_missing_its_target_exits_non_zero(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "protocol.json"
    monkeypatch.setattr(bench_protocol, "TARGETS", {"decode_frames_per_s": (">=", 1e12)})
    rc = bench_protocol.main(["--out", str(out), "--frames", "3000", "--repeats", "1"])
    assert rc == 1
    assert "targets missed: decode_frames_per_s" in capsys.readouterr().out
    assert json.loads(out.read_text())["targets"] == {"decode_frames_per_s": ">= 1e+12"}


def _firmware_without_tools(monkeypatch: pytest.MonkeyPatch) -> None:
    """bench_firmware with its build and size tools replaced (what is checked here is its output)."""
    monkeypatch.setattr(bench_firmware, "build", lambda: None)
    monkeypatch.setattr(bench_firmware, "sizes", lambda elf: {"flash_pct": 15.1, "ram_pct": 36.9})
    monkeypatch.setattr(bench_firmware, "gate_isr_cycles", lambda elf: 49)


def test_a_failed_emulator_measurement_writes_null_figures_not_old_ones(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "firmware.json"
    out.write_text(json.dumps({"loop_cycles_max": 3774, "figure_of_another_run": 1}))
    _firmware_without_tools(monkeypatch)

    def broken(elf: Path) -> dict:
        raise RuntimeError("emulator gone")

    monkeypatch.setattr(firmware_cycles, "measure", broken)
    rc = bench_firmware.main(["--out", str(out)])
    written = json.loads(out.read_text())
    assert rc == 1
    assert "figure_of_another_run" not in written
    assert all(written[k] is None for k in bench_firmware.EMULATOR_FIGURES)
    assert "emulator gone" in written["emulator_note"]
    assert "loop_cycles_max < 4000: - NOT met (not measured)" in capsys.readouterr().out


def test_a_benchmark_that_fails_half_way_leaves_no_output(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "firmware.json"
    out.write_text(json.dumps({"loop_cycles_max": 3774}))

    def failing_build() -> None:
        raise subprocess.CalledProcessError(2, ["make", "-C", "firmware_arduino", "all"])

    monkeypatch.setattr(bench_firmware, "build", failing_build)
    with pytest.raises(subprocess.CalledProcessError):
        bench_firmware.main(["--out", str(out)])
    assert not out.exists()


def test_bench_firmware_shares_the_emulator_targets() -> None:
    assert bench_firmware.TARGETS["loop_cycles_max"] is firmware_cycles.TARGETS["loop_cycles_max"]


def test_the_output_says_which_commit_and_load_it_was_measured_at(tmp_path: Path) -> None:
    out = tmp_path / "x.json"
    _targets.write_json(out, {"loop_cycles_max": 3999})
    written = json.loads(out.read_text())
    head = subprocess.run(["git", "-C", str(_targets.ROOT), "rev-parse", "--short=12", "HEAD"],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    assert written["loop_cycles_max"] == 3999
    assert written["provenance"]["commit"] == head
    assert isinstance(written["provenance"]["uncommitted_changes"], bool)
    assert len(written["provenance"]["load_average_1_5_15_at_end"]) == 3
    assert not list(tmp_path.glob("*.tmp"))
