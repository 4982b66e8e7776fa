"""One formation metric: the simulation, the swarm's world and the draw-and-fly page report the same shape
and balance error for the same positions (:mod:`rotorswarm.formation.metrics`)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from rotorswarm.formation import metrics
from rotorswarm.formation.case import FormationCase
from rotorswarm.formation.shapes import Circle
from rotorswarm.formation.specs import shape_from_spec
from rotorswarm.sim.formation import formation_metrics
from rotorswarm.swarm.config import Geofence, SwarmConfig
from rotorswarm.swarm.world import swarm_metrics
from rotorswarm.web.live import LiveFormation

T = np.round(np.arange(0.0, 3.0 + 1e-9, 0.1), 6)  # a 3-s log at 10 Hz
CIRCLE = {"type": "circle", "center": [0.5, -0.2], "radius": 1.2}
TRIANGLE = {"type": "polygon", "vertices": [[0.0, 1.5], [1.3, -0.75], [-1.3, -0.75]]}
SPHERE = {"type": "sphere", "center": [0.0, 0.5, 2.0], "radius": 1.0}
GLIDING = {**CIRCLE, "motion": {"velocity": [0.2, 0.1, 0.0]}}
VELOCITY = np.array([0.2, 0.1, 0.0])


class Page(LiveFormation):
    """The page's side of a live formation without a backend: shapes accepted, snapshots taken."""

    kind = "test"

    def __init__(self) -> None:
        super().__init__(Geofence(), 0.6, 50)

    def running(self) -> bool:
        return False


def _on_curve(spec: dict, altitude: float, arcs: list[float], rng: np.random.Generator) -> np.ndarray:
    """Agents near a 2D shape at arc lengths ``arcs`` (in cycle order), off it by a few cm (z included)."""
    shape = shape_from_spec(spec, altitude=altitude)[0]
    base = shape.shape if hasattr(shape, "shape") else shape
    x = base.point_at(np.asarray(arcs) * base.length)
    if base is not shape:  # a moving shape's local curve, placed where the shape is at t = 0
        x = shape.at(0.0)._to_world(x, 0.0)
    return x + rng.normal(0.0, 0.03, x.shape)


def _on_sphere(rng: np.random.Generator) -> np.ndarray:
    u = rng.normal(size=(6, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.array(SPHERE["center"]) + (1.0 + rng.normal(0.0, 0.03, (6, 1))) * u


def _log(x0: np.ndarray, velocity: np.ndarray | None = None) -> dict[str, np.ndarray]:
    v = np.zeros(3) if velocity is None else velocity
    return {"t": T.copy(), "position": x0[None] + T[:, None, None] * v}


def _reports(spec: dict, altitude: float | None, log: dict[str, np.ndarray]) -> tuple[dict, dict, Page]:
    """What the simulation and the world report over ``log``, and the page after snapshots of it."""
    shape = shape_from_spec(spec, altitude=altitude)[0]
    P = log["position"]
    sim = formation_metrics(FormationCase("same", shape, P[0], altitude=altitude), SimpleNamespace(log=log))
    cfg = SwarmConfig(n=P.shape[1], shape=spec, altitude=altitude, start=P[0].tolist(), duration=float(T[-1]))
    world = swarm_metrics(cfg, log, np.ones(P.shape[1], bool), spec, altitude)
    page = Page()
    page._accept(spec, shape_from_spec(spec, altitude=altitude)[0], altitude)
    for k in (0, len(T) // 2, len(T) - 1):
        page._snap(float(T[k]), P[k], ["flying"] * P.shape[1])
    return sim, world, page


CASES = {
    "circle": (CIRCLE, 1.0, lambda rng: _log(_on_curve(CIRCLE, 1.0, [0.0, 0.15, 0.3, 0.5, 0.7, 0.85], rng))),
    "triangle": (TRIANGLE, 1.5, lambda rng: _log(_on_curve(TRIANGLE, 1.5, [0.05, 0.2, 0.45, 0.6, 0.8], rng))),
    "gliding circle": (
        GLIDING,
        1.2,
        lambda rng: _log(_on_curve(GLIDING, 1.2, [0.0, 0.2, 0.35, 0.6, 0.8], rng), VELOCITY),
    ),
    "sphere": (SPHERE, None, lambda rng: _log(_on_sphere(rng))),
}


@pytest.mark.parametrize("name", list(CASES))
def test_the_simulation_the_world_and_the_page_report_the_same_errors(name):
    spec, altitude, make = CASES[name]
    log = make(np.random.default_rng(7))
    sim, world, page = _reports(spec, altitude, log)
    snap = page.snapshot
    assert snap is not None and snap.t == T[-1]
    assert sim["shape_error_m"] > 0.01 and sim["balance_error_peak"] > 0.05  # a formation not yet converged
    # The shape error: the same positions, the same number (the vertical error of a 2D shape counted once).
    assert world["shape_error_m"] == pytest.approx(sim["shape_error_m"], rel=1e-9)
    assert snap.shape_error == pytest.approx(sim["shape_error_m"], rel=1e-9)
    # The balance error: the page's instant figure is the simulation's instantaneous one; on a log that
    # keeps the formation as it is, the 1-s trailing mean is the same number.
    assert snap.balance_error == pytest.approx(sim["balance_error_peak"], rel=1e-9)
    assert sim["balance_error"] == pytest.approx(sim["balance_error_peak"], rel=1e-9)
    assert world.get("balance_error") == pytest.approx(sim["balance_error"], rel=1e-9)
    assert snap.min_separation == pytest.approx(sim["min_separation_m"]) == pytest.approx(world["min_separation_m"])


def test_balance_follows_the_agents_physical_order_everywhere():
    """Agents 0 and 1 swap places after the first sample (a ring re-taken by the order repair): the
    simulation, the world and the page all judge the balance along the order the agents end in, not along
    the order they started in (which would report a collapse that is not there)."""
    c = Circle((0.0, 0.0, 1.0), 1.0)
    spec = {"type": "circle", "center": [0.0, 0.0], "radius": 1.0}
    a = np.array([0.0, 1.0, 2.0, 3.2, 4.4])
    x0 = np.column_stack([np.cos(a), np.sin(a), np.ones(5)])
    x1 = x0[[1, 0, 2, 3, 4]]
    log = {"t": T.copy(), "position": np.array([x0] + [x1] * (len(T) - 1))}
    sim, world, page = _reports(spec, 1.0, log)
    physical = metrics.balance(c, 0.0, x1)
    assert page.snapshot.balance_error == pytest.approx(physical) == pytest.approx(sim["balance_error_peak"])
    assert world["balance_error"] == pytest.approx(sim["balance_error"])  # the same trailing mean
    assert world["balance_error_peak"] == pytest.approx(physical)
    stale = metrics.balance(c, 0.0, x1, metrics.cycle_of(c, 0.0, x0))
    assert not math.isclose(stale, physical, rel_tol=1e-3)  # the starting order would differ


def test_errors_vanish_at_the_balanced_circle_and_grow_when_disturbed():
    c = Circle((0.0, 0.0, 1.0), 1.0)
    a = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    x = np.column_stack([np.cos(a), np.sin(a), np.ones(6)])
    e, b = metrics.formation_errors(c, 0.0, x, 1.0)
    assert e < 1e-9 and b < 1e-9
    x[0, 2] += 0.1
    x[1, :2] *= 1.1
    e, b = metrics.formation_errors(c, 0.0, x, 1.0)
    assert np.isclose(e, 0.1) and b < 1e-9
    x[2, :2] = [math.cos(1.2), math.sin(1.2)]  # bunched towards agent 1
    assert metrics.formation_errors(c, 0.0, x, 1.0)[1] > 0.2
