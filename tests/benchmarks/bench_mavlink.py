#!/usr/bin/env python3
"""Latency of the MAVLink fault trigger: trigger datagram received -> RUN_SCENARIO on the coil-driver link.

    .venv/bin/python tests/benchmarks/bench_mavlink.py --out build/bench/mavlink.json   # make bench-mavlink

The whole product path, as ``emass mavlink`` runs it: a pymavlink ground station sends
MAV_CMD_INJECT_FAILURE over 127.0.0.1 UDP to the endpoint (:class:`MavlinkTrigger`), which drives the real
bench :class:`Session` (run log, catalogue, pre-armed device) through :class:`SessionFaultTarget`; the session
talks over TCP (``socket://``) to the simulated coil driver (``emass sim serve --tcp``, a separate process).

Where the two instants are taken:

* *trigger received*: the endpoint's ``TriggerInfo.rx_monotonic_ns`` = ``time.monotonic_ns()`` right after
  ``select()`` reported the UDP socket readable (before pymavlink reads and parses it);
* *RUN_SCENARIO written*: a relay process sits on the coil-driver link between the session and the
  simulated device (the device end of the link); it decodes the host->device byte stream and stamps
  ``time.monotonic_ns()`` when the ``recv()`` that completes a RUN_SCENARIO frame returns, then forwards
  the bytes. Both are CLOCK_MONOTONIC of the same machine, so they are directly comparable across processes.

Each cycle: OFF for motor m (-> RUN_SCENARIO m'), the harness stops the scenario (STOP_SCENARIO, as an
operator would), OK (-> RUN_SCENARIO 5, neutral), stop again; m cycles 1..4, until ``--cycles`` OFF
triggers (default 1000) were ACCEPTED (refusals, e.g. after a device fault on a loaded machine, are counted
and the cycle repeated). Each executed trigger is paired with the first RUN_SCENARIO frame of its scenario
stamped after its arrival.

Then the real-fault watchers (``--watcher-cycles`` each, default 100), with their default thresholds: a
pymavlink "autopilot" (system 1, component 1, armed) streams ESC_STATUS and SERVO_OUTPUT_RAW at
``--telemetry-hz`` (50); in each cycle one motor's rpm collapses (``esc-status``) or its output saturates
(``motor-output``) until the scenario's RUN_SCENARIO is on the link, then OK returns to neutral. Two figures
per watcher: *detection* from the first faulty sample sent (the condition's onset) to RUN_SCENARIO, which
includes the watcher's hold time (0.2 s rpm, 0.3 s outputs) and up to one sample period by design; and
*processing* from the sample that completed the hold (its ``rx_monotonic_ns``) to RUN_SCENARIO.
"""

from __future__ import annotations

import argparse
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from _targets import check, clear, describe, write_json

TARGETS = {"trigger_to_command_ms_p99": ("<=", 5.0)}
TARGET_P99_MS = TARGETS["trigger_to_command_ms_p99"][1]


# ---------------------------------------------------------------- relay (runs as its own process)


def relay_main(upstream: str, stamps_path: str) -> int:
    """Listen on 127.0.0.1:0, print the port, forward one client to ``upstream``, stamp RUN_SCENARIOs."""
    import select

    from emass.protocol.frames import Decoder
    from emass.protocol.messages import TO_DEVICE, MsgType

    host, port = upstream.rsplit(":", 1)
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    print(server.getsockname()[1], flush=True)
    run_type = int(MsgType.RUN_SCENARIO)
    with open(stamps_path, "w", encoding="utf-8") as out:
        while True:  # one client at a time; a reconnecting session gets a fresh upstream connection
            client, _ = server.accept()
            device = socket.create_connection((host, int(port)))
            for s in (client, device):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            decoder = Decoder(TO_DEVICE)
            open_ = True
            while open_:
                readable, _, _ = select.select([client, device], [], [])
                if client in readable:
                    data = client.recv(65536)
                    t_ns = time.monotonic_ns()
                    if not data:
                        break
                    device.sendall(data)
                    for frame in decoder.feed(data):
                        if frame.type == run_type:
                            out.write(f"{t_ns} {frame.seq} {frame.message.scenario}\n")
                            out.flush()
                if device in readable:
                    data = device.recv(65536)
                    if not data:
                        open_ = False
                        continue
                    client.sendall(data)
            client.close()
            device.close()


# ---------------------------------------------------------------- measurement


def percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    k = (len(s) - 1) * q / 100.0
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def summary(values_ms: list[float]) -> dict[str, float]:
    return {"n": len(values_ms), "p50": round(percentile(values_ms, 50), 4),
            "p90": round(percentile(values_ms, 90), 4), "p95": round(percentile(values_ms, 95), 4),
            "p99": round(percentile(values_ms, 99), 4), "p99_9": round(percentile(values_ms, 99.9), 4),
            "max": round(max(values_ms), 4), "mean": round(statistics.fmean(values_ms), 4),
            "min": round(min(values_ms), 4),
            "share_over_target": round(sum(v > TARGET_P99_MS for v in values_ms) / len(values_ms), 4)}


def _cpu_times() -> tuple[float, float]:
    """(busy, total) jiffies of the whole machine, from /proc/stat (0, 0 where there is none)."""
    try:
        fields = [float(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return 0.0, 0.0
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle + iowait
    return sum(fields) - idle, sum(fields)


class FakeAutopilot:
    """System 1 / component 1, armed: streams ESC_STATUS and SERVO_OUTPUT_RAW; one motor can be failed."""

    def __init__(self, port: int, rate_hz: float, dialect: str) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1,
                                               source_component=1, dialect=dialect)
        self.period_s = 1.0 / rate_hz
        self.failed: tuple[str, int] | None = None  # ("rpm" | "output", motor 1..4)
        self.onset_ns: int | None = None  # monotonic_ns just before the first faulty sample was sent
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def fail(self, kind: str, motor: int) -> None:
        self.onset_ns = None
        self.failed = (kind, motor)

    def _run(self) -> None:
        mav = self.conn.mav
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                mav.heartbeat_send(2, 12, 128 | 1, 0, 4)  # quadrotor, PX4, armed
                next_hb = now + 0.5
            failed = self.failed
            rpm = [5000, 5000, 5000, 5000]
            out = [1500, 1500, 1500, 1500]
            if failed is not None:
                kind, motor = failed
                if kind == "rpm":
                    rpm[motor - 1] = 100
                else:
                    out = [1450, 1450, 1450, 1450]
                    out[motor - 1] = 1990
                if self.onset_ns is None:
                    self.onset_ns = time.monotonic_ns()
            mav.esc_status_send(0, 0, rpm, [16.0] * 4, [3.0] * 4)
            mav.servo_output_raw_send(0, 0, *out, 0, 0, 0, 0)
            self._stop.wait(self.period_s)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.conn.close()


def run_benchmark(cycles: int, workdir: Path, watcher_cycles: int = 100,
                  telemetry_hz: float = 50.0) -> dict[str, Any]:
    from emass.bench.mavlink_dialect import DIALECT_NAME, load_dialect
    from emass.bench.mavlink_session import SessionFaultTarget
    from emass.bench.mavlink_trigger import MAV_RESULT_ACCEPTED, MavlinkTrigger, TriggerConfig
    from emass.bench.mavlink_watchers import WatcherConfig
    from emass.bench.session import Session, SessionConfig
    from pymavlink import mavutil

    load_dialect()  # before the session arms: the import holds the GIL (see emass.bench.mavlink_cli)
    py = sys.executable
    sim = subprocess.Popen([py, "-m", "emass.bench.cli", "sim", "serve", "--tcp", "0", "--ideal-sensing"],
                           stdout=subprocess.PIPE, text=True)
    stamps = workdir / "run_scenario_stamps.txt"
    relay = None
    try:
        assert sim.stdout is not None
        sim_addr = sim.stdout.readline().strip()
        if not sim_addr:
            raise RuntimeError("emass sim serve printed no address")
        # keep draining its stdout so that it can never block on a full pipe
        threading.Thread(target=sim.stdout.read, daemon=True).start()
        relay = subprocess.Popen([py, __file__, "--relay", sim_addr, "--stamps", str(stamps)],
                                 stdout=subprocess.PIPE, text=True)
        assert relay.stdout is not None
        relay_port = int(relay.stdout.readline())
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.bind(("127.0.0.1", 0))
        mav_port = udp.getsockname()[1]
        udp.close()

        cfg = SessionConfig(port=f"socket://127.0.0.1:{relay_port}", data_dir=str(workdir / "runs"),
                            install_signal_handlers=False, operator_note="bench_mavlink")
        with Session(cfg) as session:
            session.arm()  # as `emass mavlink` does: a trigger never waits for ARM
            link_events: list[str] = []
            session.add_event_callback(lambda name, fields: link_events.append(
                f"{name}: {fields.get('reason', '')}") if name.startswith("link_") and name != "link_stats"
                else None)
            target = SessionFaultTarget(session)
            # the watchers look only at system 1 / component 1: the GCS (255) triggers cannot reach them
            endpoint = MavlinkTrigger(TriggerConfig(mav_url=f"udpin:127.0.0.1:{mav_port}",
                                                    failure_enabled=True, telemetry_rate_hz=4.0,
                                                    watchers=WatcherConfig.parse("esc-status,motor-output")),
                                      target).start()
            refusals: list[str] = []  # triggers not ACCEPTED, with the endpoint's reason
            endpoint.on_decision = lambda source, result, text: refusals.append(
                f"{source}: {result} {text}") if result != MAV_RESULT_ACCEPTED else None
            gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{mav_port}", source_system=255,
                                             source_component=190, dialect=DIALECT_NAME)
            failures = 0

            def trigger(ftype: int, motor: int) -> int:
                gcs.mav.command_long_send(0, 0, 420, 0, 101, ftype, motor, 0, 0, 0, 0)
                ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5.0)
                if ack is None:
                    raise RuntimeError(f"no COMMAND_ACK for INJECT_FAILURE type {ftype} motor {motor}")
                return int(ack.result)

            rearms = 0

            def stop_and_rearm() -> None:
                """Operator stop; then make sure the device is armed again before the next trigger, so that
                every trigger meets the state `emass mavlink` keeps (pre-armed): a disarmed device would add
                an ARM round trip, which is measured separately by the session's own benchmark."""
                nonlocal rearms
                session.stop_scenario()
                end = time.monotonic() + 2.0
                while time.monotonic() < end and session.scenario_state().state == "RUNNING":
                    time.sleep(0.0005)
                if session.device_faults:
                    session.clear_faults()
                # the device reports its state in its 5 Hz HEARTBEAT: RUNNING until the next one is fine
                if session.scenario_state().device_state not in ("ARMED", "RUNNING"):
                    rearms += 1
                    session.arm()

            # the simulated mechanism's host-side magnet-lost interlock trips when a scenario is stopped
            # after a few ms (the magnets coast between gates); irrelevant to this latency: off, and logged
            session.disable_interlock("magnet_lost", by="bench_mavlink")
            load_before = os.getloadavg()  # other work on the machine shifts the tail: recorded with it
            busy0, total0 = _cpu_times()
            t0 = time.monotonic()
            accepted_off = attempts = 0
            while accepted_off < cycles and attempts < cycles + cycles // 5:
                motor = attempts % 4 + 1
                attempts += 1
                if trigger(1, motor) == MAV_RESULT_ACCEPTED:
                    accepted_off += 1
                else:
                    failures += 1
                stop_and_rearm()
                if trigger(0, motor) != MAV_RESULT_ACCEPTED:
                    failures += 1
                stop_and_rearm()
            wall_s = time.monotonic() - t0
            # the watchers: onset of the fault -> trip, cycle by cycle
            watcher_onsets: list[tuple[str, int, int]] = []  # (watcher, onset_ns, trigger_log index)
            watcher_misses = 0
            if watcher_cycles > 0:
                fc = FakeAutopilot(mav_port, telemetry_hz, DIALECT_NAME)
                time.sleep(0.3)  # armed, every motor reported
                try:
                    for i in range(2 * watcher_cycles):
                        kind, watcher = (("rpm", "esc-status"), ("output", "motor-output"))[i % 2]
                        motor = i // 2 % 4 + 1
                        n_before = len(endpoint.trigger_log)
                        fc.fail(kind, motor)
                        end = time.monotonic() + 3.0
                        while time.monotonic() < end and len(endpoint.trigger_log) == n_before:
                            time.sleep(0.0005)
                        fc.failed = None
                        if len(endpoint.trigger_log) == n_before or fc.onset_ns is None:
                            watcher_misses += 1
                        else:
                            watcher_onsets.append((watcher, fc.onset_ns, n_before))
                        stop_and_rearm()
                        if trigger(0, motor) != MAV_RESULT_ACCEPTED:
                            failures += 1
                        stop_and_rearm()
                        time.sleep(2.5 / telemetry_hz)  # normal samples again before the next onset
                finally:
                    fc.close()
            busy1, total1 = _cpu_times()
            load_after = os.getloadavg()
            endpoint.stop()
            gcs.close()
            triggers = list(endpoint.trigger_log)
            stats = endpoint.stats
        time.sleep(0.2)  # the relay has flushed every line before the session closed the link
    finally:
        if relay is not None:
            relay.terminate()
            relay.wait(timeout=5)
        sim.terminate()
        sim.wait(timeout=5)

    frames: list[tuple[int, int, int]] = []
    seen_seq: set[int] = set()
    for line in stamps.read_text().splitlines():
        t_ns, seq, scen = map(int, line.split())
        if seq in seen_seq:
            continue  # a retransmission (same seq) of a command already stamped
        seen_seq.add(seq)
        frames.append((t_ns, seq, scen))
    # pair each executed trigger with the first RUN_SCENARIO of the expected scenario stamped after it (the
    # cycles are sequential: a trigger's ACK is awaited before the next one is sent); frames of triggers that
    # failed after writing (NACK, retries) stay unpaired and are counted
    off_ms: list[float] = []
    ok_ms: list[float] = []
    endpoint_ms: list[float] = []
    session_ms: list[float] = []  # session call -> RUN_SCENARIO on the link (the bench session's share)
    detection_ms: dict[str, list[float]] = {"esc-status": [], "motor-output": []}
    processing_ms: dict[str, list[float]] = {"esc-status": [], "motor-output": []}
    onset_of = {index: (watcher, onset_ns) for watcher, onset_ns, index in watcher_onsets}
    j = 0
    unpaired_frames = 0
    for k, (info, action, called_ns) in enumerate(triggers):
        expected = 5 if action == "neutral" else {"I": 1, "II": 2, "III": 3, "IV": 4}[action.split()[1]]
        while j < len(frames) and (frames[j][0] < info.rx_monotonic_ns or frames[j][2] != expected):
            j += 1
            unpaired_frames += 1
        if j == len(frames):
            raise RuntimeError(f"no RUN_SCENARIO {expected} on the link after the trigger {action}")
        t_ns = frames[j][0]
        j += 1
        if info.source.startswith("watcher:"):
            watcher, onset_ns = onset_of.get(k, (info.source.split(":", 1)[1], None))
            processing_ms[watcher].append((t_ns - info.rx_monotonic_ns) / 1e6)
            if onset_ns is not None:
                detection_ms[watcher].append((t_ns - onset_ns) / 1e6)
            continue
        (ok_ms if action == "neutral" else off_ms).append((t_ns - info.rx_monotonic_ns) / 1e6)
        # the endpoint's share: datagram readable -> the session's start_scenario/neutral called
        endpoint_ms.append((called_ns - info.rx_monotonic_ns) / 1e6)
        session_ms.append((t_ns - called_ns) / 1e6)
    unpaired_frames += len(frames) - j
    both = off_ms + ok_ms
    return {
        "trigger_to_command_ms_p50": summary(off_ms)["p50"],
        "trigger_to_command_ms_p90": summary(off_ms)["p90"],
        "trigger_to_command_ms_p99": summary(off_ms)["p99"],
        "targets": describe(TARGETS),
        "off_triggers": summary(off_ms),
        "ok_triggers": summary(ok_ms) if ok_ms else None,
        "all_triggers": summary(both),
        "endpoint_share_ms": summary(endpoint_ms),
        "session_share_ms": summary(session_ms),
        "watchers": {w: {"detection_ms": summary(detection_ms[w]) if detection_ms[w] else None,
                         "processing_ms": summary(processing_ms[w]) if processing_ms[w] else None}
                     for w in detection_ms},
        "watcher_detection_ms_p50": {w: summary(v)["p50"] for w, v in detection_ms.items() if v},
        "watcher_detection_ms_p99": {w: summary(v)["p99"] for w, v in detection_ms.items() if v},
        "watcher_cycles_missed": watcher_misses,
        "refusals": refusals[:20],
        "watcher_telemetry_hz": telemetry_hz,
        "cycles": attempts,
        "failed_triggers": failures,
        "unpaired_run_scenario_frames": unpaired_frames,
        "rearms_between_triggers": rearms,
        "link_events": link_events,
        "duplicates": stats.duplicates,
        "acks": stats.acks,
        "wall_s": round(wall_s, 2),
        "path": "pymavlink GCS -UDP-> MavlinkTrigger -> Session -TCP-> relay (stamp) -TCP-> emass sim serve",
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "cpus": os.cpu_count(),
                    "load_average_1_5_15_before": [round(x, 2) for x in load_before],
                    "load_average_1_5_15_after": [round(x, 2) for x in load_after],
                    # all processes, this benchmark's included, while the triggers ran
                    "cpu_busy_percent_during": round(100.0 * (busy1 - busy0) / (total1 - total0), 1)
                    if total1 > total0 else None},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("build/bench/mavlink.json"))
    parser.add_argument("--cycles", type=int, default=1000, help="OFF triggers to measure (>= 1000 for the "
                        "issue's figure); each cycle also measures one OK trigger")
    parser.add_argument("--watcher-cycles", type=int, default=100,
                        help="fault onsets per watcher (esc-status, motor-output); 0 = skip")
    parser.add_argument("--telemetry-hz", type=float, default=50.0,
                        help="rate of the fake autopilot's ESC_STATUS / SERVO_OUTPUT_RAW (50)")
    parser.add_argument("--relay", help=argparse.SUPPRESS)
    parser.add_argument("--stamps", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.relay:
        return relay_main(args.relay, args.stamps)
    clear(args.out)
    with tempfile.TemporaryDirectory(prefix="emass-bench-mavlink-") as tmp:
        result = run_benchmark(args.cycles, Path(tmp), args.watcher_cycles, args.telemetry_hz)
    write_json(args.out, result)
    off, ok = result["off_triggers"], result["ok_triggers"]
    print(f"trigger -> RUN_SCENARIO on the coil-driver link, {off['n']} OFF triggers: "
          f"p50 {off['p50']:.3f} ms, p90 {off['p90']:.3f} ms, p99 {off['p99']:.3f} ms, "
          f"max {off['max']:.3f} ms (target p99 <= {TARGET_P99_MS} ms)")
    if ok:
        print(f"  {ok['n']} OK triggers (-> RUN_SCENARIO neutral): p50 {ok['p50']:.3f} ms, "
              f"p99 {ok['p99']:.3f} ms")
    ep = result["endpoint_share_ms"]
    print(f"  of which the MAVLink endpoint (datagram -> session call): p50 {ep['p50']:.3f} ms, "
          f"p99 {ep['p99']:.3f} ms")
    ss = result["session_share_ms"]
    print(f"  and the bench session (start_scenario called -> frame on the link): p50 {ss['p50']:.3f} ms, "
          f"p99 {ss['p99']:.3f} ms")
    for name, w in result["watchers"].items():
        det, proc = w["detection_ms"], w["processing_ms"]
        if det and proc:
            hz = result["watcher_telemetry_hz"]
            print(f"  watcher {name} ({det['n']} onsets at {hz:g} Hz): fault onset -> "
                  f"RUN_SCENARIO p50 {det['p50']:.1f} ms, p99 {det['p99']:.1f} ms (hold included); "
                  f"completing sample -> RUN_SCENARIO p50 {proc['p50']:.3f} ms, p99 {proc['p99']:.3f} ms")
    m = result["machine"]
    print(f"  machine: load average (1/5/15 min) {m['load_average_1_5_15_before']} before, "
          f"{m['load_average_1_5_15_after']} after, on {m['cpus']} CPUs; all CPUs "
          f"{m['cpu_busy_percent_during']} % busy during the run")
    print(f"  triggers not ACCEPTED {result['failed_triggers']}, re-arms between triggers "
          f"{result['rearms_between_triggers']}, wall {result['wall_s']} s; written {args.out}")
    return check(result, TARGETS)


if __name__ == "__main__":
    sys.exit(main())
