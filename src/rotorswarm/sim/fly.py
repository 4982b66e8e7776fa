"""Fly a scenario and keep its results: what ``rotorswarm fly`` and ``rotorswarm demo`` call.

:func:`fly_scenario` builds the scenario (through :mod:`rotorswarm.sim.assembly`), runs it, computes its
metrics — a single vehicle's tracking metrics (:func:`rotorswarm.sim.metrics.summarize`) or, for a
``[formation]`` scenario, the formation's (:func:`rotorswarm.formation.metrics.formation_metrics`) — and
writes them with the time series and plots to ``out``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rotorswarm.sim.runner import SimResult
from rotorswarm.sim.scenario import Scenario, build_simulation


@dataclass
class Flown:
    """A flown scenario: the run, its metrics and the files written (if any)."""

    scenario: Scenario
    result: SimResult
    metrics: dict[str, Any]
    paths: dict[str, Path] = field(default_factory=dict)

    @property
    def interrupted(self) -> bool:
        return bool(self.result.info["interrupted"])


def scenario_metrics(sc: Scenario, result: SimResult) -> dict[str, Any]:
    """The metrics of a flown scenario (see the module docstring)."""
    if sc.formation is not None:
        from rotorswarm.sim.formation import formation_metrics

        m: dict[str, Any] = formation_metrics(sc.formation, result)
        m["realtime_factor"] = float(result.info["realtime_factor"])
        m["interrupted"] = bool(result.info["interrupted"])
    else:
        from rotorswarm.sim.metrics import summarize

        m = summarize(result, settle_s=sc.metrics.get("settle_s", 1.0))
    m.update({"scenario": sc.name, "controller": sc.controller})
    return m


def fly_scenario(
    sc: Scenario,
    out: Path | None = None,
    plots: bool = True,
    progress: Callable[[float], None] | None = None,
) -> Flown:
    """Fly ``sc`` for its duration; with ``out``, write ``timeseries.csv``, ``metrics.json``,
    ``scenario.json`` and the plots there. Ctrl-C stops the run and keeps what was logged."""
    from rotorswarm.sim.results import write_results

    result = build_simulation(sc).run(sc.duration, progress=progress)
    metrics = scenario_metrics(sc, result)
    paths: dict[str, Path] = {}
    if out is not None:
        paths = write_results(
            result,
            metrics,
            sc.table | {"controller": sc.controller},
            Path(out),
            plots,
            title=f"{sc.name} — {sc.controller}",
        )
    return Flown(sc, result, metrics, paths)
