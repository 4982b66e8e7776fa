"""Writing a run to a results folder: ``timeseries.csv``, ``metrics.json``, ``scenario.json``, plots."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.sim.runner import SimResult

_AXES = ("x", "y", "z")


def timeseries_columns(result: SimResult) -> tuple[list[str], np.ndarray]:
    """Flatten the log into named columns (vehicle index as a suffix when there are several)."""
    log = result.log
    t = log["t"]
    n = log["position"].shape[1]
    names, cols = ["t"], [t]
    for key, arr in log.items():
        if key == "t":
            continue
        for v in range(n):
            suffix = f"_{v}" if n > 1 else ""
            sub = arr[:, v]
            if sub.ndim > 2:
                sub = sub.reshape(len(t), -1)
            if sub.ndim == 1:
                names.append(f"{key}{suffix}")
                cols.append(sub)
            else:
                width = sub.shape[1]
                labels = _AXES if width == 3 and key not in ("euler",) else [str(i) for i in range(width)]
                if key == "euler":
                    labels = ["roll", "pitch", "yaw"]
                for j in range(width):
                    names.append(f"{key}_{labels[j]}{suffix}")
                    cols.append(sub[:, j])
    return names, np.column_stack(cols) if cols else np.zeros((0, 0))


def write_timeseries(result: SimResult, path: Path) -> None:
    names, data = timeseries_columns(result)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in data:
            w.writerow([f"{v:.9g}" for v in row])


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(obj: Any, path: Path) -> None:
    path.write_text(json.dumps(_jsonable(obj), indent=2, allow_nan=False) + "\n")


def write_results(
    result: SimResult,
    metrics: dict[str, Any],
    scenario_table: dict[str, Any],
    out: Path,
    plots: bool = True,
    title: str = "",
) -> dict[str, Path]:
    """Write everything about one run to ``out`` and return the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "timeseries": out / "timeseries.csv",
        "metrics": out / "metrics.json",
        "scenario": out / "scenario.json",
    }
    write_timeseries(result, paths["timeseries"])
    write_json({**metrics, "info": result.info}, paths["metrics"])
    write_json(scenario_table, paths["scenario"])
    if plots:
        from rotorswarm.sim.plots import plot_run

        paths.update(plot_run(result, out, title=title))
    return paths
