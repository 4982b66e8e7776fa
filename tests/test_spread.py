"""Evenly spread spheres (formation/spread.py): the Riesz spacing potential against the best-known Tammes
spreads, the thesis law's flat square of 4 (erratum 17), a full vehicle simulation and bad input."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from rotorswarm.errors import ConfigError
from rotorswarm.formation.balancing import agent_velocity, sphere_balance_error, swarm_velocity
from rotorswarm.formation.case import FormationCase, grid_start
from rotorswarm.formation.shapes import MovingShape, Sphere
from rotorswarm.formation.spread import TAMMES_DEG, TAMMES_SPACING_S, check_spacing, min_angle, spread_ratio

SPHERE = Sphere(np.zeros(3), 1.0)
SEEDS = range(5)
STEPS = 3000
DT = 0.02  # the law's 50 Hz tick


def _flow(n: int, seed: int, spacing: str, steps: int = STEPS) -> np.ndarray:
    """Single integrators following the law from a random start near the sphere (explicit Euler)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 3))
    x *= rng.uniform(0.7, 1.3, (n, 1)) / np.linalg.norm(x, axis=1, keepdims=True)
    for _ in range(steps):
        x = x + DT * swarm_velocity(SPHERE, x, None, spacing=spacing, spacing_s=TAMMES_SPACING_S, spread_rate=None)
    return x


def test_table_matches_known_polyhedra():
    assert TAMMES_DEG[4] == pytest.approx(math.degrees(math.acos(-1 / 3)), abs=1e-6)  # tetrahedron
    assert TAMMES_DEG[12] == pytest.approx(math.degrees(math.atan(2.0)), abs=1e-6)  # icosahedron
    assert TAMMES_DEG[6] == 90.0 and TAMMES_DEG[11] == TAMMES_DEG[12]
    assert all(TAMMES_DEG[n] >= TAMMES_DEG[n + 1] for n in range(2, 24))
    octa = np.vstack([np.eye(3), -np.eye(3)])
    assert spread_ratio(SPHERE, octa) == pytest.approx(1.0)
    assert spread_ratio(SPHERE, 2 * octa[:5]) == pytest.approx(1.0)  # the square pyramid is a best spread of 5


@pytest.mark.parametrize("n", range(4, 13))
def test_riesz_reaches_best_known_spread(n):
    ratios = []
    for seed in SEEDS:
        x = _flow(n, seed, "riesz")
        ratios.append(spread_ratio(SPHERE, x))
    worst = min(ratios)
    assert worst > 0.99, (
        f"N={n}: min pairwise angle / best known {TAMMES_DEG[n]}° per seed {np.round(ratios, 4).tolist()}"
        f" (worst {math.degrees(min_angle(SPHERE, _flow(n, int(np.argmin(ratios)), 'riesz'))):.3f}°)"
    )


def test_thesis_law_flattens_four_agents():
    """Erratum 17: (5.4) on the complete graph climbs Σ ln d_geo. Both the tetrahedron and the square on a
    great circle (min angle 90°, spread ratio 0.822, balanced by its figure) attract it; from most random
    starts (39 of 60 seeds) it ends flat. Eight agents end as a cube (0.942), not the square antiprism."""
    flat, ratios = 0, []
    for seed in range(20):
        x = _flow(4, seed, "thesis", steps=1000)
        u = x / np.linalg.norm(x, axis=1, keepdims=True)
        ratios.append(spread_ratio(SPHERE, x))
        flat += bool(np.linalg.svd(u, compute_uv=False)[-1] < 0.05 and ratios[-1] < 0.85)
        assert sphere_balance_error(SPHERE, x) < 0.01  # the thesis's balance figure calls either balanced
    assert flat > 10, f"{flat} of 20 seeds ended flat; spread ratios {np.round(ratios, 3).tolist()}"
    cube = [spread_ratio(SPHERE, _flow(8, seed, "thesis", steps=1500)) for seed in range(3)]
    assert max(cube) < 0.95, cube
    riesz = [spread_ratio(SPHERE, _flow(4, seed, "riesz", steps=1000)) for seed in range(20)]
    assert min(riesz) > 0.999, riesz


def test_agent_velocity_is_its_row_of_the_swarm_law():
    rng = np.random.default_rng(3)
    moving = MovingShape(Sphere(np.zeros(3), 1.0), center=lambda t: np.array([0.0, t, 2.0]), scale=lambda t: 1 + t)
    for shape in (SPHERE, moving.at(0.3)):
        x = rng.normal(size=(7, 3)) + (np.array([0.0, 0.3, 2.0]) if shape is not SPHERE else 0.0)
        v = swarm_velocity(shape, x, None, spacing="riesz", spacing_s=20.0)
        for i in range(7):
            others = np.delete(x, i, axis=0)
            vi = agent_velocity(shape, x[i], others, spacing="riesz", spacing_s=20.0)
            np.testing.assert_allclose(vi, v[i], atol=1e-12)


def test_the_default_is_the_best_known_spread_on_a_sphere_and_the_cycle_law_on_a_curve():
    """Issue #33: ``spacing="best"`` (the default) is the Riesz term on a sphere (the law, the stack and the swarm
    configuration all default to it); on a closed curve the law is the thesis's cycle law, unchanged."""
    from rotorswarm.formation.shapes import Circle
    from rotorswarm.formation.stack import FormationController
    from rotorswarm.swarm.config import SwarmConfig

    x = np.random.default_rng(1).normal(size=(5, 3))
    np.testing.assert_array_equal(swarm_velocity(SPHERE, x, None), swarm_velocity(SPHERE, x, None, spacing="riesz"))
    assert not np.allclose(swarm_velocity(SPHERE, x, None), swarm_velocity(SPHERE, x, None, spacing="thesis"))
    ring = Circle((0.0, 0.0, 1.0), 1.0)
    nb = np.array([[(i - 1) % 5, (i + 1) % 5] for i in range(5)])
    np.testing.assert_array_equal(swarm_velocity(ring, x, nb), swarm_velocity(ring, x, nb, spacing="thesis"))
    assert FormationController.spacing == "best"
    assert SwarmConfig.__dataclass_fields__["spacing"].default == "best"


@pytest.mark.parametrize("n", range(4, 13))
def test_default_settings_reach_the_best_known_spread(n):
    """The law with every setting at its default (no spacing, no exponent, no rate named): within 5 % of the
    best-known smallest angle for N = 4 … 12 from random starts (s = 10, spread.py: the vehicles' exponent), after
    120 s of the law (its rate bound, SPREAD_MAX_RATE, makes it slower than the unbounded flow: N = 11 at
    0.947–0.952 after 60 s, 0.951–0.952 after 120 s)."""
    ratios = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        x = rng.normal(size=(n, 3))
        x *= rng.uniform(0.7, 1.3, (n, 1)) / np.linalg.norm(x, axis=1, keepdims=True)
        for _ in range(2 * STEPS):
            x = x + DT * swarm_velocity(SPHERE, x)
        ratios.append(spread_ratio(SPHERE, x))
    assert min(ratios) > 0.95, (n, np.round(ratios, 4).tolist())


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        ({"spacing": "tammes"}, "formation.spacing"),
        ({"spacing": 3}, "formation.spacing"),
        ({"spacing": "riesz", "spacing_s": -1.0}, "formation.spacing_s"),
        ({"spacing": "riesz", "spacing_s": float("nan")}, "formation.spacing_s"),
        ({"spacing": "riesz", "spacing_s": 1e4}, "formation.spacing_s"),
    ],
)
def test_bad_spacing_refused_before_flight(extra, field):
    from rotorswarm.sim.formation import build_formation

    case = FormationCase("bad", SPHERE, grid_start(4, 1.0), altitude=None, realistic=False, extra=extra)
    with pytest.raises(ConfigError, match=re.escape(field)) as err:
        build_formation(case)
    assert err.value.field == field
    with pytest.raises(ConfigError) as err:
        check_spacing(**({"spacing": "riesz"} | {k.replace("spacing_s", "s"): v for k, v in extra.items()}))
    assert err.value.field == field


def test_riesz_needs_a_sphere():
    from rotorswarm.formation.specs import shape_from_spec
    from rotorswarm.sim.formation import build_formation

    shape, _ = shape_from_spec({"type": "circle", "center": [0, 0], "radius": 1.5})
    case = FormationCase("circle", shape, grid_start(3, 1.0), realistic=False, extra={"spacing": "riesz"})
    build_formation(case)  # a closed curve keeps its cycle-graph law; "riesz" applies to spheres only
    with pytest.raises(ConfigError, match=r"formation\.spacing"):
        swarm_velocity(shape, grid_start(3, 1.0), None, spacing="riesz")


def test_vehicles_on_a_sphere_of_four_form_a_tetrahedron():
    """The full vehicle simulation (ideal sensing): 4 hexarotors from a ground grid to a sphere of 1 m."""
    from rotorswarm.sim.formation import build_formation, formation_metrics

    sphere = Sphere(np.array([0.0, 0.0, 2.0]), 1.0)
    case = FormationCase(
        "sphere-4",
        sphere,
        grid_start(4, 1.0, seed=1),
        duration=20.0,
        altitude=None,
        realistic=False,  # spacing at its default ("best": the Riesz term on a sphere)
    )
    res = build_formation(case).run(case.duration)
    P = res.log["position"][-1]
    iu = np.triu_indices(4, 1)
    edges = np.linalg.norm(P[iu[0]] - P[iu[1]], axis=1)
    ideal = 2.0 * math.sqrt(2.0 / 3.0)  # the regular tetrahedron's edge on a unit sphere
    rel = edges / ideal - 1.0
    assert np.abs(rel).max() < 0.05, f"edges {np.round(edges, 3).tolist()} m vs {ideal:.3f} m"
    m = formation_metrics(case, res)
    assert m["spread_ratio"] > 0.95 and m["shape_error_m"] < 0.05, m


@pytest.mark.parametrize("n", range(5, 13))
def test_vehicles_reach_the_best_known_spread_with_default_settings(n):
    """The full vehicle simulation (ideal sensing), every formation setting at its default: N hexarotors from a
    ground grid onto a sphere settle within 6 % of the best-known smallest angle (the default s = 10's own
    minimisers are within 5 %, N = 11 the worst at 0.952: spread.py). Measured 2026-12-25: 4, 5, 6 and 12 at
    1.000, 7 to 10 at 0.963–0.984, 11 at 0.950. Before the Riesz term's rate bound (SPREAD_MAX_RATE), N ≥ 7
    never settled: the term restored at up to 9.9 1/s, faster than the vehicles' 2.35 1/s velocity loop
    follows, and they circled at 0.2–0.9 m/s (spread 0.83–0.94 after 120 s)."""
    from rotorswarm.sim.formation import build_formation, formation_metrics

    radius = 1.0 if n <= 6 else 1.2
    case = FormationCase(
        f"sphere-{n}", Sphere(np.array([0.0, 0.0, 2.0]), radius), grid_start(n, 1.0, seed=1), duration=60.0,
        altitude=None, realistic=False,
    )  # fmt: skip
    m = formation_metrics(case, build_formation(case).run(case.duration))
    assert m["converged"] and m["shape_error_m"] < 0.01, m
    assert m["spread_ratio"] > 0.94, m
