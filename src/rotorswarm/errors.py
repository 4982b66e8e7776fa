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
