"""Strokes as a hand draws them (formation/drawn.py): generated defects at several sizes and positions.

Each stroke is a shape (circle, triangle, square or rectangle, pentagon or hexagon, ellipse or free closed
curve) of 0.3 m to 4 m, somewhere in a 20 m square, drawn with one defect class on top of 1 % pen jitter:

- ``jitter``: pen jitter of 1–5 % of the shape's size (Gaussian, at every sample);
- ``overshoot``: at every corner the pen runs on by 10–20 % of a side and comes back (a narrow spike, or a
  small loop when it comes back across its own line);
- ``hooks``: a hook of 4–10 % of the size where the pen goes down and where it comes up, and the end
  overlapping the start by up to 10 % of the stroke, or stopping short of it by up to 8 % of the size;
- ``doubled``: every corner drawn twice (the pen backs up 8–15 % of a side and redraws it) or bevelled
  (two corners 3–6 % of a side apart);
- ``speed``: drawing speed varying fivefold along the stroke (slow at the corners);
- ``all``: everything at once, with 1–3 % jitter.

Curves without corners (circles, ellipses, free curves) take the hooks, speed and jitter defects (a corner
defect on them is the same stroke). Strokes that are really open (a third of a circle missing, a polygon
stopping half way along its last side) and figure eights must be refused, naming the defect.
"""

from __future__ import annotations

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.formation.drawn import fit_stroke

KINDS = {  # generated shape → expected class
    "circle": "circle",
    "triangle": "triangle",
    "square": "rectangle",
    "pentagon": "polygon",
    "hexagon": "polygon",
    "ellipse": "curve",
    "blob": "curve",
}
DEFECTS = ("jitter", "overshoot", "hooks", "doubled", "speed", "all")
CORNERED = ("triangle", "square", "pentagon", "hexagon")


def _rot(a: float) -> np.ndarray:
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _outline(kind: str, rng: np.random.Generator) -> tuple[np.ndarray, bool]:
    """A dense outline of unit-ish size (closed, first point not repeated) and whether it has corners."""
    th0 = rng.uniform(0, 2 * np.pi)
    if kind in CORNERED:
        if kind == "square":
            b = rng.uniform(0.5, 1.0)
            V = np.array([[1, b], [-1, b], [-1, -b], [1, -b]]) / 2 @ _rot(th0).T
        else:
            m = {"triangle": 3, "pentagon": 5, "hexagon": 6}[kind]
            ang = th0 + np.arange(m) * 2 * np.pi / m + rng.uniform(-0.12, 0.12, m) * 3 / m
            V = 0.5 * np.column_stack([np.cos(ang), np.sin(ang)])
        return V, True
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    if kind == "circle":
        rr = 0.5 * np.ones_like(t)
        return np.column_stack([rr * np.cos(t + th0), rr * np.sin(t + th0)]), False
    if kind == "ellipse":
        e = 0.5 * np.column_stack([np.cos(t), rng.uniform(0.45, 0.7) * np.sin(t)])
        return e @ _rot(th0).T, False
    rr = 0.5 * (1 + 0.3 * np.sin(2 * t + rng.uniform(0, 6)) + 0.12 * np.sin(3 * t + rng.uniform(0, 6)))
    return np.column_stack([rr * np.cos(t + th0), rr * np.sin(t + th0)]), False


def _path(V: np.ndarray, corners: bool, defect: str, rng: np.random.Generator) -> np.ndarray:
    """The pen's path (a polyline) through the outline, with the corner defects."""
    if not corners or defect not in ("overshoot", "doubled", "all"):
        return np.vstack([V, V[:1]])
    m = len(V)
    side = np.linalg.norm(np.roll(V, -1, axis=0) - V, axis=1).mean()
    path = [V[0]]
    for i in range(1, m + 1):
        v, prev, nxt = V[i % m], V[i - 1], V[(i + 1) % m]
        u_in = (v - prev) / np.linalg.norm(v - prev)
        u_out = (nxt - v) / np.linalg.norm(nxt - v)
        style = rng.choice(["overshoot", "doubled"]) if defect == "all" else defect
        if style == "overshoot":
            o = rng.uniform(0.10, 0.20) * side
            tip = v + o * u_in + rng.normal(0, 0.01 * side, 2)
            back = v + rng.uniform(-0.04, 0.06) * side * u_out  # behind the corner: the way back crosses
            path += [v, tip, back]
        elif rng.random() < 0.5:  # the corner drawn twice
            d = rng.uniform(0.08, 0.15) * side
            path += [v, v - d * u_in + rng.normal(0, 0.01 * side, 2), v + rng.normal(0, 0.01 * side, 2)]
        else:  # bevelled: two corners close together
            d = rng.uniform(0.03, 0.06) * side
            path += [v - d * u_in, v + d * u_out]
    path[-1] = V[0] if np.allclose(path[-1], V[0]) else path[-1]
    if not np.allclose(path[-1], V[0]):
        path.append(V[0])
    return np.array(path)


def _sample(path: np.ndarray, n: int, uneven: bool, rng: np.random.Generator) -> np.ndarray:
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    if uneven:  # speed between 0.3 and 1.5, and slow near the path's vertices
        u = np.linspace(0, s[-1], 4000)
        near = np.min(np.abs(u[:, None] - s[None, 1:-1]), axis=1) if len(s) > 2 else np.full_like(u, np.inf)
        speed = 0.9 + 0.6 * np.sin(2 * np.pi * rng.uniform(1, 3) * u / s[-1] + rng.uniform(0, 6))
        speed = np.minimum(speed, 0.3 + near / (0.05 * s[-1]))
        time = np.concatenate([[0], np.cumsum(np.diff(u) / speed[1:])])
        t = np.interp(np.linspace(0, time[-1], n), time, u)
    else:
        t = np.linspace(0, s[-1], n)
    return np.column_stack([np.interp(t, s, path[:, 0]), np.interp(t, s, path[:, 1])])


def _hooks(p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A hook at each end, and the end overlapping the start or stopping short of it."""
    L = np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))
    n = len(p)
    if rng.random() < 0.5:  # overlap: go on along the start
        k = int(rng.uniform(0.02, 0.10) * n)
        p = np.vstack([p, p[1 : k + 1]])
    else:  # stop short
        gap = rng.uniform(0.0, 0.08)
        step = L / n
        p = p[: max(n - int(gap / step), n // 2)]
    out = []
    for end, sign in ((p[0], -1), (p[-1], 1)):
        h = rng.uniform(0.04, 0.10)
        a = rng.uniform(0, 2 * np.pi)
        k = rng.integers(4, 9)
        bend = np.linspace(0, 1, k)[1:, None] ** 1.5
        tip = end + h * np.array([np.cos(a), np.sin(a)])
        curl = end + bend * (tip - end) + np.sin(np.pi * bend) * 0.3 * h * np.array([-np.sin(a), np.cos(a)])
        out.append(curl[::-1] if sign < 0 else curl)
    return np.vstack([out[0], p, out[1]])


def make_stroke(kind: str, defect: str, rng: np.random.Generator) -> np.ndarray:
    V, corners = _outline(kind, rng)
    path = _path(V, corners, defect, rng)
    n = int(rng.integers(120, 320))
    p = _sample(path, n, defect in ("speed", "all"), rng)
    if defect in ("hooks", "all"):
        p = _hooks(p, rng)
    size = float(np.max(np.ptp(V, axis=0)))
    jitter = {"jitter": rng.uniform(0.01, 0.05), "all": rng.uniform(0.01, 0.03)}.get(defect, 0.01)
    p = p + rng.normal(0, jitter * size, p.shape)
    scale = rng.uniform(0.3, 4.0) / size
    return p * scale + rng.uniform(-10, 10, 2)


def _cases():
    for kind in KINDS:
        for defect in DEFECTS:
            if kind not in CORNERED and defect in ("overshoot", "doubled"):
                continue
            yield kind, defect


def test_drawn_strokes_with_defects_are_classified_at_least_95_percent_of_the_time():
    rng = np.random.default_rng(2026)
    hits: dict[str, list[int]] = {d: [0, 0] for d in DEFECTS}
    misses = []
    for kind, defect in _cases():
        for _ in range(8):
            p = make_stroke(kind, defect, rng)
            try:
                got = fit_stroke(p).kind
            except ConfigError as e:
                got = f"refused ({e})"
            hits[defect][1] += 1
            if got == KINDS[kind]:
                hits[defect][0] += 1
            else:
                misses.append(f"{kind}/{defect} ({np.ptp(p, axis=0).max():.1f} m): {got}")
    total = sum(h[1] for h in hits.values())
    rate = sum(h[0] for h in hits.values()) / total
    per = ", ".join(f"{d} {h[0]}/{h[1]} = {100 * h[0] / h[1]:.0f} %" for d, h in hits.items())
    msg = f"{100 * rate:.1f} % of {total} strokes; per defect: {per}; missed: {misses}"
    print(msg)
    assert total >= 200
    assert rate >= 0.95, msg
    assert min(h[0] / h[1] for h in hits.values()) >= 0.85, msg


def _jittered(p: np.ndarray, rng: np.random.Generator, j: float = 0.02) -> np.ndarray:
    return p + rng.normal(0, j * np.ptp(p, axis=0).max(), p.shape)


@pytest.mark.parametrize("seed", range(6))
def test_open_strokes_are_refused_with_the_gap(seed):
    rng = np.random.default_rng(seed)
    R = rng.uniform(0.2, 2.0)
    if seed % 2 == 0:  # a circle with a third of it missing
        t = np.linspace(0, rng.uniform(1.2, 1.4) * np.pi * 2 / 1.8, 150)
        p = R * np.column_stack([np.cos(t), np.sin(t)])
    else:  # a triangle that stops half way along its last side
        V = R * np.array([[1, 0], [-0.5, 0.866], [-0.5, -0.866], [0.25, -0.433]])
        p = _sample(V, 150, False, rng)
    with pytest.raises(ConfigError, match=r"stroke: not closed: the ends are \d+\.\d\d m apart") as e:
        fit_stroke(_jittered(p, rng) + rng.uniform(-5, 5, 2))
    assert e.value.field == "stroke"


@pytest.mark.parametrize("seed", range(6))
def test_figure_eights_are_refused_naming_where_they_cross(seed):
    rng = np.random.default_rng(100 + seed)
    t = np.linspace(0, 2 * np.pi, int(rng.integers(100, 300))) + rng.uniform(0, 2 * np.pi)
    lobe = rng.uniform(0.7, 1.3)  # unequal lobes
    x = np.sin(t) * np.where(np.sin(t) > 0, lobe, 1.0)
    p = rng.uniform(0.3, 4.0) * np.column_stack([x, 0.6 * np.sin(2 * t)]) @ _rot(rng.uniform(0, 6)).T
    c = rng.uniform(-5, 5, 2)
    with pytest.raises(
        ConfigError, match=r"self-intersecting: crosses itself near \(-?\d+\.\d\d, -?\d+\.\d\d\), \d+ %"
    ):
        fit_stroke(_jittered(p, rng, rng.uniform(0.01, 0.04)) + c)
    # The crossing it names is the figure's centre.
    with pytest.raises(ConfigError) as e:
        fit_stroke(p + c)
    msg = str(e.value)
    xy = np.array([float(v) for v in msg.split("near (")[1].split(")")[0].split(",")])
    assert np.linalg.norm(xy - c) < 0.05 * np.ptp(p, axis=0).max(), msg


def test_bad_input_is_refused_naming_the_field():
    for bad in ([[0.0, 1.0, 2.0]] * 20, np.full((30, 2), np.inf), [[0.0, 0.0]] * 5):
        with pytest.raises(ConfigError) as e:
            fit_stroke(np.asarray(bad, float))
        assert e.value.field == "stroke"


def test_a_triangle_drawn_on_the_page_is_a_triangle():
    """A stroke recorded from the browser test (pointer events, 4 decimals): its sides hold collinear
    retraces whose crossing test is pure rounding; it must not raise, and it is the triangle drawn."""
    import json
    from pathlib import Path

    p = np.array(json.loads((Path(__file__).parent / "data" / "page_triangle_stroke.json").read_text()))
    fit = fit_stroke(p)
    assert fit.kind == "triangle"
    want = np.array([[0.0, 1.8], [1.7, -1.2], [-1.7, -1.2]])
    got = np.asarray(fit.vertices)
    assert max(np.min(np.linalg.norm(got - w, axis=1)) for w in want) < 0.1


def test_collinear_retraces_never_raise_anything_but_a_config_error():
    rng = np.random.default_rng(11)
    tri = np.array([[0.0, 1.8], [1.7, -1.2], [-1.7, -1.2]])
    for _ in range(100):
        pts = []
        for k in range(3):
            side = np.linspace(tri[k], tri[(k + 1) % 3], 30, endpoint=False)
            m = rng.integers(2, 28)
            back = side[m - rng.integers(1, 3) : m][::-1]  # the pen backs up along the side, then goes on
            pts += [side[:m], back, side[m - 1 :]]
        stroke = np.round(np.vstack([*pts, tri[:1]]), 4)
        try:
            fit_stroke(stroke)
        except ConfigError:
            pass


def _overshot(V: np.ndarray, style: str, rng: np.random.Generator) -> np.ndarray:
    """The pen's path through the corners ``V``, running past each corner by 5–10 % of a side (issue #33: "up to
    a tenth of the side") and coming back: straight back along itself (``spike``), straight back onto the next
    side (``ear``), or in a rounded turn onto it (``round``)."""
    m = len(V)
    side = np.linalg.norm(np.roll(V, -1, axis=0) - V, axis=1).mean()
    pts = [V[0]]
    for i in range(1, m + 1):
        v, prev, nxt = V[i % m], V[i - 1], V[(i + 1) % m]
        u_in, u_out = (v - prev) / np.linalg.norm(v - prev), (nxt - v) / np.linalg.norm(nxt - v)
        o = rng.uniform(0.05, 0.10) * side
        tip = v + o * u_in
        back = v + rng.uniform(0.5, 1.5) * o * u_out
        if style == "spike":
            pts += [v, tip, v + rng.uniform(-0.02, 0.04) * side * u_out]
        elif style == "ear":
            pts += [v, tip, back]
        else:  # a quadratic Bézier turn from the tip onto the next side
            a = np.linspace(0, 1, 8)[1:-1, None]
            pts += [v, tip, *((1 - a) ** 2 * tip + 2 * a * (1 - a) * (tip + o * u_out) + a**2 * back), back]
    if not np.allclose(pts[-1], V[0]):
        pts.append(V[0])
    return np.array(pts)


@pytest.mark.parametrize("style", ["spike", "ear", "round"])
def test_polygons_drawn_past_their_corners_are_polygons(style):
    """Triangles, squares, pentagons and hexagons whose every corner the pen runs past by up to a tenth of the
    side and comes back, 1 % jitter, 0.3–4 m: at least 95 % classified as drawn (issue #33; measured 100 % for
    each style; before, the rounded turn back made 5–6 of 25 triangles and squares a free curve). The excursion
    outside a corner is not counted against the polygon (drawn.py, ``_polyline_rms``'s ``overshoot``)."""
    rng = np.random.default_rng(33)
    got, missed = 0, []
    for kind in CORNERED:
        for _ in range(15):
            V, _ = _outline(kind, rng)
            p = _sample(_overshot(V, style, rng), int(rng.integers(120, 320)), False, rng)
            size = float(np.max(np.ptp(V, axis=0)))
            p = (p + rng.normal(0, 0.01 * size, p.shape)) * rng.uniform(0.3, 4.0) / size + rng.uniform(-10, 10, 2)
            kind_got = fit_stroke(p).kind
            got += kind_got == KINDS[kind]
            if kind_got != KINDS[kind]:
                missed.append(f"{kind}: {kind_got}")
    assert got >= 0.95 * 60, (got, missed)


def test_curves_stay_curves():
    """Circles, ellipses and free closed curves with 1–3 % jitter are not taken for polygons now that corner
    excursions are forgiven. Measured on these 60 strokes: 57 keep their class (one ellipse and two free curves
    read as polygons), 56 before the change; the bound leaves room for that known weakness of the classifier on
    jittery ellipses and blobs, which this change did not set out to fix."""
    rng = np.random.default_rng(34)
    got, missed = 0, []
    for kind in ("circle", "ellipse", "blob"):
        for _ in range(20):
            V, _ = _outline(kind, rng)
            p = _sample(np.vstack([V, V[:1]]), int(rng.integers(120, 320)), False, rng)
            size = float(np.max(np.ptp(V, axis=0)))
            p = p + rng.normal(0, rng.uniform(0.01, 0.03) * size, p.shape)
            kind_got = fit_stroke(p * rng.uniform(0.3, 4.0) / size).kind
            got += kind_got == KINDS[kind]
            if kind_got != KINDS[kind]:
                missed.append(f"{kind}: {kind_got}")
    assert got >= 0.9 * 60, (got, missed)
