"""The estimator's motion-model tables (firmware_arduino/core/fw_force_tables.h) match the physics model."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

from emass.sim_backend.physics.config import load_config

sys.path.insert(0, str(Path(__file__).parent))
from motion_oracle import PhysicsMotionModel  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
GEN = ROOT / "firmware_arduino" / "core" / "gen_force_tables.py"
HEADER = ROOT / "firmware_arduino" / "core" / "fw_force_tables.h"


def test_header_is_what_the_generator_makes_from_the_physics() -> None:
    run = subprocess.run([sys.executable, str(GEN), "--check"], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def _table(name: str) -> list[int]:
    text = HEADER.read_text()
    body = re.search(name + r"\[[^\]]*\] EMASS_FT_PROGMEM = \{(.*?)\};", text, re.S)
    assert body, f"{name} not found in {HEADER.name}"
    return [int(x) for x in body.group(1).replace("\n", " ").split(",") if x.strip()]


def test_coil_table_is_the_estimator_models_force_in_firmware_units() -> None:
    # the floating-point oracle of the motion model (motion_oracle.py) at 1 A on a
    # +1 magnet, against the firmware's table: 16 x (mdeg/s per 1 ms step) per ampere
    cfg = load_config()
    model = PhysicsMotionModel(cfg)
    table = _table("kCoilAccel")
    currents = [0.0] * 32
    currents[8] = 1.0  # coil 8 at 90 deg
    for k in (3, 20, 28, 60, 120):
        dz_deg = ((k << 11) + 1024) * 1e-4
        f_n = model.coil_force_n(90.0 + dz_deg, 1, currents)  # negative: towards the coil centre
        per_step = -f_n / cfg.masses.magnet_mass_kg * math.degrees(1.0 / cfg.geometry.radius_m)
        assert abs(table[k] / 16.0 - per_step) <= 0.01 * abs(per_step) + 1.0, k
