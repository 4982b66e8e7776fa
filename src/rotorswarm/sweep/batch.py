"""Trials batched into one vectorised simulation: each trial one vehicle, with its own draws and generator.

Trials that share a structure (:func:`batch_key`: scenario, controller, airframe, duration; and the
nominal model too for a controller that takes one model for all vehicles) are flown as the vehicles of
one :class:`~rotorswarm.sim.runner.Simulation`, built by the one assembly path
(:func:`~rotorswarm.sim.assembly.assemble`) from a :class:`~rotorswarm.sim.assembly.FlightSpec` whose
per-vehicle fields carry each trial's own values:

* ``seeds``: one generator per vehicle (:class:`~rotorswarm.sensing.generators.VehicleGenerators`), so
  vehicle ``i`` draws its sensor noise, IMU biases and turbulence exactly as trial ``i`` flown alone;
* ``mismatch``: per-vehicle nominal mass and inertia (for a controller with ``per_vehicle_model``:
  GeoTrack, backstepping, RobOR, RobOR+), and centre-of-mass offset;
* ``plant_airframes``: per-vehicle motor lag;
* the wind (constant and gust) and the sensor-noise fields as ``(N, 3)`` and ``(N, 1)`` arrays.

A parameter that is the same for every trial of a batch keeps the single flight's scalar form, so a
batched trial computes what the same trial flown alone (:func:`trial_flight`, an ordinary one-vehicle
:class:`FlightSpec` seeded with the trial's seed) computes; the tests check the two agree.

Metrics per trial (:data:`METRICS`) come from the states sampled at every control instant: position
error against the scenario's target, after ``settle_s``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

from rotorswarm.disturbance.mismatch import ModelMismatch
from rotorswarm.disturbance.wind import ConstantWind, Gust, WindField
from rotorswarm.geometry import tilt_angle
from rotorswarm.sim.assembly import FlightSpec, assemble
from rotorswarm.sim.metrics import LOST_DISTANCE_M, LOST_TILT_DEG
from rotorswarm.sim.runner import Disturbances
from rotorswarm.sweep.spec import Trial
from rotorswarm.trajectory import Planner

METRICS: dict[str, tuple[str, str]] = {
    "rmse_m": ("m", "RMSE of the position error to the target, after settle_s"),
    "max_error_m": ("m", "largest position error after settle_s"),
    "final_error_m": ("m", "position error at the end"),
    "max_tilt_deg": ("deg", "largest tilt after settle_s"),
    "lost": ("", "below ground, upside down or farther than 5 m from the target at the end"),
    "wall_time_s": ("s", "wall time of the trial's batch divided by its trials"),
}
"""Per-trial metrics: name → (unit, meaning)."""

GUST_WINDOW = (0.4, 0.7)
"""The gust of ``gust_m_s`` blows from 40 % to 70 % of the flight."""


def _scenario(trial: Trial):
    from rotorswarm.sim.scenario import load_scenario
    from rotorswarm.vehicle.airframe import load_airframe

    sc = load_scenario(trial.scenario)
    changes: dict[str, Any] = {"duration": trial.duration, "_checked": None, "_capacity_checked": None}
    if trial.airframe:
        changes["airframe"] = load_airframe(trial.airframe)
    lag = trial.values.get("motor_lag_s", 0.0)
    if lag:  # the vehicle's motors: its airframe says so, and the controller's model knows it
        af = changes.get("airframe", sc.airframe)
        changes["airframe"] = replace(af, motor=replace(af.motor, time_constant=float(lag)))
    if trial.controller != sc.controller:
        changes.update(controller=trial.controller, controller_params={})
    return replace(sc, **changes)


def batch_key(trial: Trial) -> tuple:
    """Trials with equal keys fly in one simulation (see the module docstring)."""
    from rotorswarm.control.registry import CONTROLLERS

    key: tuple = (trial.scenario, trial.controller, trial.airframe, trial.duration, trial.settle)
    key += (trial.values.get("motor_lag_s", 0.0),)  # the airframe's own motors (one model per batch)
    if not getattr(CONTROLLERS.entry(trial.controller).cls, "per_vehicle_model", False):
        v = trial.values
        key += (v["mass_error"], v["inertia_error"])
    return key


def _per_vehicle(values: list[float], batched: bool) -> float | np.ndarray:
    """One value (shared by every vehicle, the single flight's form) or an ``(N,)`` array."""
    if not batched or all(v == values[0] for v in values):
        return values[0]
    return np.asarray(values, float)


def flight(trials: list[Trial]) -> tuple[FlightSpec, float]:
    """The flight of ``trials`` as the vehicles of one simulation, and its settle time (s).

    One trial gives an ordinary one-vehicle :class:`FlightSpec` seeded with its seed (what the trial flown
    alone is); several give the batched flight (per-vehicle fields; see the module docstring).
    """
    first = trials[0]
    sc = _scenario(first)
    from rotorswarm.sim.scenario import flight_spec

    base = flight_spec(sc, first.seed)
    n = len(trials)
    batched = n > 1
    vals = [t.values for t in trials]
    af = base.airframe

    def col(name: str) -> float | np.ndarray:
        return _per_vehicle([v[name] for v in vals], batched)

    mm = base.mismatch
    nominal_mass: Any = mm.nominal_mass
    nominal_inertia: Any = mm.nominal_inertia
    if any(v["mass_error"] != 0.0 for v in vals):
        nominal_mass = af.mass * (1.0 + col("mass_error"))
    if any(v["inertia_error"] != 0.0 for v in vals):
        e = col("inertia_error")
        nominal_inertia = af.inertia * (1.0 + e) if np.ndim(e) == 0 else af.inertia[None] * (1.0 + e[:, None, None])
    com = np.asarray(mm.com_offset_m, float)
    dc = col("com_offset_m")
    if np.ndim(dc) == 0:
        com = com + np.array([dc, 0.0, 0.0])
    else:
        com = com[None, :] + np.stack([dc, np.zeros(n), np.zeros(n)], axis=1)
    mismatch = ModelMismatch(nominal_mass, nominal_inertia, com, mm.thrust_tilt_deg)

    plant_airframes = None
    own = af.motor.time_constant  # with motor_lag_s, already the airframe's (_scenario)
    lags = [own * v["motor_lag_scale"] for v in vals]  # the plant's: an unmodelled lag scales it
    if any(lag != own for lag in lags):
        plant_airframes = tuple(replace(af, motor=replace(af.motor, time_constant=lag)) for lag in lags)

    sensing = base.sensing
    noise = col("sensor_noise_scale")
    if np.ndim(noise) > 0 or noise != 1.0:
        s = noise if np.ndim(noise) == 0 else np.asarray(noise)[:, None]
        from rotorswarm.sensing.imu import IMU, NOISE_FIELDS

        imu = {k: sensing.imu_noise.get(k, getattr(IMU, k)) * s for k in NOISE_FIELDS}
        sensing = replace(
            sensing,
            position_noise_m=sensing.position_noise_m * s,
            attitude_noise_deg=sensing.attitude_noise_deg * s,
            imu_noise=imu,
        )

    wind = col("wind_m_s")
    gust = col("gust_m_s")
    duration = first.duration
    make_base = base.disturbances

    def disturbances(rng: Any) -> Disturbances:
        d = make_base(rng) if callable(make_base) else make_base or Disturbances()
        w = d.wind
        const = np.asarray(w.constant.velocity, float)
        if np.ndim(wind) == 0:
            const = const + np.array([wind, 0.0, 0.0]) if wind != 0.0 else const
        else:
            const = const[None, :] + np.stack([wind, np.zeros(n), np.zeros(n)], axis=1)
        gusts = tuple(w.gusts)
        if np.ndim(gust) > 0 or gust != 0.0:
            g = np.array([0.0, gust, 0.0]) if np.ndim(gust) == 0 else np.stack([np.zeros(n), gust, np.zeros(n)], 1)
            gusts += (Gust(GUST_WINDOW[0] * duration, GUST_WINDOW[1] * duration, g, 0.5),)
        turb = None if w.turbulence is None else w.turbulence.for_vehicles(n, rng)
        return replace(d, wind=WindField(ConstantWind(const), gusts, turb, n))

    start = np.broadcast_to(np.asarray(base.start, float), (n, 3)).copy() if batched else base.start
    spec = replace(
        base,
        start=start,
        mismatch=mismatch,
        plant_airframes=plant_airframes,
        sensing=sensing,
        disturbances=disturbances,
        seed=first.seed,
        seeds=tuple(t.seed for t in trials) if batched else None,
    )
    return spec, first.settle


def batchable(trial: Trial) -> bool:
    """False for a scenario whose reference is re-planned online (a planner plans for one vehicle)."""
    spec, _ = flight([trial])
    return not isinstance(spec.reference, Planner)


class _Recorder:
    """Position, target and tilt of every vehicle at each control instant (an ``after_control`` hook)."""

    def __init__(self, sim: Any, capacity: int) -> None:
        n = sim.plant.n
        self.sim = sim
        self.t = np.full(capacity, np.nan)
        self.err = np.full((capacity, n, 3), np.nan)
        self.tilt = np.full((capacity, n), np.nan)
        self.z = np.full((capacity, n), np.nan)
        self.i = 0

    def __call__(self, t: float) -> None:
        if self.i >= len(self.t):
            return
        sim, i = self.sim, self.i
        target = getattr(sim.trajectory, "target", None)
        ref = sim.reference.position if target is None else target(t).position
        p = sim.plant.position
        self.t[i] = t
        self.err[i] = p - ref
        self.tilt[i] = tilt_angle(sim.plant.attitude)
        self.z[i] = p[:, 2]
        self.i += 1


def _metrics(rec: _Recorder, settle: float) -> list[dict[str, Any]]:
    k = rec.i
    t, err, tilt, z = rec.t[:k], rec.err[:k], rec.tilt[:k], rec.z[:k]
    after = t >= settle
    dist = np.linalg.norm(err, axis=2)  # (T, N)
    out = []
    for j in range(err.shape[1]):
        d = dist[after, j]
        final = float(dist[-1, j]) if k else math.nan
        lost = bool(
            k
            and (
                z[-1, j] < 0.0
                or np.rad2deg(tilt[-1, j]) > LOST_TILT_DEG
                or final > LOST_DISTANCE_M
                or not math.isfinite(final)
            )
        )
        out.append(
            {
                "rmse_m": float(np.sqrt(np.mean(d**2))) if d.size else math.nan,
                "max_error_m": float(d.max()) if d.size else math.nan,
                "final_error_m": final,
                "max_tilt_deg": float(np.rad2deg(tilt[after, j].max())) if d.size else math.nan,
                "lost": lost,
            }
        )
    return out


def fly(trials: list[Trial], timeseries: bool = False) -> list[dict[str, Any]]:
    """Fly ``trials`` in one simulation; one result row per trial (metrics, and the error series if asked).

    Raises whatever the flight raises (a non-finite state, a controller's error); :func:`fly_rows` records it.
    """
    spec, settle = flight(trials)
    wall0 = time.perf_counter()
    sim = assemble(spec)
    duration = trials[0].duration
    capacity = int(duration * sim.controller.rate_hz) + 3
    rec = _Recorder(sim, capacity)
    sim.after_control.append(rec)
    sim.reset()
    sim.step(until=duration)  # ends before the controller at ``duration``: the last sample is one period earlier
    wall = (time.perf_counter() - wall0) / len(trials)
    rows = _metrics(rec, settle)
    for j, row in enumerate(rows):
        row["wall_time_s"] = wall
        if timeseries:
            row["t_s"] = rec.t[: rec.i].tolist()
            row["error_m"] = np.linalg.norm(rec.err[: rec.i, j], axis=1).tolist()
    return rows


def fly_rows(trials: list[Trial], timeseries: bool = False) -> list[dict[str, Any]]:
    """Fly a batch; if it fails, fly its two halves (and so on) until the failing trials fly alone.

    A batched trial gives what it gives alone, so the halves' results are the batch's; one failing trial
    among N costs about 2 log₂ N flights of shrinking batches.

    Returns one row per trial: ``trial_id``, ``status`` (``"ok"`` or ``"error"``), ``error`` and metrics.
    """
    try:
        rows = fly(trials, timeseries)
        return [{"trial_id": t.trial_id, "status": "ok", "error": "", **r} for t, r in zip(trials, rows)]
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        if len(trials) == 1:
            msg = f"{type(exc).__name__}: {exc}"
            return [{"trial_id": trials[0].trial_id, "status": "error", "error": msg}]
    half = len(trials) // 2
    return fly_rows(trials[:half], timeseries) + fly_rows(trials[half:], timeseries)
