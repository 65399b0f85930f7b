"""The MAVLink link of the trigger: connection strings, signing keys, rejected frames, long texts, MAVFTP.

What here is independent of the failure bookkeeping and of the coil driver: checking connection strings,
deriving signing keys as MAVProxy does, telling a replayed signed frame from a wrongly signed one (pymavlink
reports both as "Invalid signature"), splitting STATUSTEXT into MAVLink 2 chunks, the MAVFTP refusal that
lets a ground station fall back to the parameter protocol at once, and the ``.tlog`` writer.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from emass.protocol.errors import ConfigError

STATUSTEXT_MAX = 50  # STATUSTEXT.text is char[50]
STATUSTEXT_MAX_CHUNKS = 8  # a longer text is cut: a ground station shows chunks as one line


def signing_key_from_passphrase(passphrase: str) -> bytes:
    """MAVProxy's convention (``signing key PASSPHRASE``): the 32-byte key is sha256(passphrase)."""
    if not passphrase:
        raise ConfigError("the signing passphrase is empty")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_signing_key(text: str) -> bytes:
    """A 64-hex-digit key as such; anything else is a passphrase (sha256, as MAVProxy)."""
    if re.fullmatch(r"[0-9a-fA-F]{64}", text.strip()):
        return bytes.fromhex(text.strip())
    return signing_key_from_passphrase(text)


_MAV_URL_FORMS = ("udpin:HOST:PORT", "udpout:HOST:PORT", "udp:HOST:PORT", "udpbcast:HOST:PORT",
                  "tcp:HOST:PORT", "tcpin:HOST:PORT", "a serial device (/dev/ttyACM0 or /dev/ttyACM0,57600)")


def check_mav_url(url: str) -> None:
    """Reject connection strings pymavlink would misread, naming the accepted forms."""
    if not url:
        raise ConfigError("no MAVLink connection string (e.g. udpin:127.0.0.1:14550)")
    m = re.fullmatch(r"(udpin|udpout|udp|udpbcast|tcp|tcpin):([^:]+):(\d+)", url)
    if m:
        if not 0 < int(m.group(3)) < 65536:
            raise ConfigError(f"MAVLink connection {url!r}: port {m.group(3)} outside 1..65535")
        return
    if url.startswith(("/", "COM")) and re.fullmatch(r"[^,]+(,\d+)?", url):
        return
    raise ConfigError(f"MAVLink connection {url!r} not understood; use {', '.join(_MAV_URL_FORMS)}")


# ---------------------------------------------------------------- rejected frames


@dataclass(frozen=True, slots=True)
class FrameHeader:
    """The header fields of a raw MAVLink 1/2 frame (best effort, for frames the parser rejected)."""

    msg_id: int
    src_system: int
    src_component: int
    signed: bool


def header_fields(raw: bytes) -> FrameHeader:
    if len(raw) >= 10 and raw[0] == 0xFD:
        return FrameHeader(raw[7] | raw[8] << 8 | raw[9] << 16, raw[5], raw[6], bool(raw[2] & 0x01))
    if len(raw) >= 6 and raw[0] == 0xFE:
        return FrameHeader(raw[5], raw[3], raw[4], False)
    return FrameHeader(-1, 0, 0, False)


def signature_verdict(raw: bytes, key: bytes | None) -> str:
    """Why a frame failed pymavlink's signature check: "unsigned", "replay" or "wrong signature".

    pymavlink rejects a signed frame whose timestamp is not newer than its stream's last one with the same
    "Invalid signature" as a forged one. A frame whose signature is right for our key but was refused is a
    replay (or a copy delayed behind a newer frame of its stream): a retransmitting ground station or an
    attacker replaying a capture, not a peer with the wrong key.
    """
    if not header_fields(raw).signed:
        return "unsigned"
    if key is None or len(raw) < 10 + 13:
        return "wrong signature"
    expected = hashlib.sha256(key + raw[:-6]).digest()[:6]
    return "replay" if hmac.compare_digest(expected, raw[-6:]) else "wrong signature"


# ---------------------------------------------------------------- long texts


def statustext_chunks(text: str) -> list[bytes]:
    """STATUSTEXT payloads for ``text``: one if it fits in 50 bytes, else MAVLink 2 chunks of 50 bytes.

    A chunk shorter than 50 bytes ends the text; a text of an exact multiple of 50 bytes gets a final
    chunk holding only the terminating NUL. UTF-8 sequences are not split across chunks.
    """
    data = text.encode("utf-8")
    if len(data) <= STATUSTEXT_MAX:
        return [data]
    chunks: list[bytes] = []
    while data and len(chunks) < STATUSTEXT_MAX_CHUNKS:
        cut = min(STATUSTEXT_MAX, len(data))
        while cut < len(data) and cut > 0 and data[cut] & 0xC0 == 0x80:
            cut -= 1  # do not cut inside a UTF-8 sequence
        chunks.append(data[:cut])
        data = data[cut:]
    if len(chunks[-1]) == STATUSTEXT_MAX and len(chunks) < STATUSTEXT_MAX_CHUNKS:
        chunks.append(b"\x00")
    return chunks


# ---------------------------------------------------------------- MAVFTP

FTP_OPCODE_NAMES = {0: "None", 1: "TerminateSession", 2: "ResetSessions", 3: "ListDirectory", 4: "OpenFileRO",
                    5: "ReadFile", 6: "CreateFile", 7: "WriteFile", 8: "RemoveFile", 9: "CreateDirectory",
                    10: "RemoveDirectory", 11: "OpenFileWO", 12: "TruncateFile", 13: "Rename",
                    14: "CalcFileCRC32", 15: "BurstReadFile", 128: "ACK", 129: "NAK"}
FTP_OP_ACK = 128
FTP_OP_NAK = 129
FTP_ERR_FAIL = 1
FTP_ERR_FILE_NOT_FOUND = 10
FTP_ERR_UNKNOWN_COMMAND = 7
# seq, session, opcode, size, req_opcode, burst_complete, padding, offset; then data[239]
_FTP_HEADER = struct.Struct("<HBBBBBBI")
FTP_PAYLOAD_LEN = 251


def ftp_refusal(request: bytes) -> tuple[bytes, str] | None:
    """The MAVFTP reply of a vehicle without files: (payload, description), or None for a reply (not ours).

    Every request is NAKed (FileNotFound for opens and listings, UnknownCommand otherwise); reset and
    terminate are ACKed, as there is nothing to reset. A ground station (MAVProxy, QGroundControl) that
    asks for ``@PARAM/param.pck`` then falls back to PARAM_REQUEST_LIST at once instead of after its FTP
    timeout.
    """
    if len(request) < _FTP_HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, offset = _FTP_HEADER.unpack_from(request)
    if opcode in (FTP_OP_ACK, FTP_OP_NAK):
        return None
    name = FTP_OPCODE_NAMES.get(opcode, f"opcode {opcode}")
    if opcode in (1, 2):  # TerminateSession, ResetSessions: nothing open, nothing to do
        reply_op, data, why = FTP_OP_ACK, b"", "ACK"
    elif opcode in (3, 4, 11, 14, 15, 5):  # listings, opens, reads, CRC: there are no files
        reply_op, data, why = FTP_OP_NAK, bytes([FTP_ERR_FILE_NOT_FOUND]), "NAK FileNotFound"
    else:
        reply_op, data, why = FTP_OP_NAK, bytes([FTP_ERR_UNKNOWN_COMMAND]), "NAK UnknownCommand"
    header = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, reply_op, len(data), opcode, 0, 0, offset)
    payload = (header + data).ljust(FTP_PAYLOAD_LEN, b"\x00")
    path = request[_FTP_HEADER.size:_FTP_HEADER.size + _size].split(b"\x00")[0].decode("ascii", "replace")
    return payload, f"MAVFTP {name} {path!r}: {why}".replace(" ''", "")


# ---------------------------------------------------------------- .tlog


class TlogWriter:
    """A ``.tlog`` of every MAVLink frame received and sent (MAVProxy's format, which QGC also reads).

    Each frame is written as an 8-byte big-endian time in microseconds since the Unix epoch followed by
    the frame as on the wire. Thread-safe; ``close()`` is idempotent.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO | None = open(self.path, "ab")  # noqa: SIM115 - closed in close()
        self._lock = threading.Lock()
        self.frames = 0

    def write(self, raw: bytes, wall_ns: int | None = None) -> None:
        if not raw:
            return
        stamp = (wall_ns if wall_ns is not None else time.time_ns()) // 1000
        with self._lock:
            if self._fh is None:
                return
            self._fh.write(struct.pack(">Q", stamp) + raw)
            self.frames += 1

    def flush(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.flush()

    def close(self) -> None:
        with self._lock:
            if self._fh is not None:
                self._fh.close()
                self._fh = None
