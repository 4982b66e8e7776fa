"""Table 4.1 (4.7): nominal, tube and robust MPC on the square, nominal mass 1.4 kg for the 1.605 kg vehicle."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.experiments import figures
from rotorswarm.experiments.flights import CONDITIONS_CH4, Conditions, Flight, build, run_flights, waypoint_rmse_of
from rotorswarm.experiments.registry import Experiment, Row, register_experiment
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.sim.metrics import waypoint_windows
from rotorswarm.sim.results import write_json

MPC_CONTROLLERS = ("robust-mpc", "tube-mpc", "mpc")
SQUARE_KEYS = {"mpc": "nominal", "tube-mpc": "tube", "robust-mpc": "robust"}


def run(
    out: Path, quick: bool = False, jobs: int | None = None, progress=None, conditions: Conditions | None = None
) -> dict[str, Any]:
    """Table 4.1: nominal, tube and robust MPC on the square, nominal mass 1.4 kg (plant 1.605 kg)."""
    cond = conditions or CONDITIONS_CH4
    n = 1 if quick else 3
    flights = [
        Flight(c, "square", k, seed=5000 + k, duration=25.0, conditions=cond, start=(-1.0, -1.0, 1.0))
        for c in MPC_CONTROLLERS
        for k in range(n)
    ]
    results = run_flights(flights, jobs, progress)
    rm: dict[str, list[float]] = {c: [] for c in MPC_CONTROLLERS}
    zoff: dict[str, list[float]] = {c: [] for c in MPC_CONTROLLERS}
    for f, info, log in results:
        rm[f.controller].append(100 * waypoint_rmse_of(info, log))
        masks = waypoint_windows(log["t"], info["switch_times"][1:], delay=1.0)
        sel = np.any(masks, axis=0)
        zoff[f.controller].append(100 * float(np.mean(log["position"][sel, 0, 2] - log["target_position"][sel, 0, 2])))
    tube = build(flights[[f.controller for f in flights].index("tube-mpc")]).controller.tightening()
    metrics = {
        "rmse_cm": {SQUARE_KEYS[c]: float(np.mean(v)) for c, v in rm.items()},
        "rmse_cm_per_trial": {SQUARE_KEYS[c]: v for c, v in rm.items()},
        "mean_vertical_offset_cm": {SQUARE_KEYS[c]: float(np.mean(v)) for c, v in zoff.items()},
        "controllers": SQUARE_KEYS,
        "tube_tightening": tube,
        "thesis": {"square_rmse_cm": THESIS["mpc-square"]["square_rmse_cm"]},
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics, out / "metrics.json")
    figures.square_figure(results, out)
    return metrics


def rows(q: dict[str, Any]) -> list[Row]:
    th = THESIS["mpc-square"]
    out: list[Row] = [
        ("Table 4.1 square", f"RMSE {c} MPC", f"{q['rmse_cm'][c]:.2f} cm", f"{th['square_rmse_cm'][c]:.2f} cm")
        for c in ("nominal", "tube", "robust")
    ]
    out += [
        (
            "Table 4.1 square",
            f"mean vertical offset, {c} MPC",
            f"{q['mean_vertical_offset_cm'][c]:.1f} cm",
            th["vertical_offset"],
        )
        for c in ("nominal", "robust")
    ]
    return out


EXPERIMENT = register_experiment(
    Experiment("mpc-square", "4.7.1", "Table 4.1: nominal, tube and robust MPC on the square", run, rows)
)
