"""Session behaviour against a scripted device on a real TCP socket (tests/bench/fake_device.py).

These are the behaviours the simulated driver does not produce on demand: another protocol version, lost
replies, a dropped connection mid-run, a tilt beyond the limit.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from emass.bench.catalogue import Catalogue
from emass.bench.errors import LinkLost, ScenarioBusy, TransportError, VersionMismatch
from emass.bench.interlocks import InterlockConfig
from emass.bench.log import LogReader, RecordFlag, RecordKind, verify
from emass.bench.session import Session, SessionConfig
from emass.bench.tables import read_tables
from emass.protocol.frames import decode_frame
from emass.protocol.messages import TO_DEVICE, MsgType

sys.path.insert(0, str(Path(__file__).parent))
from fake_device import FakeConfig, FakeDevice  # noqa: E402


@pytest.fixture
def device() -> FakeDevice:
    d = FakeDevice()
    yield d
    d.close()


def _cfg(url: str, data_dir: Path, **kw) -> SessionConfig:
    kw.setdefault("save_rrd", False)
    return SessionConfig(port=url, data_dir=data_dir, install_signal_handlers=False, **kw)


def test_scenario_run_is_logged_catalogued_and_safe(device: FakeDevice, data_dir: Path) -> None:
    with Session(_cfg(device.url, data_dir, save_rrd=True, operator_note="bench test")) as s:
        run_id = s.start_scenario(1)
        with pytest.raises(ScenarioBusy):
            s.start_scenario(2)
        r = s.wait_for_run(run_id, 10.0)
        log_path, rrd_path = s.log_path, s.rrd_path
    assert r.status == "success" and r.result == "OK"
    assert r.final_angles_deg == (157.5, 202.5)
    assert r.cog_m is not None and r.cog_m[1] < 0  # both magnets near motor III: CoG moves to -y
    # coils de-energised at the end: ESTOP then DISARM were the last commands executed
    assert device.executed_types()[-2:] == [MsgType.ESTOP, MsgType.DISARM]
    assert device.executed_types()[:2] == [MsgType.HELLO, MsgType.GET_PARAM]
    row = Catalogue(data_dir, readonly=True).get_run(run_id)
    assert row.status == "success" and row.operator_note == "bench test" and row.scenario == 1
    assert row.start["params"]["I_MAX_A"] == 10.0 and row.start["device"]["firmware"] == "0.9.1"
    assert row.stop["clock_map"]["samples"] > 10
    assert verify(log_path).ok
    tables = read_tables(log_path, run_id=run_id)
    assert len(tables["tilt"]) > 5 and len(tables["scenario_status"]) >= 2
    assert tables["scenario_results"].iloc[0]["status"] == "success"
    assert set(tables["commands"]["type"]) >= {"RUN_SCENARIO"}
    assert rrd_path is not None and rrd_path.stat().st_size > 0
    # lossless: the RX records concatenate to exactly the bytes the device sent


def test_log_is_byte_exact_with_line_noise(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(noise_every_s=0.05))
    try:
        with Session(_cfg(d.url, data_dir)) as s:
            s.wait(0.5)
            log_path = s.log_path
            bad_frames = s.decoder.stats.resyncs
    finally:
        d.close()
    recs = list(LogReader(log_path))
    rx = b"".join(r.data for r in recs if r.kind in (RecordKind.RX_FRAME, RecordKind.RX_BAD))
    sent = bytes(d.sent)
    # every byte the device sent, framed or not, in order; only what was still in flight at close is missing
    assert len(rx) > 1000 and sent.startswith(rx) and len(sent) - len(rx) < 4096
    n_bad = sum(1 for r in recs if r.kind == RecordKind.RX_BAD)
    assert n_bad >= 5 and bad_frames >= 5


def test_version_mismatch_names_both_versions(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(protocol=2))
    try:
        with pytest.raises(VersionMismatch, match=r"protocol 1.*speaks 2\.0"):
            Session(_cfg(d.url, data_dir)).open()
    finally:
        d.close()


def test_lost_reply_is_retransmitted_with_the_same_seq_and_executed_once(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(lose_first_reply_to={int(MsgType.ARM)}))
    try:
        with Session(_cfg(d.url, data_dir, ack_timeout_s=0.1)) as s:
            s.arm()
            log_path = s.log_path
    finally:
        d.close()
    arms = [seq for t, seq in d.received if t == MsgType.ARM]
    assert len(arms) == 2 and arms[0] == arms[1]
    assert d.count(MsgType.ARM) == 1  # the duplicate was answered, not executed again
    retx = [
        rec
        for rec in LogReader(log_path)
        if rec.kind == RecordKind.TX_FRAME and rec.flags & RecordFlag.RETRANSMIT
    ]
    assert [decode_frame(r.data, TO_DEVICE).type for r in retx] == [MsgType.ARM]


def test_link_drop_aborts_the_run_reconnects_and_marks_the_gap(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(speed_deg_s=50.0, drop_connection_after_s=0.15))
    try:
        with Session(_cfg(d.url, data_dir, link_timeout_s=0.5, reconnect_interval_s=0.1)) as s:
            run_id = s.start_scenario(1)
            r = s.wait_for_run(run_id, 10.0)
            assert r.status == "abort" and "link lost" in r.reason
            s._wait(lambda: s.link_state.value == "up", 5.0, "reconnect")
            # a fresh run works on the new link
            d.cfg.speed_deg_s = 1000.0
            r2 = s.wait_for_run(s.start_scenario(2), 10.0)
            log_path = s.log_path
    finally:
        d.close()
    assert r2.status == "success"
    assert d.connections == 2
    names = [ev["event"] for _, ev in LogReader(log_path).events()]
    i_lost, i_back = names.index("link_lost"), names.index("link_restored")
    assert i_lost < i_back
    restored = next(ev for _, ev in LogReader(log_path).events("link_restored"))
    assert restored["gap_s"] > 0


def test_tilt_interlock_trips_to_coils_off(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(speed_deg_s=20.0, tilt_cdeg=3500))
    try:
        with Session(_cfg(d.url, data_dir, interlocks=InterlockConfig(tilt_limit_deg=30.0))) as s:
            r = s.wait_for_run(s.start_scenario(1), 10.0)
            executed = d.executed_types()
            log_path = s.log_path
    finally:
        d.close()
    assert r.status == "abort" and "interlock tilt" in r.reason and "35.00" in r.reason
    i_run = executed.index(MsgType.RUN_SCENARIO)
    assert executed[i_run + 1 : i_run + 3] == [MsgType.ESTOP, MsgType.DISARM]
    trips = [ev for _, ev in LogReader(log_path).events("interlock_trip")]
    assert trips and trips[0]["interlock"] == "tilt"


def test_disabled_interlock_is_explicit_and_logged(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(tilt_cdeg=3500))
    try:
        ilk = InterlockConfig(tilt_limit_deg=30.0, disabled=frozenset({"tilt"}))
        with Session(_cfg(d.url, data_dir, interlocks=ilk)) as s:
            r = s.wait_for_run(s.start_scenario(1), 10.0)
            log_path = s.log_path
    finally:
        d.close()
    assert r.status == "success"
    assert [ev["interlock"] for _, ev in LogReader(log_path).events("interlock_disabled")] == ["tilt"]


def test_bad_port_is_a_clear_error(data_dir: Path) -> None:
    with pytest.raises(TransportError, match="127.0.0.1:1"):
        Session(_cfg("socket://127.0.0.1:1", data_dir)).open()
    with pytest.raises(TransportError, match="/dev/ttyNOPE"):
        Session(_cfg("/dev/ttyNOPE", data_dir)).open()


def test_no_reconnect_fails_the_waiters(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(speed_deg_s=20.0, drop_connection_after_s=0.1))
    try:
        with Session(_cfg(d.url, data_dir, link_timeout_s=0.3, reconnect=False)) as s:
            r = s.wait_for_run(s.start_scenario(1), 10.0)
            assert r.status == "abort"
            with pytest.raises(LinkLost):
                s.start_scenario(2)
    finally:
        d.close()


def test_stream_silence_during_a_scenario_trips(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(speed_deg_s=20.0, streams_stop_after_s=0.2))
    try:
        ilk = InterlockConfig(stream_silence_s=0.5)
        with Session(_cfg(d.url, data_dir, interlocks=ilk, link_timeout_s=3.0)) as s:
            r = s.wait_for_run(s.start_scenario(1), 10.0)
    finally:
        d.close()
    assert r.status == "abort" and r.reason.startswith("interlock stream_gap: no "), r.reason
    assert "while a scenario runs" in r.reason


HINT = (
    "; eq. 13 overruns its coil set in scenarios II and IV: the improved law (--law improved, "
    "the device default) settles them"
)


@pytest.mark.parametrize("order", ["after", "before"])
def test_a_fault_is_named_whichever_comes_first_its_frame_or_the_failed_status(
    order: str, data_dir: Path
) -> None:
    d = FakeDevice(FakeConfig(speed_deg_s=20.0, fault_after_s=0.2, fault_frame=order))
    try:
        with Session(_cfg(d.url, data_dir)) as s:
            r = s.wait_for_run(s.start_scenario(2), 10.0)
    finally:
        d.close()
    assert r.status == "fail"
    assert r.reason == "device fault OVER_TEMPERATURE on coil 9 (paper coil 10); coils are off" + HINT
    assert r.law == 13  # as the device reported it
    row = Catalogue(data_dir, readonly=True).get_run(r.run_id)
    assert row.reason == r.reason and row.law == 13 and row.stop["law"] == 13


def test_a_fault_without_its_frame_names_the_latched_faults(data_dir: Path) -> None:
    cfg = FakeConfig(speed_deg_s=20.0, fault_after_s=0.2, fault=(4, 1), fault_frame="lost", status_law=2)
    d = FakeDevice(cfg)
    try:
        with Session(_cfg(d.url, data_dir)) as s:
            r = s.wait_for_run(s.start_scenario(1), 10.0)
    finally:
        d.close()
    # the heartbeat after the status already reports the latched fault; the improved law gets no hint
    assert r.status == "fail" and r.law == 2
    why = "the scenario failed: MAGNET_LOST (no FAULT frame arrived; latched faults: "
    assert r.reason in (why + "MAGNET_LOST)", why + "none reported)"), r.reason  # a heartbeat came in time?


def test_magnet_lost_names_the_magnet(data_dir: Path) -> None:
    d = FakeDevice(FakeConfig(speed_deg_s=20.0, fault_after_s=0.2, fault=(4, 1), status_law=2))
    try:
        with Session(_cfg(d.url, data_dir)) as s:
            r = s.wait_for_run(s.start_scenario(4), 10.0)
    finally:
        d.close()
    assert r.reason == "device fault MAGNET_LOST: magnet 2 (detail 1); coils are off", r.reason
