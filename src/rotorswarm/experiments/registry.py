"""The experiment registry: the one place an experiment is added, and what ``rotorswarm reproduce`` reads.

An experiment is one module of :mod:`rotorswarm.experiments` that registers an :class:`Experiment`: its
name, a one-line title, a ``run(out, quick=..., jobs=..., progress=...) -> metrics`` that flies its trials,
writes ``metrics.json`` and its figures to ``out``, and a ``rows(metrics)`` that gives the summary table's
rows (experiment, quantity, rotorswarm's figure, the thesis's — from :mod:`rotorswarm.experiments.thesis`).
Groups (``chapter3``) run several experiments into sub-folders and add a ``summary.md``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rotorswarm.errors import ConfigError

Row = tuple[str, str, str, str]  # experiment, quantity, rotorswarm, thesis
Progress = Callable[[int, int], None]  # (trials done, trials in all)


@dataclass(frozen=True)
class Experiment:
    """A reproduction of one of the thesis's experiments.

    Parameters
    ----------
    name : str
        The name ``rotorswarm reproduce NAME`` takes.
    section : str
        The thesis's section, e.g. ``"3.6.2"``: experiments are listed and grouped in this order.
    title : str
        One line for ``--help`` and the summary.
    run : callable
        ``run(out, quick=..., jobs=..., progress=...) -> metrics``: flies the trials and writes
        ``metrics.json`` and the figures to ``out``.
    rows : callable
        ``rows(metrics) -> [(experiment, quantity, rotorswarm, thesis), ...]``: the summary table's rows.
    group : str, optional
        A group (e.g. ``"chapter3"``) that runs this experiment with others.
    """

    name: str
    section: str  # the thesis's section, e.g. "3.6.2": experiments are listed and grouped in this order
    title: str
    run: Callable[..., dict[str, Any]]
    rows: Callable[[dict[str, Any]], list[Row]]
    group: str | None = None  # e.g. "chapter3": run together by ``reproduce chapter3``


EXPERIMENTS: dict[str, Experiment] = {}


def register_experiment(exp: Experiment) -> Experiment:
    """Register ``exp``; a name that is taken (by an experiment or a group) is refused.

    Parameters
    ----------
    exp : Experiment
        The experiment.

    Returns
    -------
    Experiment
        ``exp``.
    """
    if exp.name in EXPERIMENTS or exp.name in groups():
        raise ConfigError("experiment", f"an experiment named {exp.name!r} is registered already")
    EXPERIMENTS[exp.name] = exp
    return exp


def ordered() -> list[Experiment]:
    """Every registered experiment, in the thesis's order (by section)."""
    return sorted(EXPERIMENTS.values(), key=lambda e: tuple(int(x) for x in e.section.split(".") if x.isdigit()))


def groups() -> dict[str, list[str]]:
    """Group name → its experiments, in the thesis's order."""
    out: dict[str, list[str]] = {}
    for e in ordered():
        if e.group:
            out.setdefault(e.group, []).append(e.name)
    return out


def names() -> list[str]:
    """Every experiment and group, as ``rotorswarm reproduce`` accepts them."""
    return [*(e.name for e in ordered()), *groups()]


def members(name: str) -> list[str]:
    """The experiments that ``name`` (an experiment or a group) runs; unknown names are refused."""
    if name in EXPERIMENTS:
        return [name]
    if name in groups():
        return groups()[name]
    raise ConfigError("experiment", f"unknown experiment {name!r}; available: {', '.join(names())}")


def summary_rows(results: dict[str, dict[str, Any]]) -> list[Row]:
    """The summary table's rows for the metrics of each experiment run."""
    return [row for name, metrics in results.items() for row in EXPERIMENTS[name].rows(metrics)]


def summary_markdown(rows: list[Row]) -> str:
    """The rows as a Markdown table (``summary.md``)."""
    lines = ["# Reproduction", "", "| experiment | quantity | rotorswarm | thesis |", "|---|---|---|---|"]
    lines += [f"| {' | '.join(r)} |" for r in rows]
    return "\n".join(lines) + "\n"


def reproduce(
    name: str,
    out: Path,
    quick: bool = False,
    jobs: int | None = None,
    progress: Callable[[str], Progress | None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Run experiment or group ``name`` into ``out``; returns experiment name → metrics.

    ``progress(experiment)`` may return a ``(done, total)`` callback for that experiment's trials. A group
    writes each experiment to ``out/<experiment>``, then ``out/summary.md`` and ``out/metrics.json``.

    Parameters
    ----------
    name : str
        An experiment or a group (``rotorswarm reproduce --help`` lists them).
    out : Path
        The results folder.
    quick : bool
        Fewer or shorter trials (a smoke test, not the thesis's numbers).
    jobs : int, optional
        Worker processes for the trials (None: the experiment's default).
    progress : callable, optional
        See above.

    Returns
    -------
    dict
        Experiment name → its metrics.
    """
    from rotorswarm.sim.results import write_json

    todo = members(name)
    out = Path(out)
    res = {}
    for key in todo:
        where = out if todo == [name] else out / key
        res[key] = EXPERIMENTS[key].run(where, quick=quick, jobs=jobs, progress=progress(key) if progress else None)
    if todo == [name]:
        return res
    (out / "summary.md").write_text(summary_markdown(summary_rows(res)))
    write_json(res, out / "metrics.json")
    return res
