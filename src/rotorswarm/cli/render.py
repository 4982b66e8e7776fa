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

# (metric key, column label, scale, decimals) of a single vehicle's flight …
FLIGHT_COLUMNS = (
    ("rmse_m", "RMSE [cm]", 100.0, 2),
    ("waypoint_rmse_m", "waypoint RMSE [cm]", 100.0, 2),
    ("max_error_m", "max error [cm]", 100.0, 2),
    ("steady_tilt_deg", "steady tilt [deg]", 1.0, 1),
    ("max_tilt_deg", "max tilt [deg]", 1.0, 1),
    ("settled_max_tilt_deg", "settled max tilt [deg]", 1.0, 1),
    ("saturation_fraction", "saturated [%]", 100.0, 1),
    ("realtime_factor", "x real time", 1.0, 1),
)
# … and of a formation's.
FORMATION_COLUMNS = (
    ("time_s", "converged at [s]", 1.0, 1),
    ("shape_error_m", "shape error [cm]", 100.0, 1),
    ("balance_error", "balance [%]", 100.0, 1),
    ("min_separation_m", "min separation [m]", 1.0, 2),
    ("arrival_spread_s", "arrival spread [s]", 1.0, 1),
    ("realtime_factor", "x real time", 1.0, 1),
)
# … and of an obstacle flight's (sim/metrics.py obstacle_metrics; decimals None: a yes/no cell).
OBSTACLE_COLUMNS = (
    ("obstacle_reached", "reached", 1.0, None),
    ("obstacle_settled", "settled", 1.0, None),
    ("obstacle_time_to_goal_s", "time to goal [s]", 1.0, 1),
    ("obstacle_final_distance_m", "final distance [cm]", 100.0, 1),
    ("obstacle_overshoot_m", "overshoot [cm]", 100.0, 1),
    ("obstacle_path_length_m", "path [m]", 1.0, 2),
    ("obstacle_path_ratio", "× shortest", 1.0, 2),
    ("obstacle_min_tip_clearance_m", "tip clearance [cm]", 100.0, 1),
    ("max_tilt_deg", "max tilt [deg]", 1.0, 1),
    ("realtime_factor", "x real time", 1.0, 1),
)
LOST_COLUMN = "lost"
"""The flight table's last column: "—", or "LOST at T s" when the vehicle was lost (see sim/metrics.py)."""


def cell(value: Any) -> str:
    """A table cell: None and NaN as "—", floats to 4 significant digits, anything else as text."""
    if value is None or (isinstance(value, float) and value != value):
        return "—"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def number(value: Any, scale: float = 1.0, decimals: int = 2) -> str:
    """``value * scale`` with ``decimals`` decimals; "—" when missing or not a finite number."""
    if value is None or isinstance(value, bool) or not isinstance(value, int | float) or value != value:
        return "—"
    v = value * scale
    return f"{v:.{decimals}f}" if abs(v) != float("inf") else ("∞" if v > 0 else "−∞")


def yes_no(value: Any) -> str:
    """A yes/no cell; "—" when missing."""
    return "—" if value is None else ("yes" if value else "no")


def table(title: str, columns: Sequence[str], rows: Iterable[Sequence[Any]], right_from: int | None = None) -> Table:
    """A table whose cells are shown as text (never read as markup, so ``[cm]`` stays); one value per cell."""
    t = Table(title=escape(title))
    for i, c in enumerate(columns):
        t.add_column(escape(c), justify="right" if right_from is not None and i >= right_from else "left")
    for r in rows:
        t.add_row(*(escape(cell(c)) for c in r))
    return t


def lost_cell(row: dict[str, Any]) -> str:
    """The "lost" column of a flight: "—", "LOST" or "LOST at 3.2 s"."""
    if not row.get("lost"):
        return "—"
    at = row.get("lost_at_s")
    return "LOST" if at is None else f"LOST at {at:.1f} s"


def metrics_table(rows: list[dict[str, Any]], title: str) -> Table:
    """One row per flight: scenario, controller and its metrics (a formation's, or an obstacle flight's, when
    the flights are), each to its column's precision; a single vehicle's flight ends with the "lost" flag."""
    formation = bool(rows) and "shape_error_m" in rows[0]
    obstacle = bool(rows) and not formation and all("obstacle_reached" in r for r in rows)
    cols = FORMATION_COLUMNS if formation else OBSTACLE_COLUMNS if obstacle else FLIGHT_COLUMNS
    cells = []
    for r in rows:
        vals = [yes_no(r.get(key)) if dec is None else number(r.get(key), scale, dec) for key, _, scale, dec in cols]
        if not formation:
            vals.append(lost_cell(r))
        cells.append([r["scenario"], r["controller"], *vals])
    labels = [label for _, label, _, _ in cols] + ([] if formation else [LOST_COLUMN])
    t = table(title, ["scenario", "controller", *labels], cells, right_from=2)
    if not formation:
        t.columns[-1].no_wrap = True
    return t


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
