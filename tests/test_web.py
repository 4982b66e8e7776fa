"""The draw-and-fly server's API and its live formation (no browser: see test_web_e2e.py for the page)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from rotorswarm.errors import ConfigError
from rotorswarm.formation.shapes import Circle, Shape
from rotorswarm.formation.specs import moved_spec
from rotorswarm.web.live import Glide, SimFormation, gliding, outline
from rotorswarm.web.server import create_app


def circle_stroke(c=(0.0, 0.0), r=1.0, k=60, close=True):
    a = np.linspace(0, 2 * np.pi if close else 1.5 * np.pi, k)
    return np.column_stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)]).round(4).tolist()


@pytest.fixture
def client():
    live = SimFormation(speed=5.0, realistic=False)
    with TestClient(create_app(live)) as c:
        yield c, live
    live.close()


# -- the time-varying mode's glide ----------------------------------------------------------------------
def test_the_glide_moves_at_bounded_rates_continuously_and_stops_at_the_target():
    g = Glide(np.array([0.0, 0.0, 1.0]), speed=0.5, scale_rate=0.25)
    g.retarget(1.0, np.array([2.0, 0.0, 1.0]), 1.5)
    ts = np.linspace(0.0, 8.0, 801)
    c = np.array([g.center(t) for t in ts])
    s = np.array([g.scale(t) for t in ts])
    v = np.linalg.norm(np.diff(c, axis=0), axis=1) / np.diff(ts)
    assert v.max() <= 0.5 + 1e-9 and np.allclose(c[ts >= 5.0], [2.0, 0.0, 1.0])
    assert np.abs(np.diff(s) / np.diff(ts)).max() <= 0.25 + 1e-9 and np.isclose(s[-1], 1.5)
    # A new target mid-way starts from where the shape is: no jump.
    before = g.center(2.0)
    g.retarget(2.0, np.array([0.0, 2.0, 1.0]), None)
    assert np.allclose(g.center(2.0), before) and np.isclose(g.scale(2.0), 1.25)


def test_a_gliding_shape_hands_its_own_velocity_to_the_law_as_feedforward():
    spec = {"type": "circle", "center": [1.0, 0.0], "radius": 1.0}
    moving, glide = gliding(spec, Circle((1.0, 0.0, 1.0), 1.0), np.array([1.0, 0.0, 1.0]))
    x = np.array([[2.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    assert np.allclose(moving.at(0.0).retract(x), x)  # drawn where it is, at rest
    glide.retarget(0.0, np.array([3.0, 0.0, 1.0]), None)
    ff = moving.at(1.0).feedforward(moving.retract(x))
    assert np.allclose(ff, [[0.5, 0.0, 0.0]] * 2, atol=1e-6)


def test_moved_specs_keep_the_shape_and_move_its_centre():
    tri = {"type": "polygon", "vertices": [[0, 1], [1, -1], [-1, -1]]}
    out = moved_spec(tri, np.array([2.0, 0.0]), 2.0)
    v = np.array(out["vertices"])
    assert np.allclose(v.mean(axis=0), [2.0, 0.0], atol=1e-3) and np.allclose(
        v - v.mean(axis=0), 2 * (np.array(tri["vertices"]) + [0, 1 / 3]), atol=1e-3
    )
    out = moved_spec({"type": "circle", "center": [0, 0], "radius": 1}, np.array([1.0, 1.0]), 0.5)
    assert out["center"] == [1.0, 1.0] and out["radius"] == 0.5
    out = moved_spec({"type": "sphere", "center": [0, 0, 2], "radius": 1}, np.array([1.0, 1.0]), 2.0)
    assert out["center"] == [1.0, 1.0, 2.0] and out["radius"] == 2.0


def test_outlines_follow_the_shape_or_its_own_outline_method():
    pts = np.array(outline(Circle((1.0, 0.0, 1.0), 0.5), 0.0, n=40))
    assert pts.shape == (40, 3) and np.allclose(np.linalg.norm(pts[:, :2] - [1.0, 0.0], axis=1), 0.5, atol=1e-4)

    class Dot(Shape):
        def retract(self, x):
            return np.zeros_like(x)

        def geodesic(self, ri, rj):
            return np.zeros(len(ri)), np.zeros_like(ri)

        def capacity(self, separation):
            return 1

    assert outline(Dot(), 0.0) == []
    Dot.outline = lambda self, n: np.zeros((n, 3))
    assert outline(Dot(), 0.0, n=7) == [[0.0, 0.0, 0.0]] * 7


# -- the API --------------------------------------------------------------------------------------------
def test_the_page_is_told_the_shape_types_and_how_to_move_their_specs(client):
    c, _ = client
    types = {k["name"]: k for k in c.get("/api/shapes").json()["types"]}
    assert list(types)[:4] == ["circle", "polygon", "curve", "sphere"]
    assert types["circle"]["points"] == ["center"] and types["circle"]["lengths"] == ["radius"]
    assert types["polygon"]["presets"] == ["triangle", "square", "hexagon"] and "vertices" in types["polygon"]["fields"]
    assert all(k["description"] for k in types.values())


def test_fit_classifies_a_stroke_and_refuses_bad_ones_with_the_reason(client):
    c, _ = client
    r = c.post("/api/fit", json={"stroke": circle_stroke((1.0, 0.5), 1.5)})
    assert r.status_code == 200
    f = r.json()
    assert f["kind"] == "circle" and np.allclose(f["center"], [1.0, 0.5], atol=0.02)
    assert f["spec"]["type"] == "circle" and f["holds"] == math.floor(2 * np.pi * f["size_m"] / 0.6)
    ring = np.array(f["outline"])  # what the page draws and moves: the fitted shape about its centre
    assert ring.shape[1] == 2 and np.allclose(np.linalg.norm(ring - f["spec_center"], axis=1), f["size_m"], atol=1e-3)
    tri = np.vstack(
        [np.linspace(p, q, 20, endpoint=False) for p, q in [([0, 1], [1, -1]), ([1, -1], [-1, -1]), ([-1, -1], [0, 1])]]
    )
    f = c.post("/api/fit", json={"stroke": np.vstack([tri, tri[:1]]).tolist()}).json()
    assert f["kind"] == "triangle" and len(f["spec"]["vertices"]) == 3
    for stroke, why in [
        (circle_stroke(close=False), "not closed"),
        (circle_stroke(k=5), "too short"),
        ([[0.0, 0.0]] * 20, "too small"),
    ]:
        r = c.post("/api/fit", json={"stroke": stroke})
        assert r.status_code == 400 and r.json()["field"] == "stroke" and why in r.json()["detail"]


@pytest.mark.parametrize(
    ("path", "body", "code", "why"),
    [
        ("/api/fit", b"not json", 422, "JSON"),
        ("/api/fit", {"stroke": [[0, "x"]] * 20}, 422, "stroke"),
        ("/api/fit", b'{"stroke": [' + b", ".join([b"[NaN, 0]"] * 20) + b"]}", 422, "finite"),
        ("/api/start", {"shape": {"type": "circle", "center": [0, 0], "radius": 1}}, 422, "n"),
        ("/api/start", {"shape": {"type": "blob"}, "n": 4}, 400, "type"),
        ("/api/start", {"shape": {"type": "circle", "center": [0, 0], "radius": -1}, "n": 4}, 400, "radius"),
        ("/api/start", {"shape": {"type": "circle", "center": [4.5, 0], "radius": 1}, "n": 4}, 400, "flight area"),
        (
            "/api/start",
            {"shape": {"type": "circle", "center": [0, 0], "radius": 1}, "n": 4, "altitude": 9},
            400,
            "flight area",
        ),
        ("/api/start", {"shape": {"type": "circle", "center": [0, 0], "radius": 0.5}, "n": 8}, 400, "holds 5"),
        ("/api/start", {"shape": {"type": "circle", "center": [0, 0], "radius": 1}, "n": 1}, 400, "2..200"),
        ("/api/start", {"shape": {"type": "circle", "center": [0, 0], "radius": 1}, "n": 4, "speed": 3}, 422, "speed"),
        ("/api/shape", {"shape": {"type": "circle", "center": [0, 0], "radius": 1}}, 409, "nothing is flying"),
        ("/api/move", {}, 400, "centre"),
        ("/api/move", {"scale": 9}, 422, "scale"),
        ("/api/move", {"center": [1, 2, 3, 4]}, 422, "center"),
        ("/api/move", {"center": [1, 0]}, 409, "nothing is flying"),
    ],
)
def test_malformed_requests_get_a_4xx_with_the_reason(client, path, body, code, why):
    c, live = client
    json_type = {"Content-Type": "application/json"}
    r = c.post(path, content=body, headers=json_type) if isinstance(body, bytes) else c.post(path, json=body)
    assert r.status_code == code, r.text
    assert why.lower() in r.text.lower()
    assert not live.running()


def test_start_converge_glide_switch_and_stop_through_the_api(client):
    c, _ = client
    circle = {"type": "circle", "center": [0.0, 0.0], "radius": 1.0}
    assert c.post("/api/start", json={"shape": circle, "n": 4, "altitude": 1.0}).status_code == 200
    with c.websocket_connect("/ws") as ws:
        msgs = [ws.receive_json() for _ in range(5)]
    assert [m["seq"] for m in msgs] == [1, 2, 3, 4, 5] and all(m["backend"] == "simulation" for m in msgs)

    def wait(pred, timeout=30.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = c.get("/api/state").json()
            if pred(s):
                return s
            time.sleep(0.05)
        raise AssertionError(f"timed out: {s}")

    s = wait(lambda s: s["converged"])
    assert s["n"] == 4 and s["shape_error_m"] < 0.05 and s["balance_error"] < 0.03
    # Time-varying: glide the circle 1 m along x; the formation follows it and converges there.
    assert c.post("/api/move", json={"center": [1.0, 0.0]}).status_code == 200
    t0 = s["t"]
    track = []  # (t, the shape's centre x) of every snapshot while the circle glides 1 m
    while not track or track[-1][1] < 1.0 - 1e-6:
        s = c.get("/api/state").json()
        if not track or s["t"] > track[-1][0]:
            track.append((s["t"], np.array(s["outline"])[:, 0].mean()))
        assert s["t"] < t0 + 10, "the glide did not arrive"
        time.sleep(0.01)
    tk, xk = np.array(track).T
    assert ((0.05 < xk) & (xk < 0.95)).sum() >= 2  # seen on its way: it glides, it does not jump …
    assert (np.diff(xk) / np.diff(tk)).max() <= 0.5 + 0.02  # … at no more than 0.5 m/s
    s = wait(lambda s: s["t"] > t0 + 4 and s["converged"])
    assert np.allclose(np.array(s["positions"])[:, :2].mean(axis=0), [1.0, 0.0], atol=0.05)
    # A shape outside the flight area is refused in flight too, and the formation keeps flying.
    far = {"type": "circle", "center": [4.5, 0.0], "radius": 1.0}
    assert c.post("/api/shape", json={"shape": far, "altitude": 1.0}).status_code == 400
    assert c.post("/api/move", json={"center": [4.5, 0.0]}).status_code == 400
    tri = {"type": "polygon", "vertices": [[0, 1.5], [1.3, -0.75], [-1.3, -0.75]]}
    assert c.post("/api/shape", json={"shape": tri, "altitude": 1.5}).status_code == 200
    s = wait(lambda s: s["shape_version"] == 2 and s["converged"])
    assert np.allclose(np.array(s["positions"])[:, 2], 1.5, atol=0.05)
    assert c.post("/api/stop").status_code == 200
    assert not c.get("/api/state").json()["running"]


def test_bad_server_settings_are_refused():
    from rotorswarm.swarm.config import Geofence

    with pytest.raises(ConfigError, match="speed"):
        SimFormation(speed=0.0)
    with pytest.raises(ConfigError, match="area"):
        SimFormation(Geofence((0, 0, 0.2), (0, 5, 4)))
    with pytest.raises(ConfigError, match="ws_hz"):
        create_app(SimFormation(), ws_hz=0.0)


def test_the_page_refuses_an_unknown_airframe_when_it_starts_not_at_start():
    from rotorswarm.web.live import SimFormation

    with pytest.raises(ConfigError) as e:
        SimFormation(airframe="quadrotor")
    assert e.value.field == "airframe" and "hexarotor" in str(e.value)
