#!/usr/bin/env python3
"""A streaming coil-driver stand-in for ``bench_bench.py``: answers the handshake, then streams frames.

    streaming_device.py max 0          # as fast as the socket takes
    streaming_device.py paced 11520    # bytes per second (115200 baud, 8N1)

Listens on 127.0.0.1 (any free port, printed on the first line) for one connection. The stream is
TILT_SAMPLE and MAGNET_STATE alternately, each with its own consecutive counter, in device seq order (SPEC
§4), so the host can check that nothing is lost; ``paced`` adds a DEVICE HEARTBEAT every 0.2 s.
"""

from __future__ import annotations

import select
import socket
import sys
import time

from emass.protocol.frames import Decoder, encode_message
from emass.protocol.messages import (
    PARAM_SPECS,
    Ack,
    Board,
    DeviceHeartbeat,
    GetParam,
    Hello,
    HelloReply,
    MagnetState,
    Message,
    ParamValue,
    TiltSample,
    is_command,
)

HANDSHAKE_FRAMES = 2 + 1 + len(PARAM_SPECS)  # ACK + HELLO_REPLY, then ACK + one PARAM_VALUE per parameter


class Stream:
    def __init__(self) -> None:
        self.seq = 0
        self.idx = 0

    def frame(self, msg: Message) -> bytes:
        w = encode_message(msg, self.seq)
        self.seq = (self.seq + 1) & 0xFFFF
        return w

    def stream_frame(self, device_us: int) -> bytes:
        i = self.idx // 2
        t = device_us & 0xFFFFFFFF
        if self.idx % 2 == 0:
            m: Message = TiltSample(
                counter=i & 0xFFFF, device_time_us=t, roll_cdeg=(i % 200) - 100, pitch_cdeg=50
            )
        else:
            m = MagnetState(
                counter=i & 0xFFFF,
                device_time_us=t,
                angle1_cdeg=9000,
                velocity1_ddeg_s=0,
                angle2_cdeg=27000,
                velocity2_ddeg_s=0,
                flags=3,
            )
        self.idx += 1
        return self.frame(m)


def main() -> int:
    mode, rate = sys.argv[1], float(sys.argv[2])
    st = Stream()
    frames: list[bytes] = []
    if mode == "max":
        # 2 x 65536 frames following the handshake's seq: seq and both counters wrap exactly, so the list
        # repeats without a gap; encoded before the host connects so that streaming starts at full speed
        st.seq = HANDSHAKE_FRAMES
        frames = [st.stream_frame(k * 2500) for k in range(131072)]
        st.seq = 0
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    print(srv.getsockname()[1], flush=True)
    conn, _ = srv.accept()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn.setblocking(False)
    dec = Decoder("to_device")
    t0 = time.monotonic()
    streaming = False
    out = bytearray()  # whole frames only: a reply never splits a stream frame
    pos = 0
    budget = 0.0
    last = time.monotonic()
    hb_next = 0.0
    while True:
        r, w, _ = select.select([conn], [conn] if (streaming or out) else [], [], 0.002)
        if r:
            try:
                data = conn.recv(65536)
            except BlockingIOError:
                data = b""
            else:
                if not data:
                    return 0
            for fr in dec.feed(data):
                if not is_command(fr.type):
                    continue
                replies: list[Message] = [Ack(acked_seq=fr.seq, acked_type=fr.type)]
                if isinstance(fr.message, Hello):
                    replies.append(
                        HelloReply(
                            protocol=1,
                            protocol_minor=0,
                            fw_major=0,
                            fw_minor=1,
                            fw_patch=0,
                            build_hash=bytes(8),
                            board=Board.SIMULATED,
                            coil_count=32,
                            gate_count=32,
                            capabilities=5,
                            device_time_us=0,
                            max_payload=96,
                        )
                    )
                if isinstance(fr.message, GetParam):
                    replies += [ParamValue(param=p, value=s.default) for p, s in PARAM_SPECS.items()]
                    streaming = True
                out += b"".join(st.frame(m) for m in replies)
        now = time.monotonic()
        if streaming and mode == "max":
            while len(out) < 65536:
                out += b"".join(frames[pos : pos + 2048])
                pos = (pos + 2048) % len(frames)
        elif streaming:
            budget = min(budget + (now - last) * rate, rate * 0.05)
            last = now
            dev_us = int((now - t0) * 1e6)
            if now >= hb_next:
                hb_next = now + 0.2
                out += st.frame(
                    DeviceHeartbeat(
                        device_time_us=dev_us & 0xFFFFFFFF,
                        state=0,
                        faults=0,
                        rx_frames=0,
                        rx_errors=0,
                        tx_dropped=0,
                    )
                )
            while len(out) < budget:
                out += st.stream_frame(dev_us)
        if out and w:
            n = len(out) if (mode == "max" or not streaming) else min(len(out), int(budget))
            if n > 0:
                try:
                    sent = conn.send(bytes(out[:n]))
                except BlockingIOError:
                    sent = 0
                del out[:sent]
                budget -= sent
        if mode != "max":
            time.sleep(0.005)


if __name__ == "__main__":
    raise SystemExit(main())
