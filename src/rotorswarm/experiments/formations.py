"""5.4: the thesis's formation cases (THESIS-NOTES) flown with the full vehicle simulation: N vehicles with
their mismatch, wind, motion capture, IMU and estimator, each running the per-UAV stack of 5.3."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.experiments import figures
from rotorswarm.experiments.registry import Experiment, Row, register_experiment
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.formation.case import FormationCase
from rotorswarm.formation.shapes import Circle, MovingShape, Sphere, polygon
from rotorswarm.mpc.obstacles import Cylinder, ObstacleMap
from rotorswarm.sim.formation import build_formation, formation_metrics
from rotorswarm.sim.results import write_json


def _gate_center(t: float) -> np.ndarray:
    """The shrinking circle's centre: from x = −3 to x = 3 at 0.25 m/s after 4 s."""
    return np.array([float(np.clip(-3.0 + 0.25 * (t - 4.0), -3.0, 3.0)), 0.0, 1.0])


def _gate_radius(t: float) -> float:
    """1.3 m, shrinking to 0.5 m before the gap between the posts (x = 0), growing to 1.2 m after it."""
    x = float(_gate_center(t)[0])
    if x < -1.6:
        return 1.3
    if x < -0.8:
        return 1.3 - 0.8 * (x + 1.6) / 0.8
    if x < 0.8:
        return 0.5
    if x < 1.6:
        return 0.5 + 0.7 * (x - 0.8) / 0.8
    return 1.2


def thesis_cases() -> dict[str, FormationCase]:
    """The formation cases of THESIS-NOTES (5.4) that do not need obstacles."""
    tri = np.array([[0, 1.2, 1.0], [3 * np.sqrt(3) / 5, -0.6, 1.0], [-3 * np.sqrt(3) / 5, -0.6, 1.0]])
    line3 = np.array([[-1.5, -2.0, 1.0], [0.0, -2.0, 1.0], [1.5, -2.0, 1.0]])
    line5 = np.array([[x, -2.0, 1.0] for x in np.linspace(-2, 2, 5)])
    square_start = np.array([[-1.5, -0.6, 1.0], [-1.5, 1, 1], [1.5, 0.6, 1], [1.5, -1, 1]])
    circle5 = np.array([[x, 1.5, 1.0] for x in np.linspace(-2, 2, 5)])
    circle6 = np.array([[sx * 1.5, y, 1.0] for sx in (-1, 1) for y in (-1, 0, 1)])
    circle3 = np.array([[-1.0, -1.5, 1.0], [0.0, -1.5, 1.0], [1.0, -1.5, 1.0]])
    sphere_start = np.array([[-1.5, 0.0, 1.0], [-0.5, 0.2, 1.2], [0.5, 0.0, 1.0], [1.5, 0.3, 1.3], [0.0, -0.5, 1.1]])
    sphere = MovingShape(
        Sphere(np.zeros(3), 1.0),
        center=lambda t: np.array([0.0, 1.0, 2.0]) if t < 20 else np.array([0.0, -0.2, 1.6]),
        scale=lambda t: 1.0 if t < 10 else (1.3 if t < 20 else 1.0),
    )
    posts = ObstacleMap(cylinders=(Cylinder((0.0, 1.0), 0.1, 2.5), Cylinder((0.0, -1.0), 0.1, 2.5)))
    gate = MovingShape(Circle((0.0, 0.0, 0.0), 1.0), center=_gate_center, scale=_gate_radius)
    gate_start = np.array([[-3.0 + 1.3 * np.cos(a), 1.3 * np.sin(a), 1.0] for a in (0.3, 2.4, 4.5)])
    return {
        "gateposts-3": FormationCase("gateposts-3", gate, gate_start, duration=50.0, extra={"obstacles": posts}),
        "triangle-3": FormationCase("triangle-3", polygon(tri), line3),
        "triangle-5": FormationCase("triangle-5", polygon(tri), line5),
        "square-4": FormationCase(
            "square-4", polygon(np.array([[1, 1, 1.0], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]])), square_start
        ),
        "circle-3": FormationCase("circle-3", Circle((0.0, 0.0, 1.0), 1.0), circle3),
        "circle-5": FormationCase("circle-5", Circle((0.0, 0.0, 1.0), 1.2), circle5),
        "circle-6": FormationCase("circle-6", Circle((0.0, 0.0, 1.0), 1.2), circle6),
        # The thesis's spacing (5.4) by name: the reproduction keeps the thesis's numbers (the default is "best").
        "sphere-5": FormationCase(
            "sphere-5", sphere, sphere_start, duration=50.0, altitude=None, extra={"spacing": "thesis"}
        ),
    }


def run(out: Path, quick: bool = False, jobs: int | None = None, progress=None) -> dict[str, Any]:
    """``rotorswarm reproduce formations``: the cases of 5.4 with the vehicle simulation (see thesis_cases)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cases = thesis_cases()
    metrics: dict[str, Any] = {"cases": {}}
    runs = []
    for i, (name, case) in enumerate(cases.items()):
        if quick:
            case.duration = min(case.duration, 12.0)
        res = build_formation(case).run(case.duration)
        metrics["cases"][name] = formation_metrics(case, res)
        runs.append((case, res))
        if progress:
            progress(i + 1, len(cases))
    write_json(metrics, out / "metrics.json")
    figures.formation_figures(runs, out)
    return metrics


def rows(m: dict[str, Any]) -> list[Row]:
    """One row per quantity of each case, one value per cell, each with its unit."""

    def num(v, fmt: str, unit: str, scale: float = 1.0) -> str:
        return "—" if v is None else f"{scale * v:{fmt}} {unit}"

    out: list[Row] = []
    for k, v in m["cases"].items():
        exp = f"5.4 {k}"
        out += [
            (exp, "converged", "yes" if v["converged"] else "no", THESIS["formations"]["outcome"]),
            (exp, "converged at", num(v["time_s"], ".1f", "s"), "—"),
            (exp, "shape error", num(v["shape_error_m"], ".1f", "cm", 100.0), "—"),
            (exp, "balance error", num(v["balance_error"], ".1f", "%", 100.0), "—"),
            (exp, "min separation", num(v["min_separation_m"], ".2f", "m"), "—"),
            (exp, "arrival spread", num(v["arrival_spread_s"], ".1f", "s"), "—"),
        ]
    return out


EXPERIMENT = register_experiment(
    Experiment("formations", "5.4", "5.4: the thesis's formation cases with the full vehicle simulation", run, rows)
)
