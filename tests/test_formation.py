"""Formation control by retraction balancing (5.2), shapes, graphs and drawn shapes (5.4.1)."""

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.formation.balancing import (
    agent_velocity,
    balance_error,
    cycle_neighbours,
    cycle_order,
    shape_error,
    swarm_velocity,
)
from rotorswarm.formation.drawn import fit_stroke
from rotorswarm.formation.shapes import Circle, ClosedCurve, MovingShape, Sphere, polygon

TRIANGLE = np.array([[0, 1.2, 1.0], [3 * np.sqrt(3) / 5, -0.6, 1.0], [-3 * np.sqrt(3) / 5, -0.6, 1.0]])


def _bean() -> ClosedCurve:
    t = np.linspace(0, 2 * np.pi, 80, endpoint=False)
    r = 1.5 + 0.4 * np.sin(2 * t)
    return ClosedCurve(np.column_stack([r * np.cos(t), r * np.sin(t), np.ones_like(t)]))


def _integrate(shape, x, nb=None, steps=6000, dt=0.01, **kw):
    for _ in range(steps):
        x = x + dt * swarm_velocity(shape, x, nb, **kw)
    return x


@pytest.mark.parametrize("n", [3, 5, 8, 13, 20])
@pytest.mark.parametrize("kind", ["circle", "triangle", "square", "curve"])
def test_equidistance_is_the_equilibrium_reached_from_random_starts(kind, n):
    rng = np.random.default_rng(n)
    shape = {
        "circle": Circle((0.0, 0.0, 1.0), 1.5),
        "triangle": polygon(TRIANGLE),
        "square": polygon(np.array([[1, 1, 1.0], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]])),
        "curve": _bean(),
    }[kind]
    x = rng.uniform(-2.5, 2.5, (n, 3))
    x[:, 2] = 1.0
    nb = cycle_neighbours(cycle_order(shape, x))
    x = _integrate(shape, x, nb)
    assert shape_error(shape, x) < 1e-3
    # Balanced along the curve: the law re-sorts a ring that its agents' retraction has put out of order
    # (two agents crossing at a corner), so the gaps are those of the final order along the curve.
    assert balance_error(shape, x, cycle_neighbours(cycle_order(shape, x))) < 1e-3


def test_a_wrong_initial_cycle_order_is_repaired_at_the_start():
    """With graph neighbours that are not shape neighbours, agents are mis-spaced; ordering the cycle by
    arc length (erratum 14) fixes it, and the law does that itself with the ring it is given."""
    shape = Circle((0.0, 0.0, 1.0), 1.5)
    ang = np.deg2rad([0, 170, 20, 200, 300])
    x = np.column_stack([2 * np.cos(ang), 2 * np.sin(ang), np.ones(5)])
    naive = np.stack([(np.arange(5) - 1) % 5, (np.arange(5) + 1) % 5], axis=1)
    bad = _integrate(shape, x.copy(), naive, order_repair=False)
    good_nb = cycle_neighbours(cycle_order(shape, x))
    good = _integrate(shape, x.copy(), good_nb)
    repaired = _integrate(shape, x.copy(), naive)  # the law's own order repair
    assert balance_error(shape, good, good_nb) < 1e-3
    assert balance_error(shape, repaired, good_nb) < 1e-3
    np.testing.assert_allclose(repaired, good, atol=1e-9)
    assert balance_error(shape, bad, good_nb) > 0.05  # the naive ring converges to the wrong configuration


def test_sphere_with_the_complete_graph_spreads_agents():
    rng = np.random.default_rng(3)
    sph = Sphere(np.array([0.0, 1.0, 2.0]), 1.0)
    x = sph.center + rng.normal(0, 0.5, (5, 3))
    x = _integrate(sph, x, None, steps=4000)
    assert shape_error(sph, x) < 1e-3
    d = np.linalg.norm(x[:, None] - x[None], axis=2)[np.triu_indices(5, 1)]
    assert d.min() > 1.3  # 5 points on a unit sphere: the balanced configuration's closest pair is √2


def test_per_agent_law_equals_the_swarm_law():
    rng = np.random.default_rng(4)
    shape = polygon(TRIANGLE)
    x = rng.uniform(-2, 2, (7, 3))
    nb = cycle_neighbours(cycle_order(shape, x))
    v = swarm_velocity(shape, x, nb)
    for i in range(7):
        np.testing.assert_allclose(agent_velocity(shape, x[i], x[nb[i]]), v[i], atol=1e-9)


def test_a_moving_growing_circle_is_tracked_with_feedforward():
    base = Circle((0.0, 0.0, 0.0), 1.0)
    shape = MovingShape(
        base, center=lambda t: np.array([0.5 * t, 0.0, 1.0]), scale=lambda t: 1.2 + 0.3 * np.sin(0.5 * t)
    )
    rng = np.random.default_rng(5)
    x = rng.uniform(-1, 1, (6, 3)) + [0, 0, 1.0]
    shape.at(0.0)
    nb = cycle_neighbours(cycle_order(shape, x))
    worst = 0.0
    for k in range(3000):
        t = 0.01 * k
        x = x + 0.01 * swarm_velocity(shape.at(t), x, nb)
        if t > 10:
            worst = max(worst, shape_error(shape.at(t + 0.01), x))
    assert worst < 0.10


@pytest.mark.parametrize(
    ("make", "msg"),
    [
        (lambda: Circle((0.0, 0.0), 0.0), "radius"),
        (lambda: polygon(np.array([[0, 0], [1, 1], [2, 2]])), "collinear"),
        (lambda: ClosedCurve(np.array([[0, 0], [0, 0], [1, 0], [1, 1]])), "repeated"),
        (lambda: polygon(np.array([[0, 0], [2, 0], [1, 0.2], [1, 2]])), "convex"),
        (lambda: swarm_velocity(Circle((0, 0, 1.0), 1.0), np.array([[0.0, np.nan, 1.0]])), "agent 0"),
    ],
)
def test_degenerate_shapes_and_nan_positions_are_refused(make, msg):
    with pytest.raises(ConfigError, match=msg):
        make()


def test_capacity():
    assert Circle((0, 0, 1.0), 1.0).capacity(0.5) == 12
    assert Sphere(np.zeros(3), 1.0).capacity(0.5) > 12


def _stroke(kind, rng):
    n = rng.integers(60, 200)
    R = rng.uniform(0.5, 3)
    th0 = rng.uniform(0, 2 * np.pi)
    if kind == "circle":
        t = np.linspace(0, 2 * np.pi, n) + th0
        p = np.column_stack([np.cos(t), np.sin(t)]) * R
    elif kind == "curve":
        t = np.linspace(0, 2 * np.pi, n)
        rr = R * (1 + 0.35 * np.sin(2 * t + rng.uniform(0, 6)) + 0.15 * np.sin(3 * t))
        p = np.column_stack([rr * np.cos(t + th0), rr * np.sin(t + th0)])
    else:
        if kind == "rectangle":
            a, b = R, R * rng.uniform(0.4, 1.0)
            c, s = np.cos(th0), np.sin(th0)
            V = np.array([[a, b], [-a, b], [-a, -b], [a, -b]]) @ np.array([[c, -s], [s, c]]).T
        else:
            m = {"triangle": 3, "polygon": 5}[kind]
            ang = th0 + np.arange(m) * 2 * np.pi / m + rng.uniform(-0.15, 0.15, m)
            V = R * np.column_stack([np.cos(ang), np.sin(ang)])
        Vc = np.vstack([V, V[:1]])
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(Vc, axis=0), axis=1))])
        t = np.linspace(0, s[-1], n)
        p = np.column_stack([np.interp(t, s, Vc[:, 0]), np.interp(t, s, Vc[:, 1])])
    return p + rng.normal(0, 0.01 * R, p.shape) + rng.uniform(-5, 5, 2)


def test_drawn_strokes_are_classified_at_least_95_percent_of_the_time():
    rng = np.random.default_rng(11)
    rates = {}
    for kind in ("circle", "triangle", "rectangle", "polygon", "curve"):
        hits = 0
        for _ in range(80):
            try:
                hits += fit_stroke(_stroke(kind, rng)).kind == kind
            except ConfigError:
                pass
        rates[kind] = hits / 80
    print("classification rates:", rates)
    assert min(rates.values()) >= 0.95


@pytest.mark.parametrize(
    ("points", "reason"),
    [
        (np.column_stack([np.linspace(0, 1, 50), np.zeros(50)]), "not closed|degenerate"),
        (np.array([[0, 0], [1, 0], [1, 1], [0, 0.0]]), "too short"),
        (
            np.column_stack([np.sin(np.linspace(0, 2 * np.pi, 80)), np.sin(2 * np.linspace(0, 2 * np.pi, 80))]),
            "self-intersecting",
        ),
        (np.full((40, 2), np.nan), "NaN"),
    ],
)
def test_bad_strokes_are_refused_with_the_reason(points, reason):
    with pytest.raises(ConfigError, match=reason):
        fit_stroke(points)


def test_a_drawn_circle_has_its_centre_and_size():
    t = np.linspace(0, 2 * np.pi, 100)
    s = fit_stroke(np.column_stack([3 + 2 * np.cos(t), -1 + 2 * np.sin(t)]))
    assert s.kind == "circle" and np.allclose(s.center, [3, -1], atol=1e-6) and abs(s.size - 2) < 0.01


def test_more_agents_than_the_shape_holds_are_refused():
    from rotorswarm.control.base import VehicleModel
    from rotorswarm.formation.stack import FormationController

    with pytest.raises(ConfigError, match="do not fit"):
        FormationController(
            VehicleModel(1.5, np.eye(3) * 0.04), 20, shape=Circle((0, 0, 1.0), 1.0), altitude=1.0, min_separation=0.6
        )


def test_missing_or_stale_neighbours_make_the_agent_hold():
    shape = Circle((0, 0, 1.0), 1.0)
    xi = np.array([1.5, 0.0, 1.0])
    nbrs = np.array([[0.0, 1.0, 1.0], [0.0, -1.0, 1.0]])
    assert np.linalg.norm(agent_velocity(shape, xi, nbrs)) > 0.1
    assert not agent_velocity(shape, xi, None).any()
    assert not agent_velocity(shape, xi, np.array([[np.nan, 0, 1.0], [0, -1, 1.0]])).any()
    assert not agent_velocity(shape, xi, nbrs, ages=np.array([0.1, 0.9]), max_age=0.5).any()
    assert agent_velocity(shape, xi, nbrs, ages=np.array([0.1, 0.2]), max_age=0.5).any()
