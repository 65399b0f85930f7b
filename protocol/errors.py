"""The one exception hierarchy of E-MASS Bench.

Every error the project raises on purpose is an :class:`EmassError`. Each subclass also derives from the
builtin exception a caller would naturally catch (``OSError`` for link problems, ``ValueError`` for bad
bytes or bad configuration, ...), so ``except ValueError`` keeps working for code that does not know us.
"""

from __future__ import annotations

__all__ = [
    "EmassError",
    "TransportError",
    "PortNotFound",
    "TransportClosed",
    "ProtocolError",
    "FrameError",
    "MessageError",
    "ConfigError",
    "DeviceError",
    "CommandRejected",
    "DeviceFault",
    "VersionMismatch",
    "DeviceTimeout",
    "TimeoutError_",
]


class EmassError(Exception):
    """Root of every error raised on purpose by E-MASS Bench."""


# ---------------------------------------------------------------- link


class UsageError(EmassError, ValueError):
    """A user-facing error of the command line: printed as ``emass: error: ...`` with exit status 2."""


class TransportError(EmassError, OSError):
    """The byte link failed: a port cannot be opened, read or written, or the URL is unusable."""


class PortNotFound(TransportError):
    """The named port or device does not exist (message names it and lists the ports that do)."""


class TransportClosed(TransportError):
    """An operation was attempted on a transport that is already closed."""


# ---------------------------------------------------------------- bytes and messages


class ProtocolError(EmassError, ValueError):
    """Bytes or message fields that violate protocol/SPEC.md."""


class FrameError(ProtocolError):
    """A frame cannot be encoded or decoded (COBS, CRC, version, length)."""


class MessageError(ProtocolError):
    """A message field is out of range or a payload does not match its message type."""


# ---------------------------------------------------------------- configuration


class ConfigError(EmassError, ValueError):
    """A configuration file, option or parameter value is invalid."""


# ---------------------------------------------------------------- the device


class DeviceError(EmassError, RuntimeError):
    """The coil driver answered, but not as required (NACK, fault, wrong version, ...)."""


class CommandRejected(DeviceError):
    """The device NACKed a command; ``error`` is the SPEC §3.5 error code."""

    def __init__(self, message: str, *, msg_type: int | None = None, error: int | None = None) -> None:
        super().__init__(message)
        self.msg_type = msg_type
        self.error = error


class DeviceFault(DeviceError):
    """The device reported a latched fault (SPEC §3.6); ``code`` is the fault code."""

    def __init__(self, message: str, *, code: int | None = None, detail: int | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.detail = detail


class VersionMismatch(DeviceError):
    """The device speaks another protocol major version, or a firmware version the host refuses."""


class DeviceTimeout(EmassError, TimeoutError):
    """The device did not answer within the allotted time (after retries)."""


# ARCHITECTURE.md names the timeout error ``TimeoutError_``; both names are the same class.
TimeoutError_ = DeviceTimeout
