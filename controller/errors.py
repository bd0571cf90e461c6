"""One exception root for the control core."""

from __future__ import annotations


class ControllerError(Exception):
    """Root of every error the control core raises."""


class ConfigError(ControllerError, ValueError):
    """A parameter set that cannot be used (says what was expected and what arrived)."""


class ModeError(ControllerError):
    """A mode transition or command that does not fit the current mode."""


class CellError(ControllerError):
    """The cell refused a request or cannot do it (e.g. a simulation command on hardware)."""
