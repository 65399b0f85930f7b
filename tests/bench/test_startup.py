"""What ``emass`` loads to build its command line: for ``emass --help`` no part, for a command its own part
only, and never a device, a numeric library or the message tables, so that the help and the start of every
command stay fast; the command table and the help's copies of defaults agree with the modules they stand
for."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from importlib.metadata import entry_points

from emass.bench.cli import COMMANDS, build_parser

HEAVY_PACKAGES = ("numpy", "scipy", "pandas", "pyarrow", "matplotlib", "rerun")
HEAVY_MODULES = (
    "emass.protocol.messages",
    "emass.protocol.frames",
    "emass.protocol.transport",
    "emass.sim_backend.device",
    "emass.sim_backend.transport_sim",
    "emass.sim_backend.emu.board",
    "emass.bench.session",
)

PART_MODULES = {module for module, _ in COMMANDS.values()}
_PROBE = """
import json, sys
from emass.bench.cli import build_parser
build_parser(sys.argv[1:], lazy=True)
print(json.dumps(sorted(sys.modules)))
"""


def _loaded_by(argv: list[str]) -> set[str]:
    cmd = [sys.executable, "-c", _PROBE, *argv]
    return set(json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout))


def test_emass_help_imports_no_part() -> None:
    loaded = _loaded_by(["--help"])
    assert sorted(m for m in loaded if m.split(".")[0] in HEAVY_PACKAGES or m in HEAVY_MODULES) == []
    assert sorted(PART_MODULES & loaded) == []


def test_a_command_imports_its_own_part_only() -> None:
    loaded = _loaded_by(["run", "--help"])
    assert "emass.bench.commands" in loaded
    assert sorted(PART_MODULES & loaded) == ["emass.bench.commands"]
    assert sorted(m for m in loaded if m.split(".")[0] in HEAVY_PACKAGES or m in HEAVY_MODULES) == []


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_the_command_table_is_what_the_modules_register() -> None:
    """COMMANDS in bench/cli.py lists every module's commands with their help, in order: `emass --help` built
    from it is the help of the full command line, and each command's own parser is the full one's."""
    full = build_parser()
    assert build_parser([], lazy=True).format_help() == full.format_help()
    real = _subparsers(full)
    assert list(real) == list(COMMANDS)
    for cmd in COMMANDS:
        assert _subparsers(build_parser([cmd], lazy=True))[cmd].format_help() == real[cmd].format_help()


def test_help_defaults_agree_with_the_modules() -> None:
    from emass.protocol import transport
    from emass.sim_backend import device, emu, serve
    from emass.sim_backend.emu import pinmap
    from emass.sim_backend.emu import transport as emu_transport

    assert serve.HELP_DEFAULT_BAUD == device.DEFAULT_BAUD
    emu_entry = {ep.name: ep.value for ep in entry_points(group=transport.ENTRY_POINT_GROUP)}.get("emu")
    assert emu_entry == emu.OPENER
    assert emu_transport.DEFAULT_ELF.relative_to(emu_transport.REPO_ROOT).as_posix() == (
        "firmware_arduino/build/emass_fw.elf"
    )
    pins = pinmap.DEFAULT_PINMAP.relative_to(pinmap.REPO_ROOT).as_posix()
    assert pins == "firmware_arduino/docs/pinmap.json"
