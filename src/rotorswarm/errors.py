"""Errors raised on bad input, before anything flies."""

from __future__ import annotations


class ConfigError(ValueError):
    """A configuration value is missing or invalid.

    The message always names the offending field (``field``) and, where there is one, the file
    (``source``), so that the user can fix the input without reading a traceback.

    Parameters
    ----------
    field : str
        The offending field, dotted from the top of its file (``"reference.radius_m"``).
    message : str
        What is wrong with it.
    source : str, optional
        The file (or other origin) of the value.
    """

    def __init__(self, field: str, message: str, source: str | None = None) -> None:
        self.field = field
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field}: {message}")


class ControllerError(RuntimeError):
    """A controller was used in a way that would fly it wrongly (not a bad value: a missing call).

    Like :class:`ConfigError`, the message names the offending part of the interface
    (``field``), e.g. ``"applied"`` for a wrench observer that was never told the applied wrench.

    Parameters
    ----------
    field : str
        The call or argument that is missing or wrong.
    message : str
        What is wrong, and how to fix it.
    """

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")
