"""Obstacle avoidance (4.26)–(4.30): geometry, valid obstacles, the two solvers, closed loop."""

import numpy as np
import pytest

from rotorswarm.control import make_controller
from rotorswarm.control.base import Reference, StateEstimate, VehicleModel
from rotorswarm.errors import ConfigError
from rotorswarm.experiments import obstacles as exp_obstacles
from rotorswarm.experiments.flights import CONDITIONS_CH4, Flight, run_flights
from rotorswarm.experiments.obstacles import (
    OBSTACLE_GOAL,
    OBSTACLE_START,
    PushedBox,
    obstacle_outcome,
    obstacle_scenarios,
)
from rotorswarm.mpc.guide import GlobalGuide
from rotorswarm.mpc.limits import OBSTACLE_LIMITS, OBSTACLE_WEIGHTS
from rotorswarm.mpc.obstacle_nlp import ObstacleNMPC
from rotorswarm.mpc.obstacle_planner import ObstaclePlanner
from rotorswarm.mpc.obstacles import FAR, AvoidanceSettings, Box, Cylinder, ObstacleMap, select_valid
from rotorswarm.mpc.result import SolveResult

S = AvoidanceSettings()


def test_box_nominal_obstacles_keep_the_vehicle_off_the_faces():
    """Outside every keep-out disc of the box's nominal obstacles, a point is at least r_r − 5 cm from the box."""
    box = Box((0.3, -0.2), (2.6, 0.7), 2.3)
    nom = ObstacleMap(boxes=(box,)).nominal(S.r_i, S.r_r)
    assert len(nom) > 4  # corners plus points along the long edges
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-3, 3.5, 20000), rng.uniform(-3, 3, 20000), np.full(20000, 1.0)])
    d_disc = np.min(
        np.hypot(pts[:, None, 0] - nom[None, :, 0], pts[:, None, 1] - nom[None, :, 1]) - (nom[:, 2] + S.r_r), axis=1
    )
    outside = d_disc >= 0
    assert outside.sum() > 1000
    assert box.distance(pts[outside]).min() >= S.r_r - 0.05


def test_valid_obstacle_selection_and_decision():
    start, goal = np.array([-2.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0])
    tall = ObstacleMap(boxes=(Box((0.0, 0.0), (0.6, 0.6), 2.3),)).nominal()
    short = ObstacleMap(boxes=(Box((0.0, 0.0), (0.6, 0.6), 0.6),)).nominal()
    off = ObstacleMap(boxes=(Box((0.0, 2.5), (0.6, 0.6), 2.3),)).nominal()
    behind = ObstacleMap(boxes=(Box((-3.5, 0.0), (0.4, 0.4), 2.3),)).nominal()
    s1 = select_valid(tall, start, goal, S)
    assert s1.decision == "around" and (s1.around[:, 0] < FAR / 2).sum() == 4 and (s1.over < -FAR / 2).all()
    s2 = select_valid(short, start, goal, S)
    assert s2.decision == "over" and np.isclose(s2.over.max(), 0.6 + S.dh_safe)
    assert select_valid(off, start, goal, S).decision == "none"
    assert select_valid(behind, start, goal, S).decision == "none"
    # A short box under a flight line already high above it does not block (δ_i ≥ δh_safe).
    assert select_valid(short, np.array([-2.0, 0, 1.3]), np.array([2.0, 0, 1.3]), S).decision == "none"
    for sel in (s1, s2):  # the structure never changes
        assert sel.around.shape == (S.i_n, 3) and sel.over.shape == (S.i_n,)


@pytest.mark.parametrize("seed", range(6))
def test_sqp_reaches_the_ipopt_optimum(seed):
    """The fast path (sequential convex programming with DAQP) against IPOPT on the same NLP."""
    rng = np.random.default_rng(seed)
    m = ObstacleNMPC(limits=OBSTACLE_LIMITS)
    boxes = tuple(Box((rng.uniform(-1, 1), rng.uniform(-1, 1)), (0.6, 0.6), rng.choice([0.6, 2.3])) for _ in range(2))
    obs = ObstacleMap(boxes=boxes)
    p0 = np.array([-1.9, rng.uniform(-0.5, 0.5), 1.0])
    while obs.clearance(p0) < 0.9:
        p0[0] -= 0.2
    xi0 = np.stack([p0, [rng.uniform(0, 1.2), rng.uniform(-0.3, 0.3), 0.0]], axis=1)
    tgt = np.array([[2.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    sel = select_valid(obs.nominal(), p0, tgt[:, 0], S)
    ri = m.solve_ipopt(xi0, tgt, sel)
    rs = m.solve_sqp(xi0, tgt, sel, max_iter=30, tol=1e-10)
    assert ri.ok and rs.ok and ri.status == rs.status == "optimal"
    ci = m.cost(ri.plan, ri.slack, xi0, tgt)
    cs = m.cost(rs.plan, rs.slack, xi0, tgt)
    assert abs(cs - ci) <= 1e-3 * max(1.0, abs(ci)), (ci, cs)
    assert m.violation(rs.plan, rs.slack, xi0, sel) <= 1e-9


def test_bad_obstacles_are_refused_before_flight():
    with pytest.raises(ConfigError, match="size"):
        Box((0.0, 0.0), (0.0, 1.0), 1.0)
    with pytest.raises(ConfigError, match="finite"):
        Box((float("nan"), 0.0), (1.0, 1.0), 1.0)
    with pytest.raises(ConfigError, match="radius"):
        Cylinder((0.0, 0.0), -0.2, 1.0)
    obs = ObstacleMap(boxes=(Box((2.5, 0.0), (0.6, 0.6), 1.0),))
    with pytest.raises(ConfigError) as exc:
        obs.check_route(np.array(OBSTACLE_START), np.array(OBSTACLE_GOAL))
    assert exc.value.field == "goal"
    with pytest.raises(ConfigError) as exc:
        ObstacleMap(boxes=(Box((-2.5, 0.2), (0.6, 0.6), 1.0),)).check_route(
            np.array(OBSTACLE_START), np.array(OBSTACLE_GOAL)
        )
    assert exc.value.field == "start"
    with pytest.raises(ConfigError, match="solver"):
        make_controller("obstacle-mpc", VehicleModel(1.4, np.eye(3) * 0.03), 1, {"solver": "magic"})


def test_a_failed_solve_never_gives_a_nan_command():
    ctrl = make_controller(
        "obstacle-mpc",
        VehicleModel(1.4, np.diag([0.027, 0.026, 0.047])),
        1,
        {"solver": "sqp", "obstacles": lambda t: ObstacleMap(), "limits": OBSTACLE_LIMITS},
    )
    ctrl.nmpc.solve_sqp = lambda *a, **k: SolveResult.failed((12, 3), "infeasible")
    est = StateEstimate(np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]), np.eye(3)[None], np.zeros((1, 3)))
    for k in range(10):
        cmd = ctrl.safe_update(0.01 * k, est, Reference.hold(np.array([[2.0, 0.0, 1.0]])))
        ctrl.applied(0.01 * k, np.column_stack([cmd.thrust, cmd.torque]))  # the wrench sent (the observer needs it)
        assert np.isfinite(cmd.thrust).all() and np.isfinite(cmd.torque).all()
    assert ctrl.failures == 5  # 50 Hz MPC inside the 100 Hz loop
    assert ctrl.stats()["failed_solves"] == 5 and ctrl.stats()["solves"] == 0


def test_obstacle_mpc_refuses_several_vehicles():
    with pytest.raises(ConfigError) as exc:
        make_controller("obstacle-mpc", VehicleModel(1.4, np.eye(3) * 0.03), 3, {"solver": "sqp"})
    assert exc.value.field == "n" and "avoid each other" in str(exc.value)


def test_the_obstacle_planner_keeps_its_plan_when_a_solve_fails():
    """The planner's receding step: a feasible plan, then failed solves that keep it (counted, never NaN)."""
    from rotorswarm.trajectory import Planner, Waypoints

    obs = obstacle_scenarios()["2"]
    pl = ObstaclePlanner(Waypoints(np.array([OBSTACLE_GOAL]), 1.0), lambda t: obs, ObstacleNMPC(limits=OBSTACLE_LIMITS))
    assert isinstance(pl, Planner)
    est = StateEstimate(np.array([OBSTACLE_START]), np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 3)))
    assert pl.update(0.0, est)
    before = pl(0.1).position.copy()
    pl.nmpc.solve_sqp = lambda *a, **k: SolveResult.failed((12, 3), "infeasible")
    assert not pl.update(0.02, est) and not pl.update(0.04, est)
    np.testing.assert_array_equal(pl(0.1).position, before)
    assert pl.stats()["solves"] == 1 and pl.stats()["failed_solves"] == 2 and len(pl.decisions) == 3


def test_guide_routes_around_the_cup():
    g = GlobalGuide(S, OBSTACLE_LIMITS)
    route = g.route(obstacle_scenarios()["3"], np.array([-1.0, 0.0, 1.0]), np.array(OBSTACLE_GOAL))
    assert route is not None and len(route) >= 2
    pts = np.array(route)
    assert np.abs(pts[:, 1]).max() > 1.5  # it leaves the cup sideways
    np.testing.assert_allclose(pts[-1], OBSTACLE_GOAL, atol=0.1)


@pytest.mark.slow
def test_obstacle_scenarios_of_fig_4_5(tmp_path):
    """By the controller and by the NMPC as a planner before RobOR+: 1 and 2 reached (staying within 10 cm)
    and settled (overshoot ≤ 15 cm) on near-shortest paths, 3 stuck without a route and reached with one."""
    m = exp_obstacles.run(tmp_path, quick=True, solver="sqp")
    sc = m["scenarios"]
    print({k: (v["reached"], v["stuck"], round(v["min_clearance_m"], 3), v["decision"]) for k, v in sc.items()})
    for suffix in ("", "-planner"):
        for k in ("1", "2", "3-guided" if suffix == "" else "3-planner-guided"):
            name = k if suffix == "" or k.endswith("guided") else k + suffix
            v = sc[name]
            assert v["success"] and v["final_distance_m"] < 0.10 and v["overshoot_m"] <= 0.15, name
            assert v["min_clearance_m"] >= S.r_r - 0.05 and v["min_tip_clearance_m"] > 0.0, name
            assert v["path_ratio"] <= 1.2, name
        stuck = sc["3" + suffix]
        assert stuck["stuck"] and not stuck["reached"]
        assert sc["1" + suffix]["decision"].startswith("around") and "over" in sc["1" + suffix]["decision"]
        assert sc["2" + suffix]["decision"] == "over"
    assert all(v["obstacle_failed_solves"] == 0 for v in sc.values())
    assert (tmp_path / "fig4_5_top.png").stat().st_size > 0


@pytest.mark.slow
def test_a_box_pushed_into_the_flight_path_is_avoided():
    pushed = PushedBox(start=(1.0, 3.0), end=(1.0, 0.0), t0=0.5, t1=3.0)  # pushed at 1.2 m/s
    f = Flight(
        "obstacle-mpc",
        "goal",
        0,
        seed=7000,
        duration=16.0,
        conditions=CONDITIONS_CH4,
        start=OBSTACLE_START,
        goal=OBSTACLE_GOAL,
        obstacles=pushed,
        controller_params={"solver": "sqp", **OBSTACLE_WEIGHTS},
    )
    ((_, info, log),) = run_flights([f], jobs=1)
    o = obstacle_outcome(log, pushed, np.array(OBSTACLE_GOAL))
    print("pushed box:", o)
    assert o["reached"] and o["min_clearance_m"] >= S.r_r - 0.05
    assert o["success"] and info["obstacle_route_replans"] >= 1  # the route was re-planned around it
    # The box did arrive on the line while the vehicle was still before it.
    x_at_t3 = log["position"][np.argmin(np.abs(log["t"] - 3.0)), 0, 0]
    assert x_at_t3 < 1.0 - 0.3  # the vehicle was still before the box when it stopped on the line


@pytest.mark.slow
def test_obstacle_nmpc_as_a_planner_in_front_of_robor_plus():
    """Thesis 1.2 / 4.8: the obstacle NMPC generating the reference that RobOR+ tracks."""
    maps = obstacle_scenarios()
    f = Flight(
        "robor+",
        "goal-planned",
        0,
        seed=9000,
        duration=16.0,
        conditions=CONDITIONS_CH4,
        start=OBSTACLE_START,
        goal=OBSTACLE_GOAL,
        obstacles=maps["2"],
    )
    ((_, info, log),) = run_flights([f], jobs=1)
    o = obstacle_outcome(log, maps["2"], np.array(OBSTACLE_GOAL))
    assert o["reached"] and o["min_clearance_m"] >= S.r_r - 0.05
    assert o["settled"] and len(info["planner_route_m"]) >= 2  # along a route, by default
    assert info["planner_failed_solves"] == 0 and info["planner_solves"] > 500


def test_scenario_files_select_the_obstacle_planner_and_refuse_stray_obstacles(tmp_path):
    from rotorswarm.config import load_toml
    from rotorswarm.sim.scenario import build_simulation, builtin_scenario_dir, load_scenario, scenario_from_table

    sim = build_simulation(load_scenario("obstacles-planner"))
    assert isinstance(sim.trajectory, ObstaclePlanner) and sim.controller.name == "robor+"
    assert len(sim.trajectory.obstacles(0.0).boxes) == 3
    data = load_toml(builtin_scenario_dir() / "obstacles-planner.toml")
    del data["planner"]
    with pytest.raises(ConfigError) as exc:
        scenario_from_table(data, "x.toml")
    assert exc.value.field == "obstacles"
    data = load_toml(builtin_scenario_dir() / "obstacles.toml")
    data["reference"]["position_m"] = [1.1, -0.2, 0.3]  # inside the short box
    with pytest.raises(ConfigError) as exc:
        scenario_from_table(data, "x.toml")
    assert exc.value.field == "goal"
