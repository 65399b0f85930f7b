"""Link impairments (sim_backend/link.py): pacing, loss, flips, latency, disconnect, seeding."""

from __future__ import annotations

import pytest
from emass.protocol.errors import ConfigError
from emass.sim_backend.link import LinkChannel, LinkImpairments


def test_unimpaired_link_delivers_at_once() -> None:
    ch = LinkChannel(LinkImpairments(), "to_host")
    ch.send(b"abc", 1.0)
    assert ch.receive(1.0) == b"abc"
    assert ch.next_arrival_s() is None


@pytest.mark.parametrize("baud", [9600, 115200])
def test_baud_limit_paces_every_byte(baud: int) -> None:
    ch = LinkChannel(LinkImpairments(baud=baud), "to_host")
    byte_s = 10 / baud
    ch.send(bytes(range(100)), 0.0)
    assert ch.backlog_bytes(0.0) == 100
    assert ch.receive(byte_s * 0.5) == b""
    got = ch.receive(byte_s * 10.5)
    assert got == bytes(range(10))
    assert ch.backlog_bytes(byte_s * 10.5) == 90  # bytes 10..99 are still being clocked out
    # a second write queues behind the first: the wire is busy until 100 byte times
    ch.send(b"\xff", byte_s * 20)
    rest = ch.receive(byte_s * 100.5)
    assert rest == bytes(range(10, 100))
    assert ch.receive(byte_s * 101.5) == b"\xff"


def test_latency_delays_bytes() -> None:
    ch = LinkChannel(LinkImpairments(latency_s=0.05), "to_device")
    ch.send(b"x", 1.0)
    assert ch.receive(1.049) == b""
    assert ch.next_arrival_s() == pytest.approx(1.05)
    assert ch.receive(1.05) == b"x"


def test_loss_and_flip_are_seeded_and_counted() -> None:
    data = bytes(range(256)) * 40
    runs = []
    for _ in range(2):
        ch = LinkChannel(LinkImpairments(loss=0.01, flip=0.01, seed=7), "to_host")
        ch.send(data, 0.0)
        runs.append((ch.receive(1.0), ch.stats))
    (a, sa), (b, sb) = runs
    assert a == b and sa == sb
    assert sa.bytes_in == len(data)
    assert sa.bytes_lost + sa.bytes_delivered == len(data)
    assert 50 < sa.bytes_lost < 160  # 1% of 10240 bytes, with a wide margin
    assert 50 < sa.bytes_flipped < 160
    other = LinkChannel(LinkImpairments(loss=0.01, flip=0.01, seed=8), "to_host")
    other.send(data, 0.0)
    assert other.receive(1.0) != a


def test_flip_changes_exactly_one_bit() -> None:
    ch = LinkChannel(LinkImpairments(flip=1.0, seed=3), "to_host")
    ch.send(b"\x00" * 64, 0.0)
    out = ch.receive(1.0)
    assert len(out) == 64 and all(bin(b).count("1") == 1 for b in out)


def test_disconnect_window_drops_bytes_then_recovers() -> None:
    imp = LinkImpairments(disconnect_s=2.0, down_s=1.0)
    ch = LinkChannel(imp, "to_host")
    ch.send(b"a", 1.9)
    ch.send(b"b", 2.5)
    ch.send(b"c", 3.1)
    assert ch.receive(10.0) == b"ac"
    assert ch.stats.bytes_disconnected == 1
    forever = LinkChannel(LinkImpairments(disconnect_s=2.0), "to_host")
    forever.send(b"a", 100.0)
    assert forever.receive(200.0) == b""


def test_paced_bytes_after_a_loss_keep_their_times() -> None:
    ch = LinkChannel(LinkImpairments(baud=1000, loss=0.5, seed=1), "to_host")
    ch.send(bytes(range(50)), 0.0)
    # every surviving byte k arrives at (k+1) byte times, whether or not its predecessor was lost
    got = b""
    for k in range(50):
        got += ch.receive((k + 1) * 0.01 + 1e-6)
        assert all(b <= k for b in got)
    assert 0 < len(got) < 50


@pytest.mark.parametrize("kwargs, name", [
    ({"loss": 1.5}, "SIM_LINK_LOSS"), ({"flip": -0.1}, "SIM_LINK_FLIP"), ({"baud": -1}, "SIM_LINK_BAUD"),
    ({"latency_s": -1.0}, "SIM_LINK_LATENCY_S"), ({"disconnect_s": float("inf")}, "SIM_LINK_DISCONNECT_S"),
])
def test_bad_impairment_names_the_setting(kwargs: dict, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        LinkImpairments(**kwargs)
