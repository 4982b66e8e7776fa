"""Exp. 2 (3.6.3): waypoints 2.5 m apart every 5 s, through the jerk planner, 13 trials per controller
across a draining battery (Fig. 3.8–3.10, Table 3.2)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.experiments import figures
from rotorswarm.experiments.flights import CONTROLLERS_CH3, Conditions, Flight, run_flights, waypoint_rmse_of
from rotorswarm.experiments.registry import Experiment, Row, register_experiment
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.sim.results import write_json


def run(
    out: Path, quick: bool = False, jobs: int | None = None, progress=None, conditions: Conditions | None = None
) -> dict[str, Any]:
    cond = conditions or Conditions()
    trials = [0, 4, 8, 12] if quick else list(range(cond.n_trials))
    flights = [
        Flight(c, "waypoint", k, seed=1000 + k, duration=24.0, conditions=cond, start=(-0.65, -1.0, 1.0))
        for c in CONTROLLERS_CH3
        for k in trials
    ]
    results = run_flights(flights, jobs, progress)
    rm: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
    track: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
    floor: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
    planner: dict[str, float] = {}
    for f, info, log in results:
        rm[f.controller].append(100 * waypoint_rmse_of(info, log))
        track[f.controller].append(100 * waypoint_rmse_of(info, log, against="ref_position"))
        floor[f.controller].append(100 * waypoint_rmse_of(info, log, of="ref_position"))
        planner = {
            k: max(planner.get(k, 0.0), float(info[f"planner_{k}"]))
            for k in ("max_planned_acc_xy", "max_planned_speed", "failed_solves", "solve_us_p50")
        }
    slopes = {c: float(np.polyfit(trials, rm[c], 1)[0]) for c in CONTROLLERS_CH3}
    metrics = {
        "rmse_cm": rm,
        "mean_rmse_cm": {c: float(np.mean(v)) for c, v in rm.items()},
        "rmse_slope_cm_per_trial": slopes,
        "tracking_rmse_cm": {c: float(np.mean(v)) for c, v in track.items()},
        "planner_floor_rmse_cm": {c: float(np.mean(v)) for c, v in floor.items()},
        "trials": [k + 1 for k in trials],
        "motor_efficiency": [cond.battery(k).efficiency() for k in trials],
        "planner": planner,
        "thesis": {
            k: THESIS["waypoint"][k] for k in ("rmse_cm", "rmse_range_cm", "planner_max_acc_xy", "planner_max_speed")
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json(metrics, out / "metrics.json")
    figures.waypoint_figures(results, rm, metrics["trials"], out)
    return metrics


def rows(w: dict[str, Any]) -> list[Row]:
    th = THESIS["waypoint"]
    out: list[Row] = []
    for c in CONTROLLERS_CH3:
        lo, hi = th["rmse_range_cm"][c]
        v = w["rmse_cm"][c]
        out.append(
            (
                "2 waypoints",
                f"RMSE {c} (mean [min, max])",
                f"{np.mean(v):.2f} [{min(v):.2f}, {max(v):.2f}] cm",
                f"{th['rmse_cm'][c]:.2f} [{lo:.2f}, {hi:.2f}] cm",
            )
        )
    for c in CONTROLLERS_CH3:
        out.append(
            (
                "2 waypoints",
                f"RMSE slope over trials, {c}",
                f"{w['rmse_slope_cm_per_trial'][c]:+.3f} cm/trial",
                th["rmse_trend"],
            )
        )
    floor = np.mean(list(w["planner_floor_rmse_cm"].values()))
    out.append(("2 waypoints", "the plan's own RMSE in the same windows (shared floor)", f"{floor:.2f} cm", "—"))
    for c in CONTROLLERS_CH3:
        out.append(("2 waypoints", f"tracking RMSE against the plan, {c}", f"{w['tracking_rmse_cm'][c]:.2f} cm", "—"))
    p = w["planner"]
    out.append(
        (
            "2 waypoints",
            "planned max horizontal acceleration / speed",
            f"{p['max_planned_acc_xy']:.1f} m/s² / {p['max_planned_speed']:.2f} m/s",
            f"{th['planner_max_acc_xy']:.2f} m/s² / ≈{th['planner_max_speed']:g} m/s",
        )
    )
    return out


EXPERIMENT = register_experiment(
    Experiment(
        "waypoint", "3.6.3", "Exp. 2: waypoints, RMSE per controller over a battery", run, rows, group="chapter3"
    )
)
