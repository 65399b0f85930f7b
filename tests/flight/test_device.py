"""The flight model with the magnets' angles from a coil driver (flight/device.py): the simulated board on
sim:// in lockstep (make test), the AVR firmware in simavr on emu:// (make test-slow)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rotorpy")

from emass.bench.cli import main  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def _fly(port: str, tmp_path: Path, capsys: pytest.CaptureFixture[str], duration: float) -> dict:
    rc = main(["flight", "sim", "--motor", "I", "--fail-at", "0.2", "--duration", str(duration),
               "--max-thrust-n", "12", "--port", port, "--data-dir", str(tmp_path), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc in (0, 1)
    return out


def test_the_coil_driver_on_sim_moves_the_cog_in_lockstep(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = _fly("sim://?clock=virtual&seed=1", tmp_path, capsys, 1.6)
    assert out["device_run_id"]
    # motor I off: the device's magnets end around 157.5 / 202.5 deg, the CoG ~5.7 mm towards motor III
    assert out["final_cog_mm"][0] == pytest.approx(0.0, abs=0.3)
    assert out["final_cog_mm"][1] == pytest.approx(-5.73, abs=0.3)
    assert list(tmp_path.rglob("*.emlog")), "the coil driver's run log"


@pytest.mark.slow
@pytest.mark.emulator
def test_the_firmware_in_the_emulator_moves_the_cog(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    elf = REPO / "firmware_arduino" / "build" / "emass_fw.elf"
    if not elf.exists():
        pytest.skip("firmware not built (make firmware)")
    out = _fly("emu://?clock=virtual&seed=1", tmp_path, capsys, 1.6)
    assert out["device_run_id"]
    assert float(np.hypot(*out["final_cog_mm"])) == pytest.approx(5.73, abs=0.5)


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.slow
@pytest.mark.parametrize("port", [
    "sim://",
    "emu://",  # the bridge runs a simulated coil driver on the wall clock (mavlink_cli.coil_driver_url)
])
def test_the_closed_loop_over_mavlink(port: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The flight model as the autopilot sends MAV_CMD_INJECT_FAILURE to `emass mavlink`; the bridge runs the
    motor's scenario on the coil driver behind --port and its EMASS_A1/A2 telemetry moves the flight's CoG."""
    import subprocess
    import sys

    if port.startswith("emu") and not (REPO / "firmware_arduino" / "build" / "emass_fw.elf").exists():
        pytest.skip("firmware not built (make firmware)")
    udp = _free_udp_port()
    bridge = subprocess.Popen(
        [sys.executable, "-m", "emass", "mavlink", "--mav", f"udpin:127.0.0.1:{udp}", "--port", port,
         "--enable-injection", "--telemetry-rate", "50", "--duration", "60", "--data-dir", str(tmp_path),
         "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert bridge.stdout is not None
        first = json.loads(bridge.stdout.readline())
        assert first["event"] == "ready", first
        rc = main(["flight", "sim", "--motor", "II", "--fail-at", "0.5", "--duration", "3.0",
                   "--max-thrust-n", "12", "--mav", f"udpout:127.0.0.1:{udp}", "--json"])
        out = json.loads(capsys.readouterr().out)
    finally:
        bridge.terminate()
        bridge.wait(timeout=30)
    assert rc in (0, 1)
    assert out["inject_failure_ack"] == 0  # MAV_RESULT_ACCEPTED
    assert out["telemetry_values"] > 20
    # motor II off: the bridge's quad-X map sends autopilot motor 4; the CoG ends ~5.7 mm towards motor IV
    assert out["final_cog_mm"][0] == pytest.approx(-5.73, abs=0.4)
    assert out["final_cog_mm"][1] == pytest.approx(0.0, abs=0.4)
