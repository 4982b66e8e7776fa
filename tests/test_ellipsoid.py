"""Ellipsoids (beyond the thesis): the closest-point retraction, the chordal law's gradient, the Riesz spread
against a max–min-distance reference this test computes itself, a full vehicle simulation and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import minimize

from rotorswarm.errors import ConfigError
from rotorswarm.formation.balancing import agent_velocity, swarm_velocity
from rotorswarm.formation.case import FormationCase, grid_start
from rotorswarm.formation.shapes import Ellipsoid, MovingShape, Sphere
from rotorswarm.formation.specs import moved_spec, shape_from_spec
from rotorswarm.formation.spread import TAMMES_SPACING_S, agent_push, riesz_balance_error, swarm_push

AXES = np.array([1.5, 1.0, 0.7])
TILT = shape_from_spec(
    {"type": "ellipsoid", "center": [0.5, -0.2, 2.0], "semi_axes": AXES.tolist(), "rotation_deg": [20, -30, 50]}
)[0]


def _on_surface(e: Ellipsoid, r: np.ndarray) -> np.ndarray:
    y = (r - e.center) @ e.rotation
    return np.sum((y / e.semi_axes) ** 2, axis=1) - 1.0


def test_retraction_is_the_closest_point():
    rng = np.random.default_rng(3)
    x = np.vstack([TILT.center + 2.0 * rng.normal(size=(500, 3)), TILT.center + 0.05 * rng.normal(size=(50, 3))])
    r = TILT.retract(x)
    assert np.abs(_on_surface(TILT, r)).max() < 1e-10
    # The closest point's offset is along the normal (first-order optimality) …
    n = TILT.normal(r)
    assert np.abs(np.cross(x - r, n)).max() < 1e-9
    # … and no point of a dense parametrised sample is closer (global optimality).
    th, ph = np.meshgrid(np.linspace(0, np.pi, 300), np.linspace(0, 2 * np.pi, 600))
    unit = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=-1).reshape(-1, 3)
    dense = TILT.center + (unit * TILT.semi_axes) @ TILT.rotation.T
    ours = np.linalg.norm(x[::10] - r[::10], axis=1)
    brute = np.array([np.linalg.norm(dense - p, axis=1).min() for p in x[::10]])
    assert (ours <= brute + 1e-12).all()
    # Points of the surface stay where they are; the centre goes to an end of the shortest axis.
    assert np.allclose(TILT.retract(r), r, atol=1e-12)
    assert np.linalg.norm(TILT.retract(TILT.center[None])[0] - TILT.center) == pytest.approx(AXES.min())


def test_law_direction_is_the_tangential_gradient_of_log_chord():
    rng = np.random.default_rng(0)
    ri = TILT.retract(TILT.center + rng.normal(size=(1, 3)))
    rj = TILT.retract(TILT.center + rng.normal(size=(1, 3)))
    d, V = TILT.geodesic(ri, rj)
    assert d[0] == pytest.approx(np.linalg.norm(rj - ri))
    grad = np.zeros(3)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        grad[k] = (np.log(np.linalg.norm(ri[0] + e - rj[0])) - np.log(np.linalg.norm(ri[0] - e - rj[0]))) / (2 * h)
    n = TILT.normal(ri)[0]
    tangential = grad - (grad @ n) * n
    assert np.allclose(V[0] / d[0], tangential, atol=1e-7)  # (5.4)'s V_ij/d_ij climbs ln d_ij
    assert abs(V[0] @ n) < 1e-12


def test_riesz_on_a_round_ellipsoid_is_the_spheres():
    rng = np.random.default_rng(1)
    sphere, round_ = Sphere(np.array([0.0, 0.0, 2.0]), 1.3), Ellipsoid(np.array([0.0, 0.0, 2.0]), np.full(3, 1.3))
    r = sphere.retract(sphere.center + rng.normal(size=(7, 3)))
    assert np.allclose(swarm_push(round_, r, 80.0), swarm_push(sphere, r, 80.0), atol=1e-12)
    # An agent's own term from its own and the others' positions is its row of the swarm's.
    full = swarm_push(TILT, TILT.retract(r), 80.0)
    rr = TILT.retract(r)
    assert np.allclose(agent_push(TILT, rr[2], np.delete(rr, 2, axis=0), 80.0), full[2], atol=1e-12)


def _flow(shape, n: int, seed: int, spacing: str, steps: int = 3000) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = shape.retract(shape.center + rng.normal(size=(n, 3))) * rng.uniform(0.9, 1.1, (n, 1))
    for _ in range(steps):
        x = x + 0.02 * swarm_velocity(shape, x, None, spacing=spacing, spacing_s=TAMMES_SPACING_S, spread_rate=None)
    return x


def _min_dist(x: np.ndarray) -> float:
    iu = np.triu_indices(len(x), 1)
    return float(np.linalg.norm(x[iu[0]] - x[iu[1]], axis=1).min())


def _maxmin_reference(shape: Ellipsoid, n: int, starts: int = 12) -> float:
    """The largest smallest distance of n points on the ellipsoid, by SLSQP from many random starts
    (maximise t subject to |p_i − p_j| ≥ t, the points parametrised by angles): an independent reference."""
    rng = np.random.default_rng(42)
    iu = np.triu_indices(n, 1)

    def points(z):
        th, ph = z[:n], z[n : 2 * n]
        unit = np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])
        return (unit * shape.semi_axes) @ shape.rotation.T

    best = 0.0
    for _ in range(starts):
        z0 = np.concatenate([np.arccos(rng.uniform(-1, 1, n)), rng.uniform(0, 2 * np.pi, n), [0.1]])
        cons = {"type": "ineq", "fun": lambda z: np.linalg.norm(points(z)[iu[0]] - points(z)[iu[1]], axis=1) - z[-1]}
        res = minimize(lambda z: -z[-1], z0, constraints=[cons], method="SLSQP", options={"maxiter": 500})
        if res.success:
            best = max(best, _min_dist(points(res.x)))
    return best


@pytest.mark.parametrize("n", [4, 8])
def test_riesz_reaches_the_best_spread_on_an_ellipsoid(n):
    ref = _maxmin_reference(TILT, n)
    got = [_min_dist(_flow(TILT, n, seed, "riesz")) for seed in range(5)]
    assert min(got) >= 0.98 * ref, f"N={n}: riesz {np.round(got, 4).tolist()} vs max–min {ref:.4f} m"
    assert np.abs(_on_surface(TILT, TILT.retract(_flow(TILT, n, 0, "riesz")))).max() < 1e-9


def test_agent_law_on_an_ellipsoid_is_the_swarms_row():
    rng = np.random.default_rng(5)
    x = TILT.retract(TILT.center + rng.normal(size=(5, 3))) + 0.05 * rng.normal(size=(5, 3))
    for spacing in ("thesis", "riesz"):
        full = swarm_velocity(TILT, x, None, spacing=spacing)
        mine = agent_velocity(TILT, x[1], np.delete(x, 1, axis=0), spacing=spacing)
        assert np.allclose(mine, full[1], atol=1e-12), spacing


def test_a_moving_ellipsoid_carries_its_spread():
    spec = {"type": "ellipsoid", "center": [0, 0, 2], "semi_axes": [1.5, 1.0, 0.7], "motion": {"velocity": [0.2, 0, 0]}}
    shape = shape_from_spec(spec)[0]
    assert isinstance(shape, MovingShape)
    x = _flow(TILT, 6, 0, "riesz", steps=200) - TILT.center + np.array([0, 0, 2.0])
    v = swarm_velocity(shape.at(1.0), x, None, spacing="riesz")
    assert np.isfinite(v).all()
    assert moved_spec(spec, [1, 1, 3], 2.0)["semi_axes"] == [3.0, 2.0, 1.4]


def test_vehicles_spread_over_an_ellipsoid():
    """The full vehicle simulation (ideal sensing): 6 hexarotors from a ground grid onto an ellipsoid."""
    from rotorswarm.sim.formation import build_formation, formation_metrics

    shape = Ellipsoid(np.array([0.0, 0.0, 2.2]), np.array([1.6, 1.2, 0.9]))
    case = FormationCase(
        "ellipsoid-6",
        shape,
        grid_start(6, 1.0, seed=2),
        duration=60.0,  # converged at 53 s (at 36 s before the Riesz term's rate bound, SPREAD_MAX_RATE)
        altitude=None,
        realistic=False,  # every spacing setting at its default: "best", s = 10 (s = 80 is too stiff, spread.py)
    )
    res = build_formation(case).run(case.duration)
    m = formation_metrics(case, res)
    P = res.log["position"][-1]
    ref = _maxmin_reference(shape, 6)
    assert m["converged"] and m["shape_error_m"] < 0.05, m  # balance judged by the Riesz potential
    assert _min_dist(P) > 0.93 * ref, f"min distance {_min_dist(P):.3f} m vs max–min {ref:.3f} m"
    assert m["min_separation_m"] > 0.5, m


@pytest.mark.parametrize(
    "spec, field",
    [
        ({"type": "ellipsoid", "center": [0, 0, 2], "semi_axes": [1, 0, 1]}, "shape.semi_axes"),
        ({"type": "ellipsoid", "center": [0, 0, 2], "semi_axes": [1, 1]}, "shape.semi_axes"),
        ({"type": "ellipsoid", "center": [0, 0, 2], "semi_axes": [1, float("nan"), 1]}, "shape.semi_axes"),
        ({"type": "ellipsoid", "center": [0, 0], "semi_axes": [1, 1, 1]}, "shape.center"),
        (
            {"type": "ellipsoid", "center": [0, 0, 2], "semi_axes": [1, 1, 1], "rotation_deg": [0, 1]},
            "shape.rotation_deg",
        ),
    ],
)
def test_bad_ellipsoid_refused(spec, field):
    with pytest.raises(ConfigError) as err:
        shape_from_spec(spec)
    assert err.value.field == field


def test_too_many_agents_for_an_ellipsoid_refused_before_flight():
    from rotorswarm.sim.formation import build_formation

    small = Ellipsoid(np.array([0.0, 0.0, 2.0]), np.array([0.6, 0.5, 0.4]))
    cap = small.capacity(0.6)
    assert 1 <= cap < 20
    # The estimate is the sphere's cap bound on the sphere of the same area (exact for a sphere).
    assert Ellipsoid(np.zeros(3), np.full(3, 2.0)).capacity(0.6) == Sphere(np.zeros(3), 2.0).capacity(0.6)
    assert small.area() == pytest.approx(
        4 * math.pi * ((0.6**1.6 * 0.5**1.6 + 0.6**1.6 * 0.4**1.6 + 0.5**1.6 * 0.4**1.6) / 3) ** (1 / 1.6), rel=0.011
    )  # Knud Thomsen's formula, within its 1.1 %
    case = FormationCase("crowd", small, grid_start(cap + 1, 1.0), altitude=None, realistic=False)
    with pytest.raises(ConfigError) as err:
        build_formation(case)
    assert err.value.field == "formation.n"


def test_riesz_balance_is_zero_at_a_stationary_spread_only():
    octahedron = 2.0 * np.vstack([np.eye(3), -np.eye(3)])
    sphere = Sphere(np.zeros(3), 2.0)
    assert riesz_balance_error(sphere, octahedron, 10.0) < 1e-12
    assert riesz_balance_error(sphere, octahedron + [0.3, 0.0, 0.1], 10.0) > 0.1
    x = _flow(TILT, 6, 0, "riesz")
    assert riesz_balance_error(TILT, x, TAMMES_SPACING_S) < 0.01
