"""The shape registry: a shape type registered from outside the package is a shape like the built-in ones —
for specifications, the swarm's configuration, operator commands and the draw-and-fly page."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from rotorswarm.errors import ConfigError
from rotorswarm.formation.metrics import uses_cycle
from rotorswarm.formation.shapes import ClosedCurve, MovingShape
from rotorswarm.formation.specs import (
    ShapeType,
    moved_spec,
    positive,
    preset_names,
    preset_spec,
    register_shape,
    shape_from_spec,
    shape_names,
    shape_type,
    spec_center,
    unregister_shape,
    vector,
)
from rotorswarm.swarm.config import Geofence, SwarmConfig, check_shape
from rotorswarm.swarm.operator import parse_command, shape_command
from rotorswarm.web.live import SimFormation
from rotorswarm.web.server import create_app


# -- a toy shape type, defined here and not in the package ---------------------------------------------
class Ellipse(ClosedCurve):
    """A horizontal ellipse with semi-axes ``a`` (along x) and ``b`` (along y), as a closed curve."""

    def __init__(self, center: np.ndarray, a: float, b: float, n: int = 96) -> None:
        self.center = np.asarray(center, float)
        u = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        super().__init__(self.center + np.column_stack([a * np.cos(u), b * np.sin(u), np.zeros(n)]))


def build_ellipse(spec: dict, where: str, altitude: float | None) -> tuple[Ellipse, np.ndarray]:
    c = vector(spec, "center", (2,), where)
    a, b = positive(spec, "a", where), positive(spec, "b", where)
    box = np.array([[c[0] - a, c[1] - b, np.nan], [c[0] + a, c[1] + b, np.nan]])
    return Ellipse([c[0], c[1], 0.0 if altitude is None else altitude], a, b), box


ELLIPSE = ShapeType(
    "ellipse",
    build_ellipse,
    "a horizontal ellipse",
    {"center": "[x, y] (m)", "a": "semi-axis along x (m)", "b": "semi-axis along y (m)"},
    points=("center",),
    lengths=("a", "b"),
    presets={"oval": lambda c, r, alt: {"type": "ellipse", "center": list(c[:2]), "a": r, "b": 0.6 * r}},
)
OVAL = {"type": "ellipse", "center": [0.5, 0.0], "a": 1.5, "b": 1.0}


@pytest.fixture
def ellipse():
    register_shape(ELLIPSE)
    yield ELLIPSE
    unregister_shape("ellipse")


def _cfg(**kw) -> SwarmConfig:
    n = kw.pop("n", 5)
    start = [[x, -2.0, 1.0] for x in np.linspace(-2, 2, n)]
    return SwarmConfig(**{"n": n, "shape": OVAL, "altitude": 1.0, "start": start, **kw})


# -- the registry -----------------------------------------------------------------------------------------
def test_a_taken_name_or_preset_is_refused_with_the_field(ellipse):
    with pytest.raises(ConfigError, match="'ellipse' is already registered") as e:
        register_shape(ELLIPSE)
    assert e.value.field == "shape.type"
    with pytest.raises(ConfigError, match="already registered") as e:
        register_shape(ShapeType("circle", build_ellipse, "another circle", {}, points=("center",)))
    assert e.value.field == "shape.type"
    with pytest.raises(ConfigError, match="'oval'") as e:
        register_shape(ShapeType("egg", build_ellipse, "an egg", {}, points=("center",), presets=ELLIPSE.presets))
    assert e.value.field == "shape.preset" and "egg" not in shape_names()
    with pytest.raises(ConfigError, match="no shape type 'egg'"):
        unregister_shape("egg")


def test_the_built_in_types_and_presets_are_registered():
    assert shape_names() == ("circle", "polygon", "curve", "sphere", "ellipsoid")
    assert preset_names() == ("circle", "triangle", "square", "hexagon", "sphere", "ellipsoid")
    assert preset_spec("sphere", [1.0, 2.0], 0.8, 1.5) == {"type": "sphere", "center": [1.0, 2.0, 1.5], "radius": 0.8}
    hexagon = np.array(preset_spec("hexagon", [0.0, 1.0], 1.0, 1.0)["vertices"])
    assert hexagon.shape == (6, 2) and np.allclose(np.linalg.norm(hexagon - [0.0, 1.0], axis=1), 1.0)
    with pytest.raises(ConfigError, match="unknown shape 'blob'"):
        preset_spec("blob", [0.0, 0.0], 1.0, 1.0)
    with pytest.raises(ConfigError, match="must be one of circle, polygon, curve, sphere, ellipsoid") as e:
        shape_type("blob", "command.shape")
    assert e.value.field == "command.shape.type"


def test_a_registered_type_builds_moves_and_is_taken_away_again(ellipse):
    assert shape_names()[-1] == "ellipse" and "oval" in preset_names()
    shape, box = shape_from_spec(OVAL, altitude=1.2)
    assert isinstance(shape, Ellipse) and uses_cycle(shape) and np.allclose(box[:, :2], [[-1.0, -1.0], [2.0, 1.0]])
    x = np.array([[2.5, 0.0, 1.2], [0.5, 3.0, 1.2]])
    assert np.allclose(shape.retract(x), [[2.0, 0.0, 1.2], [0.5, 1.0, 1.2]], atol=1e-9)
    with pytest.raises(ConfigError) as e:
        shape_from_spec({**OVAL, "b": -1}, "command.shape")
    assert e.value.field == "command.shape.b"
    # The generic parts: motion, the centre, a moved and scaled spec, the presets.
    moving, _ = shape_from_spec({**OVAL, "motion": {"velocity": [0.5, 0.0, 0.0]}}, altitude=1.0)
    assert isinstance(moving, MovingShape) and uses_cycle(moving)
    assert np.allclose(moving.at(2.0).retract(np.array([[3.5, 0.0, 1.0]])), [[3.0, 0.0, 1.0]], atol=1e-9)
    assert np.allclose(spec_center(OVAL, 1.0), [0.5, 0.0, 1.0])
    assert moved_spec(OVAL, np.array([-1.0, 1.0]), 0.5) == {
        "type": "ellipse",
        "center": [-1.0, 1.0],
        "a": 0.75,
        "b": 0.5,
    }
    assert preset_spec("oval", [0.0, 0.0], 1.0, 1.0) == {"type": "ellipse", "center": [0.0, 0.0], "a": 1.0, "b": 0.6}
    unregister_shape("ellipse")
    with pytest.raises(ConfigError, match="must be one of circle, polygon, curve, sphere, ellipsoid, got 'ellipse'"):
        shape_from_spec(OVAL)
    register_shape(ELLIPSE)  # for the fixture to take away


def test_the_swarm_config_and_operator_commands_accept_a_registered_type(ellipse, tmp_path):
    cfg = _cfg()
    assert isinstance(cfg.target(), Ellipse) and sorted(cfg.links(0)) == [1, 2, 3, 4]  # the cycle graph
    cfg.save(tmp_path / "swarm.json")
    assert SwarmConfig.load(tmp_path / "swarm.json").shape == OVAL
    cmd = parse_command(shape_command(4, {**OVAL, "a": 1.8}, 1.5), cfg)
    assert isinstance(cmd.shape, Ellipse) and cmd.altitude == 1.5
    shape, alt = check_shape(OVAL, 1.0, Geofence(), 0.6, 5)
    assert isinstance(shape, Ellipse) and alt == 1.0
    for spec, field in [
        ({**OVAL, "center": [4.5, 0.0]}, "command.shape"),
        ({**OVAL, "a": 0.2, "b": 0.2}, "command.shape"),
    ]:
        with pytest.raises(ConfigError) as e:  # outside the geofence; too small for 5 agents at 0.6 m
            check_shape(spec, 1.0, Geofence(), 0.6, 5)
        assert e.value.field == field


def test_the_page_lists_a_registered_type_and_flies_it(ellipse):
    live = SimFormation(speed=5.0, realistic=False)
    try:
        with TestClient(create_app(live)) as c:
            types = {k["name"]: k for k in c.get("/api/shapes").json()["types"]}
            assert types["ellipse"] == {
                "name": "ellipse",
                "description": "a horizontal ellipse",
                "fields": dict(ELLIPSE.fields),
                "points": ["center"],
                "lengths": ["a", "b"],
                "presets": ["oval"],
            }
            r = c.post("/api/start", json={"shape": {**OVAL, "b": -1}, "n": 4, "altitude": 1.0})
            assert r.status_code == 400 and r.json()["field"] == "command.shape.b"
            assert c.post("/api/start", json={"shape": OVAL, "n": 4, "altitude": 1.0}).status_code == 200
            end = time.monotonic() + 60.0
            while time.monotonic() < end:
                s = c.get("/api/state").json()
                if s["converged"]:
                    break
                time.sleep(0.1)
            assert s["converged"] and s["planar"] and s["spec"] == OVAL, s
            outline = np.array(s["outline"])
            on = Ellipse([0.5, 0.0, 1.0], 1.5, 1.0)
            assert np.abs(np.linalg.norm(on.retract(outline) - outline, axis=1)).max() < 1e-4  # (rounded to 0.1 mm)
            assert c.post("/api/move", json={"center": [0.0, 0.5], "scale": 0.8}).status_code == 200
            assert c.post("/api/stop").status_code == 200
    finally:
        live.close()


@pytest.mark.parametrize(
    ("spec", "field"),
    [
        (
            {"type": "circle", "center": [0, 0], "radius": 1.0, "motion": {"scale_rate": "fast"}},
            "shape.motion.scale_rate",
        ),
        ({"type": "circle", "center": [0, 0], "radius": 1.0, "motion": {"t0": [1]}}, "shape.motion.t0"),
        ({"type": "circle", "center": [0, 0], "radius": 1.0, "motion": {"t0": float("nan")}}, "shape.motion.t0"),
        (
            {"type": "circle", "center": [0, 0], "radius": 1.0, "motion": {"scale_rate": True}},
            "shape.motion.scale_rate",
        ),
        ({"type": "polygon", "vertices": [[0, 0], [1, 0], [0, 1]], "corner_radius": "round"}, "shape.corner_radius"),
        ({"type": "polygon", "vertices": [[0, 0], [1, 0], [0, 1]], "corner_radius": -0.1}, "shape.corner_radius"),
    ],
)
def test_a_motion_or_corner_value_of_the_wrong_type_is_refused_by_name(spec, field):
    # These came straight into float() (a string raised ValueError deep inside): now a ConfigError naming
    # the field, as for every other value of a shape.
    from rotorswarm.errors import ConfigError
    from rotorswarm.formation.specs import shape_from_spec

    with pytest.raises(ConfigError) as exc:
        shape_from_spec(spec)
    assert exc.value.field == field
