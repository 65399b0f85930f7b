"""Build and load the C integrator (``kernel.c``) and the lockstep plant (``plant.c``) with ctypes, and mirror
the integrator's structs (the plant's are in plant.py).

The shared library is compiled on first use with the system C compiler (``cc -O2``; Debian's gcc, which
``make deps`` installs) into ``$EMASS_CACHE_DIR`` (default ``~/.cache/emass``), named by a hash of the
source and flags, so a changed source rebuilds and concurrent processes do not clash (atomic rename).
"""

from __future__ import annotations

import ctypes as C
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
from emass.protocol.errors import EmassError

SOURCE = Path(__file__).with_name("kernel.c")
SOURCES = (SOURCE, Path(__file__).with_name("plant.c"))
HEADERS = (Path(__file__).with_name("kernel.h"), Path(__file__).with_name("plant.h"))
CFLAGS = ["-O3", "-fPIC", "-shared", "-std=c11", "-fno-fast-math"]
MAX_COILS = 64
MAX_SET = 64
REC_FIXED = 17

LAW_EXTERNAL, LAW_EQ11, LAW_EQ12, LAW_EQ13, LAW_STEPPING, LAW_IMPROVED = range(6)


class KernelBuildError(EmassError, RuntimeError):
    """The C integrator could not be compiled or loaded (no C compiler, or a compiler error)."""


class Tables(C.Structure):
    _fields_ = [
        ("f", C.POINTER(C.c_double)), ("nf", C.c_int32), ("f_z0", C.c_double), ("f_dz", C.c_double),
        ("f_inv_dz", C.c_double),
        ("fr", C.POINTER(C.c_double)), ("nr", C.c_int32), ("r_d0", C.c_double), ("r_dd", C.c_double),
        ("r_inv_dd", C.c_double),
        ("support_m", C.c_double), ("n_coils", C.c_int32),
        ("pitch_m", C.c_double), ("circ_m", C.c_double), ("radius_m", C.c_double), ("inv_pitch", C.c_double),
    ]


class Run(C.Structure):
    _fields_ = [
        ("mass_kg", C.c_double), ("mu", C.c_double), ("mu_static_ratio", C.c_double), ("b", C.c_double),
        ("g", C.c_double), ("force_scale", C.c_double), ("clearance_m", C.c_double),
        ("magnet_length_m", C.c_double),
        ("n_magnets", C.c_int32), ("polarity", C.c_int32 * 2),
        ("i_max", C.c_double), ("coupling", C.c_int32), ("driver", C.c_int32), ("electrical", C.c_int32),
        ("coil_r_ohm", C.c_double * MAX_COILS), ("coil_r_nominal_ohm", C.c_double), ("coil_l_h", C.c_double),
        ("supply_v", C.c_double), ("switch_drop_v", C.c_double),
        ("law", C.c_int32), ("set_len", C.c_int32 * 2), ("set", (C.c_int32 * MAX_SET) * 2),
        ("target_m", C.c_double * 2), ("travel_dir", C.c_double * 2), ("dead_band_m", C.c_double),
        ("dwell_s", C.c_double), ("brake_decel_m_s2", C.c_double), ("switch_ahead_m", C.c_double),
        ("hold_enter_m", C.c_double), ("hold_enter_v", C.c_double), ("hold_exit_m", C.c_double),
        ("ext_current", C.c_double * MAX_COILS),
        ("dt", C.c_double), ("n_steps", C.c_int64), ("settle_tol_m", C.c_double), ("record_every", C.c_int32),
        ("hold_current_a", C.c_double), ("no_fast_forward", C.c_int32),
    ]


class State(C.Structure):
    _fields_ = [
        ("t", C.c_double), ("s", C.c_double * 2), ("v", C.c_double * 2), ("i", C.c_double * MAX_COILS),
        ("holding", C.c_int32 * 2), ("stuck", C.c_int32 * 2), ("last_out_t", C.c_double * 2),
        ("max_overshoot_m", C.c_double * 2), ("contacts", C.c_int64),
    ]


def cache_dir() -> Path:
    """Where built libraries and tables are kept: ``$EMASS_CACHE_DIR``, else ``~/.cache/emass`` if it can
    be created, else the temp directory."""
    if os.environ.get("EMASS_CACHE_DIR"):
        return Path(os.environ["EMASS_CACHE_DIR"])
    home = Path.home() / ".cache" / "emass"
    try:
        home.mkdir(parents=True, exist_ok=True)
        if os.access(home, os.W_OK):
            return home
    except OSError:
        pass
    return Path(tempfile.gettempdir()) / f"emass-{os.getuid()}"


def c_library_path(name: str, sources: tuple[Path, ...], headers: tuple[Path, ...],
                   flags: list[str]) -> Path:
    """Where the library built from these files and flags is (or will be): named by their hash."""
    h = hashlib.sha256(" ".join(flags).encode())
    for p in (*sources, *headers):
        h.update(p.name.encode() + p.read_bytes())
    return cache_dir() / f"{name}_{h.hexdigest()[:16]}.so"


def build_c_library(name: str, sources: tuple[Path, ...], headers: tuple[Path, ...], flags: list[str], *,
                    cxx: bool = False, error: type[EmassError] = KernelBuildError) -> Path:
    """Compile C (or with ``cxx`` C++) sources into a shared library in the cache, once per content (the
    name carries a hash of the files and flags; an atomic rename, so concurrent processes load either
    nothing or the whole file); returns its path. A missing compiler or a compile error raises ``error``."""
    target = c_library_path(name, sources, headers, flags)
    if target.exists():
        return target
    if cxx:
        compiler = (os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
                    or shutil.which("clang++"))
        hint = "g++: apt-get install g++"
    else:
        compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
        hint = "gcc: apt-get install gcc"
    if not compiler:
        raise error(f"no {'C++' if cxx else 'C'} compiler found (install {hint}) to build {name}")
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    proc = subprocess.run([compiler, *flags, "-o", tmp, *map(str, sources), "-lm"], capture_output=True,
                          text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise error(f"compiling {', '.join(p.name for p in sources)} for {name} failed:\n"
                    f"{proc.stderr[-3000:]}")
    os.replace(tmp, target)
    return target


def library_path() -> Path:
    return c_library_path("emass_kernel", SOURCES, HEADERS, CFLAGS)


_LIB: C.CDLL | None = None


def lib() -> C.CDLL:
    """The loaded kernel (built on first call)."""
    global _LIB
    if _LIB is None:
        dll = C.CDLL(str(build_c_library("emass_kernel", SOURCES, HEADERS, CFLAGS)))
        sizes = (("em_sizeof_run", Run), ("em_sizeof_state", State), ("em_sizeof_tables", Tables))
        for name, struct in sizes:
            fn = getattr(dll, name)
            fn.restype = C.c_int32
            if fn() != C.sizeof(struct):
                raise KernelBuildError(f"{name}: C struct has {fn()} bytes, ctypes mirror {C.sizeof(struct)}")
        dll.em_simulate.argtypes = [C.POINTER(Tables), C.POINTER(Run), C.POINTER(State),
                                    C.POINTER(C.c_double), C.c_int64]
        dll.em_simulate.restype = C.c_int64
        dll.em_simulate_batch.argtypes = [C.POINTER(Tables), C.POINTER(Run), C.POINTER(State), C.c_int64]
        dll.em_simulate_batch.restype = None
        dll.em_law_commands.argtypes = [C.POINTER(Tables), C.POINTER(Run), C.POINTER(State),
                                        C.POINTER(C.c_double)]
        dll.em_law_commands.restype = None
        _LIB = dll
    return _LIB


class TablesHandle:
    """A :class:`Tables` struct plus the numpy arrays it points into (kept alive together)."""

    def __init__(self, f: np.ndarray, f_z0: float, f_dz: float, fr: np.ndarray, r_d0: float, r_dd: float,
                 support_m: float, n_coils: int, radius_m: float) -> None:
        self.f = np.ascontiguousarray(f, dtype=np.float64)
        self.fr = np.ascontiguousarray(fr, dtype=np.float64)
        circ = 2.0 * np.pi * radius_m
        self.struct = Tables(
            self.f.ctypes.data_as(C.POINTER(C.c_double)), len(self.f), f_z0, f_dz, 1.0 / f_dz,
            self.fr.ctypes.data_as(C.POINTER(C.c_double)), len(self.fr), r_d0, r_dd, 1.0 / r_dd,
            support_m, n_coils, circ / n_coils, circ, radius_m, n_coils / circ,
        )
