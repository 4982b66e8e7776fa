"""Formations flown by the full vehicle simulation (hexarotors, sensing, mismatch, wind)."""

import numpy as np
import pytest

from rotorswarm.formation.shapes import Circle, MovingShape
from rotorswarm.sim.formation import FormationCase, build_formation, formation_metrics, thesis_cases

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("name", ["triangle-3", "square-4", "circle-6"])
def test_thesis_formations_converge_with_the_vehicles(name):
    case = thesis_cases()[name]
    res = build_formation(case).run(case.duration)
    m = formation_metrics(case, res)
    print(name, m)
    assert m["converged"] and m["shape_error_m"] < 0.05 and m["balance_error"] < 0.03
    assert m["arrival_spread_s"] is not None and m["arrival_spread_s"] < 3.0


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
