"""The firmware core as a host library (``firmware_arduino/sitl``), loaded with ctypes.

The library is the Arduino firmware's portable core and protocol code, compiled for this machine with the
simulated board of ``firmware_arduino/sitl/sitl_board.cpp`` around it: the device that ``sim://`` serves is
the code that is flashed, on a faster clock. It is compiled on first use with the system C++ compiler
(``c++ -O2``) into ``$EMASS_CACHE_DIR`` (default ``~/.cache/emass``, as the physics kernel), named by a hash
of its sources, so an edited source is rebuilt.

:class:`Firmware` is one device: bytes, gate edges, accelerometer and (for ideal sensing) true positions
in; main-loop passes to a device time; bytes, coil outputs and status out. Times are device microseconds
(u32, wrapping like the Mega's ``micros()``).
"""

from __future__ import annotations

import ctypes as C
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from emass.protocol.errors import EmassError
from emass.sim_backend.physics.kernel import build_c_library, c_library_path

ABI = 3
"""EMASS_SITL_ABI of emass_sitl.h this module speaks."""


class FirmwareBuildError(EmassError, RuntimeError):
    """The firmware library could not be built or loaded."""


def firmware_dir() -> Path:
    """``firmware_arduino/`` of this source tree (``$EMASS_FIRMWARE_DIR`` overrides)."""
    if "EMASS_FIRMWARE_DIR" in os.environ:
        return Path(os.environ["EMASS_FIRMWARE_DIR"])
    return Path(__file__).resolve().parents[1] / "firmware_arduino"


def _sources() -> tuple[list[Path], list[Path], list[Path]]:
    """(C++ sources, headers, include directories) of the library."""
    fw = firmware_dir()
    proto = fw.parent / "protocol" / "cpp"
    dirs = [fw / "sitl", fw / "core", proto]
    missing = [d for d in dirs if not d.is_dir()]
    if missing:
        raise FirmwareBuildError(f"the firmware sources are not at {missing[0]} (set EMASS_FIRMWARE_DIR to "
                                 "the "
                                 "firmware_arduino folder of an E-MASS source tree)")
    srcs = sorted(p for d in dirs for p in d.glob("*.cpp"))
    hdrs = sorted(p for d in dirs for p in d.glob("*.h"))
    return srcs, hdrs, dirs


CXXFLAGS = ["-std=c++11", "-O2", "-fPIC", "-shared", "-fno-exceptions", "-fno-rtti", "-Wall", "-Wextra",
            "-Werror", "-Wno-missing-field-initializers"]


def _flags() -> list[str]:
    return [*CXXFLAGS, *(f"-I{d}" for d in _sources()[2])]


def library_path() -> Path:
    """Where the library for the present sources is (or will be) built."""
    srcs, hdrs, _ = _sources()
    return c_library_path("emass_fw_sitl", tuple(srcs), tuple(hdrs), _flags())


class Config(C.Structure):
    """emass_sitl_config."""

    _fields_ = [("capabilities", C.c_uint16), ("board", C.c_uint8), ("reset_cause", C.c_uint8),
                ("build_hash", C.c_uint8 * 8), ("gate_levels", C.c_uint32), ("start_us", C.c_uint32),
                ("pass_us", C.c_uint32), ("baud", C.c_uint32 * 2), ("imu_present", C.c_uint8),
                ("force_ideal", C.c_uint8)]


class Status(C.Structure):
    """emass_sitl_status."""

    _fields_ = [("now_us", C.c_uint32), ("state", C.c_uint8), ("scenario_state", C.c_uint8),
                ("scenario_result", C.c_uint8), ("scenario_law", C.c_uint8), ("faults", C.c_uint16),
                ("tx_dropped", C.c_uint16), ("energised", C.c_uint32), ("negative", C.c_uint32),
                ("angle_e4", C.c_int32 * 2), ("velocity_mdeg_s", C.c_int32 * 2),
                ("estimate_flags", C.c_uint8),
                ("ideal_run", C.c_uint8), ("last_fault_code", C.c_uint8), ("last_fault_detail", C.c_uint8),
                ("passes", C.c_uint32), ("rx_overflows", C.c_uint32), ("gate_overflows", C.c_uint32)]


_LIB: C.CDLL | None = None
_LOCK = threading.Lock()


def lib() -> C.CDLL:
    """The loaded library (built first if needed)."""
    global _LIB
    with _LOCK:
        if _LIB is None:
            srcs, hdrs, _ = _sources()
            path = build_c_library("emass_fw_sitl", tuple(srcs), tuple(hdrs), _flags(), cxx=True,
                                   error=FirmwareBuildError)
            try:
                L = C.CDLL(str(path))
            except OSError as exc:
                raise FirmwareBuildError(f"cannot load the firmware library {path}: {exc}") from exc
            if L.emass_sitl_abi() != ABI:
                raise FirmwareBuildError(f"{path}: ABI {L.emass_sitl_abi()}, this module speaks {ABI}")
            u8, u16, u32, vp = C.c_uint8, C.c_uint16, C.c_uint32, C.c_void_p
            L.emass_sitl_size.restype = C.c_size_t
            L.emass_sitl_begin.argtypes = [vp, C.POINTER(Config)]
            L.emass_sitl_rx.argtypes = [vp, u8, C.c_char_p, u32, u32, u32]
            L.emass_sitl_rx.restype = u32
            L.emass_sitl_gate.argtypes = [vp, u32, u8, u8]
            L.emass_sitl_accel.argtypes = [vp, C.c_int16, C.c_int16, C.c_int16]
            L.emass_sitl_truth.argtypes = [vp, C.POINTER(C.c_int32), C.POINTER(C.c_int32)]
            L.emass_sitl_run.argtypes = [vp, u32, u32]
            L.emass_sitl_run.restype = u32
            L.emass_sitl_take_tx.argtypes = [vp, u8, C.POINTER(u8), u32, C.POINTER(u32), C.POINTER(u16), u32]
            L.emass_sitl_take_tx.restype = u32
            L.emass_sitl_take_coils.argtypes = [vp, C.POINTER(u32), C.POINTER(u32), C.POINTER(u32), u32]
            L.emass_sitl_take_coils.restype = u32
            L.emass_sitl_tx_chunks.argtypes = [vp, u8]
            L.emass_sitl_tx_chunks.restype = u32
            L.emass_sitl_next_accel_us.argtypes = [vp]
            L.emass_sitl_next_accel_us.restype = u32
            L.emass_sitl_get_status.argtypes = [vp, C.POINTER(Status)]
            L.emass_sitl_param.argtypes = [vp, u8]
            L.emass_sitl_param.restype = C.c_float
            _LIB = L
        return _LIB


@dataclass(frozen=True, slots=True)
class FirmwareStatus:
    """What the device reports of itself (emass_sitl_status), for the simulated driver and tests."""

    now_us: int
    state: int
    scenario_state: int
    scenario_result: int
    scenario_law: int
    faults: int
    tx_dropped: int
    energised: int
    negative: int
    angle_e4: tuple[int, int]
    velocity_mdeg_s: tuple[int, int]
    estimate_flags: int
    ideal_run: bool
    last_fault_code: int
    last_fault_detail: int
    passes: int
    rx_overflows: int
    gate_overflows: int


_TX_BYTES = 16384
_TX_CHUNKS = 1024
_COIL_EVENTS = 512


class Firmware:
    """One firmware device in caller-owned memory (see the module docstring)."""

    def __init__(self, *, capabilities: int, board: int, build_hash: bytes, reset_cause: int,
                 gate_levels: int, start_us: int, pass_us: int, baud: tuple[int, int], imu_present: bool,
                 force_ideal: bool) -> None:
        L = lib()
        self._lib = L
        self._mem = C.create_string_buffer(int(L.emass_sitl_size()) + 16)
        addr = C.addressof(self._mem)
        self._ptr = C.c_void_p(addr + (-addr % 16))
        cfg = Config(capabilities=capabilities, board=board, reset_cause=reset_cause,
                     build_hash=(C.c_uint8 * 8)(*build_hash[:8].ljust(8, b"\0")), gate_levels=gate_levels,
                     start_us=start_us & 0xFFFF_FFFF, pass_us=max(1, int(pass_us)),
                     baud=(C.c_uint32 * 2)(*baud), imu_present=int(imu_present), force_ideal=int(force_ideal))
        L.emass_sitl_begin(self._ptr, C.byref(cfg))
        self._tx_buf = (C.c_uint8 * _TX_BYTES)()
        self._tx_t = (C.c_uint32 * _TX_CHUNKS)()
        self._tx_len = (C.c_uint16 * _TX_CHUNKS)()
        self._coil_t = (C.c_uint32 * _COIL_EVENTS)()
        self._coil_e = (C.c_uint32 * _COIL_EVENTS)()
        self._coil_n = (C.c_uint32 * _COIL_EVENTS)()
        self._status = Status()
        self._angles = (C.c_int32 * 2)()
        self._velocities = (C.c_int32 * 2)()
        self._run = L.emass_sitl_run
        self._take_coils = L.emass_sitl_take_coils
        self._take_tx = L.emass_sitl_take_tx

    @property
    def address(self) -> int:
        """Address of the device's memory (for the C co-simulation loop)."""
        return int(self._ptr.value or 0)

    def rx(self, link: int, data: bytes, t_us: int, dt_ns: int = 0) -> int:
        """Bytes arriving on ``link`` from device time ``t_us``, one every ``dt_ns``; returns how many
        fitted."""
        return int(self._lib.emass_sitl_rx(self._ptr, link, data, len(data), t_us & 0xFFFF_FFFF, dt_ns))

    def gate(self, t_us: int, gate: int, blocked: bool) -> None:
        self._lib.emass_sitl_gate(self._ptr, t_us & 0xFFFF_FFFF, gate, int(blocked))

    def accel(self, ax: int, ay: int, az: int) -> None:
        self._lib.emass_sitl_accel(self._ptr, ax, ay, az)

    def truth(self, angle_e4: tuple[int, int], velocity_mdeg_s: tuple[int, int]) -> None:
        self._angles[0], self._angles[1] = angle_e4
        self._velocities[0], self._velocities[1] = velocity_mdeg_s
        self._lib.emass_sitl_truth(self._ptr, self._angles, self._velocities)

    def run(self, until_us: int, stop_on_tx: bool = False) -> int:
        """Main-loop passes until device time ``until_us`` (u32), or with ``stop_on_tx`` until the first
        pass that sent bytes on the USB link; returns the device time reached."""
        return int(self._run(self._ptr, until_us & 0xFFFF_FFFF, 1 if stop_on_tx else 0))

    def take_tx(self, link: int) -> list[tuple[int, bytes]]:
        """(write time, bytes) chunks the firmware queued on ``link`` since the last call."""
        out: list[tuple[int, bytes]] = []
        while True:
            n = self._take_tx(self._ptr, link, self._tx_buf, _TX_BYTES, self._tx_t, self._tx_len, _TX_CHUNKS)
            if not n:
                return out
            raw = bytes(self._tx_buf[: sum(self._tx_len[:n])])
            off = 0
            for k in range(n):
                ln = self._tx_len[k]
                out.append((self._tx_t[k], raw[off:off + ln]))
                off += ln

    def take_coils(self) -> list[tuple[int, int, int]]:
        """(time, energised mask, negative mask) of every coil output change since the last call."""
        n = self._take_coils(self._ptr, self._coil_t, self._coil_e, self._coil_n, _COIL_EVENTS)
        if not n:
            return []
        return list(zip(self._coil_t[:n], self._coil_e[:n], self._coil_n[:n], strict=True))

    def status(self) -> FirmwareStatus:
        s = self._status
        self._lib.emass_sitl_get_status(self._ptr, C.byref(s))
        return FirmwareStatus(
            now_us=s.now_us, state=s.state, scenario_state=s.scenario_state,
            scenario_result=s.scenario_result,
            scenario_law=s.scenario_law, faults=s.faults, tx_dropped=s.tx_dropped, energised=s.energised,
            negative=s.negative, angle_e4=(s.angle_e4[0], s.angle_e4[1]),
            velocity_mdeg_s=(s.velocity_mdeg_s[0], s.velocity_mdeg_s[1]), estimate_flags=s.estimate_flags,
            ideal_run=bool(s.ideal_run), last_fault_code=s.last_fault_code,
            last_fault_detail=s.last_fault_detail, passes=s.passes, rx_overflows=s.rx_overflows,
            gate_overflows=s.gate_overflows)

    def param(self, param_id: int) -> float:
        return float(self._lib.emass_sitl_param(self._ptr, param_id))


__all__ = ["Firmware", "FirmwareStatus", "FirmwareBuildError", "lib", "library_path", "firmware_dir"]
