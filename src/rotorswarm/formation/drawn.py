"""Shapes drawn by the operator (thesis 5.4.1): fit and classify a closed stroke.

The thesis fitted a Leap Motion drawing with one 2nd-order polynomial (a circle) or a few 1st-order ones
(a polygon). Here a stroke of 2D points (mouse, pen, hand tracker) is

1. checked: enough points, long enough, closed (end within 20 % of the stroke's size of its start),
   not self-intersecting — otherwise refused with the reason;
2. resampled by arc length and simplified (Ramer–Douglas–Peucker on the closed curve, tolerance 5 % of
   its size) into corners, and fitted with a least-squares circle (Kåsa);
3. classified: three corners → triangle; four with right angles → rectangle; a small circle residual
   (< 4 % of the radius) with many corners → circle; up to eight corners joined by straight edges (the
   stroke within 1.5 % of its size of the polygon, RMS) → polygon; otherwise a free closed curve. Each
   class comes with its centre and size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rotorswarm.errors import ConfigError


@dataclass(frozen=True)
class DrawnShape:
    kind: str  # "circle" | "triangle" | "rectangle" | "polygon" | "curve"
    center: np.ndarray
    size: float  # radius for a circle, else the circumradius about the centre
    vertices: np.ndarray  # corners (polygons) or the resampled curve (circle, curve)


def _resample(p: np.ndarray, n: int) -> np.ndarray:
    closed = np.vstack([p, p[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.column_stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])])


def _segments_intersect(a, b, c, d) -> bool:
    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    return (o1 * o2 < 0) and (o3 * o4 < 0)


def _self_intersects(p: np.ndarray) -> bool:
    n = len(p)
    closed = np.vstack([p, p[:1]])
    for i in range(n):
        for j in range(i + 2, n):
            if i < 3 and j > n - 4:  # where the stroke closes, a hand's overlap is not a crossing
                continue
            if _segments_intersect(closed[i], closed[i + 1], closed[j], closed[j + 1]):
                return True
    return False


def _rdp(points: np.ndarray, eps: float) -> list[int]:
    """Indices kept by Ramer–Douglas–Peucker on an open polyline."""
    keep = [0, len(points) - 1]
    stack = [(0, len(points) - 1)]
    while stack:
        i, j = stack.pop()
        if j <= i + 1:
            continue
        a, b = points[i], points[j]
        ab = b - a
        L = np.linalg.norm(ab)
        seg = points[i + 1 : j] - a
        if L < 1e-12:
            d = np.linalg.norm(seg, axis=1)
        else:
            d = np.abs(ab[0] * seg[:, 1] - ab[1] * seg[:, 0]) / L
        k = int(np.argmax(d))
        if d[k] > eps:
            m = i + 1 + k
            keep.append(m)
            stack += [(i, m), (m, j)]
    return sorted(set(keep))


def _corners(p: np.ndarray, eps: float) -> np.ndarray:
    # Split the closed curve at its two farthest-apart points and simplify both halves.
    c = p.mean(axis=0)
    i0 = int(np.argmax(np.linalg.norm(p - c, axis=1)))
    q = np.roll(p, -i0, axis=0)
    i1 = int(np.argmax(np.linalg.norm(q - q[0], axis=1)))
    a = _rdp(q[: i1 + 1], eps)
    b = [i1 + k for k in _rdp(np.vstack([q[i1:], q[:1]]), eps)]
    idx = sorted(set(a + [k for k in b if k < len(q)]))
    corners = q[idx]
    # Drop nearly straight "corners" (collinear neighbours), repeatedly.
    changed = True
    while changed and len(corners) > 3:
        changed = False
        for k in range(len(corners)):
            u = corners[k] - corners[k - 1]
            v = corners[(k + 1) % len(corners)] - corners[k]
            cosang = u @ v / (np.linalg.norm(u) * np.linalg.norm(v) + 1e-12)
            if cosang > np.cos(np.deg2rad(20)):
                corners = np.delete(corners, k, axis=0)
                changed = True
                break
    return corners


def _polyline_rms(p: np.ndarray, corners: np.ndarray) -> float:
    """RMS distance of the stroke's points to the closed polygon through ``corners``."""
    a = corners
    b = np.roll(corners, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("pkd,kd->pk", p[:, None, :] - a[None], ab) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0, 1)
    d = np.linalg.norm(p[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2).min(axis=1)
    return float(np.sqrt(np.mean(d * d)))


def _circle_fit(p: np.ndarray) -> tuple[np.ndarray, float, float]:
    A = np.column_stack([2 * p, np.ones(len(p))])
    b = np.sum(p * p, axis=1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    r = float(np.sqrt(max(sol[2] + c @ c, 1e-12)))
    resid = float(np.sqrt(np.mean((np.linalg.norm(p - c, axis=1) - r) ** 2)))
    return c, r, resid


def fit_stroke(points: np.ndarray, min_points: int = 12, min_size: float = 1e-3) -> DrawnShape:
    """Fit and classify a closed stroke ``(K, 2)``; bad strokes raise :class:`ConfigError` with the reason."""
    p = np.asarray(points, float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ConfigError("stroke", f"must be a list of [x, y] points, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ConfigError("stroke", "contains NaN or infinite coordinates")
    if len(p) < min_points:
        raise ConfigError("stroke", f"too short: {len(p)} points, need at least {min_points}")
    size = float(np.max(np.ptp(p, axis=0)))
    if size < min_size:
        raise ConfigError("stroke", "too small: the points are (nearly) all in one place")
    length = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
    if np.linalg.norm(p[-1] - p[0]) > 0.2 * size:
        raise ConfigError("stroke", "not closed: the stroke must end near where it started")
    q = _resample(p, 96)
    if _self_intersects(q):
        raise ConfigError("stroke", "self-intersecting: a formation shape must be a simple closed curve")
    if length < 2.0 * size:
        raise ConfigError("stroke", "degenerate: it encloses (almost) no area")
    c, r, resid = _circle_fit(q)
    corners = _corners(q, 0.05 * size)
    k = len(corners)
    center = corners.mean(axis=0) if k <= 8 else c
    if resid < 0.04 * r and k >= 6:
        return DrawnShape("circle", c, r, q)
    straight = _polyline_rms(q, corners) < 0.02 * size
    if k == 3 and straight:
        return DrawnShape("triangle", center, float(np.max(np.linalg.norm(corners - center, axis=1))), corners)
    if k == 4 and straight:
        ang = []
        for i in range(4):
            u = corners[i - 1] - corners[i]
            v = corners[(i + 1) % 4] - corners[i]
            ang.append(np.degrees(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1))))
        kind = "rectangle" if max(abs(a - 90) for a in ang) < 20 else "polygon"
        return DrawnShape(kind, center, float(np.max(np.linalg.norm(corners - center, axis=1))), corners)
    if resid < 0.04 * r:
        return DrawnShape("circle", c, r, q)
    if k <= 8 and _polyline_rms(q, corners) < 0.02 * size:  # straight edges between sharp corners
        return DrawnShape("polygon", center, float(np.max(np.linalg.norm(corners - center, axis=1))), corners)
    return DrawnShape("curve", c, float(np.max(np.linalg.norm(q - c, axis=1))), q)
