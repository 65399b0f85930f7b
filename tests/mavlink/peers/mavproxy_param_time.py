#!/usr/bin/env python3
"""Time from MAVProxy's start to its parameter list of the bridge (MAVFTP first, then PARAM_REQUEST_LIST).

    .venv/bin/python tests/mavlink/peers/mavproxy_param_time.py --runs 3

MAVProxy's ``param`` module asks for ``@PARAM/param.pck`` over MAVFTP before it falls back to
PARAM_REQUEST_LIST: with a vehicle that ignores MAVFTP the fallback waits for the FTP timeout. The bridge
(:class:`MavlinkTrigger`, here with an in-memory target: parameters need no coil driver) runs in this
process; MAVProxy 1.8.75 with only its ``param`` and ``ftp`` modules is the peer, its target set to the
bridge (system 1, component 191; MAVProxy passes messages only from its target system to these modules).
Prints one JSON line: seconds from MAVProxy's start to "Received N parameters", each run and the median.
``--ignore-ftp`` makes the bridge ignore MAVFTP as it did before it NAKed it (the figure to compare with).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from emass.bench.mavlink_trigger import MavlinkTrigger, TriggerConfig  # noqa: E402
from mavlink_support import RecordingTarget, free_udp_port  # noqa: E402


def one_run(timeout_s: float, ignore_ftp: bool) -> float | None:
    """Seconds until MAVProxy printed "Received N parameters", None on timeout."""
    port = free_udp_port()
    endpoint = MavlinkTrigger(TriggerConfig(mav_url=f"udpin:127.0.0.1:{port}"), RecordingTarget())
    if ignore_ftp:
        endpoint._handle_ftp = lambda msg: None  # type: ignore[method-assign]
    endpoint.start()
    exe = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    with tempfile.TemporaryDirectory() as work:
        t0 = time.monotonic()
        proc = subprocess.Popen([sys.executable, exe, f"--master=udpout:127.0.0.1:{port}", "--no-state",
                                 "--mav20", "--default-modules=param,ftp", "--target-system=1",
                                 "--target-component=191"],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, cwd=work, bufsize=1)
        try:
            done: list[float] = []

            def read() -> None:
                assert proc.stdout is not None
                for line in proc.stdout:
                    if "Received" in line and "parameters" in line and not done:
                        done.append(time.monotonic() - t0)

            threading.Thread(target=read, daemon=True).start()
            while time.monotonic() - t0 < timeout_s and not done:
                time.sleep(0.02)
            return done[0] if done else None
        finally:
            proc.kill()
            proc.wait()
            endpoint.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=40.0)
    ap.add_argument("--ignore-ftp", action="store_true", help="the bridge ignores MAVFTP (as before)")
    args = ap.parse_args()
    times = [one_run(args.timeout, args.ignore_ftp) for _ in range(args.runs)]
    done = [t for t in times if t is not None]
    print(json.dumps({"mavftp": "ignored" if args.ignore_ftp else "NAK",
                      "seconds_to_params": [None if t is None else round(t, 2) for t in times],
                      "median_s": round(statistics.median(done), 2) if done else None}))
    return 0 if len(done) == len(times) else 1


if __name__ == "__main__":
    sys.exit(main())
