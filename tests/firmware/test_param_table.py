"""The firmware's parameter table (firmware_arduino/core/fw_param_table.h) is what its generator makes from
the host's declaration of the parameters (emass.protocol.messages.PARAM_SPECS)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from emass.protocol.messages import PARAM_SPECS
from emass.sim_backend.sitl import Firmware

GEN = Path(__file__).resolve().parents[2] / "firmware_arduino" / "core" / "gen_param_table.py"


def test_header_is_what_the_generator_makes_from_the_declaration() -> None:
    run = subprocess.run([sys.executable, str(GEN), "--check"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_the_firmware_starts_with_the_declared_defaults() -> None:
    fw = Firmware(capabilities=0, board=2, build_hash=bytes(8), reset_cause=0, gate_levels=0, start_us=0,
                  pass_us=20, baud=(0, 0), imu_present=False, force_ideal=False)
    for p, spec in PARAM_SPECS.items():
        assert abs(fw.param(int(p)) - spec.default) <= 1e-6 * max(1.0, abs(spec.default)), spec.name
