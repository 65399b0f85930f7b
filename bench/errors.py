"""Errors of the bench application, rooted in the project's one hierarchy (:mod:`emass.protocol.errors`)."""

from __future__ import annotations

from emass.protocol.errors import (
    CommandRejected,
    ConfigError,
    DeviceError,
    DeviceFault,
    DeviceTimeout,
    EmassError,
    TransportError,
    VersionMismatch,
)

__all__ = [
    "EmassError",
    "ConfigError",
    "DeviceError",
    "DeviceFault",
    "DeviceTimeout",
    "TransportError",
    "VersionMismatch",
    "CommandRejected",
    "LogFormatError",
    "LogWriteError",
    "LogDamaged",
    "CatalogueError",
    "PlanError",
    "SessionError",
    "ScenarioBusy",
    "LinkLost",
    "InterlockTripped",
]


class LogFormatError(EmassError, ValueError):
    """A log file is not an E-MASS log, is of a newer format, or is damaged where it must not be."""


class LogWriteError(EmassError, RuntimeError):
    """The run log could not be written (disk full, I/O error); the failed write left nothing partial."""


class LogDamaged(LogFormatError):
    """A log is damaged in the middle: a reader that is not told to accept damage stops with this."""

    def __init__(self, message: str, *, offset: int, record: int, resume_offset: int | None) -> None:
        super().__init__(message)
        self.offset = offset
        self.record = record
        self.resume_offset = resume_offset


class CatalogueError(EmassError, ValueError):
    """The run catalogue cannot be opened, or a run id does not match exactly one run."""


class PlanError(ConfigError):
    """A test-plan file is invalid (the message names the step and the key)."""


class SessionError(EmassError, RuntimeError):
    """The session cannot do what was asked in its current state."""


class ScenarioBusy(SessionError):
    """A scenario is already running; stop it (or wait for it) before starting another."""


class LinkLost(TransportError):
    """The link to the coil driver was lost and could not be re-established in time."""


class InterlockTripped(DeviceError):
    """A host-side safety interlock aborted the run (coils are off); ``name`` says which."""

    def __init__(self, message: str, *, name: str) -> None:
        super().__init__(message)
        self.name = name
