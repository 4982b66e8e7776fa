"""The experiment registry: one place per experiment, names refused twice, groups in the thesis's order, and
an experiment from outside the package run by ``rotorswarm reproduce`` like a built-in one."""

from __future__ import annotations

import json

import pytest

from rotorswarm.cli import main
from rotorswarm.errors import ConfigError
from rotorswarm.experiments import EXPERIMENTS, Experiment, groups, members, register_experiment, summary_markdown
from rotorswarm.experiments.registry import summary_rows
from rotorswarm.experiments.thesis import THESIS
from rotorswarm.sim.results import write_json


def test_built_in_experiments_and_the_chapter3_group():
    assert {"observer", "waypoint", "eight", "gusts", "mpc-square", "obstacles", "formations"} <= set(EXPERIMENTS)
    assert groups()["chapter3"] == ["observer", "waypoint", "eight", "gusts"]  # the thesis's order
    for name in EXPERIMENTS:
        assert name in THESIS, f"{name}: the thesis's numbers belong in experiments/thesis.py"


def test_names_are_refused_twice_and_unknown_names_are_named():
    with pytest.raises(ConfigError, match="registered already"):
        register_experiment(EXPERIMENTS["gusts"])
    with pytest.raises(ConfigError, match="registered already"):
        register_experiment(Experiment("chapter3", "0", "a group's name", lambda out, **kw: {}, lambda m: []))
    with pytest.raises(ConfigError, match="unknown experiment 'hover-dance'; available: observer"):
        members("hover-dance")


def test_an_experiment_from_outside_runs_through_the_cli(tmp_path, capsys):
    def run(out, quick=False, jobs=None, progress=None):
        m = {"answer": 42 if quick else 41}
        out.mkdir(parents=True, exist_ok=True)
        write_json(m, out / "metrics.json")
        if progress:
            progress(1, 1)
        return m

    exp = register_experiment(
        Experiment("toy-answer", "9.9", "a toy", run, lambda m: [("toy", "answer [-]", str(m["answer"]), "42")])
    )
    try:
        assert main(["reproduce", "toy-answer", "--out", str(tmp_path), "--quick", "--quiet"]) == 0
        assert json.loads((tmp_path / "metrics.json").read_text()) == {"answer": 42}
        out = capsys.readouterr().out
        assert "answer [-]" in out  # the row is rendered as text: units in brackets survive
        assert summary_rows({"toy-answer": {"answer": 1}}) == [("toy", "answer [-]", "1", "42")]
        assert "| toy | answer [-] | 1 | 42 |" in summary_markdown(summary_rows({"toy-answer": {"answer": 1}}))
    finally:
        del EXPERIMENTS[exp.name]
