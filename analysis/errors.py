"""Errors of the analysis part, rooted in the project's one hierarchy (:mod:`emass.protocol.errors`)."""

from __future__ import annotations

from emass.protocol.errors import ConfigError, EmassError

__all__ = ["AnalysisError", "ConfigError", "RunDataError", "FitError"]


class AnalysisError(EmassError, ValueError):
    """An analysis cannot be done on the data given (the message says which run and what is missing)."""


class RunDataError(AnalysisError):
    """A run's log lacks what re-simulation needs (no coil states, no gate events, unknown run id...)."""


class FitError(AnalysisError):
    """Model identification failed or was asked for something it cannot fit (unknown parameter...)."""
