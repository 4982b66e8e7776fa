"""``rotorswarm ui``: the draw-and-fly page (thesis 5.4.1, with a browser in place of the Leap Motion).

One page and a small JSON API, served by uvicorn on 127.0.0.1 unless asked otherwise:

=====================  ===========================================================================
``GET  /``             the page (``static/``)
``GET  /api/info``     flight area, minimum separation, backend, UAV limit
``GET  /api/shapes``   the registered shape types: description, fields, which fields are points and
                       lengths (how the page moves and scales a spec), presets
``POST /api/fit``      ``{"stroke": [[x, y], ...]}`` (m) → the fitted shape: class, centre, size, spec,
                       its centre and outline, how many UAVs it holds at the minimum separation
``POST /api/start``    ``{"shape": spec, "n": N, "altitude": z}``: fly N UAVs to the shape
``POST /api/shape``    ``{"shape": spec, "altitude": z}``: switch the shape in flight
``POST /api/move``     ``{"center": [x, y(, z)], "scale": s}``: glide the shape (time-varying mode)
``POST /api/stop``     stop the simulation / land the swarm
``GET  /api/state``    the formation now (positions, status, errors, convergence, the shape's outline)
``WS   /ws``           the same state pushed at ``ws_hz`` (default 30 Hz)
=====================  ===========================================================================

Shape specifications are those of the swarm's operator commands (:mod:`rotorswarm.formation.specs`). A
malformed request gets 422 (its schema) or 400 (its values), with the field and the reason; a request the
formation cannot fly now (nothing flying, or another start or stop in progress) gets 409.

Hardening (:class:`ServerLimits`): starts, stops and changes run one at a time under the backend's control
lock (:func:`rotorswarm.web.live.serialised`); every field of a shape is checked for its type, finiteness
and size before the shape is built (:func:`check_spec`); a body larger than ``max_body_bytes`` gets 413
before it is parsed (:class:`BodyLimit`), and one that does not arrive within ``body_timeout`` gets 408;
uvicorn closes a connection whose request headers are not complete within ``header_timeout``
(:class:`HeaderTimeoutH11`), an idle keep-alive connection after ``keep_alive``, and answers 503 beyond
``max_connections``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, fields
from importlib import resources
from typing import Annotated, Any, ClassVar

import h11
import numpy as np
from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, StrictInt
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from rotorswarm.errors import ConfigError
from rotorswarm.formation.drawn import DrawnShape, fit_stroke
from rotorswarm.formation.specs import describe_shapes, shape_from_spec, shape_type, spec_center
from rotorswarm.web.live import LiveFormation, outline

log = logging.getLogger("rotorswarm.web")

# Strict: a string or a boolean where a number is expected is refused, not converted ("1.5", true).
Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]

MAX_SPEC_ITEMS = 20_000  # numbers and lists in one shape specification (a stroke has at most 20,000 points)
MAX_MAGNITUDE = 1e6  # any number in a shape specification (m, m/s, 1/s, s); a flight area is tens of metres
MOTION_FIELDS = ("velocity", "scale_rate", "t0")


@dataclass(frozen=True)
class ServerLimits:
    """The server's bounds on what a client may send and hold open (``rotorswarm ui``'s defaults).

    Parameters
    ----------
    max_body_bytes : int
        A request body larger than this gets 413, before it is parsed: on its Content-Length at once, or
        as soon as a streamed (chunked) body passes it.
    body_timeout : float
        s for a request's whole body to arrive, else 408.
    header_timeout : float
        s for a request's headers to be complete, from the connection's opening or the end of its last
        response; then the connection is closed (a client that never finishes its headers holds nothing).
    keep_alive : float
        s an idle keep-alive connection is kept open (uvicorn's ``timeout_keep_alive``).
    max_connections : int
        Open connections and running requests from which a request gets 503 (uvicorn's
        ``limit_concurrency``); a new connection that reaches it first closes the connection that has
        waited longest for a request's headers (:class:`HeaderTimeoutH11`).
    max_header_bytes : int
        The largest request line and headers (uvicorn's ``h11_max_incomplete_event_size``); larger: 400.
    max_ws_clients : int
        WebSocket clients at once; the next one is closed with code 1013 (try again later).
    ws_max_size : int
        The largest WebSocket message a client may send (the page sends none).
    """

    max_body_bytes: int = 1 << 20
    body_timeout: float = 10.0
    header_timeout: float = 10.0
    keep_alive: float = 5.0
    max_connections: int = 256
    max_header_bytes: int = 16 * 1024
    max_ws_clients: int = 32
    ws_max_size: int = 64 * 1024

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
            if not ok or (f.type == "int" and not isinstance(v, int)):
                raise ConfigError(f"limits.{f.name}", f"must be a positive {f.type}, got {v!r}")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class FitRequest(_Strict):
    stroke: list[tuple[Finite, Finite]] = Field(max_length=20000)


class ShapeRequest(_Strict):
    shape: dict[str, Any]
    altitude: Finite | None = None


class StartRequest(ShapeRequest):
    n: StrictInt  # not "4", 4.0 or true


class MoveRequest(_Strict):
    center: list[Finite] | None = Field(default=None, min_length=2, max_length=3)
    scale: Annotated[float, Field(ge=0.25, le=4.0, strict=True)] | None = None


# -- the fields of a shape specification ------------------------------------------------------------------
def _what(v: Any) -> str:
    """A short description of a JSON value for an error message (never the whole value)."""
    if isinstance(v, str):
        return f"a string ({v[:20]!r}{'…' if len(v) > 20 else ''})"
    if isinstance(v, bool):
        return f"a boolean ({str(v).lower()})"
    if v is None:
        return "null"
    if isinstance(v, dict):
        return f"an object of {len(v)} fields"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    return repr(v)[:40]


def _number(v: Any, field: str, low: float = -MAX_MAGNITUDE) -> None:
    """``v`` is a finite JSON number in [low, MAX_MAGNITUDE], or ConfigError naming ``field``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(field, f"must be a number, got {_what(v)}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(field, f"must be a finite number, got {v}")
    if not low <= v <= MAX_MAGNITUDE:
        raise ConfigError(field, f"must be a number in {low:g}..{MAX_MAGNITUDE:g}, got {_what(v)}")


def _form(description: str) -> int:
    """How deep a shape field's lists nest, from its description in the type's ``fields``: 2 for a list of
    points (``"[[x, y], ...]"``), 1 for a point or a list of numbers (``"[x, y, z]"``), 0 for a number."""
    d = description.lstrip()
    return 2 if d.startswith("[[") else 1 if d.startswith("[") else 0


def _numbers(value: Any, field: str, low: float, budget: int, nest: int) -> int:
    """Check a field holding a number (``nest`` 0), a point (1) or a list of points (2); returns how many
    numbers and lists it holds (at most ``budget``). Raises ConfigError naming the element (``field[3][1]``)."""
    count = 0
    stack = [(value, field, 0)]
    while stack:
        v, where, depth = stack.pop()
        count += 1
        if count > budget:
            raise ConfigError(field, f"holds more than {budget} numbers")
        if isinstance(v, list):
            if depth >= nest:
                form = ("a number", "a list of numbers", "a list of points")[nest]
                raise ConfigError(
                    where, f"must be {form} here, got {_what(v)}" if depth else f"must be {form}, got {_what(v)}"
                )
            stack.extend((x, f"{where}[{i}]", depth + 1) for i, x in reversed(list(enumerate(v))))
        else:
            _number(v, where, low)
    return count


def check_spec(spec: dict[str, Any], where: str = "command.shape") -> None:
    """Check every field of a shape specification from a request before the shape is built.

    The type must be registered; every other field must be one the type declares (its ``fields``) or
    ``motion``. A field holds null (left out), a finite number, a point or a list of points, as its
    description in ``fields`` begins (``[[`` a list of points, ``[`` a point, else a number); its numbers
    are at most 10⁶ in size, a length field's ≥ 0. ``motion`` holds ``velocity`` (3 numbers), ``scale_rate`` and
    ``t0`` (numbers). The whole specification holds at most ``MAX_SPEC_ITEMS`` numbers and lists. What the
    values mean (a positive radius, a convex polygon, the flight area) is checked by the shape's type and
    :func:`rotorswarm.swarm.config.check_shape` afterwards.

    Parameters
    ----------
    spec : dict
        The specification (``{"type": "circle", "center": [0, 0], "radius": 1}``).
    where : str
        The field it came from, for errors (as :func:`~rotorswarm.swarm.config.check_shape` names it).

    Raises
    ------
    ConfigError
        Naming the offending field (``command.shape.corner_radius``, ``command.shape.motion.t0``,
        ``command.shape.vertices[2][0]``) and the reason.
    """
    kind = shape_type(spec.get("type"), where)
    budget = MAX_SPEC_ITEMS
    for key, value in spec.items():
        if key in ("type", "motion"):
            continue
        if key not in kind.fields:
            known = ", ".join([*kind.fields, "motion"])
            raise ConfigError(f"{where}.{key}", f"is not a field of a {kind.name} (its fields: {known})")
        if value is not None:
            low = 0.0 if key in kind.lengths else -MAX_MAGNITUDE
            budget -= _numbers(value, f"{where}.{key}", low, budget, _form(kind.fields[key]))
    motion = spec.get("motion")
    if motion is None:
        return
    if not isinstance(motion, dict):
        raise ConfigError(f"{where}.motion", f"must be an object with {', '.join(MOTION_FIELDS)}, got {_what(motion)}")
    for key, value in motion.items():
        field = f"{where}.motion.{key}"
        if key not in MOTION_FIELDS:
            raise ConfigError(field, f"is not a field of a motion (its fields: {', '.join(MOTION_FIELDS)})")
        if key == "velocity":
            if not isinstance(value, list) or len(value) != 3:
                raise ConfigError(field, f"must be [vx, vy, vz] (m/s), got {_what(value)}")
            for i, v in enumerate(value):
                _number(v, f"{field}[{i}]")
        else:
            _number(value, field)


def spec_of(fit: DrawnShape) -> dict[str, Any]:
    """The shape specification of a fitted stroke (rounded to the millimetre)."""
    if fit.kind == "circle":
        return {"type": "circle", "center": np.round(fit.center, 3).tolist(), "radius": round(fit.size, 3)}
    if fit.kind == "curve":
        return {"type": "curve", "points": np.round(fit.vertices, 3).tolist()}
    return {"type": "polygon", "vertices": np.round(fit.vertices, 3).tolist()}


def _refusal(e: ConfigError, status: int = 400) -> JSONResponse:
    return JSONResponse({"field": e.field, "detail": str(e)}, status_code=status)


# -- the request body: bounded in size and in time --------------------------------------------------------
async def _answer(send: Send, status: int, field: str, detail: str) -> None:
    """A JSON refusal sent straight from ASGI, closing the connection (the rest of the body is not read)."""
    body = json.dumps({"field": field, "detail": f"{field}: {detail}"}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": [*headers, (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """ASGI middleware: a request's body is read whole, up to a limit and a deadline, before the app sees it.

    A Content-Length above ``max_bytes`` gets 413 at once, without reading the body; a streamed (chunked)
    body gets 413 as soon as it passes ``max_bytes``; a body that has not arrived within ``timeout`` s gets
    408. So no parser ever sees more than ``max_bytes``, and a slow sender holds no more than its socket.

    Parameters
    ----------
    app : ASGI application
    max_bytes : int
    timeout : float
    """

    def __init__(self, app: ASGIApp, max_bytes: int, timeout: float) -> None:
        self.app, self.max_bytes, self.timeout = app, max_bytes, timeout

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope["headers"]:
            if name == b"content-length" and value.isdigit() and int(value) > self.max_bytes:
                await _answer(send, 413, "body", f"{int(value)} bytes, more than the limit of {self.max_bytes}")
                return
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout
        chunks: list[bytes] = []
        size, more = 0, True
        while more:
            try:
                msg = await asyncio.wait_for(receive(), max(deadline - loop.time(), 0.0))
            except TimeoutError:
                await _answer(send, 408, "body", f"not received within {self.timeout:g} s ({size} bytes came)")
                return
            if msg["type"] == "http.disconnect":
                return
            chunk = msg.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await _answer(send, 413, "body", f"more than the limit of {self.max_bytes} bytes (streamed)")
                return
            chunks.append(chunk)
            more = msg.get("more_body", False)
        whole: Message | None = {"type": "http.request", "body": b"".join(chunks), "more_body": False}

        async def replay() -> Message:
            nonlocal whole
            if whole is not None:
                msg, whole = whole, None
                return msg
            return await receive()  # after the body: the disconnect

        await self.app(scope, replay, send)


# -- uvicorn: a deadline on request headers ----------------------------------------------------------------
class HeaderTimeoutH11(H11Protocol):
    """uvicorn's h11 protocol with a deadline on request headers, which uvicorn 0.54 does not have, and room
    made for a new connection by closing the longest-idle one.

    From a connection's opening, and again from the end of each response, the next request's line and
    headers must be complete within ``header_timeout`` s, else the connection is closed. uvicorn's own
    keep-alive timer closes an idle connection earlier (``timeout_keep_alive``), but it is cancelled by the
    first byte of a request; this deadline is not, so a client that drips its headers a byte at a time
    (slowloris) is closed too. A connection upgraded to a WebSocket, or busy with a request, is left alone.

    When a new connection makes ``max_connections`` or more (uvicorn answers 503 from there on), the
    connections that have waited longest for a request's headers, and longer than ``idle_grace`` s, are
    closed until there is room: sockets that never send a request cannot crowd out a client that sends one
    at once (a connection younger than ``idle_grace`` is spared: its headers may be on their way).
    """

    header_timeout: float = 10.0
    max_connections: int | None = None
    idle_grace: float = 0.5
    # The connections waiting for headers, oldest first (one per server: server_config makes a subclass
    # with its own); entries that have since got a request are dropped when they come to the front.
    waiting: ClassVar[OrderedDict[HeaderTimeoutH11, float]] = OrderedDict()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._header_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._arm_header_timer()
        if self.max_connections is not None and len(self.connections) >= self.max_connections:
            self._close_longest_idle()

    def _waiting(self) -> bool:
        """Waiting for a request's headers (none yet, or the last response done), not closing."""
        done = self.cycle is None or self.cycle.response_complete
        return done and self.conn.their_state is h11.IDLE and not self.transport.is_closing()

    def _close_longest_idle(self) -> None:
        assert self.max_connections is not None
        excess = len(self.connections) - self.max_connections + 1
        old = self.loop.time() - self.idle_grace
        queue = self.waiting
        while excess > 0 and queue:
            c, since = next(iter(queue.items()))
            if since >= old:
                break  # the rest are younger still
            del queue[c]
            if c is not self and c._waiting() and c._idle_since == since:
                c.transport.close()
                excess -= 1

    def _arm_header_timer(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
        self._idle_since = self.loop.time()
        self._header_timer = self.loop.call_later(self.header_timeout, self._headers_too_slow)
        self.waiting.pop(self, None)
        self.waiting[self] = self._idle_since

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if not self.transport.is_closing() and self.conn.their_state is h11.IDLE:
            self.transport.close()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None
        self.waiting.pop(self, None)
        super().connection_lost(exc)


def server_config(app: Any, host: str, port: int, limits: ServerLimits | None = None, **kw: Any) -> Any:
    """The uvicorn configuration ``rotorswarm ui`` serves ``app`` with: ``limits``' timeouts and bounds.

    Parameters
    ----------
    app : ASGI application
        :func:`create_app`'s.
    host, port
        Where to listen.
    limits : ServerLimits, optional
        The defaults if None.
    **kw
        Other :class:`uvicorn.Config` options (they override).

    Returns
    -------
    uvicorn.Config
    """
    import uvicorn

    limits = limits or ServerLimits()
    bounds = {
        "header_timeout": float(limits.header_timeout),
        "max_connections": limits.max_connections,
        "waiting": OrderedDict(),
    }
    protocol = type("HeaderTimeoutH11", (HeaderTimeoutH11,), bounds)
    options: dict[str, Any] = {
        "log_level": "warning",
        "ws": "websockets-sansio",
        "lifespan": "off",
        "http": protocol,
        "timeout_keep_alive": limits.keep_alive,
        "limit_concurrency": limits.max_connections,
        "h11_max_incomplete_event_size": limits.max_header_bytes,
        "ws_max_size": limits.ws_max_size,
        "timeout_graceful_shutdown": 5,
        **kw,
    }
    return uvicorn.Config(app, host=host, port=port, **options)


def create_app(live: LiveFormation, ws_hz: float = 30.0, limits: ServerLimits | None = None) -> FastAPI:
    """The page and its API, driving ``live``.

    Parameters
    ----------
    live : LiveFormation
        The backend (a simulation here, or a running swarm).
    ws_hz : float
        WebSocket updates per second (1..120).
    limits : ServerLimits, optional
        The body limit and timeout, and the WebSocket client limit, applied here (the defaults if None);
        the connection's own bounds are uvicorn's (:func:`server_config`).

    Returns
    -------
    FastAPI
    """
    if not (math.isfinite(ws_hz) and 1.0 <= ws_hz <= 120.0):
        raise ConfigError("ws_hz", f"must be 1..120 Hz, got {ws_hz}")
    limits = limits or ServerLimits()
    app = FastAPI(title="rotorswarm draw and fly", version="1")
    app.add_middleware(BodyLimit, max_bytes=limits.max_body_bytes, timeout=limits.body_timeout)
    static = resources.files("rotorswarm.web") / "static"
    app.mount("/static", StaticFiles(directory=str(static)), name="static")
    app.state.live = live
    app.state.clients = 0
    app.state.limits = limits

    @app.exception_handler(RequestValidationError)
    async def invalid(request, exc: RequestValidationError) -> JSONResponse:
        # The field and the reason, without echoing the input (it may be a long stroke, or hold a NaN
        # that JSON cannot carry back).
        errors = [
            {"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
            for e in exc.errors()
        ]
        return JSONResponse({"detail": errors}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def refused(request, exc: StarletteHTTPException) -> JSONResponse:
        # FastAPI's own refusals (a body it cannot parse, an unknown path or method), with a field too.
        field = {400: "body", 404: "path", 405: "method"}.get(exc.status_code, "request")
        return JSONResponse(
            {"field": field, "detail": f"{field}: {exc.detail}"}, status_code=exc.status_code, headers=exc.headers
        )

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(str(static / "index.html"))

    # GETs that read the formation run on the event loop (they take microseconds and no lock for long), so
    # that requests waiting in the thread pool (a start being built, a stop waiting for it) never delay them.
    @app.get("/api/info")
    async def info() -> dict[str, Any]:
        return {
            "backend": live.kind,
            "area": {"low": list(live.area.low), "high": list(live.area.high)},
            "min_separation_m": live.min_separation,
            "max_uavs": live.max_uavs,
            "ws_hz": ws_hz,
        }

    @app.get("/api/shapes")
    async def shapes() -> dict[str, Any]:
        return {"types": describe_shapes()}

    @app.post("/api/fit")
    def fit(req: FitRequest) -> Any:
        try:
            drawn = fit_stroke(np.array(req.stroke, float).reshape(-1, 2))
            spec = spec_of(drawn)
            shape, box = shape_from_spec(spec)
        except ConfigError as e:
            return _refusal(e)
        holds = shape.capacity(live.min_separation) if live.min_separation > 0 else None
        return {
            "kind": drawn.kind,
            "center": np.round(drawn.center, 3).tolist(),
            "size_m": round(drawn.size, 3),
            "spec": spec,
            "holds": holds,
            "box": np.nan_to_num(box[:, :2]).round(3).tolist(),
            "spec_center": np.round(spec_center(spec)[:2], 4).tolist(),
            "outline": [p[:2] for p in outline(shape, 0.0)],
        }

    def _motion(spec: dict[str, Any], altitude: float | None, n: int) -> None:
        """A moving shape: refused naming ``command.shape.motion`` if its motion (not the shape) leaves the
        flight area before the flight ends (``live.until``), and by the simulation, which flies motion only
        through its glide (/api/move)."""
        try:
            live.check(spec, altitude, n)
        except ConfigError as e:
            try:
                live.check({k: v for k, v in spec.items() if k != "motion"}, altitude, n)
            except ConfigError:
                raise e from None  # the shape itself is refused: its own reason
            why = str(e).split(": ", 1)[-1]
            span = "" if live.until is None else f" (up to t = {live.until:g} s, the flight's end)"
            raise ConfigError("command.shape.motion", f"the moving shape{span} {why}") from None
        if live.kind == "simulation":
            raise ConfigError(
                "command.shape.motion",
                "the in-process simulation does not fly a shape's own motion: glide it with Move "
                "(/api/move), or drive a swarm (rotorswarm ui --swarm), whose agents fly it",
            )

    def _do(fn, *args, spec: dict[str, Any] | None = None, altitude: float | None = None, n: int = 2) -> Any:
        try:
            if spec is not None:
                check_spec(spec)
                if spec.get("motion") is not None:
                    _motion(spec, altitude, n)
            fn(*args)
        except ConfigError as e:
            return _refusal(e, 409 if e.field == "flight" else 400)
        except (ArithmeticError, LookupError, TypeError, ValueError, AttributeError) as e:
            # A value check_spec let through and a shape's builder did not expect: refused all the same
            # (tests/test_web_hardening.py asserts that none of its cases ends here).
            log.warning("request refused on an unexpected %s: %s", type(e).__name__, e)
            field = "command.shape" if spec is not None else getattr(fn, "__name__", "request")
            detail = f"{field}: could not be built ({type(e).__name__}: {e})"
            return JSONResponse({"field": field, "detail": detail[:500]}, status_code=400)
        return {"ok": True, "message": live.message}

    def _flying() -> int:
        snap = live.snapshot
        return max(len(snap.positions), 2) if snap is not None else 2

    @app.post("/api/start")
    def start(req: StartRequest) -> Any:
        return _do(live.start, req.shape, req.n, req.altitude, spec=req.shape, altitude=req.altitude, n=max(req.n, 2))

    @app.post("/api/shape")
    def shape(req: ShapeRequest) -> Any:
        return _do(live.set_shape, req.shape, req.altitude, spec=req.shape, altitude=req.altitude, n=_flying())

    @app.post("/api/move")
    def move(req: MoveRequest) -> Any:
        if req.center is None and req.scale is None:
            return _refusal(ConfigError("move", "give a centre, a scale or both"))
        alt = live.altitude
        if req.center is not None and len(req.center) == 3 and alt is not None and abs(req.center[2] - alt) > 1e-3:
            # A 2D shape flies at its altitude: a z here would move it off it, unchecked by the fence.
            why = f"the shape is 2D and flies at {alt:g} m: give [x, y], or change the altitude with /api/shape"
            return _refusal(ConfigError("center", f"{why} (z was {req.center[2]:g})"))
        return _do(live.move, req.center, req.scale)

    @app.post("/api/stop")
    def stop() -> Any:
        return _do(live.stop)

    @app.get("/api/state")
    async def state() -> dict[str, Any]:
        out = live.state()
        out["clients"] = app.state.clients
        return out

    @app.websocket("/ws")
    async def ws(sock: WebSocket) -> None:
        if app.state.clients >= limits.max_ws_clients:
            # Accepted first, then closed: a close before the handshake's accept reaches a real client as HTTP
            # 403, not as the documented close code 1013 (try again later) it can act on.
            try:
                await sock.accept()
                await sock.close(code=1013, reason=f"more than {limits.max_ws_clients} clients; try again later")
            except (WebSocketDisconnect, RuntimeError, OSError):
                pass
            return
        app.state.clients += 1  # counted before the first await: two handshakes at once cannot both pass
        period = 1.0 / ws_hz
        seq = 0
        next_t = time.monotonic()
        try:
            await sock.accept()
            while True:
                msg = live.state()
                seq += 1
                msg["seq"] = seq
                msg["sent"] = time.time()
                await sock.send_text(json.dumps(msg))
                next_t += period
                delay = next_t - time.monotonic()
                if delay < -period:  # fell behind (a slow client): skip frames instead of bursting
                    next_t = time.monotonic()
                    delay = 0.0
                await asyncio.sleep(max(delay, 0.0))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            app.state.clients -= 1

    return app


def serve(
    live: LiveFormation,
    host: str = "127.0.0.1",
    port: int = 8765,
    ws_hz: float = 30.0,
    log=None,
    limits: ServerLimits | None = None,
) -> None:
    """Serve the page until Ctrl-C (or SIGTERM); the formation is stopped on the way out.

    Parameters
    ----------
    live : LiveFormation
    host, port
        Where to listen (127.0.0.1 unless asked otherwise).
    ws_hz : float
        WebSocket updates per second.
    log
        Unused (kept for callers that pass it).
    limits : ServerLimits, optional
        Bounds on bodies, headers, idle connections and clients (:class:`ServerLimits`' defaults if None).
    """
    import uvicorn

    limits = limits or ServerLimits()
    server = uvicorn.Server(server_config(create_app(live, ws_hz, limits), host, port, limits))
    try:
        server.run()
    finally:
        live.close()
