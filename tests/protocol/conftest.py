"""Shared fixtures of the Python protocol tests: the checked-in vector files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

VECTORS_DIR = Path(__file__).resolve().parents[2] / "protocol" / "vectors"


@pytest.fixture(scope="session")
def vectors_dir() -> Path:
    return VECTORS_DIR


@pytest.fixture(scope="session")
def message_vectors() -> dict[str, Any]:
    return json.loads((VECTORS_DIR / "messages.json").read_text(encoding="utf-8"))


@pytest.fixture(scope="session")
def stream_vectors() -> list[dict[str, Any]]:
    return json.loads((VECTORS_DIR / "streams.json").read_text(encoding="utf-8"))["streams"]
