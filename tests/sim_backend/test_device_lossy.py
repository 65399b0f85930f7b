"""Issue 4 "Done when": with 1% byte loss and bit flips on the link a scenario still completes, no command
is executed twice, and the host-side statistics account for every lost frame."""

from __future__ import annotations

from emass.protocol.messages import (
    STREAM_TYPES,
    Ack,
    Arm,
    ControlLaw,
    DeviceHeartbeat,
    GetParam,
    Hello,
    MsgType,
    Param,
    RunScenario,
    ScenarioResult,
    ScenarioState,
    ScenarioStatus,
    SetParam,
)
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink

URL = "sim://?clock=virtual&seed=11&loss=0.01&flip=0.001&record_tx=1"


def test_scenario_completes_on_a_lossy_link_and_every_loss_is_accounted() -> None:
    tr = open_transport(URL)
    dev = tr.device
    link = HostLink(tr, reply_timeout_s=0.2, retries=15)
    assert isinstance(link.command(Hello()), Ack)
    # enough commands that some command or its reply is hit by the impairments
    for k in range(40):
        p = list(Param)[k % len(Param)]
        assert isinstance(link.command(GetParam(param=p)), Ack)
    assert isinstance(link.command(SetParam(param=Param.SETTLE_TIME_S, value=0.3)), Ack)
    assert isinstance(link.command(Arm()), Ack)
    mark = link.mark()
    assert isinstance(link.command(RunScenario.predefined(1, law=ControlLaw.IMPROVED)), Ack)
    end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING, 8.0,
                        since=mark)
    assert end is not None and end.state == ScenarioState.SETTLED and end.result == ScenarioResult.OK
    link.pump(0.5)

    # the impairments really acted, both ways, and the host really retried
    assert tr.engine.link.to_host.stats.bytes_lost > 0 and tr.engine.link.to_host.stats.bytes_flipped > 0
    assert tr.engine.link.to_device.stats.bytes_lost > 0
    assert link.stats.retransmissions > 0
    rx = dev.counters.rx_log
    assert len(rx) > len(set(rx)), "some retransmission reached the device twice"
    # no command executed twice: the firmware answers a repeat with its remembered ACK only, so each of the
    # 41 GET_PARAM/SET_PARAM commands produced exactly one PARAM_VALUE
    values = [e for e in dev.counters.tx_log if e[1] == MsgType.PARAM_VALUE]
    assert len(values) == 41

    # every device frame between the first and the last one received was either received or counted lost
    # by the host (what was lost before the first one the host cannot know of: it joins at any time)
    received = {r.frame.seq for r in link.received}
    first, last = link.received[0].frame.seq, max(received)
    sent = {seq for seq, _, _ in dev.counters.tx_log if first <= seq <= last}
    missing = set(range(first, last + 1)) - received
    lost_on_wire = missing & sent
    never_sent = missing - sent  # frames the firmware could not queue (they keep their seq)
    assert link.tracker.seq.lost == len(missing)
    assert len(lost_on_wire) > 0 and len(never_sent) <= dev.status().tx_dropped
    assert link.tracker.seq.received == len(received)
    # and per stream, by the streams' own counters
    for t in STREAM_TYPES:
        got = [r.frame.message.counter for r in link.received if r.frame.type == t]  # type: ignore[union-attr]
        if not got:
            continue
        # a counter value that never went out is a frame the firmware could not queue, or for COIL_STATE a
        # state superseded before it was reported (SPEC 3.2): the host counts both as lost, as it must
        missing = set(range(got[0], got[-1] + 1)) - set(got)
        assert link.tracker.streams.streams[t].lost == len(missing), t.name
    # damaged frames were dropped by the decoder, never delivered
    st = link.decoder.stats
    assert st.bad_crc + st.bad_cobs + st.too_short + st.bad_version + st.unknown_type + st.bad_length > 0
    # and the device counts what it dropped from the host
    hb = link.messages(DeviceHeartbeat)[-1]
    assert hb.rx_errors > 0


def test_lossy_runs_are_reproducible() -> None:
    def run() -> bytes:
        tr = open_transport(URL)
        link = HostLink(tr)
        link.command(Hello())
        link.pump(1.0)
        return b"".join(r.frame.raw for r in link.received)

    assert run() == run()
