"""Monte-Carlo robustness sweeps: many trials of controllers × airframes × scenarios × disturbances × seeds.

:mod:`.spec` (the sweep file and its trials), :mod:`.batch` (trials flown as the vehicles of one
vectorised simulation), :mod:`.table` (the Parquet table, one row per trial), :mod:`.engine` (batches on
local workers or Ray, resumable), :mod:`.summary` (summary rows and figures). ``rotorswarm sweep``
(:mod:`rotorswarm.cli.sweep`) is the command; docs/sweeps.md the guide.
"""

from rotorswarm.sweep.engine import SweepRun, run_sweep
from rotorswarm.sweep.spec import PARAMETERS, SweepSpec, Trial, load_sweep, sweep_from_table

__all__ = ["PARAMETERS", "SweepRun", "SweepSpec", "Trial", "load_sweep", "run_sweep", "sweep_from_table"]
