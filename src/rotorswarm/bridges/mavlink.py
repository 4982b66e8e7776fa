"""MAVLink at the edge: simulated vehicles as MAVLink systems, and an offboard link that flies one.

:class:`MavlinkVehicles` puts N simulated vehicles (one :class:`~rotorswarm.sim.runner.Simulation`,
rotorswarm's plant, sensing and GeoTrack) behind MAVLink on loopback UDP, one system per vehicle
(system ids ``first_sysid …``; MAVSDK ignores id 0), each sending to every ground-station address of
its :class:`MavlinkConfig` and answering on the same socket. It behaves like a PX4 vehicle as far as a
ground station sees it (``MAV_AUTOPILOT_PX4`` heartbeats and PX4 custom modes):

* telemetry: HEARTBEAT (1 Hz), ATTITUDE_QUATERNION, ATTITUDE and LOCAL_POSITION_NED (``telemetry_hz``),
  GLOBAL_POSITION_INT (10 Hz), SYS_STATUS, BATTERY_STATUS and EXTENDED_SYS_STATE (2 Hz), STATUSTEXT on
  every event; all NED/FRD through :mod:`rotorswarm.bridges.frames`;
* COMMAND_LONG → COMMAND_ACK: arm/disarm (400), take-off (22), land (21), set mode (176: PX4 HOLD, LAND,
  POSITION, OFFBOARD; also the SET_MODE message), request message / autopilot capabilities (512, 520),
  set message interval (511, acknowledged, rates fixed); any other command is answered UNSUPPORTED;
* SET_ATTITUDE_TARGET in OFFBOARD: attitude quaternion (NED/FRD) and normalised thrust (fraction of the
  vehicle's maximum, :class:`~rotorswarm.bridges.frames.ThrustScale`), flown by the vehicle's attitude
  law, GeoTrack's (2.22)–(2.25) (:func:`~rotorswarm.control.laws.geotrack_torque`) with the gains of the
  GeoTrack that flies the other modes (scaled by the motors' lag like every default gain);
* offboard loss (PX4's ``COM_OF_LOSS_T``): no setpoint for ``offboard_timeout_s`` in OFFBOARD → HOLD
  where it is, and if none comes back within ``hold_before_land_s`` → LAND; each step is a STATUSTEXT
  and an entry of :attr:`MavlinkVehicles.events`. Setpoints further apart than two periods of 50 Hz are
  counted late;
* malformed frames (bad CRC, garbage) and unknown message ids are dropped and counted
  (:attr:`MavlinkVehicles.counters`), as are known messages the vehicle does not handle.

The ground is the plane z = 0: a disarmed vehicle rests on it, a landing vehicle that touches it
disarms (PX4's land detector). :class:`OffboardLink` is the other side: rotorswarm's position law on the
vehicle's own telemetry, streaming SET_ATTITUDE_TARGET at ``rate_hz`` ≥ 50 Hz.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np

# pymavlink's connections speak MAVLink 1 unless MAVLINK20 is set when a dialect is loaded; MAVSDK and the
# messages used here (COMMAND_ACK's target fields, ATTITUDE_QUATERNION's offset) need MAVLink 2.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from rotorswarm.bridges.frames import (
    ThrustScale,
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    quaternion_ned_frd,
    rotation_from_ned_frd,
    rotation_from_quaternion,
    rotation_to_ned_frd,
)
from rotorswarm.control.base import Reference, StateEstimate, VehicleModel
from rotorswarm.control.geotrack import GeoTrack
from rotorswarm.control.laws import geotrack_torque
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import rotation_to_euler
from rotorswarm.sim.assembly import FlightSpec, assemble
from rotorswarm.sim.clock import WallClock
from rotorswarm.trajectory import Trajectory
from rotorswarm.vehicle.airframe import Airframe

# PX4 custom modes: main mode in bits 16-23, sub mode (AUTO) in bits 24-31.
PX4_MODES = {
    "POSITION": 3 << 16,
    "OFFBOARD": 6 << 16,
    "TAKEOFF": (4 << 16) | (2 << 24),
    "HOLD": (4 << 16) | (3 << 24),
    "LAND": (4 << 16) | (6 << 24),
}
"""Mode name → PX4 ``custom_mode`` as sent in HEARTBEAT and DO_SET_MODE."""
MODE_OF_CUSTOM = {v: k for k, v in PX4_MODES.items()}
ORIGIN_LAT_LON_ALT = (47.397742, 8.545594, 488.0)
FORCE_DISARM = 21196


@dataclass(frozen=True)
class MavlinkConfig:
    """Where the vehicles talk and how they behave.

    Parameters
    ----------
    gcs : tuple of str
        ``host:port`` addresses every vehicle sends its telemetry to (and hears commands from).
    first_sysid : int
        System id of vehicle 0; vehicle i is ``first_sysid + i`` (1..255: MAVSDK ignores 0).
    telemetry_hz : float
        Rate of attitude and local position (Hz).
    offboard_timeout_s : float
        No setpoint for this long in OFFBOARD → HOLD (PX4's ``COM_OF_LOSS_T``).
    hold_before_land_s : float
        Offboard still lost this long after the hold → LAND.
    land_speed_m_s : float
        Descent speed when landing (m/s).
    takeoff_altitude_m : float
        Take-off altitude when the command gives none (m).
    cells : int
        LiPo cells reported in BATTERY_STATUS.
    """

    gcs: tuple[str, ...] = ("127.0.0.1:14550",)
    first_sysid: int = 1
    telemetry_hz: float = 50.0
    offboard_timeout_s: float = 0.5
    hold_before_land_s: float = 2.0
    land_speed_m_s: float = 0.7
    takeoff_altitude_m: float = 1.0
    cells: int = 4

    def __post_init__(self) -> None:
        if not self.gcs:
            raise ConfigError("mavlink.gcs", "needs at least one host:port")
        for a in self.gcs:
            host, _, port = a.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ConfigError("mavlink.gcs", f"expected host:port, got {a!r}")
        if not 1 <= self.first_sysid <= 255:
            raise ConfigError("mavlink.first_sysid", f"must lie in 1..255 (MAVSDK ignores 0), got {self.first_sysid}")
        for name in (
            "telemetry_hz",
            "offboard_timeout_s",
            "hold_before_land_s",
            "land_speed_m_s",
            "takeoff_altitude_m",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"mavlink.{name}", f"must be a finite number > 0, got {v!r}")


@dataclass
class _Vehicle:
    sysid: int
    links: list
    armed: bool = False
    mode: str = "HOLD"
    target: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    setpoint: tuple[np.ndarray, float, np.ndarray] | None = None  # R_d (ENU/FLU), thrust (N), rates (FLU)
    last_setpoint: float = -math.inf
    lost_at: float | None = None
    landed: bool = True
    vision: dict | None = None  # the last VISION_POSITION_ESTIMATE: t, usec, ned (m), rpy (rad, FRD in NED)


class _Targets:
    """The reference of every vehicle: its target position, held (a Trajectory)."""

    def __init__(self, vehicles: list[_Vehicle]) -> None:
        self.vehicles = vehicles

    def __call__(self, t: float) -> Reference:
        p = np.stack([v.target for v in self.vehicles])
        ref = Reference.hold(p)
        ref.yaw[:] = [v.yaw for v in self.vehicles]
        return ref


class MavlinkVehicles:
    """N simulated vehicles behind MAVLink, in real time (see the module's description).

    Parameters
    ----------
    airframe : Airframe
        Every vehicle's airframe.
    starts : ndarray, shape (N, 3)
        Where they stand on the ground (z is set to 0).
    config : MavlinkConfig
        Addresses and behaviour.
    seed : int
        Seeds the flight's random draws.

    Attributes
    ----------
    events : list of tuple
        ``(time s, sysid, text)`` of every STATUSTEXT sent (mode changes, failsafes).
    counters : dict of str to int
        ``malformed`` and ``unknown`` frames dropped, ``ignored`` known messages not handled,
        ``setpoints`` received, ``late_setpoints``, ``commands`` answered, ``unsupported`` commands.
    """

    def __init__(
        self, airframe: Airframe, starts: np.ndarray, config: MavlinkConfig | None = None, seed: int = 0
    ) -> None:
        self.config = config or MavlinkConfig()
        starts = np.atleast_2d(np.asarray(starts, float)).copy()
        if starts.shape[1] != 3 or not np.isfinite(starts).all():
            raise ConfigError("starts", f"must be finite (N, 3) positions, got shape {starts.shape}")
        if self.config.first_sysid + len(starts) - 1 > 255:
            raise ConfigError("starts", f"{len(starts)} vehicles from system id {self.config.first_sysid} exceed 255")
        starts[:, 2] = 0.0
        self.airframe = airframe
        self.vehicles: list[_Vehicle] = []
        for i, s in enumerate(starts):
            sysid = self.config.first_sysid + i
            links = [
                mavutil.mavlink_connection(f"udpout:{a}", source_system=sysid, source_component=1, dialect="common")
                for a in self.config.gcs
            ]
            for a, link in zip(self.config.gcs, links):
                if a.startswith(("127.", "localhost:")):
                    link.port.bind(("127.0.0.1", 0))  # loopback only: never reachable from outside
            self.vehicles.append(_Vehicle(sysid, links, target=s.copy()))
        spec = FlightSpec(airframe, "geotrack", _Targets(self.vehicles), starts, seed=seed, clock=WallClock())
        self.sim = assemble(spec)
        self.sim.command_source = self._command
        p = self.sim.plant
        p.state[:, 18:] = 0.0  # rotors stopped on the ground
        self.sim.rotor_cmd = np.zeros_like(self.sim.rotor_cmd)
        self.model: VehicleModel = self.sim.controller.model
        self.scale = ThrustScale.of(airframe)
        # The offboard attitude law is GeoTrack's own (control/laws.py), with the gains of the GeoTrack that
        # flies the vehicles' other modes: scaled by mass, inertia and the motors' lag, as everywhere else.
        self.kR, self.kW = self.sim.controller.gains["kR"], self.sim.controller.gains["kW"]
        self.events: list[tuple[float, int, str]] = []
        self.counters = dict.fromkeys(
            ("malformed", "unknown", "ignored", "setpoints", "late_setpoints", "commands", "unsupported"), 0
        )
        self._next = {"hb": 0.0, "att": 0.0, "gpos": 0.0, "slow": 0.0}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.t = 0.0
        self.takeoff_altitude = self.config.takeoff_altitude_m
        self._snapshot = p.state.copy()

    # -- the loop ---------------------------------------------------------------------------
    def start(self) -> None:
        """Run the vehicles in real time in a background thread until :meth:`stop`."""
        self._send_all(0.0)  # open every socket before anyone replies
        self._thread = threading.Thread(target=self._run, name="mavlink-vehicles", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        sim = self.sim
        sim.reset()
        while not self._stop.is_set():
            t = sim.step()
            with self._lock:
                self.t = t
                self._ground()
                self._receive(t)
                self._supervise(t)
                self._send_all(t)
                self._snapshot = self.sim.plant.state.copy()

    def stop(self) -> None:
        """Stop the loop and close every socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for v in self.vehicles:
            for link in v.links:
                link.close()

    def __enter__(self) -> MavlinkVehicles:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def positions(self) -> np.ndarray:
        """True positions (N, 3), ENU (m)."""
        with self._lock:
            return self._snapshot[:, 0:3].copy()

    @property
    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """True positions (N, 3, ENU, m) and attitudes (N, 3, 3, body FLU → world), one snapshot: what a
        motion-capture system would see."""
        with self._lock:
            snap = self._snapshot.copy()
        return snap[:, 0:3], snap[:, 6:15].reshape(-1, 3, 3)

    def state_of(self, i: int) -> dict:
        """Vehicle ``i``'s ``armed``, ``mode``, ``landed`` and ``position`` (ENU)."""
        with self._lock:
            v = self.vehicles[i]
            return {"armed": v.armed, "mode": v.mode, "landed": v.landed, "position": self._snapshot[i, 0:3].copy()}

    # -- control: GeoTrack on the targets, or the offboard attitude setpoint ------------------
    def _command(self, t: float, est: StateEstimate, ref: Reference) -> np.ndarray:
        ctrl = self.sim.controller
        cmd = ctrl.safe_update(t, est, ref)
        thrust, torque = cmd.thrust.copy(), cmd.torque.copy()
        off = [i for i, v in enumerate(self.vehicles) if v.mode == "OFFBOARD" and v.setpoint is not None]
        if off:  # GeoTrack's attitude law (2.22)–(2.25) on the setpoints (no Ω̇_d: the message carries none)
            Rd = np.array([self.vehicles[i].setpoint[0] for i in off])
            wd = np.array([self.vehicles[i].setpoint[2] for i in off])
            thrust[off] = [self.vehicles[i].setpoint[1] for i in off]
            kR = self.kR[off] if np.ndim(self.kR) == 2 else self.kR
            kW = self.kW[off] if np.ndim(self.kW) == 2 else self.kW
            torque[off], _, _ = geotrack_torque(
                self.model, est.attitude[off], est.angular_velocity[off], Rd, wd, np.zeros_like(wd), kR, kW
            )
        rotor = self.sim.allocator(thrust, torque)
        for i, v in enumerate(self.vehicles):
            if not v.armed:
                rotor[i] = 0.0
        return rotor

    def _ground(self) -> None:
        """The plane z = 0: nothing sinks through it; a disarmed vehicle rests on it."""
        s = self.sim.plant.state
        for i, v in enumerate(self.vehicles):
            if s[i, 2] < 0.0:
                s[i, 2] = 0.0
                s[i, 5] = max(s[i, 5], 0.0)
            if not v.armed and s[i, 2] <= 0.02:
                yaw = math.atan2(s[i, 9], s[i, 6])
                c, sn = math.cos(yaw), math.sin(yaw)
                s[i, 2] = 0.0
                s[i, 3:6] = 0.0
                s[i, 6:15] = [c, -sn, 0.0, sn, c, 0.0, 0.0, 0.0, 1.0]
                s[i, 15:18] = 0.0
                s[i, 18:] = 0.0

    # -- MAVLink in -----------------------------------------------------------------------------
    def _receive(self, t: float) -> None:
        for i, v in enumerate(self.vehicles):
            for link in v.links:
                for _ in range(64):
                    try:
                        msg = link.recv_msg()
                    except (OSError, mav.MAVError):
                        self.counters["malformed"] += 1
                        continue
                    if msg is None:
                        break
                    self._handle(t, i, v, link, msg)

    def _handle(self, t: float, i: int, v: _Vehicle, link, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.counters["malformed"] += 1
            return
        if kind.startswith("UNKNOWN"):
            self.counters["unknown"] += 1
            return
        target = getattr(msg, "target_system", 0)
        if target not in (0, v.sysid):
            return  # for another vehicle
        if kind == "COMMAND_LONG":
            self._command_long(t, i, v, link, msg)
        elif kind == "SET_ATTITUDE_TARGET":
            self._attitude_target(t, v, msg)
        elif kind == "SET_MODE":
            self._set_mode(t, i, v, int(msg.custom_mode))
        elif kind in ("PARAM_SET", "PARAM_REQUEST_READ"):
            self._param(v, link, msg)
        elif kind == "HEARTBEAT":
            pass
        elif kind == "VISION_POSITION_ESTIMATE" and msg.get_srcSystem() == v.sysid:
            # External vision (PX4's EKF2_EV_CTRL): from the vehicle's own companion (its system id; the message
            # names no target). Kept, not fused: the simulated estimator has the true state.
            pose = np.array([msg.x, msg.y, msg.z, msg.roll, msg.pitch, msg.yaw], float)
            if not np.isfinite(pose).all() or np.abs(pose[3:]).max() > 2 * math.pi:
                self.counters["malformed"] += 1
                return
            self.counters["vision"] = self.counters.get("vision", 0) + 1
            v.vision = {"t": t, "usec": int(msg.usec), "ned": pose[:3], "rpy": pose[3:]}
        else:
            self.counters["ignored"] += 1

    def _attitude_target(self, t: float, v: _Vehicle, msg) -> None:
        q = np.asarray(msg.q, float)
        if not np.isfinite(q).all() or np.linalg.norm(q) < 0.5 or not math.isfinite(msg.thrust):
            self.counters["malformed"] += 1
            return
        Rd = rotation_from_ned_frd(rotation_from_quaternion(q))
        rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate], float)
        if msg.type_mask & 0b111 or not np.isfinite(rates).all():
            rates = np.zeros(3)
        self.counters["setpoints"] += 1
        if t - v.last_setpoint > 2.0 / 50.0 and v.last_setpoint > -math.inf:
            self.counters["late_setpoints"] += 1
        v.last_setpoint = t
        v.setpoint = (Rd, float(self.scale.thrust(msg.thrust)), frd_to_flu(rates))

    def _param(self, v: _Vehicle, link, msg) -> None:
        """The one parameter a ground station sets here: PX4's take-off altitude ``MIS_TAKEOFF_ALT``."""
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
        if name != "MIS_TAKEOFF_ALT":
            self.counters["ignored"] += 1
            return
        if msg.get_type() == "PARAM_SET":
            if not (math.isfinite(msg.param_value) and 0.2 <= msg.param_value <= 100.0):
                self._text(self.t, v, f"MIS_TAKEOFF_ALT {msg.param_value} refused", mav.MAV_SEVERITY_WARNING)
            else:
                self.takeoff_altitude = float(msg.param_value)
        link.mav.param_value_send(b"MIS_TAKEOFF_ALT", self.takeoff_altitude, mav.MAV_PARAM_TYPE_REAL32, 1, 0)

    def _command_long(self, t: float, i: int, v: _Vehicle, link, msg) -> None:
        c = int(msg.command)
        self.counters["commands"] += 1
        res = mav.MAV_RESULT_ACCEPTED
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if msg.param1 >= 0.5:
                if not v.armed:
                    v.armed, v.landed = True, False
                    v.target = self.sim.plant.position[i].copy()
                    self._mode(t, v, "HOLD" if v.mode != "OFFBOARD" else "OFFBOARD", "armed")
            elif v.landed or self.sim.plant.position[i, 2] < 0.05 or int(msg.param2) == FORCE_DISARM:
                self._disarm(t, v)
            else:
                res = mav.MAV_RESULT_DENIED
                self._text(t, v, "disarm refused: in the air (land first)", mav.MAV_SEVERITY_WARNING)
        elif c == mav.MAV_CMD_NAV_TAKEOFF:
            if not v.armed:
                res = mav.MAV_RESULT_DENIED
            else:
                alt = self.takeoff_altitude
                v.target = self.sim.plant.position[i].copy()
                v.target[2] = alt
                self._mode(t, v, "TAKEOFF", f"taking off to {alt:.1f} m")
        elif c == mav.MAV_CMD_NAV_LAND:
            self._mode(t, v, "LAND", "landing")
        elif c == mav.MAV_CMD_DO_SET_MODE:
            res = self._set_mode(t, i, v, int(msg.param2) << 16 | int(msg.param3) << 24)
        elif c == mav.MAV_CMD_REQUEST_MESSAGE or c == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            wanted = int(msg.param1) if c == mav.MAV_CMD_REQUEST_MESSAGE else mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            if wanted == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._autopilot_version(link)
            elif wanted != mav.MAVLINK_MSG_ID_HEARTBEAT:
                res = mav.MAV_RESULT_UNSUPPORTED
        elif c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            pass  # rates are fixed; accepted so that clients go on
        else:
            res = mav.MAV_RESULT_UNSUPPORTED
        if res == mav.MAV_RESULT_UNSUPPORTED:
            self.counters["unsupported"] += 1
        link.mav.command_ack_send(c, res, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())

    def _set_mode(self, t: float, i: int, v: _Vehicle, custom: int) -> int:
        name = MODE_OF_CUSTOM.get(custom)
        if name is None:
            return mav.MAV_RESULT_UNSUPPORTED
        if name == "OFFBOARD" and self.t - v.last_setpoint > self.config.offboard_timeout_s:
            self._text(t, v, "offboard refused: no setpoints", mav.MAV_SEVERITY_WARNING)
            return mav.MAV_RESULT_TEMPORARILY_REJECTED
        if name in ("HOLD", "POSITION"):
            v.target = self.sim.plant.position[i].copy()
        if name == "TAKEOFF":
            v.target = self.sim.plant.position[i].copy()
            v.target[2] = self.takeoff_altitude
        v.lost_at = None
        self._mode(t, v, name, "mode change")
        return mav.MAV_RESULT_ACCEPTED

    def _mode(self, t: float, v: _Vehicle, name: str, why: str) -> None:
        if name != v.mode or why == "armed":
            v.mode = name
            self._text(t, v, f"{why}: {name}")

    def _disarm(self, t: float, v: _Vehicle) -> None:
        if v.armed:
            v.armed, v.landed, v.setpoint = False, True, None
            v.mode = "HOLD"
            self._text(t, v, "disarmed")

    # -- failsafes, take-off and landing ---------------------------------------------------------
    def _supervise(self, t: float) -> None:
        dt = self.sim.control_period
        p = self.sim.plant
        cfg = self.config
        for i, v in enumerate(self.vehicles):
            if not v.armed:
                continue
            if v.mode == "OFFBOARD" and t - v.last_setpoint > cfg.offboard_timeout_s:
                v.lost_at = t
                v.target = p.position[i].copy()
                self._mode(t, v, "HOLD", f"offboard lost ({t - v.last_setpoint:.2f} s without a setpoint)")
                self._text(t, v, "failsafe: hold, then land", mav.MAV_SEVERITY_CRITICAL)
            elif v.mode == "HOLD" and v.lost_at is not None and t - v.lost_at > cfg.hold_before_land_s:
                v.lost_at = None
                self._mode(t, v, "LAND", "offboard still lost: failsafe")
            elif v.mode == "TAKEOFF" and abs(p.position[i, 2] - v.target[2]) < 0.1:
                self._mode(t, v, "HOLD", "take-off done")
            if v.mode == "LAND":
                v.target = np.array([v.target[0], v.target[1], max(v.target[2] - cfg.land_speed_m_s * dt, -0.3)])
                if p.position[i, 2] <= 0.03 and abs(p.velocity[i, 2]) < 0.3:
                    self._text(t, v, "landed")
                    self._disarm(t, v)

    # -- MAVLink out ------------------------------------------------------------------------------
    def _text(self, t: float, v: _Vehicle, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        self.events.append((t, v.sysid, text))
        for link in v.links:
            link.mav.statustext_send(severity, text[:50].encode())

    def _autopilot_version(self, link) -> None:
        caps = mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
        link.mav.autopilot_version_send(caps, 0, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, link.mav.srcSystem)

    def _send_all(self, t: float) -> None:
        due = _due(self._next, t, self.config.telemetry_hz)
        if not any(due.values()):
            return
        p = self.sim.plant
        eff = self.sim.disturbances.battery.efficiency(t)
        for i, v in enumerate(self.vehicles):
            for link in v.links:
                _send_vehicle(link.mav, due, t, v.armed, v.mode, p, i, eff, self.config.cells)


def _due(nxt: dict[str, float], t: float, telemetry_hz: float) -> dict[str, bool]:
    """Which telemetry groups are due at ``t`` (and schedule their next time)."""
    periods = {"hb": 1.0, "att": 1.0 / telemetry_hz, "gpos": 0.1, "slow": 0.5}
    due = {k: t + 1e-9 >= nxt[k] for k in nxt}
    for k, d in due.items():
        if d:
            nxt[k] = t + periods[k]
    return due


def _send_vehicle(m, due: dict[str, bool], t: float, armed: bool, mode: str, p, i: int, eff: float, cells: int) -> None:
    """One vehicle's due telemetry on one link (NED/FRD; battery from the world's motor efficiency)."""
    ms = int(t * 1000)
    R = p.attitude[i]
    w = flu_to_frd(p.angular_velocity[i])
    pos, vel = enu_to_ned(p.position[i]), enu_to_ned(p.velocity[i])
    if due["hb"]:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        status = mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY
        m.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, PX4_MODES[mode], status)
    if due["att"]:
        m.attitude_quaternion_send(ms, *quaternion_ned_frd(R), *w, [0.0, 0.0, 0.0, 0.0])
        m.attitude_send(ms, *rotation_to_euler(rotation_to_ned_frd(R)), *w)
        m.local_position_ned_send(ms, *pos, *vel)
    if due["gpos"]:
        lat0, lon0, alt0 = ORIGIN_LAT_LON_ALT
        lat = lat0 + math.degrees(pos[0] / 6378137.0)
        lon = lon0 + math.degrees(pos[1] / (6378137.0 * math.cos(math.radians(lat0))))
        hdg = int(math.degrees(rpy_heading(R)) % 360 * 100)
        alt_mm, rel_mm = int((alt0 - pos[2]) * 1000), int(-pos[2] * 1000)
        m.global_position_int_send(
            ms, int(lat * 1e7), int(lon * 1e7), alt_mm, rel_mm, *(int(x * 100) for x in vel), hdg
        )
    if due["slow"]:
        # Reported from the motor efficiency (the sagging battery of 2.3): a stand-in, not a battery model.
        remaining = int(np.clip(100 * (eff - 0.3) / 0.7, 0, 100))
        cell_mv = int(3500 + 7 * remaining)
        volts = [cell_mv] * cells + [65535] * (10 - cells)
        m.battery_status_send(0, 0, 3, 2500, volts, -1, -1, -1, remaining)
        m.sys_status_send(0, 0, 0, 100, cell_mv * cells, -1, remaining, 0, 0, 0, 0, 0, 0)
        if not armed:
            landed = mav.MAV_LANDED_STATE_ON_GROUND
        elif mode == "LAND":
            landed = mav.MAV_LANDED_STATE_LANDING
        else:
            landed = mav.MAV_LANDED_STATE_IN_AIR
        m.extended_sys_state_send(mav.MAV_VTOL_STATE_UNDEFINED, landed)


class MavlinkTelemetry:
    """Telemetry of every vehicle of any :class:`~rotorswarm.sim.runner.Simulation` (e.g. the swarm's world).

    Attached to the simulation's ``after_control`` hooks: each vehicle is a MAVLink system
    (``first_sysid + i``) that ground stations can watch. Commands are answered DENIED with a STATUSTEXT
    (the swarm's agents fly these vehicles); malformed and unknown frames are counted.

    Parameters
    ----------
    sim : Simulation
        The simulation whose vehicles are shown.
    config : MavlinkConfig
        Addresses and rates.
    landed : callable, optional
        ``() -> bool array (N,)``: which vehicles are on the ground (shown disarmed); default none.
    """

    def __init__(self, sim, config: MavlinkConfig, landed=None) -> None:
        self.sim, self.config, self.landed = sim, config, landed
        n = sim.plant.n
        if config.first_sysid + n - 1 > 255:
            raise ConfigError("mavlink.first_sysid", f"{n} vehicles from system id {config.first_sysid} exceed 255")
        self.links = []
        for i in range(n):
            row = []
            for a in config.gcs:
                link = mavutil.mavlink_connection(
                    f"udpout:{a}", source_system=config.first_sysid + i, source_component=1, dialect="common"
                )
                if a.startswith(("127.", "localhost:")):
                    link.port.bind(("127.0.0.1", 0))
                row.append(link)
            self.links.append(row)
        self.counters = dict.fromkeys(("malformed", "unknown", "ignored", "commands"), 0)
        self._next = {"hb": 0.0, "att": 0.0, "gpos": 0.0, "slow": 0.0}
        sim.after_control.append(self)

    @staticmethod
    def from_env(sim, landed=None, variable: str = "ROTORSWARM_MAVLINK") -> MavlinkTelemetry | None:
        """Telemetry to the ``host:port[,host:port…]`` in ``$ROTORSWARM_MAVLINK``, or None if it is unset."""
        value = os.environ.get(variable, "").strip()
        if not value:
            return None
        return MavlinkTelemetry(sim, MavlinkConfig(gcs=tuple(a.strip() for a in value.split(","))), landed)

    def __call__(self, t: float) -> None:
        """The ``after_control`` hook: answer what came in, send what is due."""
        for row in self.links:
            for link in row:
                for _ in range(32):
                    try:
                        msg = link.recv_msg()
                    except (OSError, mav.MAVError):
                        self.counters["malformed"] += 1
                        continue
                    if msg is None:
                        break
                    kind = msg.get_type()
                    if kind == "BAD_DATA":
                        self.counters["malformed"] += 1
                    elif kind.startswith("UNKNOWN"):
                        self.counters["unknown"] += 1
                    elif kind == "COMMAND_LONG" and getattr(msg, "target_system", 0) in (0, link.mav.srcSystem):
                        self.counters["commands"] += 1
                        link.mav.command_ack_send(
                            msg.command, mav.MAV_RESULT_DENIED, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
                        )
                        link.mav.statustext_send(mav.MAV_SEVERITY_WARNING, b"commanded by the swarm's agents")
                    elif kind != "HEARTBEAT":
                        self.counters["ignored"] += 1
        due = _due(self._next, t, self.config.telemetry_hz)
        if not any(due.values()):
            return
        landed = np.zeros(self.sim.plant.n, bool) if self.landed is None else np.asarray(self.landed(), bool)
        eff = self.sim.disturbances.battery.efficiency(t)
        for i, row in enumerate(self.links):
            for link in row:
                _send_vehicle(link.mav, due, t, not landed[i], "POSITION", self.sim.plant, i, eff, self.config.cells)

    def close(self) -> None:
        """Detach from the simulation and close the sockets."""
        if self in self.sim.after_control:
            self.sim.after_control.remove(self)
        for row in self.links:
            for link in row:
                link.close()


def rpy_heading(R: np.ndarray) -> float:
    """Heading (rad, clockwise from north) of an ENU/FLU attitude."""
    Rn = rotation_to_ned_frd(R)
    return math.atan2(Rn[1, 0], Rn[0, 0])


class OffboardLink:
    """Fly a MAVLink vehicle offboard: rotorswarm's position law → SET_ATTITUDE_TARGET at ``rate_hz``.

    It listens on ``listen`` (``host:port``, where the vehicle sends its telemetry), estimates the
    vehicle's state from LOCAL_POSITION_NED and ATTITUDE_QUATERNION (converted to ENU/FLU), runs GeoTrack's
    desired force (2.16)–(2.19) against ``reference`` on the nominal ``model`` and sends the desired attitude
    (NED/FRD quaternion) and normalised thrust. :meth:`engage` streams setpoints, switches the vehicle to
    OFFBOARD and arms it (PX4's order); :meth:`stop` stops streaming (the vehicle's failsafe then applies).

    Parameters
    ----------
    listen : str
        ``host:port`` to listen on.
    target_system : int
        The vehicle's system id.
    airframe : Airframe
        The vehicle's airframe (nominal model, thrust scale).
    reference : Trajectory
        What to fly (ENU), ``reference(t)`` with ``t`` from :meth:`engage`.
    rate_hz : float
        Setpoint rate (Hz), at least 50.
    """

    def __init__(
        self, listen: str, target_system: int, airframe: Airframe, reference: Trajectory, rate_hz: float = 60.0
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz >= 50.0):
            raise ConfigError(
                "offboard.rate_hz",
                f"must be at least 50 Hz (PX4 and ArduPilot want >= 2 Hz, agile flight 50), got {rate_hz}",
            )
        if not 1 <= target_system <= 255:
            raise ConfigError("offboard.target_system", f"must lie in 1..255, got {target_system}")
        self.conn = mavutil.mavlink_connection(
            f"udpin:{listen}", source_system=250, source_component=191, dialect="common"
        )
        self.target = target_system
        self.model = VehicleModel.of(airframe)
        self.law = GeoTrack(self.model, 1, rate_hz)
        self.scale = ThrustScale.of(airframe)
        self.reference = reference
        self.rate_hz = rate_hz
        self.sent = 0
        self.acks: list[tuple[int, int]] = []
        self.texts: list[str] = []
        self._pos = self._vel = None
        self._R = None
        self._w = np.zeros(3)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        self.send_times: list[float] = []

    def _poll(self) -> None:
        while True:
            msg = self.conn.recv_msg()
            if msg is None:
                return
            if msg.get_srcSystem() != self.target:
                continue
            k = msg.get_type()
            if k == "LOCAL_POSITION_NED":
                self._pos = ned_to_enu([msg.x, msg.y, msg.z])
                self._vel = ned_to_enu([msg.vx, msg.vy, msg.vz])
            elif k == "ATTITUDE_QUATERNION":
                self._R = rotation_from_ned_frd(rotation_from_quaternion([msg.q1, msg.q2, msg.q3, msg.q4]))
                self._w = frd_to_flu([msg.rollspeed, msg.pitchspeed, msg.yawspeed])
            elif k == "COMMAND_ACK":
                self.acks.append((int(msg.command), int(msg.result)))
            elif k == "STATUSTEXT":
                self.texts.append(msg.text)

    def wait_telemetry(self, timeout_s: float = 5.0) -> None:
        """Wait until the vehicle's position and attitude have been heard (raises TimeoutError)."""
        end = time.monotonic() + timeout_s
        while self._R is None or self._pos is None:
            if time.monotonic() > end:
                raise TimeoutError(f"no telemetry from system {self.target} within {timeout_s} s")
            self._poll()
            time.sleep(0.01)

    def setpoint(self, t: float) -> tuple[np.ndarray, float]:
        """The ``(q NED/FRD (w, x, y, z), normalised thrust)`` of the position law at time ``t``."""
        est = StateEstimate(self._pos[None], self._vel[None], self._R[None], self._w[None])
        ref = self.reference(t)
        Rd, _, _, thrust = self.law.attitude_reference(est, ref)
        return quaternion_ned_frd(Rd[0]), float(self.scale.normalized(float(thrust[0])))

    def _send(self) -> None:
        q, u = self.setpoint(time.monotonic() - self._t0)
        mask = 0b0000_0111  # body rates ignored: attitude + thrust
        self.conn.mav.set_attitude_target_send(
            int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF, self.target, 1, mask, list(q), 0.0, 0.0, 0.0, u
        )
        self.sent += 1
        self.send_times.append(time.monotonic())

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            self._poll()
            self._send()
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))

    def command(self, command: int, *params: float) -> None:
        """Send a COMMAND_LONG to the vehicle (up to seven parameters)."""
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(self.target, 1, command, 0, *p)

    def engage(self, timeout_s: float = 5.0) -> None:
        """Stream setpoints, switch to OFFBOARD and arm; raises TimeoutError if the vehicle does not accept."""
        self.wait_telemetry(timeout_s)
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="offboard", daemon=True)
        self._thread.start()
        time.sleep(0.3)  # PX4 wants setpoints before the switch
        self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
        self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        end = time.monotonic() + timeout_s
        need = {mav.MAV_CMD_DO_SET_MODE, mav.MAV_CMD_COMPONENT_ARM_DISARM}
        while need - {c for c, r in self.acks if r == mav.MAV_RESULT_ACCEPTED}:
            if time.monotonic() > end:
                raise TimeoutError(f"the vehicle did not accept offboard and arming (acks {self.acks})")
            time.sleep(0.02)

    def stop(self) -> None:
        """Stop streaming setpoints (the link is lost for the vehicle)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)

    def close(self) -> None:
        """Stop and close the socket."""
        self.stop()
        self.conn.close()
