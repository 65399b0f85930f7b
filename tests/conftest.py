"""Shared pytest set-up for every part's tests.

Tests are organised by part (tests/<part>/) and several parts have files of the same basename
(test_cli.py, test_transport.py, ...), so pytest imports test modules by path (``--import-mode=importlib``,
set in pyproject.toml). Helper modules that sit beside the tests of a part (fake_device.py,
conformance_helper.py, ...) are imported by their plain name, so each part's folder is put on sys.path.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

TESTS_DIR = Path(__file__).resolve().parent
for _part in sorted(TESTS_DIR.iterdir()):
    if _part.is_dir() and not _part.name.startswith((".", "_")) and str(_part) not in sys.path:
        sys.path.insert(0, str(_part))

# rerun writes analytics settings under the XDG config dir on first use: keep tests off the user's home.
_xdg = Path(tempfile.gettempdir()) / "emass-tests-xdg"
os.environ.setdefault("XDG_CONFIG_HOME", str(_xdg / "config"))
os.environ.setdefault("XDG_DATA_HOME", str(_xdg / "data"))
os.environ.setdefault("RERUN_ANALYTICS", "0")
