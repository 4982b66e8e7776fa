"""Small helpers that read validated values out of parsed TOML tables.

Each helper names the dotted field path in its error, so a bad file is reported as
``quadroxl.toml: motor.omega_max_rad_s: must be > 0, got -3``.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.schema import LIMITS, check_tree, finite_number, short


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
    """Parse a TOML file, reporting syntax errors with the file name.

    Files larger than a few MB or not UTF-8 are refused before parsing; deep nesting and long lists after it
    (:data:`rotorswarm.schema.LIMITS`).
    """
    try:
        with open(path, "rb") as fh:
            raw = fh.read(int(LIMITS["file_bytes"]) + 1)
    except FileNotFoundError:
        raise ConfigError("path", f"no such file: {path}") from None
    except IsADirectoryError:
        raise ConfigError("path", f"is a directory, not a file: {path}") from None
    except OSError as exc:
        raise ConfigError("path", f"cannot read {path}: {exc.strerror or exc}") from None
    if len(raw) > int(LIMITS["file_bytes"]):
        raise ConfigError("file", f"larger than {int(LIMITS['file_bytes']) // 1024**2} MB", source=str(path))
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError("file", f"not UTF-8 text (byte {exc.start})", source=str(path)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(
            "syntax", str(exc).splitlines()[0] if str(exc) else "invalid TOML", source=str(path)
        ) from None
    except RecursionError:
        raise ConfigError("file", f"nested deeper than {LIMITS['depth']:g} levels", source=str(path)) from None
    check_tree(data, str(path))
    return data


class Table:
    """A view of a TOML table that knows its dotted path and its source file.

    With a ``schema`` (:class:`rotorswarm.schema.Schema`), a field's default and range come from the schema's
    entry of its path (``disturbances.gusts[].t_on_s``; ``variant`` picks the entries of a ``type``), so a
    parser names the field and nothing else: ``t.number("t_on_s")``.
    """

    def __init__(
        self,
        data: Mapping[str, Any],
        path: str = "",
        source: str | None = None,
        schema: Any = None,
        variant: str = "",
    ) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(path or "<root>", f"must be a table, got {short(data)}", source)
        self.data = data
        self.path = path
        self.source = source
        self.schema = schema
        self.variant = variant

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def spec(self, key: str):
        """The schema's field ``key`` of this table (None without a schema or entry)."""
        if self.schema is None:
            return None
        return self.schema.get(re.sub(r"\[\d+\]", "[]", self._name(key)), self.variant)

    def _child(self, data: Any, name: str, variant: str = "") -> Table:
        return Table(data, name, self.source, self.schema, variant)

    def error(self, key: str, message: str) -> ConfigError:
        return ConfigError(self._name(key), message, self.source)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data:
            if default is ...:
                spec = self.spec(key)
                if spec is not None and not spec.required:
                    return spec.default
                raise self.error(key, "missing required field")
            return default
        return self.data[key]

    def _value(self, key: str, default: Any):
        """The raw value and the schema entry (its default when ``default`` is None)."""
        spec = self.spec(key)
        if default is None and spec is not None:
            return self.raw(key, spec.default), spec
        return self.raw(key, ... if default is None else default), spec

    def table(self, key: str, default: Mapping[str, Any] | None = None, variant: str = "") -> Table:
        if key not in self.data:
            spec = self.spec(key)
            if default is None and spec is not None and isinstance(spec.default, Mapping):
                default = spec.default
            if default is None:
                raise self.error(key, "missing required table")
            return self._child(default, self._name(key), variant)
        return self._child(self.data[key], self._name(key), variant)

    def tables(self, key: str) -> list[Table]:
        items = self.raw(key, [])
        if not isinstance(items, list):
            raise self.error(key, f"must be an array of tables, got {short(items)}")
        spec = self.spec(key)
        if spec is not None:
            spec.check_items(self._name(key), len(items), self.source)
        return [self._child(it, f"{self._name(key)}[{i}]") for i, it in enumerate(items)]

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        value, spec = self._value(key, default)
        if spec is not None and choices is None:
            return spec.check(self._name(key), value, self.source)
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {short(value)}")
        if choices is not None and value not in choices:
            raise self.error(key, f"must be one of {', '.join(choices)}; got {short(value)}")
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
        value, spec = self._value(key, default)
        if spec is not None and not (positive or nonnegative or lo is not None or hi is not None):
            return float(spec.check_scalar(self._name(key), value, self.source))
        return check_number(self._name(key), value, positive, nonnegative, lo, hi, self.source)

    def integer(self, key: str, default: int | None = None) -> int:
        """A whole number (``seed = 1.5`` is refused), in the schema's range."""
        value, spec = self._value(key, default)
        if spec is not None:
            return int(spec.check(self._name(key), value, self.source))
        x = check_number(self._name(key), value, source=self.source)
        if x != int(x):
            raise self.error(key, f"must be a whole number, got {x:g}")
        return int(x)

    def boolean(self, key: str, default: bool | None = None) -> bool:
        value = self.raw(key, ... if default is None else default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {short(value)}")
        return value

    def vector(self, key: str, length: int | None = None, default: Any = None, *, positive: bool = False) -> np.ndarray:
        value, spec = self._value(key, default)
        if spec is not None and spec.kind == "vector" and not positive:
            return np.array(spec.check(self._name(key), value, self.source), dtype=float)
        return check_vector(self._name(key), value, 3 if length is None else length, positive, self.source)

    def points(self, key: str) -> np.ndarray:
        """A list of vectors (``[[x, y, z], …]``), its length checked before its elements."""
        value, spec = self._value(key, None)
        n = spec.length if spec is not None and spec.length else 3
        if spec is not None:
            spec.check(self._name(key), value, self.source)
        elif not isinstance(value, list) or not value:
            raise self.error(key, "must be a non-empty list of [x, y, z]")
        return np.array(
            [check_vector(f"{self._name(key)}[{i}]", q, n, source=self.source) for i, q in enumerate(value)]
        )

    def check_unknown(self, allowed: set[str] | None = None) -> None:
        """Refuse fields not in ``allowed`` (default: the schema's fields of this table)."""
        if allowed is None:
            allowed = self.schema.children(re.sub(r"\[\d+\]", "[]", self.path), self.variant)
        unknown = sorted(set(self.data) - allowed, key=str)
        if unknown:
            raise self.error(str(unknown[0])[:40], f"unknown field (allowed: {', '.join(sorted(allowed))})")


def check_number(
    name: str,
    value: Any,
    positive: bool = False,
    nonnegative: bool = False,
    lo: float | None = None,
    hi: float | None = None,
    source: str | None = None,
) -> float:
    value = finite_number(name, value, source)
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
        raise ConfigError(name, f"must be a list of {length} numbers, got {short(value)}", source)
    out = np.array([check_number(f"{name}[{i}]", v, positive=positive, source=source) for i, v in enumerate(value)])
    return out
