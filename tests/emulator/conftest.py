"""Fixtures of the emulator tests: the emulator binary and the AVR test program, built once per session."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
FIXTURES = Path(__file__).parent / "fixtures"
EMULATOR_DIR = REPO / "firmware_arduino" / "emulator"
# the firmware build; EMASS_FW_ELF points at another build (e.g. of a committed revision)
FIRMWARE_ELF = Path(os.environ.get("EMASS_FW_ELF", REPO / "firmware_arduino" / "build" / "emass_fw.elf"))
# the firmware's pin map; EMASS_FW_PINMAP points at another copy (for trying a firmware branch)
FIRMWARE_PINMAP = Path(os.environ.get("EMASS_FW_PINMAP", REPO / "firmware_arduino" / "docs" / "pinmap.json"))


@pytest.fixture(scope="session")
def emulator_built() -> Path:
    """Build firmware_arduino/emulator (a no-op when up to date) and return the binary."""
    if shutil.which("avr-gcc") is None or not Path("/usr/include/simavr/sim_avr.h").exists():
        pytest.fail("gcc-avr and libsimavr-dev are required (make apt installs them)")
    subprocess.run(["make", "-s", "-C", str(EMULATOR_DIR)], check=True)
    return EMULATOR_DIR / "build" / "emass_emu"


@pytest.fixture(scope="session")
def echo_elf(emulator_built: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The test program tests/emulator/fixtures/echo_mirror.c compiled for the ATmega2560."""
    out = tmp_path_factory.mktemp("avr") / "echo_mirror.elf"
    subprocess.run(
        ["avr-gcc", "-mmcu=atmega2560", "-DF_CPU=16000000UL", "-Os", "-Wall", "-Werror",
         "-o", str(out), str(FIXTURES / "echo_mirror.c")],
        check=True,
    )  # fmt: skip
    return out


@pytest.fixture(scope="session")
def echo_pinmap() -> Path:
    return FIXTURES / "echo_mirror_pinmap.json"


@pytest.fixture(scope="session")
def firmware_elf(emulator_built: Path) -> Path:
    """The real firmware build; the tests that need it are skipped (with the reason) until it exists."""
    buildable = "EMASS_FW_ELF" not in os.environ and (REPO / "firmware_arduino" / "Makefile").exists()
    if buildable and not FIRMWARE_ELF.exists():
        subprocess.run(["make", "-s", "-C", str(REPO / "firmware_arduino"), "all"], check=False)
    if not FIRMWARE_ELF.exists():
        pytest.skip(f"firmware not built: {FIRMWARE_ELF} missing")
    return FIRMWARE_ELF


@pytest.fixture(scope="session")
def firmware_pinmap(firmware_elf: Path) -> Path:
    if not FIRMWARE_PINMAP.exists():
        pytest.skip(f"firmware pin map {FIRMWARE_PINMAP} missing")
    return FIRMWARE_PINMAP


@pytest.fixture(scope="session")
def firmware(firmware_elf: Path, firmware_pinmap: Path) -> tuple[Path, Path]:
    """(ELF, pin map) of the real firmware."""
    return firmware_elf, firmware_pinmap
