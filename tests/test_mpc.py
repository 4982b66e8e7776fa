"""Chapter 4 MPC position control: nominal, tube and robust (4.2)–(4.25)."""

import numpy as np
import pytest

from rotorswarm.control import make_controller
from rotorswarm.control.base import VehicleModel
from rotorswarm.control.mpc import AxisMPC, condensed, double_integrator, lqr_gain, tube_tightening
from rotorswarm.errors import ConfigError
from rotorswarm.sim.experiments import exp_mpc_square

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
            a_bar = mpc.solve(
                nom,
                np.clip(target, p_lo + tube.position, p_hi - tube.position),
                -a_max + tube.input,
                a_max - tube.input,
                p_lo + tube.position,
                p_hi - tube.position,
                v_max - tube.velocity,
            )
            assert a_bar is not None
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
        from rotorswarm.control.mpc import MPCLimits

        MPCLimits(accel_min=(5.0, -1.0, 2.0), accel_max=(1.0, 1.0, 18.0))
    with pytest.raises(ConfigError) as exc:
        make_controller("tube-mpc", m, 1, {"disturbance_box_N": (60.0, 60.0, 80.0)})
    assert exc.value.field == "tube-mpc.disturbance_box_N"
    with pytest.raises(ConfigError) as exc:
        make_controller("mpc", m, 1, {"horizon": 1})
    assert exc.value.field == "mpc.horizon"


@pytest.mark.slow
def test_square_rmse_is_ordered_robust_tube_nominal(tmp_path):
    m = exp_mpc_square(tmp_path)
    r = m["rmse_cm"]
    print("square RMSE [cm]:", r, "vertical offsets [cm]:", m["mean_vertical_offset_cm"])
    assert r["robust"] < r["tube"] < r["nominal"]
    assert m["mean_vertical_offset_cm"]["nominal"] <= -10.0  # the sag of the 200 g mismatch
    assert abs(m["mean_vertical_offset_cm"]["robust"]) < 2.0  # removed by the observer
    assert (tmp_path / "fig4_3_square.png").stat().st_size > 0
    assert all(v > 0 for v in m["tube_tightening"]["position_m"])
