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
formation cannot fly now (nothing flying) gets 409.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from importlib import resources
from typing import Annotated, Any

import numpy as np
from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from rotorswarm.errors import ConfigError
from rotorswarm.formation.drawn import DrawnShape, fit_stroke
from rotorswarm.formation.specs import describe_shapes, shape_from_spec, spec_center
from rotorswarm.web.live import LiveFormation, outline

Finite = Annotated[float, Field(allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class FitRequest(_Strict):
    stroke: list[tuple[Finite, Finite]] = Field(max_length=20000)


class ShapeRequest(_Strict):
    shape: dict[str, Any]
    altitude: Finite | None = None


class StartRequest(ShapeRequest):
    n: int


class MoveRequest(_Strict):
    center: list[Finite] | None = Field(default=None, min_length=2, max_length=3)
    scale: Annotated[float, Field(ge=0.25, le=4.0)] | None = None


def spec_of(fit: DrawnShape) -> dict[str, Any]:
    """The shape specification of a fitted stroke (rounded to the millimetre)."""
    if fit.kind == "circle":
        return {"type": "circle", "center": np.round(fit.center, 3).tolist(), "radius": round(fit.size, 3)}
    if fit.kind == "curve":
        return {"type": "curve", "points": np.round(fit.vertices, 3).tolist()}
    return {"type": "polygon", "vertices": np.round(fit.vertices, 3).tolist()}


def _refusal(e: ConfigError, status: int = 400) -> JSONResponse:
    return JSONResponse({"field": e.field, "detail": str(e)}, status_code=status)


def create_app(live: LiveFormation, ws_hz: float = 30.0) -> FastAPI:
    if not (math.isfinite(ws_hz) and 1.0 <= ws_hz <= 120.0):
        raise ConfigError("ws_hz", f"must be 1..120 Hz, got {ws_hz}")
    app = FastAPI(title="rotorswarm draw and fly", version="1")
    static = resources.files("rotorswarm.web") / "static"
    app.mount("/static", StaticFiles(directory=str(static)), name="static")
    app.state.live = live
    app.state.clients = 0

    @app.exception_handler(RequestValidationError)
    async def invalid(request, exc: RequestValidationError) -> JSONResponse:
        # The field and the reason, without echoing the input (it may be a long stroke, or hold a NaN
        # that JSON cannot carry back).
        errors = [
            {"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
            for e in exc.errors()
        ]
        return JSONResponse({"detail": errors}, status_code=422)

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(str(static / "index.html"))

    @app.get("/api/info")
    def info() -> dict[str, Any]:
        return {
            "backend": live.kind,
            "area": {"low": list(live.area.low), "high": list(live.area.high)},
            "min_separation_m": live.min_separation,
            "max_uavs": live.max_uavs,
            "ws_hz": ws_hz,
        }

    @app.get("/api/shapes")
    def shapes() -> dict[str, Any]:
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

    def _do(fn, *args) -> Any:
        try:
            fn(*args)
        except ConfigError as e:
            return _refusal(e, 409 if e.field == "flight" else 400)
        return {"ok": True, "message": live.message}

    @app.post("/api/start")
    def start(req: StartRequest) -> Any:
        return _do(live.start, req.shape, req.n, req.altitude)

    @app.post("/api/shape")
    def shape(req: ShapeRequest) -> Any:
        return _do(live.set_shape, req.shape, req.altitude)

    @app.post("/api/move")
    def move(req: MoveRequest) -> Any:
        if req.center is None and req.scale is None:
            return _refusal(ConfigError("move", "give a centre, a scale or both"))
        return _do(live.move, req.center, req.scale)

    @app.post("/api/stop")
    def stop() -> Any:
        return _do(live.stop)

    @app.get("/api/state")
    def state() -> dict[str, Any]:
        out = live.state()
        out["clients"] = app.state.clients
        return out

    @app.websocket("/ws")
    async def ws(sock: WebSocket) -> None:
        await sock.accept()
        app.state.clients += 1
        period = 1.0 / ws_hz
        seq = 0
        next_t = time.monotonic()
        try:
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


def serve(live: LiveFormation, host: str = "127.0.0.1", port: int = 8765, ws_hz: float = 30.0, log=None) -> None:
    """Serve the page until Ctrl-C (or SIGTERM); the formation is stopped on the way out."""
    import uvicorn

    app = create_app(live, ws_hz)
    config = uvicorn.Config(app, host=host, port=port, log_level="warning", ws="websockets-sansio", lifespan="off")
    server = uvicorn.Server(config)
    try:
        server.run()
    finally:
        live.close()
