"""Files written whole or not at all: a reader (or a run killed mid-write) never sees half of one.

Every record the project keeps while a run goes on — a sweep's status and tables, a flight log's parts, the
swarm's ``world.json`` and ``mocap.json``, the kept results of an experiment's flights — is written to a
temporary file beside its destination and then renamed over it with :func:`os.replace`, which POSIX makes
atomic within one file system. The temporary name starts with a dot and ends in ``.tmp`` (no reader's glob
matches it) and carries the process id and a random suffix, so that two writers never share one.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any


def replace_atomically(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` to write the file, then rename ``tmp`` over ``path``; on any error the temporary
    file is removed and the error raised, ``path`` untouched.

    Parameters
    ----------
    path : str or Path
        The destination.
    write : callable
        Writes the whole file at the path it is given (e.g. ``lambda p: pq.write_table(table, p)``).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_text_atomically(path: str | Path, text: str) -> Path:
    """:func:`replace_atomically` with ``text`` (UTF-8)."""
    return replace_atomically(path, lambda p: p.write_text(text, encoding="utf-8"))


def write_bytes_atomically(path: str | Path, data: bytes) -> Path:
    """:func:`replace_atomically` with ``data``."""
    return replace_atomically(path, lambda p: p.write_bytes(data))


def write_json_atomically(path: str | Path, obj: Any, indent: int | None = 2) -> Path:
    """:func:`replace_atomically` with ``obj`` as JSON (numpy scalars and other numbers through ``float``),
    ending in a newline."""
    return write_text_atomically(path, json.dumps(obj, indent=indent, default=float) + "\n")
