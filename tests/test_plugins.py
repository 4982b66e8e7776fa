"""A toy controller and a toy shape registered from outside the package (tests/plugins/toy_plugin.py), flown
through the public API and through the command line, without editing package files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rotorswarm.control import CONTROLLERS, register_controller
from rotorswarm.errors import ConfigError
from rotorswarm.formation.specs import shape_names
from rotorswarm.plugins import load_plugin
from rotorswarm.sim.fly import fly_scenario
from rotorswarm.sim.scenario import load_scenario, scenario_from_table

HERE = Path(__file__).parent
PLUGIN = HERE / "plugins" / "toy_plugin.py"
FORMATION = HERE / "plugins" / "toy-formation.toml"


@pytest.fixture(scope="module")
def toy():
    module = load_plugin(str(PLUGIN))
    yield module
    # Leave the registries as the other test modules expect them.
    from rotorswarm.formation.specs import unregister_shape

    CONTROLLERS.remove("toy-pd")
    unregister_shape("toy-ellipse")
    del sys.modules[module.__name__]


def test_the_plugin_registers_its_controller_and_shape(toy):
    assert "toy-pd" in CONTROLLERS and CONTROLLERS["toy-pd"] is toy.ToyPD
    assert "toy-ellipse" in shape_names()
    assert load_plugin(str(PLUGIN)) is toy  # loading twice is loading once


def test_a_duplicate_name_is_refused(toy):
    with pytest.raises(ConfigError, match=r"toy-pd.*registered already"):
        register_controller("toy-pd", "again")(toy.ToyPD)
    with pytest.raises(ConfigError, match=r"geotrack.*registered already"):
        register_controller("geotrack", "a second GeoTrack")(toy.ToyPD)
    from rotorswarm.formation.specs import register_shape

    with pytest.raises(ConfigError, match="already registered"):
        register_shape(toy.TOY_ELLIPSE)


def test_the_toy_controller_flies_a_scenario_through_the_api(toy):
    sc = load_scenario("hover").with_controller("toy-pd")
    sc.duration = 4.0
    flown = fly_scenario(sc)
    assert flown.metrics["controller"] == "toy-pd"
    # A PD with these gains holds the hover within a few centimetres once settled.
    assert flown.metrics["max_error_m"] < 0.1
    assert np.isfinite(flown.result.log["thrust_cmd"]).all()


def test_the_toy_shape_flies_a_formation_through_the_api(toy):
    from rotorswarm.config import load_toml

    flown = fly_scenario(scenario_from_table(load_toml(FORMATION), source=FORMATION.name))
    m = flown.metrics
    assert m["converged"], m
    assert m["shape_error_m"] < 0.05 and m["balance_error"] < 0.03
    assert m["min_separation_m"] >= 0.6 - 0.02


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "ROTORSWARM_PLUGINS"}
    return subprocess.run(
        [sys.executable, "-m", "rotorswarm.cli", "--plugin", str(PLUGIN), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_toy_controller_and_shape_fly_through_the_cli(tmp_path):
    r = _cli("list", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "toy-pd" in r.stdout and "toy-ellipse" in r.stdout
    r = _cli(
        "fly",
        "hover",
        "--controller",
        "toy-pd",
        "--duration",
        "3",
        "--out",
        "pd",
        "--no-plots",
        "--quiet",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    m = json.loads((tmp_path / "pd" / "metrics.json").read_text())
    assert m["controller"] == "toy-pd" and m["max_error_m"] < 0.1
    r = _cli("fly", str(FORMATION), "--out", "ellipse", "--no-plots", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    m = json.loads((tmp_path / "ellipse" / "metrics.json").read_text())
    assert m["converged"] and m["shape_error_m"] < 0.05
    assert "shape error [cm]" in r.stdout  # the formation's table, units shown


def test_without_the_plugin_the_names_are_unknown(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "rotorswarm.cli", "fly", str(FORMATION), "--quiet"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={k: v for k, v in os.environ.items() if k != "ROTORSWARM_PLUGINS"},
    )
    assert r.returncode == 2
    assert "toy-ellipse" in r.stdout and "formation.shape.type" in r.stdout


def test_a_broken_plugin_is_refused_with_its_name(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("raise RuntimeError('boom')\n")
    with pytest.raises(ConfigError, match=r"bad\.py failed to load: RuntimeError: boom"):
        load_plugin(str(bad))
    with pytest.raises(ConfigError, match="no such file"):
        load_plugin(str(tmp_path / "missing.py"))
    with pytest.raises(ConfigError, match="cannot import"):
        load_plugin("no_such_module_anywhere")


def test_fly_builds_each_simulation_once_and_checks_every_combination_first(monkeypatch, tmp_path, capsys):
    import rotorswarm.sim.scenario as scenario
    from rotorswarm.cli import main

    built = []
    real = scenario.assemble
    monkeypatch.setattr(scenario, "assemble", lambda spec: built.append(spec.controller) or real(spec))
    assert main(["fly", "hover", "--duration", "0.2", "--quiet", "--no-plots"]) == 0
    assert built == ["geotrack"]  # loaded (checked) once, and that build is flown
    built.clear()
    # A bad combination is refused before anything flies: no results are written for the good one.
    code = main(["fly", "hover", "--controller", "pid", "--controller", "nope", "--out", str(tmp_path / "r")])
    assert code == 2 and "unknown controller 'nope'" in capsys.readouterr().out
    assert not (tmp_path / "r").exists()
