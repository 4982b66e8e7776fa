"""Formations flown by the full vehicle simulation (hexarotors, sensing, mismatch, wind)."""

import numpy as np
import pytest

from rotorswarm.experiments.formations import thesis_cases
from rotorswarm.formation.case import FormationCase
from rotorswarm.formation.shapes import Circle, MovingShape
from rotorswarm.sim.formation import build_formation, formation_metrics

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(
    "name", ["triangle-3", "triangle-5", "square-4", "circle-3", "circle-5", "circle-6", "gateposts-3", "sphere-5"]
)
def test_thesis_formations_converge_with_the_vehicles_and_keep_their_distance(name):
    """Including the starts whose straight retraction would collide (triangle-5: two agents of the line
    retract to the same corner; circle-5; the gateposts' rearrangement): the safety filter keeps the
    0.6 m minimum separation and the posts' 0.3 m clearance, and every case still converges (on the
    sphere after its centre and radius last change, at 20 s)."""
    case = thesis_cases()[name]
    res = build_formation(case).run(case.duration)
    m = formation_metrics(case, res)
    print(name, m)
    assert m["converged"] and m["shape_error_m"] < 0.05 and m["balance_error"] < 0.03
    assert m["arrival_spread_s"] is not None and m["arrival_spread_s"] < (7.0 if name == "gateposts-3" else 3.5)
    assert m["min_separation_m"] >= 0.6
    if m["min_obstacle_clearance_m"] is not None:
        assert m["min_obstacle_clearance_m"] >= 0.3


def test_a_moving_breathing_circle_keeps_the_shape_error_below_10cm():
    shape = MovingShape(
        Circle((0.0, 0.0, 0.0), 1.0),
        center=lambda t: np.array([-2.0 + 0.5 * max(t - 8.0, 0.0), 0, 1.0]),
        scale=lambda t: 1.2 + 0.3 * np.sin(0.4 * max(t - 8.0, 0.0)),
    )
    start = np.array([[-3.5 + 0.6 * i, -1.5, 1.0] for i in range(5)])
    case = FormationCase("moving-circle", shape, start, duration=16.0)
    res = build_formation(case).run(case.duration)
    t = res.log["t"]
    P = res.log["position"]
    worst = 0.0
    for k in np.flatnonzero(t >= 10.0):
        s = shape.at(t[k])
        worst = max(worst, float(np.max(np.linalg.norm(s.retract(P[k]) - P[k], axis=1))))
    print("moving circle: worst shape error after 10 s", worst)
    assert worst < 0.10


def test_switching_shapes_in_flight_converges_each_time_without_close_calls():
    """Circle → triangle → sphere → circle with 0.6 m separation and 1 m between stacked vehicles
    (downwash): each shape converges and no pair ever enters the other's separation ellipsoid."""
    from rotorswarm.formation.balancing import balance_error, cycle_neighbours, cycle_order
    from rotorswarm.formation.shapes import Sphere, polygon

    ang = np.linspace(0, 2 * np.pi, 6, endpoint=False)
    start = np.column_stack([2.0 * np.cos(ang + 0.3), 2.0 * np.sin(ang + 0.3), np.ones(6)])
    circle = Circle((0, 0, 1.0), 1.5)
    tri = polygon(np.array([[1.8 * np.cos(a), 1.8 * np.sin(a), 1.0] for a in np.pi / 2 + np.arange(3) * 2 * np.pi / 3]))
    sph = Sphere(np.array([0, 0, 1.8]), 1.2)
    phases = [(circle, 0.0, 12.0), (tri, 12.0, 12.0), (sph, 24.0, 20.0), (circle, 44.0, 12.0)]
    sched = tuple((t0, s, None if s is sph else 1.0) for s, t0, _ in phases[1:])
    case = FormationCase(
        "switch",
        circle,
        start,
        duration=56.0,
        extra={"schedule": sched, "min_separation": 0.6, "vertical_separation": 1.0},
    )
    res = build_formation(case).run(case.duration)
    t, P = res.log["t"], res.log["position"]
    iu = np.triu_indices(6, 1)
    for shape, t0, T in phases:
        sel = np.flatnonzero((t >= t0) & (t < t0 + T))
        x = P[sel[-1]]
        err = float(np.max(np.linalg.norm(shape.retract(x) - x, axis=1)))
        sep = float(np.linalg.norm(P[sel][:, :, None] - P[sel][:, None], axis=3)[:, iu[0], iu[1]].min())
        dx = P[sel][:, :, None] - P[sel][:, None]
        ell = float(np.linalg.norm(dx * [1.0, 1.0, 0.6], axis=3)[:, iu[0], iu[1]].min())  # ‖EΔ‖, D/D_z = 0.6
        print(type(shape).__name__, f"shape error {err:.3f} m, min separation {sep:.2f} m, ellipsoid {ell:.2f} m")
        assert err < 0.05 and sep >= 0.6 and ell >= 0.6 - 0.01
        if shape is not sph:
            assert balance_error(shape, x, cycle_neighbours(cycle_order(shape, x))) < 0.03
