"""Exp. 4 (3.6.5): RobOR+ holding its position in front of fans switched on and off, with turbulence."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.disturbance.wind import Gust
from rotorswarm.experiments import figures
from rotorswarm.experiments.flights import Conditions, Flight, run_flights
from rotorswarm.experiments.registry import Experiment, Row, register_experiment
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.sim.metrics import rmse
from rotorswarm.sim.results import write_json


def run(
    out: Path, quick: bool = False, jobs: int | None = None, progress=None, conditions: Conditions | None = None
) -> dict[str, Any]:
    cond = conditions or Conditions()
    n = 2 if quick else 6
    duration = 20.0 if quick else 30.0
    fans = (Gust(8.0, duration - 8.0, np.array([1.4, -1.4, 0.0]), ramp_s=0.3),)
    flights = [
        Flight(
            "robor+",
            "hover",
            k,
            seed=3000 + k,
            duration=duration,
            conditions=cond,
            gusts=fans,
            turbulence=(0.25, 0.25, 0.1),
        )
        for k in range(n)
    ]
    results = run_flights(flights, jobs, progress)
    rm = []
    for _f, _info, log in results:
        sel = log["t"] >= 3.0
        rm.append(100 * rmse(log["position"][sel, 0] - log["target_position"][sel, 0]))
    metrics = {
        "rmse_cm": {"robor+": rm},
        "mean_rmse_cm": {"robor+": float(np.mean(rm))},
        "fans": {"on_s": fans[0].t_on, "off_s": fans[0].t_off, "speed_m_s": float(np.linalg.norm(fans[0].velocity))},
        "thesis": dict(THESIS["gusts"]),
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics, out / "metrics.json")
    figures.gust_figures(results, rm, out)
    return metrics


def rows(m: dict[str, Any]) -> list[Row]:
    th = THESIS["gusts"]
    g = m["rmse_cm"]["robor+"]
    lo, hi = th["rmse_range_cm"]
    return [
        (
            "4 gusts",
            "RMSE RobOR+ (mean [min, max])",
            f"{np.mean(g):.2f} [{min(g):.2f}, {max(g):.2f}] cm",
            f"{th['rmse_cm']:.2f} [{lo:.2f}, {hi:.2f}] cm",
        )
    ]


EXPERIMENT = register_experiment(
    Experiment("gusts", "3.6.5", "Exp. 4: RobOR+ in gusts, position RMSE", run, rows, group="chapter3")
)
