"""Host-side helper of the conformance suite: commands with expected replies, heartbeats, streams.

It speaks only the protocol (through :class:`emass.sim_backend.hostlink.HostLink`, which is plain protocol
code on any transport), so the same tests run against the simulated driver, the emulated firmware and, in
principle, a real board.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from emass.protocol.messages import (
    Ack,
    DeviceHeartbeat,
    DeviceState,
    ErrorCode,
    Fault,
    FaultCode,
    GetParam,
    Hello,
    HelloReply,
    Message,
    Nack,
    Param,
    ParamValue,
    ScenarioState,
    ScenarioStatus,
    SetParam,
)
from emass.sim_backend.hostlink import HostLink


class Device:
    """A device under test, reached through ``link``."""

    def __init__(self, link: HostLink, name: str) -> None:
        self.link = link
        self.name = name

    @property
    def clock(self) -> Any:
        return self.link.clock

    def now(self) -> float:
        return self.link.now()

    # ------------------------------------------------------------------ commands

    def ack(self, msg: Message) -> Ack:
        """Send ``msg``; fail the test unless the device ACKs it."""
        reply = self.link.command(msg)
        assert isinstance(reply, Ack), \
            f"{self.name}: {type(msg).__name__} was NACKed {ErrorCode(reply.error).name}"
        return reply

    def nack(self, msg: Message) -> int:
        """Send ``msg``; fail the test unless the device NACKs it; returns the error code."""
        reply = self.link.command(msg)
        assert isinstance(reply, Nack), f"{self.name}: {type(msg).__name__} was ACKed, expected a NACK"
        return int(reply.error)

    def hello(self) -> HelloReply:
        mark = self.link.mark()
        self.ack(Hello())
        reply = self.link.wait_for(lambda m: isinstance(m, HelloReply), 1.0, since=mark)
        assert reply is not None, f"{self.name}: no HELLO_REPLY after the ACK"
        return reply  # type: ignore[return-value]

    def param(self, param: Param) -> float:
        mark = self.link.mark()
        self.ack(GetParam(param=param))
        pv = self.link.wait_for(lambda m: isinstance(m, ParamValue) and m.param == param, 1.0, since=mark)
        assert pv is not None, f"{self.name}: no PARAM_VALUE for {param.name}"
        return float(pv.value)  # type: ignore[attr-defined]

    def set_param(self, param: Param, value: float) -> float:
        """SET_PARAM that must be ACKed; returns the value the device reports as applied."""
        mark = self.link.mark()
        self.ack(SetParam.unchecked(param=param, value=value))
        pv = self.link.wait_for(lambda m: isinstance(m, ParamValue) and m.param == param, 1.0, since=mark)
        assert pv is not None, f"{self.name}: no PARAM_VALUE after SET_PARAM {param.name}"
        return float(pv.value)  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ observation

    def next(self, predicate: Callable[[Message], bool], timeout_s: float) -> Message | None:
        return self.link.wait_for(predicate, timeout_s)

    def heartbeat(self, timeout_s: float = 1.0) -> DeviceHeartbeat:
        """The next device HEARTBEAT."""
        hb = self.link.wait_for(lambda m: isinstance(m, DeviceHeartbeat), timeout_s)
        assert hb is not None, f"{self.name}: no device HEARTBEAT within {timeout_s} s"
        return hb  # type: ignore[return-value]

    def state(self) -> DeviceState:
        return DeviceState(self.heartbeat().state)

    def expect_state(self, want: DeviceState) -> None:
        """The next HEARTBEAT shows ``want``; otherwise fail naming the faults the device reported."""
        got = self.state()
        if got != want:
            faults = [(FaultCode(f.code).name if f.code in FaultCode._value2member_map_ else f.code, f.detail,
                       f.device_time_us) for f in self.link.messages(Fault)]
            raise AssertionError(f"{self.name}: device state {got.name}, expected {want.name}; "
                                 f"FAULT frames received: {faults}")

    def scenario_end(self, timeout_s: float, since: int | None = None) -> ScenarioStatus:
        """The SCENARIO_STATUS that ends the running scenario (state no longer RUNNING)."""
        st = self.link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING,
                                timeout_s, since=since)
        assert st is not None, f"{self.name}: the scenario did not end within {timeout_s} s"
        return st  # type: ignore[return-value]
