"""What the draw-and-fly page drives: a live formation, either simulated here or a running Zenoh swarm.

Both backends take the same operator requests — start with a shape and a number of UAVs, switch the
shape in flight, glide the shape's centre and size (the time-varying mode), stop — checked as the swarm's
agents check operator commands (:func:`rotorswarm.swarm.operator.parse_command`: the shape
specification, the flight area, the capacity at the minimum separation). Both hand out snapshots: the
UAVs' positions, their status, and the formation's shape and balance errors against the current shape
(:mod:`rotorswarm.formation.metrics`: the figures the simulation and the swarm's world report).

* :class:`SimFormation` runs the single-process formation simulation of chapter 5
  (:func:`rotorswarm.sim.formation.build_formation`: the full vehicle simulation with its mismatch,
  wind, motion capture, IMU and estimator) in a thread, paced to the wall clock (``speed`` × real time)
  by the runner's :class:`~rotorswarm.sim.clock.WallClock`, with the operator's requests and the
  snapshots hooked in at each control instant.
* :class:`SwarmFormation` talks to a swarm started by ``rotorswarm swarm up``: it sends operator commands
  and listens to the world's sensor messages and the agents' status reports.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.formation import metrics
from rotorswarm.formation.metrics import holds_altitude, uses_cycle
from rotorswarm.formation.shapes import ClosedCurve, MovingShape, Shape, Sphere
from rotorswarm.formation.specs import local_shape, moved_spec, shape_from_spec, spec_center
from rotorswarm.swarm.config import Geofence, SwarmConfig, check_shape
from rotorswarm.swarm.operator import next_command_seq, shape_command
from rotorswarm.vehicle.airframe import DEFAULT_SWARM_AIRFRAME

_F = TypeVar("_F", bound=Callable[..., Any])

# How long a request waits for another one to finish (s): a start never waits (a second start while one is
# being built is refused, not queued behind it); a change of shape or a move waits briefly; a stop waits
# for a start being built, so that it always takes effect.
START_WAIT, CHANGE_WAIT, STOP_WAIT = 0.0, 2.0, 30.0


def serialised(wait: float) -> Callable[[_F], _F]:
    """Run a backend's request under its control lock (:attr:`LiveFormation.control`).

    One start, stop, shape change or move at a time, so that two requests never interleave (two starts
    would otherwise both stop the old flight and both start a new one). The lock is re-entrant: a start
    stops the old flight through :meth:`stop`.

    Parameters
    ----------
    wait : float
        How long (s) to wait for the lock; 0 to refuse at once if another request holds it.

    Raises
    ------
    ConfigError
        ``flight`` (the server answers 409), if another request still holds the lock after ``wait``.
    """

    def wrap(fn: _F) -> _F:
        @functools.wraps(fn)
        def inner(self: LiveFormation, *args: Any, **kwargs: Any) -> Any:
            got = self.control.acquire(timeout=wait) if wait > 0 else self.control.acquire(blocking=False)
            if not got:
                raise ConfigError(
                    "flight", f"busy: another start, stop or change is in progress; try again ({fn.__name__})"
                )
            try:
                return fn(self, *args, **kwargs)
            finally:
                self.control.release()

        return inner  # type: ignore[return-value]

    return wrap


# -- the time-varying mode: a shape that glides towards the operator's centre and size -------------------
class Glide:
    """Centre and scale that move from where they are towards the operator's targets at bounded rates.

    Between two requests both are pure functions of time (straight ramps, then rest), so the formation law
    can differentiate the shape's motion for its feedforward (:meth:`MovingShape.feedforward`).
    """

    def __init__(self, center: np.ndarray, speed: float = 0.5, scale_rate: float = 0.25) -> None:
        c = np.asarray(center, float)
        self.speed, self.scale_rate = speed, scale_rate
        # (t0, c0, c_target, s0, s_target): replaced as one tuple, so a reader never sees half an update.
        self._ramp = (0.0, c, c, 1.0, 1.0)

    def center(self, t: float) -> np.ndarray:
        t0, c0, c1, _, _ = self._ramp
        d = c1 - c0
        dist = float(np.linalg.norm(d))
        if dist < 1e-12:
            return c1
        return c0 + d * min(1.0, self.speed * max(t - t0, 0.0) / dist)

    def scale(self, t: float) -> float:
        t0, _, _, s0, s1 = self._ramp
        step = self.scale_rate * max(t - t0, 0.0)
        return s1 if abs(s1 - s0) <= step else s0 + math.copysign(step, s1 - s0)

    def retarget(self, t: float, center: np.ndarray | None, scale: float | None) -> None:
        c_now, s_now = self.center(t), self.scale(t)
        _, _, c1, _, s1 = self._ramp
        c1 = c1 if center is None else np.asarray(center, float)
        s1 = s1 if scale is None else float(scale)
        self._ramp = (t, c_now, c1, s_now, s1)

    def targets(self) -> tuple[np.ndarray, float]:
        return self._ramp[2], self._ramp[4]


def gliding(spec: dict, shape: Shape, center: np.ndarray) -> tuple[MovingShape, Glide]:
    """The shape built from ``spec``, about ``center``, carried by a :class:`Glide` that starts at rest where
    it is drawn."""
    c = np.asarray(center, float)
    glide = Glide(c)
    return MovingShape(local_shape(spec, shape, c), center=glide.center, scale=glide.scale), glide


def outline(shape: Shape, t: float, n: int = 180) -> list[list[float]]:
    """Points to draw the shape with at time ``t``: a shape's own ``outline(n)`` if it has one, else a closed
    curve's ``n`` points, or a sphere's equator and a meridian (empty for a shape that is neither)."""
    s = metrics.shape_at(shape, t)
    base = s.shape if isinstance(s, MovingShape) else s
    own = getattr(base, "outline", None)
    if callable(own):
        pts = np.asarray(own(n), float)
    elif isinstance(base, ClosedCurve):
        pts = base.point_at(np.linspace(0.0, base.length, n, endpoint=False))
    elif isinstance(base, Sphere):
        a = np.linspace(0, 2 * np.pi, n // 2, endpoint=False)
        ring = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)])
        meridian = np.column_stack([np.cos(a), np.zeros_like(a), np.sin(a)])
        pts = base.center + base.radius * np.vstack([ring, meridian])
    else:
        return []
    if isinstance(s, MovingShape):
        pts = s._to_world(pts, s.t)
    return np.round(pts, 4).tolist()


@dataclass
class Snapshot:
    t: float
    positions: np.ndarray  # (N, 3)
    status: list[str]
    shape_error: float
    balance_error: float
    converged_for: float  # s for which both errors have stayed within tolerance (0 if not now)
    min_separation: float
    shape_version: int  # the shape the errors are measured against


class LiveFormation:
    """The operator's side of a live formation: requests are checked here, then flown by a backend."""

    kind = "abstract"

    def __init__(self, area: Geofence, min_separation: float, max_uavs: int) -> None:
        self.area = area
        self.min_separation = min_separation
        self.max_uavs = max_uavs
        self.until: float | None = None  # the flight's end (s): a moving shape is fenced up to it
        self.lock = threading.RLock()  # the shape and the snapshot's fields: held only while they are read or set
        self.control = threading.RLock()  # one request at a time (:func:`serialised`); never taken by a flight
        self.spec: dict | None = None
        self.altitude: float | None = None
        self.shape: Shape | None = None
        self.shape_version = 0
        self.message = ""
        self.snapshot: Snapshot | None = None
        self.frames = 0
        self._ok_since: float | None = None
        self._ok_version = -1
        # The cycle order the balance is measured on: fixed at the first snapshot of a shape version, kept
        # while that version and the number of UAVs seen stay the same.

    # -- checks ------------------------------------------------------------------------------------------
    def check(self, spec: Any, altitude: Any, n: int) -> tuple[Shape, float | None]:
        """The shape of a request, or ConfigError naming the field (as an agent would refuse the command)."""
        alt = 1.0 if altitude is None else altitude
        return check_shape(spec, alt, self.area, self.min_separation, max(n, 2), until=self.until)

    # -- snapshots ------------------------------------------------------------------------------------------
    def _snap(self, t: float, x: np.ndarray, status: list[str]) -> None:
        with self.lock:
            shape, alt, version = self.shape, self.altitude, self.shape_version
        if version != self._ok_version:  # a new shape: convergence is judged afresh
            self._ok_since, self._ok_version = None, version
        if shape is None or len(x) < 2:
            e = b = float("nan")
        else:
            # Balance along the agents' order on the curve now (formation/metrics.py: physical, the ring
            # the formation is in), as the simulation's and the world's final figures are.
            e, b = metrics.formation_errors(shape, t, x, alt)
        ok = e < metrics.SHAPE_TOLERANCE_M and b < metrics.BALANCE_TOLERANCE
        if not ok:
            self._ok_since = None
        elif self._ok_since is None:
            self._ok_since = t
        sep = metrics.min_separation(x)
        held = 0.0 if self._ok_since is None else t - self._ok_since
        self.snapshot = Snapshot(t, x.copy(), status, e, b, held, sep, version)
        self.frames += 1

    def state(self, with_outline: bool = True) -> dict[str, Any]:
        """A JSON-ready view of the formation now."""
        snap = self.snapshot
        with self.lock:
            shape, spec, version = self.shape, self.spec, self.shape_version
            out: dict[str, Any] = {
                "backend": self.kind,
                "running": self.running(),
                "message": self.message,
                "shape_version": version,
                "spec": spec,
                "altitude": self.altitude,
                "planar": None if shape is None else uses_cycle(shape),
            }
        if snap is None:
            out.update(t=0.0, n=0, positions=[], status=[], converged=False)
            return out

        def num(v: float) -> float | None:
            return None if not math.isfinite(v) else round(v, 5)

        out.update(
            t=round(snap.t, 3),
            n=len(snap.positions),
            positions=np.round(snap.positions, 3).tolist(),
            status=snap.status,
            shape_error_m=num(snap.shape_error),
            balance_error=num(snap.balance_error),
            measured_against=snap.shape_version,
            converged=snap.shape_version == version and snap.converged_for >= 1.0,
            converged_for_s=round(snap.converged_for, 2),
            min_separation_m=num(snap.min_separation),
        )
        if with_outline and shape is not None:
            out["outline"] = outline(shape, snap.t)
        return out

    # -- requests (implemented by the backends) ------------------------------------------------------------
    def running(self) -> bool:
        raise NotImplementedError

    def start(self, spec: dict, n: int, altitude: float | None) -> None:
        raise NotImplementedError

    def set_shape(self, spec: dict, altitude: float | None) -> None:
        raise NotImplementedError

    def move(self, center: list[float] | None, scale: float | None) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        self.stop()

    def _accept(self, spec: dict, shape: Shape, altitude: float | None) -> None:
        # A copy of a moving shape for the snapshots: ``at(t)`` sets its time, and the controller's own
        # object is evaluated at the controller's times in the simulation thread.
        with self.lock:
            self.spec, self.shape, self.altitude = spec, copy.copy(shape), altitude
            self.shape_version += 1


# -- the in-process simulation ---------------------------------------------------------------------------
class _Stopped(Exception):
    pass


class SimFormation(LiveFormation):
    """The formation simulation of chapter 5, run in a thread at ``speed`` × real time."""

    kind = "simulation"

    def __init__(
        self,
        area: Geofence | None = None,
        min_separation: float = 0.6,
        speed: float = 1.0,
        airframe: str = DEFAULT_SWARM_AIRFRAME,
        realistic: bool = True,
        frame_hz: float = 30.0,
        max_uavs: int = 200,
        duration: float = 3600.0,
        seed: int = 0,
    ) -> None:
        area = area or Geofence()
        lo, hi = np.asarray(area.low, float), np.asarray(area.high, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.isfinite([lo, hi]).all() or (lo >= hi).any():
            raise ConfigError("area", f"needs low < high on every axis, got {list(area.low)} to {list(area.high)}")
        if lo[2] <= 0:
            raise ConfigError("area", f"its floor must be above the ground (z > 0), got {lo[2]}")
        if not (math.isfinite(min_separation) and min_separation >= 0):
            raise ConfigError("min_separation", f"must be ≥ 0 m, got {min_separation}")
        super().__init__(area, min_separation, max_uavs)
        if not (math.isfinite(speed) and 0.05 <= speed <= 20):
            raise ConfigError("speed", f"must be 0.05..20 × real time, got {speed}")
        from rotorswarm.formation.case import case_airframe

        case_airframe(airframe)  # an unknown airframe is refused now, not when the operator presses Start
        self.speed, self.airframe, self.realistic = speed, airframe, realistic
        self.frame_hz, self.duration, self.seed = frame_hz, duration, seed
        self.until = duration
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._pending: tuple[Shape, float | None] | None = None
        self.glide: Glide | None = None
        self.sim: Any = None
        self.error: str | None = None

    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @serialised(START_WAIT)
    def start(self, spec: dict, n: int, altitude: float | None) -> None:
        from rotorswarm.formation.case import FormationCase, grid_start
        from rotorswarm.formation.stack import formation_limits
        from rotorswarm.sim.clock import WallClock
        from rotorswarm.sim.formation import build_formation

        if not isinstance(n, int) or isinstance(n, bool) or not 2 <= n <= self.max_uavs:
            raise ConfigError("n", f"must be 2..{self.max_uavs} UAVs, got {n!r}")
        shape, alt = self.check(spec, altitude, n)
        self.stop()  # under the control lock: no other request starts or stops a flight meanwhile
        if self.running():
            raise ConfigError("flight", "the previous simulation did not stop within 5 s; try again")
        self.snapshot = None  # the new flight's figures only (a request in flight sees n of this one)
        c = spec_center(spec, alt)
        moving, glide = gliding(spec, shape, c)
        start = grid_start(n, float(c[2]), spacing=max(1.0, self.min_separation + 0.3), seed=self.seed)
        start[:, :2] += c[:2]  # the vehicles wait on a grid under the shape's centre
        case = FormationCase(
            "ui",
            moving,
            start,
            duration=self.duration,
            altitude=alt,
            airframe=self.airframe,
            realistic=self.realistic,
            seed=self.seed,
            extra={"min_separation": self.min_separation, "limits": formation_limits(self.area.low, self.area.high)},
        )
        sim = build_formation(case, clock=WallClock(self.speed), log_hz=1.0)
        sim.before_control.append(self._before_control)
        sim.after_control.append(self._after_control)
        self.sim = sim
        self.glide = glide
        self._accept(spec, moving, alt)
        self._stop.clear()
        self._pending = None
        self._next_frame = 0.0
        self.error = None
        self.message = f"flying {n} UAVs"
        self._thread = threading.Thread(target=self._run, name="simulation", daemon=True)
        self._thread.start()

    def _before_control(self, t: float) -> None:
        """At a control instant, before the wall clock and the controller: stop, or apply a new shape."""
        if self._stop.is_set():
            raise _Stopped
        pending, self._pending = self._pending, None
        if pending is not None:
            self.sim.controller.set_shape(*pending)

    def _after_control(self, t: float) -> None:
        """After the command is out: a snapshot at ``frame_hz`` of wall time."""
        if t >= self._next_frame:
            self._next_frame = t + self.speed / self.frame_hz
            self._snap(t, self.sim.plant.position, ["flying"] * self.sim.plant.n)

    def _run(self) -> None:
        try:
            self.sim.run(self.duration)
            self.message = "flight ended"
        except _Stopped:
            self.message = "stopped"
        except Exception as e:  # shown on the page rather than lost in a thread
            self.error = f"{type(e).__name__}: {e}"
            self.message = f"simulation failed: {self.error}"

    def _require_flight(self) -> None:
        if not self.running() or self.snapshot is None:
            raise ConfigError("flight", "nothing is flying: start a formation first")

    @serialised(CHANGE_WAIT)
    def set_shape(self, spec: dict, altitude: float | None) -> None:
        self._require_flight()
        n = len(self.snapshot.positions)  # type: ignore[union-attr]
        shape, alt = self.check(spec, altitude, n)
        moving, glide = gliding(spec, shape, spec_center(spec, alt))
        self.glide = glide
        self._accept(spec, moving, alt)
        self._pending = (moving, alt)
        self.message = f"new shape: {spec['type']}"

    @serialised(CHANGE_WAIT)
    def move(self, center: list[float] | None, scale: float | None) -> None:
        self._require_flight()
        with self.lock:
            spec, alt, glide = self.spec, self.altitude, self.glide
        assert spec is not None and glide is not None
        c_target, s_target = glide.targets()
        c_new = c_target.copy()
        if center is not None:
            c_new[: len(center)] = center
        s_new = s_target if scale is None else float(scale)
        n = len(self.snapshot.positions)  # type: ignore[union-attr]
        self.check(moved_spec(spec, c_new, s_new), alt, n)  # where the glide ends must be allowed
        glide.retarget(self.snapshot.t, c_new, s_new)  # type: ignore[union-attr]
        self.message = "gliding to centre " + ", ".join(f"{v:.2f}" for v in c_new[:2]) + f", size × {s_new:.2f}"

    @serialised(STOP_WAIT)
    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


# -- a running Zenoh swarm -------------------------------------------------------------------------------
class SwarmFormation(LiveFormation):
    """A swarm started by ``rotorswarm swarm up``: commands out, the world's sensor messages in."""

    kind = "swarm"

    def __init__(self, cfg: SwarmConfig, frame_hz: float = 30.0) -> None:
        from rotorswarm.swarm.messages import Kind, MessageError, decode, split_sensor
        from rotorswarm.swarm.operator import Operator
        from rotorswarm.swarm.transport import key

        super().__init__(cfg.geofence, cfg.min_separation, cfg.n)
        self.until = cfg.duration
        self.cfg = cfg
        self.frame_hz = frame_hz
        self.operator = Operator(cfg)
        self.seq = 0  # the last command's number (next_command_seq: above any earlier operator's)
        self.positions = np.full((cfg.n, 3), np.nan)
        self.heard = np.full(cfg.n, -np.inf)
        self.t = 0.0
        shape, _ = shape_from_spec(cfg.shape, altitude=cfg.altitude)
        self._accept(cfg.shape, shape, cfg.altitude if holds_altitude(shape) else None)
        self._last_move = 0.0
        self._base = cfg.shape  # what the operator last set; moves are relative to it

        def on_sensor(sample) -> None:
            try:
                msg = decode(sample.payload.to_bytes())
            except MessageError:
                return
            if msg.kind != Kind.SENSOR or not 0 <= msg.sender < cfg.n:
                return
            self.positions[msg.sender] = split_sensor(msg.body)[0]
            self.heard[msg.sender] = time.monotonic()
            self.t = max(self.t, msg.stamp)

        self._sub = self.operator.session.declare_subscriber(key(cfg.name, "sensor", "*"), on_sensor)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._frames, name="swarm-frames", daemon=True)
        self._thread.start()

    def _frames(self) -> None:
        while not self._stop.wait(1.0 / self.frame_hz):
            now = time.monotonic()
            live = np.isfinite(self.positions).all(axis=1) & (now - self.heard < 1.0)
            if not live.any():
                continue
            status = []
            for i in range(self.cfg.n):
                rep = self.operator.status.get(f"agent/{i}", {})
                status.append(rep.get("mode", "unknown") if live[i] else "silent")
            self._snap(self.t, self.positions[live].copy(), [s for s, ok in zip(status, live) if ok])

    def running(self) -> bool:
        return self.snapshot is not None and time.monotonic() - float(np.max(self.heard)) < 1.0

    def _send(self, spec: dict, altitude: float | None) -> None:
        shape, alt = self.check(spec, altitude, self.cfg.n)
        self.seq = next_command_seq(self.seq)
        self.operator.send(shape_command(self.seq, spec, alt))
        self._accept(spec, shape, alt)

    @serialised(START_WAIT)
    def start(self, spec: dict, n: int, altitude: float | None) -> None:
        if n != self.cfg.n:
            raise ConfigError("n", f"the running swarm has {self.cfg.n} UAVs, not {n}")
        self._send(spec, altitude)
        self._base = spec
        self.message = f"sent the shape to {self.cfg.n} agents"

    @serialised(CHANGE_WAIT)
    def set_shape(self, spec: dict, altitude: float | None) -> None:
        self._send(spec, altitude)
        self._base = spec
        self.message = f"new shape sent: {spec['type']}"

    @serialised(CHANGE_WAIT)
    def move(self, center: list[float] | None, scale: float | None) -> None:
        # The swarm's command schema has no gliding target, so the shape is sent where the operator holds
        # it, at most 5 times a second (each command is a small step of the shape).
        now = time.monotonic()
        if now - self._last_move < 0.2:
            return
        self._last_move = now
        with self.lock:
            spec, alt = self._base, self.altitude
        c = spec_center(spec, alt)
        if center is not None:
            c[: len(center)] = center
        self._send(moved_spec(spec, c, 1.0 if scale is None else float(scale)), alt)

    @serialised(STOP_WAIT)
    def stop(self) -> None:
        self.seq = next_command_seq(self.seq)
        self.operator.send(json.dumps({"v": 1, "seq": self.seq, "type": "land"}), check=False)
        self.message = "landing"

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.operator.close()
