"""The agent's link to a PX4 or ArduPilot autopilot in offboard: :class:`MavlinkLink` (kind ``mavlink``).

The agent flies in attitude mode: each control step's attitude setpoint goes out as SET_ATTITUDE_TARGET
(NED/FRD quaternion, FRD body rates, normalised thrust), PX4's OFFBOARD or ArduPilot's GUIDED mode flies it
with the autopilot's own rate loop. Messages are pymavlink's own (MAVLink 2, the ``common`` dialect).

* :meth:`MavlinkLink.open` opens a pymavlink connection (``udpin:HOST:PORT``, ``udpout:HOST:PORT``,
  ``tcp:HOST:PORT``, ``/dev/…:BAUD``) and waits for an autopilot's HEARTBEAT (the first one heard, or the
  given ``target_system``'s). Its ``autopilot`` field decides the mode numbers: PX4 custom modes
  (:data:`PX4_CUSTOM_MODES`, main mode in bits 16–23, sub mode in 24–31) or ArduPilot copter modes
  (:data:`ARDUPILOT_COPTER_MODES`: GUIDED 4, LOITER 5, LAND 9), both taken from pymavlink's own tables.
  The link then speaks as the vehicle's companion: the autopilot's system id (MAVLink's convention for
  components of one vehicle), component MAV_COMP_ID_ONBOARD_COMPUTER (191), its own HEARTBEAT
  (MAV_TYPE_ONBOARD_CONTROLLER) at 2 Hz, answers to TIMESYNC requests, and it asks for the telemetry it
  reads (SET_MESSAGE_INTERVAL; ArduPilot: the GUID_OPTIONS parameter).
* A background reader thread decodes everything (``recv_msg``, never blocking) into the newest
  :class:`~rotorswarm.bridges.link.Telemetry`: ATTITUDE_QUATERNION (attitude, rates), HIGHRES_IMU or
  SCALED_IMU (specific force), BATTERY_STATUS or SYS_STATUS (voltage), SERVO_OUTPUT_RAW (motors),
  HEARTBEAT (armed, mode name, failsafe). A writer thread sends what the control thread queues, so
  :meth:`~MavlinkLink.send` never waits on a socket or a serial port.
* :meth:`~MavlinkLink.arm` starts a small state machine that :meth:`~MavlinkLink.send` (or
  :meth:`~MavlinkLink.poll`) advances: stream setpoints for ``stream_before_switch_s``, switch to
  OFFBOARD / GUIDED (MAV_CMD_DO_SET_MODE), then arm (MAV_CMD_COMPONENT_ARM_DISARM), each step confirmed by
  its COMMAND_ACK or the heartbeat and retried ``command_retries`` times (PX4's order, as
  :meth:`~rotorswarm.bridges.mavlink.OffboardLink.engage`; ArduPilot accepts it too).
* :meth:`~MavlinkLink.land` is MAV_CMD_NAV_LAND, :meth:`~MavlinkLink.disarm` MAV_CMD_COMPONENT_ARM_DISARM
  0 with PX4's and ArduPilot's force code 21196 (the kill command, also in the air).
* :meth:`~MavlinkLink.forward_pose` sends a motion-capture pose as VISION_POSITION_ESTIMATE (NED position,
  roll/pitch/yaw of the FRD attitude, µs stamp): PX4's external vision (EKF2_EV_CTRL), ArduPilot's VISO.

Thrust: SET_ATTITUDE_TARGET's thrust is the fraction ``u = T / T_max`` of the airframe's maximum
(:class:`~rotorswarm.bridges.frames.ThrustScale`), which is how
:class:`~rotorswarm.bridges.mavlink.MavlinkVehicles` reads it. PX4 maps ``u`` through its own thrust curve
(``THR_MDL_FAC``); ArduPilot reads it as a climb rate unless GUID_OPTIONS bit 3 (8,
"SetAttitudeTarget_ThrustAsThrust") is set, which :meth:`~MavlinkLink.check` reports.

Bench mode (``bench=True``): heartbeats, TIMESYNC answers, telemetry requests and vision poses go out
(none moves a motor); every setpoint, mode, arm, land and disarm command is appended to ``bench_log``
instead, the state machine stepping through as if each were accepted.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

# MAVLink 2 (pymavlink speaks MAVLink 1 unless MAVLINK20 is set when its dialect is loaded).
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from rotorswarm.bridges.frames import (
    ThrustScale,
    enu_to_ned,
    flu_to_frd,
    frd_to_flu,
    quaternion_ned_frd,
    rotation_from_ned_frd,
    rotation_from_quaternion,
    rotation_to_ned_frd,
)
from rotorswarm.bridges.link import LinkError, Telemetry, VehicleAddress, VehicleLink, finite_setpoint
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import rotation_to_euler

if TYPE_CHECKING:
    from rotorswarm.vehicle.airframe import Airframe


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


PX4_CUSTOM_MODES: dict[str, int] = {
    "MANUAL": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL),
    "ALTITUDE": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL),
    "POSITION": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL),
    "ACRO": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_ACRO),
    "OFFBOARD": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD),
    "STABILIZED": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED),
    "TAKEOFF": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF),
    "HOLD": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER),
    "MISSION": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION),
    "RTL": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL),
    "LAND": _px4(mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND),
}
"""PX4 mode name (as QGroundControl names it) → ``custom_mode`` of HEARTBEAT, from pymavlink's constants."""
PX4_MODE_NAMES = {v: k for k, v in PX4_CUSTOM_MODES.items()}
ARDUPILOT_COPTER_MODES: dict[str, int] = dict(mavutil.mode_mapping_byname(mav.MAV_TYPE_QUADROTOR) or {})
"""ArduCopter mode name → ``custom_mode`` (pymavlink's ``mode_mapping_acm``: GUIDED 4, LOITER 5, LAND 9)."""
OFFBOARD_MODES = {"px4": ("OFFBOARD",), "ardupilot": ("GUIDED", "GUIDED_NOGPS")}
"""Modes in which each autopilot flies SET_ATTITUDE_TARGET; the first is the one :meth:`MavlinkLink.arm` asks for."""

SETPOINT_TYPE_MASK = 0
"""SET_ATTITUDE_TARGET ``type_mask``: no ATTITUDE_TARGET_TYPEMASK_* bit set, so attitude, body rates and thrust
are all used (PX4 takes the attitude, its yaw rate as feed-forward and the thrust; ArduCopter attitude, rates
and thrust)."""
FORCE_DISARM = 21196
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that disarms in the air (PX4 and ArduPilot)."""
ARDUPILOT_THRUST_AS_THRUST = 8
"""ArduCopter GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust is thrust, not a climb rate."""

LATE_GAP_S = 2.0 / 50.0
"""A setpoint later than this after the previous one is counted late (two periods of 50 Hz)."""
HEARTBEAT_PERIOD_S = 0.5
HEARTBEAT_LOST_S = 1.5
CLOSE_FLUSH_S = 0.5  # the longest close() waits for the queued messages (a land just given) to go out
FAILSAFE_STATES = (mav.MAV_STATE_CRITICAL, mav.MAV_STATE_EMERGENCY)
_UNUSED_MV = 65535
_STREAMS_HZ = {  # what the link reads, asked for with MAV_CMD_SET_MESSAGE_INTERVAL
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mav.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mav.MAVLINK_MSG_ID_BATTERY_STATUS: 2.0,
    mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 2.0,
}


def mode_name(autopilot: int, mav_type: int, base_mode: int, custom_mode: int) -> str:
    """The flight mode a HEARTBEAT reports, as its autopilot names it.

    PX4: :data:`PX4_CUSTOM_MODES` names (HOLD, LAND, OFFBOARD, POSITION, …), other modes by pymavlink's
    ``interpret_px4_mode``; ArduPilot: pymavlink's table for the vehicle type (GUIDED, LOITER, LAND, …);
    anything else ``Mode(N)``.
    """
    if autopilot == mav.MAV_AUTOPILOT_PX4:
        return PX4_MODE_NAMES.get(custom_mode) or mavutil.interpret_px4_mode(base_mode, custom_mode)
    if autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
        if not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return f"Mode(0x{base_mode:02x})"
        table = mavutil.mode_mapping_bynumber(mav_type) or mavutil.mode_mapping_acm
        return table.get(custom_mode, f"Mode({custom_mode})")
    return f"Mode({custom_mode})"


def serial_device(connection: str) -> tuple[str, int]:
    """``/dev/…:BAUD`` → (device, baud) for pymavlink (which would take ``a:b`` for UDP); any other
    connection string is returned as it is, with pymavlink's default 115200.

    Raises
    ------
    ConfigError
        ``vehicle`` for a baud rate that is not an integer in 1200..4000000.
    """
    if not connection.startswith("/"):
        return connection, 115200
    device, _, baud = connection.partition(":")
    if not baud:
        return device, 115200
    if not (baud.isdigit() and 1200 <= int(baud) <= 4_000_000):
        raise ConfigError("vehicle", f"serial baud rate must be 1200..4000000, got {baud!r} in {connection!r}")
    return device, int(baud)


def _autopilot_kind(autopilot: int) -> str:
    if autopilot == mav.MAV_AUTOPILOT_PX4:
        return "px4"
    if autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    return "other"


def _is_autopilot(msg: Any) -> bool:
    """A HEARTBEAT from a flight controller (not a ground station, companion, camera, gimbal…)."""
    return msg.autopilot != mav.MAV_AUTOPILOT_INVALID and msg.type not in (
        mav.MAV_TYPE_GCS,
        mav.MAV_TYPE_ONBOARD_CONTROLLER,
        mav.MAV_TYPE_GIMBAL,
        mav.MAV_TYPE_CAMERA,
        mav.MAV_TYPE_ADSB,
    )


@dataclass
class MavlinkLink(VehicleLink):
    """A PX4 / ArduPilot autopilot flown offboard over MAVLink (see the module's description).

    Parameters
    ----------
    address : VehicleAddress or str
        ``mavlink:`` and a pymavlink connection string (a bare string is taken as that string).
    bench : bool
        Never arm or spin a motor; log every command (:attr:`~VehicleLink.bench_log`).
    airframe : Airframe, optional
        The vehicle's airframe: its :class:`~rotorswarm.bridges.frames.ThrustScale` normalises the thrust.
    scale : ThrustScale, optional
        The thrust scale itself (instead of ``airframe``); one of the two is required.
    target_system : int, optional
        The autopilot's system id; default the first autopilot whose HEARTBEAT is heard.
    heartbeat_timeout_s : float
        How long :meth:`open` waits for that HEARTBEAT.
    source_component : int
        The link's component id (MAV_COMP_ID_ONBOARD_COMPUTER).
    min_cell_v : float
        :meth:`check` reports a battery whose cells (BATTERY_STATUS) average less (V).
    min_battery_percent : float
        … or whose reported charge is below this (%).
    stream_before_switch_s : float
        :meth:`arm` streams setpoints this long before asking for the offboard mode (PX4 refuses it otherwise).
    command_timeout_s : float
        A mode or arm command not confirmed within this is sent again …
    command_retries : int
        … this many times in all, then :meth:`arm` has failed (:attr:`arm_error`, :meth:`check`).

    Attributes
    ----------
    autopilot : str
        ``px4``, ``ardupilot`` or ``other`` (from the HEARTBEAT's ``autopilot`` field).
    arm_state : str
        ``idle``, ``streaming``, ``mode`` (offboard asked), ``arming``, ``engaged``, ``landing`` or ``failed``.
    arm_error : str
        Why :meth:`arm` failed ("" otherwise).
    acks : list of tuple
        ``(command, result, monotonic time)`` of every COMMAND_ACK from the autopilot.
    texts : deque of tuple
        ``(severity, text)`` of the last 100 STATUSTEXT.
    """

    kind: ClassVar[str] = "mavlink"

    airframe: Airframe | None = None
    scale: ThrustScale | None = None
    target_system: int | None = None
    heartbeat_timeout_s: float = 3.0
    source_component: int = mav.MAV_COMP_ID_ONBOARD_COMPUTER
    min_cell_v: float = 3.5
    min_battery_percent: float = 15.0
    stream_before_switch_s: float = 0.3
    command_timeout_s: float = 1.0
    command_retries: int = 3

    autopilot: str = field(default="", init=False)
    arm_state: str = field(default="idle", init=False)
    arm_error: str = field(default="", init=False)

    def __post_init__(self) -> None:
        if isinstance(self.address, str):
            self.address = VehicleAddress("mavlink", self.address)
        if self.address.kind != self.kind or not self.address.address:
            raise ConfigError("vehicle", f"a MAVLink link needs mavlink:CONNECTION, got {self.address}")
        if self.scale is None:
            if self.airframe is None:
                raise ConfigError("vehicle", "a MAVLink link needs the airframe (or its ThrustScale) for the thrust")
            self.scale = ThrustScale.of(self.airframe)
        if self.target_system is not None and not 1 <= int(self.target_system) <= 255:
            raise ConfigError("mavlink.target_system", f"must lie in 1..255, got {self.target_system}")
        for name in ("heartbeat_timeout_s", "stream_before_switch_s", "command_timeout_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"mavlink.{name}", f"must be a finite number > 0, got {v!r}")
        self.acks: list[tuple[int, int, float]] = []
        self.texts: deque[tuple[int, str]] = deque(maxlen=100)
        self.target_component = 1
        self._conn: Any = None
        self._lock = threading.Lock()  # telemetry, acks, counters
        self._out: queue.Queue = queue.Queue(maxsize=64)
        self._stop = threading.Event()
        self._heard = threading.Event()
        self._threads: list[threading.Thread] = []
        self._t0 = time.monotonic()
        self._t = 0.0  # the agent's time of the last send / forward_pose (for bench entries)
        self._last_send: float | None = None
        self._hb: Any = None
        self._closed = False  # a TCP peer closed the connection
        self._hb_at = -math.inf
        self._tel: dict[str, Any] = {}
        self._received = 0.0
        self._battery: dict[str, Any] = {}
        self._estimator_flags: int | None = None
        self._guid_options: float | None = None
        self._seen_highres = False
        self.refused_because = ""  # why the last refused setpoint was refused
        self._step_at = 0.0
        self._tries = 0
        self._stream_from: float | None = None
        self._stream_count = 0

    # -- counters (three threads count) ------------------------------------------------------------
    def count(self, what: str, k: int = 1) -> None:
        """Add ``k`` to counter ``what`` (thread-safe)."""
        with self._lock:
            self.counters[what] = self.counters.get(what, 0) + k

    # -- connection --------------------------------------------------------------------------------
    @property
    def connection(self) -> str:
        """The pymavlink connection string."""
        return self.address.address

    def open(self) -> None:
        """Connect and wait for the autopilot's HEARTBEAT; LinkError naming the address if none comes.

        Raises
        ------
        LinkError
            The connection cannot be opened, or no autopilot HEARTBEAT within ``heartbeat_timeout_s``.
        """
        if self._conn is not None:
            return
        where = f"mavlink:{self.connection}"
        device, baud = serial_device(self.connection)
        try:
            self._conn = mavutil.mavlink_connection(
                device,
                baud=baud,
                source_system=int(self.target_system or 245),
                source_component=int(self.source_component),
                dialect="common",
                retries=0,
                autoreconnect=False,
            )
        except Exception as e:
            self._conn = None
            raise LinkError(f"{where}: cannot open the connection: {e}") from e
        if isinstance(self._conn, mavutil.mavtcp):  # pymavlink would print and retry on every read after EOF
            self._conn.handle_eof = self._conn.handle_disconnect = self._peer_closed
        self._stop.clear()
        self._heard.clear()
        self._hb, self._closed = None, False
        self._t0 = time.monotonic()
        self._threads = [
            threading.Thread(target=self._read_loop, name=f"mavlink-read {self.connection}", daemon=True),
            threading.Thread(target=self._write_loop, name=f"mavlink-write {self.connection}", daemon=True),
        ]
        for th in self._threads:
            th.start()
        if not self._heard.wait(self.heartbeat_timeout_s):
            who = f"system {self.target_system}" if self.target_system else "an autopilot"
            self.close()
            raise LinkError(f"{where}: no HEARTBEAT from {who} within {self.heartbeat_timeout_s:g} s")
        for msg_id, hz in _STREAMS_HZ.items():
            self._command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz, always=True)
        if self.autopilot == "ardupilot":
            self._queue(
                mav.MAVLink_param_request_read_message(self.target_system, self.target_component, b"GUID_OPTIONS", -1)
            )

    def close(self) -> None:
        """Send what is queued (a land command just given), stop the threads and close the connection (the
        autopilot's offboard-loss failsafe applies from then on)."""
        end = time.monotonic() + CLOSE_FLUSH_S
        while not self._out.empty() and self._conn is not None and time.monotonic() < end:
            time.sleep(0.005)
        self._stop.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads = []
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None

    def __enter__(self) -> MavlinkLink:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- out ---------------------------------------------------------------------------------------
    def _queue(self, msg: Any) -> None:
        try:
            self._out.put_nowait(msg)
        except queue.Full:
            self.count("dropped (send queue full)")

    def _emit(self, what: str, msg: Any) -> None:
        """A command or setpoint: queued for the writer, or in bench mode logged."""
        if self.bench:
            fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
            self.log_bench(self._t, what, **fields)
        else:
            self._queue(msg)

    def _command(self, command: int, *params: float, always: bool = False, confirmation: int = 0) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        msg = mav.MAVLink_command_long_message(self.target_system, self.target_component, command, confirmation, *p)
        if always or not self.bench:
            self.count("commands")
            self._queue(msg)
        else:
            self._emit(mav.enums["MAV_CMD"][command].name, msg)

    def _write_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self._out.get(timeout=0.1)
            except queue.Empty:
                continue
            conn = self._conn
            if conn is None:
                return
            try:
                conn.mav.send(msg)
            except Exception:
                self.count("write errors")

    # -- in ----------------------------------------------------------------------------------------
    def _peer_closed(self) -> None:
        if not self._closed:
            self._closed = True
            self.count("disconnected")

    def _read_loop(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            conn = self._conn
            if conn is None:
                return
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + HEARTBEAT_PERIOD_S
                self._queue(
                    mav.MAVLink_heartbeat_message(
                        mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
                    )
                )
            if self._closed:
                self._stop.wait(0.1)
                continue
            try:
                msg = conn.recv_msg()
            except (mav.MAVError, ValueError, IndexError):
                self.count("malformed")
                continue
            except Exception:
                self.count("read errors")
                self._stop.wait(0.05)
                continue
            if msg is None:
                conn.select(max(0.0, min(0.02, next_hb - now)))
                continue
            try:
                self._on_message(msg)
            except (ValueError, TypeError, AttributeError, ConfigError):
                self.count("malformed")

    def _on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.count("malformed")
            return
        if kind.startswith("UNKNOWN"):
            self.count("unknown")
            return
        now = time.monotonic()
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT" and self.target_system is None and _is_autopilot(msg):
            self.target_system = src
            self._conn.mav.srcSystem = src  # a vehicle's components share its system id
        if src != self.target_system:
            return
        if self._hb is not None and msg.get_srcComponent() != self.target_component and kind != "HEARTBEAT":
            return  # another component of the vehicle (a camera, a gimbal, a second companion)
        if kind == "TIMESYNC":
            if msg.tc1 == 0:  # a request: answer with our clock (ns), PX4 and ArduPilot then map our stamps
                self._queue(mav.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))
            return
        if kind == "HEARTBEAT":
            if not _is_autopilot(msg):
                return
            with self._lock:
                self._hb, self._hb_at, self._received = msg, now, now
                self.target_component = msg.get_srcComponent()
                self.autopilot = _autopilot_kind(msg.autopilot)
            self._heard.set()
            return
        with self._lock:
            if self._on_telemetry(kind, msg):
                self._received = now
                self.counters["telemetry"] = self.counters.get("telemetry", 0) + 1
        if kind == "COMMAND_ACK" and getattr(msg, "target_system", 0) in (0, self._conn.mav.srcSystem):
            with self._lock:
                self.acks.append((int(msg.command), int(msg.result), now))
                del self.acks[:-200]
        elif kind == "STATUSTEXT":
            self.texts.append((int(msg.severity), str(msg.text)))

    def _on_telemetry(self, kind: str, msg: Any) -> bool:
        """Fold one telemetry message into the newest report (under the lock); True if it was one."""
        tel = self._tel
        if kind == "ATTITUDE_QUATERNION":
            q = [msg.q1, msg.q2, msg.q3, msg.q4]
            w = [msg.rollspeed, msg.pitchspeed, msg.yawspeed]
            if not (np.isfinite(q).all() and np.isfinite(w).all()) or np.linalg.norm(q) < 0.5:
                self.counters["malformed"] = self.counters.get("malformed", 0) + 1
                return False
            tel["attitude"] = rotation_from_ned_frd(rotation_from_quaternion(q))
            tel["rates"] = frd_to_flu(w)
        elif kind == "HIGHRES_IMU" or (kind == "SCALED_IMU" and not self._seen_highres):
            a = np.array([msg.xacc, msg.yacc, msg.zacc], float)
            if kind == "HIGHRES_IMU":
                self._seen_highres = True
            else:
                a *= 9.80665e-3  # milli-g
            if np.isfinite(a).all():
                tel["acceleration"] = frd_to_flu(a)
        elif kind == "BATTERY_STATUS":
            if msg.id != 0:
                return False  # the first battery only
            cells = [v for v in msg.voltages if v != _UNUSED_MV]
            cells += [v for v in getattr(msg, "voltages_ext", None) or [] if v not in (0, _UNUSED_MV)]
            if cells:
                self._battery.update(volts=sum(cells) / 1000.0, cells=len(cells))
            self._battery["percent"] = int(msg.battery_remaining)
        elif kind == "SYS_STATUS":
            if "cells" not in self._battery:  # BATTERY_STATUS, when sent, says more
                if msg.voltage_battery not in (0, _UNUSED_MV):
                    self._battery["volts"] = msg.voltage_battery / 1000.0
                self._battery["percent"] = int(msg.battery_remaining)
        elif kind == "SERVO_OUTPUT_RAW":
            n = self.scale.n_rotors if self.scale is not None else 4
            pwm = np.array([getattr(msg, f"servo{i + 1}_raw") for i in range(min(n, 16))], float)
            tel["motors"] = np.clip((pwm - 1000.0) / 1000.0, 0.0, 1.0)
        elif kind == "ESTIMATOR_STATUS":
            self._estimator_flags = int(msg.flags)
        elif kind == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode(errors="replace")
            if name.rstrip("\x00") == "GUID_OPTIONS":
                self._guid_options = float(msg.param_value)
            return False
        else:
            return False
        return True

    # -- what the agent reads ------------------------------------------------------------------------
    def _offboard_modes(self) -> tuple[str, ...]:
        return OFFBOARD_MODES.get(self.autopilot, ())

    def _mode_locked(self) -> tuple[str, bool, int]:
        hb = self._hb
        if hb is None:
            return "", False, mav.MAV_STATE_UNINIT
        armed = bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        return mode_name(hb.autopilot, hb.type, hb.base_mode, hb.custom_mode), armed, int(hb.system_status)

    def _left_offboard(self, mode: str, armed: bool) -> bool:
        """Engaged by this link, still armed, and no longer in the offboard mode (the link did not ask)."""
        return not self.bench and self.arm_state == "engaged" and armed and mode not in self._offboard_modes()

    def telemetry(self) -> Telemetry | None:
        """The newest report (None before the first HEARTBEAT); ``failsafe`` is the autopilot's
        MAV_STATE_CRITICAL / EMERGENCY, or having left offboard by itself while armed."""
        with self._lock:
            if self._hb is None:
                return None
            mode, armed, status = self._mode_locked()
            tel = {k: v.copy() for k, v in self._tel.items()}
            volts = self._battery.get("volts")
            received = self._received
        return Telemetry(
            received=received,
            battery_v=volts,
            armed=armed,
            mode=mode,
            failsafe=status in FAILSAFE_STATES or self._left_offboard(mode, armed),
            **tel,
        )

    def check(self) -> list[str]:
        """What makes flying unsafe or impossible now (empty: ready).

        No connection or no autopilot HEARTBEAT for 1.5 s; an autopilot other than PX4 / ArduPilot; a low
        battery; the autopilot's own critical state; :meth:`arm` having failed; an engaged vehicle no longer in
        OFFBOARD / GUIDED (offboard lost) or no longer armed; a vehicle armed in another mode by someone else;
        the estimator without a horizontal position while poses are forwarded (ESTIMATOR_STATUS, if sent);
        ArduPilot reading the thrust as a climb rate (GUID_OPTIONS).
        """
        where = f"mavlink:{self.connection}"
        if self._conn is None:
            return [f"{where}: not connected"]
        now = time.monotonic()
        out: list[str] = []
        with self._lock:
            hb_age = now - self._hb_at
            mode, armed, status = self._mode_locked()
            battery = dict(self._battery)
            flags = self._estimator_flags
            guid = self._guid_options
            vision = self.counters.get("vision", 0)
        if self._closed:
            out.append(f"{where}: the autopilot closed the connection")
        if hb_age > HEARTBEAT_LOST_S:
            out.append(f"{where}: no HEARTBEAT from system {self.target_system} for {hb_age:.1f} s")
        if self.autopilot == "other":
            out.append(f"{where}: the autopilot is neither PX4 nor ArduPilot: its offboard mode is unknown")
        cells, volts, percent = battery.get("cells"), battery.get("volts"), battery.get("percent", -1)
        if cells and volts is not None and volts / cells < self.min_cell_v:
            out.append(f"battery low: {volts:.2f} V over {cells} cells ({volts / cells:.2f} V < {self.min_cell_v} V)")
        elif 0 <= percent < self.min_battery_percent:
            out.append(f"battery low: {percent} % left (< {self.min_battery_percent:g} %)")
        if status in FAILSAFE_STATES:
            out.append(f"the autopilot reports {mav.enums['MAV_STATE'][status].name}")
        if self.arm_state == "failed":
            out.append(f"arming failed: {self.arm_error}")
        if self.arm_state == "engaged" and not self.bench:
            if not armed:
                out.append(f"the autopilot disarmed (mode {mode})")
            elif self._left_offboard(mode, armed):
                out.append(f"left {self._offboard_modes()[0]}: now {mode} (offboard lost, or a failsafe)")
            if self._last_send is not None and now - self._last_send > 0.5:
                out.append(f"no setpoint sent for {now - self._last_send:.1f} s")
        elif armed and self.arm_state in ("idle", "failed") and mode not in self._offboard_modes():
            out.append(f"armed in {mode} by someone else")
        if flags is not None and vision > 0:
            if not flags & mav.ESTIMATOR_POS_HORIZ_REL:
                out.append(
                    "the estimator has no horizontal position although poses are forwarded "
                    "(is external vision fused? PX4 EKF2_EV_CTRL, ArduPilot VISO_TYPE / EK3_SRC1_POSXY)"
                )
            if flags & mav.ESTIMATOR_CONST_POS_MODE:
                out.append("the estimator is in constant-position mode")
        if self.autopilot == "ardupilot" and guid is not None and not int(guid) & ARDUPILOT_THRUST_AS_THRUST:
            out.append(f"GUID_OPTIONS = {int(guid)} lacks bit 3 (8): ArduPilot would read the thrust as a climb rate")
        return out

    # -- what the agent sends ------------------------------------------------------------------------
    def send(self, t: float, thrust: float, attitude: np.ndarray, rate: np.ndarray, current: np.ndarray) -> None:
        """Queue one SET_ATTITUDE_TARGET (never waits); refuse and count a setpoint that is not finite.

        ``current`` is not used: the autopilot closes the attitude loop on its own estimate.
        """
        self._t = float(t)
        if self._conn is None:
            self.count("refused setpoints")
            return
        why = finite_setpoint(thrust, attitude, rate)
        if why is not None:
            self.count("refused setpoints")
            self.refused_because = why
            return
        now = time.monotonic()
        if self._last_send is not None and now - self._last_send > LATE_GAP_S:
            self.count("late setpoints")
        self._last_send = now
        q = quaternion_ned_frd(np.asarray(attitude, float))
        w = flu_to_frd(np.asarray(rate, float))
        u = float(self.scale.normalized(float(thrust)))
        ms = int((now - self._t0) * 1000) & 0xFFFFFFFF
        msg = mav.MAVLink_set_attitude_target_message(
            ms, self.target_system, self.target_component, SETPOINT_TYPE_MASK, [float(x) for x in q], *map(float, w), u
        )
        self._emit("SET_ATTITUDE_TARGET", msg)
        self.count("setpoints")
        if self._stream_from is not None:
            self._stream_count += 1
        self.poll()

    def forward_pose(self, t: float, position: np.ndarray, attitude: np.ndarray) -> None:
        """Send a motion-capture pose as VISION_POSITION_ESTIMATE (NED, FRD roll/pitch/yaw, µs of the
        link's monotonic clock, which TIMESYNC answers use); a non-finite pose is refused and counted."""
        self._t = float(t)
        p = np.asarray(position, float)
        R = np.asarray(attitude, float)
        if (
            self._conn is None
            or p.shape != (3,)
            or not np.isfinite(p).all()
            or finite_setpoint(0.0, R, np.zeros(3)) is not None
        ):
            self.count("refused poses")
            return
        x, y, z = (float(v) for v in enu_to_ned(p))
        roll, pitch, yaw = (float(v) for v in rotation_to_euler(rotation_to_ned_frd(R)))
        cov = [math.nan] + [0.0] * 20  # unknown: the estimator's own noise parameters apply
        usec = time.monotonic_ns() // 1000
        self._queue(mav.MAVLink_vision_position_estimate_message(usec, x, y, z, roll, pitch, yaw, cov, 0))
        self.count("vision")

    # -- commands ------------------------------------------------------------------------------------
    def arm(self) -> None:
        """Start engaging: stream setpoints, then OFFBOARD / GUIDED, then arm (advanced by :meth:`send`).

        Raises
        ------
        LinkError
            Before :meth:`open`.
        """
        if self._conn is None or self._hb is None:
            raise LinkError(f"mavlink:{self.connection}: arm() before open()")
        if self.arm_state in ("streaming", "mode", "arming", "engaged"):
            return
        self.arm_error = ""
        self._stream_from, self._stream_count = time.monotonic(), 0
        self._tries = 0
        self.arm_state = "streaming"
        self.count("arm requests")

    def poll(self) -> None:
        """Advance :meth:`arm`'s state machine (called by :meth:`send`; never waits)."""
        state = self.arm_state
        if state not in ("streaming", "mode", "arming"):
            return
        now = time.monotonic()
        if state == "streaming":
            if self._stream_count >= 5 and now - self._stream_from >= self.stream_before_switch_s:
                self._ask("mode", now)
            return
        command = mav.MAV_CMD_DO_SET_MODE if state == "mode" else mav.MAV_CMD_COMPONENT_ARM_DISARM
        with self._lock:
            mode, armed, _ = self._mode_locked()
            results = [r for c, r, at in self.acks if c == command and at >= self._step_at]
        done = (mode in self._offboard_modes()) if state == "mode" else armed
        if self.bench or done or mav.MAV_RESULT_ACCEPTED in results:
            if state == "mode":
                self._ask("arming", now)
            else:
                self.arm_state = "engaged"
                self.count("engaged")
            return
        refused = [r for r in results if r not in (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_IN_PROGRESS)]
        if refused or now - self._step_at > self.command_timeout_s:
            why = mav.enums["MAV_RESULT"][refused[-1]].name if refused else "no answer"
            if self._tries >= self.command_retries:
                what = "the offboard mode" if state == "mode" else "arming"
                self.arm_state = "failed"
                self.arm_error = f"{what} not accepted after {self._tries} tries ({why})"
                self.count("arm failures")
            elif refused and now - self._step_at < 0.2:
                return  # wait a little before trying again
            else:
                self._ask(state, now)

    def _ask(self, state: str, now: float) -> None:
        """Send the command of ``state`` (a first try or a retry)."""
        self._tries = self._tries + 1 if state == self.arm_state else 1
        self.arm_state, self._step_at = state, now
        if state == "mode":
            name = self._offboard_modes()[0] if self._offboard_modes() else ""
            if self.autopilot == "px4":
                custom = PX4_CUSTOM_MODES[name]
                main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
                self._command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
            elif self.autopilot == "ardupilot":
                self._command(
                    mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUPILOT_COPTER_MODES[name]
                )
            else:
                self.arm_state, self.arm_error = (
                    "failed",
                    f"no offboard mode known for this autopilot ({self.autopilot})",
                )
        else:
            self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def land(self) -> None:
        """MAV_CMD_NAV_LAND: the autopilot lands where it is (in bench mode: logged)."""
        if self._conn is None:
            raise LinkError(f"mavlink:{self.connection}: land() before open()")
        if self.arm_state in ("streaming", "mode", "arming", "engaged"):
            self.arm_state = "landing"
        self._command(mav.MAV_CMD_NAV_LAND)

    def disarm(self) -> None:
        """Kill: MAV_CMD_COMPONENT_ARM_DISARM 0 with force (21196), also in the air (in bench mode: logged)."""
        if self._conn is None:
            raise LinkError(f"mavlink:{self.connection}: disarm() before open()")
        self.arm_state = "idle"
        self._command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_DISARM)
