"""Message dataclasses of the E-MASS coil-driver protocol v1 (protocol/SPEC.md §3).

Length: over 800 lines: one declarative dataclass per message of the SPEC, with the parameter table and
the enums, so that a message reads in one place; the generated C++ codecs are to be made from it.

One ``@dataclass(slots=True)`` per message with a class attribute ``TYPE``, ``to_payload()`` and
``from_payload()``. Three ways to get a message, on purpose:

* ``GateEvent(...)`` validates every field (wire range and the SPEC's meaning, e.g. angles below 36000
  centidegrees, coil index below 32) and raises :class:`~emass.protocol.errors.MessageError` naming the
  field and the value.
* ``GateEvent.from_payload(b)`` parses what a peer sent. It only rejects what makes the payload unreadable
  (too short, a variable part inconsistent with its count: SPEC §2.1 ``bad_length``); field *meanings* are
  the receiver's business (a device NACKs ``OUT_OF_RANGE``), so a decoded message may hold values the
  constructor would refuse. Trailing bytes are ignored (SPEC §7 forward compatibility).
* ``SetCoil.unchecked(...)`` builds a message without validation, to send a device deliberately bad
  commands (its NACK paths need testing too).

Enumerated fields decode to their ``IntEnum`` member when the value is known and stay plain ``int``
otherwise (a newer peer may send values this version does not know).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import MISSING, dataclass, field, fields
from enum import IntEnum, IntFlag
from operator import attrgetter
from typing import Any, ClassVar, Literal, NamedTuple, Self

from emass.protocol.errors import ConfigError, MessageError

PROTOCOL_VERSION = 1
"""Header ``version`` byte: the protocol major version (SPEC §2, §7)."""
PROTOCOL_MINOR = 1
"""``HELLO_REPLY.protocol_minor`` of this implementation."""
MAX_PAYLOAD = 96
"""Largest payload in bytes (SPEC §2)."""
COIL_COUNT = 32
"""Coils on the tube (paper Section 3.3); also the width of ``COIL_STATE.energised``."""
GATE_COUNT = 32
"""Optical gates, one between each pair of neighbouring coils."""
MAX_COIL_INDEX = 31
"""Largest coil or gate index the protocol can carry (``COIL_STATE.energised`` is a u32)."""
ANGLE_CDEG_MAX = 35999
"""Angles are unsigned centidegrees 0..35999 (SPEC §2)."""
TEXT_MAX_BYTES = MAX_PAYLOAD - 1
"""``TEXT.text`` is at most 95 UTF-8 bytes (the payload minus the level byte)."""
RUN_SCENARIO_MAX_COILS = 64
"""``n1 + n2`` limit of RUN_SCENARIO (SPEC §3.3)."""
GET_PARAM_ALL = 0xFF
"""``GET_PARAM.param`` value that asks for every parameter."""
F32_MAX = 3.4028234663852886e38

Direction = Literal["to_host", "to_device"]
TO_HOST: Direction = "to_host"
TO_DEVICE: Direction = "to_device"


# ---------------------------------------------------------------- enums (SPEC §3)


class MsgType(IntEnum):
    """Message type byte. 0x01..0x3F host→device commands, 0x40..0x7F device→host."""

    HELLO = 0x01
    HEARTBEAT = 0x02
    ARM = 0x03
    DISARM = 0x04
    ESTOP = 0x05
    SET_PARAM = 0x06
    GET_PARAM = 0x07
    SET_COIL = 0x08
    RUN_SCENARIO = 0x09
    STOP_SCENARIO = 0x0A
    TARE_TILT = 0x0B
    STEP_MAGNET = 0x0C
    SET_ESTIMATE = 0x0D
    CLEAR_FAULTS = 0x0E
    HELLO_REPLY = 0x41
    ACK = 0x42
    NACK = 0x43
    PARAM_VALUE = 0x44
    SCENARIO_STATUS = 0x45
    GATE_EVENT = 0x46
    TILT_SAMPLE = 0x47
    COIL_STATE = 0x48
    MAGNET_STATE = 0x49
    FAULT = 0x4A
    TEXT = 0x4B
    COIL_RECORD = 0x4C


def is_command(msg_type: int) -> bool:
    """True for host→device command types, which get exactly one ACK or NACK (SPEC §4)."""
    return 0x01 <= msg_type <= 0x3F and msg_type != MsgType.HEARTBEAT


class DeviceState(IntEnum):
    """``HEARTBEAT.state`` (SPEC §3.2)."""

    IDLE = 0
    ARMED = 1
    RUNNING = 2
    FAULT = 3
    ESTOP = 4


class ScenarioState(IntEnum):
    """``SCENARIO_STATUS.state`` (SPEC §3.3)."""

    IDLE = 0
    RUNNING = 1
    SETTLED = 2
    ABORTED = 3
    FAILED = 4


class ScenarioResult(IntEnum):
    """``SCENARIO_STATUS.result`` (SPEC §3.3)."""

    NONE = 0
    OK = 1
    TIMEOUT = 2
    ABORTED = 3
    FAULT = 4
    MAGNET_LOST = 5


class ErrorCode(IntEnum):
    """``NACK.error`` (SPEC §3.5)."""

    UNKNOWN_TYPE = 1
    BAD_LENGTH = 2
    BAD_STATE = 3
    NOT_ARMED = 4
    BAD_PARAM = 5
    OUT_OF_RANGE = 6
    FAULT_ACTIVE = 7
    NO_IMU = 8
    BAD_LAW = 9
    LIMIT = 10
    BUSY = 11


class FaultCode(IntEnum):
    """``FAULT.code``; ``HEARTBEAT.faults`` has bit ``code - 1`` set while latched (SPEC §3.6)."""

    WATCHDOG = 1
    OVER_TEMPERATURE = 2
    SUPPLY = 3
    MAGNET_LOST = 4
    BAD_COMMAND = 5
    TILT_LIMIT = 6
    COIL_ON_TIME = 7
    IMU = 8
    RESET = 9

    @property
    def latches(self) -> bool:
        """Whether this fault latches the device in ``FAULT`` until CLEAR_FAULTS."""
        return self not in (FaultCode.BAD_COMMAND, FaultCode.IMU, FaultCode.RESET)

    @property
    def mask(self) -> int:
        """The bit of this fault in ``HEARTBEAT.faults``."""
        return 1 << (self - 1)


def fault_codes(faults: int) -> list[FaultCode | int]:
    """The fault codes set in a ``HEARTBEAT.faults`` bit set, lowest first."""
    return [_enum_or_int(FaultCode, bit + 1) for bit in range(16) if faults >> bit & 1]


class ResetCause(IntFlag):
    """``FAULT.detail`` of a ``RESET`` fault (SPEC §3.6)."""

    POWER_ON = 1 << 0
    EXTERNAL = 1 << 1
    BROWN_OUT = 1 << 2
    WATCHDOG = 1 << 3


class Param(IntEnum):
    """Parameter ids (SPEC §3.4). Ids are never reused."""

    I_MAX_A = 1
    DEAD_BAND_DEG = 2
    STEP_DWELL_S = 3
    CONTROL_LAW = 4
    WATCHDOG_TIMEOUT_S = 5
    COIL_DUTY_LIMIT = 6
    COIL_MAX_ON_S = 7
    MAX_COILS_ON = 8
    GATE_DEBOUNCE_US = 9
    TILT_RATE_HZ = 10
    MAGNET_STATE_RATE_HZ = 11
    PARK_DEG_1 = 12
    PARK_DEG_2 = 13
    SETTLE_TOL_DEG = 14
    SETTLE_TIME_S = 15
    STATUS_RATE_HZ = 16
    SCENARIO_TIMEOUT_S = 17
    COIL_STATE_RATE_HZ = 18
    DUTY_WINDOW_S = 19
    TILT_LIMIT_DEG = 20
    HOLD_CURRENT_A = 21


class ControlLaw(IntEnum):
    """``RUN_SCENARIO.law`` and parameter ``CONTROL_LAW`` (SPEC §3.3)."""

    DEFAULT = 0
    """Use parameter ``CONTROL_LAW`` (only valid in RUN_SCENARIO)."""
    STEPPING = 1
    """Section 6 of the paper: each coil of the sequence powered for ``STEP_DWELL_S``."""
    IMPROVED = 2
    """This project's law (sim_backend)."""
    EQ11 = 11
    EQ12 = 12
    EQ13 = 13


class Scenario(IntEnum):
    """``RUN_SCENARIO.scenario``: 1..4 malfunction of motor I..IV (paper Table 2)."""

    CUSTOM = 0
    MOTOR_I = 1
    MOTOR_II = 2
    MOTOR_III = 3
    MOTOR_IV = 4
    NEUTRAL = 5


class RunFlags(IntFlag):
    """``RUN_SCENARIO.flags``."""

    NONE = 0
    IDEAL_SENSING = 1 << 0
    """Simulated driver only: the controller uses the true magnet positions."""


class Capability(IntFlag):
    """``HELLO_REPLY.capabilities`` bits (values are masks: ``caps & Capability.IMU``)."""

    NONE = 0
    IMU = 1 << 0
    BIDIRECTIONAL = 1 << 1
    SIMULATED = 1 << 2
    HW_WATCHDOG = 1 << 3
    SERIAL1 = 1 << 4


class MagnetFlags(IntFlag):
    """``MAGNET_STATE.flags``."""

    NONE = 0
    MAGNET1_VALID = 1 << 0
    MAGNET2_VALID = 1 << 1
    MAGNET1_LOST = 1 << 2
    MAGNET2_LOST = 1 << 3


class Board(IntEnum):
    """``HELLO_REPLY.board``."""

    UNKNOWN = 0
    ARDUINO_MEGA_2560 = 1
    SIMULATED = 2
    EMULATED = 3


class TextLevel(IntEnum):
    """``TEXT.level`` (SPEC §3.2)."""

    DEBUG = 0
    INFO = 1
    WARNING = 2
    ERROR = 3


_F32 = struct.Struct("<f")


def to_f32(x: float) -> float:
    """``x`` rounded to the nearest IEEE-754 binary32 (what an f32 field carries)."""
    return _F32.unpack(_F32.pack(x))[0]


def _enum_or_int(enum: type[IntEnum], value: int) -> Any:
    try:
        return enum(value)
    except ValueError:
        return value


# ---------------------------------------------------------------- parameters (SPEC §3.4)


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """Name, default and allowed range of one device parameter (SPEC §3.4)."""

    param: Param
    name: str
    default: float
    min: float
    max: float
    integer: bool = False
    """Integer-valued: the device rounds the value to nearest before applying it."""
    allowed: frozenset[int] | None = None
    """For enumerated parameters (CONTROL_LAW): the values accepted after rounding."""
    meaning: str = ""

    def check(self, value: float) -> float:
        """The value the device applies for ``value``; :class:`ConfigError` if a device would NACK it."""
        if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
            raise ConfigError(f"parameter {self.name}: value {value!r} is not a finite number")
        # Compared in binary32, as the device does: 0.01 on the wire is 0.0099999998 and must pass.
        if abs(value) > F32_MAX or not to_f32(self.min) <= to_f32(value) <= to_f32(self.max):
            raise ConfigError(
                f"parameter {self.name}: value {value!r} is outside its range {self.min:g}..{self.max:g}"
            )
        applied = float(round(value)) if self.integer else to_f32(value)
        if self.allowed is not None and int(applied) not in self.allowed:
            raise ConfigError(f"parameter {self.name}: value {value!r} is not one of {sorted(self.allowed)}")
        return applied


_LAWS = frozenset(
    {ControlLaw.STEPPING, ControlLaw.IMPROVED, ControlLaw.EQ11, ControlLaw.EQ12, ControlLaw.EQ13}
)

PARAM_SPECS: dict[Param, ParamSpec] = {
    spec.param: spec
    for spec in (
        ParamSpec(Param.I_MAX_A, "I_MAX_A", 10.0, 0.0, 10.0, meaning="maximal coil current (paper: 10 A)"),
        ParamSpec(
            Param.DEAD_BAND_DEG,
            "DEAD_BAND_DEG",
            0.1125,
            0.0,
            5.625,
            meaning="dead band of eqs. 12-13 (1% of a coil's 11.25 deg)",
        ),
        ParamSpec(
            Param.STEP_DWELL_S,
            "STEP_DWELL_S",
            1.0,
            0.01,
            10.0,
            meaning="coil dwell of the stepping law (Section 6: 1 s)",
        ),
        ParamSpec(
            Param.CONTROL_LAW,
            "CONTROL_LAW",
            2.0,
            1.0,
            13.0,
            integer=True,
            allowed=_LAWS,
            meaning="default control law (2 improved: settles all four scenarios; 13: the paper's eq. 13)",
        ),
        ParamSpec(
            Param.WATCHDOG_TIMEOUT_S, "WATCHDOG_TIMEOUT_S", 0.5, 0.05, 10.0, meaning="host heartbeat watchdog"
        ),
        ParamSpec(
            Param.COIL_DUTY_LIMIT,
            "COIL_DUTY_LIMIT",
            0.5,
            0.01,
            1.0,
            meaning="max. time fraction a coil may be on over DUTY_WINDOW_S",
        ),
        ParamSpec(
            Param.COIL_MAX_ON_S,
            "COIL_MAX_ON_S",
            5.0,
            0.01,
            60.0,
            meaning="max. continuous on-time of one coil",
        ),
        ParamSpec(
            Param.MAX_COILS_ON,
            "MAX_COILS_ON",
            4.0,
            1.0,
            32.0,
            integer=True,
            meaning="max. coils energised at once",
        ),
        ParamSpec(
            Param.GATE_DEBOUNCE_US,
            "GATE_DEBOUNCE_US",
            200.0,
            0.0,
            10000.0,
            integer=True,
            meaning="a gate edge must be stable this long",
        ),
        ParamSpec(
            Param.TILT_RATE_HZ,
            "TILT_RATE_HZ",
            100.0,
            0.0,
            200.0,
            integer=True,
            meaning="TILT_SAMPLE rate (0 = off)",
        ),
        ParamSpec(
            Param.MAGNET_STATE_RATE_HZ,
            "MAGNET_STATE_RATE_HZ",
            20.0,
            0.0,
            200.0,
            integer=True,
            meaning="MAGNET_STATE rate (0 = off)",
        ),
        ParamSpec(
            Param.PARK_DEG_1, "PARK_DEG_1", 90.0, 0.0, 360.0, meaning="magnet 1 park angle / initial estimate"
        ),
        ParamSpec(
            Param.PARK_DEG_2,
            "PARK_DEG_2",
            270.0,
            0.0,
            360.0,
            meaning="magnet 2 park angle / initial estimate",
        ),
        ParamSpec(
            Param.SETTLE_TOL_DEG,
            "SETTLE_TOL_DEG",
            0.573,
            0.01,
            11.25,
            meaning="settle tolerance (2 mm of arc at r = 0.2 m)",
        ),
        ParamSpec(
            Param.SETTLE_TIME_S,
            "SETTLE_TIME_S",
            0.3,
            0.0,
            10.0,
            meaning="time within tolerance to report SETTLED",
        ),
        ParamSpec(
            Param.STATUS_RATE_HZ,
            "STATUS_RATE_HZ",
            10.0,
            1.0,
            100.0,
            integer=True,
            meaning="SCENARIO_STATUS rate while running",
        ),
        ParamSpec(
            Param.SCENARIO_TIMEOUT_S,
            "SCENARIO_TIMEOUT_S",
            10.0,
            0.5,
            120.0,
            meaning="scenario fails with TIMEOUT after this",
        ),
        ParamSpec(
            Param.COIL_STATE_RATE_HZ,
            "COIL_STATE_RATE_HZ",
            10.0,
            0.0,
            100.0,
            integer=True,
            meaning="periodic COIL_STATE rate",
        ),
        ParamSpec(Param.DUTY_WINDOW_S, "DUTY_WINDOW_S", 10.0, 1.0, 600.0, meaning="window of the duty limit"),
        ParamSpec(
            Param.TILT_LIMIT_DEG,
            "TILT_LIMIT_DEG",
            30.0,
            1.0,
            90.0,
            meaning="device-side interlock: FAULT TILT_LIMIT beyond it",
        ),
        ParamSpec(
            Param.HOLD_CURRENT_A,
            "HOLD_CURRENT_A",
            0.0,
            0.0,
            10.0,
            meaning="current kept in the target coils after SETTLED (0 = coils off)",
        ),
    )
}
"""SPEC §3.4, one entry per parameter id."""

PARAM_BY_NAME: dict[str, Param] = {spec.name: p for p, spec in PARAM_SPECS.items()}


def param_spec(param: int | str) -> ParamSpec:
    """The :class:`ParamSpec` of a parameter given by id or name; :class:`ConfigError` if unknown."""
    try:
        key = PARAM_BY_NAME[param.upper()] if isinstance(param, str) else Param(param)
    except (KeyError, ValueError):
        known = ", ".join(PARAM_BY_NAME)
        raise ConfigError(f"unknown parameter {param!r}; known parameters: {known}") from None
    return PARAM_SPECS[key]


# ---------------------------------------------------------------- scenarios (paper Table 2, Section 3.4)


@dataclass(frozen=True, slots=True)
class ScenarioSpec:
    """A malfunction scenario: the motor that failed, the magnets' targets and the coil sequences.

    Coil indices are 0-based (paper coil k is index k-1) and listed in the order they are powered.
    """

    scenario: Scenario
    motor: str
    target1_deg: float
    target2_deg: float
    coils1: tuple[int, ...]
    coils2: tuple[int, ...]


def _coil_run(first_paper: int, last_paper: int) -> tuple[int, ...]:
    """Paper coils first..last (inclusive, either direction) as 0-based indices."""
    step = 1 if last_paper >= first_paper else -1
    return tuple(k - 1 for k in range(first_paper, last_paper + step, step))


SCENARIOS: dict[Scenario, ScenarioSpec] = {
    s.scenario: s
    for s in (
        # Table 2 targets; Section 3.4 coil sets: I: 10->15 (m1), 24->19 (m2); II: 10->23, 26->27;
        # III: 8->3, 26->31; IV: 8->7, 24->11 (paper numbering).
        ScenarioSpec(Scenario.MOTOR_I, "I", 157.5, 202.5, _coil_run(10, 15), _coil_run(24, 19)),
        ScenarioSpec(Scenario.MOTOR_II, "II", 247.5, 292.5, _coil_run(10, 23), _coil_run(26, 27)),
        ScenarioSpec(Scenario.MOTOR_III, "III", 22.5, 337.5, _coil_run(8, 3), _coil_run(26, 31)),
        ScenarioSpec(Scenario.MOTOR_IV, "IV", 67.5, 112.5, _coil_run(8, 7), _coil_run(24, 11)),
    )
}
"""The paper's four malfunction scenarios (RUN_SCENARIO.scenario 1..4)."""


# ---------------------------------------------------------------- field layout machinery

_WIRE_RANGES: dict[str, tuple[int, int]] = {
    "B": (0, 0xFF),
    "b": (-0x80, 0x7F),
    "H": (0, 0xFFFF),
    "h": (-0x8000, 0x7FFF),
    "I": (0, 0xFFFF_FFFF),
}


def _wire(
    fmt: str, lo: int | None = None, hi: int | None = None, enum: type | None = None, default: Any = None
) -> Any:
    """A dataclass field with its wire format and its meaningful range (``lo..hi`` or ``enum`` members)."""
    meta = {"fmt": fmt, "lo": lo, "hi": hi, "enum": enum}
    if default is None:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


# Field constructors by wire type; keywords: lo, hi (meaningful range), enum, default.
def _u8(**kw: Any) -> Any:
    return _wire("B", **kw)


def _i8(**kw: Any) -> Any:
    return _wire("b", **kw)


def _u16(**kw: Any) -> Any:
    return _wire("H", **kw)


def _i16(**kw: Any) -> Any:
    return _wire("h", **kw)


def _u32(**kw: Any) -> Any:
    return _wire("I", **kw)


def _f32(**kw: Any) -> Any:
    return _wire("f", **kw)


def _angle_cdeg(**kw: Any) -> Any:
    return _wire("H", lo=0, hi=ANGLE_CDEG_MAX, **kw)


def _fail(cls: type, name: str, value: Any, why: str) -> MessageError:
    return MessageError(f"{cls.__name__}.{name} = {value!r}: {why}")


def _check_field(cls: type, name: str, meta: Mapping[str, Any], value: Any, semantic: bool) -> None:
    fmt = meta["fmt"]
    if fmt == "8s":
        if not isinstance(value, bytes | bytearray) or len(value) != 8:
            raise _fail(cls, name, value, "must be exactly 8 bytes")
        return
    if fmt == "f":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _fail(cls, name, value, "must be a number (f32)")
        if semantic and not math.isfinite(value):
            raise _fail(cls, name, value, "must be finite")
        if math.isfinite(value) and abs(value) > F32_MAX:
            raise _fail(cls, name, value, "does not fit in an f32")
        return
    if not isinstance(value, int):
        raise _fail(cls, name, value, f"must be an integer ({_FMT_NAMES[fmt]})")
    wire_lo, wire_hi = _WIRE_RANGES[fmt]
    if not wire_lo <= value <= wire_hi:
        raise _fail(cls, name, value, f"does not fit in a {_FMT_NAMES[fmt]} ({wire_lo}..{wire_hi})")
    if not semantic:
        return
    enum = meta["enum"]
    if enum is not None and issubclass(enum, IntFlag):
        allowed = 0
        for member in enum:
            allowed |= member.value
        if value & ~allowed:
            raise _fail(cls, name, value, f"has bits not defined by {enum.__name__} (0x{allowed:x})")
    elif enum is not None and value not in enum._value2member_map_:
        names = ", ".join(f"{m.value} {m.name}" for m in enum)
        raise _fail(cls, name, value, f"is not a {enum.__name__} ({names})")
    lo, hi = meta["lo"], meta["hi"]
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise _fail(
            cls,
            name,
            value,
            f"is out of range {lo if lo is not None else wire_lo}..{hi if hi is not None else wire_hi}",
        )


_FMT_NAMES = {"B": "u8", "b": "i8", "H": "u16", "h": "i16", "I": "u32", "f": "f32"}


class Message:
    """Base of every message dataclass. Subclasses are made by :func:`_message`."""

    __slots__ = ()
    TYPE: ClassVar[MsgType]
    NAME: ClassVar[str]
    DIRECTION: ClassVar[Direction]
    MIN_PAYLOAD: ClassVar[int]
    """Length of the fixed part: a shorter payload is ``bad_length``."""
    _STRUCT: ClassVar[struct.Struct]
    _NAMES: ClassVar[tuple[str, ...]]
    _META: ClassVar[tuple[Mapping[str, Any], ...]]
    _GET: ClassVar[Callable[[Any], Any]]
    _CONVERT: ClassVar[tuple[tuple[int, type], ...]]

    def __post_init__(self) -> None:
        self.validate()

    # --- validation
    def validate(self, *, semantic: bool = True) -> None:
        """Raise :class:`MessageError` naming the first field that is out of range.

        ``semantic=False`` checks only that every field fits its wire type (what encoding needs).
        """
        cls = type(self)
        for name, meta in zip(self._NAMES, self._META, strict=True):
            _check_field(cls, name, meta, getattr(self, name), semantic)
        self._validate_extra(semantic)

    def _validate_extra(self, semantic: bool) -> None:
        """Checks beyond single fields (variable parts), overridden where needed."""

    # --- construction without validation
    @classmethod
    def unchecked(cls, *args: Any, **kwargs: Any) -> Self:
        """Build the message without validating it (to test how a peer handles bad commands)."""
        obj = object.__new__(cls)
        values = dict(zip(_all_field_names(cls), args, strict=False))
        values.update(kwargs)
        for f in fields(cls):  # type: ignore[arg-type]
            if f.name in values:
                object.__setattr__(obj, f.name, values[f.name])
            elif f.default is not MISSING:
                object.__setattr__(obj, f.name, f.default)
            else:
                raise TypeError(f"{cls.__name__}.unchecked() missing field {f.name!r}")
        return obj

    # --- wire
    def to_payload(self) -> bytes:
        """The payload bytes (SPEC §3 layout, little-endian)."""
        try:
            return self._STRUCT.pack(*self._GET(self)) if self._NAMES else b""
        except (struct.error, OverflowError, TypeError):
            self.validate(semantic=False)  # names the offending field
            raise

    @classmethod
    def from_payload(cls, payload: bytes) -> Self:
        """Parse a payload; :class:`MessageError` if it is too short for this type (``bad_length``).

        (Replaced per class by generated code of the same behaviour, see :func:`_compile_decoder`.)
        """
        if len(payload) < cls.MIN_PAYLOAD:
            raise _too_short(cls, len(payload))
        return cls._build(cls._STRUCT.unpack_from(payload))

    @classmethod
    def _build(cls, values: Sequence[Any]) -> Self:
        """An instance holding ``values`` (fixed fields in wire order), without validation."""
        obj = object.__new__(cls)
        if cls._CONVERT:
            values = list(values)
            for i, enum in cls._CONVERT:
                values[i] = _enum_or_int(enum, values[i])
        for name, value in zip(cls._NAMES, values, strict=True):
            object.__setattr__(obj, name, value)
        return obj

    def to_fields(self) -> dict[str, Any]:
        """The fields as plain JSON-able values (ints, floats, lists, str; bytes as hex)."""
        out: dict[str, Any] = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if isinstance(v, bytes):
                v = v.hex()
            elif isinstance(v, tuple):
                v = [int(x) for x in v]
            elif isinstance(v, int):
                v = int(v)
            out[f.name] = v
        return out

    @classmethod
    def from_fields(cls, values: Mapping[str, Any]) -> Self:
        """Inverse of :meth:`to_fields` (validates)."""
        kwargs: dict[str, Any] = {}
        for f in fields(cls):  # type: ignore[arg-type]
            if f.name not in values:
                continue
            v = values[f.name]
            if f.type == "bytes" and isinstance(v, str):
                v = bytes.fromhex(v)
            elif isinstance(v, list):
                v = tuple(v)
            kwargs[f.name] = v
        unknown = set(values) - {f.name for f in fields(cls)} - set(cls._DERIVED_FIELDS)  # type: ignore[arg-type]
        if unknown:
            raise MessageError(f"{cls.NAME}: unknown fields {sorted(unknown)}")
        missing = [f.name for f in fields(cls) if f.name not in kwargs and f.default is MISSING]  # type: ignore[arg-type]
        if missing:
            raise MessageError(f"{cls.NAME}: missing fields {missing}")
        msg = cls(**kwargs)
        for name in cls._DERIVED_FIELDS:  # e.g. RUN_SCENARIO n1/n2 must agree with the coil lists
            if name in values and values[name] != getattr(msg, name):
                raise MessageError(
                    f"{cls.NAME}.{name} = {values[name]!r} disagrees with the fields ({getattr(msg, name)})"
                )
        return msg

    _DERIVED_FIELDS: ClassVar[tuple[str, ...]] = ()


def _too_short(cls: type[Message], n: int) -> MessageError:
    return MessageError(
        f"{cls.NAME} payload of {n} bytes is shorter than its {cls.MIN_PAYLOAD}-byte fixed part"
    )


def _compile_decoder(cls: type[Message], *, override_from_payload: bool) -> None:
    """Generate straight-line ``_build`` (and ``from_payload`` for fixed layouts) for ``cls``.

    Decoding is the host's hot path (target >= 200000 frames/s, make bench-protocol); like
    :mod:`dataclasses`, we generate the code once per class instead of looping over fields for every
    frame. Behaviour is that of the generic :meth:`Message._build` / :meth:`Message.from_payload`; field
    names come from our own classes.
    """
    ns: dict[str, Any] = {
        "_new": object.__new__,
        "_cls": cls,
        "_eoi": _enum_or_int,
        "_unpack": cls._STRUCT.unpack_from,
        "_size": cls._STRUCT.size,
        "_short": _too_short,
    }
    body = ["    o = _new(_cls)"]
    names = cls._NAMES
    if names:
        body.insert(0, "    " + ", ".join(f"v{i}" for i in range(len(names))) + ", = values")
    for i, (name, meta) in enumerate(zip(names, cls._META, strict=True)):
        enum = meta["enum"]
        if enum is None:
            expr = f"v{i}"
        elif issubclass(enum, IntFlag):  # combinations are created on demand: go through the constructor
            ns[f"_e{i}"] = enum
            expr = f"_eoi(_e{i}, v{i})"
        else:
            ns[f"_m{i}"] = enum._value2member_map_
            expr = f"_m{i}.get(v{i}, v{i})"
        body.append(f"    o.{name} = {expr}")
    body.append("    return o")
    src = "def _build(values):\n" + "\n".join(body) + "\n"
    src += "def from_payload(payload):\n"
    src += "    if len(payload) < _size:\n        raise _short(_cls, len(payload))\n"
    src += "    values = _unpack(payload)\n" + "\n".join(body) + "\n"
    exec(src, ns)  # generated from our own field names (see the docstring)
    cls._build = staticmethod(ns["_build"])  # type: ignore[method-assign,assignment]
    if override_from_payload:
        cls.from_payload = staticmethod(ns["from_payload"])  # type: ignore[method-assign,assignment]


def _all_field_names(cls: type) -> list[str]:
    return [f.name for f in fields(cls)]  # type: ignore[arg-type]


MESSAGES_TO_HOST: dict[int, type[Message]] = {}
"""Types a host receives (device→host layouts, including DeviceHeartbeat)."""
MESSAGES_TO_DEVICE: dict[int, type[Message]] = {}
"""Types a device receives (host→device layouts, including HostHeartbeat)."""
ALL_MESSAGES: list[type[Message]] = []


def _message(
    msg_type: MsgType, direction: Direction, fixed: Iterable[str] | None = None
) -> Callable[[type], type]:
    """Class decorator after ``@dataclass(slots=True)``: compile the layout and register the class.

    ``fixed`` names the fields of the fixed part in wire order (default: every field); classes with a
    variable part override ``to_payload`` / ``from_payload`` and list only the fixed fields.
    """

    def deco(cls: type) -> type:
        all_fields = {f.name: f for f in fields(cls)}
        names = tuple(fixed) if fixed is not None else tuple(all_fields)
        metas = tuple(all_fields[n].metadata for n in names)
        fmt = "<" + "".join(m["fmt"] for m in metas)
        cls.TYPE = msg_type
        cls.NAME = msg_type.name
        cls.DIRECTION = direction
        cls._STRUCT = struct.Struct(fmt)
        cls.MIN_PAYLOAD = cls._STRUCT.size
        cls._NAMES = names
        cls._META = metas
        # staticmethod: a plain function stored on the class would otherwise bind ``self``
        cls._GET = staticmethod(
            attrgetter(*names)
            if len(names) > 1
            else ((lambda o, _g=attrgetter(names[0]): (_g(o),)) if names else (lambda o: ()))
        )
        cls._CONVERT = tuple((i, m["enum"]) for i, m in enumerate(metas) if m["enum"] is not None)
        _compile_decoder(cls, override_from_payload="from_payload" not in cls.__dict__)
        registry = MESSAGES_TO_HOST if direction == TO_HOST else MESSAGES_TO_DEVICE
        if msg_type in registry:
            raise RuntimeError(f"two message classes for type 0x{msg_type:02x} {direction}")
        registry[msg_type] = cls
        ALL_MESSAGES.append(cls)
        return cls

    return deco


# ---------------------------------------------------------------- host -> device (SPEC §3.1)


@_message(MsgType.HELLO, TO_DEVICE)
@dataclass(slots=True)
class Hello(Message):
    """Start of a session; the device answers ACK + HELLO_REPLY."""

    host_protocol: int = _u8(default=PROTOCOL_VERSION)


@_message(MsgType.HEARTBEAT, TO_DEVICE)
@dataclass(slots=True)
class HostHeartbeat(Message):
    """Host keep-alive (watchdog, SPEC §4); never acknowledged."""

    host_time_ms: int = _u32()


@_message(MsgType.ARM, TO_DEVICE)
@dataclass(slots=True)
class Arm(Message):
    """Allow coils to be energised."""


@_message(MsgType.DISARM, TO_DEVICE)
@dataclass(slots=True)
class Disarm(Message):
    """Coils off, disarmed; also leaves ESTOP."""


@_message(MsgType.ESTOP, TO_DEVICE)
@dataclass(slots=True)
class Estop(Message):
    """Emergency stop: coils off, ESTOP state until DISARM."""


@_message(MsgType.SET_PARAM, TO_DEVICE)
@dataclass(slots=True)
class SetParam(Message):
    """Set one parameter (SPEC §3.4); validated against :data:`PARAM_SPECS` on construction."""

    param: int = _u8(enum=Param)
    value: float = _f32()

    def _validate_extra(self, semantic: bool) -> None:
        if semantic:
            try:
                PARAM_SPECS[Param(self.param)].check(self.value)
            except ConfigError as exc:
                raise MessageError(f"SetParam.value = {self.value!r}: {exc}") from None


@_message(MsgType.GET_PARAM, TO_DEVICE)
@dataclass(slots=True)
class GetParam(Message):
    """Ask for one parameter, or all of them with ``param = GET_PARAM_ALL`` (0xFF)."""

    param: int = _u8(default=GET_PARAM_ALL)

    def _validate_extra(self, semantic: bool) -> None:
        if semantic and self.param != GET_PARAM_ALL and self.param not in Param._value2member_map_:
            raise MessageError(f"GetParam.param = {self.param!r}: is neither a Param nor 0xFF (all)")

    @classmethod
    def from_payload(cls, payload: bytes) -> Self:
        msg = Message.from_payload.__func__(cls, payload)  # super() breaks in slots dataclasses
        object.__setattr__(msg, "param", _enum_or_int(Param, msg.param))
        return msg


@_message(MsgType.SET_COIL, TO_DEVICE)
@dataclass(slots=True)
class SetCoil(Message):
    """Energise one coil (0-based index) with a signed set-point in mA; 0 switches it off."""

    coil: int = _u8(hi=MAX_COIL_INDEX)
    current_ma: int = _i16(lo=-10000, hi=10000)  # I_MAX_A can be at most 10 A (SPEC §3.4)
    max_on_ms: int = _u16(hi=60000, default=0)  # COIL_MAX_ON_S is at most 60 s; 0 = COIL_MAX_ON_S


@_message(MsgType.RUN_SCENARIO, TO_DEVICE, fixed=("scenario", "law", "flags", "target1_cdeg", "target2_cdeg"))
@dataclass(slots=True)
class RunScenario(Message):
    """Run a malfunction scenario (1..4, paper Table 2), a custom one (0) or back to neutral (5).

    Wire layout: the fixed fields, then ``n1:u8 n2:u8 coils1:u8[n1] coils2:u8[n2]`` (SPEC §3.3).
    """

    scenario: int = _u8(enum=Scenario)
    law: int = _u8(enum=ControlLaw, default=ControlLaw.DEFAULT)
    flags: int = _u8(enum=RunFlags, default=RunFlags.NONE)
    target1_cdeg: int = _angle_cdeg(default=0)
    target2_cdeg: int = _angle_cdeg(default=0)
    coils1: tuple[int, ...] = ()
    coils2: tuple[int, ...] = ()

    _DERIVED_FIELDS: ClassVar[tuple[str, ...]] = ("n1", "n2")
    _VAR_FIXED: ClassVar[int] = 9  # 7 bytes of fields + n1 + n2

    @property
    def n1(self) -> int:
        return len(self.coils1)

    @property
    def n2(self) -> int:
        return len(self.coils2)

    def _validate_extra(self, semantic: bool) -> None:
        for name in ("coils1", "coils2"):
            coils = getattr(self, name)
            if not isinstance(coils, tuple | list):
                raise _fail(type(self), name, coils, "must be a sequence of coil indices")
            for c in coils:
                hi = MAX_COIL_INDEX if semantic else 0xFF
                if not isinstance(c, int) or not 0 <= c <= hi:
                    raise _fail(type(self), name, coils, f"coil index {c!r} is out of range 0..{hi}")
        total = len(self.coils1) + len(self.coils2)
        if total > (RUN_SCENARIO_MAX_COILS if semantic else MAX_PAYLOAD - self._VAR_FIXED):
            raise _fail(type(self), "coils1+coils2", total, f"more than {RUN_SCENARIO_MAX_COILS} coils")
        if (
            semantic
            and self.scenario != Scenario.CUSTOM
            and (self.target1_cdeg or self.target2_cdeg or self.coils1 or self.coils2)
        ):
            raise _fail(
                type(self),
                "scenario",
                self.scenario,
                "a predefined scenario needs targets 0 and empty coil sets (SPEC §3.3)",
            )

    def to_payload(self) -> bytes:
        head = Message.to_payload(self)
        try:
            tail = bytes((len(self.coils1), len(self.coils2), *self.coils1, *self.coils2))
        except (ValueError, TypeError):
            self.validate(semantic=False)
            raise
        if len(head) + len(tail) > MAX_PAYLOAD:
            self.validate(semantic=False)
        return head + tail

    @classmethod
    def from_payload(cls, payload: bytes) -> Self:
        if len(payload) < cls._VAR_FIXED:
            raise MessageError(
                f"RUN_SCENARIO payload of {len(payload)} bytes is shorter than "
                f"its {cls._VAR_FIXED}-byte fixed part"
            )
        n1, n2 = payload[7], payload[8]
        if n1 + n2 > RUN_SCENARIO_MAX_COILS:
            raise MessageError(f"RUN_SCENARIO n1 + n2 = {n1 + n2} exceeds {RUN_SCENARIO_MAX_COILS}")
        if len(payload) < cls._VAR_FIXED + n1 + n2:
            raise MessageError(
                f"RUN_SCENARIO payload of {len(payload)} bytes is too short for n1 = {n1}, n2 = {n2} coils"
            )
        msg = cls._build(cls._STRUCT.unpack_from(payload))
        object.__setattr__(msg, "coils1", tuple(payload[9 : 9 + n1]))
        object.__setattr__(msg, "coils2", tuple(payload[9 + n1 : 9 + n1 + n2]))
        return msg

    @classmethod
    def predefined(
        cls,
        scenario: Scenario | int,
        law: ControlLaw | int = ControlLaw.DEFAULT,
        flags: RunFlags | int = RunFlags.NONE,
    ) -> RunScenario:
        """RUN_SCENARIO for scenario 1..4 (Table 2) or 5 (neutral)."""
        return cls(scenario=scenario, law=law, flags=flags)


# SPEC §3.3 fields after the fixed part are not dataclass wire fields; MIN_PAYLOAD counts n1 and n2.
RunScenario.MIN_PAYLOAD = RunScenario._VAR_FIXED


@_message(MsgType.STOP_SCENARIO, TO_DEVICE)
@dataclass(slots=True)
class StopScenario(Message):
    """Abort the running scenario: coils off, scenario ABORTED, stays armed."""


@_message(MsgType.TARE_TILT, TO_DEVICE)
@dataclass(slots=True)
class TareTilt(Message):
    """Take the current IMU attitude as zero tilt."""


@_message(MsgType.STEP_MAGNET, TO_DEVICE)
@dataclass(slots=True)
class StepMagnet(Message):
    """Move one magnet (0 or 1) by ``steps`` coils (signed: positive = increasing angle)."""

    magnet: int = _u8(hi=1)
    steps: int = _i8()


@_message(MsgType.SET_ESTIMATE, TO_DEVICE)
@dataclass(slots=True)
class SetEstimate(Message):
    """Tell the device where the magnets are (only while no scenario runs)."""

    angle1_cdeg: int = _angle_cdeg()
    angle2_cdeg: int = _angle_cdeg()


@_message(MsgType.CLEAR_FAULTS, TO_DEVICE)
@dataclass(slots=True)
class ClearFaults(Message):
    """Clear latched faults; the device returns to IDLE, disarmed."""


# ---------------------------------------------------------------- device -> host (SPEC §3.2)


@_message(MsgType.HEARTBEAT, TO_HOST)
@dataclass(slots=True)
class DeviceHeartbeat(Message):
    """Device keep-alive at 5 Hz with its state and link counters."""

    device_time_us: int = _u32()
    state: int = _u8(enum=DeviceState)
    faults: int = _u16(hi=(1 << len(FaultCode)) - 1)
    rx_frames: int = _u16()
    rx_errors: int = _u16()
    tx_dropped: int = _u16()


@_message(MsgType.HELLO_REPLY, TO_HOST)
@dataclass(slots=True)
class HelloReply(Message):
    """Who the device is: protocol, firmware version and build, board, sizes, capabilities, clock."""

    protocol: int = _u8()
    protocol_minor: int = _u8()
    fw_major: int = _u8()
    fw_minor: int = _u8()
    fw_patch: int = _u8()
    build_hash: bytes = _wire("8s")
    board: int = _u8(enum=Board)
    coil_count: int = _u8(hi=COIL_COUNT)
    gate_count: int = _u8(hi=GATE_COUNT)
    capabilities: int = _u16(enum=Capability)
    device_time_us: int = _u32()
    max_payload: int = _u8()

    @property
    def firmware_version(self) -> str:
        return f"{self.fw_major}.{self.fw_minor}.{self.fw_patch}"


@_message(MsgType.ACK, TO_HOST)
@dataclass(slots=True)
class Ack(Message):
    """The command (seq, type) was executed."""

    acked_seq: int = _u16()
    acked_type: int = _u8(enum=MsgType)


@_message(MsgType.NACK, TO_HOST)
@dataclass(slots=True)
class Nack(Message):
    """The command (seq, type) was refused; ``error`` says why (SPEC §3.5)."""

    acked_seq: int = _u16()
    acked_type: int = _u8()
    error: int = _u8(enum=ErrorCode)

    @classmethod
    def from_payload(cls, payload: bytes) -> Self:
        msg = Message.from_payload.__func__(cls, payload)  # super() breaks in slots dataclasses
        object.__setattr__(msg, "acked_type", _enum_or_int(MsgType, msg.acked_type))
        return msg


@_message(MsgType.PARAM_VALUE, TO_HOST)
@dataclass(slots=True)
class ParamValue(Message):
    """The value of one parameter, after SET_PARAM or GET_PARAM."""

    param: int = _u8(enum=Param)
    value: float = _f32()


@_message(MsgType.SCENARIO_STATUS, TO_HOST)
@dataclass(slots=True)
class ScenarioStatus(Message):
    """Progress of the running scenario, on every state change and at STATUS_RATE_HZ."""

    device_time_us: int = _u32()
    scenario: int = _u8(enum=Scenario)
    law: int = _u8(enum=ControlLaw)
    state: int = _u8(enum=ScenarioState)
    result: int = _u8(enum=ScenarioResult)
    progress_pct: int = _u8(hi=100)
    elapsed_us: int = _u32()
    angle1_cdeg: int = _angle_cdeg()
    angle2_cdeg: int = _angle_cdeg()


@_message(MsgType.GATE_EVENT, TO_HOST)
@dataclass(slots=True)
class GateEvent(Message):
    """An optical gate changed: ``blocked`` 1 when a magnet starts covering it, 0 when it clears."""

    counter: int = _u16()
    device_time_us: int = _u32()
    gate: int = _u8(hi=MAX_COIL_INDEX)
    blocked: int = _u8(hi=1)


@_message(MsgType.TILT_SAMPLE, TO_HOST)
@dataclass(slots=True)
class TiltSample(Message):
    """Roll and pitch in centidegrees about the paper's x and y axes, after tare."""

    counter: int = _u16()
    device_time_us: int = _u32()
    roll_cdeg: int = _i16()
    pitch_cdeg: int = _i16()


@_message(MsgType.COIL_STATE, TO_HOST, fixed=("counter", "device_time_us", "energised"))
@dataclass(slots=True)
class CoilState(Message):
    """Energised coils (bit i = coil index i) and their set-points in mA, ascending coil index."""

    counter: int = _u16()
    device_time_us: int = _u32()
    energised: int = _u32()
    current_ma: tuple[int, ...] = ()

    def _validate_extra(self, semantic: bool) -> None:
        if not isinstance(self.current_ma, tuple | list):
            raise _fail(type(self), "current_ma", self.current_ma, "must be a sequence of currents")
        n = self.energised.bit_count() if isinstance(self.energised, int) else -1
        if len(self.current_ma) != n:
            raise _fail(
                type(self),
                "current_ma",
                self.current_ma,
                f"has {len(self.current_ma)} values but energised 0x{self.energised:08x} sets {n} bits",
            )
        for c in self.current_ma:
            if not isinstance(c, int) or not -0x8000 <= c <= 0x7FFF:
                raise _fail(type(self), "current_ma", self.current_ma, f"value {c!r} does not fit in an i16")

    def to_payload(self) -> bytes:
        try:
            n = len(self.current_ma)
            return Message.to_payload(self) + struct.pack(f"<{n}h", *self.current_ma)
        except (struct.error, TypeError):
            self.validate(semantic=False)
            raise

    @classmethod
    def from_payload(cls, payload: bytes) -> Self:
        if len(payload) < 10:
            raise MessageError(
                f"COIL_STATE payload of {len(payload)} bytes is shorter than its 10-byte fixed part"
            )
        counter, t, energised = cls._STRUCT.unpack_from(payload)
        n = energised.bit_count()
        if len(payload) < 10 + 2 * n:
            raise MessageError(
                f"COIL_STATE payload of {len(payload)} bytes is too short for "
                f"{n} currents (energised 0x{energised:08x})"
            )
        msg = cls._build((counter, t, energised))
        object.__setattr__(msg, "current_ma", struct.unpack_from(f"<{n}h", payload, 10))
        return msg

    def currents_by_coil(self) -> dict[int, int]:
        """``{coil index: current_ma}`` of the energised coils."""
        coils = [i for i in range(32) if self.energised >> i & 1]
        return dict(zip(coils, self.current_ma, strict=True))

    @classmethod
    def from_currents(cls, counter: int, device_time_us: int, currents_ma: Sequence[int]) -> CoilState:
        """Build from one current per coil (index = position; 0 = off)."""
        if len(currents_ma) > 32:
            raise MessageError(f"CoilState.from_currents: {len(currents_ma)} coils, at most 32")
        energised = 0
        on: list[int] = []
        for i, c in enumerate(currents_ma):
            if c:
                energised |= 1 << i
                on.append(int(c))
        return cls(counter=counter, device_time_us=device_time_us, energised=energised, current_ma=tuple(on))


# ---------------------------------------------------------------- COIL_RECORD (SPEC §3.2.1)

COIL_RECORD_FIXED = 13
"""counter, index, lost, t0_us, level_ma, n: the part before the base state."""
COIL_RECORD_MRU = 6
"""States a record's references can reach: the current one and the five before it (SPEC §3.2.1)."""
COIL_RECORD_DT_ESCAPE = 0x1FFF
"""A token's ``dt`` field value meaning "the time step follows as a u32"."""
_STATE_RUNS, _STATE_NEG, _STATE_CUR, _STATE_MASK = 0x07, 0x08, 0x10, 0x20
_RUN_MAX = 8
_RUNS_MAX = 7


@dataclass(frozen=True, slots=True)
class CoilOutputs:
    """One state of the coil outputs in a COIL_RECORD: the energised coils (bit i = coil i), the reversed
    ones (H-bridge), and the current of each energised coil in mA (ascending coil index), or None when
    every energised coil carries the record's ``level_ma``."""

    energised: int = 0
    negative: int = 0
    currents_ma: tuple[int, ...] | None = None

    def current_ma(self, level_ma: int) -> tuple[int, ...]:
        """Signed set-points of the energised coils in ascending index (as ``COIL_STATE.current_ma``)."""
        mags = self.currents_ma if self.currents_ma is not None else (level_ma,) * self.energised.bit_count()
        coils = [i for i in range(COIL_COUNT) if self.energised >> i & 1]
        return tuple(-m if self.negative >> c & 1 else m for c, m in zip(coils, mags, strict=False))

    def normalised(self, level_ma: int) -> CoilOutputs:
        """The canonical form: ``currents_ma`` None when every current equals ``level_ma``."""
        if self.currents_ma is not None and all(c == level_ma for c in self.currents_ma):
            return CoilOutputs(self.energised, self.negative, None)
        return self

    def to_fields(self) -> dict[str, Any]:
        return {"energised": int(self.energised), "negative": int(self.negative),
                "currents_ma": None if self.currents_ma is None else [int(c) for c in self.currents_ma]}

    @classmethod
    def from_fields(cls, v: Mapping[str, Any]) -> CoilOutputs:
        cur = v.get("currents_ma")
        return cls(int(v["energised"]), int(v.get("negative", 0)), None if cur is None else tuple(cur))


class CoilTransition(NamedTuple):
    """One output change of a COIL_RECORD."""

    index: int
    """Number of the change since reset (mod 2^16)."""
    device_time_us: int
    """When the outputs took this state (device time, u32, wraps)."""
    energised: int
    negative: int
    current_ma: tuple[int, ...]
    """Signed set-point (mA) of each energised coil, ascending index (as ``COIL_STATE.current_ma``)."""


def coil_runs(mask: int) -> list[tuple[int, int]]:
    """(start, length) of the maximal runs of consecutive set bits of ``mask`` (coils 0..31, no wrap),
    ascending, each split into pieces of at most 8 coils: a STATE's run bytes (SPEC §3.2.1)."""
    runs: list[tuple[int, int]] = []
    i = 0
    while i < COIL_COUNT:
        if not mask >> i & 1:
            i += 1
            continue
        j = i
        while j < COIL_COUNT and mask >> j & 1:
            j += 1
        for s in range(i, j, _RUN_MAX):
            runs.append((s, min(_RUN_MAX, j - s)))
        i = j
    return runs


def _run_byte(start: int, length: int) -> int:
    return start | (length - 1) << 5


def _state_bytes(s: CoilOutputs) -> bytes:
    runs = coil_runs(s.energised)
    if len(runs) <= _RUNS_MAX:
        code, body = len(runs), bytes(_run_byte(a, n) for a, n in runs)
    else:
        code, body = _STATE_MASK, struct.pack("<I", s.energised)
    if s.negative:
        code |= _STATE_NEG
        body += struct.pack("<I", s.negative)
    if s.currents_ma is not None:
        code |= _STATE_CUR
        body += struct.pack(f"<{len(s.currents_ma)}H", *s.currents_ma)
    return bytes((code,)) + body


def _read_runs(p: bytes, pos: int, r: int) -> tuple[int, int]:
    if pos + r > len(p):
        raise MessageError("COIL_RECORD ends inside a run list")
    mask = 0
    for b in p[pos:pos + r]:
        start, length = b & 0x1F, (b >> 5) + 1
        for k in range(length):
            mask |= 1 << ((start + k) & 31)
    return mask, pos + r


def _read_state(p: bytes, pos: int) -> tuple[CoilOutputs, int]:
    if pos >= len(p):
        raise MessageError("COIL_RECORD ends before a state")
    code = p[pos]
    pos += 1
    if code & 0xC0 or (code & _STATE_MASK and code & _STATE_RUNS):
        raise MessageError(f"COIL_RECORD state code 0x{code:02x} has reserved bits set")
    if code & _STATE_MASK:
        if pos + 4 > len(p):
            raise MessageError("COIL_RECORD ends inside a state's energised mask")
        (energised,) = struct.unpack_from("<I", p, pos)
        pos += 4
    else:
        energised, pos = _read_runs(p, pos, code & _STATE_RUNS)
    negative = 0
    if code & _STATE_NEG:
        if pos + 4 > len(p):
            raise MessageError("COIL_RECORD ends inside a state's negative mask")
        (negative,) = struct.unpack_from("<I", p, pos)
        pos += 4
    currents = None
    if code & _STATE_CUR:
        n = energised.bit_count()
        if pos + 2 * n > len(p):
            raise MessageError("COIL_RECORD ends inside a state's currents")
        currents = struct.unpack_from(f"<{n}H", p, pos)
        pos += 2 * n
    return CoilOutputs(energised, negative, currents), pos


@_message(MsgType.COIL_RECORD, TO_HOST, fixed=("counter", "index", "lost", "t0_us", "level_ma"))
@dataclass(slots=True)
class CoilRecord(Message):
    """Every change of the coil outputs, batched (SPEC §3.2.1): the state that began at ``t0_us`` (the
    ``index``-th change since reset) and the changes after it, each ``dt_us`` after the one before.

    ``entries`` are (dt_us, state) pairs; the wire form references recent states instead of repeating them,
    which :meth:`to_payload` decides and :meth:`from_payload` resolves. ``lost`` counts the changes the
    device could not record (its buffer was full) since reset."""

    counter: int = _u16()
    index: int = _u16()
    lost: int = _u16()
    t0_us: int = _u32()
    level_ma: int = _u16(hi=10000)
    base: CoilOutputs = CoilOutputs()
    entries: tuple[tuple[int, CoilOutputs], ...] = ()

    def _validate_extra(self, semantic: bool) -> None:
        cls = type(self)
        states = [self.base] + [e[1] if isinstance(e, tuple | list) and len(e) == 2 else None
                                for e in self.entries]
        for s in states:
            if not isinstance(s, CoilOutputs):
                raise _fail(cls, "entries", self.entries, "must be (dt_us, CoilOutputs) pairs")
            for name in ("energised", "negative"):
                v = getattr(s, name)
                if not isinstance(v, int) or not 0 <= v <= 0xFFFF_FFFF:
                    raise _fail(cls, name, v, "does not fit in a u32")
            if s.currents_ma is not None:
                if len(s.currents_ma) != s.energised.bit_count():
                    raise _fail(cls, "currents_ma", s.currents_ma,
                                f"has {len(s.currents_ma)} values for {s.energised.bit_count()} coils")
                for c in s.currents_ma:
                    if not isinstance(c, int) or not 0 <= c <= (10000 if semantic else 0xFFFF):
                        raise _fail(cls, "currents_ma", s.currents_ma, f"value {c!r} is out of range")
            if semantic and s.negative & ~s.energised:
                raise _fail(cls, "negative", s.negative, "reverses a coil that is not energised")
        for e in self.entries:
            if not isinstance(e[0], int) or not 0 <= e[0] <= 0xFFFF_FFFF:
                raise _fail(cls, "dt_us", e[0], "does not fit in a u32")
        if len(self.entries) > 0xFF:
            raise _fail(cls, "entries", len(self.entries), "more than 255")
        if semantic and len(self.to_payload()) > MAX_PAYLOAD:
            raise _fail(cls, "entries", len(self.entries), f"do not fit in {MAX_PAYLOAD} bytes")

    def to_payload(self) -> bytes:
        """The canonical encoding (the firmware's, protocol/cpp CoilRecordWriter)."""
        level = self.level_ma
        base = self.base.normalised(level)
        out = bytearray(Message.to_payload(self))
        out.append(len(self.entries))
        out += _state_bytes(base)
        mru = [base]
        for dt, raw in self.entries:
            s = raw.normalised(level)
            tok_dt = dt if dt < COIL_RECORD_DT_ESCAPE else COIL_RECORD_DT_ESCAPE
            ext = struct.pack("<I", dt) if tok_dt == COIL_RECORD_DT_ESCAPE else b""
            hit = -1
            if s.currents_ma is None:
                for j in range(1, len(mru)):
                    m = mru[j]
                    if m.currents_ma is None and m.energised == s.energised and m.negative == s.negative:
                        hit = j
                        break
            if hit > 0:
                out += struct.pack("<H", tok_dt | (hit - 1) << 13) + ext
                mru.insert(0, mru.pop(hit))
                continue
            runs = coil_runs(s.energised)
            if s.currents_ma is None and not s.negative and len(runs) in (1, 2):
                out += struct.pack("<H", tok_dt | (4 + len(runs)) << 13) + ext
                out += bytes(_run_byte(a, n) for a, n in runs)
            else:
                out += struct.pack("<H", tok_dt | 7 << 13) + ext + _state_bytes(s)
            mru.insert(0, s)
            del mru[COIL_RECORD_MRU:]
        return bytes(out)

    @classmethod
    def from_payload(cls, payload: bytes) -> Self:
        p = bytes(payload)
        if len(p) < COIL_RECORD_FIXED + 1:
            raise MessageError(f"COIL_RECORD payload of {len(p)} bytes is shorter than its "
                               f"{COIL_RECORD_FIXED + 1}-byte fixed part")
        msg = cls._build(cls._STRUCT.unpack_from(p))
        n = p[12]
        base, pos = _read_state(p, COIL_RECORD_FIXED)
        mru = [base]
        entries = []
        for _ in range(n):
            if pos + 2 > len(p):
                raise MessageError(f"COIL_RECORD ends before its {n} entries")
            tok = p[pos] | p[pos + 1] << 8
            pos += 2
            dt, ref = tok & COIL_RECORD_DT_ESCAPE, tok >> 13
            if dt == COIL_RECORD_DT_ESCAPE:
                if pos + 4 > len(p):
                    raise MessageError("COIL_RECORD ends inside a time step")
                (dt,) = struct.unpack_from("<I", p, pos)
                pos += 4
            if ref <= 4:
                if ref + 1 >= len(mru):
                    raise MessageError(f"COIL_RECORD refers to state {ref + 1} of {len(mru)}")
                s = mru.pop(ref + 1)
                mru.insert(0, s)
            else:
                if ref == 7:
                    s, pos = _read_state(p, pos)
                else:
                    mask, pos = _read_runs(p, pos, ref - 4)
                    s = CoilOutputs(mask)
                mru.insert(0, s)
                del mru[COIL_RECORD_MRU:]
            entries.append((dt, s))
        object.__setattr__(msg, "base", base)
        object.__setattr__(msg, "entries", tuple(entries))
        return msg

    def transitions(self) -> list[CoilTransition]:
        """The base state and every entry as absolute output changes (index, time, currents)."""
        level = self.level_ma
        t = self.t0_us
        out = [CoilTransition(self.index, t, self.base.energised, self.base.negative,
                              self.base.current_ma(level))]
        for k, (dt, s) in enumerate(self.entries, 1):
            t = (t + dt) & 0xFFFF_FFFF
            out.append(CoilTransition((self.index + k) & 0xFFFF, t, s.energised, s.negative,
                                      s.current_ma(level)))
        return out

    def to_fields(self) -> dict[str, Any]:
        return {"counter": int(self.counter), "index": int(self.index), "lost": int(self.lost),
                "t0_us": int(self.t0_us), "level_ma": int(self.level_ma), "base": self.base.to_fields(),
                "entries": [{"dt_us": int(dt), **s.to_fields()} for dt, s in self.entries]}

    @classmethod
    def from_fields(cls, values: Mapping[str, Any]) -> Self:
        known = {"counter", "index", "lost", "t0_us", "level_ma", "base", "entries"}
        unknown = set(values) - known
        if unknown:
            raise MessageError(f"COIL_RECORD: unknown fields {sorted(unknown)}")
        return cls(counter=values["counter"], index=values["index"], lost=values["lost"],
                   t0_us=values["t0_us"], level_ma=values["level_ma"],
                   base=CoilOutputs.from_fields(values["base"]),
                   entries=tuple((int(e["dt_us"]), CoilOutputs.from_fields(e)) for e in values["entries"]))


CoilRecord.MIN_PAYLOAD = COIL_RECORD_FIXED + 1  # the fixed fields, n and the base state's code

@_message(MsgType.MAGNET_STATE, TO_HOST)
@dataclass(slots=True)
class MagnetState(Message):
    """The device's estimate of both magnets: angles (cdeg) and velocities (decidegrees/s)."""

    counter: int = _u16()
    device_time_us: int = _u32()
    angle1_cdeg: int = _angle_cdeg()
    velocity1_ddeg_s: int = _i16()
    angle2_cdeg: int = _angle_cdeg()
    velocity2_ddeg_s: int = _i16()
    flags: int = _u8(enum=MagnetFlags)


@_message(MsgType.FAULT, TO_HOST)
@dataclass(slots=True)
class Fault(Message):
    """A fault (SPEC §3.6); every coil was de-energised before it was sent."""

    device_time_us: int = _u32()
    code: int = _u8(enum=FaultCode)
    detail: int = _u8()


@_message(MsgType.TEXT, TO_HOST, fixed=("level",))
@dataclass(slots=True)
class Text(Message):
    """A log line from the device (UTF-8, at most 95 bytes, not NUL-terminated)."""

    level: int = _u8(enum=TextLevel)
    text: str = ""

    def _validate_extra(self, semantic: bool) -> None:
        if not isinstance(self.text, str):
            raise _fail(type(self), "text", self.text, "must be a str")
        n = len(self.text.encode("utf-8", "surrogateescape"))
        if n > TEXT_MAX_BYTES:
            raise _fail(type(self), "text", self.text, f"is {n} UTF-8 bytes, at most {TEXT_MAX_BYTES}")

    def to_payload(self) -> bytes:
        try:
            # surrogateescape gives back the exact bytes of a decoded frame whose text was not UTF-8
            body = self.text.encode("utf-8", "surrogateescape")
        except AttributeError:
            self.validate(semantic=False)
            raise
        if len(body) > TEXT_MAX_BYTES:
            self.validate(semantic=False)
        return Message.to_payload(self) + body

    @classmethod
    def from_payload(cls, payload: bytes) -> Self:
        if len(payload) < 1:
            raise MessageError("TEXT payload is empty; it needs at least the level byte")
        msg = cls._build((payload[0],))
        # SPEC: up to 95 bytes of text; bytes after that are ignored like any trailing extension.
        object.__setattr__(
            msg, "text", bytes(payload[1 : 1 + TEXT_MAX_BYTES]).decode("utf-8", "surrogateescape")
        )
        return msg


STREAM_TYPES: frozenset[MsgType] = frozenset(
    {MsgType.GATE_EVENT, MsgType.TILT_SAMPLE, MsgType.COIL_STATE, MsgType.MAGNET_STATE, MsgType.COIL_RECORD}
)
"""Device streams that carry their own ``counter`` (SPEC §4)."""


def message_class(msg_type: int, direction: Direction) -> type[Message] | None:
    """The class of ``msg_type`` as received in ``direction``, or None if that direction does not know it."""
    if direction == TO_HOST:
        return MESSAGES_TO_HOST.get(msg_type)
    if direction == TO_DEVICE:
        return MESSAGES_TO_DEVICE.get(msg_type)
    raise MessageError(f"direction must be 'to_host' or 'to_device', not {direction!r}")


def decode_payload(msg_type: int, payload: bytes, direction: Direction) -> Message:
    """Decode a payload of ``msg_type`` received in ``direction``; :class:`MessageError` if unknown/short."""
    cls = message_class(msg_type, direction)
    if cls is None:
        raise MessageError(f"message type 0x{msg_type:02x} is not known {direction.replace('_', ' ')}")
    return cls.from_payload(payload)
