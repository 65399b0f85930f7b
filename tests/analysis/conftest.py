"""Shared fixtures of the analysis tests: runs recorded by `emass run` against the simulated coil driver."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from analysis_helpers import TRUTH, record_run, write_config


@pytest.fixture(scope="session", autouse=True)
def _quiet_env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    # rerun writes analytics settings under the XDG dirs on first use: keep them out of $HOME
    base = tmp_path_factory.mktemp("xdg")
    # (every command in these tests names its --data-dir, so EMASS_DATA_DIR is left alone)
    saved = {k: os.environ.get(k) for k in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "RERUN_ANALYTICS")}
    os.environ.update(XDG_CONFIG_HOME=str(base / "config"), XDG_DATA_HOME=str(base / "data"),
                      RERUN_ANALYTICS="0")
    yield
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def nominal_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    """Two runs of the default mechanism: motor II (improved law) and motor I (eq. 13, which fails)."""
    data = tmp_path_factory.mktemp("nominal")
    runs = [record_run(data, "2", "improved", 1), record_run(data, "1", "eq13", 2)]
    return data, runs


@pytest.fixture(scope="session")
def truth_runs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[dict], list[dict]]:
    """(data dir, truth config, 4 fit runs: motors I-IV, 1 held-out run), recorded with TRUTH."""
    data = tmp_path_factory.mktemp("truth")
    cfg = write_config(data / "truth.toml", TRUTH)
    fit = [record_run(data, str(s), "improved", 10 + s, cfg) for s in (1, 2, 3, 4)]
    held = [record_run(data, "2", "improved", 21, cfg)]
    assert all(r["status"] == "success" for r in fit + held), [r["reason"] for r in fit + held]
    return data, cfg, fit, held
