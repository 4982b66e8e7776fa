"""Target shapes for formation control (thesis 5.2): the retraction r(x), the geodesic distance d and the
direction V_ij that the balancing law (5.4) needs.

* :class:`ClosedCurve` — any closed curve in 2D or 3D given as points, parametrised by arc length
  (erratum 13): for agents at arc lengths s_i, s_j on a curve of length L,
  ``d = min(|s_i − s_j|, L − |s_i − s_j|)`` and ``V_ij = −(unit tangent at r(x_i) pointing the shorter way
  towards r(x_j))`` (erratum 12: neighbours push each other apart along the shape). Polygons are closed
  curves through their vertices (corners optionally rounded); :class:`Circle` is the analytic case (5.5)–(5.6).
* :class:`Sphere` — r(x) = c + R (x − c)/‖x − c‖, d = R·angle, V_ij = −(unit tangent at r(x_i) of the great
  circle towards r(x_j)).
* :class:`Ellipsoid` — beyond the thesis: r(x) the closest point of the ellipsoid (a root of one scalar
  equation), d the chordal distance ``|r_j − r_i|`` and ``V_ij = −P_i (r_j − r_i)/d`` (P_i the projection on
  the tangent plane at r_i), so that ``V_ij/d_ij`` is the tangential gradient of ``ln d_ij``: the law (5.4)
  climbs Σ ln d over chords, the geodesic distance of an ellipsoid having no closed form.
* :class:`MovingShape` — any shape moved, scaled and rotated over time; it also supplies the velocity of
  the retraction point under the shape's own motion, the feedforward that keeps a moving formation
  from lagging behind it.

All methods are vectorised over agents: points are ``(N, dim)``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field

import numba as nb
import numpy as np

from rotorswarm.errors import ConfigError

_BLOCK = 8  # consecutive segments per bounding ball in the closest-point search
HORIZONTAL_TOL = 1e-3  # m: a closed curve whose points' heights differ by no more than this is horizontal


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 1e-12, n, 1.0)


class Shape(ABC):
    """A target shape M. ``dim`` is 2 or 3; points outside M's plane are retracted in 3D.

    A new kind of shape subclasses this with :meth:`retract`, :meth:`geodesic` and :meth:`capacity`
    (the balancing law (5.4) needs nothing else) and is made available to specifications by a
    :class:`~rotorswarm.formation.specs.ShapeType`.

    Attributes
    ----------
    dim : int
        2 for a planar shape (a closed curve), 3 for a surface.
    """

    dim: int = 3

    @abstractmethod
    def retract(self, x: np.ndarray) -> np.ndarray:
        """r(x): the closest point of M."""

    @abstractmethod
    def geodesic(self, ri: np.ndarray, rj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Geodesic distance ``d (N,)`` from r_i to r_j on M and ``V_ij (N, 3)`` (pushes i away from j)."""

    @abstractmethod
    def capacity(self, separation: float) -> int:
        """How many agents fit on M with at least ``separation`` between neighbours (along M)."""


@dataclass
class ClosedCurve(Shape):
    """A closed curve through ``points`` (M × 2 or M × 3, not repeating the first point at the end).

    Parameters
    ----------
    points : ndarray, shape (M, 2) or (M, 3)
        At least 3 points, not collinear; 2D points lie at z = 0. A repeated first point at the end is
        dropped. After construction ``points`` is ``(M, 3)``.

    Attributes
    ----------
    length : float
        The curve's length L (m).
    """

    points: np.ndarray
    _seg: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = np.asarray(self.points, float)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or len(p) < 3:
            raise ConfigError("shape.points", "a closed curve needs at least 3 points in 2D or 3D")
        if not np.isfinite(p).all():
            raise ConfigError("shape.points", "points must be finite")
        if p.shape[1] == 2:
            p = np.column_stack([p, np.zeros(len(p))])
        if np.linalg.norm(p[0] - p[-1]) < 1e-9:
            p = p[:-1]
        seg = np.roll(p, -1, axis=0) - p
        lens = np.linalg.norm(seg, axis=1)
        if (lens < 1e-9).any():
            raise ConfigError("shape.points", "repeated consecutive points")
        centred = p - p.mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv[1] < 1e-6 * max(sv[0], 1e-12):
            raise ConfigError("shape.points", "the points are collinear: no closed curve")
        self.points = p
        self._p0 = p
        self._seg = seg
        self._len = lens
        self._s0 = np.concatenate([[0.0], np.cumsum(lens)[:-1]])
        self.length = float(lens.sum())
        self._tan = seg / lens[:, None]
        # Bounding balls of blocks of consecutive segments for the exact closest-point search: a ball
        # around a block's vertices holds its segments, so ‖x − c‖ − ρ bounds their distance from below.
        starts = np.arange(0, len(p), _BLOCK)
        ends = np.minimum(starts + _BLOCK, len(p))
        ends_pt = np.roll(p, -1, axis=0)
        self._block_c = np.empty((len(starts), 3))
        self._block_r = np.empty(len(starts))
        for b, (i, j) in enumerate(zip(starts, ends, strict=True)):
            v = np.vstack([p[i:j], ends_pt[i:j]])
            c = 0.5 * (v.min(axis=0) + v.max(axis=0))
            self._block_c[b] = c
            self._block_r[b] = np.linalg.norm(v - c, axis=1).max()

    @property
    def horizontal(self) -> bool:
        """Whether the curve lies in a horizontal plane (its points' heights within ``HORIZONTAL_TOL``): such a
        curve is flown at an altitude; any other closed curve is flown in 3D, following its own height."""
        z = np.asarray(self.points, float)[:, 2]
        return bool(z.max() - z.min() <= HORIZONTAL_TOL)

    def point_at(self, s: np.ndarray) -> np.ndarray:
        """The points ``(..., 3)`` at arc lengths ``s`` (m, taken modulo the length)."""
        s = np.mod(np.asarray(s, float), self.length)
        k = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._len) - 1)
        return self._p0[k] + self._tan[k] * (s - self._s0[k])[..., None]

    def tangent_at(self, s: np.ndarray) -> np.ndarray:
        """The unit tangents ``(..., 3)`` at arc lengths ``s``, in the direction of increasing s."""
        s = np.mod(np.asarray(s, float), self.length)
        k = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self._len) - 1)
        return self._tan[k]

    def project(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest point ``r (N, 3)`` and its arc length ``s (N,)``."""
        r, s, _ = self.project_segment(x)
        return r, s

    def project_segment(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest point, its arc length and the index of its segment: exact, by a search over blocks of
        segments that skips every block whose bounding ball is farther than the best point found."""
        x = np.asarray(x, float)
        if x.shape[-1] == 2:
            x = np.column_stack([x, np.zeros(len(x))])
        x = np.ascontiguousarray(x.reshape(-1, 3))
        k = np.empty(len(x), np.int64)
        t = np.empty(len(x))
        _closest_segments(x, self._p0, self._tan, self._len, self._block_c, self._block_r, _BLOCK, k, t)
        r = self._p0[k] + self._tan[k] * t[:, None]
        return r, np.mod(self._s0[k] + t, self.length), k

    def retract(self, x: np.ndarray) -> np.ndarray:
        return self.project(x)[0]

    def arc(self, x: np.ndarray) -> np.ndarray:
        """The arc lengths ``(N,)`` of the closest points to ``x``."""
        return self.project(x)[1]

    def geodesic_from_arc(
        self, si: np.ndarray, sj: np.ndarray, tangent: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`geodesic` for agents at arc lengths ``si`` and ``sj`` (``tangent``: the tangents at ``si``)."""
        L = self.length
        fwd = np.mod(sj - si, L)
        d = np.minimum(fwd, L - fwd)
        direction = np.where(fwd <= L - fwd, 1.0, -1.0)  # the shorter way from i to j
        T = self.tangent_at(si) if tangent is None else tangent
        return d, -direction[:, None] * T

    def geodesic(self, ri: np.ndarray, rj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        _, si, seg = self.project_segment(ri)
        tan = self.tangent_at(si) if seg is None else self._tan[seg]
        return self.geodesic_from_arc(si, self.arc(rj), tan)

    def capacity(self, separation: float) -> int:
        return math.floor(self.length / separation + 1e-9)


@nb.njit(cache=True, inline="always")
def _search_block(x, i, p0, tan, length, lo, hi, best, bk, bt):  # pragma: no cover
    """The closest of segments lo..hi−1 to point x[i] if closer than ``best`` (squared distance)."""
    for j in range(lo, hi):
        rx = x[i, 0] - p0[j, 0]
        ry = x[i, 1] - p0[j, 1]
        rz = x[i, 2] - p0[j, 2]
        tj = min(max(rx * tan[j, 0] + ry * tan[j, 1] + rz * tan[j, 2], 0.0), length[j])
        ox = rx - tan[j, 0] * tj
        oy = ry - tan[j, 1] * tj
        oz = rz - tan[j, 2] * tj
        dd = ox * ox + oy * oy + oz * oz
        if dd < best:
            best, bk, bt = dd, j, tj
    return best, bk, bt


@nb.njit(cache=True)
def _closest_segments(x, p0, tan, length, block_c, block_r, block, k_out, t_out):  # pragma: no cover
    """For each point the segment (k) and the arc length along it (t) of the closest point on a polyline.

    The block with the nearest ball is searched first; any other block only if its ball could hold a
    point closer than the best so far (exact, and about one block's work for a point near the curve)."""
    nb_ = block_c.shape[0]
    m = p0.shape[0]
    lb = np.empty(nb_)
    for i in range(x.shape[0]):
        first = 0
        for b in range(nb_):
            dx = x[i, 0] - block_c[b, 0]
            dy = x[i, 1] - block_c[b, 1]
            dz = x[i, 2] - block_c[b, 2]
            g = np.sqrt(dx * dx + dy * dy + dz * dz) - block_r[b]
            lb[b] = g * g if g > 0.0 else 0.0
            if lb[b] < lb[first]:
                first = b
        best, bk, bt = _search_block(
            x, i, p0, tan, length, first * block, min(first * block + block, m), np.inf, 0, 0.0
        )
        for b in range(nb_):
            if b != first and lb[b] < best:
                best, bk, bt = _search_block(x, i, p0, tan, length, b * block, min(b * block + block, m), best, bk, bt)
        k_out[i] = bk
        t_out[i] = bt


def compile_kernels() -> None:
    """Compile (or load from numba's cache) the closest-point search now, not at the first switch to a
    curve in flight, where a control step that stalls for the compilation would upset the vehicle."""
    x = np.zeros((1, 3))
    p0 = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    tan = np.roll(p0, -1, axis=0) - p0
    ln = np.linalg.norm(tan, axis=1)
    _closest_segments(
        x, p0, tan / ln[:, None], ln, np.zeros((1, 3)), np.ones(1), _BLOCK, np.empty(1, np.int64), np.empty(1)
    )


class Circle(ClosedCurve):
    """The circle (5.5) of ``radius`` about ``center`` in the horizontal plane; retraction (5.6)."""

    def __init__(self, center: np.ndarray | tuple, radius: float) -> None:
        c = np.asarray(center, float)
        if c.shape not in ((2,), (3,)) or not np.isfinite(c).all():
            raise ConfigError("shape.center", f"must be 2 or 3 finite numbers, got {center!r}")
        if not radius > 0 or not math.isfinite(radius):
            raise ConfigError("shape.radius", f"must be > 0, got {radius}")
        self.center = np.append(c, 0.0) if c.shape == (2,) else c
        self.radius = float(radius)
        self.length = 2.0 * math.pi * self.radius
        self.points = self.point_at(np.linspace(0, self.length, 64, endpoint=False))

    def point_at(self, s: np.ndarray) -> np.ndarray:
        a = np.asarray(s, float) / self.radius
        return self.center + self.radius * np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=-1)

    def tangent_at(self, s: np.ndarray) -> np.ndarray:
        a = np.asarray(s, float) / self.radius
        return np.stack([-np.sin(a), np.cos(a), np.zeros_like(a)], axis=-1)

    def project(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, float)
        if x.shape[-1] == 2:
            x = np.column_stack([x, np.full(len(x), self.center[2])])
        v = x - self.center
        ang = np.arctan2(v[:, 1], v[:, 0])
        s = np.mod(ang, 2 * math.pi) * self.radius
        return self.point_at(s), s

    def project_segment(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, None]:
        r, s = self.project(x)
        return r, s, None


def polygon(vertices: np.ndarray, corner_radius: float | None = None, per_corner: int = 8) -> ClosedCurve:
    """A convex polygon through ``vertices`` (either orientation) with rounded corners.

    The balancing theory of 5.2 assumes a smooth shape ("a triangle with smoothed out corners"): at a
    sharp corner a whole wedge of positions retracts to one point and agents pile up there. By default
    corners are rounded with a radius of 10 % of the shortest edge; ``corner_radius=0`` keeps them sharp.

    Parameters
    ----------
    vertices : ndarray, shape (K, 2) or (K, 3)
        At least 3 vertices of a convex polygon (m).
    corner_radius : float, optional
        Radius of the rounded corners (m); None for 10 % of the shortest edge, 0 for sharp corners.
    per_corner : int
        Points per rounded corner.

    Returns
    -------
    ClosedCurve
    """
    v = np.asarray(vertices, float)
    if v.ndim != 2 or v.shape[1] not in (2, 3) or len(v) < 3:
        raise ConfigError("shape.vertices", "a polygon needs at least 3 vertices")
    if not np.isfinite(v).all():
        raise ConfigError("shape.vertices", "vertices must be finite")
    xy = v[:, :2]
    e = np.roll(xy, -1, axis=0) - xy
    cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
    if np.abs(cross).max() < 1e-9:
        raise ConfigError("shape.vertices", "the vertices are collinear")
    if not ((cross > -1e-9).all() or (cross < 1e-9).all()):
        raise ConfigError("shape.vertices", "the polygon is not convex")
    if corner_radius is None:
        corner_radius = 0.1 * float(np.min(np.linalg.norm(e, axis=1)))
    if corner_radius <= 0:
        return ClosedCurve(v)
    pts = []
    n = len(v)
    z = v[:, 2] if v.shape[1] == 3 else np.zeros(n)
    for i in range(n):
        a, b, c = xy[i - 1], xy[i], xy[(i + 1) % n]
        u1, u2 = _unit(a - b), _unit(c - b)
        half = 0.5 * math.acos(float(np.clip(u1 @ u2, -1, 1)))
        cut = min(corner_radius / math.tan(half), 0.45 * np.linalg.norm(a - b), 0.45 * np.linalg.norm(c - b))
        p1, p2 = b + u1 * cut, b + u2 * cut
        for t in np.linspace(0, 1, per_corner):  # quadratic Bézier through the corner
            q = (1 - t) ** 2 * p1 + 2 * (1 - t) * t * b + t**2 * p2
            pts.append([q[0], q[1], z[i]])
    return ClosedCurve(np.array(pts))


SMOOTH_SIN = 0.2  # sin θ below which a sphere's geodesic direction is faded out (θ > 168°)


@dataclass
class Sphere(Shape):
    """A sphere: agents spread over its surface on the complete graph (thesis 5.2).

    Parameters
    ----------
    center : ndarray, shape (3,)
        Centre (m).
    radius : float
        Radius R (m), > 0.
    """

    center: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, float)
        if self.center.shape != (3,) or not np.isfinite(self.center).all():
            raise ConfigError("shape.center", "must be 3 finite numbers")
        if not self.radius > 0:
            raise ConfigError("shape.radius", f"must be > 0, got {self.radius}")

    def retract(self, x: np.ndarray) -> np.ndarray:
        return self.center + self.radius * _unit(np.asarray(x, float) - self.center)

    def geodesic(self, ri: np.ndarray, rj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ui, uj = _unit(ri - self.center), _unit(rj - self.center)
        c = np.clip(np.einsum("...k,...k->...", ui, uj), -1.0, 1.0)
        d = self.radius * np.arccos(c)
        w = uj - c[..., None] * ui  # towards j in the tangent plane at i, of length sin θ
        # d has a cusp at the antipode (every direction is a shortest way there), and a unit V flips
        # sign across it, so the law chatters about antipodal pairs. Within sin θ < SMOOTH_SIN the
        # direction is faded out linearly to 0, the symmetric (sub)gradient at the antipode.
        t = w / np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), SMOOTH_SIN)
        return d, -t

    def capacity(self, separation: float) -> int:
        # Spherical caps of angular radius θ/2 with θ = separation/R cannot overlap.
        th = separation / self.radius
        if th >= math.pi:
            return 1
        return math.floor(2.0 / (1.0 - math.cos(th / 2.0)) + 1e-9)


ELLIPSOID_NEWTON_STEPS = 60  # the closest-point iteration converges (monotonically) in far fewer


@dataclass
class Ellipsoid(Shape):
    """An ellipsoid (beyond the thesis): agents spread over its surface on the complete graph.

    Points are ``c + Q y`` with ``Σ (y_k / a_k)² = 1`` in the ellipsoid's own axes (``Q``'s columns).

    Parameters
    ----------
    center : ndarray, shape (3,)
        Centre c (m).
    semi_axes : ndarray, shape (3,)
        Semi-axes a (m), each > 0, along the axes of ``rotation``.
    rotation : ndarray, shape (3, 3), optional
        Q: the ellipsoid's axes as columns, in world coordinates (a rotation matrix); default the world axes.
    """

    center: np.ndarray
    semi_axes: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        self.center = np.asarray(self.center, float)
        if self.center.shape != (3,) or not np.isfinite(self.center).all():
            raise ConfigError("shape.center", "must be 3 finite numbers")
        a = np.asarray(self.semi_axes, float)
        if a.shape != (3,) or not np.isfinite(a).all() or not (a > 0).all():
            raise ConfigError("shape.semi_axes", f"must be 3 positive numbers, got {self.semi_axes!r}")
        self.semi_axes = a
        Q = np.asarray(self.rotation, float)
        if Q.shape != (3, 3) or not np.isfinite(Q).all() or not np.allclose(Q.T @ Q, np.eye(3), atol=1e-6):
            raise ConfigError("shape.rotation", "must be a 3×3 rotation matrix")
        if np.linalg.det(Q) < 0:
            raise ConfigError("shape.rotation", "must be a rotation (determinant +1), not a reflection")
        self.rotation = Q

    @property
    def size(self) -> float:
        """The radius of the sphere of the same volume, (a b c)^(1/3) (m)."""
        return float(np.prod(self.semi_axes) ** (1.0 / 3.0))

    def _closest_local(self, y: np.ndarray) -> np.ndarray:
        # The closest point p of Σ (p_k/a_k)² = 1 to y satisfies p_k = a_k² y_k / (a_k² + t) for the root
        # t > −min a_k² of F(t) = Σ (a_k y_k / (a_k² + t))² − 1. F is convex and decreasing there, so
        # Newton's method from the left of the root rises monotonically onto it; t0 = max_k (a_k |y_k| − a_k²)
        # is such a start (each term alone makes F ≥ 0 there).
        a2 = self.semi_axes**2
        lo = -a2.min() * (1.0 - 1e-12)
        t = np.maximum(np.max(self.semi_axes * np.abs(y) - a2, axis=1), lo)
        ay2 = a2 * y * y
        for _ in range(ELLIPSOID_NEWTON_STEPS):
            q = 1.0 / (a2 + t[:, None])
            f = np.sum(ay2 * q * q, axis=1) - 1.0
            df = -2.0 * np.sum(ay2 * q * q * q, axis=1)
            step = f / np.where(df < 0, df, -1.0)
            t_new = np.maximum(t - step, lo)
            if np.all(np.abs(t_new - t) <= 1e-13 * (1.0 + np.abs(t))):
                t = t_new
                break
            t = t_new
        p = a2 * y / (a2 + t[:, None])
        # A point on a plane of symmetry inside the ellipsoid may have its root at the pole −min a_k²
        # (the closest point is then off that plane): complete the smallest axis from the others.
        k = int(np.argmin(self.semi_axes))
        rest = np.sum(np.delete((p / self.semi_axes) ** 2, k, axis=1), axis=1)
        off = np.abs(np.sum((p / self.semi_axes) ** 2, axis=1) - 1.0) > 1e-9
        if off.any():
            sign = np.where(y[off, k] < 0, -1.0, 1.0)
            p[off, k] = sign * self.semi_axes[k] * np.sqrt(np.maximum(0.0, 1.0 - rest[off]))
        return p

    def retract(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        y = (np.atleast_2d(x) - self.center) @ self.rotation
        r = self.center + self._closest_local(y) @ self.rotation.T
        return r.reshape(x.shape)

    def normal(self, r: np.ndarray) -> np.ndarray:
        """The outward unit normal ``(N, 3)`` at points ``r`` ``(N, 3)`` of the surface."""
        y = (np.asarray(r, float) - self.center) @ self.rotation
        return _unit(y / self.semi_axes**2) @ self.rotation.T

    def geodesic(self, ri: np.ndarray, rj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ri, rj = np.asarray(ri, float), np.asarray(rj, float)
        chord = rj - ri
        d = np.linalg.norm(chord, axis=-1)
        nrm = self.normal(ri.reshape(-1, 3)).reshape(ri.shape)
        w = chord - np.sum(chord * nrm, axis=-1, keepdims=True) * nrm
        return d, -w / np.maximum(d, 1e-12)[..., None]

    def area(self) -> float:
        """The surface area (m²), by the midpoint rule on the (θ, φ) parametrisation (relative error ~1e-5)."""
        a, b, c = self.semi_axes
        th = (np.arange(400) + 0.5) * np.pi / 400
        ph = (np.arange(800) + 0.5) * 2 * np.pi / 800
        T, P = np.meshgrid(th, ph, indexing="ij")
        st, ct, sp, cp = np.sin(T), np.cos(T), np.sin(P), np.cos(P)
        # |∂r/∂θ × ∂r/∂φ| for r = (a sinθ cosφ, b sinθ sinφ, c cosθ)
        n = np.stack([b * c * st * st * cp, a * c * st * st * sp, a * b * st * ct])
        return float(np.linalg.norm(n, axis=0).sum() * (np.pi / 400) * (2 * np.pi / 800))

    def capacity(self, separation: float) -> int:
        # The sphere's cap bound (Sphere.capacity) on the sphere of the same area: an estimate (exact for a
        # sphere), not a bound, on a surface whose curvature varies.
        return Sphere(np.zeros(3), math.sqrt(self.area() / (4 * math.pi))).capacity(separation)

    def outline(self, n: int = 180) -> np.ndarray:
        """Points to draw it with: its three principal ellipses, ``n`` points in all."""
        a = np.linspace(0, 2 * np.pi, max(3, n // 3), endpoint=False)
        c, s, z = np.cos(a), np.sin(a), np.zeros_like(a)
        loops = [np.column_stack(v) for v in ((c, s, z), (c, z, s), (z, c, s))]
        return self.center + (np.vstack(loops) * self.semi_axes) @ self.rotation.T


@dataclass
class MovingShape(Shape):
    """``shape`` placed at ``center(t)``, scaled by ``scale(t)`` and rotated by ``rotation(t)`` (3×3).

    Call :meth:`at` with the time before using it as a shape.

    Parameters
    ----------
    shape : Shape
        The shape about the origin, at scale 1.
    center : callable
        ``center(t) -> (3,)``: where the shape's origin is at time t (m).
    scale : callable
        ``scale(t) -> float``: its size factor at t.
    rotation : callable
        ``rotation(t) -> (3, 3)``: its rotation at t.
    t : float
        The time the shape is evaluated at (set by :meth:`at`).
    """

    shape: Shape
    center: Callable[[float], np.ndarray] = lambda t: np.zeros(3)
    scale: Callable[[float], float] = lambda t: 1.0
    rotation: Callable[[float], np.ndarray] = lambda t: np.eye(3)
    t: float = 0.0

    def at(self, t: float) -> MovingShape:
        """This shape, evaluated at time ``t`` from now on (returns itself)."""
        self.t = t
        return self

    def _to_local(self, x: np.ndarray, t: float) -> np.ndarray:
        return ((np.asarray(x, float) - self.center(t)) @ self.rotation(t)) / self.scale(t)

    def _to_world(self, xl: np.ndarray, t: float) -> np.ndarray:
        return self.center(t) + self.scale(t) * xl @ self.rotation(t).T

    def retract(self, x: np.ndarray) -> np.ndarray:
        return self._to_world(self.shape.retract(self._to_local(x, self.t)), self.t)

    def geodesic(self, ri: np.ndarray, rj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, V = self.shape.geodesic(self._to_local(ri, self.t), self._to_local(rj, self.t))
        return d * self.scale(self.t), V @ self.rotation(self.t).T

    def feedforward(self, x: np.ndarray, h: float = 1e-3) -> np.ndarray:
        """Velocity of each agent's retraction point carried by the shape's motion (local point held)."""
        xl = self.shape.retract(self._to_local(x, self.t))
        return (self._to_world(xl, self.t + h) - self._to_world(xl, self.t - h)) / (2 * h)

    def capacity(self, separation: float) -> int:
        return self.shape.capacity(separation / self.scale(self.t))
