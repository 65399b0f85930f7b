"""``emass protocol ...``: look at the bytes of a link.

* ``emass protocol decode FILE``: decode a capture: a spy log (``spy://...?file=``; TX is read as host→device,
  RX as device→host), a raw binary capture, or a hex text file (``--hex``).
* ``emass protocol listen URL``: open a link and print every frame that arrives (optionally after sending
  HELLO and keeping the device's watchdog fed with HEARTBEATs), then the decoder statistics.
* ``emass protocol encode NAME field=value ...``: print the wire bytes of one message as hex.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import fields
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from emass.protocol.errors import EmassError

if TYPE_CHECKING:
    from emass.protocol.frames import DecoderStats, Frame, LinkTracker
    from emass.protocol.messages import Message

# The message and frame modules are imported by the commands, not here: `emass --help` builds every
# part's parser and must not pay for the message tables (the same values as emass.protocol.messages).
TO_HOST = "to_host"
TO_DEVICE = "to_device"


def _cli_error(message: str) -> Exception:
    from emass.protocol.errors import UsageError

    return UsageError(message)


def describe(msg: Message | None) -> str:
    """``field=value`` text of a message, enum values by name."""
    if msg is None:
        return ""
    parts = []
    for f in fields(msg):  # type: ignore[arg-type]
        v = getattr(msg, f.name)
        if isinstance(v, Enum):
            v = v.name if v.name else int(v)
        elif isinstance(v, bytes):
            v = v.hex()
        elif isinstance(v, str):
            v = json.dumps(v, ensure_ascii=False)
        elif isinstance(v, tuple):
            v = "[" + ",".join(str(x) for x in v) + "]"
        parts.append(f"{f.name}={v}")
    return " ".join(parts)


def frame_line(frame: Frame, direction: str, t_s: float | None = None) -> str:
    from emass.protocol.messages import MsgType

    name = MsgType(frame.type).name if frame.type in MsgType._value2member_map_ else f"0x{frame.type:02x}"
    arrow = "<-" if direction == TO_HOST else "->"
    stamp = f"{t_s:12.6f} " if t_s is not None else ""
    return f"{stamp}{arrow} seq={frame.seq:<5d} {name:<15s} {describe(frame.message)}"


def frame_json(frame: Frame, direction: str, t_s: float | None = None) -> str:
    rec: dict[str, Any] = {"direction": direction, "type": frame.type, "seq": frame.seq}
    if t_s is not None:
        rec["t_s"] = t_s
    if frame.message is not None:
        rec["name"] = frame.message.NAME
        rec["fields"] = frame.message.to_fields()
    rec["payload_hex"] = frame.payload.hex()
    return json.dumps(rec, ensure_ascii=False)


def _print_stats(out: TextIO, label: str, stats: DecoderStats, tracker: LinkTracker | None = None) -> None:
    from emass.protocol.frames import DecoderStats

    d = stats.as_dict()
    errors = " ".join(f"{k}={d[k]}" for k in DecoderStats.ERROR_COUNTERS if d[k])
    line = f"# {label}: frames={d['frames']} resyncs={d['resyncs']} bytes={d['bytes_received']} "
    line += f"discarded={d['bytes_discarded']}" + (f" ({errors})" if errors else "")
    if tracker is not None:
        s = tracker.summary()
        line += f" seq_lost={s['frames_lost']}"
    print(line, file=out)


def _looks_like_spy_log(data: bytes) -> bool:
    head = data[:200]
    try:
        text = head.decode("ascii")
    except UnicodeDecodeError:
        return False
    return text.startswith("# spy") or (len(text) > 20 and text[12:16] in (" TX ", " RX "))


def cmd_decode(args: argparse.Namespace) -> int:
    from emass.protocol.frames import Decoder, LinkTracker
    from emass.protocol.transport import read_spy_log

    path = Path(args.file)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise _cli_error(f"cannot read {path}: {exc.strerror}") from None
    out = sys.stdout
    fmt = frame_json if args.json else frame_line
    if args.hex:
        text = data.decode("ascii", "replace")
        try:
            data = bytes.fromhex("".join(text.split()))
        except ValueError as exc:
            raise _cli_error(f"{path} is not hex text: {exc}") from None
    if not args.hex and (args.spy or (not args.raw and _looks_like_spy_log(data))):
        try:
            records = read_spy_log(path)
        except EmassError as exc:
            raise _cli_error(str(exc)) from None
        decoders = {"TX": Decoder(TO_DEVICE), "RX": Decoder(TO_HOST)}
        tracker = LinkTracker()
        for rec in records:
            direction = TO_DEVICE if rec.direction == "TX" else TO_HOST
            for frame in decoders[rec.direction].feed(rec.data):
                if direction == TO_HOST:
                    tracker.observe(frame)
                print(fmt(frame, direction, rec.t_s), file=out)
        _print_stats(out, "host->device (TX)", decoders["TX"].stats)
        _print_stats(out, "device->host (RX)", decoders["RX"].stats, tracker)
        return 0
    direction = args.direction or TO_HOST
    dec = Decoder(direction)
    tracker = LinkTracker()
    for frame in dec.feed(data):
        if direction == TO_HOST:
            tracker.observe(frame)
        print(fmt(frame, direction), file=out)
    _print_stats(out, direction, dec.stats, tracker if direction == TO_HOST else None)
    return 0


def cmd_listen(args: argparse.Namespace) -> int:
    from emass.protocol.frames import Decoder, LinkTracker, encode_message
    from emass.protocol.messages import Hello, HostHeartbeat
    from emass.protocol.transport import open_transport

    options: dict[str, Any] = {}
    if args.baudrate:
        options["baudrate"] = args.baudrate
    try:
        transport = open_transport(args.url, **options)
    except EmassError as exc:
        raise _cli_error(str(exc)) from None
    out = sys.stdout
    fmt = frame_json if args.json else frame_line
    dec = Decoder(TO_HOST)
    tracker = LinkTracker()
    clock = transport.clock
    seq = 0
    try:
        start = clock.monotonic()
        next_hb = start
        if args.hello:
            transport.write(encode_message(Hello(), seq))
            seq += 1
        while args.duration is None or clock.monotonic() - start < args.duration:
            now = clock.monotonic()
            if args.heartbeat and now >= next_hb:
                transport.write(encode_message(HostHeartbeat(int((now - start) * 1000) & 0xFFFF_FFFF), seq))
                seq = (seq + 1) & 0xFFFF
                next_hb = now + args.heartbeat
            for frame in dec.feed(transport.read(4096, timeout=0.05)):
                tracker.observe(frame)
                print(fmt(frame, TO_HOST, clock.monotonic() - start), file=out, flush=True)
            if args.count is not None and dec.stats.frames >= args.count:
                break
    except KeyboardInterrupt:
        pass
    except EmassError as exc:
        raise _cli_error(str(exc)) from None
    finally:
        transport.close()
    _print_stats(out, f"{args.url} device->host", dec.stats, tracker)
    return 0


def _by_name() -> dict[tuple[str, str], type[Message]]:
    """Every message class by its SPEC name and direction."""
    from emass.protocol.messages import ALL_MESSAGES

    return {(c.NAME, c.DIRECTION): c for c in ALL_MESSAGES}


def _parse_value(text: str) -> Any:
    if text.startswith("[") or text.startswith('"'):
        return json.loads(text)
    for conv in (lambda s: int(s, 0), float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def cmd_encode(args: argparse.Namespace) -> int:
    from emass.protocol.frames import encode_message

    by_name = _by_name()
    name = args.name.upper()
    direction = args.direction
    if direction is None:
        candidates = [d for (n, d) in by_name if n == name]
        if not candidates:
            known = ", ".join(sorted({n for n, _ in by_name}))
            raise _cli_error(f"unknown message {args.name!r}; known: {known}")
        direction = TO_DEVICE if TO_DEVICE in candidates else candidates[0]
    cls = by_name.get((name, direction))
    if cls is None:
        raise _cli_error(f"message {name} is not sent {direction.replace('_', ' ')}")
    values: dict[str, Any] = {}
    for item in args.fields:
        key, sep, val = item.partition("=")
        if not sep:
            raise _cli_error(f"field {item!r} must be written name=value")
        values[key] = _parse_value(val)
    try:
        msg = cls.from_fields(values)
        wire = encode_message(msg, args.seq)
    except (EmassError, TypeError) as exc:
        raise _cli_error(f"{name}: {exc}") from None
    print(wire.hex())
    return 0


def register(subparsers: Any) -> None:
    """Add ``emass protocol ...`` to the ``emass`` command line."""
    p = subparsers.add_parser("protocol", help="decode captures, listen to a link, encode messages")
    sub = p.add_subparsers(dest="protocol_command", metavar="SUBCOMMAND")

    d = sub.add_parser("decode", help="decode a spy log, a binary capture or a hex file")
    d.add_argument("file")
    kind = d.add_mutually_exclusive_group()
    kind.add_argument("--spy", action="store_true", help="the file is a spy:// log (default: detected)")
    kind.add_argument("--raw", action="store_true", help="the file is raw bytes of one direction")
    kind.add_argument("--hex", action="store_true", help="the file is hex text of one direction")
    d.add_argument("--direction", choices=(TO_HOST, TO_DEVICE), help="direction of a raw/hex capture")
    d.add_argument("--json", action="store_true", help="one JSON object per frame")
    d.set_defaults(func=cmd_decode)

    listen = sub.add_parser("listen", help="print the frames a device sends on a link")
    listen.add_argument("url", help="/dev/ttyUSB0, /dev/rfcomm0, socket://host:port, sim://, spy://...")
    listen.add_argument("--baudrate", type=int, default=None)
    listen.add_argument("--duration", type=float, default=None, help="seconds (default: until Ctrl-C)")
    listen.add_argument("--count", type=int, default=None, help="stop after this many frames")
    listen.add_argument("--hello", action="store_true", help="send HELLO first")
    listen.add_argument("--heartbeat", type=float, default=0.0, metavar="S",
                        help="send a HEARTBEAT every S seconds (does not arm anything)")  # fmt: skip
    listen.add_argument("--json", action="store_true")
    listen.set_defaults(func=cmd_listen)

    e = sub.add_parser("encode", help="print the wire bytes of one message as hex")
    e.add_argument("name", help="SPEC name, e.g. SET_COIL")
    e.add_argument("fields", nargs="*", help="name=value (lists as JSON: coils1=[9,10])")
    e.add_argument("--seq", type=int, default=0)
    e.add_argument("--direction", choices=(TO_HOST, TO_DEVICE), default=None,
                   help="for HEARTBEAT: to_device (host layout, default) or to_host")  # fmt: skip
    e.set_defaults(func=cmd_encode)
    p.set_defaults(func=lambda args: (p.print_help(), 0)[1])
