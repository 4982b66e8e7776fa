"""How well N agents form a shape: the one definition of the formation's errors (thesis 5.4).

The simulation (:mod:`rotorswarm.experiments.formations`), the swarm's world process and the draw-and-fly
page all report these figures, so that the same positions give the same numbers everywhere:

* **shape error** (m): the largest distance of an agent from the shape. For a horizontal closed curve
  flown at an altitude it is ``hypot(horizontal distance from the curve, z − altitude)`` (the vertical error
  is counted once); otherwise (a sphere, a closed curve that is not horizontal: the altitude is ignored) the
  3D distance to the retraction r(x).
* **balance error**: for a closed curve, the spread of the neighbour gaps along the cycle relative to their
  mean, ``(max − min)/mean`` (:func:`~rotorswarm.formation.balancing.balance_error`), along the agents'
  physical order on the curve — over a run, their order at its last sample (the ring the formation ends
  in: the order repair re-takes a ring that is out of order, so an earlier order can be stale), unless the
  caller gives the cycle; for a 3D shape (complete graph),
  the largest net spacing push relative to the sum of its parts
  (:func:`~rotorswarm.formation.balancing.sphere_balance_error`; under ``spacing="riesz"`` the push of
  that potential, :func:`~rotorswarm.formation.spread.riesz_balance_error`).
* over a run: the balance is its mean over the trailing ``window_s`` (the vehicles' hover jitter moves the
  instantaneous figure by up to ±2 % on a sphere), and the formation has **converged** at the first sample
  from which both errors stay within ``shape_tol`` and ``balance_tol``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rotorswarm.formation.balancing import balance_error, cycle_neighbours, cycle_order, sphere_balance_error
from rotorswarm.formation.shapes import ClosedCurve, MovingShape, Shape
from rotorswarm.formation.spread import (
    DEFAULT_SPACING,
    DEFAULT_SPACING_S,
    riesz_balance_error,
    spacing_for,
    spread_ratio,
)

SHAPE_TOLERANCE_M = 0.05  # converged: shape error below 5 cm …
BALANCE_TOLERANCE = 0.03  # … and balance error below 3 %
BALANCE_WINDOW_S = 1.0  # the balance is judged as its mean over this trailing window


def uses_cycle(shape: Shape) -> bool:
    """True for a closed curve, also when it moves: its agents balance on the cycle graph (erratum 14)."""
    base = shape.shape if isinstance(shape, MovingShape) else shape
    return isinstance(base, ClosedCurve)


def holds_altitude(shape: Shape) -> bool:
    """True for a horizontal closed curve (a 2D shape, or 3D points all at one height), also when it moves:
    it is flown at an altitude. A closed curve that is not horizontal is flown in 3D, as a sphere is."""
    base = shape.shape if isinstance(shape, MovingShape) else shape
    return isinstance(base, ClosedCurve) and base.horizontal


def shape_at(shape: Shape, t: float) -> Shape:
    """The shape as it is at time ``t`` (a moving shape is evaluated; a fixed one returned as it is)."""
    return shape.at(t) if isinstance(shape, MovingShape) else shape


def agent_errors(shape: Shape, t: float, x: np.ndarray, altitude: float | None) -> np.ndarray:
    """Each agent's distance from ``shape`` at ``t`` (m), ``(N,)``: see the module docstring."""
    s = shape_at(shape, t)
    d = s.retract(x) - x
    if holds_altitude(shape) and altitude is not None:
        return np.hypot(np.linalg.norm(d[:, :2], axis=1), x[:, 2] - altitude)
    return np.linalg.norm(d, axis=1)


def cycle_of(shape: Shape, t: float, x: np.ndarray) -> np.ndarray:
    """The cycle graph's neighbours ``(N, 2)`` of agents at ``x`` on a closed curve: their order along it."""
    return cycle_neighbours(cycle_order(shape_at(shape, t), x))


def balance(
    shape: Shape,
    t: float,
    x: np.ndarray,
    neighbours: np.ndarray | None = None,
    spacing: str = DEFAULT_SPACING,
    spacing_s: float = DEFAULT_SPACING_S,
) -> float:
    """The balance error of ``x`` at ``t``; a closed curve's cycle is ``neighbours`` or the order of ``x``; a 3D
    shape's is judged by the potential its agents descend (``spacing``, ``spacing_s``)."""
    s = shape_at(shape, t)
    if uses_cycle(shape):
        nb = cycle_of(shape, t, x) if neighbours is None else neighbours
        return balance_error(s, x, nb)
    if spacing_for(spacing, s) == "riesz":
        return riesz_balance_error(s, x, spacing_s)
    return sphere_balance_error(s, x)


def formation_errors(
    shape: Shape,
    t: float,
    x: np.ndarray,
    altitude: float | None,
    neighbours: np.ndarray | None = None,
    spacing: str = DEFAULT_SPACING,
    spacing_s: float = DEFAULT_SPACING_S,
) -> tuple[float, float]:
    """(shape error in m, balance error) of positions ``x`` ``(N, 3)`` against ``shape`` at ``t``.

    Parameters
    ----------
    shape : Shape
        The target shape (a moving one is evaluated at ``t``).
    t : float
        The time (s).
    x : ndarray, shape (N, 3)
        The agents' positions (m).
    altitude : float or None
        The height (m) a 2D shape is flown at; None for a 3D shape.
    neighbours : ndarray, shape (N, 2), optional
        A closed curve's cycle graph; by default the agents' order along the curve.
    spacing, spacing_s : str, float
        The spacing potential a 3D shape's agents descend (``"best"``, the default, ``"thesis"`` or ``"riesz"``) and its exponent.

    Returns
    -------
    shape_error : float
        The largest distance of an agent from the shape (m); NaN for fewer than 2 agents.
    balance_error : float
        See the module docstring; NaN for fewer than 2 agents.
    """
    x = np.asarray(x, float)
    if len(x) < 2:
        return float("nan"), float("nan")
    return float(agent_errors(shape, t, x, altitude).max()), balance(shape, t, x, neighbours, spacing, spacing_s)


def min_separation(P: np.ndarray) -> float:
    """The smallest distance between two agents over positions ``(T, N, 3)`` or ``(N, 3)`` (m)."""
    P = np.asarray(P, float)
    if P.ndim == 2:
        P = P[None]
    n = P.shape[1]
    if n < 2:
        return float("nan")
    iu = np.triu_indices(n, 1)
    return float(np.linalg.norm(P[:, iu[0]] - P[:, iu[1]], axis=2).min())


def trailing_mean(t: np.ndarray, y: np.ndarray, window_s: float) -> np.ndarray:
    """The mean of ``y`` over the ``window_s`` seconds up to each sample (fewer at the start)."""
    c = np.concatenate([[0.0], np.cumsum(y)])
    lo = np.searchsorted(t, t - window_s, side="left")
    idx = np.arange(len(t))
    return (c[idx + 1] - c[lo]) / (idx + 1 - lo)


def _first_from_which(ok: np.ndarray) -> int | None:
    """The first index from which ``ok`` holds to the end, or None."""
    bad = np.flatnonzero(~ok)
    first = 0 if not len(bad) else int(bad[-1]) + 1
    return first if first < len(ok) else None


def formation_metrics(
    t: np.ndarray,
    P: np.ndarray,
    shape: Shape,
    altitude: float | None,
    neighbours: np.ndarray | None = None,
    obstacles: Any = None,
    shape_tol: float = SHAPE_TOLERANCE_M,
    balance_tol: float = BALANCE_TOLERANCE,
    window_s: float = BALANCE_WINDOW_S,
    final_s: float = 2.0,
    spacing: str = DEFAULT_SPACING,
    spacing_s: float = DEFAULT_SPACING_S,
) -> dict[str, Any]:
    """The formation over a run: positions ``P`` ``(T, N, 3)`` at times ``t`` against ``shape``.

    Returns whether and when it converged, the shape and balance errors over the last ``final_s`` (their
    largest values; the balance as its trailing mean, with the instantaneous peak beside it), the minimum
    separation, each agent's arrival time on the shape and their spread, and the clearance from
    ``obstacles`` (an :class:`~rotorswarm.mpc.obstacles.ObstacleMap`) if given.

    Parameters
    ----------
    t : ndarray, shape (T,)
        Sample times (s), increasing.
    P : ndarray, shape (T, N, 3)
        The agents' positions (m) at those times.
    shape : Shape
        The target shape.
    altitude : float or None
        The height (m) a 2D shape is flown at; None for a 3D shape.
    neighbours : ndarray, shape (N, 2), optional
        A closed curve's cycle graph; by default the agents' order along it at the last sample.
    obstacles : ObstacleMap, optional
        Obstacles whose clearance is reported.
    shape_tol : float
        Converged: shape error below this (m).
    balance_tol : float
        Converged: balance error below this.
    window_s : float
        The trailing window (s) the balance error is averaged over.
    final_s : float
        The final stretch (s) over which the errors are reported.
    spacing, spacing_s : str, float
        The spacing potential a 3D shape's agents descend (``"best"``, the default, ``"thesis"`` or ``"riesz"``) and its exponent:
        the balance is judged by it.

    Returns
    -------
    dict
        ``converged``, ``time_s``, ``shape_error_m``, ``balance_error``, ``balance_error_peak``,
        ``min_separation_m``, ``arrival_times_s``, ``arrival_spread_s``, ``min_obstacle_clearance_m``, and
        for a sphere ``spread_ratio``: the smallest angular separation of two agents over the best known for
        N (:func:`~rotorswarm.formation.spread.spread_ratio`; 1 at a best spread), its mean over the last
        ``final_s`` (None for other shapes, or N beyond the table).
    """
    t = np.asarray(t, float)
    P = np.asarray(P, float)
    n = P.shape[1]
    shape_err = np.zeros(len(t))
    bal_inst = np.zeros(len(t))
    per_agent = np.zeros((len(t), n))
    nb = neighbours
    if nb is None and uses_cycle(shape) and len(t):
        nb = cycle_of(shape, float(t[-1]), P[-1])
    for k in range(len(t)):
        x = P[k]
        e = agent_errors(shape, float(t[k]), x, altitude)
        bal_inst[k] = balance(shape, float(t[k]), x, nb, spacing, spacing_s)
        shape_err[k] = e.max()
        per_agent[k] = e
    bal = trailing_mean(t, bal_inst, window_s)
    conv = _first_from_which((shape_err < shape_tol) & (bal < balance_tol))
    arrivals = []
    for i in range(n):
        k = _first_from_which(per_agent[:, i] < shape_tol)
        arrivals.append(float(t[k]) if k is not None else None)
    arr = [a for a in arrivals if a is not None]
    last = t >= t[-1] - final_s
    clearance = float(obstacles.clearance(P.reshape(-1, 3)).min()) if obstacles is not None else None
    return {
        "min_obstacle_clearance_m": clearance,
        "converged": conv is not None,
        "time_s": float(t[conv]) if conv is not None else None,
        "shape_error_m": float(shape_err[last].max()),
        "balance_error": float(bal[last].max()),
        "balance_error_peak": float(bal_inst[last].max()),
        "min_separation_m": min_separation(P),
        "arrival_times_s": arrivals,
        "arrival_spread_s": float(max(arr) - min(arr)) if len(arr) == n else None,
        "spread_ratio": _spread(t[last], P[last], shape),
    }


def _spread(t: np.ndarray, P: np.ndarray, shape: Shape) -> float | None:
    """The mean spread ratio over samples ``P`` ``(T, N, 3)`` at ``t`` (None unless a sphere in the table)."""
    vals = [spread_ratio(shape_at(shape, float(tk)), x) for tk, x in zip(t, P)]
    return None if not vals or vals[0] is None else float(np.mean(vals))
