"""Transports over real links: loop://, a TCP server on 127.0.0.1, a pty pair, spy://, the registry."""

from __future__ import annotations

import os
import select
import socket
import sys
import termios
import threading
import tty
from pathlib import Path

import pytest
import serial
from emass.protocol.clock import WALL_CLOCK
from emass.protocol.errors import ConfigError, EmassError, PortNotFound, TransportClosed, TransportError
from emass.protocol.frames import Decoder, encode_message
from emass.protocol.messages import GateEvent, Hello, TiltSample
from emass.protocol.transport import (
    PtyTransport,
    Transport,
    available_ports,
    open_transport,
    read_spy_log,
    register_scheme,
    registered_schemes,
    split_spy_url,
)


def _read_until(t: Transport, n: int, tries: int = 50) -> bytes:
    data = b""
    for _ in range(tries):
        data += t.read(4096, timeout=0.2)
        if len(data) >= n:
            break
    return data


def _stream(n: int) -> bytes:
    return b"".join(
        encode_message(GateEvent(i, 1000 * i, i % 32, i & 1) if i % 2 else TiltSample(i, 1000 * i, -i, i), i)
        for i in range(n)
    )


# ---------------------------------------------------------------- loop://


def test_loop_roundtrip_and_timeout() -> None:
    with open_transport("loop://") as t:
        assert isinstance(t, Transport)
        assert t.clock is WALL_CLOCK
        assert t.read(timeout=0.01) == b""
        assert t.read(timeout=0) == b""
        wire = _stream(50)
        t.write(wire)
        got = _read_until(t, len(wire))
        assert got == wire
        frames = Decoder("to_host").feed(got)
        assert [f.seq for f in frames] == list(range(50))


def test_loop_read_respects_max_bytes() -> None:
    with open_transport("loop://") as t:
        t.write(b"\x01" * 100)
        assert len(t.read(10, timeout=0.2)) == 10
        assert len(_read_until(t, 90)) == 90


def test_closed_transport_raises() -> None:
    t = open_transport("loop://")
    t.close()
    t.close()  # idempotent
    with pytest.raises(TransportClosed, match="closed"):
        t.write(b"x")
    with pytest.raises(TransportClosed):
        t.read()


# ---------------------------------------------------------------- TCP socket://


class _TcpPeer:
    """A real TCP server on 127.0.0.1 that answers every chunk it receives with a fixed reply."""

    def __init__(self, reply: bytes) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.reply = reply
        self.received = b""
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.sock.accept()
        with conn:
            conn.settimeout(5)
            while True:
                try:
                    data = conn.recv(4096)
                except OSError:
                    return
                if not data:
                    return
                self.received += data
                if self.received.endswith(b"\x00"):
                    conn.sendall(self.reply)
                    conn.shutdown(socket.SHUT_WR)
                    return

    def close(self) -> None:
        self.sock.close()
        self.thread.join(timeout=5)


def test_socket_transport_against_real_tcp_server() -> None:
    reply = _stream(30)
    peer = _TcpPeer(reply)
    try:
        with open_transport(f"socket://127.0.0.1:{peer.port}") as t:
            hello = encode_message(Hello(), 1)
            t.write(hello)
            got = _read_until(t, len(reply))
            assert got == reply
            dec = Decoder("to_host")
            assert len(dec.feed(got)) == 30 and dec.stats.resyncs == 0
            # the server closed its side: the next read reports it as a TransportError
            with pytest.raises(TransportError, match="socket://127.0.0.1"):
                for _ in range(20):
                    t.read(timeout=0.2)
        assert peer.received == hello
    finally:
        peer.close()


def test_socket_refused_names_url_and_reason() -> None:
    s = socket.create_server(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(TransportError, match=rf"socket://127.0.0.1:{port}.*(refused|errno 111)"):
        open_transport(f"socket://127.0.0.1:{port}")


# ---------------------------------------------------------------- device paths


def test_missing_port_lists_existing_ports() -> None:
    with pytest.raises(PortNotFound) as info:
        open_transport("/dev/ttyUSB_emass_missing")
    msg = str(info.value)
    assert "/dev/ttyUSB_emass_missing" in msg
    assert "no such device" in msg and "No such file or directory" in msg
    ports = available_ports()
    assert ("no serial ports found" in msg) if not ports else all(p in msg for p in ports)
    assert isinstance(info.value, OSError) and isinstance(info.value, EmassError)


def test_not_a_tty_is_a_clear_error(tmp_path: Path) -> None:
    f = tmp_path / "plain-file"
    f.write_text("x")
    with pytest.raises(TransportError, match=str(f)):
        open_transport(str(f))


def test_bad_options_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="loop://"):
        open_transport("loop://", baudrate=-5)
    with pytest.raises(ConfigError):
        open_transport("")
    with pytest.raises(ConfigError, match="unknown pty:// option"):
        open_transport("pty://?colour=1")


def test_unknown_scheme_lists_known() -> None:
    with pytest.raises(TransportError, match=r"unknown URL scheme nosuch://.*loop://"):
        open_transport("nosuch://x")


# ---------------------------------------------------------------- pty


def test_pty_with_external_pyserial_peer(tmp_path: Path) -> None:
    link = tmp_path / "emass-pty"
    with open_transport(f"pty://?link={link}") as t:
        assert isinstance(t, PtyTransport)
        assert os.readlink(link) == t.slave_path
        # raw mode: no echo, no CR/LF translation, 8-bit clean
        attrs = termios.tcgetattr(t.fileno())
        assert not attrs[3] & termios.ECHO and not attrs[3] & termios.ICANON
        peer = serial.Serial(str(link), 115200, timeout=2)
        try:
            wire = _stream(40) + bytes(range(256))  # every byte value, incl. \r \n ^C ^D
            peer.write(wire)
            assert _read_until(t, len(wire)) == wire
            t.write(wire)
            assert peer.read(len(wire)) == wire
        finally:
            peer.close()
        # the external side went away: reads just time out (the slave is held open here)
        assert t.read(timeout=0.05) == b""
    assert not link.exists()


def test_pty_with_os_openpty_style_raw_peer() -> None:
    with open_transport("pty://") as t:
        fd = os.open(t.slave_path, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"\x00\x03\x04\r\n\x7f")
            assert _read_until(t, 6) == b"\x00\x03\x04\r\n\x7f"
        finally:
            os.close(fd)


def test_device_path_backend_on_a_real_tty() -> None:
    """A plain device path goes through pyserial's POSIX port: here the slave of an os.openpty() pair."""
    master, slave = os.openpty()
    try:
        tty.setraw(master)
        path = os.ttyname(slave)
        with open_transport(path, baudrate=115200) as t:
            assert t.url == path
            assert t.read(timeout=0.02) == b""
            wire = _stream(20) + bytes(range(256))
            os.write(master, wire)
            assert _read_until(t, len(wire)) == wire
            t.write(wire)
            got = b""
            while len(got) < len(wire):
                ready, _, _ = select.select([master], [], [], 2)
                assert ready, "no bytes from the transport"
                got += os.read(master, 4096)
            assert got == wire
    finally:
        os.close(master)
        os.close(slave)


def test_pty_write_times_out_when_nobody_reads() -> None:
    with PtyTransport(write_timeout_s=0.2) as t:
        with pytest.raises(TransportError, match="nobody reads"):
            for _ in range(1000):
                t.write(b"\x01" * 4096)


# ---------------------------------------------------------------- spy://


def test_spy_hexdumps_both_directions(tmp_path: Path) -> None:
    log = tmp_path / "spy.log"
    wire = _stream(5)
    with open_transport(f"spy://loop://?file={log}") as t:
        t.write(wire)
        got = _read_until(t, len(wire))
        assert got == wire
    text = log.read_text()
    assert text.startswith("# spy open loop://")
    assert text.rstrip().endswith("# spy close")
    assert " TX 0000  " in text and " RX 0000  " in text
    records = read_spy_log(log)
    tx = b"".join(r.data for r in records if r.direction == "TX")
    rx = b"".join(r.data for r in records if r.direction == "RX")
    assert tx == wire and rx == wire
    times = [r.t_s for r in records]
    assert times == sorted(times) and times[0] >= 0


def test_spy_url_splitting() -> None:
    assert split_spy_url("spy:///dev/ttyUSB0?file=a.log") == ("/dev/ttyUSB0", {"file": "a.log"})
    assert split_spy_url("spy://sim://?clock=virtual?file=x") == ("sim://?clock=virtual", {"file": "x"})
    assert split_spy_url("spy://sim://?clock=virtual") == ("sim://?clock=virtual", {})
    assert split_spy_url("spy://loop://") == ("loop://", {})


def test_spy_forwards_inner_attributes(tmp_path: Path) -> None:
    with open_transport(f"spy://pty://?file={tmp_path / 's.log'}") as t:
        assert t.slave_path.startswith("/dev/pts/")  # type: ignore[attr-defined]


def test_spy_bad_file_is_transport_error(tmp_path: Path) -> None:
    with pytest.raises(TransportError, match="spy file"):
        open_transport(f"spy://loop://?file={tmp_path}/no/such/dir/x.log")


# ---------------------------------------------------------------- registry


def test_register_scheme_by_module_string_is_lazy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    mod = tmp_path / "emass_test_lazy_scheme.py"
    mod.write_text(
        "from emass.protocol.transport import SerialTransport\n"
        "OPENED = []\n"
        "def open_lazy(url, **options):\n"
        "    OPENED.append((url, options))\n"
        "    return SerialTransport('loop://')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    register_scheme("lazytest", "emass_test_lazy_scheme:open_lazy")
    assert "emass_test_lazy_scheme" not in sys.modules
    assert "lazytest" in registered_schemes()
    with open_transport("lazytest://abc", baudrate=9600) as t:
        t.write(b"ok")
        assert _read_until(t, 2) == b"ok"
    import emass_test_lazy_scheme  # type: ignore[import-not-found]

    assert emass_test_lazy_scheme.OPENED == [("lazytest://abc", {"baudrate": 9600})]


def test_register_scheme_broken_module_string() -> None:
    register_scheme("brokentest", "emass_no_such_module_xyz:open")
    with pytest.raises(TransportError, match="brokentest:// is registered as emass_no_such_module_xyz:open"):
        open_transport("brokentest://")
    with pytest.raises(ConfigError):
        register_scheme("x", "no_colon_here")


def test_sim_scheme_is_preregistered() -> None:
    assert "sim" in registered_schemes()
