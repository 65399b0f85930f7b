"""The demo (``make demo``): all four scenarios through the protocol, exit status and JSON rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from emass.sim_backend import demo


def test_demo_reaches_all_four_targets(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo.json"
    assert demo.main(["--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "all four scenarios reached their targets" in text
    rows = json.loads(out.read_text())
    assert [r["scenario"] for r in rows] == [1, 2, 3, 4]
    for r in rows:
        assert r["reached"] and r["result"] == "OK" and r["error"] is None
        assert 0.0 < r["settle_s"] < 1.0
        # the CoG moves towards the motor opposite the failed one (I at 0 deg ... IV at 270 deg)
        opposite = ((r["scenario"] - 1) * 90 + 180) % 360
        assert abs((r["cog_direction_deg"] - opposite + 180) % 360 - 180) < 5


def test_demo_exit_status_is_not_zero_when_a_target_is_missed(capsys: pytest.CaptureFixture[str]) -> None:
    # eq. 13 takes 1.6 s for motor I (paper: about 1.5 s): not within 0.5 s
    assert demo.main(["--law", "eq13", "--timeout", "0.5"]) == 1
    out = capsys.readouterr().out
    assert "NOT all scenarios reached their targets" in out and "no end of the scenario within 0.5 s" in out
