"""A corner of the robustness matrix (examples/sweeps/robustness.toml, docs/robustness.md) on every run:
the 30 g vehicle with 80 ms motors and a model 10 % light, and the 3 kg one, on the matrix's tasks, through
the sweep engine. RobOR+ loses nothing, tilts below 90°, and beats GeoTrack in every cell."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from rotorswarm.sweep import load_sweep, run_sweep

ROOT = Path(__file__).resolve().parents[1]


def test_robor_plus_flies_the_matrix_corner_and_beats_geotrack_in_every_cell(tmp_path):
    tasks = ", ".join(
        f'"{ROOT / "examples" / "robustness" / f}.toml"' for f in ("hover-wind", "circle", "eight", "dryden")
    )
    spec = tmp_path / "corner.toml"
    spec.write_text(
        f'name = "corner"\nmode = "grid"\ncontrollers = ["geotrack", "robor+"]\nscenarios = [{tasks}]\n'
        'airframes = ["crazyflie", "quad3kg"]\nseeds = 1\nduration_s = 9.0\nbatch_size = 100\n'
        "[parameters]\nmotor_lag_s = [0.08]\nmass_error = [-0.1]\n"
    )
    run = run_sweep(load_sweep(spec), tmp_path / "out", jobs=1)
    assert run.status == "complete" and run.failed == 0
    rows = pq.read_table(tmp_path / "out" / "trials.parquet").to_pylist()
    assert len(rows) == 2 * 4 * 2
    cells: dict[tuple, dict[str, dict]] = {}
    for r in rows:
        cells.setdefault((r["scenario"], r["airframe"]), {})[r["controller"]] = r
    for key, c in cells.items():
        plus, geo = c["robor+"], c["geotrack"]
        assert not plus["lost"] and plus["max_tilt_deg"] < 90.0, (key, plus)
        assert np.isfinite(plus["rmse_m"]) and plus["rmse_m"] <= geo["rmse_m"], (key, plus["rmse_m"], geo["rmse_m"])
