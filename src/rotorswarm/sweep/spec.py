"""A sweep's specification: what to vary and how, read from a TOML file and expanded into trials.

A sweep flies every combination of controllers × airframes × scenarios × seeds over either a grid of
the swept parameters (``mode = "grid"``: every combination of their values) or ``draws`` random points
(``mode = "random"``: each parameter drawn uniformly from ``[min, max]``, or from its ``values``, with
the generator seeded by ``seed``); each point is flown by every controller, airframe, scenario and seed,
so the controllers are compared on the same draws.

The swept parameters (:data:`PARAMETERS`) act on a scenario's flight (:mod:`rotorswarm.sim.scenario`):

* ``mass_error``: the controller's mass is the true mass × (1 + e) (replaces the scenario's nominal mass);
* ``inertia_error``: the controller's inertia is the true inertia × (1 + e) (replaces the scenario's);
* ``com_offset_m``: the centre of mass moves by this much along body x (added to the scenario's offset);
* ``wind_m_s``: a constant wind along world x (added to the scenario's);
* ``gust_m_s``: a gust along world y from 40 % to 70 % of the flight, 0.5 s ramps (added to the scenario's);
* ``motor_lag_scale``: the plant's motor time constant × s (an unmodelled lag: the controller's model keeps
  the airframe's);
* ``motor_lag_s``: the airframe's motor time constant set to this many seconds (0, the default: its own),
  in the plant and in the controller's model alike (the vehicle's motors, as its airframe file would give
  them), for one lag across airframes whose own lags differ;
* ``sensor_noise_scale``: motion-capture and IMU noise and biases × s (realistic sensing only).

Every trial has an id (:attr:`Trial.trial_id`), a hash of what it flies, so a rerun recognises finished
trials whatever the order of the sweep.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rotorswarm.config import load_toml
from rotorswarm.errors import ConfigError
from rotorswarm.schema import LIMITS, check_tree


@dataclass(frozen=True)
class Parameter:
    """A parameter a sweep can vary.

    Parameters
    ----------
    name : str
        Its name in the spec and the results table.
    unit : str
        Its unit (``1`` for a ratio).
    default : float
        Its value when not swept (no change to the scenario).
    low, high : float
        The values a spec may ask for.
    description : str
        What it changes.
    """

    name: str
    unit: str
    default: float
    low: float
    high: float
    description: str


PARAMETERS: dict[str, Parameter] = {
    p.name: p
    for p in (
        Parameter("mass_error", "1", 0.0, -0.9, 2.0, "controller's mass / true mass − 1"),
        Parameter("inertia_error", "1", 0.0, -0.9, 2.0, "controller's inertia / true inertia − 1"),
        Parameter("com_offset_m", "m", 0.0, -0.1, 0.1, "centre-of-mass offset along body x"),
        Parameter("wind_m_s", "m/s", 0.0, -15.0, 15.0, "constant wind along world x"),
        Parameter("gust_m_s", "m/s", 0.0, -15.0, 15.0, "gust along world y, 40–70 % of the flight"),
        Parameter("motor_lag_scale", "1", 1.0, 0.1, 10.0, "plant motor time constant × this"),
        Parameter("motor_lag_s", "s", 0.0, 0.0, 0.5, "airframe motor time constant set to this (0: its own)"),
        Parameter("sensor_noise_scale", "1", 1.0, 0.0, 20.0, "mocap and IMU noise × this"),
    )
}
"""The parameters a sweep varies, by name (see the module docstring)."""

MAX_TRIALS = 100_000
"""The default limit on a sweep's trials (``max_trials`` raises or lowers it)."""

_TOP = {
    "name",
    "description",
    "mode",
    "draws",
    "seed",
    "seeds",
    "controllers",
    "airframes",
    "scenarios",
    "duration_s",
    "settle_s",
    "batch_size",
    "max_trials",
    "timeseries",
    "parameters",
}


@dataclass(frozen=True)
class Trial:
    """One flight of a sweep: a scenario flown by a controller on an airframe with parameters and a seed.

    Parameters
    ----------
    scenario : str
        A built-in scenario's name or a scenario file's path.
    controller : str
        A registered controller.
    airframe : str
        A built-in airframe's name or an airframe file's path ("" for the scenario's own).
    duration : float
        Flight time (s).
    settle : float
        Metrics start this long after take-off (s).
    params : tuple of (str, float)
        The swept parameters' values, sorted by name (unswept ones take their default).
    seed : int
        Seeds the trial's random generator.
    """

    scenario: str
    controller: str
    airframe: str
    duration: float
    settle: float
    params: tuple[tuple[str, float], ...]
    seed: int

    @property
    def values(self) -> dict[str, float]:
        """Every parameter's value, swept or default."""
        out = {name: p.default for name, p in PARAMETERS.items()}
        out.update(dict(self.params))
        return out

    @property
    def trial_id(self) -> str:
        """A stable id: a hash of what the trial flies."""
        key = json.dumps(
            [self.scenario, self.controller, self.airframe, self.duration, self.settle, list(self.params), self.seed],
            sort_keys=True,
        )
        return hashlib.sha1(key.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class SweepSpec:
    """A parsed, validated sweep (see the module docstring; field names are the file's).

    Parameters
    ----------
    name : str
        The sweep's name.
    mode : str
        ``"grid"`` or ``"random"``.
    controllers, airframes, scenarios : tuple of str
        The structure axes (``airframes`` empty: each scenario's own).
    seeds : tuple of int
        The seeds every point is flown with.
    parameters : dict
        Parameter name → its grid values (grid), or ``("uniform", low, high)`` / ``("choice", values)`` (random).
    draws : int
        Random points (random mode).
    seed : int
        Seeds the random draw of the points.
    duration_s : float or None
        Flight time for every scenario (None: each scenario's).
    settle_s : float or None
        Metrics start (None: each scenario's ``[metrics] settle_s``, else 1 s).
    batch_size : int
        Trials per batched simulation (1: every trial alone).
    max_trials : int
        Refuse a sweep of more trials.
    timeseries : bool
        Also write each trial's position error time series.
    description : str
        One line about the sweep.
    source : str or None
        The file it came from.
    """

    name: str
    mode: str
    controllers: tuple[str, ...]
    airframes: tuple[str, ...]
    scenarios: tuple[str, ...]
    seeds: tuple[int, ...]
    parameters: dict[str, Any] = field(default_factory=dict)
    draws: int = 0
    seed: int = 0
    duration_s: float | None = None
    settle_s: float | None = None
    batch_size: int = 500
    max_trials: int = MAX_TRIALS
    timeseries: bool = False
    description: str = ""
    source: str | None = None

    def points(self) -> list[tuple[tuple[str, float], ...]]:
        """The parameter points: the grid's combinations, or the random draws (sorted by parameter name)."""
        names = sorted(self.parameters)
        if self.mode == "grid":
            return [tuple(zip(names, combo)) for combo in itertools.product(*(self.parameters[n] for n in names))]
        rng = np.random.default_rng(self.seed)
        out = []
        for _ in range(self.draws):
            point = []
            for n in names:
                kind, *args = self.parameters[n]
                if kind == "uniform":
                    v = float(rng.uniform(args[0], args[1]))
                else:
                    v = float(args[0][int(rng.integers(len(args[0])))])
                point.append((n, v))
            out.append(tuple(point))
        return out

    def size(self) -> int:
        """How many trials the sweep flies (without building them)."""
        n_points = self.draws if self.mode == "random" else math.prod(len(v) for v in self.parameters.values())
        n_air = max(len(self.airframes), 1)
        return n_points * len(self.controllers) * n_air * len(self.scenarios) * len(self.seeds)

    def trials(self) -> list[Trial]:
        """Every trial, in a fixed order (scenario, airframe, controller, point, seed)."""
        from rotorswarm.sim.scenario import load_scenario

        out = []
        for sc_name in self.scenarios:
            sc = load_scenario(sc_name)
            duration = float(self.duration_s if self.duration_s is not None else sc.duration)
            settle = float(self.settle_s if self.settle_s is not None else sc.metrics.get("settle_s", 1.0))
            for af in self.airframes or ("",):
                for ctrl in self.controllers:
                    for point in self.points():
                        for seed in self.seeds:
                            out.append(Trial(sc_name, ctrl, af, duration, settle, point, int(seed)))
        return out


def _err(field_name: str, msg: str, source: str | None) -> ConfigError:
    return ConfigError(field_name, msg, source)


def _number(value: Any, name: str, source: str | None) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise _err(name, f"must be a finite number, got {value!r}", source)
    return float(value)


def _integer(value: Any, name: str, source: str | None, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise _err(name, f"must be a whole number in [{low}, {high}], got {value!r}", source)
    return int(value)


def _names(value: Any, name: str, source: str | None) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise _err(name, f"must be a non-empty list of names, got {value!r}", source)
    return tuple(value)


def _parameter(name: str, raw: Any, mode: str, source: str | None) -> Any:
    where = f"parameters.{name}"
    if name not in PARAMETERS:
        raise _err(where, f"unknown parameter; known: {', '.join(PARAMETERS)}", source)
    p = PARAMETERS[name]

    def checked(v: Any, at: str) -> float:
        x = _number(v, at, source)
        if not p.low <= x <= p.high:
            raise _err(at, f"must lie in [{p.low:g}, {p.high:g}] ({p.unit}), got {x:g}", source)
        return x

    if isinstance(raw, list):
        raw = {"values": raw}
    if not isinstance(raw, dict):
        raise _err(where, f"must be a list of values or a table (values, or min/max/steps), got {raw!r}", source)
    unknown = set(raw) - {"values", "min", "max", "steps"}
    if unknown:
        raise _err(f"{where}.{sorted(unknown)[0]}", "unknown field (values, min, max, steps)", source)
    if "values" in raw:
        if set(raw) != {"values"}:
            raise _err(where, "give either values or min/max(/steps), not both", source)
        vals = raw["values"]
        if not isinstance(vals, list) or not vals:
            raise _err(f"{where}.values", "must be a non-empty list", source)
        vals = [checked(v, f"{where}.values[{i}]") for i, v in enumerate(vals)]
        return tuple(vals) if mode == "grid" else ("choice", tuple(vals))
    for key in ("min", "max"):
        if key not in raw:
            raise _err(f"{where}.{key}", "missing (or give values)", source)
    lo, hi = checked(raw["min"], f"{where}.min"), checked(raw["max"], f"{where}.max")
    if hi < lo:
        raise _err(where, f"empty range: max {hi:g} < min {lo:g}", source)
    if mode == "random":
        if "steps" in raw:
            raise _err(f"{where}.steps", "a random sweep draws from [min, max]; steps is for a grid", source)
        return ("uniform", lo, hi)
    if "steps" not in raw:
        raise _err(f"{where}.steps", "a grid over [min, max] needs steps (the number of values)", source)
    steps = _integer(raw["steps"], f"{where}.steps", source, 1, int(LIMITS["list_items"]))
    if steps > 1 and hi == lo:
        raise _err(where, f"empty range: min = max = {lo:g} with {steps} steps", source)
    return tuple(float(v) for v in np.linspace(lo, hi, steps))


def sweep_from_table(data: dict[str, Any], source: str | None = None) -> SweepSpec:
    """A sweep from its parsed TOML data, every field checked (unknown fields refused by name).

    Parameters
    ----------
    data : dict
        The sweep file's tables.
    source : str, optional
        Where it came from, for errors.

    Returns
    -------
    SweepSpec
    """
    from rotorswarm.control.registry import CONTROLLERS
    from rotorswarm.sim.scenario import load_scenario
    from rotorswarm.vehicle.airframe import load_airframe

    check_tree(data, source)
    for key in data:
        if key not in _TOP:
            raise _err(key, f"unknown field; known: {', '.join(sorted(_TOP))}", source)
    if "name" not in data or not isinstance(data["name"], str) or not data["name"]:
        raise _err("name", "missing: the sweep's name", source)
    mode = data.get("mode", "grid")
    if mode not in ("grid", "random"):
        raise _err("mode", f"must be 'grid' or 'random', got {mode!r}", source)
    controllers = _names(data.get("controllers"), "controllers", source)
    for c in controllers:
        if c not in CONTROLLERS:
            raise _err("controllers", f"unknown controller {c!r}; known: {', '.join(CONTROLLERS)}", source)
    scenarios = _names(data.get("scenarios"), "scenarios", source)
    for s in scenarios:
        try:
            sc = load_scenario(s)
        except ConfigError as exc:
            raise _err("scenarios", f"{s!r}: {exc}", source) from None
        if sc.formation is not None:
            raise _err("scenarios", f"{s!r} is a [formation] scenario; a sweep flies single-vehicle scenarios", source)
    airframes = _names(data["airframes"], "airframes", source) if "airframes" in data else ()
    for a in airframes:
        try:
            load_airframe(a)
        except ConfigError as exc:
            raise _err("airframes", f"{a!r}: {exc}", source) from None
    seeds_raw = data.get("seeds", 1)
    if isinstance(seeds_raw, int) and not isinstance(seeds_raw, bool):
        n_seeds = _integer(seeds_raw, "seeds", source, 1, int(LIMITS["list_items"]))
        seeds = tuple(range(n_seeds))
    elif isinstance(seeds_raw, list) and seeds_raw:
        seeds = tuple(_integer(s, f"seeds[{i}]", source, 0, int(LIMITS["seed"])) for i, s in enumerate(seeds_raw))
    else:
        raise _err("seeds", f"must be a count (>= 1) or a non-empty list of seeds, got {seeds_raw!r}", source)
    params_raw = data.get("parameters", {})
    if not isinstance(params_raw, dict):
        raise _err("parameters", "must be a table of parameter → values", source)
    parameters = {name: _parameter(name, raw, mode, source) for name, raw in params_raw.items()}
    draws = 0
    if mode == "random":
        if "draws" not in data:
            raise _err("draws", "a random sweep needs draws (the number of points)", source)
        draws = _integer(data["draws"], "draws", source, 1, 10**7)
    elif "draws" in data:
        raise _err("draws", "draws is for a random sweep (mode = 'random')", source)
    duration = None
    if "duration_s" in data:
        duration = _number(data["duration_s"], "duration_s", source)
        if not 0 < duration <= LIMITS["duration_s"]:
            raise _err("duration_s", f"must lie in (0, {LIMITS['duration_s']:g}] s, got {duration:g}", source)
    settle = None
    if "settle_s" in data:
        settle = _number(data["settle_s"], "settle_s", source)
        if settle < 0 or (duration is not None and settle >= duration):
            raise _err("settle_s", f"must lie in [0, duration_s), got {settle:g}", source)
    timeseries = data.get("timeseries", False)
    if not isinstance(timeseries, bool):
        raise _err("timeseries", f"must be true or false, got {timeseries!r}", source)
    spec = SweepSpec(
        name=data["name"],
        mode=mode,
        controllers=controllers,
        airframes=airframes,
        scenarios=scenarios,
        seeds=seeds,
        parameters=parameters,
        draws=draws,
        seed=_integer(data.get("seed", 0), "seed", source, 0, int(LIMITS["seed"])),
        duration_s=duration,
        settle_s=settle,
        batch_size=_integer(data.get("batch_size", 500), "batch_size", source, 1, 100_000),
        max_trials=_integer(data.get("max_trials", MAX_TRIALS), "max_trials", source, 1, 10**8),
        timeseries=timeseries,
        description=str(data.get("description", "")),
        source=source,
    )
    n = spec.size()
    if n > spec.max_trials:
        raise _err("max_trials", f"the sweep has {n} trials, more than the limit {spec.max_trials}", source)
    return spec


def load_sweep(path: str | Path) -> SweepSpec:
    """Read and check a sweep file.

    Parameters
    ----------
    path : str or Path
        The ``.toml`` file.

    Returns
    -------
    SweepSpec
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError("spec", f"no sweep file {p}")
    return sweep_from_table(load_toml(p), source=p.name)
