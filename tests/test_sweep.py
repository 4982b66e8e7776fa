"""Sweeps (rotorswarm.sweep): batched trials equal the same trials flown alone, resume after an
interrupt, failing trials recorded, bad input refused by name before anything flies."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from rotorswarm.cli import main
from rotorswarm.control.geotrack import GeoTrack
from rotorswarm.control.registry import CONTROLLERS, register_controller
from rotorswarm.errors import ConfigError
from rotorswarm.sensing.generators import VehicleGenerators
from rotorswarm.sim.scenario import build_simulation, load_scenario
from rotorswarm.sweep import load_sweep, run_sweep, sweep_from_table
from rotorswarm.sweep.batch import flight, fly
from rotorswarm.sweep.spec import Trial

ROOT = Path(__file__).resolve().parents[1]

if "test-flaky" not in CONTROLLERS:

    @register_controller("test-flaky", "GeoTrack that refuses to fly a vehicle that believes < 1 kg (tests)")
    @dataclass
    class Flaky(GeoTrack):
        def update(self, t, est, ref):
            if np.any(np.asarray(self.model.mass) < 1.0):
                raise RuntimeError("model mass below 1 kg")
            return super().update(t, est, ref)


def _trial(ctrl: str, seed: int, duration: float = 3.0, scenario: str = "circle", **params: float) -> Trial:
    return Trial(scenario, ctrl, "", duration, 1.0, tuple(sorted(params.items())), seed)


def test_vehicle_generators_give_each_row_its_own_stream():
    g = VehicleGenerators([7, 8], block=5)
    draws = [g.standard_normal((2, 3)), g.normal(0.0, 0.5, (2, 1)), g.standard_normal((2, 3))]
    for i, seed in enumerate([7, 8]):
        alone = np.random.default_rng(seed)
        expect = [alone.standard_normal((1, 3)), alone.normal(0.0, 0.5, (1, 1)), alone.standard_normal((1, 3))]
        for got, want in zip(draws, expect):
            np.testing.assert_array_equal(got[i : i + 1], want)
    with pytest.raises(ValueError, match="leading dimension 2"):
        g.standard_normal((3, 3))


@pytest.mark.parametrize("ctrl", ["robor+", "geotrack", "robor"])
def test_batched_trial_equals_the_same_trial_flown_alone(ctrl):
    # Realistic sensing (circle: motion capture + IMU), every per-trial parameter varied across the batch.
    trials = [
        _trial(ctrl, 3, mass_error=-0.2, wind_m_s=0.5, gust_m_s=1.0, sensor_noise_scale=1.0, com_offset_m=0.0),
        _trial(ctrl, 4, mass_error=0.1, wind_m_s=0.0, gust_m_s=0.0, sensor_noise_scale=2.0, com_offset_m=0.01),
        _trial(ctrl, 3, mass_error=0.0, wind_m_s=1.0, gust_m_s=2.0, sensor_noise_scale=0.5, com_offset_m=-0.01),
        _trial(ctrl, 5, mass_error=0.3, wind_m_s=-1.0, gust_m_s=0.0, sensor_noise_scale=1.0, com_offset_m=0.0),
    ]
    batched = fly(trials, timeseries=True)
    for t, row in zip(trials, batched):
        alone = fly([t], timeseries=True)[0]
        # The same numbers up to round-off: NumPy's matrix products may round an N-row stack differently
        # from one row (measured: below 1e-15 m here), nowhere near a different draw or model (~1e-3 m).
        np.testing.assert_allclose(row["error_m"], alone["error_m"], rtol=0, atol=1e-9)
        assert row["rmse_m"] == pytest.approx(alone["rmse_m"], rel=1e-9)
    # The trials differ from one another (the test is not comparing copies).
    assert len({r["rmse_m"] for r in batched}) == len(trials)


def test_batched_trial_with_per_vehicle_inertia_and_motor_lag_matches_alone():
    trials = [
        _trial("robor+", 1, inertia_error=-0.2, motor_lag_scale=1.5, mass_error=0.1),
        _trial("robor+", 2, inertia_error=0.3, motor_lag_scale=0.7, mass_error=-0.1),
    ]
    for t, row in zip(trials, fly(trials, timeseries=True)):
        alone = fly([t], timeseries=True)[0]
        # A per-vehicle inertia is applied row by row (einsum) instead of one matrix product: round-off only.
        np.testing.assert_allclose(row["error_m"], alone["error_m"], rtol=0, atol=1e-9)


def test_a_trial_alone_is_the_scenario_flown_by_rotorswarm_fly():
    t = _trial("robor+", 11, duration=2.0)
    spec, _ = flight([t])
    assert spec.seeds is None and spec.seed == 11  # an ordinary one-vehicle flight
    row = fly([t], timeseries=True)[0]
    res = build_simulation(load_scenario("circle").with_controller("robor+"), seed=11).run(2.0)
    err = np.linalg.norm(res.log["position"][:, 0] - res.log["target_position"][:, 0], axis=1)
    k = len(row["error_m"])
    np.testing.assert_allclose(row["t_s"], res.t[:k], atol=1e-12)
    np.testing.assert_array_equal(row["error_m"], err[:k])


def _spec(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "sweep.toml"
    p.write_text(text)
    return p


SMALL = """
name = "small"
mode = "grid"
controllers = ["geotrack", "robor+"]
scenarios = ["hover"]
seeds = 2
duration_s = 1.5
batch_size = 2
[parameters]
mass_error = {{ values = [-0.2, 0.0, 0.2] }}
{extra}
"""


def test_failing_trial_is_recorded_and_the_sweep_goes_on(tmp_path):
    # test-flaky raises for a vehicle that believes < 1 kg: the 1.605 kg quadrotor at −40 % (0.96 kg).
    text = SMALL.format(extra="").replace('["geotrack", "robor+"]', '["test-flaky"]').replace("batch_size = 2", "")
    p = _spec(tmp_path, text.replace("[-0.2, 0.0, 0.2]", "[-0.4, 0.0]"))
    run = run_sweep(load_sweep(p), tmp_path / "out", jobs=1)
    rows = pq.read_table(tmp_path / "out" / "trials.parquet").to_pylist()
    bad = [r for r in rows if r["status"] != "ok"]
    # The four trials flew as one batch; it failed, so its halves flew, then the failing half's trials alone.
    assert run.status == "complete" and run.failed == 2 == len(bad)
    assert all(r["mass_error"] == -0.4 and "model mass below 1 kg" in r["error"] for r in bad)
    assert all(r["rmse_m"] is None for r in bad)
    good = [r for r in rows if r["status"] == "ok"]
    assert len(good) == 2 and all(r["mass_error"] == 0.0 and np.isfinite(r["rmse_m"]) for r in good)


def _table_metric(out: Path) -> dict[str, float]:
    rows = pq.read_table(out / "trials.parquet").to_pylist()
    return {r["trial_id"]: r["rmse_m"] for r in rows}


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupt_keeps_finished_trials_and_a_rerun_resumes(tmp_path, sig):
    text = SMALL.format(extra="wind_m_s = [0.0, 1.0]").replace("batch_size = 2", "batch_size = 1")
    p = _spec(tmp_path, text.replace("duration_s = 1.5", "duration_s = 4.0"))  # long enough to interrupt
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "rotorswarm.cli", "sweep", str(p), "--out", str(out), "--jobs", "1", "--quiet"]
    # SIGINT at its default in the child even if this process inherited it ignored (started in the background).
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 120

        def some_trial_done() -> bool:  # a part written, or already merged into the table
            return bool(list((out / "parts").glob("part-*.parquet"))) or (out / "trials.parquet").exists()

        while proc.poll() is None and time.monotonic() < deadline and not some_trial_done():
            time.sleep(0.02)
        proc.send_signal(sig)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 130, proc.stdout.read()
    status = json.loads((out / "sweep.json").read_text())
    assert status["status"] == "partial" and not (out / "COMPLETE").exists()
    kept = _table_metric(out)
    assert 0 < len(kept) < 24 == status["total"]
    # The rerun flies only what is missing and completes the table.
    run = run_sweep(load_sweep(p), out, jobs=1)
    assert run.status == "complete" and run.skipped == len(kept) and run.flown == 24 - len(kept)
    assert (out / "COMPLETE").exists()
    final = _table_metric(out)
    assert len(final) == 24 and all(final[k] == v for k, v in kept.items())


def test_resumed_results_equal_a_fresh_run(tmp_path):
    spec = load_sweep(_spec(tmp_path, SMALL.format(extra="")))
    first = tmp_path / "a"
    run_sweep(spec, first, jobs=1)
    # Drop half the rows, as an interrupt would, and resume with two workers.
    table = pq.read_table(first / "trials.parquet")
    pq.write_table(table.slice(0, 5), first / "trials.parquet")
    (first / "COMPLETE").unlink()
    run = run_sweep(spec, first, jobs=2)
    assert run.skipped == 5 and run.flown == 7
    fresh = tmp_path / "b"
    run_sweep(spec, fresh, jobs=1)
    resumed, whole = _table_metric(first), _table_metric(fresh)
    # Other batches (two workers, half the trials) than the fresh run's: equal up to round-off.
    assert resumed.keys() == whole.keys()
    assert all(resumed[k] == pytest.approx(whole[k], rel=1e-9) for k in whole)


def test_results_table_has_units_and_parameters(tmp_path):
    spec = load_sweep(_spec(tmp_path, SMALL.format(extra="")))
    run_sweep(spec, tmp_path / "out", jobs=1)
    t = pq.read_table(tmp_path / "out" / "trials.parquet")
    assert t.num_rows == 12
    units = json.loads(t.schema.metadata[b"units"])
    assert units["rmse_m"] == "m" and units["wind_m_s"] == "m/s" and units["max_tilt_deg"] == "deg"
    assert t.schema.field("rmse_m").metadata[b"unit"] == b"m"
    assert sorted(set(t.column("mass_error").to_pylist())) == [-0.2, 0.0, 0.2]
    # The sweep in another folder is refused in this one.
    other = sweep_from_table({**_table(spec), "seeds": 3})
    with pytest.raises(ConfigError, match="another sweep"):
        run_sweep(other, tmp_path / "out", jobs=1)


def _table(spec) -> dict:
    return {
        "name": spec.name,
        "controllers": list(spec.controllers),
        "scenarios": list(spec.scenarios),
        "duration_s": spec.duration_s,
        "parameters": {"mass_error": list(spec.parameters["mass_error"])},
    }


BASE = {"name": "x", "controllers": ["geotrack"], "scenarios": ["hover"], "duration_s": 1.0}


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"colour": "red"}, "colour"),
        ({"parameters": {"mass_eror": [0.1]}}, "parameters.mass_eror"),
        ({"parameters": {"mass_error": {"min": 0.2, "max": 0.1, "steps": 3}}}, "parameters.mass_error"),
        ({"parameters": {"mass_error": {"values": []}}}, "parameters.mass_error.values"),
        ({"parameters": {"wind_m_s": {"min": 0.0, "max": 1.0, "steps": 10000}}, "seeds": 11}, "max_trials"),
        ({"parameters": {"mass_error": [5.0]}}, "parameters.mass_error.values[0]"),
        ({"controllers": ["nope"]}, "controllers"),
        ({"mode": "random"}, "draws"),
        ({"seeds": 0}, "seeds"),
    ],
)
def test_bad_sweep_input_names_the_field(change, field):
    with pytest.raises(ConfigError) as exc:
        sweep_from_table({**BASE, **change})
    assert exc.value.field == field


def test_cli_refuses_bad_input_in_one_line_before_anything_runs(tmp_path, capsys):
    p = _spec(tmp_path, 'name = "x"\ncontrollers = ["geotrack"]\nscenarios = ["hover"]\nmax_trials = 1\nseeds = 2\n')
    assert main(["sweep", str(p), "--out", str(tmp_path / "o1"), "--quiet"]) == 2
    err = capsys.readouterr().out.strip()
    assert "max_trials" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o1").exists()
    p = _spec(tmp_path, 'name = "x"\ncontrollers = ["geotrack"]\nscenarios = ["hover"]\nduration_s = 1.0\n')
    assert main(["sweep", str(p), "--out", str(tmp_path / "o2"), "--ray", "127.0.0.1:9", "--quiet"]) == 2
    err = capsys.readouterr().out.strip()
    assert "127.0.0.1:9" in err and "--ray" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o2").exists()


def test_cli_sweep_writes_table_summary_and_figures(tmp_path, capsys):
    p = _spec(tmp_path, SMALL.format(extra=""))
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--out", str(out), "--jobs", "1", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "geotrack" in text and "robor+" in text and "12 trials flown" in text
    rows = json.loads((out / "summary.json").read_text())
    levels = [r for r in rows if r["parameter"] == "mass_error" and r["controller"] == "robor+"]
    assert [r["level"] for r in levels] == [-0.2, 0.0, 0.2] and all(r["trials"] == 2 for r in levels)
    assert (out / "rmse_box.png").stat().st_size > 0 and (out / "rmse_vs_mass_error.png").exists()
    # A rerun of a complete sweep flies nothing.
    assert main(["sweep", str(p), "--out", str(out), "--jobs", "1", "--quiet", "--no-plots"]) == 0
    assert "0 trials flown, 12 already done" in capsys.readouterr().out


def test_example_sweep_file_is_valid():
    spec = load_sweep(ROOT / "examples" / "sweeps" / "mass-error.toml")
    assert spec.size() == 3 * 7 * 20
    assert os.path.basename(spec.source) == "mass-error.toml"


def test_batches_group_trials_by_structure():
    from rotorswarm.sweep.engine import batches

    robor = [_trial("robor+", s, duration=1.0, scenario="hover", mass_error=e) for s in (0, 1) for e in (-0.1, 0.1)]
    pid = [_trial("pid", s, duration=1.0, scenario="hover", mass_error=e) for s in (0, 1) for e in (-0.1, 0.1)]
    planned = [_trial("robor+", s, duration=1.0, scenario="waypoints-planner") for s in (0, 1)]
    got = batches(robor + pid + planned, batch_size=500)
    # robor+ takes a model per vehicle: one batch; pid one model for all: a batch per mass error; a
    # scenario re-planned online: each trial alone.
    assert sorted(len(b) for b in got) == [1, 1, 2, 2, 4]
    assert {t.controller for t in max(got, key=len)} == {"robor+"}
    assert all(len({t.values["mass_error"] for t in b}) == 1 for b in got if b[0].controller == "pid")
    # Two workers: a group is split so that both get a batch.
    assert sorted(len(b) for b in batches(robor, batch_size=500, workers=2)) == [2, 2]
