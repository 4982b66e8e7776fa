"""Metrics of a run, as the thesis defines them.

Waypoint RMSE (3.6, Exp. 2): the position error to the commanded waypoint, from 1 s after a new
waypoint is given until the next one is given; the RMSE of a trial pools all its windows.

A vehicle is *lost* (:func:`lost_at`) from the first logged instant at which it is on the ground
(z ≤ 0 m: the plant's ground stops it there, vehicle/dynamics.py) while its target is in the air, upside
down (tilt > 90°) or far from its target (more than ``LOST_DISTANCE_M`` = 5 m), if it is still so at the
end of the run: a vehicle that recovers (a flip that turns upright again) is not lost.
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
    on the ground with its target in the air, tilted beyond 90° or farther than ``far_m`` from the target at
    the last sample; the
    time is the start of the last stretch of samples in that condition.
    """
    if len(t) == 0:
        return None
    bad = (
        ((position[:, 2] <= 0.0) & (target[:, 2] > 0.1))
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


GOAL_RADIUS_M = 0.10
"""An obstacle flight has *reached* its goal when it stays within this distance of it to the end (m)."""
GOAL_HOLD_S = 1.0
"""… for at least this long before the end of the run (s)."""
OVERSHOOT_LIMIT_M = 0.15
"""A reached flight is *settled* when it overshot the goal by no more than this (m)."""


def rotor_tip_radius(airframe) -> float:
    """The radius (m) of the sphere about the centre that holds every rotor tip: the longest arm plus the
    propeller's radius, read from the propeller's name ("EPP 10x4.5": a 10-inch propeller, 0.127 m).

    Raises
    ------
    ValueError
        If the propeller's name does not start with its diameter in inches.
    """
    import re

    m = re.search(r"(\d+(?:\.\d+)?)\s*[xX×]", airframe.propeller)
    if m is None:
        raise ValueError(f"propeller {airframe.propeller!r}: no diameter in inches (like '10x4.5') in its name")
    arm = float(np.max(np.linalg.norm(airframe.rotor_positions[:, :2], axis=1)))
    return arm + 0.5 * 0.0254 * float(m.group(1))


def path_length(position: np.ndarray) -> float:
    """Length (m) of the polyline ``position (T, 3)``."""
    return float(np.sum(np.linalg.norm(np.diff(np.asarray(position, float), axis=0), axis=1)))


def obstacle_metrics(
    t: np.ndarray,
    position: np.ndarray,
    goal: np.ndarray,
    obstacles,
    tip_radius: float,
    shortest_m: float | None = None,
) -> dict[str, float | bool | None]:
    """The metrics of an obstacle flight of one vehicle (``position (T, 3)`` at times ``t``) to ``goal``.

    * ``reached``: the vehicle is within :data:`GOAL_RADIUS_M` of the goal from ``time_to_goal_s`` to the end,
      at least :data:`GOAL_HOLD_S`; ``final_distance_m`` at the last sample.
    * ``overshoot_m``: how far the vehicle went beyond the goal along its approach, the largest
      ``(p − goal)·u`` from the first time it came within 1 m of the goal, u the unit vector from there to
      the goal (0 if it never passed it, NaN if it never came within 1 m); ``settled``: reached, and an
      overshoot within :data:`OVERSHOOT_LIMIT_M`.
    * ``path_length_m``: flown from the start to ``time_to_goal_s`` plus the straight rest from there to the
      goal (< :data:`GOAL_RADIUS_M`), so that it ends where the shortest path does (the whole flight if
      not reached), and ``path_ratio`` to ``shortest_m``, the shortest path that keeps the same clearance
      (:func:`rotorswarm.mpc.guide.shortest_clear_path`), if given.
    * ``min_clearance_m``: from the vehicle's centre to the obstacle surfaces (``obstacles`` a map or
      ``t -> map``); ``min_tip_clearance_m``: that less ``tip_radius`` (:func:`rotor_tip_radius`), so
      ``tip_contact`` when it is ≤ 0 (the rotor tips may be anywhere on that sphere).
    * ``success``: settled without tip contact.
    """
    t = np.asarray(t, float)
    p = np.asarray(position, float)
    goal = np.asarray(goal, float)
    d = np.linalg.norm(p - goal, axis=1)
    outside = np.flatnonzero(d >= GOAL_RADIUS_M)
    k_in = 0 if len(outside) == 0 else int(outside[-1]) + 1
    reached = k_in < len(t) and float(t[-1] - t[k_in]) >= GOAL_HOLD_S - 1e-9
    t_goal = float(t[k_in]) if reached else None
    near = np.flatnonzero(d < 1.0)
    if len(near):
        k1 = int(near[0])
        u = (goal - p[k1]) / max(float(d[k1]), 1e-9)
        overshoot = max(0.0, float(np.max((p[k1:] - goal) @ u)))
    else:
        overshoot = float("nan")
    if callable(obstacles):
        clear = np.array([float(obstacles(tk).clearance(pk)) for tk, pk in zip(t, p, strict=True)])
    else:
        clear = np.asarray(obstacles.clearance(p), float)
    length = path_length(p[: k_in + 1]) + float(d[k_in]) if reached else path_length(p)
    min_clear = float(clear.min()) if len(clear) else float("inf")
    settled = bool(reached and overshoot <= OVERSHOOT_LIMIT_M)
    tip = min_clear - float(tip_radius)
    return {
        "reached": bool(reached),
        "settled": settled,
        "time_to_goal_s": t_goal,
        "final_distance_m": float(d[-1]),
        "overshoot_m": overshoot,
        "path_length_m": length,
        "shortest_path_m": None if shortest_m is None else float(shortest_m),
        "path_ratio": None if not shortest_m else length / float(shortest_m),
        "min_clearance_m": min_clear,
        "min_tip_clearance_m": tip,
        "tip_contact": bool(tip <= 0.0),
        "success": bool(settled and tip > 0.0),
    }


def obstacle_summary(result: SimResult, obstacles, goal: np.ndarray, airframe, vehicle: int = 0) -> dict:
    """:func:`obstacle_metrics` of a flown single-vehicle obstacle scenario, with the shortest path keeping
    ``r_r − 5 cm`` (:func:`rotorswarm.mpc.guide.shortest_clear_path`, in the obstacle-flight box) and the
    rotor-tip radius of ``airframe``; keys prefixed ``obstacle_`` (for ``rotorswarm fly``'s metrics)."""
    from rotorswarm.mpc.guide import shortest_clear_path
    from rotorswarm.mpc.limits import OBSTACLE_LIMITS
    from rotorswarm.mpc.obstacles import AvoidanceSettings

    p = result.log["position"][:, vehicle]
    start = p[0]
    field = obstacles(0.0) if callable(obstacles) else obstacles
    path = shortest_clear_path(
        field, start, np.asarray(goal, float), AvoidanceSettings().face_clearance, OBSTACLE_LIMITS
    )
    m = obstacle_metrics(
        result.t, p, goal, obstacles, rotor_tip_radius(airframe), None if path is None else path_length(path)
    )
    return {f"obstacle_{k}": v for k, v in m.items()}
