"""``emass protocol decode|listen|encode`` through the real ``emass`` entry point."""

from __future__ import annotations

import json
import re
import socket
import threading
from pathlib import Path

import pytest
from emass.bench.cli import main
from emass.protocol.frames import encode_message
from emass.protocol.messages import Ack, GateEvent, Hello, MsgType, SetCoil, TiltSample
from emass.protocol.transport import open_transport


def test_encode_prints_the_frame_hex(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["protocol", "encode", "SET_COIL", "coil=9", "current_ma=1500", "--seq", "3"]) == 0
    assert capsys.readouterr().out.strip() == encode_message(SetCoil(9, 1500), 3).hex()
    assert main(["protocol", "encode", "RUN_SCENARIO", "scenario=0", "target1_cdeg=100", "coils1=[1,2]"]) == 0


@pytest.mark.parametrize(
    ("argv", "pattern"),
    [
        (["SET_COIL", "coil=40", "current_ma=1"], r"SetCoil\.coil = 40"),
        (["NOPE"], "unknown message 'NOPE'"),
        (["SET_COIL", "coil"], "name=value"),
        (["GATE_EVENT", "counter=1", "--direction", "to_device"], "not sent to device"),
    ],
)
def test_encode_errors(capsys: pytest.CaptureFixture[str], argv: list[str], pattern: str) -> None:
    assert main(["protocol", "encode", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("emass: error:")
    assert re.search(pattern, err)


def test_decode_raw_and_hex_captures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    wire = (
        encode_message(GateEvent(1, 10, 3, 1), 0)
        + b"\x13\x37\x00"
        + encode_message(TiltSample(0, 20, -5, 7), 2)
    )
    raw = tmp_path / "cap.bin"
    raw.write_bytes(wire)
    assert main(["protocol", "decode", str(raw)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "GATE_EVENT" in out[0] and "gate=3" in out[0] and "blocked=1" in out[0]
    assert "TILT_SAMPLE" in out[1] and "roll_cdeg=-5" in out[1]
    assert out[2].startswith("# to_host: frames=2 resyncs=1") and "seq_lost=1" in out[2]
    hexfile = tmp_path / "cap.hex"
    hexfile.write_text(" ".join(f"{b:02x}" for b in wire) + "\n")
    assert main(["protocol", "decode", "--hex", "--json", str(hexfile)]) == 0
    recs = [json.loads(line) for line in capsys.readouterr().out.splitlines() if not line.startswith("#")]
    assert [r["name"] for r in recs] == ["GATE_EVENT", "TILT_SAMPLE"]
    assert recs[0]["fields"] == {"counter": 1, "device_time_us": 10, "gate": 3, "blocked": 1}


def test_decode_spy_log_both_directions(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "spy.log"
    with open_transport(f"spy://loop://?file={log}") as t:
        t.write(encode_message(Hello(), 0))  # TX: host -> device
        got = b""
        for _ in range(20):
            got += t.read(timeout=0.1)
            if got:
                break
    # loop:// echoes TX as RX, so the RX side holds a HELLO a host does not know: unknown_type
    assert main(["protocol", "decode", str(log)]) == 0
    out = capsys.readouterr().out
    assert "-> seq=0     HELLO           host_protocol=1" in out
    assert "# host->device (TX): frames=1" in out
    assert "# device->host (RX): frames=0 resyncs=1" in out and "unknown_type=1" in out


def test_decode_missing_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["protocol", "decode", str(tmp_path / "nope.bin")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_listen_on_a_real_tcp_device(capsys: pytest.CaptureFixture[str]) -> None:
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    received: list[bytes] = []

    def device() -> None:
        conn, _ = server.accept()
        with conn:
            conn.settimeout(5)
            received.append(conn.recv(4096))  # the HELLO
            conn.sendall(encode_message(Ack(0, MsgType.HELLO), 0))
            conn.sendall(b"".join(encode_message(GateEvent(i, i, i, i & 1), i + 1) for i in range(5)))
            try:
                conn.recv(4096)  # wait until the host closes
            except OSError:
                pass

    th = threading.Thread(target=device, daemon=True)
    th.start()
    try:
        rc = main(
            [
                "protocol",
                "listen",
                f"socket://127.0.0.1:{port}",
                "--hello",
                "--count",
                "6",
                "--duration",
                "10",
            ]
        )
    finally:
        server.close()
        th.join(timeout=5)
    assert rc == 0
    out = capsys.readouterr().out.splitlines()
    assert "ACK" in out[0] and "acked_type=HELLO" in out[0]
    assert sum("GATE_EVENT" in line for line in out) == 5
    assert out[-1].startswith(f"# socket://127.0.0.1:{port} device->host: frames=6 resyncs=0")
    assert received and received[0] == encode_message(Hello(), 0)


def test_listen_bad_port(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["protocol", "listen", "/dev/ttyUSB_emass_missing", "--duration", "0.1"]) == 2
    assert "no such device" in capsys.readouterr().err
