"""Collision avoidance during formation transitions (beyond the thesis): a safety filter on the law's
velocity, built from control barrier functions.

For agents i, j with separation Δ = x_i − x_j, the barrier is the (downwash-scaled) distance

    h_ij = ‖E Δ‖ − D,   E = diag(1, 1, D/D_z),

so that agents keep D between them side by side and D_z (≥ D) when stacked. Safety holds if
ḣ_ij ≥ −γ h_ij; each agent takes half of it on its own velocity (the decentralised split of Wang, Ames and
Egerstedt, "Safety barrier certificates for collisions in multirobot systems", IEEE T-RO 2017):

    g_ijᵀ v_i ≥ −(γ/2) h_ij,   g_ij = EᵀE Δ / ‖E Δ‖,                                        (A.1)

and, for an obstacle with clearance c(x) from the agent's centre, the whole of it:

    ∇c(x_i)ᵀ v_i ≥ −γ (c(x_i) − D_o).                                                        (A.2)

Agent i flies the velocity closest to the law's v̂_i that satisfies (A.1)–(A.2):

    v_i = argmin ‖v − v̂_i‖² + w₁ s + w₂ s²   s.t. (A.1)–(A.2) relaxed by s ≥ 0,            (A.3)

a QP in (v, s) that DAQP solves. The slack only enters when the constraints contradict each other (an
agent squeezed from both sides); with the linear weight w₁ it is exactly zero whenever (A.1)–(A.2) can
hold. Where v̂ already satisfies every constraint — a balanced formation whose neighbours are farther
apart than D, or any agent that is not closing in on another — v = v̂, so the filter does not move the
law's equilibria. Each agent needs only the positions of agents near it, so the same function runs on
board (``agents=[0]`` with the agent itself first).
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np
from scipy.spatial import cKDTree

from rotorswarm.errors import ConfigError

_SLACK_LINEAR = 100.0  # w₁: above any multiplier of a feasible (A.3), so s = 0 whenever it can be
_SLACK_QUAD = 1.0  # w₂
_H = np.diag([2.0 * _SLACK_QUAD, 2.0, 2.0, 2.0])  # the variables are (s, v)
_DAQP_OK = (1, 2)


@dataclass(frozen=True)
class Separation:
    """Parameters of the safety filter (A.1)–(A.3).

    distance : D, the minimum separation between agents' centres (m).
    vertical : D_z, the separation between stacked agents (downwash); 0 means D.
    obstacle_clearance : D_o, the clearance from obstacle surfaces (m).
    rate : γ (1/s): how fast agents may close in, at most γ·(gap left).
    """

    distance: float = 0.6
    vertical: float = 0.0
    obstacle_clearance: float = 0.3
    rate: float = 1.5

    def __post_init__(self) -> None:
        for name in ("distance", "vertical", "obstacle_clearance", "rate"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ConfigError(f"separation.{name}", f"must be finite and ≥ 0, got {v}")
        if self.rate <= 0:
            raise ConfigError("separation.rate", f"must be > 0, got {self.rate}")
        if 0 < self.vertical < self.distance:
            raise ConfigError("separation.vertical", f"must be 0 or ≥ distance {self.distance}, got {self.vertical}")

    @property
    def scale(self) -> np.ndarray:
        """The diagonal of E."""
        dz = self.vertical if self.vertical > 0 else self.distance
        return np.array([1.0, 1.0, self.distance / dz]) if dz > 0 else np.ones(3)


def barrier(sep: Separation, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """h = ‖E Δ‖ − D and its gradient with respect to x_i, g = EᵀE Δ/‖E Δ‖, for ``dx (P, 3)``."""
    e = sep.scale
    ed = dx * e
    n = np.linalg.norm(ed, axis=1)
    g = ed * e / np.maximum(n, 1e-9)[:, None]
    return n - sep.distance, g


def _obstacle_rows(obstacles, x: np.ndarray, sep: Separation, reach: float) -> tuple[np.ndarray, ...]:
    c = obstacles.clearance(x)
    idx = np.flatnonzero(c < sep.obstacle_clearance + reach)
    if not len(idx):
        return idx, np.zeros((0, 3)), np.zeros(0)
    h = 1e-4
    xs = x[idx]
    grad = np.stack(
        [(obstacles.clearance(xs + h * e) - obstacles.clearance(xs - h * e)) / (2 * h) for e in np.eye(3)], 1
    )
    return idx, grad, -sep.rate * (c[idx] - sep.obstacle_clearance)


def _close_pairs(x: np.ndarray, agents: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Directed pairs (a, j): ``agents[a]`` and another agent j within ``radius`` of it. Few agents (one
    UAV on board and the ones it hears) by direct distances, a swarm by a k-d tree."""
    if len(agents) * len(x) <= 4096:
        d = np.linalg.norm(x[agents][:, None, :] - x[None, :, :], axis=2)
        d[np.arange(len(agents)), agents] = np.inf
        return np.nonzero(d < radius)
    pairs = cKDTree(x).query_pairs(radius, output_type="ndarray")
    slot = np.full(len(x), -1)
    slot[agents] = np.arange(len(agents))
    a = np.concatenate([slot[pairs[:, 0]], slot[pairs[:, 1]]])
    j = np.concatenate([pairs[:, 1], pairs[:, 0]])
    keep = a >= 0
    return a[keep], j[keep]


def safe_velocity(
    x: np.ndarray,
    v_nom: np.ndarray,
    sep: Separation,
    obstacles=None,
    agents: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[str, int]]:
    """The filtered velocities (A.3) of ``agents`` (default all) given every position ``x (N, 3)`` and the
    law's velocities ``v_nom`` (one row per filtered agent).

    Returns the velocities and counts: ``filtered`` (agents whose velocity was changed), ``slack``
    (agents whose constraints contradicted each other) and ``failed`` (QPs DAQP did not solve; those
    agents get the slack-free repulsion of their constraints instead, never a NaN).
    """
    x = np.asarray(x, float)
    n = len(x)
    agents = np.arange(n) if agents is None else np.asarray(agents, int)
    v_nom = np.asarray(v_nom, float).reshape(len(agents), 3)
    finite = np.isfinite(x).all(axis=1)
    if not finite[agents].all() or not np.isfinite(v_nom).all():
        raise ConfigError("positions", "the agents to filter need finite positions and velocities")
    if not finite.all():  # others' unknown positions cannot be avoided: leave them out, never a NaN
        keep = np.flatnonzero(finite)
        where = np.full(n, -1)
        where[keep] = np.arange(len(keep))
        return safe_velocity(x[keep], v_nom, sep, obstacles, where[agents])
    v = v_nom.copy()
    counts = {"filtered": 0, "slack": 0, "failed": 0}
    if not len(agents):
        return v, counts
    # A constraint can only bind if ‖v‖ > (γ/2)·h: look no farther than that.
    reach = 2.0 * float(np.linalg.norm(v_nom, axis=1).max()) / sep.rate
    owner, G, b = [np.zeros(0, int)], [np.zeros((0, 3))], [np.zeros(0)]
    if sep.distance > 0 and n > 1:
        a, j = _close_pairs(x, agents, (sep.distance + reach) / float(sep.scale.min()))
        if len(a):
            h, g = barrier(sep, x[agents[a]] - x[j])
            owner.append(a)
            G.append(g)
            b.append(-0.5 * sep.rate * h)  # (A.1)
    if obstacles is not None and getattr(obstacles, "shapes", ()):
        idx, grad, rhs = _obstacle_rows(obstacles, x[agents], sep, reach)  # (A.2)
        owner.append(idx)
        G.append(grad)
        b.append(rhs)
    owner, G, b = np.concatenate(owner), np.concatenate(G), np.concatenate(b)
    unsafe = np.einsum("pk,pk->p", G, v_nom[owner]) < b - 1e-12
    hit = np.unique(owner[unsafe])  # only agents whose law velocity breaks a constraint
    # Each agent's rows in their order in ``owner``, found once (a stable sort) rather than by a scan of
    # every row per agent, which grew as agents × pairs in a swarm of thousands. The QP's variables are
    # (s, v): DAQP takes s ≥ 0 as a simple bound on the first variable, and each agent's rows [1, g] are
    # one contiguous block of the sorted rows, handed over without a copy.
    order = np.argsort(owner, kind="stable")
    starts = np.searchsorted(owner[order], hit, side="left")
    ends = np.searchsorted(owner[order], hit, side="right")
    rows_all = np.empty((len(order), 4))
    rows_all[:, 0] = 1.0
    rows_all[:, 1:] = G[order]
    b_sorted = b[order]
    upper = np.full(len(order) + 1, 1e30)
    f = np.array([_SLACK_LINEAR, 0.0, 0.0, 0.0])
    for a, lo, hi in zip(hit, starts, ends, strict=True):
        counts["filtered"] += 1
        bl = np.empty(hi - lo + 1)
        bl[0] = 0.0
        bl[1:] = b_sorted[lo:hi]
        f[1:] = -2.0 * v_nom[a]
        sol, _, flag, _ = daqp.solve(_H, f, rows_all[lo:hi], upper[: hi - lo + 1], bl)
        sol = np.asarray(sol)
        if flag in _DAQP_OK and np.isfinite(sol).all():
            v[a] = sol[1:]
            counts["slack"] += int(sol[0] > 1e-9)
        else:
            counts["failed"] += 1
            Ga, ba = rows_all[lo:hi, 1:], b_sorted[lo:hi]
            v[a] = v_nom[a] + np.sum(Ga * np.maximum(ba - Ga @ v_nom[a], 0.0)[:, None], axis=0)
    return v, counts
