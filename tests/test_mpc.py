"""Chapter 4 MPC position control: nominal, tube and robust (4.2)–(4.25)."""

import numpy as np
import pytest

from rotorswarm.control import make_controller
from rotorswarm.control.base import Reference, StateEstimate, VehicleModel
from rotorswarm.control.mpc import lqr_gain, tube_tightening
from rotorswarm.errors import ConfigError
from rotorswarm.experiments import mpc_square
from rotorswarm.mpc.condensed import condensed, double_integrator
from rotorswarm.mpc.limits import MPCLimits
from rotorswarm.mpc.linear import AxisMPC, BlockMPC

DT = 0.02


def test_condensed_model_is_4_3():
    A, B = double_integrator(DT)
    np.testing.assert_allclose(A, [[1, DT], [0, 1]])
    np.testing.assert_allclose(B, [DT * DT / 2, DT])
    Psi, Phi = condensed(DT, 12)
    rng = np.random.default_rng(1)
    x0, a = rng.normal(size=2), rng.normal(size=12)
    x, xs = x0.copy(), []
    for k in range(12):
        x = A @ x + B * a[k]
        xs.append(x)
    np.testing.assert_allclose(Psi @ x0 + Phi @ a, np.concatenate(xs), atol=1e-12)


def test_lqr_gain_makes_the_closed_loop_schur():
    A, B = double_integrator(DT)
    K = lqr_gain(DT, (60.0, 8.0), 1.0)
    assert np.max(np.abs(np.linalg.eigvals(A + np.outer(B, K)))) < 1.0


@pytest.mark.parametrize("w_max", [3.0 / 1.4, 4.0 / 1.4])
def test_tightened_constraints_hold_under_worst_case_disturbances(w_max):
    """Tube MPC (4.9)–(4.17): nominal MPC on the tightened boxes, u = ū + K(ξ − ξ̄); with any disturbance
    inside the assumed bound — here bang-bang sequences, including the one that drives the error along
    the position bound's worst direction — the true state and input never leave the original boxes."""
    A, B = double_integrator(DT)
    K = lqr_gain(DT, (60.0, 8.0), 1.0)
    tube = tube_tightening(DT, (float(K[0]), float(K[1])), w_max)
    p_lo, p_hi, v_max, a_max = -1.0, 1.0, 2.0, 12.0
    mpc = AxisMPC(DT, 12, 0.05, (60.0, 12.0))
    AK = A + np.outer(B, K)
    rng = np.random.default_rng(0)
    worst = 0.0
    for trial in range(6):
        xi = np.array([0.0, 0.0])
        nom = xi.copy()
        for k in range(500):
            target = np.array([p_hi if (k // 120) % 2 == 0 else p_lo, 0.0]) * 3.0  # beyond the box: presses on it
            res = mpc.solve(
                nom,
                np.clip(target, p_lo + tube.position, p_hi - tube.position),
                -a_max + tube.input,
                a_max - tube.input,
                p_lo + tube.position,
                p_hi - tube.position,
                v_max - tube.velocity,
            )
            assert res.ok and res.status == "optimal"
            a_bar = res.plan
            u = a_bar[0] + K @ (xi - nom)
            if trial == 0:  # worst case for the upper position bound: maximise e_p along (A_K)ᵀ
                c = np.array([1.0, 0.0])
                d = w_max * np.sign(B @ (np.linalg.matrix_power(AK, 3).T @ c)) if k % 240 < 120 else -w_max
            else:
                d = w_max * rng.choice([-1.0, 1.0]) if trial < 4 else w_max * np.sign(np.sin(k / (3 + trial)))
            xi = A @ xi + B * (u + d)
            nom = A @ nom + B * a_bar[0]
            assert p_lo - 1e-9 <= xi[0] <= p_hi + 1e-9, (trial, k, xi)
            assert abs(xi[1]) <= v_max + 1e-9 and abs(u) <= a_max + 1e-9
            worst = max(worst, abs(xi[0]))
    print(
        f"tube: tightening p {tube.position:.3f} m, v {tube.velocity:.3f} m/s, u {tube.input:.3f} m/s²; "
        f"worst |p| reached {worst:.3f} of 1.0"
    )
    assert worst > 0.9  # the bound was really pressed


def test_contradictory_mpc_limits_and_an_empty_tube_are_refused():
    m = VehicleModel(1.4, np.diag([0.027, 0.026, 0.047]))
    with pytest.raises(ConfigError, match="accel_min"):
        MPCLimits(accel_min=(5.0, -1.0, 2.0), accel_max=(1.0, 1.0, 18.0))
    with pytest.raises(ConfigError) as exc:
        make_controller("tube-mpc", m, 1, {"disturbance_box_N": (60.0, 60.0, 80.0)})
    assert exc.value.field == "tube-mpc.disturbance_box_N"
    with pytest.raises(ConfigError) as exc:
        make_controller("mpc", m, 1, {"horizon": 1})
    assert exc.value.field == "mpc.horizon"


MODEL = VehicleModel(1.4, np.diag([0.027, 0.026, 0.047]))
POS = np.array([[0.0, 0.0, 1.0], [1.0, -0.5, 1.5], [-1.0, 0.8, 0.7]])
VEL = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, -0.2], [-0.5, 0.4, 0.1]])


def _est(p: np.ndarray, v: np.ndarray) -> StateEstimate:
    return StateEstimate(p, v, np.tile(np.eye(3), (len(p), 1, 1)), np.zeros((len(p), 3)))


def _fly(ctrl, pos: np.ndarray, vel: np.ndarray, steps: int = 6) -> list[np.ndarray]:
    """The MPC's net accelerations over ``steps`` control steps (three MPC steps at 100/50 Hz)."""
    ref = Reference.hold(np.tile([0.5, 0.5, 1.2], (len(pos), 1)))
    out = []
    for k in range(steps):
        cmd = ctrl.safe_update(0.01 * k, _est(pos, vel), ref)
        ctrl.applied(0.01 * k, np.column_stack([cmd.thrust, cmd.torque]))  # the wrench sent (an observer needs it)
        assert np.isfinite(cmd.thrust).all() and np.isfinite(cmd.torque).all()
        out.append(ctrl.telemetry["mpc_accel"].copy())
    return out


@pytest.mark.parametrize("name", ["mpc", "tube-mpc", "robust-mpc"])
def test_the_mpc_family_controls_every_vehicle(name):
    """n = 3 at different states: each vehicle its own command; the first agrees with n = 1 bit for bit."""
    three = _fly(make_controller(name, MODEL, 3, {}), POS, VEL)
    one = _fly(make_controller(name, MODEL, 1, {}), POS[:1], VEL[:1])
    for a3, a1 in zip(three, one, strict=True):
        assert not np.allclose(a3[0], a3[1]) and not np.allclose(a3[0], a3[2]) and not np.allclose(a3[1], a3[2])
        np.testing.assert_array_equal(a3[0], a1[0])
    same = _fly(make_controller(name, MODEL, 3, {}), np.tile(POS[1], (3, 1)), np.tile(VEL[1], (3, 1)))
    alone = _fly(make_controller(name, MODEL, 1, {}), POS[1:2], VEL[1:2])
    for a3, a1 in zip(same, alone, strict=True):
        np.testing.assert_array_equal(a3, np.tile(a1, (3, 1)))


def test_a_failed_solve_falls_back_for_that_vehicle_only():
    """Vehicle 1 at 10 m/s (speed limit 3 m/s): its QP is infeasible, it brakes and its failures are counted,
    while vehicles 0 and 2 fly on their own plans as if alone."""
    vel = VEL.copy()
    vel[1] = [10.0, 0.0, 0.0]
    ctrl = make_controller("mpc", MODEL, 3, {})
    acc = _fly(ctrl, POS, vel)
    assert ctrl.failures == 3 and ctrl.solves == 6 and len(ctrl.solve_times) == 9
    assert all(a[1, 0] < 0 for a in acc)  # braking
    for i in (0, 2):
        alone = _fly(make_controller("mpc", MODEL, 1, {}), POS[i : i + 1], vel[i : i + 1])
        for a3, a1 in zip(acc, alone, strict=True):
            np.testing.assert_array_equal(a3[i], a1[0])


def test_solve_batch_screening_agrees_with_daqp():
    """The screened unconstrained optima of :meth:`BlockMPC.solve_batch` against DAQP, vehicle by vehicle."""
    axis = AxisMPC(DT, 12, 0.05, (60.0, 12.0))
    block = BlockMPC(axis, *MPCLimits().bounds(9.81))
    rng = np.random.default_rng(3)
    lo, hi = np.array([-2.0, -2.0, 0.5]), np.array([2.0, 2.0, 3.0])
    xi0 = np.stack([rng.uniform(lo, hi, (20, 3)), rng.uniform(-1, 1, (20, 3))], axis=2)
    target = np.stack([rng.uniform(2 * lo, 2 * hi, (20, 3)), np.zeros((20, 3))], axis=2)
    screened = block.solve_batch(xi0, target)
    exact = block.solve_batch(xi0, target, screen=False)
    assert {r.status for r in screened} >= {"unconstrained", "optimal"}  # both paths taken
    for s, e in zip(screened, exact, strict=True):
        assert s.ok and e.ok
        np.testing.assert_allclose(s.plan, e.plan, atol=1e-8)


def test_first_inputs_are_solve_batchs_first_plans_and_daqps():
    """The swarm's fast path :meth:`BlockMPC.first_inputs` gives ``solve_batch``'s ``plan[0]`` and ``ok``
    exactly, and DAQP's optimum to rounding, with unconstrained, constrained and failing vehicles, over
    a couple of hundred vehicles."""
    rng = np.random.default_rng(7)
    V = 197
    for axes in ((AxisMPC(DT, 15, 0.05, (0.0, 20.0)),) * 3, AxisMPC(DT, 12, 0.05, (60.0, 12.0))):
        block = BlockMPC(axes, *MPCLimits().bounds(9.81))
        lo, hi = np.array([-2.0, -2.0, 0.5]), np.array([2.0, 2.0, 3.0])
        xi0 = np.stack([rng.uniform(lo, hi, (V, 3)), rng.uniform(-1, 1, (V, 3))], axis=2)
        target = np.stack([rng.uniform(2 * lo, 2 * hi, (V, 3)), rng.uniform(-3, 3, (V, 3))], axis=2)
        xi0[:3, 1, 1] = 10.0  # too fast to stop inside the box: DAQP finds no solution
        first, ok = block.first_inputs(xi0, target)
        batch = block.solve_batch(xi0, target)
        exact = block.solve_batch(xi0, target, screen=False)
        statuses = {r.status for r in batch}
        assert {"unconstrained", "optimal", "infeasible"} <= statuses  # every path taken
        np.testing.assert_array_equal(ok, [r.ok for r in batch])
        np.testing.assert_array_equal(first, [r.plan[0] for r in batch])
        assert not ok[:3].any() and (first[:3] == 0).all()
        for f, e in zip(first[ok], np.array(exact)[ok], strict=True):
            np.testing.assert_allclose(f, e.plan[0], atol=1e-8)
        # The screen itself against its definition: x = −H⁻¹f with f of (4.4), inside = every constraint holds.
        plans, inside = block._screen(xi0, target)
        for v in range(V):
            free = xi0[v] @ block._PsiT
            f = np.einsum("am,amn->an", free - np.tile(target[v], (1, block.n)), block._PhiTW_T).ravel()
            x = -np.linalg.solve(block.H, f)
            np.testing.assert_allclose(plans[v], x.reshape(3, block.n).T, rtol=1e-9, atol=1e-9)
            states = block.A @ x + free.ravel()
            ok = (x <= block._u_hi + 1e-7).all() and (x >= block._u_lo - 1e-7).all()
            ok &= (states <= block._hi.ravel() + 1e-7).all() and (states >= block._lo.ravel() - 1e-7).all()
            strict = (x <= block._u_hi - 1e-7).all() and (x >= block._u_lo + 1e-7).all()
            strict &= (states <= block._hi.ravel() - 1e-7).all() and (states >= block._lo.ravel() + 1e-7).all()
            assert inside[v] == ok or ok != strict  # the same verdict, away from a bound's rounding
        assert inside.any() and not inside.all()


def test_an_infeasible_block_qp_is_a_failed_result_not_none():
    block = BlockMPC(AxisMPC(DT, 12, 0.05, (60.0, 12.0)), *MPCLimits().bounds(9.81))
    res = block.solve(np.array([[0.0, 10.0], [0.0, 0.0], [1.0, 0.0]]), np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]))
    assert not res.ok and res.status == "infeasible" and res.plan.shape == (12, 3) and np.isfinite(res.plan).all()


@pytest.mark.slow
def test_square_rmse_is_ordered_robust_tube_nominal(tmp_path):
    m = mpc_square.run(tmp_path)
    r = m["rmse_cm"]
    print("square RMSE [cm]:", r, "vertical offsets [cm]:", m["mean_vertical_offset_cm"])
    assert r["robust"] < r["tube"] < r["nominal"]
    assert m["mean_vertical_offset_cm"]["nominal"] <= -10.0  # the sag of the 200 g mismatch
    assert abs(m["mean_vertical_offset_cm"]["robust"]) < 2.0  # removed by the observer
    assert (tmp_path / "fig4_3_square.png").stat().st_size > 0
    assert all(v > 0 for v in m["tube_tightening"]["position_m"])
