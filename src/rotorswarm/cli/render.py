"""Rendering for the command line: the console, progress bars and summary tables (rich)."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Sequence
from contextlib import contextmanager
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

console = Console(width=None if sys.stdout.isatty() else 140)

# (metric key, column label, scale) of a single vehicle's flight …
FLIGHT_COLUMNS = (
    ("rmse_m", "RMSE [cm]", 100.0),
    ("waypoint_rmse_m", "waypoint RMSE [cm]", 100.0),
    ("max_error_m", "max error [cm]", 100.0),
    ("steady_tilt_deg", "steady tilt [deg]", 1.0),
    ("max_tilt_deg", "max tilt [deg]", 1.0),
    ("saturation_fraction", "saturated [%]", 100.0),
    ("realtime_factor", "x real time", 1.0),
)
# … and of a formation's.
FORMATION_COLUMNS = (
    ("time_s", "converged at [s]", 1.0),
    ("shape_error_m", "shape error [cm]", 100.0),
    ("balance_error", "balance [%]", 100.0),
    ("min_separation_m", "min separation [m]", 1.0),
    ("arrival_spread_s", "arrival spread [s]", 1.0),
    ("realtime_factor", "x real time", 1.0),
)


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]], right_from: int | None = None) -> Table:
    """A table whose cells are shown as text (never read as markup, so ``[cm]`` stays)."""
    t = Table(title=escape(title))
    for i, c in enumerate(columns):
        t.add_column(escape(c), justify="right" if right_from is not None and i >= right_from else "left")
    for r in rows:
        t.add_row(*(escape(str(c)) for c in r))
    return t


def metrics_table(rows: list[dict[str, Any]], title: str) -> Table:
    """One row per flight: scenario, controller and its metrics (a formation's when the flight is one)."""
    cols = FORMATION_COLUMNS if rows and "shape_error_m" in rows[0] else FLIGHT_COLUMNS
    cells = []
    for r in rows:
        vals = []
        for key, _, scale in cols:
            v = r.get(key)
            vals.append("—" if v is None or v != v else f"{v * scale:.2f}")
        cells.append([r["scenario"], r["controller"], *vals])
    return table(title, ["scenario", "controller", *(label for _, label, _ in cols)], cells, right_from=2)


@contextmanager
def progress_bar(enabled: bool, extra: str = "{task.completed}/{task.total}"):
    """A transient progress bar with an ETA; yields the rich Progress (disabled: does nothing)."""
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn(extra),
        TimeRemainingColumn(),
        console=console,
        disable=not enabled,
        transient=True,
    ) as prog:
        yield prog
