"""``emass flash``: the avrdude command for the Mega 2560's stk500v2 bootloader, and its clear errors."""

from __future__ import annotations

import os
import pty
import shutil
import subprocess
from pathlib import Path

import pytest
from emass.bench import flash
from emass.bench.cli import main

FW_BUILD = Path(__file__).resolve().parents[2] / "firmware_arduino" / "build"


def _record(addr: int, rtype: int, data: bytes) -> str:
    raw = bytes([len(data), (addr >> 8) & 0xFF, addr & 0xFF, rtype]) + data
    return ":" + (raw + bytes([(-sum(raw)) & 0xFF])).hex().upper()


def write_hex(path: Path, data: bytes = bytes(range(32)), base: int = 0) -> Path:
    lines = []
    if base:
        lines.append(_record(0, 0x04, bytes([(base >> 24) & 0xFF, (base >> 16) & 0xFF])))
    for off in range(0, len(data), 16):
        lines.append(_record(off, 0x00, data[off:off + 16]))
    lines.append(_record(0, 0x01, b""))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_dry_run_prints_the_bootloader_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    hexfile = write_hex(tmp_path / "fw.hex")
    rc = main(["flash", "--port", "/dev/ttyACM7", "--hex", str(hexfile), "--dry-run"])
    assert rc == 0
    out = capsys.readouterr().out.strip()
    avrdude = shutil.which("avrdude")
    assert out == (f"{avrdude} -p atmega2560 -c wiring -P /dev/ttyACM7 -b 115200 -D "
                   f"-U flash:w:{hexfile.resolve()}:i")


def test_no_verify_and_baud_are_passed_on(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    hexfile = write_hex(tmp_path / "fw.hex")
    assert main(["flash", "--port", "/dev/x", "--hex", str(hexfile), "--dry-run", "--no-verify",
                 "--baud", "57600"]) == 0
    out = capsys.readouterr().out
    assert " -b 57600 " in out and " -V " in out


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p / "missing.hex", "firmware file not found"),
        (lambda p: (p / "bad.hex").write_text(":0400000001020304F0\n:00000001FF\n") and p / "bad.hex",
         "checksum mismatch"),
        (lambda p: (p / "trunc.hex").write_text(":0400000001020304F2\n") and p / "trunc.hex",
         "no end-of-file record"),
        (lambda p: (p / "elf.hex").write_bytes(b"\x7fELF\x01\x01") and p / "elf.hex",
         "is this the .hex file"),
        (lambda p: write_hex(p / "big.hex", base=0x40000), "beyond the 253952 bytes"),
    ],
)
def test_bad_firmware_files_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str], make,
                                     message: str) -> None:
    path = make(tmp_path)
    rc = main(["flash", "--port", "/dev/ttyACM0", "--hex", str(path), "--dry-run"])
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err and str(path) in err


def test_missing_avrdude_says_how_to_install_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    hexfile = write_hex(tmp_path / "fw.hex")
    rc = main(["flash", "--port", "/dev/ttyACM0", "--hex", str(hexfile), "--avrdude", str(tmp_path / "nope")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "avrdude not found" in err and "apt-get install avrdude" in err


def test_missing_port_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    hexfile = write_hex(tmp_path / "fw.hex")
    rc = main(["flash", "--port", "/dev/ttyEMASS-not-there", "--hex", str(hexfile)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "serial port /dev/ttyEMASS-not-there does not exist" in err


def test_image_size_of_the_built_firmware_matches_avr_size() -> None:
    hexfile, elf = FW_BUILD / "emass_fw.hex", FW_BUILD / "emass_fw.elf"
    if not (hexfile.exists() and elf.exists()):
        pytest.skip("firmware not built (make firmware)")
    sections = dict(
        (parts[0], int(parts[1]))
        for parts in (line.split() for line in subprocess.run(
            ["avr-size", "-A", str(elf)], capture_output=True, text=True, check=True).stdout.splitlines())
        if len(parts) >= 2 and parts[1].isdigit()
    )
    assert flash.hex_image_size(hexfile) == sections[".text"] + sections[".data"]


@pytest.mark.slow
def test_a_port_without_a_bootloader_fails_with_avrdudes_status(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    # real avrdude on a real pty that never answers: it gives up after its sync retries (~30 s)
    hexfile = write_hex(tmp_path / "fw.hex")
    master, slave = pty.openpty()
    try:
        rc = main(["flash", "--port", os.ttyname(slave), "--hex", str(hexfile)])
    finally:
        os.close(master)
        os.close(slave)
    assert rc == 2
    assert "avrdude failed with exit status" in capsys.readouterr().err
