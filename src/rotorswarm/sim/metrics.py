"""Metrics of a run, as the thesis defines them.

Waypoint RMSE (3.6, Exp. 2): the position error to the commanded waypoint, from 1 s after a new
waypoint is given until the next one is given; the RMSE of a trial pools all its windows.
"""

from __future__ import annotations

import itertools

import numpy as np

from rotorswarm.sim.runner import SimResult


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


def summarize(result: SimResult, settle_s: float = 1.0, vehicle: int = 0) -> dict[str, float | int | bool]:
    """The standard metrics of a single-vehicle run."""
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
    out: dict[str, float | int | bool] = {
        "rmse_m": rmse(err[after]),
        "tracking_rmse_m": rmse(track[after]),
        "waypoint_rmse_m": pooled if len(result.switch_times) > 1 else float("nan"),
        "max_error_m": float(np.max(np.linalg.norm(err[after], axis=1))) if after.any() else float("nan"),
        "steady_offset_m": [float(v) for v in np.mean(err[last], axis=0)] if last.any() else [],
        "steady_roll_deg": float(np.mean(eul[last, 0])) if last.any() else float("nan"),
        "steady_pitch_deg": float(np.mean(eul[last, 1])) if last.any() else float("nan"),
        "steady_tilt_deg": float(np.rad2deg(np.mean(log["tilt"][last, vehicle]))) if last.any() else float("nan"),
        "max_tilt_deg": float(np.rad2deg(np.max(log["tilt"][after, vehicle]))) if after.any() else float("nan"),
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
