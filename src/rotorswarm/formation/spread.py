"""Evenly spread spheres (beyond the thesis): spacing potentials of the Thomson/Tammes kind, and a spread metric.

The thesis's spacing term on a sphere is the gradient of φ = Σ ln d_geo over the complete graph (5.1)–(5.4).
That objective rewards antipodal pairs (THESIS-NOTES erratum 17): from most starts 4 agents end as a
square on a great circle and 8 as a cube. What users mean by "evenly spread" is the Tammes kind of spread
(the largest smallest distance between two agents: the regular tetrahedron for 4, the octahedron for 6,
the icosahedron for 12), or the Thomson kind (the least electrostatic energy).

``spacing="riesz"`` — and the default, ``"best"``, on any sphere or ellipsoid (issue #33; ``"thesis"`` asks for
(5.4) by name, and the thesis's reproductions do) — descends the Riesz s-energy on *chordal* distance, E_s = Σ_{i<j} |u_i − u_j|^(−s)
(u the agents' unit vectors from the centre). Each agent follows its own part of the gradient, divided by
its own Σ_j |u_i − u_j|^(−s) — a positive number per agent, so E_s still falls along every trajectory —
which makes the term a soft-min of the agent's log-distances:

    ẋ_i = k_r (r(x_i) − x_i) + k_b R P_i Σ_j w_ij (u_i − u_j)/|u_i − u_j|²,   w_ij = c_ij^(−s) / Σ_k c_ik^(−s)

with P_i the projection on the tangent plane at u_i and c_ij = |u_i − u_j|. Far from balance the push is
like the thesis's (1/distance from the nearest agents); s sets how much the nearest agents dominate:
s = 0 is the chordal log energy, s = 1 Thomson's problem, and as s → ∞ the minimisers tend to the
Tammes problem's best spreads. With s = 80 (:data:`TAMMES_SPACING_S`) random starts end within 1 % of the
best known smallest separation for N = 4 … 12 (``tests/test_spread.py``). The default is s = 10
(:data:`DEFAULT_SPACING_S`): within 5 % of the best known for N = 4 … 12 (N = 11 worst, 0.952), and gentle
enough for vehicles — with s = 80 six hexarotors on a 1.2 m sphere, or an ellipsoid, never settle (the
50 Hz law and MPC chase a restoring rate of tens per second: 5–7 cm shape error after 30 s), while with s = 10
they settle to a millimetre (``tests/test_ellipsoid.py``). Like the complete-graph law, agent i's velocity
needs only its own and the other agents' positions.

On an :class:`~rotorswarm.formation.shapes.Ellipsoid` the same term acts on the agents' positions r_i
(chords in metres) with the ellipsoid's tangent planes:
``k_b L² P_i Σ_j w_ij (r_i − r_j)/|r_i − r_j|²`` with L its size (the radius of the sphere of the same
volume) and P_i the projection on the tangent plane at r_i — on a sphere exactly the term above. No table
of best spreads exists for ellipsoids; ``tests/test_ellipsoid.py`` checks the flow against a max–min-distance
configuration that the test computes itself.

The spacing term's restoring rate near balance grows with s, up to about 0.9 s k_b (1/s) on a unit sphere
(0.13 s k_b for 4 agents); with the vehicles' 50 Hz law and MPC that is fine for small N, and a smaller s
(or k_b) is smoother for large N.

Best-known spreads: :data:`TAMMES_DEG`, the largest smallest angular separation (degrees) of N points on a
sphere, from N. J. A. Sloane's tables of spherical codes (R. H. Hardin, N. J. A. Sloane, W. D. Smith,
"Spherical codes", http://neilsloane.com/packings/dim3/), which agree with the Tammes-problem literature:
proved optimal for N ≤ 14 and N = 24 — Fejes Tóth 1943 (3, 4, 6, 12), Schütte & van der Waerden 1951
(5, 7, 8, 9), Danzer 1963/1986 (10, 11), Robinson 1961 (24), Musin & Tarasov 2012/2015 (13, 14) — and the
best known (conjectured optimal) for 15 … 23.
"""

from __future__ import annotations

import math

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.formation.shapes import Ellipsoid, MovingShape, Shape, Sphere

SPACINGS = {
    "best": "the default: the best-known spread the shape has ('riesz' on a sphere or an ellipsoid; on a closed "
    "curve its cycle law, which spaces the agents evenly along it)",
    "thesis": "(5.4) as printed: the gradient of Σ ln d_geo on the complete graph (rewards antipodal pairs)",
    "riesz": "Riesz s-energy on chordal distance, per-agent soft-min (Thomson at s = 1, Tammes as s grows)",
}
DEFAULT_SPACING = "best"  # issue #33: a sphere of N is flown at the best-known spread unless the thesis's is asked for
DEFAULT_SPACING_S = 10.0  # flies cleanly on vehicles (module docstring)
# 1/s: no agent's own Riesz term restores faster than this (riesz_push's max_rate, with k_b = 1). Half the vehicles'
# velocity loop, K_v = 2.35 1/s (the formation MPC as a velocity loop, formation/stack.py): the coupling with the
# other agents' motion at most doubles an agent's own rate (Gershgorin), and a law of rate λ behind a first-order
# velocity loop of K_v is damped by ζ = √(K_v / 4λ), ≥ 0.5 for λ ≤ K_v. Measured: the whole law's fastest rate
# 2.2–3.0 1/s for N = 4 … 12 at s = 10, against 1.5–9.9 1/s unbounded (tests/test_spread.py).
SPREAD_MAX_RATE = 1.0
TAMMES_SPACING_S = 80.0  # every random start within 1 % of the best-known spread, N = 4 … 12 (the law alone)
SPACING_S_RANGE = (0.0, 500.0)

# Largest smallest angular separation (degrees) of N points on a sphere (see the module docstring).
TAMMES_DEG: dict[int, float] = {
    2: 180.0,
    3: 120.0,
    4: 109.4712206,  # regular tetrahedron, arccos(−1/3)
    5: 90.0,  # e.g. the triangular bipyramid (not unique)
    6: 90.0,  # octahedron
    7: 77.8695421,
    8: 74.8584922,  # square antiprism
    9: 70.5287794,
    10: 66.1468220,
    11: 63.4349488,  # icosahedron less one vertex
    12: 63.4349488,  # icosahedron, arctan 2
    13: 57.1367031,
    14: 55.6705700,
    15: 53.6578501,
    16: 52.2443957,
    17: 51.0903285,
    18: 49.5566548,
    19: 47.6919141,
    20: 47.4310362,
    21: 45.6132231,
    22: 44.7401612,
    23: 43.7099642,
    24: 43.6907671,  # snub cube
}


def check_spacing(spacing: str, s: float = DEFAULT_SPACING_S) -> tuple[str, float]:
    """``(spacing, s)`` validated; an unknown potential or an exponent out of range raises
    ``ConfigError("formation.spacing", …)``."""
    if not isinstance(spacing, str) or spacing not in SPACINGS:
        raise ConfigError("formation.spacing", f"unknown spacing potential {spacing!r}; known: {', '.join(SPACINGS)}")
    lo, hi = SPACING_S_RANGE
    try:
        s = float(s)
    except (TypeError, ValueError):
        raise ConfigError("formation.spacing_s", f"must be a number, got {s!r}") from None
    if not (math.isfinite(s) and lo <= s <= hi):
        raise ConfigError("formation.spacing_s", f"the Riesz exponent must be in [{lo:g}, {hi:g}], got {s}")
    return spacing, s


def spacing_for(spacing: str, shape: Shape) -> str:
    """The spacing term flown on ``shape``: ``"best"`` is ``"riesz"`` on a sphere or an ellipsoid and ``"thesis"``
    elsewhere (a closed curve, whose cycle law the spacing does not change); a named one is itself (``"riesz"``
    where it cannot act is refused by the law, naming ``formation.spacing``)."""
    if spacing == "best":
        return "riesz" if has_spread(shape) else "thesis"
    return spacing


def best_known_angle(n: int) -> float:
    """The best-known smallest angular separation (rad) of ``n`` points on a sphere (:data:`TAMMES_DEG`)."""
    if n not in TAMMES_DEG:
        raise ConfigError("n", f"the best-known spread is tabulated for N = 2 … {max(TAMMES_DEG)}, got {n}")
    return math.radians(TAMMES_DEG[n])


def sphere_of(shape: Shape) -> tuple[np.ndarray, float] | None:
    """``(centre, radius)`` of a sphere, or of a moving sphere as it is now; None for any other shape."""
    if isinstance(shape, Sphere):
        return shape.center, float(shape.radius)
    if isinstance(shape, MovingShape) and isinstance(shape.shape, Sphere):
        base = shape.shape
        return shape._to_world(base.center, shape.t), float(base.radius * shape.scale(shape.t))
    return None


def _units(x: np.ndarray, center: np.ndarray) -> np.ndarray:
    d = np.asarray(x, float) - center
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return d / np.maximum(n, 1e-12)


def min_angle(shape: Shape, x: np.ndarray) -> float:
    """The smallest angle (rad) between two agents seen from the sphere's centre."""
    sph = sphere_of(shape)
    if sph is None:
        raise ConfigError("shape", "the angular spread is defined on a sphere")
    U = _units(np.atleast_2d(x), sph[0])
    C = np.clip(U @ U.T, -1.0, 1.0)
    np.fill_diagonal(C, -1.0)
    return float(np.arccos(C.max()))


def spread_ratio(shape: Shape, x: np.ndarray) -> float | None:
    """Smallest angular separation of the agents over the best known for their number: 1 at a best
    spread, below 1 at a merely stationary one (the thesis's square of 4: 90°/109.47° = 0.822). None for
    a shape other than a sphere, or N outside the table."""
    x = np.asarray(x, float)
    if sphere_of(shape) is None or len(x) not in TAMMES_DEG:
        return None
    return min_angle(shape, x) / best_known_angle(len(x))


def _soft_min_weights(c2: np.ndarray, s: float) -> np.ndarray:
    """w_ij = c_ij^(−s) / Σ_k c_ik^(−s) from the squared chords ``c2`` ``(M, K)``, scaled by the nearest
    first: every power ≤ 1, no overflow at any s."""
    w = (c2.min(axis=1, keepdims=True) / c2) ** (0.5 * s)
    return w / w.sum(axis=1, keepdims=True)


def riesz_push(
    ui: np.ndarray,
    uj: np.ndarray,
    s: float,
    normals: np.ndarray | None = None,
    max_rate: float | None = None,
    gain: float = 1.0,
) -> np.ndarray:
    """The spacing push at points ``ui`` ``(M, 3)`` from others ``uj`` ``(M, K, 3)`` (each row its own others):
    P_i Σ_j w_ij (u_i − u_j)/c_ij², w the soft-min weights of the module docstring and P_i the projection on
    the tangent plane with unit normal ``normals`` ``(M, 3)`` (default ``ui``: unit vectors on a unit sphere).

    ``max_rate`` (1/s per unit k_b, with the push applied times ``gain``): each agent's push is scaled down by
    ``min(1, max_rate / (gain σ_i))``, σ_i its stiffness (:func:`riesz_stiffness`), so that no agent's term
    restores faster than the vehicles can follow. A positive factor per agent: the stationary spreads and the
    descent of E_s are those of the unscaled term."""
    D = ui[:, None, :] - uj
    c2 = np.maximum(np.einsum("mkd,mkd->mk", D, D), 1e-12)
    w = _soft_min_weights(c2, s)
    f = np.einsum("mk,mkd->md", w / c2, D)
    n = ui if normals is None else normals
    push = f - np.sum(f * n, axis=1, keepdims=True) * n
    if max_rate is not None:
        sigma = gain * _stiffness(D, c2, w, f, n, s)
        push = push * np.minimum(1.0, max_rate / np.maximum(sigma, 1e-12))[:, None]
    return push


def _stiffness(D: np.ndarray, c2: np.ndarray, w: np.ndarray, f: np.ndarray, n: np.ndarray, s: float) -> np.ndarray:
    """σ_i: the largest |eigenvalue| of the Hessian of agent i's soft-min log-distance on its tangent plane.

    With L_i = −(1/s) ln Σ_j c_ij^(−s) (its gradient is the push, Σ_j w_ij ∇ln c_ij) and ∇ln c_ij = D_ij/c_ij²,
    ∇² ln c_ij = (I − 2 D_ij D_ijᵀ/c_ij²)/c_ij², the Hessian is

        H_i = (Σ_j w_ij/c_ij²) I − (2 + s) Σ_j w_ij D_ij D_ijᵀ/c_ij⁴ + s f_i f_iᵀ,

    and σ_i the spectral radius of P_i H_i P_i: the rate (1/s per unit k_b) at which agent i's own term pulls it
    back, near a spread, along its fastest tangential direction."""
    a = np.sum(w / c2, axis=1)
    outer = np.einsum("mk,mki,mkj->mij", w / (c2 * c2), D, D)
    H = a[:, None, None] * np.eye(3) - (2.0 + s) * outer + s * np.einsum("mi,mj->mij", f, f)
    P = np.eye(3) - np.einsum("mi,mj->mij", n, n)
    return np.abs(np.linalg.eigvalsh(P @ H @ P)).max(axis=1)


def riesz_stiffness(shape: Shape, x: np.ndarray, s: float = DEFAULT_SPACING_S) -> np.ndarray:
    """σ_i of every agent at ``x`` ``(N, 3)`` on a sphere or an ellipsoid (1/s per unit k_b; :func:`riesz_push`)."""
    r = shape.retract(np.asarray(x, float))
    k = np.arange(len(r) - 1)[None, :]
    others = k + (k >= np.arange(len(r))[:, None])
    sph = sphere_of(shape)
    if sph is None:
        base, moving = _surface(shape)  # type: ignore[misc]
        normals = base.normal(r if moving is None else moving._to_local(r, moving.t))
        if moving is not None:
            normals = normals @ moving.rotation(moving.t).T
        pts, gain = r, _ellipsoid_scale(shape) ** 2
    else:
        pts = normals = _units(r, sph[0])
        gain = 1.0
    D = pts[:, None, :] - pts[others]
    c2 = np.maximum(np.einsum("mkd,mkd->mk", D, D), 1e-12)
    w = _soft_min_weights(c2, s)
    f = np.einsum("mk,mkd->md", w / c2, D)
    return gain * _stiffness(D, c2, w, f, normals, s)


def _surface(shape: Shape) -> tuple[Ellipsoid, MovingShape | None] | None:
    """An ellipsoid (and the motion that carries it), or None for any other shape."""
    if isinstance(shape, Ellipsoid):
        return shape, None
    if isinstance(shape, MovingShape) and isinstance(shape.shape, Ellipsoid):
        return shape.shape, shape
    return None


def has_spread(shape: Shape) -> bool:
    """Whether the riesz spacing potential acts on ``shape``: a sphere or an ellipsoid (moving or not)."""
    return sphere_of(shape) is not None or _surface(shape) is not None


def _ellipsoid_push(
    shape: Shape, ri: np.ndarray, rj: np.ndarray, s: float, max_rate: float | None = None
) -> np.ndarray:
    """The Riesz term on an ellipsoid at points ``ri`` ``(M, 3)`` from ``rj`` ``(M, K, 3)`` (world frame)."""
    base, moving = _surface(shape)  # type: ignore[misc]
    if moving is None:
        normals = base.normal(ri)
    else:
        normals = base.normal(moving._to_local(ri, moving.t)) @ moving.rotation(moving.t).T
    size = _ellipsoid_scale(shape)
    return size * size * riesz_push(ri, rj, s, normals, max_rate, size * size)


def _needs_surface() -> ConfigError:
    return ConfigError("formation.spacing", "the riesz spacing potential needs a sphere or an ellipsoid")


def swarm_push(shape: Shape, r: np.ndarray, s: float, max_rate: float | None = None) -> np.ndarray:
    """The Riesz spacing term (m/s per unit k_b) of every agent retracted to ``r`` ``(N, 3)`` on the
    complete graph; ``max_rate`` bounds each agent's restoring rate (:func:`riesz_push`)."""
    sph = sphere_of(shape)
    if sph is None and _surface(shape) is None:
        raise _needs_surface()
    n = len(r)
    if n < 2:
        return np.zeros_like(r)
    k = np.arange(n - 1)[None, :]
    others = k + (k >= np.arange(n)[:, None])  # row i: every agent but i
    if sph is None:
        return _ellipsoid_push(shape, r, r[others], s, max_rate)
    U = _units(r, sph[0])
    return sph[1] * riesz_push(U, U[others], s, max_rate=max_rate)


def agent_push(shape: Shape, ri: np.ndarray, rj: np.ndarray, s: float, max_rate: float | None = None) -> np.ndarray:
    """Agent i's Riesz spacing term from its own retraction ``ri`` ``(3,)`` and the others' ``rj`` ``(K, 3)``:
    exactly its row of :func:`swarm_push`."""
    sph = sphere_of(shape)
    if sph is None and _surface(shape) is None:
        raise _needs_surface()
    if sph is None:
        return _ellipsoid_push(shape, np.atleast_2d(ri), np.atleast_2d(rj)[None], s, max_rate)[0]
    ui = _units(np.atleast_2d(ri), sph[0])
    uj = _units(np.atleast_2d(rj), sph[0])
    return sph[1] * riesz_push(ui, uj[None], s, max_rate=max_rate)[0]


def riesz_balance_error(shape: Shape, x: np.ndarray, s: float = DEFAULT_SPACING_S) -> float:
    """Balance under the riesz spacing: the largest net Riesz push ``|P_i Σ_j w_ij (r_i − r_j)/c_ij²|``
    relative to the sum of its parts' sizes ``Σ_j w_ij / c_ij`` (0 at a stationary spread, at most 1), the
    counterpart of :func:`~rotorswarm.formation.balancing.sphere_balance_error` for the thesis's law."""
    r = shape.retract(np.asarray(x, float))
    n = len(r)
    if n < 2:
        return float("nan")
    k = np.arange(n - 1)[None, :]
    others = r[k + (k >= np.arange(n)[:, None])]
    c = np.maximum(np.linalg.norm(r[:, None, :] - others, axis=2), 1e-12)
    w = _soft_min_weights(c * c, s)
    push = swarm_push(shape, r, s)
    size = np.linalg.norm(push, axis=1) / np.sum(w / c, axis=1)
    sph = sphere_of(shape)
    scale = sph[1] if sph is not None else _ellipsoid_scale(shape)
    return float(size.max() / scale**2)


def _ellipsoid_scale(shape: Shape) -> float:
    base, moving = _surface(shape)  # type: ignore[misc]
    return base.size * (1.0 if moving is None else moving.scale(moving.t))
