"""Formations beyond the thesis: any starting cycle order (the distributed order repair) and closed curves
that are not horizontal (flown in 3D, following the curve's own height)."""

import numpy as np
import pytest

from rotorswarm.control.base import VehicleModel
from rotorswarm.errors import ConfigError
from rotorswarm.formation.balancing import (
    arc_positions,
    cycle_neighbours,
    repair_ring,
    ring_in_order,
    ring_order,
    swarm_velocity,
)
from rotorswarm.formation.case import FormationCase
from rotorswarm.formation.metrics import agent_errors, holds_altitude, uses_cycle
from rotorswarm.formation.shapes import Circle, ClosedCurve, MovingShape, Sphere
from rotorswarm.formation.stack import FormationController
from rotorswarm.sim.formation import build_formation, formation_metrics
from rotorswarm.swarm.config import SwarmConfig
from rotorswarm.swarm.node import OnboardNode, case_of

A = np.linspace(0, 2 * np.pi, 200, endpoint=False)
ELLIPSE = ClosedCurve(np.column_stack([2.0 * np.cos(A), 1.2 * np.sin(A), np.full(len(A), 1.0)]))
SEEDS = range(6)


def tilted_circle(n_points: int = 96, radius: float = 1.5, tilt_deg: float = 30.0, z: float = 1.8) -> ClosedCurve:
    a = np.linspace(0, 2 * np.pi, n_points, endpoint=False)
    t = np.radians(tilt_deg)
    return ClosedCurve(
        np.column_stack([radius * np.cos(a), radius * np.sin(a) * np.cos(t), z + radius * np.sin(a) * np.sin(t)])
    )


def scrambled_start(seed: int, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.5, 1.5, n), np.full(n, 1.0)])
    return x, rng.permutation(n)


def gaps(shape: ClosedCurve, x: np.ndarray) -> np.ndarray:
    """The gaps between consecutive agents along the curve (whatever the ring says)."""
    s, length = arc_positions(shape, x)
    s = np.sort(s)
    return np.diff(s, append=s[0] + length)


def on_curve_start(seed: int, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Agents already on the curve (5 cm off), in a random ring order: rings that wind round it up to n/2
    times (3 of the first 10 seeds wind twice or more, which no exchange of ring neighbours untangles)."""
    rng = np.random.default_rng(seed)
    s = np.sort(rng.uniform(0, ELLIPSE.length, n))
    x = ELLIPSE.point_at(s) + rng.normal(0, 0.05, (n, 3)) * [1, 1, 0]
    return x, rng.permutation(n)


def fly_law(
    x: np.ndarray, order: np.ndarray, repair: bool, steps: int = 2500, dt: float = 0.02, shape: ClosedCurve = ELLIPSE
) -> np.ndarray:
    """The law itself, fed the same (scrambled) cycle graph at every step: its own order repair, or none."""
    nb = cycle_neighbours(order)
    for _ in range(steps):
        x = x + dt * swarm_velocity(shape, x, nb, v_max=1.0, order_repair=repair)
    return x


# -- any starting order ------------------------------------------------------------------------------------
@pytest.mark.parametrize("start", [scrambled_start, on_curve_start])
@pytest.mark.parametrize("seed", SEEDS)
def test_scrambled_orders_on_an_ellipse_reach_equal_spacing_with_the_order_repair(start, seed):
    x, order = start(seed)
    g = gaps(ELLIPSE, fly_law(x, order, repair=True))
    assert g.min() > 0.5 * g.mean()
    assert (g.max() - g.min()) / g.mean() < 0.03


def square_curve(side: float = 3.0, z: float = 1.0, per_side: int = 50) -> ClosedCurve:
    u = np.linspace(0.0, 1.0, per_side, endpoint=False)
    h = side / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    pts = np.vstack([corners[k] + np.outer(u, corners[(k + 1) % 4] - corners[k]) for k in range(4)])
    return ClosedCurve(np.column_stack([pts, np.full(len(pts), z)]))


def bean_curve(n_points: int = 240) -> ClosedCurve:
    """A non-convex closed curve (a bean) that none of the presets is."""
    a = np.linspace(0, 2 * np.pi, n_points, endpoint=False)
    r = 1.6 + 0.5 * np.cos(2 * a) + 0.25 * np.sin(3 * a)
    return ClosedCurve(np.column_stack([r * np.cos(a), 0.8 * r * np.sin(a), np.full(n_points, 1.2)]))


@pytest.mark.parametrize(
    "shape",
    [Circle((0.0, 0.0, 1.0), 1.5), ELLIPSE, square_curve(), bean_curve()],
    ids=["circle", "ellipse", "square", "bean"],
)
@pytest.mark.parametrize("n", [5, 7, 10])
def test_the_law_itself_takes_any_order_on_any_closed_curve(shape, n):
    """#beyond-2 item 2: the law called directly (no stack, no node) with random cycle graphs: no collapse,
    even gaps — on curves and agent counts none of the other tests use."""
    for seed in range(3):
        rng = np.random.default_rng(100 * n + seed)
        x = np.column_stack([rng.uniform(-2.5, 2.5, n), rng.uniform(-2, 2, n), np.full(n, 1.0)])
        order = rng.permutation(n)
        g = gaps(shape, fly_law(x, order, repair=True, steps=3000, shape=shape))
        assert g.min() > 0.5 * g.mean(), (seed, g)
        assert (g.max() - g.min()) / g.mean() < 0.03, (seed, g)


def test_a_ring_in_order_is_used_as_given_and_other_graphs_are_not_touched():
    """The law's repair changes nothing for a cycle already in order (the stack's, so its numbers do not
    move) nor for a graph that is not one cycle."""
    x, _ = on_curve_start(2)
    in_order = cycle_neighbours(np.argsort(arc_positions(ELLIPSE, x)[0]))
    np.testing.assert_array_equal(
        swarm_velocity(ELLIPSE, x, in_order), swarm_velocity(ELLIPSE, x, in_order, order_repair=False)
    )
    two_rings = np.array([[3, 1], [0, 2], [1, 3], [2, 0], [7, 5], [4, 6], [5, 7], [6, 4]])  # 0-3 and 4-7
    np.testing.assert_array_equal(
        swarm_velocity(ELLIPSE, x, two_rings), swarm_velocity(ELLIPSE, x, two_rings, order_repair=False)
    )


def test_without_the_repair_scrambled_orders_pile_agents_onto_one_point():
    """The old failure, and its cause: ring neighbours that are not shape neighbours balance their own gaps
    (the ring winds round the curve more than once), and agents that are not linked meet."""
    worst = [gaps(ELLIPSE, fly_law(*scrambled_start(seed), repair=False)).min() for seed in SEEDS]
    mean = ELLIPSE.length / 8
    assert sum(w < 0.05 * mean for w in worst) >= 2
    winding = [
        not ring_in_order(ELLIPSE.length, arc_positions(ELLIPSE, x)[0], o) for x, o in map(on_curve_start, SEEDS)
    ]
    assert sum(winding) >= 1


def test_the_stack_repairs_a_wrongly_ordered_cycle_at_its_law_ticks():
    """FormationController's own cycle (``neighbours``, e.g. set from outside) is repaired at law ticks."""
    x, order = scrambled_start(1)
    ctrl = FormationController(VehicleModel(1.5, np.eye(3) * 0.04), 8, shape=ELLIPSE, altitude=1.0, min_separation=0)
    ctrl.neighbours = cycle_neighbours(order)
    for _ in range(2500):
        x = x + 0.02 * ctrl._law(0.0, x)
        ctrl._tick += ctrl._every
    g = gaps(ELLIPSE, x)
    assert ctrl.ring_repairs > 0 and g.min() > 0.5 * g.mean()
    s, _ = arc_positions(ELLIPSE, x)
    ring = ring_order(ctrl.neighbours)
    assert np.array_equal(np.roll(ring, -int(np.argmin(s[ring]))), np.argsort(s))  # the ring follows the shape


def test_a_ring_in_the_agents_order_is_never_changed():
    """Sorted rings of 4..9 agents, spread or bunched on one side (a gap over half the curve), either way
    round, with agents on one spot in either order: in order, so left alone."""
    rng = np.random.default_rng(3)
    length = 10.0
    for _ in range(300):
        n = int(rng.integers(4, 10))
        s = np.sort(rng.uniform(0, rng.choice([2.0, 5.0, 10.0]), n))
        s[1] = s[0]  # two agents on one spot
        order = np.roll(np.argsort(s), int(rng.integers(n)))
        tied = np.where(order == 0, 1, np.where(order == 1, 0, order))  # the two on one spot the other way
        for ring in (order, order[::-1], tied):
            assert ring_in_order(length, s, ring)


def test_rings_out_of_order_are_found():
    length = 10.0
    s = np.array([0.0, 1.25, 2.5, 3.75, 5.0, 6.25, 7.5, 8.75])
    assert not ring_in_order(length, s, [0, 2, 4, 6, 1, 3, 5, 7])  # winds twice
    assert not ring_in_order(length, s, [0, 2, 1, 3, 4, 5, 6, 7])  # one pair inverted
    assert ring_in_order(length, s, [0, 1, 2])  # 3 agents: every ring is the same graph
    x = ELLIPSE.point_at(np.linspace(0, ELLIPSE.length, 8, endpoint=False))
    assert np.array_equal(repair_ring(ELLIPSE, x, np.arange(8)), np.arange(8))
    assert sorted(ring_order(cycle_neighbours(repair_ring(ELLIPSE, x, [0, 2, 4, 6, 1, 3, 5, 7])))) == list(range(8))


# -- true 3D curves --------------------------------------------------------------------------------------------
def test_a_curve_knows_whether_it_is_horizontal():
    assert Circle((0, 0, 1.0), 1.0).horizontal and ELLIPSE.horizontal
    assert ClosedCurve(np.array([[0, 0], [1, 0], [0, 1.0]])).horizontal
    assert not tilted_circle().horizontal
    assert holds_altitude(ELLIPSE) and holds_altitude(MovingShape(ELLIPSE))
    assert not holds_altitude(tilted_circle()) and uses_cycle(tilted_circle())
    assert not holds_altitude(Sphere(np.zeros(3), 1.0)) and not uses_cycle(Sphere(np.zeros(3), 1.0))


def test_shape_errors_are_3d_for_a_curve_that_is_not_horizontal():
    curve = tilted_circle()
    x = curve.points[:4] + np.array([0.0, 0.0, 0.1])
    e = agent_errors(curve, 0.0, x, altitude=1.0)  # the altitude is ignored
    assert np.allclose(e, np.linalg.norm(curve.retract(x) - x, axis=1))
    assert np.all(e < 0.1 + 1e-9) and np.all(e > 0.0)
    flat = np.array([[1.0, 0.2, 1.3], [-0.5, 0.9, 0.8]])  # horizontal: hypot(horizontal distance, z − altitude)
    c = Circle((0, 0, 1.0), 1.0)
    assert np.allclose(agent_errors(c, 0.0, flat, 1.0), np.hypot(np.hypot(*flat[:, :2].T) - 1.0, flat[:, 2] - 1.0))


def test_a_horizontal_curve_given_in_3d_keeps_its_altitude_and_a_tilted_one_needs_none():
    model = VehicleModel(1.5, np.eye(3) * 0.04)
    ctrl = FormationController(model, 4, shape=ELLIPSE, altitude=1.0, min_separation=0)
    assert ctrl.planar and ctrl.cycle
    with pytest.raises(ConfigError, match="altitude"):
        FormationController(model, 4, shape=ELLIPSE, altitude=None, min_separation=0)
    ctrl = FormationController(model, 4, shape=tilted_circle(), altitude=None, min_separation=0)
    assert not ctrl.planar and ctrl.cycle


@pytest.mark.slow
def test_six_vehicles_fly_a_tilted_circle_in_3d():
    """The case that did not converge while every closed curve was held at one altitude (31 cm)."""
    curve = tilted_circle()
    start = np.array([[x, y, 1.5] for x in (-1.5, 1.5) for y in (-1.0, 0.0, 1.0)])
    case = FormationCase("tilted-6", curve, start, duration=12.0, altitude=None, realistic=False)
    sim = build_formation(case)
    res = sim.run(case.duration)
    m = formation_metrics(case, res)
    assert m["converged"] and m["shape_error_m"] < 0.05 and m["balance_error"] < 0.03
    assert m["min_separation_m"] >= 0.6
    final = res.log["position"][-1]
    assert np.allclose(final[:, 2], curve.retract(final)[:, 2], atol=0.05)  # heights follow the curve
    assert np.ptp(final[:, 2]) > 1.0  # the curve spans 1.05–2.55 m


@pytest.mark.slow
def test_four_vehicles_hold_the_altitude_of_a_horizontal_curve_given_in_3d():
    start = np.array([[-1.5, -0.6, 1.0], [-1.5, 1.0, 1.0], [1.5, 0.6, 1.0], [1.5, -1.0, 1.0]])
    case = FormationCase("ellipse-4", ELLIPSE, start, duration=10.0, altitude=1.0, realistic=False)
    res = build_formation(case).run(case.duration)
    m = formation_metrics(case, res)
    assert m["converged"] and m["shape_error_m"] < 0.05
    assert np.allclose(res.log["position"][-1][:, 2], 1.0, atol=0.02)


def test_a_swarm_on_a_tilted_curve_needs_no_altitude_and_uses_the_ring():
    pts = tilted_circle(24).points
    start = np.array([[x, y, 1.5] for x in (-1.5, 1.5) for y in (-1.0, 0.0, 1.0)])
    cfg = SwarmConfig(6, {"type": "curve", "points": pts.tolist()}, altitude=None, start=start.tolist())
    assert sorted(cfg.links(0)) == [1, 2, 3, 4, 5]  # a small swarm links every pair (the order repair)
    assert case_of(cfg).altitude is None
    node = OnboardNode(cfg, 0)
    assert node.planar and not node.stack.planar and node.stack.altitude is None  # the ring, flown in 3D
