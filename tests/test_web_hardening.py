"""Hardening of the draw-and-fly server (issue 20, item 7), against a real uvicorn server on 127.0.0.1 where
the network matters and FastAPI's TestClient where only the app does.

- Starts and stops run one at a time: concurrent starts give one flight, never a 500.
- Every field of every body is validated: a 4xx naming the field and the reason, never a 500, for a list of
  bad bodies and for seeded random mutations of valid ones (as tests/test_fuzz_inputs.py does for files).
- A body limit: 413 before parsing, on Content-Length and on streamed bodies; a 26 MB body does not stall
  ``/api/state``.
- uvicorn's bounds: request headers within ``header_timeout``, idle keep-alive closed after ``keep_alive``,
  a connection limit that answers 503 at once and closes the longest-idle socket to let a new one in.
"""

from __future__ import annotations

import contextlib
import copy
import http.client
import json
import math
import random
import socket
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
import uvicorn
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from rotorswarm.web.live import SimFormation
from rotorswarm.web.server import MAX_SPEC_ITEMS, ServerLimits, create_app, server_config
from rotorswarm.web.testing import free_port

CIRCLE = {"type": "circle", "center": [0.0, 0.0], "radius": 1.0}
TRIANGLE = {"type": "polygon", "vertices": [[0.0, 1.5], [1.3, -0.75], [-1.3, -0.75]], "corner_radius": 0.2}
CURVE = {"type": "curve", "points": [[1.0, 0.0], [0.0, 1.2], [-1.0, 0.0], [0.0, -1.2]]}
SPHERE = {"type": "sphere", "center": [0.0, 0.0, 2.0], "radius": 1.2}
ELLIPSOID = {"type": "ellipsoid", "center": [0.0, 0.0, 2.0], "semi_axes": [1.5, 1.0, 0.8], "rotation_deg": [0, 0, 30]}
STILL = {"velocity": [0.0, 0.0, 0.0], "scale_rate": 0.0, "t0": 0.0}  # a motion that stays inside the fence
JSON = {"Content-Type": "application/json"}
MiB = 1 << 20


def start_body(shape: dict | None = None, **kw: Any) -> dict:
    return {"shape": CIRCLE if shape is None else shape, "n": 4, "altitude": 1.0, **kw}


def sims() -> int:
    """Simulation threads alive in this process (SimFormation names its thread "simulation")."""
    return sum(t.name == "simulation" and t.is_alive() for t in threading.enumerate())


@pytest.fixture
def live() -> Iterator[SimFormation]:
    live = SimFormation(speed=5.0, realistic=False)
    yield live
    live.close()
    assert sims() == 0


@pytest.fixture(scope="module")
def client() -> Iterator[tuple[TestClient, SimFormation]]:
    live = SimFormation(speed=5.0, realistic=False)
    with TestClient(create_app(live)) as c:
        yield c, live
    live.close()


@contextlib.contextmanager
def served(live: SimFormation, limits: ServerLimits | None = None) -> Iterator[tuple[str, int]]:
    """A real uvicorn server with ``rotorswarm ui``'s configuration (:func:`server_config`), in a thread."""
    port = free_port()
    server = uvicorn.Server(server_config(create_app(live, limits=limits), "127.0.0.1", port, limits))
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    end = time.monotonic() + 10.0
    while not server.started:
        assert thread.is_alive() and time.monotonic() < end, "uvicorn did not start"
        time.sleep(0.01)
    try:
        yield "127.0.0.1", port
    finally:
        server.should_exit = True
        thread.join(15.0)


def call(addr: tuple[str, int], method: str, path: str, body: Any = None, timeout: float = 10.0) -> tuple[int, Any]:
    """(status, decoded JSON body) of one request on a fresh connection."""
    conn = http.client.HTTPConnection(*addr, timeout=timeout)
    try:
        data = None if body is None else body if isinstance(body, bytes) else json.dumps(body).encode()
        conn.request(method, path, body=data, headers=JSON)
        r = conn.getresponse()
        raw = r.read()
        try:
            return r.status, json.loads(raw) if raw else None
        except ValueError:
            return r.status, raw.decode(errors="replace")  # uvicorn's own 503 is text
    finally:
        conn.close()


def timed_state(addr: tuple[str, int], timeout: float = 5.0) -> float:
    """Seconds for GET /api/state to answer 200 (fails on any other answer or a timeout)."""
    t0 = time.perf_counter()
    status, body = call(addr, "GET", "/api/state", timeout=timeout)
    assert status == 200 and "running" in body, (status, body)
    return time.perf_counter() - t0


def names(status: int, body: Any, field: str) -> bool:
    """A refusal's JSON body names ``field`` and gives a reason: ``{"field", "detail"}`` (400, 408, 409,
    413) or FastAPI's ``{"detail": [{"loc", "msg"}, ...]}`` (422)."""
    if status == 422:
        errors = body["detail"]
        return all(e["msg"] for e in errors) and any(field in ".".join(e["loc"]) for e in errors)
    return field in body["field"] and body["detail"].startswith(body["field"]) and len(body["detail"]) > len(field)


def closed_by_server(s: socket.socket, until: float) -> bool:
    """Whether the server closes ``s`` before the monotonic time ``until`` (EOF or a reset)."""
    try:
        while True:
            s.settimeout(max(until - time.monotonic(), 0.01))
            if not s.recv(65536):
                return True
    except (ConnectionResetError, BrokenPipeError):
        return True
    except TimeoutError:
        return False


# -- 1. starts and stops under a lock -------------------------------------------------------------------
def test_twenty_concurrent_starts_fly_exactly_one_simulation_and_never_500(live):
    """20 POST /api/start at once (a barrier releases them together): each is 200, or 409 naming ``flight``
    ("busy": a start while another is being built is refused, not queued); exactly one simulation runs
    after, flying one of the shapes answered 200. A later start replaces the flight (one simulation still)."""
    with served(live) as addr:
        barrier = threading.Barrier(20)

        def start(i: int) -> tuple[int, Any]:
            barrier.wait()
            return call(addr, "POST", "/api/start", start_body({**CIRCLE, "radius": 1.0 + 0.05 * i}))

        with ThreadPoolExecutor(20) as pool:
            out = list(pool.map(start, range(20)))
        codes = [c for c, _ in out]
        assert set(codes) <= {200, 409} and 200 in codes, codes
        assert all(b["field"] == "flight" and "busy" in b["detail"] for c, b in out if c == 409), out
        assert sims() == 1 and live.running()
        won = {1.0 + 0.05 * i for i, (c, _) in enumerate(out) if c == 200}
        assert live.spec["radius"] in won
        s = call(addr, "GET", "/api/state")[1]
        assert s["running"] and s["spec"] == live.spec
        # A start after the first has finished replaces the flight, as the page's Start button does.
        assert call(addr, "POST", "/api/start", start_body(TRIANGLE))[0] == 200
        assert sims() == 1 and live.spec == TRIANGLE
        assert call(addr, "POST", "/api/stop")[0] == 200
        assert sims() == 0 and not live.running()


def test_concurrent_starts_and_stops_never_500_and_leave_at_most_one_flight(live):
    """Three rounds of 10 starts and 10 stops released together, in a seeded order: every answer is 200 or
    409 (a start while another request holds the lock), every stop is 200 (it waits for the lock), at most
    one simulation runs after each round, and /api/state agrees with it."""
    rng = random.Random(20)
    with served(live) as addr:
        for _ in range(3):
            ops = ["start"] * 10 + ["stop"] * 10
            rng.shuffle(ops)
            barrier = threading.Barrier(len(ops))

            def run(op: str, barrier: threading.Barrier = barrier) -> int:
                barrier.wait()
                if op == "start":
                    return call(addr, "POST", "/api/start", start_body())[0]
                return call(addr, "POST", "/api/stop")[0]

            with ThreadPoolExecutor(len(ops)) as pool:
                codes = list(pool.map(run, ops))
            assert set(codes) <= {200, 409}, codes
            assert all(c == 200 for c, op in zip(codes, ops) if op == "stop"), codes  # a stop waits its turn
            assert sims() == int(live.running()) <= 1
            assert call(addr, "GET", "/api/state")[1]["running"] == live.running()
        assert call(addr, "POST", "/api/stop")[0] == 200 and sims() == 0


# -- 2. every field of every body -----------------------------------------------------------------------
def _raw(body: dict, **literals: str) -> bytes:
    """``body`` as JSON bytes with placeholders replaced by literals JSON cannot carry (NaN, Infinity)."""
    text = json.dumps(body)
    for key, literal in literals.items():
        text = text.replace(f'"@{key}"', literal)
    return text.encode()


def _motion(**m: Any) -> dict:
    return start_body({**CIRCLE, "motion": m})


BAD: list[tuple[str, Any, int, str]] = [
    # polygon fields: strings, negative, lists, NaN, inf, booleans where a number is expected
    ("/api/start", start_body({**TRIANGLE, "corner_radius": "0.2"}), 400, "command.shape.corner_radius"),
    ("/api/start", start_body({**TRIANGLE, "corner_radius": -0.1}), 400, "command.shape.corner_radius"),
    ("/api/start", start_body({**TRIANGLE, "corner_radius": [0.2]}), 400, "command.shape.corner_radius"),
    ("/api/start", _raw(start_body({**TRIANGLE, "corner_radius": "@x"}), x="NaN"), 400, "corner_radius"),
    ("/api/start", _raw(start_body({**TRIANGLE, "corner_radius": "@x"}), x="Infinity"), 400, "corner_radius"),
    ("/api/start", start_body({**TRIANGLE, "corner_radius": True}), 400, "corner_radius"),
    ("/api/start", start_body({**TRIANGLE, "vertices": [[0, 1], [1, "x"], [-1, -1]]}), 400, "vertices[1][1]"),
    ("/api/start", start_body({**TRIANGLE, "vertices": [[[0.0]], [1, 0], [0, 1]]}), 400, "vertices[0][0]"),
    ("/api/start", start_body({**TRIANGLE, "vertices": "a triangle"}), 400, "command.shape.vertices"),
    # a shape's motion: every field, and a motion that leaves the fence before the flight ends
    ("/api/start", _motion(scale_rate="fast"), 400, "command.shape.motion.scale_rate"),
    ("/api/start", _motion(t0="now"), 400, "command.shape.motion.t0"),
    ("/api/start", _motion(t0=None), 400, "command.shape.motion.t0"),
    ("/api/start", _raw(_motion(t0="@x"), x="NaN"), 400, "command.shape.motion.t0"),
    ("/api/start", _raw(_motion(scale_rate="@x"), x="-Infinity"), 400, "command.shape.motion.scale_rate"),
    ("/api/start", _motion(velocity=[1, 0]), 400, "command.shape.motion.velocity"),
    ("/api/start", _motion(velocity=["1", 0, 0]), 400, "command.shape.motion.velocity[0]"),
    ("/api/start", _motion(velocity=[1e300, 0, 0]), 400, "command.shape.motion.velocity[0]"),
    ("/api/start", _motion(omega=1.0), 400, "command.shape.motion.omega"),
    ("/api/start", start_body({**CIRCLE, "motion": "spin"}), 400, "command.shape.motion"),
    ("/api/start", start_body({**CIRCLE, "motion": [0, 0, 0]}), 400, "command.shape.motion"),
    ("/api/start", _motion(velocity=[0.01, 0.0, 0.0]), 400, "command.shape.motion"),  # 36 m in 3600 s
    ("/api/start", start_body({**CIRCLE, "radius": 2.0, "motion": {"scale_rate": 0.01}}), 400, "command.shape.motion"),
    ("/api/start", _motion(**STILL), 400, "command.shape.motion"),  # fenced, but the simulation glides instead
    ("/api/shape", {"shape": {**CIRCLE, "motion": {"velocity": [0.0, 0.01, 0.0]}}}, 400, "command.shape.motion"),
    # other shape fields and nested garbage
    ("/api/start", start_body({**CIRCLE, "radius": "1"}), 400, "command.shape.radius"),
    ("/api/start", start_body({**CIRCLE, "radius": [1.0]}), 400, "command.shape.radius"),
    ("/api/start", start_body({**CIRCLE, "radius": {"m": 1}}), 400, "command.shape.radius"),
    ("/api/start", start_body({**CIRCLE, "radius": 10**400}), 400, "command.shape.radius"),
    ("/api/start", start_body({**CIRCLE, "center": "0,0"}), 400, "command.shape.center"),
    ("/api/start", start_body({**CIRCLE, "center": [0, None]}), 400, "command.shape.center[1]"),
    ("/api/start", start_body({**CIRCLE, "center": [[0.0, 0.0]]}), 400, "command.shape.center[0]"),
    ("/api/start", start_body({**CIRCLE, "colour": "red"}), 400, "command.shape.colour"),
    ("/api/start", start_body({**SPHERE, "center": [0, 0, {"z": 2}]}), 400, "command.shape.center[2]"),
    ("/api/start", start_body({**ELLIPSOID, "rotation_deg": [0, 0, "30"]}), 400, "rotation_deg[2]"),
    ("/api/start", start_body({**ELLIPSOID, "semi_axes": [1.5, -1.0, 0.8]}), 400, "semi_axes[1]"),
    ("/api/start", start_body({"type": {"a": 1}}), 400, "command.shape.type"),
    (
        "/api/start",
        start_body({"type": "circle", "center": [0, 0], "radius": 1, "motion": {"a": {"b": []}}}),
        400,
        "motion.a",
    ),
    ("/api/start", start_body({}), 400, "command.shape.type"),
    ("/api/start", start_body([]), 422, "shape"),
    ("/api/start", start_body("circle"), 422, "shape"),
    # huge arrays
    ("/api/start", start_body({"type": "curve", "points": [[0.0, 0.0]] * (MAX_SPEC_ITEMS + 1)}), 400, "points"),
    ("/api/fit", {"stroke": [[0.0, 0.0]] * 20001}, 422, "stroke"),
    ("/api/move", {"center": [0.0] * 10000}, 422, "center"),
    # the number of UAVs and the altitude: strings, floats, booleans, NaN, inf, out of range
    ("/api/start", start_body(n="4"), 422, "n"),
    ("/api/start", start_body(n=4.0), 422, "n"),
    ("/api/start", start_body(n=True), 422, "n"),
    ("/api/start", start_body(n=None), 422, "n"),
    ("/api/start", start_body(n=10**30), 400, "n"),
    ("/api/start", start_body(altitude="1"), 422, "altitude"),
    ("/api/start", start_body(altitude=True), 422, "altitude"),
    ("/api/start", start_body(altitude=[1.0]), 422, "altitude"),
    ("/api/start", _raw(start_body(altitude="@x"), x="NaN"), 422, "altitude"),
    ("/api/start", _raw(start_body(altitude="@x"), x="1e999"), 422, "altitude"),
    ("/api/start", {"n": 4, "altitude": 1.0}, 422, "shape"),
    ("/api/shape", {"shape": {**TRIANGLE, "corner_radius": "x"}, "altitude": 1.0}, 400, "corner_radius"),
    ("/api/shape", {"shape": CIRCLE, "altitude": "high"}, 422, "altitude"),
    # moves
    ("/api/move", {"center": ["1", 0]}, 422, "center"),
    ("/api/move", _raw({"center": ["@x", 0]}, x="NaN"), 422, "center"),
    ("/api/move", {"center": {"x": 1}}, 422, "center"),
    ("/api/move", {"center": [1]}, 422, "center"),
    ("/api/move", {"scale": "2"}, 422, "scale"),
    ("/api/move", {"scale": True}, 422, "scale"),
    ("/api/move", {"scale": 100}, 422, "scale"),
    ("/api/move", {"scale": None, "center": None}, 400, "move"),
    ("/api/move", {"centre": [1, 0]}, 422, "centre"),
    # strokes
    ("/api/fit", {"stroke": "a circle"}, 422, "stroke"),
    ("/api/fit", {"stroke": [[0.0]] * 20}, 422, "stroke"),
    ("/api/fit", {"stroke": [[0.0, 1.0, 2.0]] * 20}, 422, "stroke"),
    ("/api/fit", {"stroke": [["0", "1"]] * 20}, 422, "stroke"),
    ("/api/fit", {"stroke": [[[0.0, 1.0]]] * 20}, 422, "stroke"),
    # bodies that are not an object, or not JSON
    ("/api/start", b"", 422, "body"),
    ("/api/start", b"null", 422, "body"),
    ("/api/start", b"[1, 2]", 422, "body"),
    ("/api/start", b'{"shape": ', 422, "body"),
    ("/api/start", b"[" * 200_000, 400, "body"),  # nested past the JSON parser's recursion limit
    ("/api/fit", b" " * (MiB + 1), 413, "body"),
]


@pytest.mark.parametrize(("path", "body", "code", "field"), BAD, ids=[f"{i}-{b[0][5:]}" for i, b in enumerate(BAD)])
def test_every_bad_field_gets_a_4xx_naming_it(client, path, body, code, field):
    c, _ = client
    r = c.post(path, content=body, headers=JSON) if isinstance(body, bytes) else c.post(path, json=body)
    assert r.status_code == code, r.text[:400]
    assert names(r.status_code, r.json(), field), r.text[:400]
    assert "could not be built" not in r.text  # refused by a check, not by the server's safety net
    assert sims() == 0


def _paths(v: Any, path: tuple = ()) -> Iterator[tuple]:
    """Every place in a JSON value (a list's first, last and one middle element, not all of them)."""
    yield path
    if isinstance(v, dict):
        for k in v:
            yield from _paths(v[k], (*path, k))
    elif isinstance(v, list) and v:
        for i in sorted({0, len(v) // 2, len(v) - 1}):
            yield from _paths(v[i], (*path, i))


GARBAGE: list[Any] = [
    "", "abc", "1.5", "NaN", True, False, None, math.nan, math.inf, -math.inf, 1e308, -1e308, 10**30, -1, 0, 0.5,
    [], {}, [1, 2, 3, 4], [[1.0]] * 3, [[[0.0]]], {"a": {"b": [None]}}, [0.0] * 30000, "x" * 5000, [math.nan, 0.0],
    {"type": "circle"}, [{"x": 1}], -0.0, 2**63, [True, False],
]  # fmt: skip
VALID: list[tuple[str, dict]] = [
    ("/api/start", start_body(CIRCLE)),
    ("/api/start", start_body(TRIANGLE)),
    ("/api/start", start_body(CURVE)),
    ("/api/start", start_body(SPHERE, altitude=None)),
    ("/api/start", start_body(ELLIPSOID, altitude=None)),
    ("/api/start", start_body({**CIRCLE, "motion": STILL})),
    ("/api/shape", {"shape": {**TRIANGLE, "motion": STILL}, "altitude": 1.5}),
    ("/api/shape", {"shape": ELLIPSOID}),
    ("/api/move", {"center": [0.5, 0.0, 1.0], "scale": 1.5}),
    ("/api/fit", {"stroke": [[math.cos(a / 10), math.sin(a / 10)] for a in range(64)]}),
]


def _mutate(body: dict, rng: random.Random) -> dict:
    """One to three mutations: a value replaced by garbage, a key or element removed, an unknown key added."""
    b = copy.deepcopy(body)
    for _ in range(rng.randint(1, 3)):
        places = list(_paths(b))[1:]
        if not places:
            break
        path = rng.choice(places)
        *up, last = path
        parent = b
        for p in up:
            parent = parent[p]
        op = rng.random()
        if op < 0.7:
            parent[last] = copy.deepcopy(rng.choice(GARBAGE))
        elif op < 0.85:
            del parent[last]
        elif isinstance(parent, dict):
            parent[f"extra{rng.randrange(10)}"] = copy.deepcopy(rng.choice(GARBAGE))
        else:
            parent.append(copy.deepcopy(rng.choice(GARBAGE)))
    return b


def test_seeded_mutations_of_valid_bodies_never_give_a_500(client):
    """400 mutations (seed 20) of valid bodies of every endpoint: every answer is < 500; every refusal is
    JSON naming a field with a reason, from a check (never the safety net); an accepted start flies and is
    stopped."""
    c, live = client
    rng = random.Random(20)
    seen: dict[int, int] = {}
    for i in range(400):
        path, valid = VALID[i % len(VALID)]
        body = _mutate(valid, rng)
        raw = json.dumps(body).encode()  # NaN and ±Infinity as JavaScript literals, which the server parses
        r = c.post(path, content=raw, headers=JSON)
        seen[r.status_code] = seen.get(r.status_code, 0) + 1
        assert r.status_code < 500, (path, raw[:300], r.text[:300])
        if r.status_code >= 400:
            data = r.json()
            field = data["field"] if "field" in data else ".".join(data["detail"][0]["loc"])
            assert field and names(r.status_code, data, field), (path, raw[:300], r.text[:300])
            assert "could not be built" not in r.text, (path, raw[:300], r.text[:300])
        elif path == "/api/start":
            assert live.running()
            assert c.post("/api/stop").status_code == 200
    assert sims() == 0
    assert seen.get(400, 0) > 100 and seen.get(422, 0) > 100, seen  # both layers were exercised


def test_a_2d_shape_cannot_be_moved_off_its_altitude(client):
    """A move's z would carry a 2D shape off the altitude it was checked at: refused, naming ``center``."""
    c, live = client
    assert c.post("/api/start", json=start_body(CIRCLE)).status_code == 200
    try:
        end = time.monotonic() + 20
        while live.snapshot is None:
            assert time.monotonic() < end
            time.sleep(0.02)
        r = c.post("/api/move", json={"center": [0.0, 0.0, 3.5]})
        assert r.status_code == 400 and r.json()["field"] == "center" and "2D" in r.json()["detail"]
        assert c.post("/api/move", json={"center": [0.5, 0.0, 1.0]}).status_code == 200  # its own altitude
    finally:
        assert c.post("/api/stop").status_code == 200


# -- 3. the body limit ----------------------------------------------------------------------------------
def test_bodies_over_the_limit_get_413_before_parsing_by_length_or_streamed(client):
    c, _ = client
    r = c.post("/api/fit", content=b"x" * (2 * MiB), headers=JSON)
    assert r.status_code == 413 and names(413, r.json(), "body") and r.headers["connection"] == "close"

    def chunks() -> Iterator[bytes]:  # no Content-Length: Transfer-Encoding chunked
        yield b'{"stroke": ['
        for _ in range(40):
            yield b"[0.0, 0.0], " * 5000

    r = c.post("/api/fit", content=chunks(), headers=JSON)
    assert r.status_code == 413 and "streamed" in r.json()["detail"]
    # A body just under the limit is parsed as usual (a stroke of 20,000 points is about 0.3 MB).
    r = c.post("/api/fit", json={"stroke": [[0.0, 0.0]] * 20000})
    assert r.status_code == 400 and r.json()["field"] == "stroke"


def test_a_26_mb_body_gets_413_at_once_and_does_not_stall_state(live):
    """Over a real socket: a Content-Length of 26 MB gets 413 before any of the body is sent; a 26 MB body
    streamed as fast as the socket takes it is cut off with 413 (or a reset), and GET /api/state, polled
    meanwhile, answers in < 0.5 s every time."""
    with served(live) as addr:
        with socket.create_connection(addr, timeout=5) as s:
            t0 = time.perf_counter()
            s.sendall(b"POST /api/start HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n")
            s.sendall(b"Content-Length: %d\r\n\r\n" % (26 * MiB))
            answer = s.recv(65536)
            assert answer.startswith(b"HTTP/1.1 413") and time.perf_counter() - t0 < 1.0, answer
        sent = [0]
        ended: dict[str, Any] = {}

        def stream() -> None:
            with socket.create_connection(addr, timeout=10) as s:
                s.sendall(b"POST /api/fit HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n")
                s.sendall(b"Transfer-Encoding: chunked\r\n\r\n")
                chunk = b"[0.0, 0.0], " * 5000
                try:
                    while sent[0] < 26 * MiB:
                        s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                        sent[0] += len(chunk)
                    s.sendall(b"0\r\n\r\n")
                    ended["answer"] = s.recv(65536)
                except OSError as e:
                    ended["error"] = type(e).__name__

        thread = threading.Thread(target=stream)
        thread.start()
        lat = []
        while thread.is_alive() or len(lat) < 20:
            lat.append(timed_state(addr))
            time.sleep(0.01)
        thread.join()
        assert ended.get("answer", b"HTTP/1.1 413").startswith(b"HTTP/1.1 413"), ended
        assert max(lat) < 0.5, f"GET /api/state took up to {max(lat):.3f} s while a body streamed"
        print(f"\n26 MB streamed: cut off after {sent[0] / MiB:.1f} MiB ({ended}); /api/state "
              f"{len(lat)} polls, max {max(lat) * 1e3:.1f} ms")  # fmt: skip


# -- 4. uvicorn: header and keep-alive timeouts, the connection limit --------------------------------------
def test_slow_sockets_do_not_stall_state_and_are_closed_at_the_header_timeout(live):
    """200 sockets that never finish their headers (half send nothing, half an unfinished request) and one
    that drips a header byte every 0.2 s: GET /api/state answers within the 5 s bound (in ms) meanwhile,
    and the server closes all of them by the header timeout (2 s here) + 1 s."""
    limits = ServerLimits(header_timeout=2.0, keep_alive=1.0)
    with served(live, limits) as addr:
        t0 = time.monotonic()
        socks = []
        for i in range(200):
            s = socket.create_connection(addr, timeout=5)
            if i % 2:
                s.sendall(b"GET /api/state HTTP/1.1\r\nHost: x\r\n")
            socks.append(s)
        drip = socket.create_connection(addr, timeout=5)
        dripped: dict[str, float] = {}

        def drip_bytes() -> None:
            try:
                drip.sendall(b"GET /api/state HTTP/1.1\r\nX-Slow: ")
                while time.monotonic() - t0 < 10.0:
                    drip.sendall(b"a")
                    time.sleep(0.2)
            except OSError:
                dripped["closed_after"] = time.monotonic() - t0

        thread = threading.Thread(target=drip_bytes)
        thread.start()
        lat = [timed_state(addr, timeout=5.0) for _ in range(20)]
        assert max(lat) < 5.0
        until = t0 + limits.header_timeout + 1.0
        closed = sum(closed_by_server(s, until) for s in socks)
        thread.join()
        for s in (*socks, drip):
            s.close()
        assert closed == 200, f"{closed} of 200 slow sockets closed by the server"
        assert dripped.get("closed_after", 99.0) < limits.header_timeout + 1.5, dripped
        assert timed_state(addr) < 1.0
        print(f"\n200 slow sockets: /api/state max {max(lat) * 1e3:.1f} ms; dripper closed {dripped}")


def test_an_idle_keep_alive_connection_is_closed_after_the_timeout(live):
    limits = ServerLimits(keep_alive=1.0, header_timeout=5.0)
    with served(live, limits) as addr, socket.create_connection(addr, timeout=5) as s:
        s.sendall(b"GET /api/info HTTP/1.1\r\nHost: x\r\n\r\n")
        data = b""
        while b"\r\n\r\n" not in data:
            data += s.recv(65536)
        head, _, rest = data.partition(b"\r\n\r\n")
        length = int(next(h.split(b":")[1] for h in head.split(b"\r\n") if h.lower().startswith(b"content-length")))
        while len(rest) < length:
            rest += s.recv(65536)
        assert head.startswith(b"HTTP/1.1 200") and json.loads(rest)["backend"] == "simulation"
        t0 = time.monotonic()
        assert closed_by_server(s, t0 + 4.0)
        idle = time.monotonic() - t0
        assert 0.8 < idle < 2.0, f"closed after {idle:.2f} s idle (keep-alive 1 s)"


def test_the_connection_limit_answers_503_at_once_and_idle_sockets_make_room(live):
    """``max_connections`` 20: 100 sockets that send nothing do not lock /api/state out (a new connection
    closes the longest-idle ones, idle > 0.5 s, to make room). Requests waiting for their bodies (busy, not
    idle) fill the server up to the limit: the next request gets a prompt 503, not a hang, and so does
    GET /api/state; when the waiting ones time out (408 naming ``body``), /api/state answers again."""
    limits = ServerLimits(max_connections=20, header_timeout=30.0, body_timeout=4.0)
    post = b"POST /api/fit HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 100\r\n\r\n"
    with served(live, limits) as addr:
        idle = [socket.create_connection(addr, timeout=5) for _ in range(100)]
        time.sleep(0.6)
        assert timed_state(addr) < 1.0
        evicted = sum(closed_by_server(s, time.monotonic() + 0.05) for s in idle)
        assert evicted >= 80, f"only {evicted} of 100 idle sockets were closed"
        for s in idle:
            s.close()
        time.sleep(0.3)  # the server sees them go
        busy, refused = [], b""
        for _ in range(40):  # one at a time, until the server refuses one
            s = socket.create_connection(addr, timeout=5)
            s.sendall(post)
            s.settimeout(0.05)
            try:
                refused = s.recv(65536)
            except TimeoutError:
                busy.append(s)
                continue
            s.close()
            break
        assert refused.startswith(b"HTTP/1.1 503") and len(busy) >= 15, (refused, len(busy))
        t0 = time.perf_counter()
        status, body = call(addr, "GET", "/api/state", timeout=5.0)
        assert status == 503 and time.perf_counter() - t0 < 1.0, (status, body)
        answers = []
        for s in busy:
            s.settimeout(limits.body_timeout + 2.0)
            answer = b""
            while chunk := s.recv(65536):  # to the server's close (the answer says connection: close)
                answer += chunk
            answers.append(answer)
            s.close()
        assert all(a.startswith(b"HTTP/1.1 408") and b'"field": "body"' in a for a in answers), answers[:2]
        assert timed_state(addr) < 1.0


def test_oversized_headers_get_400_and_websocket_clients_are_bounded(live):
    """Headers still incomplete past ``max_header_bytes`` (16 KiB) get 400 and a close (h11 bounds its buffer
    of an unfinished event; headers that arrive whole in one read are parsed); a third WebSocket client over
    ``max_ws_clients`` is closed with 1013 (try again later)."""
    with served(live) as addr, socket.create_connection(addr, timeout=5) as s:
        s.sendall(b"GET /api/state HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * (20 * 1024))  # no end of headers
        assert s.recv(65536).startswith(b"HTTP/1.1 400")
    with TestClient(create_app(live, limits=ServerLimits(max_ws_clients=2))) as c:
        with c.websocket_connect("/ws") as a, c.websocket_connect("/ws") as b:
            assert a.receive_json()["seq"] == 1 and b.receive_json()["seq"] == 1
            with pytest.raises(WebSocketDisconnect) as e, c.websocket_connect("/ws") as third:
                third.receive_json()
            assert e.value.code == 1013


def test_a_real_websocket_client_over_the_limit_gets_close_code_1013(live):
    """Over real HTTP (a browser, the ``websockets`` client), not only through the test client: the handshake
    of a client past ``max_ws_clients`` succeeds and the socket is then closed with 1013 and the reason, as
    documented (issue #32; before, the close came before the handshake's accept and the client saw HTTP 403)."""
    from websockets.exceptions import ConnectionClosedError
    from websockets.sync.client import connect

    with served(live, ServerLimits(max_ws_clients=1)) as (host, port):
        with connect(f"ws://{host}:{port}/ws", open_timeout=10) as first:
            assert json.loads(first.recv(timeout=10))["seq"] == 1
            with connect(f"ws://{host}:{port}/ws", open_timeout=10) as second:
                with pytest.raises(ConnectionClosedError) as e:
                    second.recv(timeout=10)
            assert e.value.rcvd is not None and e.value.rcvd.code == 1013, e.value
            assert "try again later" in e.value.rcvd.reason


def test_bad_limits_are_refused_naming_the_field():
    from rotorswarm.errors import ConfigError

    for kw in [{"max_body_bytes": 0}, {"header_timeout": math.nan}, {"max_connections": 2.5}, {"keep_alive": True}]:
        with pytest.raises(ConfigError) as e:
            ServerLimits(**kw)
        assert e.value.field == f"limits.{next(iter(kw))}"
