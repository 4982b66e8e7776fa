"""Metrics of a run, as the thesis defines them.

Waypoint RMSE (3.6, Exp. 2): the position error to the commanded waypoint, from 1 s after a new
waypoint is given until the next one is given; the RMSE of a trial pools all its windows.

A vehicle is *lost* (:func:`lost_at`) from the first logged instant at which it is below the ground
(z < 0 m), upside down (tilt > 90°) or far from its target (more than ``LOST_DISTANCE_M`` = 5 m), if
it is still so at the end of the run: a vehicle that recovers (a flip that turns upright again) is not
lost. ``rotorswarm fly`` has no ground in its model, so a lost vehicle keeps falling; the flag says so.
"""

from __future__ import annotations

import itertools

import numpy as np

from rotorswarm.sim.runner import SimResult

LOST_DISTANCE_M = 5.0
"""How far from its target a vehicle is lost (m)."""
LOST_TILT_DEG = 90.0
"""Tilt beyond which a vehicle is upside down, hence lost if it stays so to the end (deg)."""


def rmse(err: np.ndarray) -> float:
    """Root-mean-square of the Euclidean norm of ``err`` rows; NaN if empty."""
    err = np.asarray(err, float)
    if err.size == 0:
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(err**2, axis=-1))))


def waypoint_windows(
    t: np.ndarray, switch_times: list[float], delay: float = 1.0, t_end: float | None = None
) -> list[np.ndarray]:
    """Boolean masks, one per waypoint, for ``switch + delay <= t < next switch``."""
    t_end = float(t[-1]) + 1e-9 if t_end is None else t_end
    edges = [*sorted(s for s in switch_times if s < t_end), t_end]
    return [(t >= a + delay) & (t < b) for a, b in itertools.pairwise(edges) if b > a + delay]


def waypoint_rmse(result: SimResult, vehicle: int = 0, delay: float = 1.0) -> tuple[float, list[float]]:
    """Pooled and per-window RMSE (m) of position against the reference position."""
    t = result.t
    err = result.log["position"][:, vehicle] - result.log["target_position"][:, vehicle]
    masks = waypoint_windows(t, result.switch_times, delay)
    per = [rmse(err[m]) for m in masks]
    pooled = rmse(err[np.any(masks, axis=0)]) if masks else float("nan")
    return pooled, per


def lost_at(
    t: np.ndarray, position: np.ndarray, target: np.ndarray, tilt_rad: np.ndarray, far_m: float = LOST_DISTANCE_M
) -> float | None:
    """The time (s) from which a vehicle is lost (see the module docstring), or None if it is not.

    ``position`` and ``target`` are ``(T, 3)``, ``tilt_rad`` ``(T,)``. Lost at the end of the run means
    below the ground, tilted beyond 90° or farther than ``far_m`` from the target at the last sample; the
    time is the start of the last stretch of samples in that condition.
    """
    if len(t) == 0:
        return None
    bad = (
        (position[:, 2] < 0.0)
        | (np.rad2deg(tilt_rad) > LOST_TILT_DEG)
        | (np.linalg.norm(position - target, axis=1) > far_m)
        | ~np.isfinite(position).all(axis=1)
    )
    if not bad[-1]:
        return None
    good = np.flatnonzero(~bad)
    return float(t[good[-1] + 1]) if len(good) else float(t[0])


def _max(x: np.ndarray) -> float:
    return float(np.max(x)) if len(x) else float("nan")


def summarize(result: SimResult, settle_s: float = 1.0, vehicle: int = 0) -> dict[str, float | int | bool | None]:
    """The standard metrics of a single-vehicle run; units are in the keys (``_m``, ``_deg``, ``_s``).

    ``max_error_m`` and ``max_tilt_deg`` are over the whole flight; ``settled_max_error_m`` and
    ``settled_max_tilt_deg`` from ``settle_s`` on (what ``max_error_m`` and ``max_tilt_deg`` were before).
    The RMSEs and steady values are after the settle window. ``lost`` and ``lost_at_s``: see
    :func:`lost_at`.
    """
    log = result.log
    t = log["t"]
    # Errors are against the target the user gave (the waypoint or path); with a planner in front of the
    # controller, ``tracking_rmse_m`` is against the planner's reference instead.
    err = log["position"][:, vehicle] - log["target_position"][:, vehicle]
    track = log["position"][:, vehicle] - log["ref_position"][:, vehicle]
    after = t >= settle_s
    last = t >= t[-1] - min(2.0, 0.25 * t[-1]) if len(t) else after
    pooled, per = waypoint_rmse(result, vehicle, delay=settle_s)
    eul = np.rad2deg(log["euler"][:, vehicle])
    info = result.info
    total = max(int(info["total_commands"]), 1)
    lost = lost_at(t, log["position"][:, vehicle], log["target_position"][:, vehicle], log["tilt"][:, vehicle])
    out: dict[str, float | int | bool | None] = {
        "rmse_m": rmse(err[after]),
        "tracking_rmse_m": rmse(track[after]),
        "waypoint_rmse_m": pooled if len(result.switch_times) > 1 else float("nan"),
        "max_error_m": _max(np.linalg.norm(err, axis=1)),
        "settled_max_error_m": _max(np.linalg.norm(err[after], axis=1)),
        "steady_offset_m": [float(v) for v in np.mean(err[last], axis=0)] if last.any() else [],
        "steady_roll_deg": float(np.mean(eul[last, 0])) if last.any() else float("nan"),
        "steady_pitch_deg": float(np.mean(eul[last, 1])) if last.any() else float("nan"),
        "steady_tilt_deg": float(np.rad2deg(np.mean(log["tilt"][last, vehicle]))) if last.any() else float("nan"),
        "max_tilt_deg": _max(np.rad2deg(log["tilt"][:, vehicle])),
        "settled_max_tilt_deg": _max(np.rad2deg(log["tilt"][after, vehicle])),
        "settle_s": float(settle_s),
        "lost": lost is not None,
        "lost_at_s": lost,
        "saturated_commands": int(info["saturated_commands"]),
        "saturation_fraction": int(info["saturated_commands"]) / total,
        "nonfinite_commands": int(info["nonfinite_commands"]),
        "sim_time_s": float(info["sim_time_s"]),
        "wall_time_s": float(info["wall_time_s"]),
        "realtime_factor": float(info["realtime_factor"]),
        "interrupted": bool(info["interrupted"]),
    }
    out["waypoint_rmse_per_window_m"] = per  # type: ignore[assignment]
    return out
