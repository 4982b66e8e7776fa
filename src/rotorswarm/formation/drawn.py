"""Shapes drawn by the operator (thesis 5.4.1): fit and classify a closed stroke.

The thesis fitted a Leap Motion drawing with one 2nd-order polynomial (a circle) or a few 1st-order ones
(a polygon). Here a stroke of 2D points (mouse, pen, hand tracker), as a hand draws it — jittery, sampled
unevenly, overshooting its corners, with hooks where the pen went down and up — is

1. checked: enough points, not all in one place;
2. closed: the stroke is cut where its two ends (each end's first quarter) come closest, counting each
   metre cut off as half a metre of gap, which drops hooks at the ends and the overlap where the hand
   went past its start; if the ends come nowhere within 20 % of the stroke's size of each other it is
   refused as not closed, with the distance;
3. smoothed: resampled by arc length (so that uneven drawing speed does not matter) and smoothed with a
   Gaussian along the closed curve whose width follows the pen's jitter (estimated from the stroke: the
   noisier the stroke, the wider, between 0.6 % and 3 % of its length);
4. cleaned: spikes (the pen going past a corner, or back along a side, and returning: two points of
   the curve close together with much stroke between them) and small loops (a crossing that cuts off
   less than 20 % of the stroke and under 30 % of its size: a corner drawn with a loop, a doubled
   corner) are cut out. A crossing that remains (a figure eight) is refused, naming where it is: the
   point and how far along the stroke;
5. classified by the model that explains the curve beyond its jitter (the RMS distance off the model,
   less what the smoothing took away): corners are found on the smoothed curve by Ramer–Douglas–Peucker
   at tolerances of 3–8 % of the size; sides shorter than a third of the typical side (a doubled or
   bevelled corner) and corners turning by less than 20° are merged away; each side's line is refitted
   (robustly, by least squares) to the stroke's points nearest it away from its ends and the corners
   put where adjacent lines meet, so that a rounded or overshot corner gets its true vertex. A polygon
   of up to eight corners is taken, the fewest corners first, if the stroke is within 0.6 % of its size
   of it beyond the jitter (not counting the stroke outside the polygon within 15 % of a side of a corner:
   the pen running past a corner by up to a tenth of a side and turning back onto the next, in a spike, a
   straight return or a rounded turn, issue #33), much nearer to it than to the best circle, and its sides do not bend (no
   side's middle stands out from its ends by more than 2 % of its length beyond three standard errors):
   three corners → triangle; four with right angles → rectangle; otherwise polygon. Else a least-squares
   circle within 3.5 % of its radius → circle; otherwise a free closed curve. Each class comes with its
   centre and size.

Bad strokes raise :class:`ConfigError` with the field ``stroke`` and the defect.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from rotorswarm.errors import ConfigError

_N = 256  # points of the resampled closed curve
_N_OUT = 96  # points of a fitted circle's or curve's outline
_CLOSE_GAP = 0.2  # ends farther apart than this fraction of the size: not closed
_LOOP_ARC, _LOOP_EXTENT = 0.2, 0.3  # a crossing cutting off less stroke and size than these: a small loop
_SPIKE_RATIO, _SPIKE_NEAR = 0.3, 0.06  # a spike: points this close (per stroke between them, and per size)
_BEND_SE = 3.0  # a side bends if its middle stands out by more than this many standard errors
_POLY_MISFIT, _POLY_BEND = 0.006, 0.02  # a polygon: RMS off it beyond the jitter (per size), sides' bend
_CIRCLE_MISFIT = 0.035  # a circle: RMS off it beyond the jitter, per radius
_OVERSHOOT = 0.15  # a corner's overshoot not counted against a polygon: outside it, this near (per side)
_SMOOTH_LEFT, _SMOOTH_MAX = 0.005, 0.03  # jitter left after smoothing (per size); widest smoothing (per length)


@dataclass(frozen=True)
class DrawnShape:
    kind: str  # "circle" | "triangle" | "rectangle" | "polygon" | "curve"
    center: np.ndarray
    size: float  # radius for a circle, else the circumradius about the centre
    vertices: np.ndarray  # corners (polygons) or the resampled curve (circle, curve)


def _cumlen(p: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def _interp(t: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    if v.ndim == 1:
        return np.interp(t, s, v)
    return np.column_stack([np.interp(t, s, v[:, d]) for d in range(v.shape[1])])


def _resample_closed(q: np.ndarray, *others: np.ndarray, n: int = _N) -> tuple[np.ndarray, ...]:
    """Resample the closed curve ``q`` at ``n`` points evenly spaced in arc length, and ``others`` with it."""
    s = _cumlen(np.vstack([q, q[:1]]))
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return tuple(_interp(t, s, np.concatenate([v, v[:1]])) for v in (q, *others))


def _resample(p: np.ndarray, n: int) -> np.ndarray:
    return _resample_closed(p, n=n)[0]


def _crossings(q: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    """Pairs of segments ``(i, j)``, ``i < j``, of the closed polyline that cross, with the crossing point."""
    a, b = q, np.roll(q, -1, axis=0)
    d = b - a

    def orient(p, r, x):  # orientation of x about the segment p→r, for every pair
        return (r[..., 0] - p[..., 0]) * (x[..., 1] - p[..., 1]) - (r[..., 1] - p[..., 1]) * (x[..., 0] - p[..., 0])

    A, B = a[:, None, :], b[:, None, :]
    C, D = a[None, :, :], b[None, :, :]
    hit = (orient(A, B, C) * orient(A, B, D) < 0) & (orient(C, D, A) * orient(C, D, B) < 0)
    hit = np.triu(hit, 2)
    hit[0, -1] = False
    out = []
    for i, j in zip(*np.nonzero(hit), strict=True):
        den = d[i, 0] * d[j, 1] - d[i, 1] * d[j, 0]
        if abs(den) <= 1e-9 * np.linalg.norm(d[i]) * np.linalg.norm(d[j]):
            continue  # (nearly) collinear: the orientation signs are rounding, not a crossing (a spike's retrace)
        t = ((a[j, 0] - a[i, 0]) * d[j, 1] - (a[j, 1] - a[i, 1]) * d[j, 0]) / den
        out.append((int(i), int(j), a[i] + t * d[i]))
    return out


def _cut_small_loop(q, q0, f, size):
    """Cut out the smallest small loop; refuse a crossing that encloses a large part of the stroke."""
    n = len(q)
    small = None
    for i, j, x in _crossings(q):
        inner = np.arange(i + 1, j + 1)
        outer = np.concatenate([np.arange(j + 1, n), np.arange(0, i + 1)])
        part = inner if len(inner) <= len(outer) else outer
        extent = float(np.max(np.ptp(q[part], axis=0))) if len(part) > 1 else 0.0
        if len(part) > _LOOP_ARC * n or extent > _LOOP_EXTENT * size:
            raise ConfigError(
                "stroke",
                f"self-intersecting: crosses itself near ({x[0]:.2f}, {x[1]:.2f}), "
                f"{100 * f[i]:.0f} % along the stroke; a formation shape must be a simple closed curve",
            )
        if small is None or len(part) < len(small[0]):
            small = (part, i, x)
    if small is None:
        return None
    part, i, x = small
    keep = np.setdiff1d(np.arange(n), part)
    q, q0, f = q.copy(), q0.copy(), f.copy()
    q[i] = x
    return q[keep], q0[keep], f[keep]


def _cut_spike(q, q0, f, size, ds):
    """Cut out the widest spike: points close together with much more stroke between them."""
    n = len(q)
    best = None
    for m in range(4, int(_LOOP_ARC * n) + 1):
        d = np.linalg.norm(q - np.roll(q, -m, axis=0), axis=1)
        ok = (d < _SPIKE_RATIO * m * ds) & (d < _SPIKE_NEAR * size)
        if ok.any():
            best = (m, int(np.flatnonzero(ok)[np.argmin(d[ok])]))
    if best is None:
        return None
    m, i = best
    cut = (i + 1 + np.arange(m - 1)) % n
    keep = np.setdiff1d(np.arange(n), cut)
    return q[keep], q0[keep], f[keep]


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


def _corner_indices(p: np.ndarray, eps: float) -> list[int]:
    # Split the closed curve at its two farthest-apart points and simplify both halves.
    n = len(p)
    c = p.mean(axis=0)
    i0 = int(np.argmax(np.linalg.norm(p - c, axis=1)))
    q = np.roll(p, -i0, axis=0)
    i1 = int(np.argmax(np.linalg.norm(q - q[0], axis=1)))
    a = _rdp(q[: i1 + 1], eps)
    b = [i1 + k for k in _rdp(np.vstack([q[i1:], q[:1]]), eps)]
    return sorted({(k + i0) % n for k in a + b if k < n})


def _fit_line(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    c = x.mean(axis=0)
    _, _, vt = np.linalg.svd(x - c, full_matrices=False)
    return c, vt[0]


def _fit_line_robust(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A line through ``x``, refitted without the points far off it (a spike's stub, a hook)."""
    c, d = _fit_line(x)
    off = np.abs((x - c) @ np.array([-d[1], d[0]]))
    keep = off <= 2.5 * 1.4826 * np.median(off) + 1e-12
    return _fit_line(x[keep]) if keep.sum() >= 4 else (c, d)


def _meet(l1, l2) -> np.ndarray | None:
    (c1, d1), (c2, d2) = l1, l2
    den = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(den) < np.sin(np.deg2rad(12)):
        return None
    t = ((c2[0] - c1[0]) * d2[1] - (c2[1] - c1[1]) * d2[0]) / den
    return c1 + t * d1


def _polygon(q: np.ndarray, q0: np.ndarray, size: float, sig: float, eps: float = 0.05):
    """Corners of the polygon that the closed curve ``q`` draws, or None; with the sides' total bend (rad).

    ``q`` is the smoothed curve and ``q0`` the same points before smoothing (``sig``: the smoothing's
    width in points); side lines are fitted to ``q`` on the middle of each side, then refined on ``q0``.
    """
    n = len(q)
    idx = _corner_indices(q, eps * size)
    for _ in range(40):
        k = len(idx)
        if k < 3 or k > 16:
            return None, np.inf
        lines = []
        for m in range(k):
            a, length = idx[m], (idx[(m + 1) % k] - idx[m]) % n
            trim = max(int(0.15 * length), int(np.ceil(2 * sig)))
            if length - 2 * trim < 4:
                trim = max(0, (length - 4) // 2)
            lines.append(_fit_line(q[(a + trim + np.arange(length - 2 * trim + 1)) % n]))
        verts, drop = [], None
        for m in range(k):
            v = _meet(lines[m - 1], lines[m])
            if v is None or np.linalg.norm(v - q[idx[m]]) > 0.3 * size:
                drop = [m]
                break
            verts.append(v)
        if drop is None:
            V = np.array(verts)
            sides = np.linalg.norm(np.roll(V, -1, axis=0) - V, axis=1)
            turns = []
            for m in range(k):
                u, w = V[m] - V[m - 1], V[(m + 1) % k] - V[m]
                turns.append(np.arccos(np.clip(u @ w / (np.linalg.norm(u) * np.linalg.norm(w) + 1e-12), -1, 1)))
            short = int(np.argmin(sides))
            if k > 3 and sides[short] < np.median(sides) / 3:
                # A doubled or bevelled corner: the two corners of a short side become one.
                a, b = idx[short], idx[(short + 1) % k]
                merged = (a + ((b - a) % n) // 2) % n
                idx = sorted({*[i for i in idx if i not in (a, b)], merged})
                continue
            if k > 3 and min(turns) < np.deg2rad(20):
                drop = [int(np.argmin(turns))]
        if drop is not None:
            idx = [i for t, i in enumerate(idx) if t not in drop]
            continue
        return _refine(V, q0, q)
    return None, np.inf


def _refine(V: np.ndarray, p: np.ndarray, ps: np.ndarray, rounds: int = 4) -> tuple[np.ndarray | None, float]:
    """Refit each side's line to the points nearest it (away from its ends) and meet them again.

    Also returns the sides' bend: the largest bulge of a side's smoothed points ``ps`` (the same points
    as ``p``, smoothed): how far its middle stands out beyond its ends (outwards positive), per side
    length.
    """
    k = len(V)
    for _ in range(rounds + 1):
        a, b = V, np.roll(V, -1, axis=0)
        ab = b - a
        t = np.einsum("pkd,kd->pk", p[:, None, :] - a[None], ab) / np.maximum(np.sum(ab * ab, axis=1), 1e-12)
        tc = np.clip(t, 0, 1)
        d = np.linalg.norm(p[:, None, :] - (a[None] + tc[..., None] * ab[None]), axis=2)
        side = np.argmin(d, axis=1)
        ts = t[np.arange(len(p)), side]
        lines = []
        for m in range(k):
            sel = p[(side == m) & (ts > 0.1) & (ts < 0.9)]
            if len(sel) < 4:
                return None, np.inf
            lines.append(_fit_line_robust(sel))
        if _ == rounds:
            break
        new = [_meet(lines[m - 1], lines[m]) for m in range(k)]
        if any(v is None for v in new):
            return None, np.inf
        V = np.array(new)
    area = 0.5 * np.sum(V[:, 0] * np.roll(V[:, 1], -1) - np.roll(V[:, 0], -1) * V[:, 1])
    bend = 0.0
    for m in range(k):
        ab = V[(m + 1) % k] - V[m]
        Ls = np.linalg.norm(ab)
        normal_out = np.sign(area) * np.array([ab[1], -ab[0]]) / Ls
        mine = side == m
        mid, ends = mine & (ts > 0.3) & (ts < 0.7), mine & (((ts > 0.08) & (ts < 0.25)) | ((ts > 0.75) & (ts < 0.92)))
        if mid.sum() >= 3 and ends.sum() >= 3:  # an arc's middle stands out from its ends, a straight side's not
            om, oe = (p[mid] - V[m]) @ normal_out, (p[ends] - V[m]) @ normal_out
            se = np.sqrt(np.var(om) / len(om) + np.var(oe) / len(oe))
            bend = max(bend, float(np.mean(om) - np.mean(oe) - _BEND_SE * se) / Ls)
    return V, bend


def _inside(p: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Whether each point of ``p`` lies inside the closed polygon ``V`` (even–odd rule, a ray along +x)."""
    a, b = V, np.roll(V, -1, axis=0)
    px, py = p[:, 0:1], p[:, 1:2]
    crosses = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    dy = np.where(b[:, 1] != a[:, 1], b[:, 1] - a[:, 1], 1e-300)
    x_at = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / dy[None, :]
    return (np.sum(crosses & (px < x_at), axis=1) % 2) == 1


def _polyline_rms(p: np.ndarray, corners: np.ndarray, trim: float = 0.0, overshoot: float = 0.0) -> float:
    """RMS distance of the stroke's points to the closed polygon through ``corners`` (without the farthest
    ``trim`` of them).

    ``overshoot``: points outside the polygon within this fraction of the adjacent sides' mean length of a
    corner are not counted: a hand that draws a corner runs past it and turns back (spiked, rounded or
    looped back onto the next side), and that excursion is how the corner was drawn, not evidence against it.
    Points inside (a corner cut or rounded off) always count."""
    a = corners
    b = np.roll(corners, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("pkd,kd->pk", p[:, None, :] - a[None], ab) / np.maximum(np.sum(ab * ab, axis=1), 1e-12), 0, 1)
    d = np.linalg.norm(p[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2).min(axis=1)
    if overshoot > 0:
        sides = np.linalg.norm(ab, axis=1)
        reach = overshoot * 0.5 * (sides + np.roll(sides, 1))  # corner k: between sides k − 1 and k
        near = (np.linalg.norm(p[:, None, :] - a[None], axis=2) < reach[None]).any(axis=1)
        keep = ~(near & ~_inside(p, corners))
        if keep.sum() >= max(8, len(p) // 2):
            d = d[keep]
    if trim > 0:
        d = np.sort(d)[: max(1, round((1 - trim) * len(d)))]
    return float(np.sqrt(np.mean(d * d)))


def _circle_fit(p: np.ndarray, w: np.ndarray | None = None) -> tuple[np.ndarray, float, float]:
    """Least-squares (Kåsa) circle through ``p``, optionally weighted: centre, radius, RMS radial residual."""
    w = np.ones(len(p)) if w is None else w
    sw = np.sqrt(w)
    A = np.column_stack([2 * p, np.ones(len(p))]) * sw[:, None]
    b = np.sum(p * p, axis=1) * sw
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    c = sol[:2]
    r = float(np.sqrt(max(sol[2] + c @ c, 1e-12)))
    resid = float(np.sqrt(np.average((np.linalg.norm(p - c, axis=1) - r) ** 2, weights=w)))
    return c, r, resid


def _close(p1: np.ndarray, size: float, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closed part of the (pre-smoothed) stroke and each point's fraction along it; or refused."""
    s = _cumlen(p1)
    t = np.linspace(0.0, s[-1], 512)
    u = _interp(t, s, p1)
    ia, ib = np.flatnonzero(t <= 0.25 * s[-1]), np.flatnonzero(t >= 0.75 * s[-1])
    D = np.linalg.norm(u[ia][:, None, :] - u[ib][None, :, :], axis=2)
    # Cut where the ends come closest, but not for less than half the stroke cut off: a hook or an overlap
    # brings the ends closer by about its length, a figure eight's crossing does not.
    cost = D + 0.5 * (t[ia][:, None] + (t[-1] - t[ib][None, :]))
    closes = D <= _CLOSE_GAP * size
    if not closes.any():
        gap = float(np.linalg.norm(raw[-1] - raw[0]))
        raise ConfigError(
            "stroke",
            f"not closed: the ends are {gap:.2f} m apart, more than {100 * _CLOSE_GAP:.0f} % of the stroke's "
            f"{size:.2f} m size; the stroke must end near where it started",
        )
    a, b = np.unravel_index(np.argmin(np.where(closes, cost, np.inf)), cost.shape)
    i, j = ia[a], ib[b]
    return u[i : j + 1], t[i : j + 1] / s[-1]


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
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    p = p[np.concatenate([[True], step > 1e-9 * size])]
    raw_s = _cumlen(p)
    length = float(raw_s[-1])
    if length < 2.0 * size:
        raise ConfigError("stroke", "degenerate: it encloses (almost) no area")
    # Pre-smoothing over a few samples, so that the arc length is not mostly jitter.
    p1 = gaussian_filter1d(p, 1.0, axis=0, mode="nearest") if len(p) >= 24 else p
    loop, frac = _close(p1, size, p)
    L1 = _cumlen(p1)[-1]
    raw_frac = _cumlen(p1) / L1

    q0, f = _resample_closed(loop, frac)
    L = float(_cumlen(np.vstack([q0, q0[:1]]))[-1])
    ds = L / _N
    # The pen's jitter, from the raw points' distances to a moderately smoothed curve.
    inside = (raw_frac >= frac[0]) & (raw_frac <= frac[-1])
    ref = gaussian_filter1d(q0, 0.02 * _N, axis=0, mode="wrap")
    pr = p[inside] if inside.sum() >= 8 else p
    dist = np.min(np.linalg.norm(pr[:, None, :] - ref[None, :, :], axis=2), axis=1)
    jitter = float(np.median(dist) / 0.674)
    density = max(len(pr), 1) / L
    want = (jitter / (_SMOOTH_LEFT * size)) ** 2  # points to average so that little jitter is left
    sig_len = float(np.clip(want / (2 * np.sqrt(np.pi) * density), 0.006 * L, _SMOOTH_MAX * L))
    sig = sig_len / ds
    q = gaussian_filter1d(q0, sig, axis=0, mode="wrap")
    # Clean up: spikes and small loops out, until none is left; a large crossing is refused.
    for _ in range(40):
        cut = _cut_spike(q, q0, f, size, L / len(q))
        if cut is None:
            cut = _cut_small_loop(q, q0, f, size)
        if cut is None:
            break
        q, q0, f = _resample_closed(*cut)
    else:
        raise ConfigError("stroke", "too tangled: too many loops and spikes to clean up")
    q = gaussian_filter1d(q, 1.0, axis=0, mode="wrap")
    _, sv, _ = np.linalg.svd(q - q.mean(axis=0), full_matrices=False)
    if sv[1] / np.sqrt(len(q)) < 0.02 * size:
        raise ConfigError("stroke", "degenerate: it encloses (almost) no area")
    noise = float(np.sqrt(np.mean(np.sum((q0 - q) ** 2, axis=1))))  # what smoothing took away

    def misfit(rms: float) -> float:  # RMS distance off the model beyond the jitter
        return float(np.sqrt(max(rms * rms - noise * noise, 0.0)))

    c, r, _ = _circle_fit(q0)
    circle_misfit = misfit(float(np.sqrt(np.mean((np.linalg.norm(q0 - c, axis=1) - r) ** 2))))
    out = _resample(q, _N_OUT)
    # Polygons from corners found at a few tolerances: the one with the fewest corners that explains the
    # stroke (straight sides, the stroke near it, and much nearer than the circle).
    fits = []
    for eps in (0.03, 0.04, 0.05, 0.065, 0.08):
        V, bend = _polygon(q, q0, size, sig * len(q) / _N, eps)
        if V is None or len(V) > 8:
            continue
        poly_misfit = misfit(_polyline_rms(q0, V, trim=0.05, overshoot=_OVERSHOOT))
        if poly_misfit < _POLY_MISFIT * size and poly_misfit < 0.6 * circle_misfit and bend < _POLY_BEND:
            fits.append((len(V), poly_misfit, eps, V))
    if fits:
        k, _, _, V = min(fits, key=lambda fit: fit[:3])
        center = V.mean(axis=0)
        radius = float(np.max(np.linalg.norm(V - center, axis=1)))
        kind = "triangle" if k == 3 else "polygon"
        if k == 4:
            ang = []
            for i in range(4):
                u, v = V[i - 1] - V[i], V[(i + 1) % 4] - V[i]
                ang.append(np.degrees(np.arccos(np.clip(u @ v / (np.linalg.norm(u) * np.linalg.norm(v)), -1, 1))))
            kind = "rectangle" if max(abs(a - 90) for a in ang) < 20 else "polygon"
        return DrawnShape(kind, center, radius, V)
    if circle_misfit < _CIRCLE_MISFIT * r:
        # Centre and radius from the raw points, each weighted by the stroke it stands for.
        w = np.gradient(raw_s)[inside] if inside.sum() >= 8 else np.gradient(raw_s)
        cc, rr, _ = _circle_fit(pr, w + 1e-12)
        return DrawnShape("circle", cc, rr, out)
    return DrawnShape("curve", c, float(np.max(np.linalg.norm(out - c, axis=1))), out)
