"""Small helpers that read validated values out of parsed TOML tables.

Each helper names the dotted field path in its error, so a bad file is reported as
``quadroxl.toml: motor.omega_max_rad_s: must be > 0, got -3``.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.errors import ConfigError


def toml_file(name_or_path: str | Path, folder: Path, what: str) -> Path:
    """A TOML file given by path, or a built-in one of ``folder`` by name (``what`` names the field)."""
    p = Path(name_or_path)
    if p.suffix == ".toml":
        return p
    candidate = folder / f"{name_or_path}.toml"
    if not candidate.exists():
        builtin = ", ".join(sorted(q.stem for q in folder.glob("*.toml")))
        raise ConfigError(what, f"unknown {what} {str(name_or_path)!r}; built-in: {builtin}")
    return candidate


def load_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file, reporting syntax errors with the file name."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("path", f"no such file: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("syntax", str(exc), source=str(path)) from None


class Table:
    """A view of a TOML table that knows its dotted path and its source file."""

    def __init__(self, data: Mapping[str, Any], path: str = "", source: str | None = None) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(path or "<root>", "must be a table", source)
        self.data = data
        self.path = path
        self.source = source

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self._name(key), message, self.source)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data:
            if default is ...:
                raise self.error(key, "missing required field")
            return default
        return self.data[key]

    def table(self, key: str, default: Mapping[str, Any] | None = None) -> Table:
        if key not in self.data:
            if default is None:
                raise self.error(key, "missing required table")
            return Table(default, self._name(key), self.source)
        return Table(self.data[key], self._name(key), self.source)

    def tables(self, key: str) -> list[Table]:
        items = self.raw(key, [])
        if not isinstance(items, list):
            raise self.error(key, "must be an array of tables")
        return [Table(it, f"{self._name(key)}[{i}]", self.source) for i, it in enumerate(items)]

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, ... if default is None else default)
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}; got {value!r}")
        return value

    def number(
        self,
        key: str,
        default: float | None = None,
        *,
        positive: bool = False,
        nonnegative: bool = False,
        lo: float | None = None,
        hi: float | None = None,
    ) -> float:
        value = self.raw(key, ... if default is None else default)
        return check_number(self._name(key), value, positive, nonnegative, lo, hi, self.source)

    def boolean(self, key: str, default: bool | None = None) -> bool:
        value = self.raw(key, ... if default is None else default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {value!r}")
        return value

    def vector(self, key: str, length: int = 3, default: Any = None, *, positive: bool = False) -> np.ndarray:
        value = self.raw(key, ... if default is None else default)
        return check_vector(self._name(key), value, length, positive, self.source)

    def check_unknown(self, allowed: set[str]) -> None:
        unknown = sorted(set(self.data) - allowed)
        if unknown:
            raise self.error(unknown[0], f"unknown field (allowed: {', '.join(sorted(allowed))})")


def check_number(
    name: str,
    value: Any,
    positive: bool = False,
    nonnegative: bool = False,
    lo: float | None = None,
    hi: float | None = None,
    source: str | None = None,
) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(name, f"must be a number, got {value!r}", source)
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(name, f"must be finite, got {value}", source)
    if positive and value <= 0:
        raise ConfigError(name, f"must be > 0, got {value:g}", source)
    if nonnegative and value < 0:
        raise ConfigError(name, f"must be >= 0, got {value:g}", source)
    if lo is not None and value < lo:
        raise ConfigError(name, f"must be >= {lo:g}, got {value:g}", source)
    if hi is not None and value > hi:
        raise ConfigError(name, f"must be <= {hi:g}, got {value:g}", source)
    return value


def check_vector(
    name: str, value: Any, length: int = 3, positive: bool = False, source: str | None = None
) -> np.ndarray:
    if not isinstance(value, list | tuple | np.ndarray) or len(value) != length:
        raise ConfigError(name, f"must be a list of {length} numbers, got {value!r}", source)
    out = np.array([check_number(f"{name}[{i}]", v, positive=positive, source=source) for i, v in enumerate(value)])
    return out


def check_finite_array(name: str, value: Any) -> np.ndarray:
    """Reject NaN or infinite entries in a numeric array, naming the field and the first bad index."""
    arr = np.asarray(value, dtype=float)
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ConfigError(name, f"must be finite, got {arr[idx]} at index {idx}")
    return arr
