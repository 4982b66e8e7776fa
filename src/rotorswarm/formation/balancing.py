"""The retraction-balancing law (thesis 5.2, (5.1)–(5.4)) and its communication graphs.

    ẋ_i = k_r (r(x_i) − x_i) + k_b Σ_j W_ij V_ij / d(r(x_i), r(x_j))  [+ ṙ_shape(x_i)]          (5.4)

implemented from its definition (erratum 12): the first term retracts each agent onto the shape, the
second is the gradient of φ = Σ W_ij ln d (5.1)–(5.3) and spaces neighbours evenly along it; for a moving
shape the velocity of the retraction point under the shape's motion is added as feedforward.

Graphs (erratum 14): 2D shapes use the cycle graph, its order taken from the agents' order along the
shape when the formation starts (so graph neighbours are shape neighbours), and re-taken whenever the
ring is found out of that order (:func:`repair_ring`, beyond the thesis); 3D shapes use the complete graph. The law is given twice: :func:`agent_velocity` needs only the agent's own position and
its neighbours' (what one UAV computes on board), :func:`swarm_velocity` does all agents at once.
"""

from __future__ import annotations

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.formation.shapes import SMOOTH_SIN, ClosedCurve, MovingShape, Shape, Sphere
from rotorswarm.formation.spread import (
    DEFAULT_SPACING,
    DEFAULT_SPACING_S,
    SPREAD_MAX_RATE,
    agent_push,
    check_spacing,
    spacing_for,
    swarm_push,
)
from rotorswarm.geometry import saturate


def cycle_order(shape: Shape, x: np.ndarray) -> np.ndarray:
    """The agents sorted by their arc length along the (closed-curve) shape: the cycle graph's order."""
    base = shape.shape if isinstance(shape, MovingShape) else shape
    if not isinstance(base, ClosedCurve):
        raise ConfigError("graph", "a cycle order needs a closed-curve shape")
    xl = shape._to_local(x, shape.t) if isinstance(shape, MovingShape) else x
    return np.argsort(base.arc(xl), kind="stable")


def cycle_neighbours(order: np.ndarray) -> np.ndarray:
    """``(N, 2)`` indices of each agent's previous and next agent around the cycle."""
    n = len(order)
    pos = np.empty(n, int)
    pos[order] = np.arange(n)
    prev = order[(pos - 1) % n]
    nxt = order[(pos + 1) % n]
    return np.stack([prev, nxt], axis=1)


def arc_positions(shape: Shape, x: np.ndarray) -> tuple[np.ndarray, float]:
    """The agents' arc lengths ``(N,)`` along a closed-curve shape (a moving one in its own frame) and the
    curve's length: what the order repair compares."""
    base = shape.shape if isinstance(shape, MovingShape) else shape
    if not isinstance(base, ClosedCurve):
        raise ConfigError("graph", "arc positions need a closed-curve shape")
    xl = shape._to_local(x, shape.t) if isinstance(shape, MovingShape) else x
    return base.arc(xl), base.length


def ring_in_order(length: float, s: np.ndarray, order: np.ndarray, tol: float = 1e-6) -> bool:
    """Whether the ring ``order`` (agent ids slot by slot) visits the agents in their order along a closed
    curve of length ``length`` (arc positions ``s``), in one direction or the other: its forward (or
    backward) steps add up to one turn, agents on the same spot (within ``tol`` × length) in either order.

    A ring that winds round the curve more than once (steps adding up to two or more turns) is not in order:
    its ring neighbours balance their own gaps and agents that are not linked meet (all on a few points).
    No exchange of two ring neighbours shortens such a ring, which is why the order repair re-sorts it
    instead (:func:`repair_ring`)."""
    order = np.asarray(order, int)
    if len(order) < 3:
        return True
    eps = tol * length
    ss = np.asarray(s, float)[order]
    for step in (np.mod(np.roll(ss, -1) - ss, length), np.mod(ss - np.roll(ss, -1), length)):
        step = np.where(step > length - eps, step - length, step)  # a tie taken the other way round
        if abs(step.sum() - length) <= len(order) * eps:
            return True
    return False


def repair_ring(shape: Shape, x: np.ndarray, order: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """The order repair: the ring ``order`` if it is :func:`ring_in_order` for the agents at ``x`` on the
    closed curve ``shape``, else the agents' order along it (:func:`cycle_order`). A ring in order is never
    touched, so agents on one spot (a polygon's corner) keep their roles."""
    s, length = arc_positions(shape, x)
    if ring_in_order(length, s, order, tol):
        return np.asarray(order, int)
    return cycle_order(shape, x)


def ring_order(neighbours: np.ndarray) -> np.ndarray:
    """The ring order (agent ids from agent 0 along the next-pointers) of a cycle graph ``(N, 2)``."""
    nb = np.asarray(neighbours, int)
    order = [0]
    for _ in range(len(nb) - 1):
        order.append(int(nb[order[-1], 1]))
    return np.array(order)


def _cycle_order_of(neighbours: np.ndarray) -> np.ndarray | None:
    """The ring order of ``neighbours (N, 2)`` if they are one cycle through every agent (each agent's next
    has it as previous), else None."""
    n = len(neighbours)
    prev, nxt = neighbours[:, 0], neighbours[:, 1]
    if n < 3 or nxt.min() < 0 or nxt.max() >= n or not np.array_equal(prev[nxt], np.arange(n)):
        return None
    order = ring_order(neighbours)
    return order if len(np.unique(order)) == n else None


def _check(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, float)
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ConfigError("positions", f"must be (N, 2) or (N, 3), got shape {x.shape}")
    if not np.isfinite(x).all():
        bad = int(np.argwhere(~np.isfinite(x))[0][0])
        raise ConfigError("positions", f"agent {bad} has a non-finite position {x[bad].tolist()}")
    if x.shape[1] == 2:
        x = np.column_stack([x, np.zeros(len(x))])
    return x


def agent_velocity(
    shape: Shape,
    xi: np.ndarray,
    neighbours: np.ndarray | None,
    weights: np.ndarray | None = None,
    k_r: float = 1.0,
    k_b: float = 1.0,
    d_min: float = 0.05,
    v_max: float | None = 2.0,
    ages: np.ndarray | None = None,
    max_age: float = 0.5,
    spacing: str = DEFAULT_SPACING,
    spacing_s: float = DEFAULT_SPACING_S,
    spread_rate: float | None = SPREAD_MAX_RATE,
) -> np.ndarray:
    """(5.4) for one agent from its own position ``xi (3,)`` and its neighbours' ``(K, 3)``.

    If a neighbour's data are missing (None or NaN) or older than ``max_age`` seconds (``ages``), the
    agent holds its position (zero velocity) instead of steering on old numbers. ``spacing`` chooses the
    spacing term on a sphere (:mod:`rotorswarm.formation.spread`): ``"best"`` (the default: ``"riesz"`` on a
    sphere or an ellipsoid), ``"thesis"`` (5.4) or ``"riesz"`` (exponent ``spacing_s``), computed from the same
    positions; ``spread_rate`` bounds the Riesz term's restoring rate per agent (1/s; :func:`swarm_velocity`).
    """
    spacing, spacing_s = check_spacing(spacing, spacing_s)
    spacing = spacing_for(spacing, shape)
    if neighbours is None:
        return np.zeros(3)
    nb = np.asarray(neighbours, float)
    if nb.size == 0 or not np.isfinite(nb).all():
        return np.zeros(3)
    if ages is not None and (np.asarray(ages, float) > max_age).any():
        return np.zeros(3)
    xi = _check(np.atleast_2d(xi))
    xn = _check(np.atleast_2d(neighbours))
    if spacing != "thesis":  # a sphere's spacing potential on the complete graph (formation/spread.py)
        ri = shape.retract(xi)
        rate = None if spread_rate is None else spread_rate / k_b
        push = _tangential(agent_push(shape, ri[0], shape.retract(xn), spacing_s, rate), ri[0] - xi[0])
        v = _saturate(k_r * (ri[0] - xi[0]), v_max) + _saturate(k_b * push, v_max)
        if isinstance(shape, MovingShape):
            v = v + shape.feedforward(xi)[0]
        return v
    if weights is None and len(xn) == 2:
        # The cycle graph (previous, next): exactly the swarm law's row for this agent, computed from
        # these three positions only.
        X = np.vstack([xi, xn])
        nbr = np.array([[1, 2], [0, 0], [0, 0]])
        return swarm_velocity(shape, X, nbr, k_r=k_r, k_b=k_b, d_min=d_min, v_max=v_max)[0]
    w = np.ones(len(xn)) if weights is None else np.asarray(weights, float)
    ri = shape.retract(xi)
    rj = shape.retract(xn)
    d, V = shape.geodesic(np.repeat(ri, len(rj), axis=0), rj)
    push = (w / np.maximum(d, d_min)) @ V
    push = _tangential(push, ri[0] - xi[0])
    v = _saturate(k_r * (ri[0] - xi[0]), v_max) + _saturate(k_b * push, v_max)
    if isinstance(shape, MovingShape):
        v = v + shape.feedforward(xi)[0]
    return v


def _tangential(push: np.ndarray, towards: np.ndarray) -> np.ndarray:
    """Remove from the spacing term its component along r(x) − x. On a smooth shape the geodesic
    direction is tangent and this changes nothing; at a polygon's corner it stops the spacing term from
    fighting the retraction (the theory of 5.2 assumes a smooth shape; the thesis smooths corners)."""
    n = np.linalg.norm(towards, axis=-1, keepdims=True)
    u = towards / np.where(n > 1e-9, n, 1.0)
    return push - np.sum(push * u, axis=-1, keepdims=True) * u


def _saturate(v: np.ndarray, v_max: float | None) -> np.ndarray:
    if v_max is None:
        return v
    return saturate(v, v_max)


def swarm_velocity(
    shape: Shape,
    x: np.ndarray,
    neighbours: np.ndarray | None = None,
    W: np.ndarray | None = None,
    k_r: float = 1.0,
    k_b: float = 1.0,
    d_min: float = 0.05,
    v_max: float | None = 2.0,
    spacing: str = DEFAULT_SPACING,
    spacing_s: float = DEFAULT_SPACING_S,
    order_repair: bool = True,
    spread_rate: float | None = SPREAD_MAX_RATE,
) -> np.ndarray:
    """(5.4) for every agent. Give ``neighbours (N, K)`` (e.g. the cycle graph) or a weight matrix ``W``.

    ``spacing="riesz"`` replaces the spacing term on a sphere by the Riesz potential of
    :mod:`rotorswarm.formation.spread` (complete graph, exponent ``spacing_s``); ``"thesis"`` is (5.4);
    ``"best"``, the default, is ``"riesz"`` on a sphere or an ellipsoid and (5.4) on a curve. ``spread_rate``
    (1/s, default :data:`~rotorswarm.formation.spread.SPREAD_MAX_RATE`): no agent's Riesz term restores faster
    (each agent's term scaled by a positive factor of its own, :func:`~rotorswarm.formation.spread.riesz_push`:
    the same stationary spreads, slower but followable by vehicles); None leaves it unscaled (the potential's
    own flow, for single integrators).

    Any initial order: on a closed curve, a cycle graph (``neighbours (N, 2)``, previous and next, one cycle
    through every agent) that does not visit the agents in their order along the curve is replaced by that
    order before the law runs (``order_repair``, the test of :func:`repair_ring`; a ring in order is used as
    given). Without it, ring neighbours that are not neighbours on the curve balance their own gaps and
    agents that are not linked meet on a few points (``tests/test_formation_beyond.py``). Other graphs are
    used as given."""
    spacing, spacing_s = check_spacing(spacing, spacing_s)
    spacing = spacing_for(spacing, shape)
    x = _check(x)
    n = len(x)
    base = shape.shape if isinstance(shape, MovingShape) else shape
    if spacing != "thesis":
        r = shape.retract(x)
        push = swarm_push(shape, r, spacing_s, None if spread_rate is None else spread_rate / k_b)
    elif neighbours is not None:
        nb = np.asarray(neighbours, int)
        if isinstance(base, ClosedCurve):  # arc lengths once, then the law in O(N·K)
            xl = shape._to_local(x, shape.t) if isinstance(shape, MovingShape) else x
            rl, s, seg = base.project_segment(xl)
            if order_repair and nb.shape[1] == 2 and (order := _cycle_order_of(nb)) is not None:
                if not ring_in_order(base.length, s, order):
                    nb = cycle_neighbours(np.argsort(s, kind="stable"))
            tan = base.tangent_at(s) if seg is None else base._tan[seg]
            push = np.zeros((n, 3))
            for k in range(nb.shape[1]):
                d, V = base.geodesic_from_arc(s, s[nb[:, k]], tan)
                if nb.shape[1] == 2:
                    # Cycle graph: agents on the same spot (several can retract to one corner) are told
                    # apart by their role — the previous agent is behind, the next one ahead.
                    tie = d < d_min
                    if tie.any():
                        sign = 1.0 if k == 0 else -1.0
                        V[tie] = sign * tan[tie]
                push += V / np.maximum(d, d_min)[:, None]
            if isinstance(shape, MovingShape):
                R = shape.rotation(shape.t)
                r = shape._to_world(rl, shape.t)
                push = push @ R.T / shape.scale(shape.t)  # 1/d scales with the shape; V rotates with it
            else:
                r = rl
        else:
            r = shape.retract(x)
            push = np.zeros((n, 3))
            for k in range(nb.shape[1]):
                d, V = shape.geodesic(r, r[nb[:, k]])
                push += V / np.maximum(d, d_min)[:, None]
    elif isinstance(shape, Sphere):
        # All pairs at once with n×n scalar matrices: with unit vectors u and c_ij = u_i·u_j,
        # V_ij = −(u_j − c_ij u_i)/sin θ_ij and d_ij = R θ_ij.
        if W is None:
            W = np.ones((n, n)) - np.eye(n)
        r = shape.retract(x)
        U = (r - shape.center) / shape.radius
        C = np.clip(U @ U.T, -1.0, 1.0)
        theta = np.arccos(C)
        sin = np.sqrt(np.maximum(1.0 - C * C, 1e-12))
        coef = np.where(W > 0, W / np.maximum(shape.radius * theta, d_min), 0.0) / np.maximum(sin, SMOOTH_SIN)
        push = -(coef @ U - np.sum(coef * C, axis=1)[:, None] * U)
    else:
        if W is None:
            W = np.ones((n, n)) - np.eye(n)
        r = shape.retract(x)
        ri = np.broadcast_to(r[:, None, :], (n, n, 3)).reshape(-1, 3)
        rj = np.broadcast_to(r[None, :, :], (n, n, 3)).reshape(-1, 3)
        d, V = shape.geodesic(ri, rj)
        d = d.reshape(n, n)
        V = V.reshape(n, n, 3)
        coef = np.where(W > 0, W / np.maximum(d, d_min), 0.0)
        push = np.einsum("ij,ijk->ik", coef, V)
    # The spacing term grows like 1/d when agents bunch up; a vehicle cannot follow more than v_max.
    push = _tangential(push, r - x)
    v = _saturate(k_r * (r - x), v_max) + _saturate(k_b * push, v_max)
    if isinstance(shape, MovingShape):
        v = v + shape.feedforward(x)
    return v


def balance_error(shape: Shape, x: np.ndarray, neighbours: np.ndarray) -> float:
    """Spread of the neighbour geodesic gaps relative to their mean: (max − min)/mean over the cycle."""
    x = _check(x)
    r = shape.retract(x)
    d, _ = shape.geodesic(r, r[np.asarray(neighbours)[:, 1]])
    return float((d.max() - d.min()) / d.mean())


def sphere_balance_error(shape: Shape, x: np.ndarray) -> float:
    """Balance on a 3D shape with the complete graph: the configuration is balanced where the gradient of
    φ vanishes, so this is the largest net spacing push (Σ_j V_ij / d_ij) relative to the sum of its parts."""
    x = _check(x)
    n = len(x)
    r = shape.retract(x)
    d, V = shape.geodesic(np.repeat(r, n, axis=0), np.tile(r, (n, 1)))
    d = d.reshape(n, n)
    V = V.reshape(n, n, 3)
    inv = np.where(np.eye(n, dtype=bool), 0.0, 1.0 / np.maximum(d, 1e-6))
    net = np.linalg.norm(np.einsum("ij,ijk->ik", inv, V), axis=1)
    return float(net.max() / inv.sum(axis=1).max())


def shape_error(shape: Shape, x: np.ndarray) -> float:
    """Largest distance of an agent from the shape (m)."""
    x = _check(x)
    return float(np.max(np.linalg.norm(shape.retract(x) - x, axis=1)))
