"""Random box fields with a guaranteed corridor, for the obstacle-flight benchmark (beyond the thesis).

The rule (seeded, nothing picked by hand): :func:`random_field` with ``numpy.random.default_rng(seed)``

1. start (−2.5, 0, 1) and goal (2.5, 0, 1), 5 m apart, as in Fig. 4.5;
2. a corridor of width :data:`CORRIDOR_M` around the polyline start → (−0.8, y₁) → (0.8, y₂) → goal,
   y₁, y₂ ~ U(−1.2, 1.2) (on the flight altitude's plane);
3. 4–8 boxes (uniform integer), each drawn until it is accepted (at most 200 draws, else it is left out):
   centre x ~ U(−1.6, 1.6), y ~ U(−1.8, 1.8), sides ~ U(0.4, 1.2) each, and with probability 1/2 tall
   (2.3 m, higher than the ceiling less δh_safe: it must be flown around) or else short, height
   ~ U(0.4, 1.2) m (it may be flown over); accepted when its footprint does not touch another box's, keeps
   1 m from the start and the goal (the goal then lies outside every keep-out), and — if tall — keeps
   half the corridor's width from the corridor's centreline. Short boxes may stand in the corridor.

:data:`CORRIDOR_M` = 2.0 m: the keep-out of the thesis's r_i + r_r = 0.8 m on each side needs 1.6 m.
"""

from __future__ import annotations

import itertools

import numpy as np

from rotorswarm.mpc.obstacles import Box, ObstacleMap

START = (-2.5, 0.0, 1.0)
GOAL = (2.5, 0.0, 1.0)
CORRIDOR_M = 2.0
TALL_M = 2.3


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    u = float(np.clip((p - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + u * ab)))


def _footprint_distance(box: Box, poly: np.ndarray) -> float:
    """Horizontal distance from the polyline ``poly (K, 2)`` to the box's footprint (sampled every 2 cm)."""
    pts = np.concatenate(
        [np.linspace(a, b, max(2, int(np.linalg.norm(b - a) / 0.02))) for a, b in itertools.pairwise(poly)]
    )
    q = np.column_stack([pts, np.zeros(len(pts))])
    lo, hi = box.lo.copy(), box.hi.copy()
    lo[2], hi[2] = -1.0, 1.0
    d = np.maximum(np.maximum(lo - q, 0.0), q - hi)
    return float(np.linalg.norm(d, axis=1).min())


def random_field(seed: int) -> tuple[ObstacleMap, np.ndarray]:
    """The field of ``seed`` by the module's rule, and its corridor's centreline ``(4, 2)``."""
    rng = np.random.default_rng(seed)
    y1, y2 = rng.uniform(-1.2, 1.2, 2)
    line = np.array([START[:2], (-0.8, y1), (0.8, y2), GOAL[:2]])
    k = int(rng.integers(4, 9))
    boxes: list[Box] = []
    for _ in range(k):
        for _attempt in range(200):
            c = (float(rng.uniform(-1.6, 1.6)), float(rng.uniform(-1.8, 1.8)))
            size = (float(rng.uniform(0.4, 1.2)), float(rng.uniform(0.4, 1.2)))
            tall = bool(rng.uniform() < 0.5)
            h = TALL_M if tall else float(rng.uniform(0.4, 1.2))
            box = Box(c, size, h)
            ends = np.array([[*START[:2], 0.0], [*GOAL[:2], 0.0]])
            if float(np.min(ObstacleMap(boxes=(box,)).clearance(ends))) < 1.0:
                continue
            if any(_overlap(box, b) for b in boxes):
                continue
            if tall and _footprint_distance(box, line) < CORRIDOR_M / 2:
                continue
            boxes.append(box)
            break
    return ObstacleMap(boxes=tuple(boxes)), line


def _overlap(a: Box, b: Box) -> bool:
    return bool(np.all(a.lo[:2] < b.hi[:2]) and np.all(b.lo[:2] < a.hi[:2]))
