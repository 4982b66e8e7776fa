"""Exp. 3 (3.6.4): the tilted eight at V = 1.25 m/s (Table 3.3, Fig. 3.11–3.12), and at 1.5 m/s, where the
path itself needs more than 35° of tilt."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.experiments import figures
from rotorswarm.experiments.flights import CONTROLLERS_CH3, Conditions, Flight, run_flights
from rotorswarm.experiments.registry import Experiment, Row, register_experiment
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.sim.metrics import rmse
from rotorswarm.sim.results import write_json
from rotorswarm.trajectory import Lemniscate


def eight_required_tilt_deg(speed: float) -> float:
    """Largest tilt the tilted eight needs at constant ``speed``, from its samples (thrust ∥ a + g e3)."""
    lem = Lemniscate(speed, 30.0)
    acc = np.array([lem(t).acceleration[0] for t in np.linspace(0.0, 10.0, 4001)])
    acc[:, 2] += 9.81
    return float(np.rad2deg(np.max(np.arccos(acc[:, 2] / np.linalg.norm(acc, axis=1)))))


def run(
    out: Path,
    quick: bool = False,
    jobs: int | None = None,
    progress=None,
    conditions: Conditions | None = None,
    speeds: tuple[float, ...] = (1.25, 1.5),
) -> dict[str, Any]:
    """Exp. 3 at the thesis's V = 1.25 m/s, and at 1.5 m/s, where the path itself needs more than 35° of tilt."""
    cond = conditions or Conditions()
    n = 2 if quick else 4
    duration = 14.0 if quick else 26.0
    trials = [round(k * (cond.n_trials - 1) / max(n - 1, 1)) for k in range(n)]
    start = tuple(Lemniscate(1.25, 1.0)(0.0).position[0])
    flights = [
        Flight(c, "eight", k, seed=2000 + k, duration=duration, conditions=cond, start=start, speed=v)
        for v in speeds
        for c in CONTROLLERS_CH3
        for k in trials
    ]
    results = run_flights(flights, jobs, progress)
    metrics: dict[str, Any] = {
        "trials": [k + 1 for k in trials],
        "thesis": dict(THESIS["eight"]),
    }
    for v in speeds:
        rm: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
        tilt: dict[str, list[float]] = {c: [] for c in CONTROLLERS_CH3}
        sub = [r for r in results if r[0].speed == v]
        for f, _info, log in sub:
            sel = log["t"] >= 3.0  # the path starts at 2 s; 1 s for the planner to pick it up
            rm[f.controller].append(100 * rmse(log["position"][sel, 0] - log["target_position"][sel, 0]))
            tilt[f.controller].append(float(np.rad2deg(log["tilt"][sel, 0].max())))
        block = {
            "rmse_cm": rm,
            "mean_rmse_cm": {c: float(np.mean(x)) for c, x in rm.items()},
            "max_tilt_deg": tilt,
            "path_required_max_tilt_deg": eight_required_tilt_deg(v),
        }
        if v == speeds[0]:
            metrics.update(block)
        else:
            metrics[f"speed_{v:g}"] = block
        out.mkdir(parents=True, exist_ok=True)
        figures.eight_figures(sub, rm, out, suffix="" if v == speeds[0] else f"_v{v:g}")
    write_json(metrics, out / "metrics.json")
    return metrics


def rows(e: dict[str, Any]) -> list[Row]:
    th = THESIS["eight"]
    out: list[Row] = [
        ("3 eight", f"RMSE {c}", f"{np.mean(e['rmse_cm'][c]):.2f} cm", f"{th['rmse_cm'][c]:.2f} cm")
        for c in CONTROLLERS_CH3
    ]
    out.append(
        (
            "3 eight",
            "max tilt flown (RobOR+) / needed by the path",
            f"{max(e['max_tilt_deg']['robor+']):.1f}° / {e['path_required_max_tilt_deg']:.1f}°",
            f"{th['max_tilt_deg']:.1f}°",
        )
    )
    for key, blk in e.items():
        if key.startswith("speed_"):
            v = key.split("_", 1)[1]
            for c in CONTROLLERS_CH3:
                out.append((f"3 eight, V = {v} m/s", f"RMSE {c}", f"{np.mean(blk['rmse_cm'][c]):.2f} cm", "—"))
            out.append(
                (
                    f"3 eight, V = {v} m/s",
                    "max tilt flown (RobOR+) / needed",
                    f"{max(blk['max_tilt_deg']['robor+']):.1f}° / {blk['path_required_max_tilt_deg']:.1f}°",
                    "—",
                )
            )
    return out


EXPERIMENT = register_experiment(
    Experiment("eight", "3.6.4", "Exp. 3: the tilted eight, RMSE and tilt per controller", run, rows, group="chapter3")
)
