"""A running simulation's log written as it goes: at most ``every_s`` of wall time lost to a ``kill -9``.

Parquet needs its footer, written when a file is closed, so one growing file would be unreadable after a
crash. :class:`ChunkedLog` instead writes every ``every_s`` seconds (wall time) the rows logged since the
last write as one small, complete Parquet file ``<name>.parts/part-NNNNNN.parquet`` (the same columns
as :func:`~rotorswarm.sim.results.write_parquet`), each written to a temporary name and renamed into place,
so a part is either whole or absent. :meth:`ChunkedLog.complete` writes the whole log as ``<name>.parquet``
and removes the parts. :func:`read_log` reads ``<name>.parquet`` if there is one, else the parts in order:
what a crashed run left.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from rotorswarm.atomic import replace_atomically
from rotorswarm.sim.results import write_parquet
from rotorswarm.sim.runner import SimResult, Simulation


class ChunkedLog:
    """Write ``sim``'s log under ``folder`` every ``every_s`` seconds of wall time (call :meth:`poll` often).

    Parameters
    ----------
    sim : Simulation
        The running simulation (its log is read with :meth:`Simulation.logged_since`).
    folder : Path
        Where ``<name>.parquet`` and ``<name>.parts/`` go.
    name : str
        The log's name (``"world"`` gives ``world.parquet``).
    every_s : float
        Wall-clock seconds between parts.
    metadata : dict, optional
        Written into every file's ``rotorswarm`` metadata.
    """

    def __init__(
        self, sim: Simulation, folder: Path, name: str, every_s: float = 1.0, metadata: dict | None = None
    ) -> None:
        if not every_s > 0:
            raise ValueError(f"every_s must be > 0, got {every_s}")
        self.sim, self.folder, self.name, self.every_s = sim, Path(folder), name, float(every_s)
        self.metadata = metadata or {}
        self.parts = self.folder / f"{name}.parts"
        self.parts.mkdir(parents=True, exist_ok=True)
        self.row = 0
        self.written = 0
        self._next = time.monotonic() + self.every_s

    def due(self) -> bool:
        """Whether ``every_s`` has passed since the last part."""
        return time.monotonic() >= self._next

    def poll(self) -> None:
        """Write a part if it is :meth:`due`."""
        if self.due():
            self.flush()

    def flush(self) -> None:
        """Write the rows logged since the last part (nothing if there are none)."""
        self._next = time.monotonic() + self.every_s
        log, end = self.sim.logged_since(self.row)
        if not log or end == self.row:
            return
        path = self.parts / f"part-{self.written:06d}.parquet"
        replace_atomically(path, lambda p: write_parquet(SimResult(log, {"part": self.written}, []), p, self.metadata))
        self.row = end
        self.written += 1

    def complete(self, result: SimResult) -> Path:
        """Write the whole log as ``<name>.parquet`` and remove the parts."""
        path = self.folder / f"{self.name}.parquet"
        replace_atomically(path, lambda p: write_parquet(result, p, self.metadata))
        shutil.rmtree(self.parts, ignore_errors=True)
        return path


def read_log(folder: str | Path, name: str):
    """The log ``<name>`` under ``folder`` as a pyarrow Table: the whole file, else its parts in order.

    Raises
    ------
    FileNotFoundError
        If there is neither.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    folder = Path(folder)
    whole = folder / f"{name}.parquet"
    if whole.exists():
        return pq.read_table(whole)
    parts = sorted((folder / f"{name}.parts").glob("part-*.parquet"))
    if not parts:
        raise FileNotFoundError(f"no {whole.name} and no parts in {folder / (name + '.parts')}")
    return pa.concat_tables([pq.read_table(p) for p in parts])


def logged_until(folder: str | Path, name: str) -> float:
    """The time (s) of the last row of log ``name`` under ``folder`` (NaN if it has none)."""
    t = read_log(folder, name)["t"].to_numpy()
    return float(t[-1]) if len(t) else float(np.nan)
