"""The Makefile's gates can fail: the fuzz step of make test exits non-zero on a crash, make bench exits
non-zero when a benchmark does (a missed target), and no recipe filters output through a pipe that drops the
status of the command before it."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

CRASHING_TARGET = r"""
#include <cstddef>
#include <cstdint>
#include <cstdlib>
extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size >= 2 && data[0] == 'E' && data[1] == 'M') abort();
  return 0;
}
"""

SOUND_TARGET = r"""
#include <cstddef>
#include <cstdint>
extern "C" int LLVMFuzzerTestOneInput(const uint8_t*, size_t) { return 0; }
"""


def _fuzz_target(tmp: Path, name: str, source: str) -> Path:
    if shutil.which("clang++") is None:
        pytest.fail("clang++ is required (make apt installs it)")
    src = tmp / f"{name}.cpp"
    src.write_text(source)
    binary = tmp / name
    subprocess.run(["clang++", "-g", "-fsanitize=fuzzer", str(src), "-o", str(binary)], check=True)
    return binary


def _make_fuzz_short(binary: Path, corpus: Path, seconds: int) -> subprocess.CompletedProcess[str]:
    """The fuzz-short rule itself on ``binary`` (``-o``: the binary is taken as built, not rebuilt)."""
    return subprocess.run(
        ["make", "-s", "--no-print-directory", "-o", str(binary), "fuzz-short", f"FUZZ_BIN={binary}",
         f"FUZZ_CORPUS={corpus}", f"FUZZ_SHORT_SECONDS={seconds}"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_fuzz_short_fails_when_the_target_crashes(tmp_path: Path) -> None:
    binary = _fuzz_target(tmp_path, "crashing", CRASHING_TARGET)
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    (corpus / "seed").write_bytes(b"EM")  # the crash is hit on the seed: no luck needed
    res = _make_fuzz_short(binary, corpus, 30)
    out = res.stdout + res.stderr
    assert res.returncode != 0, out
    assert "deadly signal" in out  # the report is shown, not only its last 3 lines
    assert list(tmp_path.glob("crash-*")), "the crashing input is kept beside the binary"


def test_fuzz_short_passes_a_sound_target_with_a_short_summary(tmp_path: Path) -> None:
    binary = _fuzz_target(tmp_path, "sound", SOUND_TARGET)
    res = _make_fuzz_short(binary, tmp_path / "corpus", 1)
    assert res.returncode == 0, res.stdout + res.stderr
    assert len(res.stdout.splitlines()) <= 4  # the "== libFuzzer" line and the fuzzer's last 3


def test_run_fuzz_fails_without_a_target(tmp_path: Path) -> None:
    res = subprocess.run([str(REPO / "tests" / "tools" / "run_fuzz.sh"), str(tmp_path / "none"), "1",
                          str(tmp_path / "corpus")], capture_output=True, text=True)  # fmt: skip
    assert res.returncode != 0 and "no fuzz target" in res.stderr


def test_no_recipe_pipes_away_an_exit_status() -> None:
    """A ``cmd | filter`` in a recipe reports the filter's status, so a failing cmd passes; only ``grep -q``
    tests are allowed (their status is the answer), unless the shell runs with pipefail."""
    text = (REPO / "Makefile").read_text()
    if re.search(r"^\.SHELLFLAGS\s*:?=.*pipefail", text, re.M):
        return
    offending = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.startswith("\t"):
            continue
        for m in re.finditer(r"(?<!\|)\|(?!\|)", line):
            after = line[m.end() :].lstrip()
            if not after.startswith("grep -q") and "pipefail" not in line[: m.start()]:
                offending.append(f"Makefile:{n}: {line.strip()}")
    assert not offending, "\n".join(offending)


def test_make_bench_fails_when_one_benchmark_does_and_still_runs_the_others(tmp_path: Path) -> None:
    fake_python = tmp_path / "python"  # stands for a benchmark script's exit status: protocol misses
    fake_python.write_text('#!/bin/sh\necho "ran $1"\ncase "$1" in *bench_protocol.py) exit 1;; esac\n')
    fake_python.chmod(0o755)
    res = subprocess.run(
        ["make", "-s", "--no-print-directory", "-o", "deps", "-o", "cpp", "-o", "firmware", "-o", "emulator",
         "bench", f"PY={fake_python}", f"BUILD={tmp_path / 'build'}"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert res.returncode != 0, res.stdout
    assert "FAILED (a target missed or not measured): bench-protocol" in res.stdout
    benches = sorted(p.name for p in (REPO / "tests" / "benchmarks").glob("bench_*.py"))
    assert [line.split("/")[-1] for line in res.stdout.splitlines() if line.startswith("ran ")] == benches
