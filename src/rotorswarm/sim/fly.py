"""Fly a scenario and keep its results: what ``rotorswarm fly`` and ``rotorswarm demo`` call.

:func:`fly_scenario` builds the scenario (through :mod:`rotorswarm.sim.assembly`), runs it, computes its
metrics — a single vehicle's tracking metrics (:func:`rotorswarm.sim.metrics.summarize`; with obstacles also
:func:`~rotorswarm.sim.metrics.obstacle_summary`) or, for a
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
    """A flown scenario: the run, its metrics and the files written (if any).

    Parameters
    ----------
    scenario : Scenario
        What was flown.
    result : SimResult
        The run's log and statistics.
    metrics : dict
        The run's metrics (``metrics.json``): tracking errors, or a formation's.
    paths : dict of str to Path
        The files written, by kind.
    """

    scenario: Scenario
    result: SimResult
    metrics: dict[str, Any]
    paths: dict[str, Path] = field(default_factory=dict)

    @property
    def interrupted(self) -> bool:
        """Whether Ctrl-C (or SIGTERM) stopped the run early."""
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
        if sc.obstacles is not None:  # path length against the shortest clear path, settling, clearance
            from rotorswarm.sim.metrics import obstacle_summary

            goal = result.log["target_position"][-1, 0]
            m.update(obstacle_summary(result, sc.obstacles, goal, sc.airframe))
    m.update({"scenario": sc.name, "controller": sc.controller})
    return m


def scene(sc: Scenario) -> tuple[Any, Any, float | None]:
    """What ``run.mcap`` and the plots draw besides the vehicles: the obstacles, a formation's shape and its
    altitude."""
    if sc.formation is not None:
        return sc.obstacles, sc.formation.shape, sc.formation.altitude
    return sc.obstacles, None, None


def fly_scenario(
    sc: Scenario,
    out: Path | None = None,
    plots: bool = True,
    progress: Callable[[float], None] | None = None,
    *,
    overwrite: bool = False,
    csv: bool = False,
    mcap: bool = True,
    formats: tuple[str, ...] = ("png",),
) -> Flown:
    """Fly ``sc`` for its duration; with ``out``, write the results folder there
    (:func:`rotorswarm.sim.results.write_results`: ``timeseries.parquet``, ``run.mcap`` unless ``mcap`` is
    False, ``timeseries.csv`` if ``csv``, ``metrics.json``, a self-contained ``scenario.json``, the plots in
    ``formats``, ``COMPLETE``). A non-empty ``out`` is refused before flying unless ``overwrite``.

    Ctrl-C (or SIGTERM turned into ``KeyboardInterrupt``) stops the run and keeps what was logged: the
    folder is written, marked ``"interrupted": true``, and ``Flown.interrupted`` is True. Ctrl-C while the
    results are written finishes the folder the same way and then raises ``KeyboardInterrupt``.

    Parameters
    ----------
    sc : Scenario
        The scenario (:func:`~rotorswarm.sim.scenario.load_scenario`).
    out : Path, optional
        The results folder; None writes nothing.
    plots : bool
        Write the plots too.
    progress : callable, optional
        ``progress(t)``: told the simulation time about every 0.1 s of wall time.
    overwrite : bool
        Write into a non-empty ``out``.
    csv : bool
        Also write ``timeseries.csv``.
    mcap : bool
        Write ``run.mcap``.
    formats : tuple of str
        The plots' file formats.

    Returns
    -------
    Flown
        The run, its metrics and the paths written.
    """
    from rotorswarm.sim.results import _plotter, check_out, scenario_table, write_results

    if out is not None:
        check_out(Path(out), overwrite)
        if plots:
            _plotter(formats)  # an unknown format is refused before flying, not after
    result = build_simulation(sc).run(sc.duration, progress=progress)
    if len(result.t):
        metrics = scenario_metrics(sc, result)
    else:  # stopped before the first log sample: nothing to measure, but the folder still says so
        metrics = {"scenario": sc.name, "controller": sc.controller, "interrupted": bool(result.info["interrupted"])}
    paths: dict[str, Path] = {}
    if out is not None:
        obstacles, shape, altitude = scene(sc)
        paths = write_results(
            result,
            metrics,
            scenario_table(sc),
            Path(out),
            plots,
            title=f"{sc.name} — {sc.controller}",
            overwrite=overwrite,
            csv=csv,
            mcap=mcap,
            formats=formats,
            obstacles=obstacles,
            shape=shape,
            altitude=altitude,
        )
    return Flown(sc, result, metrics, paths)
