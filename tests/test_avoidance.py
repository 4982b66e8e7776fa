"""The collision-avoidance filter (formation/avoidance.py) and the exact closest-point search on curves."""

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.formation.avoidance import Separation, barrier, safe_velocity
from rotorswarm.formation.shapes import ClosedCurve
from rotorswarm.mpc.obstacles import Cylinder, ObstacleMap


def brute_force_distance(curve: ClosedCurve, x: np.ndarray) -> np.ndarray:
    rel = x[:, None] - curve._p0[None]
    t = np.clip(np.einsum("nmk,mk->nm", rel, curve._tan), 0.0, curve._len)
    off = rel - curve._tan[None] * t[..., None]
    return np.sqrt(np.einsum("nmk,nmk->nm", off, off).min(axis=1))


@pytest.mark.parametrize("seed", range(4))
def test_the_closest_point_on_a_curve_is_exact(seed):
    rng = np.random.default_rng(seed)
    m = int(rng.integers(3, 400))
    t = np.sort(rng.uniform(0, 2 * np.pi, m))
    r = 3 + rng.uniform(0.5, 2) * np.sin(rng.integers(1, 6) * t)
    curve = ClosedCurve(np.column_stack([r * np.cos(t), r * np.sin(t), rng.normal(0, 0.5, m)]))
    x = rng.uniform(-8, 8, (3000, 3))
    p, s, k = curve.project_segment(x)
    np.testing.assert_allclose(np.linalg.norm(p - x, axis=1), brute_force_distance(curve, x), atol=1e-12)
    np.testing.assert_allclose(curve.point_at(s), p, atol=1e-9)  # the arc length names the same point
    assert ((k >= 0) & (k < m)).all()


def test_a_polygon_vertex_is_its_own_closest_point():
    sq = ClosedCurve(np.array([[1, 1, 0.0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]]))
    p, _, _ = sq.project_segment(np.array([[3.0, 3.0, 0.0], [0.0, 0.5, 0.0]]))
    np.testing.assert_allclose(p, [[1, 1, 0], [0, 1, 0]], atol=1e-12)


def test_the_barrier_gradient_matches_finite_differences():
    sep = Separation(0.6, vertical=1.0)
    rng = np.random.default_rng(1)
    dx = rng.normal(size=(20, 3))
    _, g = barrier(sep, dx)
    eps = 1e-6
    num = np.stack([(barrier(sep, dx + eps * e)[0] - barrier(sep, dx - eps * e)[0]) / (2 * eps) for e in np.eye(3)], 1)
    np.testing.assert_allclose(g, num, atol=1e-7)
    # Stacked agents need the vertical separation, side by side the horizontal one.
    h, _ = barrier(sep, np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.0]]))
    np.testing.assert_allclose(h, [0.0, 0.0], atol=1e-12)


def test_a_safe_velocity_is_left_exactly_as_it_is():
    x = np.array([[0.0, 0, 1], [2.0, 0, 1], [0, 3.0, 1]])
    v = np.array([[0.3, 0.2, 0], [-0.1, 0.4, 0], [0, -0.2, 0.1]])
    out, counts = safe_velocity(x, v, Separation(0.6))
    assert counts["filtered"] == 0 and np.array_equal(out, v)


def test_the_filter_satisfies_every_barrier_constraint_and_changes_the_velocity_least():
    x = np.array([[0.0, 0, 1], [0.9, 0, 1], [0.45, 0.8, 1]])
    v = np.array([[1.0, 0.3, 0], [-1.0, 0, 0], [0, -1.0, 0]])
    sep = Separation(0.6, rate=1.5)
    out, counts = safe_velocity(x, v, sep)
    assert counts["filtered"] == 3 and counts["slack"] == 0
    for i in range(3):
        for j in range(3):
            if i != j:
                h, g = barrier(sep, (x[i] - x[j])[None])
                assert g[0] @ out[i] >= -0.5 * sep.rate * h[0] - 1e-7  # (A.1)
    # The QP's optimum: a constraint that binds is met with equality (no needless braking).
    h01, g01 = barrier(sep, (x[0] - x[1])[None])
    assert g01[0] @ out[0] == pytest.approx(-0.5 * sep.rate * h01[0], abs=1e-6)


def test_closing_agents_never_come_closer_than_the_separation():
    """Forward invariance of h ≥ 0 for single integrators ẋ = filtered velocity: agents sent straight
    through each other from random starts keep their distance."""
    rng = np.random.default_rng(3)
    sep = Separation(0.6, rate=2.0)
    for _ in range(5):
        n = 8
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False) + rng.uniform(0, 0.5)
        x = np.column_stack([3 * np.cos(ang), 3 * np.sin(ang), np.ones(n)])
        goal = -x + rng.normal(0, 0.2, x.shape) * [1, 1, 0]  # the antipodes: everyone through the middle
        worst, changed = np.inf, 0
        for _ in range(1500):
            v_nom = np.clip(goal - x, -1.0, 1.0)
            v, counts = safe_velocity(x, v_nom, sep)
            assert np.isfinite(v).all()
            changed += counts["filtered"]
            x = x + 0.01 * v
            d = np.linalg.norm(x[:, None] - x[None], axis=2)[np.triu_indices(n, 1)]
            worst = min(worst, d.min())
        assert changed > 0  # the law alone would have collided
        assert worst >= 0.6 - 0.01  # Euler steps of 10 ms may cross by at most a few mm


def test_stacked_agents_are_pushed_out_of_each_others_downwash():
    """With D_z = 1 m, two agents 0.7 m apart one above the other (h < 0) move apart until they are
    outside each other's ellipsoid (1 m stacked, 0.6 m side by side), while side by side 0.7 m is
    already safe."""
    sep = Separation(0.6, vertical=1.0, rate=2.0)
    x = np.array([[0.0, 0.0, 1.0], [0.0, 0.05, 1.7]])
    h0 = barrier(sep, (x[1] - x[0])[None])[0][0]
    for _ in range(600):
        v, _ = safe_velocity(x, np.zeros((2, 3)), sep)
        x = x + 0.01 * v
    h = barrier(sep, (x[1] - x[0])[None])[0][0]
    assert h0 < -0.15 and h > -0.002
    side = np.array([[0.0, 0.0, 1.0], [0.7, 0.0, 1.0]])
    v, counts = safe_velocity(side, np.zeros((2, 3)), sep)
    assert counts["filtered"] == 0 and not v.any()


def test_a_squeezed_agent_uses_the_slack_and_never_a_nan():
    x = np.array([[0.0, 0, 1], [0.3, 0, 1], [-0.3, 0, 1]])  # agent 0 already too close to both
    out, counts = safe_velocity(x, np.zeros((1, 3)), Separation(0.6), agents=np.array([0]))
    assert np.isfinite(out).all() and counts["slack"] == 1


def test_obstacles_are_kept_at_their_clearance():
    posts = ObstacleMap(cylinders=(Cylinder((0.0, 0.0), 0.1, 2.5),))
    sep = Separation(0.0, obstacle_clearance=0.3, rate=2.0)
    x = np.array([[-2.0, 0.05, 1.0]])
    for _ in range(1000):
        v, _ = safe_velocity(x, np.array([[1.0, 0.0, 0.0]]), sep, posts)
        x = x + 0.01 * v
    assert posts.clearance(x)[0] >= 0.3 - 0.01


def test_unknown_positions_of_others_are_left_out_and_own_nan_is_refused():
    x = np.array([[0.0, 0, 1], [0.5, 0, 1], [np.nan, 0, 1]])
    v, counts = safe_velocity(x, np.array([[1.0, 0, 0]]), Separation(0.6), agents=np.array([0]))
    assert np.isfinite(v).all() and counts["filtered"] == 1 and v[0, 0] < 0.0  # backs away from agent 1
    with pytest.raises(ConfigError, match="positions"):
        safe_velocity(x, np.zeros((1, 3)), Separation(0.6), agents=np.array([2]))


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"distance": -1.0}, "separation.distance"),
        ({"rate": 0.0}, "separation.rate"),
        ({"vertical": 0.3}, "separation.vertical"),
        ({"distance": float("nan")}, "separation.distance"),
    ],
)
def test_bad_separation_settings_are_refused(kw, field):
    with pytest.raises(ConfigError, match=field):
        Separation(**kw)


def test_the_swarm_filter_gives_each_agent_its_own_onboard_answer():
    """A crowded swarm of 400 (the k-d tree and the grouped rows) against each agent filtered alone,
    as on board (direct distances, only its own rows)."""
    rng = np.random.default_rng(4)
    x = rng.uniform(-4, 4, (400, 3))
    v = rng.normal(0, 1.0, (400, 3))
    sep = Separation(0.6)
    v_all, counts = safe_velocity(x, v, sep)
    assert counts["filtered"] > 50
    for a in range(0, 400, 7):
        v_one, _ = safe_velocity(x, v[a : a + 1], sep, agents=np.array([a]))
        np.testing.assert_allclose(v_all[a], v_one[0], atol=1e-9)
