"""sim:// URLs, the lockstep clock, impairments seen through the transport, HELLO_REPLY, emass sim serve."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

import pytest
from emass.protocol.clock import VirtualClock, WallClock
from emass.protocol.errors import ConfigError, DeviceTimeout
from emass.protocol.messages import (
    Ack,
    Arm,
    Board,
    Capability,
    DeviceHeartbeat,
    ErrorCode,
    Fault,
    FaultCode,
    Hello,
    HelloReply,
    Nack,
    SetCoil,
    TareTilt,
)
from emass.protocol.transport import open_transport
from emass.sim_backend.hostlink import HostLink


@pytest.mark.parametrize("url, needle", [
    ("sim://?bogus=1", "bogus"), ("sim://?loss=2", "SIM_LINK_LOSS"), ("sim://?clock=fast", "clock"),
    ("sim://?seed=x", "seed"), ("sim://?imu=maybe", "imu"), ("sim://host/path", "query"),
    ("sim://?baud=-5", "SIM_LINK_BAUD"), ("sim://?loop_us=0", "loop_us"), ("sim://?step_us=1e6", "step_us"),
])
def test_bad_sim_url_names_the_option(url: str, needle: str) -> None:
    with pytest.raises(ConfigError, match=needle):
        open_transport(url)


def test_hello_reply_says_simulated() -> None:
    with open_transport("sim://?clock=virtual") as tr:
        link = HostLink(tr)
        link.command(Hello())
        reply = link.wait_for(lambda m: isinstance(m, HelloReply), 1.0, since=0)
        assert reply is not None
        assert reply.board == Board.SIMULATED
        # the firmware's capabilities on a simulated board: the rig's one-way switches by default
        assert reply.capabilities == Capability.SIMULATED | Capability.IMU | Capability.SERIAL1
        # the first 8 bytes of a commit of this repository (others may have committed since it was read)
        prefix = reply.build_hash.hex()
        assert prefix != "00" * 8
        subprocess.run(["git", "rev-parse", "--verify", "--quiet", f"{prefix}^{{commit}}"], check=True,
                       capture_output=True, cwd=__file__.rsplit("/", 3)[0])


def test_device_options_change_capabilities_and_behaviour() -> None:
    with open_transport("sim://?clock=virtual&imu=1&bidirectional=1") as tr:
        link = HostLink(tr)
        link.command(Hello())
        reply = link.wait_for(lambda m: isinstance(m, HelloReply), 1.0, since=0)
        assert reply is not None and reply.capabilities & Capability.BIDIRECTIONAL
        link.command(Arm())
        assert isinstance(link.command(SetCoil(coil=4, current_ma=-2000)), Ack)
    with open_transport("sim://?clock=virtual&imu=0&bidirectional=0") as tr:
        link = HostLink(tr)
        link.command(Hello())
        reply = link.wait_for(lambda m: isinstance(m, HelloReply), 1.0, since=0)
        assert reply is not None and reply.capabilities == Capability.SIMULATED | Capability.SERIAL1
        nack = link.command(TareTilt())
        assert isinstance(nack, Nack) and nack.error == ErrorCode.NO_IMU
        link.command(Arm())
        nack = link.command(SetCoil(coil=4, current_ma=-2000))
        assert isinstance(nack, Nack) and nack.error == ErrorCode.OUT_OF_RANGE


def test_virtual_clock_advances_only_while_the_host_waits() -> None:
    with open_transport("sim://?clock=virtual") as tr:
        assert isinstance(tr.clock, VirtualClock)
        t0 = tr.clock.monotonic()
        time.sleep(0.05)
        assert tr.clock.monotonic() == t0 and tr.device.t_s == pytest.approx(t0)
        wall = time.monotonic()
        tr.clock.sleep(5.0)  # five simulated seconds, in much less wall time
        assert tr.clock.monotonic() == pytest.approx(t0 + 5.0)
        assert tr.device.t_s == pytest.approx(t0 + 5.0, abs=1e-3)
        assert time.monotonic() - wall < 5.0
        # a read returns as soon as bytes arrive: the device's 5 Hz heartbeat within 0.2 s
        data = tr.read(4096, timeout=1.0)
        assert data and tr.clock.monotonic() - (t0 + 5.0) <= 0.21


def test_wall_clock_mode_runs_in_real_time() -> None:
    with open_transport("sim://?clock=wall") as tr:
        assert isinstance(tr.clock, WallClock)
        link = HostLink(tr)
        t0 = time.monotonic()
        assert isinstance(link.command(Hello()), Ack)
        link.pump(0.5)
        assert 0.5 <= time.monotonic() - t0 < 3.0
        beats = link.messages(DeviceHeartbeat)
        assert 1 <= len(beats) <= 5


def test_latency_delays_the_ack_by_the_round_trip() -> None:
    with open_transport("sim://?clock=virtual&latency=0.05") as tr:
        link = HostLink(tr, reply_timeout_s=0.5)
        t0 = link.now()
        assert isinstance(link.command(Hello()), Ack)
        assert link.now() - t0 >= 0.1


def test_9600_baud_paces_bytes_and_the_firmware_throttles_its_streams() -> None:
    with open_transport("sim://?clock=virtual&baud=9600") as tr:
        link = HostLink(tr, reply_timeout_s=1.0)
        link.command(Hello())
        link.pump(2.0)
        got = sum(len(r.frame.raw) for r in link.received)
        # never more than the line carries (960 bytes/s), and near it: TILT_SAMPLE at 100 Hz alone needs more
        assert got <= 960 * (link.now() + 0.01)
        assert got >= 0.8 * 960 * (link.now() - 0.3)
        # the firmware queues a periodic frame only into a quiet transmitter, so the streams slow down to
        # what the line carries; any frame it could not queue keeps its seq, and is the only seq loss
        assert link.tracker.seq.lost == tr.device.status().tx_dropped
        assert tr.engine.link.to_host.stats.bytes_lost == 0


def test_disconnect_silences_the_link_and_the_watchdog_acts() -> None:
    with open_transport("sim://?clock=virtual&disconnect=1.0") as tr:
        link = HostLink(tr)
        link.command(Arm())
        link.command(SetCoil(coil=6, current_ma=3000, max_on_ms=5000))
        link.pump(2.0)
        last = max(r.t_s for r in link.received)
        assert last <= 1.01
        # the device lost the host's heartbeats with the link: its watchdog switched the coils off
        assert not tr.device.plant.coil_currents_a.any()
        assert tr.device.faults & FaultCode.WATCHDOG.mask
        with pytest.raises(DeviceTimeout, match="HELLO"):
            link.command(Hello(), retries=1)


def _serve(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "emass", "sim", "serve", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_serve_tcp_prints_its_port_and_outlives_a_client() -> None:
    proc = _serve("--tcp", "0", "--duration", "30")
    try:
        assert proc.stdout is not None
        where = proc.stdout.readline().strip()
        host, port = where.split(":")
        assert host == "127.0.0.1" and int(port) > 0
        for _ in range(2):  # a second client gets the same (still running) device
            with open_transport(f"socket://{where}") as tr:
                link = HostLink(tr)
                assert isinstance(link.command(Hello()), Ack)
                reply = link.wait_for(lambda m: isinstance(m, HelloReply), 1.0, since=0)
                assert reply is not None and reply.board == Board.SIMULATED
        # it listens on the loopback only
        with pytest.raises(OSError):
            socket.create_connection(("127.0.0.2", int(port)), timeout=0.5).close()
    finally:
        proc.terminate()
        proc.wait(timeout=5)


def test_serve_rejects_bad_arguments() -> None:
    proc = _serve("--tcp", "70000")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "70000" in err
    proc = _serve("--pty", "--loss", "3")
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "SIM_LINK_LOSS" in err
    proc = _serve()
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and "--pty" in err


def test_fault_reset_is_sent_after_start() -> None:
    with open_transport("sim://?clock=virtual") as tr:
        link = HostLink(tr)
        link.pump(0.01)
        faults = link.messages(Fault)
        assert faults and faults[0].code == FaultCode.RESET and faults[0].detail == 1


def test_a_scenario_completes_at_9600_baud_with_streams_saturating_the_line() -> None:
    from emass.protocol.messages import ControlLaw, RunScenario, ScenarioResult, ScenarioState, ScenarioStatus

    with open_transport("sim://?clock=virtual&baud=9600") as tr:
        link = HostLink(tr, reply_timeout_s=0.5)
        assert isinstance(link.command(Arm()), Ack)
        mark = link.mark()
        assert isinstance(link.command(RunScenario.predefined(1, law=ControlLaw.IMPROVED)), Ack)
        end = link.wait_for(lambda m: isinstance(m, ScenarioStatus) and m.state != ScenarioState.RUNNING, 5.0,
                            since=mark)
        # periodic frames wait for a quiet transmitter: replies and statuses get through
        assert end is not None and end.result == ScenarioResult.OK
        assert link.tracker.seq.lost == tr.device.status().tx_dropped


@pytest.mark.parametrize(("url", "said"), [("sim://?seed=abc", "seed='abc' must be a whole number"),
                                           ("sim://?loss=x", "loss='x' must be a number")])
def test_a_bad_option_value_says_what_it_must_be(url: str, said: str) -> None:
    with pytest.raises(ConfigError, match=said):
        open_transport(url)
