"""Fixtures of the MAVLink tests: endpoints on a free 127.0.0.1 UDP port, pymavlink peers, a target."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from emass.bench.mavlink_trigger import MavlinkTrigger, TriggerConfig
from mavlink_support import Peer, RecordingTarget, free_udp_port


@pytest.fixture
def target() -> RecordingTarget:
    return RecordingTarget()


@pytest.fixture
def endpoint_factory(target: RecordingTarget) -> Iterator[Callable[..., tuple[MavlinkTrigger, int]]]:
    """``make(**config)`` -> (running endpoint listening on udpin:127.0.0.1:PORT, PORT)."""
    made: list[MavlinkTrigger] = []

    def make(**overrides: Any) -> tuple[MavlinkTrigger, int]:
        port = free_udp_port()
        config = TriggerConfig(mav_url=f"udpin:127.0.0.1:{port}", **overrides)
        endpoint = MavlinkTrigger(config, target).start()
        made.append(endpoint)
        return endpoint, port

    yield make
    for endpoint in made:
        endpoint.stop()


@pytest.fixture
def peer_factory() -> Iterator[Callable[..., Peer]]:
    made: list[Peer] = []

    def make(port: int, **kw: Any) -> Peer:
        peer = Peer(f"udpout:127.0.0.1:{port}", **kw)
        made.append(peer)
        return peer

    yield make
    for peer in made:
        peer.close()
