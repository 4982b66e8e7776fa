"""Scenario files, the runner's bookkeeping, results on disk and the command line."""

import copy
import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from rotorswarm.cli import main
from rotorswarm.config import load_toml
from rotorswarm.errors import ConfigError
from rotorswarm.sim.metrics import waypoint_rmse, waypoint_windows
from rotorswarm.sim.scenario import (
    build_simulation,
    builtin_scenario_dir,
    list_scenarios,
    load_scenario,
    scenario_from_table,
)


def test_every_builtin_scenario_validates():
    names = list_scenarios()
    assert {"hover", "circle", "hover-mismatch", "waypoints", "gusts", "flip"} <= set(names)
    for n in names:
        load_scenario(n)


def _circle():
    return load_toml(builtin_scenario_dir() / "circle.toml")


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda t: t.pop("duration_s"), "duration_s"),
        (lambda t: t.__setitem__("duration_s", -2.0), "duration_s"),
        (lambda t: t.__setitem__("controller", "lqr"), "controller"),
        (lambda t: t.__setitem__("airframe", "quadroXXL"), "airframe"),
        (lambda t: t["reference"].__setitem__("radius_m", 0.0), "reference.radius_m"),
        (lambda t: t["reference"].__setitem__("type", "spiral"), "reference.type"),
        (lambda t: t["initial"].__setitem__("position_m", [0.0, float("nan"), 1.0]), "initial.position_m[1]"),
        (lambda t: t["sensing"].__setitem__("mode", "psychic"), "sensing.mode"),
        (
            lambda t: t.setdefault("disturbances", {}).setdefault("mismatch", {}).__setitem__("nominal_mass_kg", 0.0),
            "disturbances.mismatch.nominal_mass_kg",
        ),
        (lambda t: t.__setitem__("rates", {"control_hz": 5000.0}), "rates.control_hz"),
        (lambda t: t.__setitem__("controller_params", {"kx": [-1.0, 1.0, 1.0]}), "geotrack.kx"),
        (lambda t: t.__setitem__("wind", {}), "wind"),
    ],
)
def test_bad_scenarios_name_the_field(mutate, field):
    t = copy.deepcopy(_circle())
    mutate(t)
    with pytest.raises(ConfigError) as exc:
        scenario_from_table(t, source="mine.toml")
    assert exc.value.field == field, str(exc.value)


def test_waypoint_windows_follow_the_thesis_definition():
    t = np.arange(0, 20, 0.01)
    masks = waypoint_windows(t, [0.0, 5.0, 10.0, 15.0], delay=1.0)
    assert len(masks) == 4
    assert np.isclose(t[masks[1]].min(), 6.0) and t[masks[1]].max() < 10.0


def test_interrupted_run_keeps_what_was_logged(monkeypatch):
    sc = load_scenario("hover")
    sim = build_simulation(sc)
    calls = []

    def progress(t):
        calls.append(t)
        if t > 1.0:
            raise KeyboardInterrupt

    # Make every loop iteration look slow so that the progress callback fires at every step.
    clock = iter(np.arange(0, 1e6, 0.2))
    monkeypatch.setattr("rotorswarm.sim.runner.time.perf_counter", lambda: float(next(clock)))
    res = sim.run(5.0, progress=progress)
    assert res.info["interrupted"]
    assert 1.0 <= res.t[-1] < 1.1 and len(res.t) == round(res.t[-1] * 100) + 1
    assert np.isfinite(res.log["position"]).all()


def test_fly_writes_results_and_a_summary(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(
            [
                "fly",
                "hover",
                "--out",
                str(out),
                "--duration",
                "1.5",
                "--controller",
                "geotrack",
                "--controller",
                "pid",
            ]
        )
        == 0
    )
    for ctrl in ("geotrack", "pid"):
        m = json.loads((out / ctrl / "metrics.json").read_text())
        assert m["controller"] == ctrl and m["rmse_m"] < 0.01
        assert m["info"]["saturated_commands"] == 0
        ts = pq.read_table(out / ctrl / "timeseries.parquet")
        assert ts.column_names[:4] == ["t", "position_x", "position_y", "position_z"]
        assert ts.num_rows > 100
        assert (out / ctrl / "position.png").stat().st_size > 10_000
    text = capsys.readouterr().out
    assert "RMSE" in text and "geotrack" in text and "pid" in text


def test_fly_refuses_bad_input_with_a_message(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "x"\nairframe = "quadroxl"\ncontroller = "geotrack"\nduration_s = 1.0\n'
        '[reference]\ntype = "hover"\nposition_m = [0, 0]\n'
    )
    assert main(["fly", str(bad)]) == 2
    assert "reference.position_m: must be a list of 3 numbers" in capsys.readouterr().out
    assert main(["fly", "hover", "--controller", "nope"]) == 2
    assert main(["fly", "no-such-scenario"]) == 2


def test_waypoint_rmse_of_a_run():
    sc = load_scenario("waypoints")
    sc.duration = 7.0
    res = build_simulation(sc).run(sc.duration)
    pooled, per = waypoint_rmse(res)
    assert len(per) == 2 and np.isfinite(pooled)


@pytest.mark.parametrize("args", [["--help"], ["fly", "--help"], ["list", "--help"], ["demo", "--help"]])
def test_every_command_has_help(args):
    r = subprocess.run([sys.executable, "-m", "rotorswarm.cli", *args], capture_output=True, text=True)
    assert r.returncode == 0 and "usage:" in r.stdout


def test_list_shows_airframes_controllers_scenarios(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for word in ("quadroxl", "hexarotor", "geotrack", "pid", "circle", "hover-mismatch"):
        assert word in out
