"""What ``emass`` loads to build its command line: no device, no numeric library, no message tables, so that
``emass --help`` and the start of every command stay fast; the help's copies of defaults agree with the
modules they are not allowed to import."""

from __future__ import annotations

import json
import subprocess
import sys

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

_PROBE = """
import json, sys
from emass.bench.cli import build_parser
build_parser()
print(json.dumps(sorted(sys.modules)))
"""


def test_building_the_command_line_loads_nothing_heavy() -> None:
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True).stdout
    loaded = set(json.loads(out))
    heavy = sorted(m for m in loaded if m.split(".")[0] in HEAVY_PACKAGES or m in HEAVY_MODULES)
    assert heavy == []


def test_help_defaults_agree_with_the_modules() -> None:
    from emass.protocol import transport
    from emass.sim_backend import device, emu, serve
    from emass.sim_backend.emu import pinmap
    from emass.sim_backend.emu import transport as emu_transport

    assert serve.HELP_DEFAULT_BAUD == device.DEFAULT_BAUD
    assert transport._SCHEMES["emu"] in (emu.OPENER, emu_transport.open_emu_transport)
    assert emu_transport.DEFAULT_ELF.relative_to(emu_transport.REPO_ROOT).as_posix() == (
        "firmware_arduino/build/emass_fw.elf"
    )
    assert pinmap.DEFAULT_PINMAP.relative_to(pinmap.REPO_ROOT).as_posix() == "firmware_arduino/docs/pinmap.json"
