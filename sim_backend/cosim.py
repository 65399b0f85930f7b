"""The co-simulation loop of the simulated driver in C (``cosim.c``), loaded with ctypes.

One :class:`CoSim` joins a :class:`~emass.sim_backend.sitl.Firmware` and a physics
:class:`~emass.sim_backend.physics.plant.Plant`: it holds pointers to their memory and to the two
libraries' entry points, and runs windows of firmware passes and plant steps until a device time (or the
first bytes sent) in one call. Built on first use like the physics kernel, from a hash of its sources.
"""

from __future__ import annotations

import ctypes as C
from pathlib import Path

from emass.sim_backend.physics import kernel as K
from emass.sim_backend.physics.plant import Plant, plant_lib
from emass.sim_backend.sitl import Firmware
from emass.sim_backend.sitl import lib as firmware_lib

HERE = Path(__file__).resolve().parent
SOURCES = (HERE / "cosim.c",)
HEADERS = (HERE / "physics" / "plant.h", HERE / "physics" / "kernel.h")
CFLAGS = ["-O2", "-fPIC", "-shared", "-std=c11", "-fno-fast-math", "-Wall", "-Wextra", "-Werror",
          f"-I{HERE}"]

_FW_OPS = ("run", "take_coils", "gate", "accel", "truth", "tx_chunks", "next_accel_us")
_PLANT_OPS = ("advance", "set_outputs", "tilt", "angles")


class Ops(C.Structure):
    """emass_cosim_ops: the entry points of both libraries."""

    _fields_ = [(n, C.c_void_p) for n in _FW_OPS] + [(f"plant_{n}", C.c_void_p) for n in _PLANT_OPS]


class CoSimStruct(C.Structure):
    """emass_cosim."""

    _fields_ = [("ops", Ops), ("fw", C.c_void_p), ("plant", C.c_void_p),
                ("step_us", C.c_uint32), ("idle_us", C.c_uint32),
                ("imu", C.c_int32), ("ideal_sensing", C.c_int32),
                ("coil_on_a", C.c_double), ("accel_lsb_per_g", C.c_double),
                ("us", C.c_uint64), ("plant_us", C.c_uint64),
                ("energised", C.c_uint32), ("negative", C.c_uint32), ("coils_changed", C.c_int32),
                ("windows", C.c_uint64), ("plant_steps", C.c_uint64)]


_LIB: C.CDLL | None = None


def lib() -> C.CDLL:
    global _LIB
    if _LIB is None:
        L = C.CDLL(str(K.build_c_library("emass_cosim", SOURCES, HEADERS, CFLAGS)))
        L.emass_cosim_sizeof.restype = C.c_int32
        L.emass_cosim_ops_sizeof.restype = C.c_int32
        if L.emass_cosim_sizeof() != C.sizeof(CoSimStruct) or L.emass_cosim_ops_sizeof() != C.sizeof(Ops):
            raise K.KernelBuildError("emass_cosim: the C structs and their ctypes mirrors differ in size")
        L.emass_cosim_run.argtypes = [C.POINTER(CoSimStruct), C.c_uint64, C.c_uint32]
        L.emass_cosim_run.restype = C.c_int32
        L.emass_cosim_feed_accel.argtypes = [C.POINTER(CoSimStruct)]
        _LIB = L
    return _LIB


def _address(dll: C.CDLL, name: str) -> int:
    return int(C.cast(getattr(dll, name), C.c_void_p).value or 0)


class CoSim:
    """Firmware and plant on one time line (cosim.c); times are device microseconds since boot."""

    def __init__(self, firmware: Firmware, plant: Plant, *, step_us: int, idle_us: int, imu: bool,
                 ideal_sensing: bool, coil_on_a: float, accel_lsb_per_g: float) -> None:
        self._lib = lib()
        fw, pl = firmware_lib(), plant_lib()
        ops = Ops(**{n: _address(fw, f"emass_sitl_{n}") for n in _FW_OPS},
                  **{f"plant_{n}": _address(pl, f"em_plant_{n}") for n in _PLANT_OPS})
        self._firmware, self._plant = firmware, plant  # keep their memory alive
        self._s = CoSimStruct(ops=ops, fw=firmware.address, plant=plant.address, step_us=step_us,
                              idle_us=idle_us, imu=int(imu),
                              ideal_sensing=int(ideal_sensing), coil_on_a=coil_on_a,
                              accel_lsb_per_g=accel_lsb_per_g)
        self._ref = C.byref(self._s)
        self._run = self._lib.emass_cosim_run

    def feed_accel(self) -> None:
        """The plant's tilt into the accelerometer now (and the next read scheduled)."""
        self._lib.emass_cosim_feed_accel(self._ref)

    def run(self, target_us: int, stop_on_tx: bool) -> bool:
        """Windows up to ``target_us``; True if it stopped early because the firmware sent bytes."""
        return bool(self._run(self._ref, target_us, 1 if stop_on_tx else 0))

    @property
    def us(self) -> int:
        return int(self._s.us)

    @property
    def energised(self) -> int:
        return int(self._s.energised)

    @property
    def negative(self) -> int:
        return int(self._s.negative)

    @property
    def windows(self) -> int:
        return int(self._s.windows)

    @property
    def plant_steps(self) -> int:
        return int(self._s.plant_steps)


__all__ = ["CoSim"]
