"""Multi-UAV formation flights in one simulation (thesis 5.4): N vehicles, the per-UAV stack of
:mod:`rotorswarm.formation.stack`, sensing and disturbances, and the metrics of [formation].
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from rotorswarm.control.obstacles import Cylinder, ObstacleMap
from rotorswarm.disturbance.wind import ConstantWind, WindField
from rotorswarm.formation import metrics
from rotorswarm.formation.case import FormationCase, onboard_model
from rotorswarm.formation.metrics import BALANCE_TOLERANCE, SHAPE_TOLERANCE_M
from rotorswarm.formation.shapes import Circle, MovingShape, Sphere, polygon
from rotorswarm.formation.stack import FormationController
from rotorswarm.sensing.attitude import ComplementaryFilter
from rotorswarm.sensing.estimator import Estimator
from rotorswarm.sensing.imu import IMU
from rotorswarm.sensing.mocap import MotionCapture, VelocityFilter
from rotorswarm.sim.runner import Disturbances, SimResult, Simulation
from rotorswarm.trajectory import Hover
from rotorswarm.vehicle.airframe import load_airframe
from rotorswarm.vehicle.allocation import Allocator
from rotorswarm.vehicle.dynamics import Multirotors, PlantParameters, make_state


def build_formation(case: FormationCase) -> Simulation:
    plant, ctrl, alloc, est, dist = formation_parts(case)
    return Simulation(plant, ctrl, alloc, Hover(np.zeros(3)), est, dist)


def formation_parts(
    case: FormationCase,
) -> tuple[Multirotors, FormationController, Allocator, Estimator | None, Disturbances]:
    """The plant (with its mismatch), the formation stack, the nominal allocator, sensing and wind of a
    case; the swarm runtime's world builds the same vehicles from the same seed."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the thesis's hexarotor inertia (see docs/model.md)
        af = load_airframe(case.airframe)
    n = len(case.start)
    rng = np.random.default_rng(case.seed)
    params = PlantParameters.from_airframes(
        af, n, com_offset=rng.normal(0, 0.003, (n, 3)) * [1, 1, 0], thrust_tilt=np.deg2rad(rng.normal(0, 1.0, (n, 2)))
    )
    plant = Multirotors(params, make_state(n, af.n_rotors, position=case.start, rotor_speed=af.hover_speed()))
    model, alloc = onboard_model(case, af)
    ctrl = FormationController(model, n, case.rate_hz, shape=case.shape, altitude=case.altitude, **case.extra)
    est = None
    if case.realistic:
        est = Estimator(
            MotionCapture(n, 100.0, 0.008, 0.0005, np.deg2rad(0.1), rng),
            IMU(n, 120.0, rng=rng),
            VelocityFilter(n, 12.0),
            ComplementaryFilter(n, 5.0, 0.5),
        )
    dist = Disturbances(wind=WindField(ConstantWind(np.array([0.3, 0.0, -0.3])), n=n))
    return plant, ctrl, alloc, est, dist


def formation_metrics(
    case: FormationCase, res: SimResult, shape_tol: float = SHAPE_TOLERANCE_M, balance_tol: float = BALANCE_TOLERANCE
) -> dict[str, Any]:
    """The formation metrics of a flown case (:func:`rotorswarm.formation.metrics.formation_metrics`)."""
    log = res.log
    return metrics.formation_metrics(
        log["t"],
        log["position"],
        case.shape,
        case.altitude,
        obstacles=case.extra.get("obstacles"),
        shape_tol=shape_tol,
        balance_tol=balance_tol,
    )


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
        "sphere-5": FormationCase("sphere-5", sphere, sphere_start, duration=50.0, altitude=None),
    }


def exp_formations(out, quick: bool = False, jobs: int | None = None, progress=None) -> dict[str, Any]:
    """``rotorswarm reproduce formations``: the cases of 5.4 with the vehicle simulation (see thesis_cases)."""
    from pathlib import Path

    from rotorswarm.sim import figures
    from rotorswarm.sim.results import write_json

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
