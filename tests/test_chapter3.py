"""The chapter 3 experiments in the simulated thesis conditions: the "Must show" list of [robor].

These fly many closed-loop trials (the waypoint test is the full 39-trial run, about 30 s here).
"""

import json
import time

import numpy as np
import pytest

from rotorswarm.cli import main
from rotorswarm.experiments import eight, gusts, observer
from rotorswarm.experiments import waypoint as exp2

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def waypoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("waypoint")
    t0 = time.perf_counter()
    m = exp2.run(out)
    m["_wall_s"] = time.perf_counter() - t0
    m["_out"] = out
    return m


def test_waypoint_rmse_is_ordered_robor_plus_robor_geotrack(waypoint):
    mean = waypoint["mean_rmse_cm"]
    print("mean waypoint RMSE [cm]:", {k: round(v, 2) for k, v in mean.items()}, "thesis: 5.1, 13.9, 22.2")
    assert all(len(v) == 13 for v in waypoint["rmse_cm"].values())
    assert mean["robor+"] < mean["robor"] < mean["geotrack"]
    assert mean["robor+"] <= 0.35 * mean["geotrack"]


def test_robor_error_grows_as_the_battery_drains_and_robor_plus_does_not(waypoint):
    s = waypoint["rmse_slope_cm_per_trial"]
    print("RMSE slope [cm/trial]:", {k: round(v, 3) for k, v in s.items()})
    assert waypoint["motor_efficiency"][0] == 1.0 and waypoint["motor_efficiency"][-1] < 0.95
    assert s["robor"] > 0.0
    assert s["robor+"] <= 0.0 < s["robor"]


def test_waypoint_reproduction_writes_its_figures(waypoint):
    # Its wall time is measured by benchmarks/bench_robor.py (a timed unit test fails on a busy machine).
    print(f"39 waypoint trials took {waypoint['_wall_s']:.1f} s")
    out = waypoint["_out"]
    for name in ("metrics.json", "fig3_8_first_trial.png", "fig3_9_last_trial.png", "fig3_10_rmse_boxes.png"):
        assert (out / name).stat().st_size > 0
    assert waypoint["planner"]["failed_solves"] == 0


def test_eight_robor_plus_beats_geotrack_and_flies_large_tilts(tmp_path):
    m = eight.run(tmp_path, quick=True)
    fast = m["speed_1.5"]
    print("eight RMSE [cm] at 1.25 m/s:", m["mean_rmse_cm"], "at 1.5 m/s:", fast["mean_rmse_cm"])
    print("max tilt RobOR+ at 1.5 m/s:", fast["max_tilt_deg"]["robor+"], "needed:", fast["path_required_max_tilt_deg"])
    for block in (m, fast):
        assert block["mean_rmse_cm"]["robor+"] < block["mean_rmse_cm"]["geotrack"]
    # At the thesis's 1.25 m/s the corrected path (erratum 8) needs only about 29°; at 1.5 m/s it needs 42°.
    assert m["path_required_max_tilt_deg"] < 35.0 < fast["path_required_max_tilt_deg"]
    assert min(fast["max_tilt_deg"]["robor+"]) >= 35.0
    assert max(fast["rmse_cm"]["robor+"]) < 10.0  # flown stably: a few cm off the path at 42–45° of tilt


def test_gust_hover_rmse_is_at_most_3cm(tmp_path):
    m = gusts.run(tmp_path, quick=True)
    print("gust RMSE [cm]:", m["rmse_cm"]["robor+"])
    assert max(m["rmse_cm"]["robor+"]) <= 3.0


def test_observer_settles_within_5_percent(tmp_path):
    m = observer.run(tmp_path, quick=True)
    print("observer worst settled errors:", m["force_error_N"], "N,", m["torque_error_Nm"], "N m")
    for e, a in zip(m["per_step_force_error_N"], m["per_step_applied_force_N"], strict=True):
        assert e <= max(0.05 * a, 0.05)
    for e, a in zip(m["per_step_torque_error_Nm"], m["per_step_applied_torque_Nm"], strict=True):
        assert e <= max(0.05 * a, 0.005)
    assert m["within_tolerance"]
    # The steps were really applied: up to 4.35 N of weight and 0.099 N m of torque.
    assert max(m["per_step_applied_force_N"]) > 4.3 and max(m["per_step_applied_torque_Nm"]) > 0.09


def test_reproduce_cli_writes_metrics_and_refuses_unknown_names(tmp_path, capsys):
    assert main(["reproduce", "gusts", "--out", str(tmp_path / "g"), "--quick", "--quiet"]) == 0
    m = json.loads((tmp_path / "g" / "metrics.json").read_text())
    assert len(m["rmse_cm"]["robor+"]) == 2 and np.isfinite(m["rmse_cm"]["robor+"]).all()
    assert "gusts" in capsys.readouterr().out
    assert main(["reproduce", "hover-dance", "--out", str(tmp_path / "x")]) == 2
