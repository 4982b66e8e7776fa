"""The jerk-input MPC planner of 3.5, (3.59)–(3.61)."""

import numpy as np
import pytest
from scipy.optimize import minimize

from rotorswarm.control.base import StateEstimate
from rotorswarm.control.planner import (
    PlannerLimits,
    PlannerWeights,
    TrajectoryPlanner,
    axis_model,
    condensed_prediction,
)
from rotorswarm.errors import ConfigError
from rotorswarm.trajectory import Lemniscate, Waypoints


def _est(p, v=(0.0, 0.0, 0.0)):
    return StateEstimate(np.array([p], float), np.array([v], float), np.eye(3)[None], np.zeros((1, 3)))


def test_condensed_prediction_matches_stepping_the_model():
    dt, n = 0.05, 20
    A, B = axis_model(dt)
    np.testing.assert_allclose(A, [[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])
    np.testing.assert_allclose(B, [dt**3 / 6, dt * dt / 2, dt])
    Psi, Phi = condensed_prediction(dt, n)
    rng = np.random.default_rng(0)
    x0, u = rng.normal(size=3), rng.normal(size=n)
    x, xs = x0.copy(), []
    for k in range(n):
        x = A @ x + B * u[k]
        xs.append(x)
    np.testing.assert_allclose(Psi @ x0 + Phi @ u, np.concatenate(xs), atol=1e-12)


def test_waypoint_plan_respects_every_box_and_arrives():
    lim = PlannerLimits()
    pl = TrajectoryPlanner(Waypoints(np.array([[0, 0, 1.0], [2.0, 1.0, 1.5]]), 5.0), limits=lim)
    t, est = 0.0, _est([0, 0, 1.0])
    refs = []
    for k in range(200):  # 10 s at 20 Hz, the vehicle following the plan exactly
        t = 4.0 + k * 0.05
        assert pl.update(t, est)
        r = pl(t)
        est = _est(r.position[0], r.velocity[0])
        for j in range(5):
            refs.append(pl(t + j * 0.01))
    P = np.array([r.position[0] for r in refs])
    V = np.array([r.velocity[0] for r in refs])
    A = np.array([r.acceleration[0] for r in refs])
    Jk = np.array([r.jerk[0] for r in refs])
    assert (np.abs(V) <= lim.velocity + 1e-6).all() and (np.abs(A) <= lim.acceleration + 1e-6).all()
    assert (np.abs(Jk) <= lim.jerk + 1e-6).all()
    assert (P >= lim.position_min - 1e-9).all() and (P <= lim.position_max + 1e-9).all()
    np.testing.assert_allclose(P[-1], [2.0, 1.0, 1.5], atol=1e-3)
    # The reference is continuous from one plan to the next (seeded from the plan itself).
    assert np.abs(np.diff(P, axis=0)).max() < 0.05
    assert pl.failures == 0 and pl.stats()["solves"] == 200


def test_daqp_solution_is_the_qp_optimum():
    """The condensed 1D QP solved by DAQP against scipy's SLSQP on the same cost and constraints."""
    pl = TrajectoryPlanner(Waypoints(np.array([[0.0, 0.0, 1.0]]), 5.0), horizon=8)
    xi0 = np.array([0.0, 0.5, 0.0])
    ref = np.tile([1.0, 0.0, 0.0], pl.N)
    lo, hi = pl.limits.position_min, pl.limits.position_max
    res = pl._solve_axis(0, xi0, ref, "waypoint", lo, hi)
    assert res.ok and res.status == "optimal" and res.plan.shape == (pl.N,)
    x = res.plan
    W = pl._state_weights("waypoint")

    def cost(u):
        e = pl.Psi @ xi0 + pl.Phi @ u - ref
        return pl.weights.jerk * u @ u + e @ (W * e)

    L = pl.limits
    s_hi = np.tile([hi[0], L.velocity[0], L.acceleration[0]], pl.N) - pl.Psi @ xi0
    s_lo = np.tile([lo[0], -L.velocity[0], -L.acceleration[0]], pl.N) - pl.Psi @ xi0
    cons = [{"type": "ineq", "fun": lambda u: s_hi - pl.Phi @ u}, {"type": "ineq", "fun": lambda u: pl.Phi @ u - s_lo}]
    ref_sol = minimize(
        cost,
        np.zeros(pl.N),
        method="SLSQP",
        bounds=[(-L.jerk[0], L.jerk[0])] * pl.N,
        constraints=cons,
        options={"ftol": 1e-12, "maxiter": 500},
    )
    assert cost(x) <= ref_sol.fun + 1e-6 * max(1.0, abs(ref_sol.fun))


def test_path_mode_tracks_the_eight():
    lem = Lemniscate(1.25, 12.0)
    pl = TrajectoryPlanner(lem, mode="path")
    est = _est(lem(0.0).position[0], lem(0.0).velocity[0])
    errs = []
    for k in range(200):
        t = k * 0.05
        pl.update(t, est)
        r = pl(t)
        est = _est(r.position[0], r.velocity[0])
        if t > 2.0:
            errs.append(np.linalg.norm(r.position[0] - lem(t).position[0]))
    assert max(errs) < 0.05


def test_a_target_outside_the_box_is_refused_and_the_last_plan_kept():
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 9.0, 1.0]])  # y = 9 m is outside the ±4 m box
    pl = TrajectoryPlanner(Waypoints(pts, 2.0))
    est = _est([0.0, 0.0, 1.0])
    for k in range(80):
        t = k * 0.05
        pl.update(t, est)
        r = pl(t)
        assert np.isfinite(r.position).all() and np.isfinite(r.jerk).all()
        est = _est(r.position[0], r.velocity[0])
    assert pl.rejected_targets > 0
    np.testing.assert_allclose(est.position[0], [0.0, 0.0, 1.0], atol=1e-9)  # held the last feasible plan


def test_an_infeasible_box_falls_back_to_the_last_feasible_plan():
    pl = TrajectoryPlanner(Waypoints(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]), 2.0))
    est = _est([0.0, 0.0, 1.0])
    for k in range(45):
        pl.update(k * 0.05, est)
        est = _est(pl(k * 0.05).position[0], pl(k * 0.05).velocity[0])
    before = pl(2.25).position.copy()
    # A contradictory box set in flight (min above max): every solve is infeasible.
    pl.set_position_box(np.array([2.0, 2.0, 2.0]), np.array([-2.0, -2.0, -2.0]))
    ok = [pl.update(2.25 + k * 0.05, est) for k in range(10)]
    assert not any(ok) and pl.failures + pl.rejected_targets == 10
    np.testing.assert_allclose(pl(2.25).position, before)  # the plan did not change
    assert np.isfinite(pl(10.0).position).all()  # and past its horizon it holds its last point


def test_an_infeasible_qp_is_counted_and_never_yields_nan():
    """A vehicle far from the plan moving at 10 m/s (speed limit 3 m/s): no jerk sequence can satisfy the
    velocity box from that state, DAQP reports infeasibility, and the planner keeps its last plan."""
    pl = TrajectoryPlanner(Waypoints(np.array([[0.0, 0.0, 1.0]]), 5.0))
    assert pl.update(0.0, _est([0.0, 0.0, 1.0]))
    assert not pl.update(0.05, _est([2.0, 0.0, 1.0], v=(10.0, 0.0, 0.0)))
    assert pl.failures == 1
    r = pl(0.05)
    assert np.isfinite(r.position).all() and np.abs(r.position[0] - [0, 0, 1.0]).max() < 1e-9


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"position_min": [0, 0, 2.0], "position_max": [1, 1, 1.0]}, "planner.limits.position_min"),
        ({"jerk": [0.0, 1.0, 1.0]}, "planner.limits.jerk"),
        ({"velocity": [1.0, float("nan"), 1.0]}, "planner.limits.velocity"),
    ],
)
def test_contradictory_or_bad_limits_are_refused_at_construction(kwargs, field):
    with pytest.raises(ConfigError) as exc:
        PlannerLimits(**{k: np.array(v, float) for k, v in kwargs.items()})
    assert exc.value.field == field


def test_bad_planner_settings_are_refused():
    wp = Waypoints(np.array([[0.0, 0.0, 1.0]]), 1.0)
    with pytest.raises(ConfigError, match=r"planner\.horizon"):
        TrajectoryPlanner(wp, horizon=1)
    with pytest.raises(ConfigError, match=r"planner\.weights\.jerk"):
        PlannerWeights(jerk=0.0)
    with pytest.raises(ConfigError, match=r"planner\.mode"):
        TrajectoryPlanner(wp, mode="zigzag")


@pytest.mark.parametrize("scale, ramp_s", [(1.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.5, 1.0)])
def test_a_scaled_and_ramped_eight_has_consistent_derivatives(scale, ramp_s):
    """The eight at any size and with a speed ramp: velocity, acceleration, jerk and snap are the finite
    differences of position, velocity, acceleration and jerk, the speed is V once the ramp is over, and the largest acceleration at V
    falls as 1/scale."""
    from rotorswarm.trajectory import Lemniscate

    V, start = 2.0, 0.5
    L = Lemniscate(V, 10.0, start, scale=scale, ramp_s=ramp_s)
    h = 1e-4
    for t in np.arange(start + 0.05, 9.0, 0.37):
        fd_v = (L(t + h).position - L(t - h).position) / (2 * h)
        fd_a = (L(t + h).velocity - L(t - h).velocity) / (2 * h)
        assert np.abs(fd_v - L(t).velocity).max() < 1e-6, t
        assert np.abs(fd_a - L(t).acceleration).max() < 1e-5 * max(1.0, np.abs(L(t).acceleration).max()), t
        H = 1e-3  # jerk and snap: the differences of acceleration and jerk (their σ-derivatives are coarser)
        for a, b, tol in (("acceleration", "jerk", 1e-3), ("jerk", "snap", 1e-2)):
            fd = (getattr(L(t + H), a) - getattr(L(t - H), a)) / (2 * H)
            assert np.abs(fd - getattr(L(t), b)).max() < tol * max(1.0, np.abs(getattr(L(t), b)).max()), (t, b)
        if t > start + ramp_s:
            assert np.linalg.norm(L(t).velocity) == pytest.approx(V, rel=1e-6)
    a_max = max(np.linalg.norm(L(t).acceleration) for t in np.arange(start + ramp_s + 0.01, 9.0, 0.005))
    unit = Lemniscate(V, 10.0, start)
    a_unit = max(np.linalg.norm(unit(t).acceleration) for t in np.arange(start + 0.01, 9.0, 0.005))
    assert a_max == pytest.approx(a_unit / scale, rel=0.02)
