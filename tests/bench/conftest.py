"""Shared fixtures of the bench tests: a private data dir, rerun kept offline, a scripted device peer."""

from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _isolated_env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # rerun writes analytics settings under the XDG dirs on first use: keep them in the test's tmp dir
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg_config"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg_data"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg_cache"))
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    monkeypatch.setenv("EMASS_DATA_DIR", str(tmp_path / "emass_data"))


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    return Path(os.environ["EMASS_DATA_DIR"])
