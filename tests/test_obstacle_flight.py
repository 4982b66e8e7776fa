"""Obstacle flights a pilot would accept (issue [obstacle-flight]): the growing horizon, the global route,
settling, the metrics, bad fields refused, and flights with boxes moved or added in flight."""

import itertools
from pathlib import Path

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.experiments.flights import CONDITIONS_CH4, Flight
from rotorswarm.experiments.obstacle_fields import CORRIDOR_M, GOAL, START, random_field
from rotorswarm.experiments.obstacles import (
    OBSTACLE_GOAL,
    OBSTACLE_START,
    AddedBox,
    ObstacleRun,
    fly_run,
    obstacle_outcome,
    obstacle_scenarios,
    shortest_length,
)
from rotorswarm.mpc.condensed import condensed, double_integrator
from rotorswarm.mpc.guide import GlobalGuide, shortest_clear_path
from rotorswarm.mpc.horizon import condensed_steps, long_steps, shift_plan
from rotorswarm.mpc.limits import OBSTACLE_LIMITS, OBSTACLE_WEIGHTS, ROUTE_STAGE_WEIGHT
from rotorswarm.mpc.obstacle_nlp import ObstacleNMPC
from rotorswarm.mpc.obstacles import AvoidanceSettings, Box, ObstacleMap, select_along
from rotorswarm.sim.metrics import obstacle_metrics, path_length, rotor_tip_radius
from rotorswarm.vehicle.airframe import load_airframe

S = AvoidanceSettings()


def test_the_growing_horizon_sees_beyond_a_second_with_twelve_steps():
    steps = long_steps(0.02, 12, 1.2)
    assert len(steps) == 12 and steps[:4] == (0.02,) * 4
    assert abs(sum(steps) - 1.2) < 1e-9 and sum(steps) >= 1.0
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(steps))  # growing
    # The condensed prediction is the model stepped with those steps.
    Psi, Phi = condensed_steps(steps)
    rng = np.random.default_rng(3)
    x0, a = rng.normal(size=2), rng.normal(size=12)
    x, xs = x0.copy(), []
    for h, ak in zip(steps, a, strict=True):
        A, B = double_integrator(h)
        x = A @ x + B * ak
        xs.append(x)
    np.testing.assert_allclose(Psi @ x0 + Phi @ a, np.concatenate(xs), atol=1e-12)
    # Equal steps give the thesis's matrices, and the warm start is the plan shifted by one step.
    np.testing.assert_allclose(condensed_steps((0.02,) * 12)[1], condensed(0.02, 12)[1], atol=1e-15)
    plan = rng.normal(size=(12, 3))
    np.testing.assert_array_equal(shift_plan(plan, (0.02,) * 12, 0.02), np.vstack([plan[1:], plan[-1:]]))
    with pytest.raises(ConfigError):
        long_steps(0.02, 12, 0.1)


@pytest.mark.parametrize("seed", range(4))
def test_sqp_reaches_the_ipopt_optimum_on_the_long_horizon_along_a_route(seed):
    """Per-step references and per-step fly-over floors, 1.2 s of growing steps: the same NLP for both."""
    rng = np.random.default_rng(100 + seed)
    m = ObstacleNMPC(limits=OBSTACLE_LIMITS, steps=long_steps(0.02, 12, 1.2), stage=ROUTE_STAGE_WEIGHT)
    boxes = tuple(
        Box((rng.uniform(-0.8, 0.8), rng.uniform(-1, 1)), (0.6, 0.6), rng.choice([0.6, 2.3])) for _ in range(2)
    )
    obs = ObstacleMap(boxes=boxes)
    guide = GlobalGuide(S, OBSTACLE_LIMITS)
    p0 = np.array([-1.9, rng.uniform(-0.4, 0.4), 1.0])
    while obs.clearance(p0) < 0.9:
        p0[0] -= 0.2
    route = guide.plan(obs, p0, np.array([2.0, 0.0, 1.0]))
    refs = route.references(p0 + [0.3, 0.0, 0.0], m.steps)
    xi0 = np.stack([p0, [rng.uniform(0.2, 1.2), rng.uniform(-0.3, 0.3), 0.0]], axis=1)
    sel = select_along(obs.nominal(), p0, refs[:, :, 0], S, route.ahead(np.array([0.25, 0.5, 0.75, 1.0])))
    assert sel.over.shape == (S.i_n, 12)
    ri = m.solve_ipopt(xi0, refs, sel)
    rs = m.solve_sqp(xi0, refs, sel, max_iter=30, tol=1e-10)
    assert ri.ok and rs.ok
    ci = m.cost(ri.plan, max(ri.slack, 0.0), xi0, refs)
    cs = m.cost(rs.plan, rs.slack, xi0, refs)
    assert abs(cs - ci) <= 1e-3 * max(1.0, abs(ci)), (ci, cs)
    assert m.violation(rs.plan, rs.slack, xi0, sel) <= 1e-9


def test_the_route_keeps_to_the_nmpcs_free_space_and_is_near_the_shortest():
    guide = GlobalGuide(S, OBSTACLE_LIMITS)
    for key, field in obstacle_scenarios().items():
        route = guide.plan(field, np.array(OBSTACLE_START), np.array(OBSTACLE_GOAL))
        np.testing.assert_allclose(route.points[0], OBSTACLE_START)
        np.testing.assert_allclose(route.points[-1], OBSTACLE_GOAL)
        pts = route.point(np.linspace(1.0, route.length - 1.0, 300))  # beyond the start's and goal's metre
        assert not guide.blocked_mask(field, pts).any(), key
        shortest = path_length(
            shortest_clear_path(field, np.array(OBSTACLE_START), np.array(OBSTACLE_GOAL), 0.45, OBSTACLE_LIMITS)
        )
        assert shortest <= route.length <= 1.2 * shortest, (key, route.length, shortest)
    # The route's references brake to rest at the goal.
    route = guide.plan(obstacle_scenarios()["2"], np.array(OBSTACLE_START), np.array(OBSTACLE_GOAL))
    steps = long_steps(0.02, 12, 1.2)
    for s in np.arange(0.0, route.length, 0.5):  # the projection follows the vehicle (in a window)
        refs = route.references(route.point(s), steps)
        assert np.linalg.norm(refs[0, :, 0] - route.point(s)) < 0.1
    refs = route.references(np.array(OBSTACLE_GOAL) - [0.01, 0, 0], steps)
    np.testing.assert_allclose(refs[-1, :, 0], OBSTACLE_GOAL, atol=1e-6)
    assert np.abs(refs[-1, :, 1]).max() < 1e-6


def test_shortest_clear_path_is_straight_in_free_space_and_bends_around_a_box():
    start, goal = np.array([-2.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0])
    free = shortest_clear_path(ObstacleMap(), start, goal, 0.45, OBSTACLE_LIMITS)
    assert abs(path_length(free) - 4.0) < 1e-9
    box = ObstacleMap(boxes=(Box((0.0, 0.0), (1.0, 1.0), 2.4),))  # too tall to fly over within the box
    path = shortest_clear_path(box, start, goal, 0.45, OBSTACLE_LIMITS)
    assert (
        box.clearance(np.array([p for p in np.linspace(path[:-1], path[1:], 20).reshape(-1, 3)])).min() >= 0.45 - 1e-9
    )
    # Around the corner at 0.45 m: a taut string is at least the polygon through (±0.95, 0) … bound it.
    assert 4.3 < path_length(path) < 4.9


def test_a_field_without_a_corridor_is_refused_saying_where():
    wall = ObstacleMap(boxes=(Box((0.0, 0.0), (0.6, 8.2), 2.3),))  # across the whole flight box
    with pytest.raises(ConfigError) as exc:
        GlobalGuide(S, OBSTACLE_LIMITS).plan(wall, np.array(OBSTACLE_START), np.array(OBSTACLE_GOAL))
    assert exc.value.field == "obstacles"
    # A gap of 1.2 m between two tall boxes: the vehicle's keep-out needs 1.6 m.
    gap = ObstacleMap(boxes=(Box((0.0, 2.6), (0.6, 4.0), 2.3), Box((0.0, -2.6), (0.6, 4.0), 2.3)))
    with pytest.raises(ConfigError, match=r"blocked near \(-?0\.\d\d, -?0\.\d\d") as exc:
        GlobalGuide(S, OBSTACLE_LIMITS).plan(gap, np.array(OBSTACLE_START), np.array(OBSTACLE_GOAL))
    assert "obstacle 0" in str(exc.value) and "obstacle 1" in str(exc.value) and "1.60 m" in str(exc.value)


def test_bad_fields_are_refused_by_a_scenario_file_before_flight():
    from rotorswarm.config import load_toml
    from rotorswarm.sim.scenario import builtin_scenario_dir, scenario_from_table

    base = load_toml(builtin_scenario_dir() / "obstacles.toml")
    cases = {
        "gap": [
            {"center_m": [0.0, 2.6], "size_m": [0.6, 4.0], "height_m": 2.3},
            {"center_m": [0.0, -2.6], "size_m": [0.6, 4.0], "height_m": 2.3},
        ],
        "goal": [{"center_m": [2.5, 0.85], "size_m": [0.6, 0.6], "height_m": 2.3}],  # 0.55 m from the goal
        "nan": [{"center_m": [0.0, 0.0], "size_m": [float("nan"), 0.6], "height_m": 2.3}],
        "zero": [{"center_m": [0.0, 0.0], "size_m": [0.6, 0.6], "height_m": 0.0}],
    }
    for name, boxes in cases.items():
        data = {**base, "obstacles": {"boxes": boxes}}
        with pytest.raises(ConfigError) as exc:
            scenario_from_table(data, f"{name}.toml")
        msg = str(exc.value)
        if name == "gap":
            assert exc.value.field == "obstacles" and "blocked near" in msg
        elif name == "goal":
            assert exc.value.field == "goal" and "keep-out" in msg
        else:
            assert "obstacles" in exc.value.field and (
                "size" in msg or "height" in msg or "finite" in msg or "nan" in msg.lower()
            )


def test_obstacle_metrics_define_reached_settled_and_tip_contact():
    t = np.arange(0.0, 10.0, 0.01)
    goal = np.array([2.0, 0.0, 1.0])
    # Along x to 2.12 (12 cm beyond the goal) by t = 5, back to the goal by t = 6, then rest.
    x = np.interp(t, [0.0, 5.0, 6.0, 10.0], [0.0, 2.12, 2.0, 2.0])
    p = np.column_stack([x, np.zeros_like(t), np.ones_like(t)])
    field = ObstacleMap(boxes=(Box((1.0, 1.0), (0.4, 0.4), 2.3),))
    m = obstacle_metrics(t, p, goal, field, 0.417, shortest_m=2.0)
    assert m["reached"] and m["settled"] and m["success"] and not m["tip_contact"]
    assert abs(m["overshoot_m"] - 0.12) < 1e-6
    assert abs(m["time_to_goal_s"] - t[np.flatnonzero(np.abs(x - 2.0) >= 0.1)[-1] + 1]) < 1e-9
    # Flown to 2.12, back to 2.1 (inside 10 cm), then the straight rest to the goal, 0.1 m: it ends where the
    # shortest path ends, so the ratio to a shortest path can never come out below 1 by stopping short.
    assert abs(m["path_length_m"] - (2.12 + 0.02 + 0.1)) < 0.01
    assert abs(m["path_ratio"] - m["path_length_m"] / 2.0) < 1e-12
    assert abs(m["min_clearance_m"] - 0.8) < 1e-6 and abs(m["min_tip_clearance_m"] - 0.383) < 1e-6
    # 20 cm beyond: reached, not settled; a pass through the goal without staying: not reached.
    x2 = np.interp(t, [0.0, 5.0, 6.0, 10.0], [0.0, 2.2, 2.0, 2.0])
    m2 = obstacle_metrics(t, np.column_stack([x2, 0 * t, 1 + 0 * t]), goal, field, 0.417)
    assert m2["reached"] and not m2["settled"] and not m2["success"]
    x3 = np.interp(t, [0.0, 5.0, 10.0], [0.0, 2.0, 3.0])
    assert not obstacle_metrics(t, np.column_stack([x3, 0 * t, 1 + 0 * t]), goal, field, 0.417)["reached"]
    # Passing 0.4 m from the box's face: the rotor tips (0.417 m) touch.
    p4 = np.column_stack([x, np.full_like(t, 1.0 - 0.2 - 0.4), np.ones_like(t)])
    assert obstacle_metrics(t, p4, goal + [0, -0.6, 0], field, 0.417)["tip_contact"]
    assert rotor_tip_radius(load_airframe("quadroxl")) == pytest.approx(0.29 + 0.127)


def test_random_fields_follow_their_rule():
    for seed in range(20):
        field, line = random_field(seed)
        assert 1 <= len(field.boxes) <= 8
        assert line.shape == (4, 2)
        ends = np.array([[*START[:2], 0.0], [*GOAL[:2], 0.0]])
        assert field.clearance(ends).min() >= 1.0
        for b in field.boxes:
            assert b.height == 2.3 or 0.4 <= b.height <= 1.2
        field.check_route(np.array(START), np.array(GOAL))
    assert random_field(7)[0] == random_field(7)[0]
    assert CORRIDOR_M >= 2 * (S.r_i + S.r_r)


def _fly(obstacles, seed, duration=16.0):
    f = Flight(
        "obstacle-mpc",
        "goal",
        0,
        seed=seed,
        duration=duration,
        conditions=CONDITIONS_CH4,
        start=OBSTACLE_START,
        goal=OBSTACLE_GOAL,
        obstacles=obstacles,
        controller_params={"solver": "sqp", **OBSTACLE_WEIGHTS},
    )
    _, info, log = fly_run(ObstacleRun(f))
    return info, log, obstacle_outcome(log, obstacles, np.array(OBSTACLE_GOAL))


@pytest.mark.slow
def test_a_box_added_in_flight_on_the_route_is_avoided_with_clearance():
    added = AddedBox(ObstacleMap(), Box((0.6, 0.0), (0.6, 0.6), 2.3), t0=2.0)
    info, log, o = _fly(added, 7100)
    print("added box:", o, info["obstacle_route_replans"])
    assert o["success"] and o["min_clearance_m"] >= S.face_clearance and o["final_distance_m"] < 0.1
    assert info["obstacle_route_replans"] >= 1 and info["obstacle_failed_solves"] == 0
    x_at_t0 = log["position"][np.argmin(np.abs(log["t"] - 2.0)), 0, 0]
    assert x_at_t0 < 0.6 - 1.0  # it appeared ahead of the vehicle, on its straight route


@pytest.mark.slow
def test_a_few_random_fields_are_flown_to_a_settled_stop():
    """Three of the benchmark's fields (benchmarks/bench_obstacle_fields.py flies 50)."""
    for seed in (0, 1, 2):
        field, _ = random_field(seed)
        _, _, o = _fly(field, 10_000 + seed, duration=18.0)
        ratio = o["path_length_m"] / shortest_length(field, START, GOAL)
        print(seed, o, ratio)
        assert o["success"] and ratio <= 1.5


def test_rotorswarm_fly_reports_the_obstacle_metrics():
    from rotorswarm.sim.fly import fly_scenario
    from rotorswarm.sim.scenario import load_scenario

    flown = fly_scenario(load_scenario("obstacles").with_duration(3.0), None, plots=False)
    m = flown.metrics
    assert m["obstacle_shortest_path_m"] > 4.9  # the start and the goal are 5 m apart, boxes between
    assert m["obstacle_min_tip_clearance_m"] > 0 and not m["obstacle_tip_contact"]
    assert not m["obstacle_reached"] and m["obstacle_final_distance_m"] > 0.5  # 3 s is too short to get there


def test_fly_reports_obstacle_metrics_and_plots_the_route(tmp_path):
    # `rotorswarm fly obstacles`: the summary table carries the obstacle columns (not the tracking RMSE to a
    # goal held from t = 0), info lists the global routes, and the top view draws the route and the goal.
    import matplotlib

    matplotlib.use("Agg")
    from rich.console import Console

    from rotorswarm.cli.render import OBSTACLE_COLUMNS, metrics_table
    from rotorswarm.sim.fly import fly_scenario
    from rotorswarm.sim.scenario import load_scenario

    flown = fly_scenario(load_scenario("obstacles"), tmp_path / "r")
    routes = flown.result.info["routes"]
    assert routes and routes[0]["t_s"] == 0.0
    pts = np.asarray(routes[0]["points_m"])
    assert pts.shape[1] == 3 and np.allclose(pts[-1], flown.result.log["target_position"][-1, 0], atol=1e-6)
    m = flown.metrics
    assert m["obstacle_reached"] and m["obstacle_path_ratio"] >= 1.0
    console = Console(width=300, record=True)
    console.print(metrics_table([m], "t"))
    text = console.export_text()
    for _, label, _, _ in OBSTACLE_COLUMNS:
        assert label in text, label
    assert "RMSE" not in text and "yes" in text
    assert (tmp_path / "r" / "top.png").stat().st_size > 0
    # The route is drawn inside the axes: draw it as plot_top does and read the line back.
    import matplotlib.pyplot as plt

    from rotorswarm.sim.plots import draw_routes_top, finish_top_view

    fig, ax = plt.subplots()
    draw_routes_top(ax, routes)
    p = flown.result.log["position"][:, 0]
    ax.plot(p[:, 0], p[:, 1], label="flown")
    finish_top_view(ax)
    fig.canvas.draw()
    (line,) = [ln for ln in ax.get_lines() if ln.get_label() == "global route"]
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    xs, ys = line.get_xdata(), line.get_ydata()
    assert x0 <= xs.min() and xs.max() <= x1 and y0 <= ys.min() and ys.max() <= y1
    plt.close(fig)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [7101, 7104, 7105])
def test_a_box_added_on_the_route_does_not_pin_the_vehicle(seed):
    """The seeds and box offsets that stalled before the second start (the vehicle pinned 0.65 m in front of the
    box for the rest of the flight, ε ≈ 0.47 m² at every step): reached, settled and clear of the box."""
    for dy in (-0.1, 0.1):
        added = AddedBox(ObstacleMap(), Box((0.6, dy), (0.6, 0.6), 2.3), t0=2.0)
        info, _, o = _fly(added, seed)
        print(seed, dy, o, info.get("obstacle_restarts"))
        assert o["success"] and o["min_clearance_m"] >= S.face_clearance, (seed, dy, o)
        assert info["obstacle_restarts"] >= 1


def test_a_local_optimum_through_a_new_obstacle_is_left_for_the_route_track():
    # One receding step recorded where the vehicle was pinned (seed 7101 at t = 8 s, before the second start:
    # tests/data/obstacle_pinned_step.npz): at rest 0.65 m in front of a box added at t = 2 s, the references
    # along the re-planned route round it, the warm start the previous plan, which runs into the box. From
    # that start alone the optimum had ε = 0.50 m² (it flew into the box). The vehicle stands inside two corner
    # discs, so ε cannot fall below that violation, R² − d² (0.14 m²); the step must come down to it, and
    # its plan must lead away from the box, with either solver.
    d = np.load(Path(__file__).parent / "data" / "obstacle_pinned_step.npz")
    assert float(d["slack"]) > 0.4  # what the recorded step gave
    nm = ObstacleNMPC(
        limits=OBSTACLE_LIMITS,
        input_weight=OBSTACLE_WEIGHTS["input_weight"],
        terminal=OBSTACLE_WEIGHTS["terminal_weight"],
        steps=tuple(d["steps"]),
        stage=ROUTE_STAGE_WEIGHT,
    )
    box = ObstacleMap(boxes=(Box((0.6, 0.0), (0.6, 0.6), 2.3),))
    xi0 = d["xi0"]
    for solver in ("sqp", "ipopt"):
        res, sel = nm.receding_solve(solver, xi0, d["target"], box, d["previous"], d["lookahead"])
        slots = sel.around[sel.around[:, 0] < 1e3]
        forced = float(np.max(slots[:, 2] ** 2 - np.sum((slots[:, :2] - xi0[:2, 0]) ** 2, axis=1)))
        assert sel.decision == "around" and 0.1 < forced < 0.2
        assert res.ok and res.slack <= forced + 0.01, (solver, res.slack, forced, nm.restarts)
        ends = nm._keepout_points(res.plan, xi0)
        assert box.clearance(np.column_stack([ends[:, :2], np.full(len(ends), 1.0)])).min() > 0.6  # never closer
    assert nm.restarts == 2
