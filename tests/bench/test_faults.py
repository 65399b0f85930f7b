"""Faults and bad input: a full disk, kill -9, damaged logs. Coils off first, nothing lost, no traceback.

The full disk is a real one (a small tmpfs mounted for the test; skipped where mounting is not allowed),
the device a real peer (the scripted TCP device, or ``sim://``), the catalogue a real SQLite file.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from emass.bench.catalogue import Catalogue
from emass.bench.cli import main
from emass.bench.errors import ConfigError, DeviceError, LogWriteError
from emass.bench.log import LogReader, RecordKind, reserve_path_of, verify
from emass.bench.session import Session, SessionConfig
from emass.protocol.errors import EmassError
from emass.protocol.frames import Decoder
from emass.protocol.messages import PARAM_SPECS, TO_DEVICE, DeviceState, Estop, MsgType

sys.path.insert(0, str(Path(__file__).parent))
from fake_device import FakeConfig, FakeDevice  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PLAN = REPO / "tests" / "data" / "plans" / "four_scenarios.toml"
SIM = "sim://?clock=virtual&seed=1"


def _cfg(port: str, data_dir: Path) -> SessionConfig:
    return SessionConfig(port=port, data_dir=data_dir, save_rrd=False, install_signal_handlers=False)


# ------------------------------------------------------------------------------------------------ helpers
@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Callable[[int], Path]]:
    """``small_disk(kib)``: a fresh tmpfs of that size (a real ENOSPC source), unmounted afterwards."""
    mounts: list[Path] = []

    def make(kib: int) -> Path:
        d = tmp_path / f"disk{len(mounts)}"
        d.mkdir()
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={kib}k", "tmpfs", str(d)], capture_output=True, text=True
        )
        if r.returncode != 0:
            pytest.skip(f"cannot mount a small tmpfs here (needs root): {r.stderr.strip()}")
        mounts.append(d)
        return d

    yield make
    for d in mounts:
        subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _fill(disk: Path, leave: int = 0) -> Path:
    """Take all free space of ``disk`` but ``leave`` bytes (a filler file, deleted to free it)."""
    st = os.statvfs(disk)
    free = st.f_bavail * st.f_frsize
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        os.posix_fallocate(fd, 0, max(1, free - leave))
        if leave == 0:  # tmpfs rounds to pages: the last bytes too
            try:
                while True:
                    os.write(fd, b"\xff" * 512)
            except OSError:
                pass
    finally:
        os.close(fd)
    return filler


def _emass(*argv: str, data_dir: Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "EMASS_DATA_DIR": str(data_dir)}
    return subprocess.run(
        [sys.executable, "-m", "emass", *argv], env=env, capture_output=True, text=True, timeout=timeout
    )


def _types(wire: bytes) -> list[int]:
    return [f.type for f in Decoder(TO_DEVICE).feed(wire)]


def _one_error_line(stderr: str, *needles: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert "Traceback" not in stderr, stderr
    errors = [ln for ln in lines if ln.startswith("emass: error: ")]
    assert len(errors) == 1, stderr
    for n in needles:
        assert n in errors[0], stderr
    return errors[0]


# ------------------------------------------------------------------------------------------------ disk full
def test_disk_full_during_a_run_turns_the_coils_off_first_and_fails_the_run(
    small_disk: Callable[[int], Path],
) -> None:
    """The log fills the disk while a scenario runs: ESTOP then DISARM go out from the fault path itself
    (before close()), the run fails in the log and the catalogue, the log stays valid to its last record."""
    disk = small_disk(1024)
    device = FakeDevice(FakeConfig(speed_deg_s=2.0))  # slow magnets: the run is still going when it fills
    try:
        s = Session(_cfg(device.url, disk))
        s.open()
        try:
            assert s.log_path is not None and reserve_path_of(s.log_path).exists()
            run_id = s.start_scenario(1)
            _fill(disk, leave=4096)
            try:
                result = s.wait_for_run(run_id, timeout_s=30.0)
                assert result.status == "fail" and "full" in result.reason, result
            except LogWriteError as exc:
                assert "full" in str(exc)
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                ex = device.executed_types()
                if MsgType.DISARM in ex[ex.index(MsgType.RUN_SCENARIO) :]:
                    break
                time.sleep(0.02)
            ex = device.executed_types()
            after_run = ex[ex.index(MsgType.RUN_SCENARIO) + 1 :]
            assert after_run[:2] == [MsgType.ESTOP, MsgType.DISARM], (
                after_run
            )  # before close(): the fault path
            with pytest.raises(LogWriteError, match="full"):
                s.start_scenario(2)  # nothing but coils-off commands after the failure
        finally:
            s.close()
        log_path = s.log_path
    finally:
        device.close()
    assert verify(log_path).ok  # every write was all or nothing
    recs = list(LogReader(log_path, strict=True))
    i_fail = next(
        i
        for i, r in enumerate(recs)
        if r.kind == RecordKind.EVENT and r.event()["event"] == "log_write_failed"
    )
    tx_before = [_types(r.data) for r in recs[:i_fail] if r.kind == RecordKind.TX_FRAME]
    assert tx_before[-2:] == [[MsgType.ESTOP], [MsgType.DISARM]]  # sent, then logged, then the event
    stops = [ev for _, ev in LogReader(log_path).events("run_stop")]
    assert [ev["status"] for ev in stops] == ["fail"] and "full" in stops[0]["reason"]
    row = Catalogue(disk, readonly=True).get_run(run_id)
    assert row.status == "fail" and "full" in (row.reason or "")
    assert not reserve_path_of(log_path).exists()


def test_disk_full_plan_gives_one_error_line_and_a_consistent_catalogue(
    small_disk: Callable[[int], Path],
) -> None:
    """`emass plan` with its data dir on a 300 KB disk: it ends by itself, exit 2, one `emass: error:`
    line, no traceback; no run stays `running`; the log verifies; the coils were commanded off."""
    disk = small_disk(300)
    t0 = time.monotonic()
    r = _emass("plan", str(PLAN), "--port", SIM, "--no-rrd", "--data-dir", str(disk), data_dir=disk)
    took = time.monotonic() - t0
    assert r.returncode == 2, r.stderr
    _one_error_line(r.stderr, "full", "coils were commanded off")
    assert took < 60, took
    (log_path,) = (disk / "logs").glob("*.emlog")
    assert _emass("log", "verify", str(log_path), data_dir=disk).returncode == 0
    rows = json.loads(_emass("runs", "list", "--json", "--data-dir", str(disk), data_dir=disk).stdout)
    assert rows and all(row["status"] in ("success", "fail") for row in rows), rows
    recs = list(LogReader(log_path))
    names = [r.event()["event"] if r.kind == RecordKind.EVENT else None for r in recs]
    i_fail = names.index("log_write_failed")
    tx = [_types(r.data) for r in recs[:i_fail] if r.kind == RecordKind.TX_FRAME]
    assert tx[-2:] == [[MsgType.ESTOP], [MsgType.DISARM]]
    assert names[-1] == "session_stop" and "coils_off" in names[i_fail:]  # the orderly end fitted the reserve


def _sample_log(tmp_path: Path) -> Path:
    data = tmp_path / "sample"
    assert main(["run", "1", "--port", SIM, "--no-rrd", "--data-dir", str(data)]) == 0
    (log,) = (data / "logs").glob("*.emlog")
    return log


def _listing(d: Path) -> set[str]:
    return {p.name for p in d.iterdir() if p.name != "filler"}


def test_recover_on_a_full_disk_writes_nothing_partial(
    tmp_path: Path, small_disk: Callable[[int], Path], capsys: pytest.CaptureFixture[str]
) -> None:
    src = _sample_log(tmp_path)
    capsys.readouterr()
    disk = small_disk(2 * (src.stat().st_size // 1024) + 64)
    # a torn tail (what a kill during a write leaves), then the disk fills
    torn = disk / "torn.emlog"
    good = src.read_bytes()
    torn.write_bytes(good + good[-30:-10])
    filler = _fill(disk)
    before = torn.read_bytes()
    assert main(["log", "recover", str(torn)]) == 2
    _one_error_line(capsys.readouterr().err, "nothing was changed", "--no-backup")
    assert torn.read_bytes() == before and _listing(disk) == {"torn.emlog"}
    assert main(["log", "recover", str(torn), "--no-backup"]) == 0  # cut in place: needs no space
    assert torn.read_bytes() == good and verify(torn).ok
    # damage in the middle needs room for the repaired copy
    mid = bytearray(good)
    mid[len(mid) // 2] ^= 0x04
    filler.unlink()
    torn.unlink()
    damaged = disk / "mid.emlog"
    damaged.write_bytes(bytes(mid))
    filler = _fill(disk)
    capsys.readouterr()
    assert main(["log", "recover", str(damaged), "--no-backup"]) == 2
    _one_error_line(capsys.readouterr().err, "nothing was changed")
    assert damaged.read_bytes() == bytes(mid) and _listing(disk) == {"mid.emlog"}
    filler.unlink()  # space freed: the same command now works and leaves nothing behind
    assert main(["log", "recover", str(damaged)]) == 0
    assert verify(damaged).ok and _listing(disk) == {"mid.emlog", "mid.emlog.damaged"}
    assert (disk / "mid.emlog.damaged").read_bytes() == bytes(mid)


# ------------------------------------------------------------------------------------------------ kill -9
def _running_rows(data_dir: Path) -> list[tuple[int, str]]:
    db = data_dir / "runs.sqlite"
    if not db.exists():
        return []
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=1.0) as c:
            return c.execute("SELECT number, status FROM runs WHERE status = 'running'").fetchall()
    except sqlite3.DatabaseError:
        return []


def test_a_run_killed_with_sigkill_is_marked_interrupted_by_the_next_command(data_dir: Path) -> None:
    device = FakeDevice(FakeConfig(speed_deg_s=2.0))  # slow magnets: the run lasts until the kill
    env = {**os.environ, "EMASS_DATA_DIR": str(data_dir)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "emass", "run", "1", "--no-rrd", "--port", device.url],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while not _running_rows(data_dir) and time.monotonic() < deadline:
            time.sleep(0.05)
        running = _running_rows(data_dir)
        assert running, "no run started"
        # while the session lives its run is not touched by a reader
        live = json.loads(_emass("runs", "list", "--json", data_dir=data_dir).stdout)
        assert [r["status"] for r in live] == ["running"]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        device.close()
    number = running[0][0]
    r = _emass("runs", "list", "--json", data_dir=data_dir)
    assert r.returncode == 0 and "Traceback" not in r.stderr
    assert "marked interrupted" in r.stderr
    rows = {row["number"]: row for row in json.loads(r.stdout)}
    assert rows[number]["status"] == "interrupted"
    assert "without a stop record" in rows[number]["reason"]
    assert not any(row["status"] == "running" for row in rows.values())
    (log,) = (data_dir / "logs").glob("*.emlog")
    assert not reserve_path_of(log).exists()  # the killed writer's reserve is given back
    # marked once: the next reader has nothing to do
    again = _emass("runs", "list", data_dir=data_dir)
    assert "marked" not in again.stderr


def test_a_new_session_reconciles_a_run_whose_stop_is_only_in_the_log(data_dir: Path) -> None:
    """The catalogue missed a run's end (a crash between the log and SQLite): the log's stop record wins."""
    with Session(_cfg(SIM, data_dir)) as s:
        run_id = s.start_scenario(1)
        result = s.wait_for_run(run_id, timeout_s=30)
    assert result.status == "success"
    with sqlite3.connect(data_dir / "runs.sqlite") as c:  # as if the stop had never reached the catalogue
        c.execute(
            "UPDATE runs SET status='running', reason=NULL, settle_time_s=NULL WHERE run_id=?", (run_id,)
        )
    with Session(_cfg(SIM, data_dir)) as s2:
        row = s2.catalogue.get_run(run_id) if s2.catalogue else None
        assert row is not None and row.status == "success" and row.settle_time_s == result.settle_time_s
        events = [ev for _, ev in LogReader(s2.log_path).events("run_reconciled")] if s2.log_path else []
    assert [ev["run_id"] for ev in events] == [run_id]


# ------------------------------------------------------------------------------------------------ damage
@pytest.fixture
def damaged_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> tuple[Path, int]:
    src = _sample_log(tmp_path)
    recs = list(LogReader(src))
    victim = recs[len(recs) // 2]
    buf = bytearray(src.read_bytes())
    buf[victim.offset + 20] ^= 0x08  # one bit, in the middle of the file
    bad = tmp_path / "bad.emlog"
    bad.write_bytes(bytes(buf))
    capsys.readouterr()
    return bad, victim.offset


@pytest.mark.parametrize(
    "command",
    [
        ["log", "export", "{log}", "--out", "{tmp}/export"],
        ["replay", "{log}", "--fast"],
        ["analyze", "{log}", "--out", "{tmp}/analysis", "--no-rrd"],
        ["fit", "{log}", "--out", "{tmp}/fit.toml", "--params", "mu"],
    ],
    ids=["export", "replay", "analyze", "fit"],
)
def test_readers_stop_at_damage_unless_told_to_salvage(
    command: list[str],
    damaged_log: tuple[Path, int],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bad, offset = damaged_log
    argv = [a.format(log=bad, tmp=tmp_path) for a in command]
    assert main(argv) == 2
    line = _one_error_line(capsys.readouterr().err, str(bad), f"offset {offset}", "record ", "--salvage")
    assert "damaged" in line
    if command[0] == "fit":
        return  # a fit of one salvaged run is the analyze path plus an optimiser: not repeated here
    assert main([*argv, "--salvage"]) == 0
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"emass: warning: {bad}: damaged at offset {offset}" in err


# ------------------------------------------------------------------------------------------------ the log
def test_rx_records_are_exactly_the_received_bytes_for_oversize_garbage(data_dir: Path) -> None:
    """Runs of 20,000 non-zero bytes, then 0x00, between valid frames: the RX records, concatenated, are
    the bytes the device sent (no delimiter is added to a run the device has not ended yet)."""
    noise = bytes((i % 255) + 1 for i in range(20_000)) + b"\x00"
    device = FakeDevice(FakeConfig(noise_every_s=0.25, noise=noise))
    try:
        with Session(_cfg(device.url, data_dir)) as s:
            s.wait(1.6)
            log_path = s.log_path
            assert s.link_state.value == "up"
    finally:
        device.close()
    rx = [r.data for r in LogReader(log_path) if r.kind in (RecordKind.RX_FRAME, RecordKind.RX_BAD)]
    logged = b"".join(rx)
    sent = bytes(device.sent)
    assert logged.count(noise) >= 4
    assert logged == sent[: len(logged)]  # byte-exact (what was still in the socket at close is not read)


# ------------------------------------------------------------------------------------------- device values
@pytest.mark.parametrize("coils, gates", [(0, 32), (255, 32), (32, 0), (32, 255)])
def test_an_impossible_device_is_refused(
    coils: int, gates: int, data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    device = FakeDevice(FakeConfig(coil_count=coils, gate_count=gates))
    try:
        assert main(["monitor", "--duration", "0.3", "--no-rrd", "--port", device.url]) == 2
    finally:
        device.close()
    _one_error_line(capsys.readouterr().err, f"reports {coils} coils and {gates} gates", "refusing")
    assert MsgType.ARM not in device.executed_types()


@pytest.mark.parametrize(
    "param, value, needle",
    [(5, float("inf"), "WATCHDOG_TIMEOUT_S"), (1, float("nan"), "I_MAX_A"), (1, 1e6, "I_MAX_A")],
    ids=["watchdog-inf", "imax-nan", "imax-huge"],
)
def test_impossible_parameter_values_are_refused_at_the_handshake(
    param: int, value: float, needle: str, data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    device = FakeDevice(FakeConfig(report_params={param: value}))
    try:
        assert main(["monitor", "--duration", "0.3", "--no-rrd", "--port", device.url]) == 2
    finally:
        device.close()
    _one_error_line(capsys.readouterr().err, needle, "impossible parameter values", "refusing")


def test_an_impossible_parameter_during_a_run_turns_the_coils_off(data_dir: Path) -> None:
    """The device answers SET_PARAM WATCHDOG_TIMEOUT_S with inf mid-run: the value is not used (the
    heartbeat keeps its rate), the coils are commanded off, the run fails, the caller gets a clear error."""
    device = FakeDevice(FakeConfig(speed_deg_s=2.0, report_after_set={5: float("inf")}))
    try:
        with Session(_cfg(device.url, data_dir)) as s:
            run_id = s.start_scenario(1)
            with pytest.raises(DeviceError, match="WATCHDOG_TIMEOUT_S.*coils were commanded off"):
                s.set_param("WATCHDOG_TIMEOUT_S", 1.0)
            assert s.params["WATCHDOG_TIMEOUT_S"] == 0.5  # the last valid value stays in use
            result = s.wait_for_run(run_id, timeout_s=1.0)
            assert result.status == "fail" and "impossible parameter" in result.reason
            s.wait(1.0)
            log_path = s.log_path
        ex = device.executed_types()
    finally:
        device.close()
    after = ex[ex.index(MsgType.SET_PARAM) + 1 :]
    assert after[:2] == [MsgType.ESTOP, MsgType.DISARM], after
    tx = [(r.host_mono_ns, _types(r.data)) for r in LogReader(log_path) if r.kind == RecordKind.TX_FRAME]
    t_end = tx[-1][0]
    heartbeats = [t for t, ty in tx if ty == [MsgType.HEARTBEAT] and t > t_end - 0.9e9]
    assert len(heartbeats) >= 5, heartbeats  # 0.5 s / 4: about 7 in 0.9 s, not a collapsed rate


# ------------------------------------------------------------------------------------------- bad input
def test_output_piped_into_head_ends_quietly(data_dir: Path) -> None:
    """`emass runs list | head -1`: the reader goes away; no BrokenPipeError traceback."""
    cat = Catalogue(data_dir)
    with cat._tx() as db:  # many rows at once (one transaction): more output than a pipe buffers
        for i in range(3000):
            db.execute(
                "INSERT INTO runs (run_id, session_id, kind, started_wall, status, log_path,"
                " log_offset_start, start_json) VALUES (?, 's', 'scenario', '2026-01-01T00:00:00', "
                "'success', '/nonexistent.emlog', 0, '{}')",
                (f"{i:08x}-0000-0000-0000-000000000000",),
            )
    cat.close()
    env = {**os.environ, "EMASS_DATA_DIR": str(data_dir)}
    for argv in (["runs", "list", "--limit", "3000"], ["runs", "list", "--limit", "3000", "--json"]):
        emass = subprocess.Popen(
            [sys.executable, "-m", "emass", *argv], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE
        )
        assert emass.stdout is not None
        emass.stdout.read(10)
        emass.stdout.close()  # what `head` does once it has its line
        _, err = emass.communicate(timeout=60)
        assert b"Traceback" not in err and b"BrokenPipe" not in err, err.decode()
        assert emass.returncode == 141, err.decode()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "1", "--port", SIM, "--timeout", "0"], "--timeout must be > 0 s"),
        (["run", "1", "--port", SIM, "--timeout", "-1"], "--timeout must be > 0 s"),
        (["run", "custom", "--port", SIM, "--targets", "400", "-5"], "target angles are 0..360 deg"),
        (["monitor", "--port", SIM, "--duration", "-1"], "--duration must be > 0 s"),
        (["step", "1", "2", "--port", SIM, "--settle", "-1"], "--settle must be >= 0 s"),
    ],
)
def test_bad_values_are_refused_before_anything_is_sent(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    _one_error_line(capsys.readouterr().err, message)


def test_a_deeply_nested_plan_is_a_plan_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plan = tmp_path / "deep.toml"
    plan.write_text("version = 1\nx = " + "[" * 5000 + "]" * 5000 + "\n")
    assert main(["plan", str(plan), "--check"]) == 2
    _one_error_line(capsys.readouterr().err, "nests tables or arrays too deeply")


def test_the_session_api_refuses_custom_targets_out_of_range(data_dir: Path) -> None:
    with Session(_cfg(SIM, data_dir)) as s:
        with pytest.raises(ConfigError, match="0..360"):
            s.start_scenario(0, targets_deg=(400.0, -5.0))
        assert s.active_run_id is None


# ------------------------------------------------------------------------------- soak (make test-slow)
@pytest.mark.slow
def test_disk_full_plans_under_load_end_by_themselves_and_answer_sigterm(
    small_disk: Callable[[int], Path],
) -> None:
    """20 plans on a 300 KB disk with both cores busy: each ends within 10 s by itself (exit 2, one error
    line) or, sent SIGTERM at a random moment, within 10 s of it; never a traceback, never a run left
    `running`, the log always verifies."""
    import random

    rng = random.Random(15)
    burners = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"])
        for _ in range(max(2, os.cpu_count() or 2))
    ]
    try:
        for i in range(20):
            disk = small_disk(300)
            env = {**os.environ, "EMASS_DATA_DIR": str(disk)}
            t0 = time.monotonic()
            proc = subprocess.Popen(
                [sys.executable, "-m", "emass", "plan", str(PLAN), "--port", SIM, "--no-rrd"],
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            term_at = rng.uniform(0.5, 4.0) if i % 2 else None
            if term_at is not None:
                try:
                    proc.wait(timeout=term_at)
                except subprocess.TimeoutExpired:
                    proc.send_signal(signal.SIGTERM)
                    t0 = time.monotonic()
            try:
                _, err = proc.communicate(timeout=10.0 + (0 if term_at is not None else 20.0))
            except subprocess.TimeoutExpired:
                proc.kill()
                pytest.fail(f"plan {i} did not end (SIGTERM at {term_at})")
            took = time.monotonic() - t0
            assert "Traceback" not in err, err
            # -SIGTERM: the signal came while the interpreter was starting (nothing begun) or finalising
            # (everything closed): Python's handlers are not installed then; the checks below still hold
            assert proc.returncode in (1, 2, 143, -signal.SIGTERM), (proc.returncode, err)
            if proc.returncode == 2:
                _one_error_line(err)
            assert took < 10.0 or term_at is None, took
            for log in (disk / "logs").glob("*.emlog"):
                assert verify(log).ok or verify(log).torn_tail
            if (disk / "runs.sqlite").exists():  # the next command reconciles what the catalogue missed
                listed = _emass("runs", "list", "--json", data_dir=disk)
                assert listed.returncode == 0, listed.stderr
                assert not any(row["status"] == "running" for row in json.loads(listed.stdout))
    finally:
        for b in burners:
            b.kill()


# ------------------------------------------------------------------------------------------- link loss
@pytest.mark.parametrize("loss", [0.02, 0.05])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_handshake_completes_on_a_lossy_link(loss: float, seed: int, data_dir: Path) -> None:
    """HELLO_REPLY and PARAM_VALUE are asked for again (new commands) until they came."""
    port = f"sim://?clock=virtual&seed={seed}&loss={loss}"
    with Session(_cfg(port, data_dir)) as s:
        assert s.device is not None and s.device.coil_count == 32
        assert len(s.params) == len(PARAM_SPECS)


def test_a_silent_peer_still_fails_the_handshake_quickly(data_dir: Path) -> None:
    """Retrying on a lossy link must not make a wrong port slow: nothing valid ever came, so no retries."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    conns: list[socket.socket] = []
    threading.Thread(target=lambda: conns.append(srv.accept()[0]), daemon=True).start()
    t0 = time.monotonic()
    try:
        with pytest.raises(EmassError, match="HELLO"):
            Session(_cfg(f"socket://127.0.0.1:{srv.getsockname()[1]}", data_dir)).open()
    finally:
        srv.close()
        for c in conns:
            c.close()
    assert time.monotonic() - t0 < 6.0


@pytest.mark.parametrize("seed", [0, 1])
def test_the_four_scenarios_complete_at_2_percent_byte_loss(seed: int, data_dir: Path) -> None:
    """The four-scenario plan at 2 % byte loss: no WATCHDOG (the heartbeat doubles its rate while the link
    loses frames), no stream_gap on the coil record (history, not the coils' watch), no lost ACK failing a
    run the device runs, and a run whose final SCENARIO_STATUS frames are all lost ends by the device's
    HEARTBEAT (inferred, and said so) instead of the host timeout."""
    port = f"sim://?clock=virtual&seed={seed}&loss=0.02"
    assert main(["plan", str(PLAN), "--port", port, "--no-rrd", "--json", "--data-dir", str(data_dir)]) == 0
    rows = Catalogue(data_dir, readonly=True).list_runs()
    assert len(rows) == 8 and {r.status for r in rows} == {"success"}, [(r.number, r.reason) for r in rows]


# ------------------------------------------------------------------------------------------- kill -9
def _kill_and_check(data_dir: Path, rng: Any, margin_s: float) -> None:
    """Start `emass monitor`, kill -9 it at a random moment, then: every byte the device had sent more than
    ``margin_s`` before the kill is in the log's RX records, in order, and nothing else."""
    device = FakeDevice(FakeConfig(noise_every_s=0.2))
    env = {**os.environ, "EMASS_DATA_DIR": str(data_dir)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "emass", "monitor", "--no-rrd", "--port", device.url],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while not _running_rows(data_dir) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert _running_rows(data_dir), "the monitor run never started"
        time.sleep(rng.uniform(0.0, 1.0))
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        device.close()
    logs = sorted((data_dir / "logs").glob("*.emlog"), key=lambda p: p.stat().st_mtime)
    reader = LogReader(logs[-1])
    rx = b"".join(r.data for r in reader if r.kind in (RecordKind.RX_FRAME, RecordKind.RX_BAD))
    assert not reader.skipped  # at most a torn tail, never damage before it
    sent = bytes(device.sent)
    # what the device sent before the port was open is not the session's (the socket transport drops
    # what is pending when it opens): the log starts at a frame the device sent first thing
    start = sent.find(rx[:32])
    assert 0 <= start <= 512, start
    assert rx == sent[start : start + len(rx)]
    end = start + len(rx)
    due = max((n for t, n in device.sent_at if t < t_kill - margin_s), default=0)
    oldest_lost = next((t for t, n in device.sent_at if n > end), t_kill)
    assert end >= due, f"bytes sent {t_kill - oldest_lost:.3f} s before the kill are not in the log"


def test_kill_9_loses_no_record_that_reached_the_host_well_before(data_dir: Path) -> None:
    import random

    rng = random.Random(9)
    for i in range(3):
        _kill_and_check(data_dir / str(i), rng, margin_s=0.25)


@pytest.mark.slow
def test_kill_9_at_50_random_moments_loses_nothing_older_than_50_ms(data_dir: Path) -> None:
    import random

    rng = random.Random(50)
    for i in range(50):
        _kill_and_check(data_dir / str(i), rng, margin_s=0.05)


def test_a_status_with_an_impossible_angle_is_not_believed(data_dir: Path) -> None:
    """SCENARIO_STATUS with angle1 = 400.00 deg (SPEC: 0..359.99): dropped, counted, logged; the run does
    not end on it (the host timeout ends it) and no CoG is computed from it."""
    device = FakeDevice(FakeConfig(speed_deg_s=400.0, status_angle1_cdeg=40000))
    try:
        with Session(_cfg(device.url, data_dir)) as s:
            run_id = s.start_scenario(1)
            result = s.wait_for_run(run_id, timeout_s=1.5)
            assert result.status == "fail" and "host timeout" in result.reason
            assert s.counters["invalid_device_messages"] > 0
            assert s.last_status is None
            log_path = s.log_path
    finally:
        device.close()
    (ev,) = [ev for _, ev in LogReader(log_path).events("invalid_device_message")][:1]
    assert ev["message"] == "SCENARIO_STATUS" and "angle1_cdeg" in ev["error"]


def test_a_run_whose_final_status_is_lost_ends_when_the_heartbeat_says_so(data_dir: Path) -> None:
    """The SETTLED status never arrives: two device HEARTBEATs saying ARMED after the last RUNNING status
    end the run (settled, inferred and said so) instead of the host timeout."""
    device = FakeDevice(FakeConfig(speed_deg_s=400.0, lose_final_status=True))
    try:
        with Session(_cfg(device.url, data_dir)) as s:
            run_id = s.start_scenario(1)
            t0 = time.monotonic()
            result = s.wait_for_run(run_id, timeout_s=10.0)
            took = time.monotonic() - t0
    finally:
        device.close()
    assert result.status == "success" and "inferred" in result.reason, result
    assert result.settle_time_s is None
    assert took < 3.0, took


def test_a_run_command_nacked_for_a_stale_state_is_armed_and_sent_again(data_dir: Path) -> None:
    """The host's mirror says ARMED, the device is IDLE: RUN_SCENARIO gets BAD_STATE; the next device
    HEARTBEAT says IDLE, so the host arms and sends the command again instead of failing the run."""
    device = FakeDevice(FakeConfig(speed_deg_s=400.0, ignore_first_arm=True))
    try:
        with Session(_cfg(device.url, data_dir)) as s:
            run_id = s.start_scenario(1)
            result = s.wait_for_run(run_id, timeout_s=10.0)
            assert s.counters["run_command_resent"] == 1
    finally:
        device.close()
    assert result.status == "success", result
    ex = device.executed_types()
    assert ex.count(MsgType.ARM) == 2 and ex.count(MsgType.RUN_SCENARIO) == 2


def test_an_estop_whose_disarm_was_lost_is_left_before_arming_but_an_operator_estop_is_not(
    data_dir: Path,
) -> None:
    """On the simulated driver (the firmware: only DISARM leaves ESTOP)."""
    with Session(_cfg(SIM, data_dir)) as s:
        # as after coils-off commands whose DISARM never reached the device: it is in ESTOP
        s.command(Estop(), check=False)
        s.device_state = DeviceState.IDLE  # what the host's mirror believed
        run_id = s.start_scenario(1)
        assert s.wait_for_run(run_id, timeout_s=30.0).status == "success"
        s.estop()  # the operator's: never left automatically
        with pytest.raises(DeviceError, match="ESTOP"):
            s.start_scenario(1)
        log_path = s.log_path
    tx = [_types(r.data)[0] for r in LogReader(log_path) if r.kind == RecordKind.TX_FRAME]
    tx = [t for t in tx if t != MsgType.HEARTBEAT]
    i = tx.index(MsgType.ESTOP)
    assert tx[i + 1 : i + 5] == [MsgType.ARM, MsgType.DISARM, MsgType.ARM, MsgType.RUN_SCENARIO], tx
