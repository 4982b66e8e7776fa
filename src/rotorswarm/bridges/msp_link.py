"""Betaflight over MSP as a vehicle link (kind ``betaflight``): an agent drives its own flight controller.

The agent's attitude setpoint becomes body rates through the attitude-to-rate law
:func:`~rotorswarm.control.laws.rate_command`
(the one :class:`~rotorswarm.bridges.betaflight.BetaflightLoop` flies, (2.22)) and its thrust a throttle
stick (``m = √(T/T_max)`` of the airframe's :class:`~rotorswarm.bridges.frames.ThrustScale`, then the
throttle map ``m = a + b·stick``). Both go out as RC channels in ``MSP_SET_RAW_RC`` (200), fire and forget,
for Betaflight's acro (rate) mode with linear rates.

**MSP override** (Betaflight 4.6, ``USE_RX_MSP_OVERRIDE``, compiled into every target that has
``USE_RX_MSP`` — the stock SITL included): while the mode box ``MSP OVERRIDE`` (permanent id 50,
``BOXMSPOVERRIDE``) is active — switched by an AUX channel of the pilot's own receiver — the channels whose
bits are set in ``msp_override_channels_mask`` (bit k = receiver channel k, in the receiver's order, so
``31`` is A, E, T, R and AUX1 with the default map ``AETR1234``) take the MSP values; every other channel,
and all of them when the pilot switches the mode off, come from the receiver. The box is offered only if
the mask is non-zero (``validateAndFixConfig`` also removes an ``MSP OVERRIDE`` mode range when the mask is
0, and clears the mask bit of the AUX channel that switches the mode). ``msp_override_failsafe = ON``
lets MSP frames alone keep the RX link alive in override. A pilot configures it once::

    aux 0 0 0 1700 2100 0 0                 # ARM on AUX1
    aux 1 50 1 1700 2100 0 0                # MSP OVERRIDE on AUX2 (the pilot's switch)
    set msp_override_channels_mask = 31     # A, E, T, R, AUX1 follow MSP while it is on
    set serial_update_rate_hz = 2000        # MSP answers one message per serial task run (100 Hz default)
    save

No MSP message reads a CLI setting, and entering the CLI leaves ``ARMING_DISABLED_CLI`` set until a
reboot, so :meth:`BetaflightLink.open` does not use the CLI: it reads the boxes (``MSP_BOXIDS``, whether
``MSP OVERRIDE`` is offered, i.e. the mask is non-zero), the mode ranges, the receiver map, the features and
the rate profile over MSP, and once the override is on it verifies from ``MSP_RC`` that the channels it
needs follow its frames (:meth:`BetaflightLink.check` names a channel that does not). Without the override
box, a flight controller whose receiver *is* MSP (``feature RX_MSP``, the SITL's default) can still be
flown with ``allow_msp_receiver=True`` — then there is no pilot backup.

**Never waiting** (the SITL may run in lockstep, answering only as simulated time advances): one I/O
thread owns the connection. :meth:`~BetaflightLink.send` only leaves its frame in a one-frame slot (a newer
frame supersedes one not yet written); the thread writes it and the telemetry requests, keeping at most
``max_outstanding`` requests unanswered (at most ``max_unacked_rc`` of them RC frames), and matches
replies in order (MSP answers in order, one at a time). A request unanswered for ``reply_timeout_s`` frees
its place; its late reply is dropped as stale. Telemetry (``MSP_ATTITUDE``, ``MSP_RAW_IMU``, ``MSP_STATUS_EX``,
``MSP_MOTOR``, ``MSP_RC``, ``MSP_BATTERY_STATE``) is requested at its own rate and kept newest-only.

**Frames and scales** (Betaflight 4.6 ``flight/imu.c``, ``msp/msp.c``; checked on the SITL): Betaflight's
earth frame is north-west-up and its body frame forward-left-up; ``MSP_ATTITUDE`` gives roll (decidegrees,
> 0 right wing down), pitch (decidegrees, > 0 nose *down*) and yaw (whole degrees, the compass heading,
clockwise from north) — :func:`rotation_from_betaflight`. ``MSP_RAW_IMU`` gives the gyro in counts of
1/16.4 deg/s (``gyroRateDps`` divides deg/s by the 2000 deg/s scale) and the accelerometer in ``acc_1G``
counts per g (2048 for the usual 16 g sensors, 256 for the SITL's virtual one), both body FLU, the
accelerometer the specific force (+1 g on z at rest). ``MSP_MOTOR`` is 1000–2000 per motor.

**Landing**: Betaflight has no autonomous landing. The agent's own landing (it flies a descent through
:meth:`~BetaflightLink.send` and disarms on touchdown) is the landing; :meth:`~BetaflightLink.land` is the
blind fallback for an agent without a position: the link takes the RC stream over and flies a controlled
throttle-down descent (:func:`land_thrust`: level attitude on Betaflight's own estimate, thrust 10 % below
the recent mean for the time to reach ``land_descent_m_s``, then the mean, for as long as a descent from
``land_max_height_m`` takes), then disarms.
"""

from __future__ import annotations

import collections
import math
import os
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from rotorswarm.bridges import msp
from rotorswarm.bridges.frames import ThrustScale, rotation_from_ned_frd
from rotorswarm.bridges.link import LinkError, Telemetry, VehicleAddress, VehicleLink, finite_setpoint
from rotorswarm.control.laws import rate_command
from rotorswarm.errors import ConfigError

GRAVITY = 9.80665
DEFAULT_BAUD = 115200
NON_AUX_CHANNELS = 4  # roll, pitch, yaw, throttle in Betaflight's internal order
FUNCTION_NAMES = ("roll", "pitch", "yaw", "throttle")


# -- pure functions ---------------------------------------------------------------------------------------
def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def rotation_from_betaflight(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """rotorswarm's attitude ``R`` (body FLU → world ENU) from Betaflight's ``MSP_ATTITUDE`` angles.

    Betaflight's roll is a right-wing-down angle, its pitch is nose-*down* positive and its yaw the compass
    heading ``h`` (clockwise from north). In NED/FRD terms the attitude is ``R_NED←FRD = Rz(h) Ry(−pitch)
    Rx(roll)`` (heading, pitch up, roll), which :func:`~rotorswarm.bridges.frames.rotation_from_ned_frd`
    turns into ENU/FLU; equivalently ``R = Rz(90° − h) Ry(pitch) Rx(roll)``.
    """
    h, p, r = (math.radians(float(v)) for v in (yaw_deg, pitch_deg, roll_deg))
    return rotation_from_ned_frd(_rot(2, h) @ _rot(1, -p) @ _rot(0, r))


def stick_targets(
    rates_flu: np.ndarray, motor: float, max_rate_deg_s: tuple[float, float, float], throttle_map: tuple[float, float]
) -> np.ndarray:
    """Roll, pitch, yaw and throttle channels (µs, Betaflight's internal order, not yet whole microseconds)
    for body rates and a motor command, for linear rates of ``max_rate_deg_s`` at full stick.

    The same mapping as :func:`~rotorswarm.bridges.betaflight.rc_channels`: roll and pitch sticks
    ``1500 + 500 ω/ω_max`` of the FLU rates, yaw ``1500 − 500 r/ω_max`` (Betaflight reverses the yaw stick),
    throttle ``1000 + 1000 (m − a)/b`` of the throttle map ``m = a + b·stick``; non-finite inputs give the
    centre / lowest stick, every value lies in 1000..2000.
    """
    w = np.asarray(rates_flu, float)
    w = np.where(np.isfinite(w), w, 0.0)
    s = np.clip(w / np.deg2rad(np.asarray(max_rate_deg_s, float)), -1.0, 1.0)
    a, b = throttle_map
    thr = (float(motor) - a) / b if math.isfinite(motor) else 0.0
    return np.array(
        [1500.0 + 500.0 * s[0], 1500.0 + 500.0 * s[1], 1500.0 - 500.0 * s[2], 1000.0 + 1000.0 * min(max(thr, 0.0), 1.0)]
    )


def stick_values(
    rates_flu: np.ndarray, motor: float, max_rate_deg_s: tuple[float, float, float], throttle_map: tuple[float, float]
) -> tuple[int, int, int, int]:
    """:func:`stick_targets` rounded to whole microseconds (each frame on its own, no :class:`StickDither`)."""
    vals = stick_targets(rates_flu, motor, max_rate_deg_s, throttle_map)
    return tuple(int(min(max(round(v), 1000), 2000)) for v in vals)  # type: ignore[return-value]


@dataclass
class StickDither:
    """Whole-microsecond channels whose running sum follows the exact stick values: first-order error
    feedback (a sigma-delta quantiser). Each frame sends ``round(x_k + r_k)`` and keeps ``r_{k+1} = x_k +
    r_k − sent_k``, so over any K frames ``|Σ sent − Σ x| ≤ 1/2`` µs (the residual stays in ±½; it is clipped
    there when a channel sits at its 1000/2000 end).

    Rounding each frame on its own is a dead band and a gain error on small rates: at 1000 deg/s full stick
    one microsecond is 2 deg/s, so a rate below 1 deg/s is sent as none and 1.4 deg/s as 2; with the
    attitude-to-rate gain ``k_R = 4 /s`` attitude errors below 0.25° ask for nothing. Carrying the residual
    over, the mean rate Betaflight receives (through its RC smoothing) is the one asked for. On the firmware
    rig's mission (``tests/test_fleet_rig.py``) this makes no difference that the runs can show (balance
    0.8–1.7 % with and without, 2026-12-25): the dead band matters for a vehicle with higher rates or a
    softer attitude gain, and costs a ±1 µs ripple.
    """

    residual: np.ndarray = field(default_factory=lambda: np.zeros(4))

    def __call__(self, values: np.ndarray) -> tuple[int, int, int, int]:
        v = np.asarray(values, float) + self.residual
        out = np.clip(np.round(v), 1000.0, 2000.0)
        self.residual = np.clip(v - out, -0.5, 0.5)
        return tuple(int(x) for x in out)  # type: ignore[return-value]

    def reset(self) -> None:
        """Start again from no residual (after frames that were not flown: arming, disarming)."""
        self.residual = np.zeros(4)


def raw_channels(internal: list[int], rcmap: tuple[int, ...], n: int) -> list[int]:
    """Channels in the receiver's order (what ``MSP_SET_RAW_RC`` carries) from Betaflight's internal order
    (roll, pitch, yaw, throttle, AUX1, …): internal channel ``i < len(rcmap)`` sits at receiver channel
    ``rcmap[i]`` (``MSP_RX_MAP``), the rest at their own index."""
    out = list(internal[:n]) + [1000] * max(0, n - len(internal))
    for i, raw in enumerate(rcmap):
        if i < len(internal) and raw < n:
            out[raw] = internal[i]
    return out


def land_thrust(
    t: float, hover_thrust: float, descent_m_s: float, max_height_m: float, accel_fraction: float
) -> float | None:
    """The blind landing's thrust (N) ``t`` seconds after it began, or None once it is over (disarm).

    ``(1 − accel_fraction) T_h`` until the vehicle sinks at ``descent_m_s`` (``t_a = v / (accel_fraction g)``),
    then the hover thrust ``T_h`` (a steady descent), until ``t_a + max_height_m / descent_m_s``.
    """
    t_acc = descent_m_s / (accel_fraction * GRAVITY)
    if t < t_acc:
        return (1.0 - accel_fraction) * hover_thrust
    if t < t_acc + max_height_m / descent_m_s:
        return hover_thrust
    return None


def _yaw_only(R: np.ndarray) -> np.ndarray:
    """The level attitude with the heading of ``R`` (its body x projected on the horizontal)."""
    x = np.array([R[0, 0], R[1, 0], 0.0])
    n = np.linalg.norm(x)
    if n < 1e-6:
        return np.eye(3)
    x /= n
    return np.column_stack([x, [-x[1], x[0], 0.0], [0.0, 0.0, 1.0]])


# -- configuration and what the flight controller said at open() -------------------------------------------
TELEMETRY_RATES: tuple[tuple[int, float], ...] = (
    (msp.MSP_ATTITUDE, 50.0),
    (msp.MSP_RAW_IMU, 25.0),
    (msp.MSP_STATUS_EX, 10.0),
    (msp.MSP_MOTOR, 10.0),
    (msp.MSP_RC, 5.0),
    (msp.MSP_BATTERY_STATE, 2.0),
)
"""The telemetry requests and their rates (Hz)."""


@dataclass(frozen=True)
class BetaflightLinkConfig:
    """How :class:`BetaflightLink` talks to and flies a Betaflight flight controller.

    Parameters
    ----------
    k_R : tuple of float
        Gains of the attitude-to-rate law (1/s), roll, pitch, yaw (those of the SITL bridge).
    throttle_map : tuple of float
        ``(a, b)`` of Betaflight's throttle → motor map ``m = a + b·stick`` (default: measured on the SITL).
    rc_channels : int
        Channels per ``MSP_SET_RAW_RC`` frame (the rest are set to 0 by Betaflight).
    max_outstanding : int
        ``K``: requests (telemetry and RC) unanswered at once, at most.
    max_unacked_rc : int
        Of those, RC frames at most (a newer frame waits in the slot, superseding older ones).
    reply_timeout_s : float
        A request unanswered this long no longer holds a place (its late reply is dropped as stale).
    telemetry_rates : tuple of (int, float)
        Requests and their rates (Hz).
    keepalive_hz : float
        Until Betaflight reports armed, the last RC frame is repeated this often (an MSP receiver needs a
        stream to leave RXLOSS; once armed only the agent's own frames go out).
    connect_timeout_s : float
        How long :meth:`BetaflightLink.open` waits for the connection and each answer.
    telemetry_timeout_s : float
        ``check`` complains of telemetry older than this.
    min_cell_v : float or None
        ``check`` complains of a battery below this per cell (None: no battery check).
    allow_msp_receiver : bool
        Accept a flight controller whose receiver is MSP itself (``feature RX_MSP``) and that has no MSP
        OVERRIDE mode: then nobody else can take over.
    gyro_lsb_per_dps : float
        ``MSP_RAW_IMU`` gyro counts per deg/s (16.4 at Betaflight's 2000 deg/s scale).
    acc_lsb_per_g : float or None
        ``MSP_RAW_IMU`` accelerometer counts per g (None: 256 on the SITL, else 2048).
    land_descent_m_s, land_max_height_m, land_accel_fraction : float
        The blind landing (:func:`land_thrust`).
    """

    k_R: tuple[float, float, float] = (4.0, 4.0, 1.5)
    throttle_map: tuple[float, float] = (0.005, 0.992)
    rc_channels: int = 16
    max_outstanding: int = 4
    max_unacked_rc: int = 2
    reply_timeout_s: float = 0.3
    telemetry_rates: tuple[tuple[int, float], ...] = TELEMETRY_RATES
    keepalive_hz: float = 10.0
    connect_timeout_s: float = 5.0
    telemetry_timeout_s: float = 0.5
    min_cell_v: float | None = 3.5
    allow_msp_receiver: bool = False
    gyro_lsb_per_dps: float = 16.4
    acc_lsb_per_g: float | None = None
    land_descent_m_s: float = 0.5
    land_max_height_m: float = 3.0
    land_accel_fraction: float = 0.1

    def __post_init__(self) -> None:
        positive = (
            "reply_timeout_s",
            "keepalive_hz",
            "connect_timeout_s",
            "telemetry_timeout_s",
            "gyro_lsb_per_dps",
            "land_descent_m_s",
            "land_max_height_m",
        )
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"betaflight_link.{name}", f"must be a finite number > 0, got {v!r}")
        if len(self.k_R) != 3 or not all(math.isfinite(k) and k > 0 for k in self.k_R):
            raise ConfigError("betaflight_link.k_R", f"must be three finite gains > 0, got {self.k_R!r}")
        a, b = self.throttle_map
        if not (math.isfinite(a) and math.isfinite(b) and b > 0.1):
            raise ConfigError("betaflight_link.throttle_map", f"must be (a, b) with b > 0.1, got {self.throttle_map!r}")
        if not 5 <= self.rc_channels <= msp.MAX_RC_CHANNELS:
            raise ConfigError(
                "betaflight_link.rc_channels", f"must be 5..{msp.MAX_RC_CHANNELS}, got {self.rc_channels}"
            )
        if not 1 <= self.max_unacked_rc <= self.max_outstanding <= 32:
            raise ConfigError(
                "betaflight_link.max_outstanding",
                f"need 1 <= max_unacked_rc <= max_outstanding <= 32, got {self.max_unacked_rc}, {self.max_outstanding}",
            )
        if not 0 < self.land_accel_fraction < 0.5:
            raise ConfigError(
                "betaflight_link.land_accel_fraction", f"must lie in (0, 0.5), got {self.land_accel_fraction}"
            )
        for cmd, hz in self.telemetry_rates:
            if not (math.isfinite(hz) and hz > 0):
                raise ConfigError("betaflight_link.telemetry_rates", f"rate of {cmd} must be > 0, got {hz}")


@dataclass(frozen=True)
class FcInfo:
    """What :meth:`BetaflightLink.open` read from the flight controller.

    Parameters
    ----------
    variant : str
        ``BTFL`` for Betaflight.
    version : tuple of int
        Firmware version.
    api : tuple of int
        MSP protocol version, API major, minor.
    board : BoardInfo
        Board and target (``SITL`` for the simulator).
    features : int
        Enabled features.
    rcmap : tuple of int
        Receiver channel of roll, pitch, yaw, throttle, AUX1–4.
    boxes : tuple of int
        Permanent ids of the offered mode boxes, in the order of the status mode flags.
    box_names : tuple of str
        Their names.
    ranges : tuple of ModeRange
        The used mode ranges.
    tuning : RcTuning or None
        The rate profile.
    """

    variant: str
    version: tuple[int, ...]
    api: tuple[int, ...]
    board: msp.BoardInfo
    features: int
    rcmap: tuple[int, ...]
    boxes: tuple[int, ...]
    box_names: tuple[str, ...]
    ranges: tuple[msp.ModeRange, ...]
    tuning: msp.RcTuning | None

    @property
    def is_sitl(self) -> bool:
        """The simulator target (its UDP RC is a receiver that MSP cannot see)."""
        return self.board.board_id == "SITL" or self.board.target_name == "SITL"

    @property
    def rx_msp(self) -> bool:
        """``feature RX_MSP``: ``MSP_SET_RAW_RC`` is the receiver."""
        return bool(self.features & msp.FEATURE_RX_MSP)

    @property
    def override_offered(self) -> bool:
        """The MSP OVERRIDE box exists (compiled in and ``msp_override_channels_mask`` ≠ 0)."""
        return msp.BOX_MSP_OVERRIDE in self.boxes

    def mode_range(self, permanent_id: int) -> msp.ModeRange | None:
        """The first used range of a mode, or None."""
        return next((r for r in self.ranges if r.permanent_id == permanent_id), None)

    def box_name(self, index: int) -> str:
        """Name of the ``index``-th offered box."""
        return self.box_names[index] if index < len(self.box_names) else f"box{index}"

    def max_rates_deg_s(self) -> tuple[float, float, float]:
        """Full-stick rates (deg/s) of linear ACTUAL rates (``srate``·10, at most ``rate_limit``); 1000 if unknown."""
        if self.tuning is None:
            return (1000.0, 1000.0, 1000.0)
        t = self.tuning
        return tuple(float(min(10 * s, lim)) if s else 1000.0 for s, lim in zip(t.srate, t.rate_limit))  # type: ignore[return-value]

    def rate_problems(self) -> list[str]:
        """Why the rate profile is not the linear map the link assumes (empty if it is)."""
        t = self.tuning
        if t is None:
            return ["the rate profile could not be read (MSP_RC_TUNING): the stick → rate map is unknown"]
        out = []
        axes = ("roll", "pitch", "yaw")
        kind = msp.RATES_TYPE_NAMES[t.rates_type] if t.rates_type < len(msp.RATES_TYPE_NAMES) else str(t.rates_type)
        bad = [i for i in range(3) if t.rc_rate[i] != t.srate[i] or t.expo[i] != 0]
        if t.rates_type != 3 or bad:
            fix = ", ".join(
                f"`set {axes[i]}_rc_rate = {t.srate[i] or 100}`, `set {axes[i]}_expo = 0`" for i in (bad or range(3))
            )
            out.append(f"rates are not linear (rates_type {kind}): the link needs `set rates_type = ACTUAL`, {fix}")
        if t.thr_expo:
            out.append(f"thr_expo = {t.thr_expo}: the throttle map assumes a linear throttle (`set thr_expo = 0`)")
        return out


class _Request:
    __slots__ = ("cmd", "expired", "t")

    def __init__(self, cmd: int, t: float) -> None:
        self.cmd, self.t, self.expired = cmd, t, False


# -- transports ---------------------------------------------------------------------------------------------
class _Tcp:
    def __init__(self, host: str, port: int, timeout_s: float) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv(self) -> bytes:
        try:
            data = self.sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b""
        if not data:
            raise OSError("the flight controller closed the connection")
        return data

    def send(self, data: bytes) -> int:
        try:
            return self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            return 0

    def close(self) -> None:
        self.sock.close()


class _Serial:
    def __init__(self, device: str, baud: int) -> None:
        import fcntl

        import serial  # pyserial, only for serial ports

        self.port = serial.Serial(device, baud, timeout=0, write_timeout=0)
        self.fd = self.port.fileno()
        fcntl.fcntl(self.fd, fcntl.F_SETFL, fcntl.fcntl(self.fd, fcntl.F_GETFL) | os.O_NONBLOCK)

    def fileno(self) -> int:
        return self.fd

    def recv(self) -> bytes:
        try:
            return os.read(self.fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""

    def send(self, data: bytes) -> int:
        try:
            return os.write(self.fd, data)
        except (BlockingIOError, InterruptedError):
            return 0

    def close(self) -> None:
        self.port.close()


def parse_target(address: str) -> tuple[str, str, int]:
    """``("tcp", host, port)`` or ``("serial", device, baud)`` of a betaflight address (``tcp:HOST:PORT``,
    ``/dev/…[:BAUD]``, baud default 115200).

    Raises
    ------
    LinkError
        Naming the address if it is neither.
    """
    if address.startswith("tcp:"):
        host, _, port = address[4:].rpartition(":")
        if host and port.isdigit() and 1 <= int(port) <= 65535:
            return "tcp", host, int(port)
    elif address.startswith("/"):
        device, _, baud = address.partition(":")
        if not baud or (baud.isdigit() and int(baud) > 0):
            return "serial", device, int(baud) if baud else DEFAULT_BAUD
    raise LinkError(f"betaflight:{address}: not an MSP address (tcp:HOST:PORT or /dev/…[:BAUD])")


# -- the link -------------------------------------------------------------------------------------------------
@dataclass
class BetaflightLink(VehicleLink):
    """A Betaflight flight controller over MSP (see the module): body rates and throttle as RC channels.

    Parameters
    ----------
    address : VehicleAddress
        ``betaflight:tcp:HOST:PORT`` or ``betaflight:/dev/…[:BAUD]``.
    bench : bool
        Bench mode: connect and read telemetry, never send an RC frame (each is logged instead).
    config : BetaflightLinkConfig
        Gains, throttle map, pipelining bounds, checks.
    thrust_scale : ThrustScale, optional
        The airframe's thrust ↔ motor command (default: the QuadroXL's, the airframe the SITL bridge flies).

    Attributes
    ----------
    info : FcInfo or None
        What :meth:`open` read.
    path : str
        How the link's channels reach the rate loop: ``"override"`` (MSP OVERRIDE on an AUX channel),
        ``"receiver"`` (MSP is the receiver, ``feature RX_MSP``), or ``""`` (neither: nothing it sends is flown).
    last_refused : str
        Why the last refused setpoint was refused.

    Notes
    -----
    When the pilot switches MSP OVERRIDE off while the link has the vehicle armed, the link drops its own
    arm request (counted ``pilot took over``), so that switching the override on again does not hand the
    vehicle back armed; the agent calls :meth:`arm` again.
    """

    kind: ClassVar[str] = "betaflight"
    lands_itself: ClassVar[bool] = False  # no position: its agent flies it down on its poses

    config: BetaflightLinkConfig = field(default_factory=BetaflightLinkConfig)
    thrust_scale: ThrustScale | None = None

    def __post_init__(self) -> None:
        if isinstance(self.address, str):
            spec = self.address if self.address.startswith("betaflight:") else f"betaflight:{self.address}"
            kind, _, rest = spec.partition(":")
            self.address = VehicleAddress(kind, rest)
        if self.thrust_scale is None:
            from rotorswarm.vehicle.airframe import load_airframe

            self.thrust_scale = ThrustScale.of(load_airframe("quadroxl"))
        self.info: FcInfo | None = None
        self.path = ""
        self.last_refused = ""
        self._io: _Tcp | _Serial | None = None
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._parser = msp.MspParser()
        self._inflight: collections.deque[_Request] = collections.deque()
        self._out = bytearray()
        self._rc_slot: tuple[bytes, tuple[int, ...]] | None = None
        self._rc_last: tuple[bytes, tuple[int, ...]] | None = None
        self._rc_last_t = -math.inf
        self._rc_sent: collections.deque[tuple[float, tuple[int, ...]]] = collections.deque()
        self._rc_acked: collections.deque[tuple[int, ...]] = collections.deque(maxlen=8)
        self._rc_events: collections.deque[tuple[float, str]] = collections.deque(maxlen=400)
        self._mismatch = [0] * 5
        self._last_req: dict[int, float] = {}
        self._last_kind = ""
        self._dead = ""
        self._want_armed = False
        self._armed_seen = False
        self._landing: tuple[float, float] | None = None  # (start, hover thrust)
        self._thrust_avg: float | None = None
        self._last_rates = np.zeros(3)
        self._last_motor = 0.0
        self._dither = StickDither()
        self._max_rates = (1000.0, 1000.0, 1000.0)
        self._rcmap: tuple[int, ...] = (0, 1, 3, 2, 4, 5, 6, 7)
        self._arm_channel: tuple[int, int, int] | None = None  # (internal index, on µs, off µs)
        self._acc_scale = GRAVITY / 2048.0
        self._gyro_scale = math.radians(1.0 / self.config.gyro_lsb_per_dps)
        self._att: tuple[np.ndarray, tuple[float, float, float], float] | None = None
        self._imu: tuple[np.ndarray, np.ndarray, float] | None = None
        self._status: tuple[msp.StatusEx, float] | None = None
        self._motors: tuple[np.ndarray, float] | None = None
        self._battery: tuple[msp.Battery, float] | None = None
        self._rc_seen: tuple[tuple[int, ...], float] | None = None
        self.rc_latency_s: collections.deque[float] = collections.deque(maxlen=1000)
        self.last_malformed = ""

    # -- naming -----------------------------------------------------------------------------------------------
    @property
    def name(self) -> str:
        """``betaflight:ADDRESS``, how errors name the vehicle."""
        return str(self.address)

    def _count(self, what: str, k: int = 1) -> None:
        with self._lock:
            self.count(what, k)

    # -- open: connect, read the configuration (blocking, before the I/O thread starts) ------------------------
    def open(self) -> None:
        """Connect, read identity and configuration, and start the I/O thread.

        Raises
        ------
        LinkError
            Naming the address if it cannot be reached or nothing answers MSP within ``connect_timeout_s``.
        """
        if self._io is not None:
            return
        cfg = self.config
        kind, where, num = parse_target(self.address.address)
        try:
            self._io = _Tcp(where, num, cfg.connect_timeout_s) if kind == "tcp" else _Serial(where, num)
        except (OSError, ValueError, ImportError) as e:  # pyserial's SerialException is an OSError
            raise LinkError(f"{self.name}: cannot connect: {e}") from e
        self._parser = msp.MspParser()
        self._inflight.clear()
        self._out.clear()
        self._dead = ""
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        try:
            self.info = self._read_configuration()
        except LinkError:
            self.close()
            raise
        self._configure_from(self.info)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"msp-link {self.address.address}", daemon=True)
        self._thread.start()

    def _sync_request(self, cmd: int, payload: bytes = b"", timeout_s: float | None = None) -> bytes | None:
        """One request and its reply, waiting (open() only): the payload, None for an error reply."""
        assert self._io is not None
        timeout_s = self.config.connect_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        resend = 0.0
        while True:
            now = time.monotonic()
            if now >= resend:  # a booting (or paused, lockstep) flight controller may have missed it
                self._write_blocking(msp.encode_v1(cmd, payload), deadline)
                resend = now + 0.5
            if now > deadline:
                raise LinkError(
                    f"{self.name}: no MSP answer to {msp.MSP_NAMES.get(cmd, cmd)} within {timeout_s:g} s "
                    "(is a Betaflight flight controller there, on its MSP port?)"
                )
            r, _, _ = _select([self._io], min(0.05, max(0.0, deadline - now)))
            if not r:
                continue
            try:
                data = self._io.recv()
            except OSError as e:
                raise LinkError(f"{self.name}: connection lost while reading the configuration: {e}") from e
            for f in self._parser.feed(data):
                if f.command == cmd:
                    return None if f.direction == "!" else f.payload

    def _write_blocking(self, data: bytes, deadline: float) -> None:
        assert self._io is not None
        view = memoryview(data)
        while view:
            try:
                n = self._io.send(bytes(view))
            except OSError as e:
                raise LinkError(f"{self.name}: cannot write: {e}") from e
            view = view[n:]
            if view:
                if time.monotonic() > deadline:
                    raise LinkError(f"{self.name}: cannot write (the port does not drain)")
                _select([], 0.01, [self._io])

    def _read_configuration(self) -> FcInfo:
        api = msp.decode_api_version(self._need(msp.MSP_API_VERSION))
        variant = msp.decode_fc_variant(self._need(msp.MSP_FC_VARIANT))
        version = msp.decode_fc_version(self._need(msp.MSP_FC_VERSION))
        board = msp.decode_board_info(self._need(msp.MSP_BOARD_INFO))
        features = msp.decode_feature_config(self._need(msp.MSP_FEATURE_CONFIG))
        rxmap = self._sync_request(msp.MSP_RX_MAP)
        rcmap = msp.decode_rx_map(rxmap) if rxmap else (0, 1, 3, 2, 4, 5, 6, 7)
        ranges = msp.decode_mode_ranges(self._need(msp.MSP_MODE_RANGES))
        boxes: list[int] = []
        names: list[str] = []
        for page in range(4):  # 32 boxes a page
            ids = msp.decode_box_ids(self._need(msp.MSP_BOXIDS, bytes([page])))
            boxes += ids
            names += msp.decode_box_names(self._need(msp.MSP_BOXNAMES, bytes([page])))
            if len(ids) < 32:
                break
        tuning_payload = self._sync_request(msp.MSP_RC_TUNING)
        try:
            tuning = msp.decode_rc_tuning(tuning_payload) if tuning_payload else None
        except msp.MspError:
            tuning = None
        return FcInfo(variant, version, api, board, features, rcmap, tuple(boxes), tuple(names), ranges, tuning)

    def _need(self, cmd: int, payload: bytes = b"") -> bytes:
        got = self._sync_request(cmd, payload)
        if got is None:
            raise LinkError(f"{self.name}: the flight controller refused {msp.MSP_NAMES.get(cmd, cmd)}")
        return got

    def _configure_from(self, info: FcInfo) -> None:
        self._rcmap = info.rcmap
        self._max_rates = info.max_rates_deg_s()
        lsb = self.config.acc_lsb_per_g or (256.0 if info.is_sitl else 2048.0)
        self._acc_scale = GRAVITY / lsb
        override = info.mode_range(msp.BOX_MSP_OVERRIDE) if info.override_offered else None
        if override is not None:
            self.path = "override"
        elif info.rx_msp and self.config.allow_msp_receiver:
            self.path = "receiver"
        else:
            self.path = ""  # nothing is sent: check() says why
        arm = info.mode_range(msp.BOX_ARM)
        if arm is not None:
            on = 2000 if arm.contains(2000) else (arm.start_us + arm.end_us) // 2
            off = 1000 if not arm.contains(1000) else 2000
            self._arm_channel = (NON_AUX_CHANNELS + arm.aux_channel, int(min(max(on, 1000), 2000)), off)

    def required_override_mask(self) -> int:
        """The ``msp_override_channels_mask`` the link needs: roll, pitch, yaw, throttle and the ARM channel,
        as receiver channels."""
        internal = list(range(NON_AUX_CHANNELS)) + ([self._arm_channel[0]] if self._arm_channel else [])
        mask = 0
        for i in internal:
            mask |= 1 << (self._rcmap[i] if i < len(self._rcmap) else i)
        return mask

    # -- frames ---------------------------------------------------------------------------------------------
    def _frame(
        self, rates: np.ndarray, motor: float, armed: bool, dither: bool = False
    ) -> tuple[bytes, tuple[int, ...]]:
        """(MSP_SET_RAW_RC frame, channels in Betaflight's internal order). ``dither``: a frame of the flight
        (a setpoint, the blind landing), its sticks through the link's :class:`StickDither`; the others
        (arming, disarming) are rounded on their own and start the dither afresh."""
        targets = stick_targets(rates, motor, self._max_rates, self.config.throttle_map)
        if dither:
            roll, pitch, yaw, thr = self._dither(targets)
        else:
            self._dither.reset()
            roll, pitch, yaw, thr = stick_values(rates, motor, self._max_rates, self.config.throttle_map)
        if self._want_armed and not self._armed_seen:
            thr = 1000  # Betaflight arms only with the throttle low: hold it there until it reports armed
            self._dither.residual[3] = 0.0
        internal = [roll, pitch, yaw, thr] + [1000] * (self.config.rc_channels - NON_AUX_CHANNELS)
        if self._arm_channel is not None and self._arm_channel[0] < len(internal):
            i, on, off = self._arm_channel
            internal[i] = on if armed else off
        raw = raw_channels(internal, self._rcmap, self.config.rc_channels)
        return msp.encode_v1(msp.MSP_SET_RAW_RC, msp.encode_set_raw_rc(raw)), tuple(internal)

    def _queue_rc(self, frame: tuple[bytes, tuple[int, ...]], urgent: bool = False) -> None:
        """Leave a frame for the I/O thread (call with the lock held); an urgent one is written at once,
        past the bounds (disarm)."""
        if urgent:
            self._rc_slot = None
            self._write_request(msp.MSP_SET_RAW_RC, frame[0], time.monotonic(), frame[1])
        else:
            if self._rc_slot is not None:
                self.count("superseded MSP_SET_RAW_RC")
                self._rc_events.append((time.monotonic(), "superseded"))
            self._rc_slot = frame
        self._rc_last = frame

    def _wake(self) -> None:
        if self._wake_w is None:
            return
        try:
            self._wake_w.send(b"\0")
        except OSError:  # full (a wake-up is pending anyway) or closed
            pass

    # -- the agent's calls --------------------------------------------------------------------------------------
    def send(self, t: float, thrust: float, attitude: np.ndarray, rate: np.ndarray, current: np.ndarray) -> None:
        """Turn one attitude setpoint into RC channels and leave them for the I/O thread (never waits).

        A setpoint that is not finite (:func:`~rotorswarm.bridges.link.finite_setpoint`, or a ``current``
        that is not a rotation) is refused, counted (``refused setpoint``) and never sent.
        """
        why = finite_setpoint(thrust, attitude, rate)
        if why is None and (c := finite_setpoint(0.0, current, np.zeros(3))) is not None:
            why = f"current {c}"
        if why is not None:
            self.last_refused = why
            self._count("refused setpoint")
            return
        if self._io is None and not self.bench:
            raise LinkError(f"{self.name}: send() before open()")
        w = rate_command(current, attitude, rate, self.config.k_R)
        motor = float(self.thrust_scale.motor_command(float(thrust)))
        with self._lock:
            self._thrust_avg = float(thrust) if self._thrust_avg is None else 0.95 * self._thrust_avg + 0.05 * thrust
            if self._landing is not None:
                self.count("ignored setpoint (landing)")
                return
            self._last_rates, self._last_motor = w, motor
            frame = self._frame(w, motor, self._want_armed, dither=True)
            if self.bench:
                self.log_bench(t, "MSP_SET_RAW_RC", channels=list(frame[1]), rates=w.tolist(), motor=round(motor, 4))
                return
            if not self.path:
                self.count("not sent (no command path)")
                return
            self._queue_rc(frame)
        self._wake()

    def arm(self) -> None:
        """Arm: the ARM mode's AUX channel high in the link's frames (after one frame with it low, as
        Betaflight refuses a switch that was already on); the throttle is held low until Betaflight reports
        armed. In bench mode: logged only."""
        with self._lock:
            if self.bench:
                self.log_bench(time.monotonic(), "arm", channel=self._arm_channel)
                return
            if not self.path:
                self.count("not sent (no command path)")
                return
            self._landing = None
            armed_now = self._status is not None and self._status[0].armed
            self._want_armed = True
            self._armed_seen = armed_now
            if not armed_now:  # the switch low first: Betaflight refuses one that is already high (ARM_SWITCH)
                self._queue_rc(self._frame(np.zeros(3), 0.0, False), urgent=True)
            self._queue_rc(self._frame(self._last_rates if armed_now else np.zeros(3), self._last_motor, True))
        self._wake()

    def disarm(self) -> None:
        """The kill command: the ARM channel low and the throttle at its minimum, written at once (past the
        bounds), and in every frame after. In bench mode: logged only."""
        with self._lock:
            if self.bench:
                self.log_bench(time.monotonic(), "disarm")
                return
            self._landing = None
            self._want_armed = False
            self._armed_seen = False
            if self._io is not None and self.path:
                self._queue_rc(self._frame(np.zeros(3), 0.0, False), urgent=True)
        self._wake()

    def land(self) -> None:
        """Betaflight cannot land by itself: the link takes the RC stream over and flies a blind,
        controlled throttle-down descent (:func:`land_thrust`), then disarms. Setpoints sent meanwhile are
        ignored; :meth:`arm` or :meth:`disarm` ends it. Disarms at once if no thrust was ever sent."""
        with self._lock:
            if self.bench:
                self.log_bench(time.monotonic(), "land")
                return
            hover = self._thrust_avg
            if hover is not None and self._want_armed:
                self._landing = (time.monotonic(), hover)
                self.count("land")
        if self._landing is None:
            self.disarm()
        self._wake()

    def close(self) -> None:
        """Stop the I/O thread and close the connection (the flight controller keeps the last MSP values
        while MSP OVERRIDE stays on: the pilot's switch takes over)."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._io is not None:
            try:
                self._flush()
            except OSError:
                pass
            self._io.close()
            self._io = None
        for s in (self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._wake_r = self._wake_w = None

    # -- the I/O thread ------------------------------------------------------------------------------------------
    def _run(self) -> None:
        assert self._io is not None
        sel = selectors.DefaultSelector()
        sel.register(self._io.fileno(), selectors.EVENT_READ, "io")
        sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        writing = False
        try:
            while not self._stop.is_set():
                if bool(self._out) != writing:
                    writing = not writing
                    events = selectors.EVENT_READ | (selectors.EVENT_WRITE if writing else 0)
                    sel.modify(self._io.fileno(), events, "io")
                for key, mask in sel.select(timeout=0.005):
                    if key.data == "wake":
                        try:
                            while self._wake_r.recv(256):
                                pass
                        except (BlockingIOError, OSError):
                            pass
                    elif mask & selectors.EVENT_READ:
                        data = self._io.recv()
                        now = time.monotonic()
                        frames = self._parser.feed(data)
                        with self._lock:
                            for f in frames:
                                self._on_frame(f, now)
                now = time.monotonic()
                with self._lock:
                    self._expire(now)
                    self._land_step(now)
                    self._keepalive(now)
                    self._schedule(now)
                self._flush()
        except Exception as e:  # the connection failed (OSError), or a bug: check() reports it
            self._dead = f"{type(e).__name__}: {e}"
        finally:
            sel.close()

    def _flush(self) -> None:
        with self._lock:
            if not self._out or self._io is None:
                return
            n = self._io.send(bytes(self._out))
            del self._out[:n]

    def _write_request(self, cmd: int, frame: bytes, now: float, channels: tuple[int, ...] | None = None) -> None:
        self._inflight.append(_Request(cmd, now))
        self._out += frame
        if cmd == msp.MSP_SET_RAW_RC:
            self.count("sent MSP_SET_RAW_RC")
            self._rc_last_t = now
            self._rc_events.append((now, "sent"))
            if channels is not None:
                self._rc_sent.append((now, channels))
        else:
            self._last_req[cmd] = now

    def _expire(self, now: float) -> None:
        timeout = self.config.reply_timeout_s
        for r in self._inflight:
            if not r.expired and now - r.t > timeout:
                r.expired = True
                self.count("timeout")
        while self._inflight and self._inflight[0].expired and now - self._inflight[0].t > 10 * timeout:
            r = self._inflight.popleft()
            self.count("lost")
            if r.cmd == msp.MSP_SET_RAW_RC and self._rc_sent:
                self._rc_sent.popleft()

    def _due_telemetry(self, now: float) -> int | None:
        live = {r.cmd for r in self._inflight if not r.expired}
        best, score = None, -math.inf
        for cmd, hz in self.config.telemetry_rates:  # the most overdue; on a tie the first listed
            if cmd in live:
                continue
            s = (now - self._last_req.get(cmd, -math.inf)) * hz
            if s >= 1.0 and s > score:
                best, score = cmd, s
        return best

    def _schedule(self, now: float) -> None:
        k = self.config.max_outstanding
        live = sum(1 for r in self._inflight if not r.expired)
        total = len(self._inflight)
        rc_live = sum(1 for r in self._inflight if not r.expired and r.cmd == msp.MSP_SET_RAW_RC)
        while live < k and total < 2 * k:
            rc_ok = self._rc_slot is not None and rc_live < self.config.max_unacked_rc
            tel = self._due_telemetry(now)
            if rc_ok and (tel is None or self._last_kind != "rc"):
                frame, channels = self._rc_slot  # type: ignore[misc]
                self._rc_slot = None
                self._write_request(msp.MSP_SET_RAW_RC, frame, now, channels)
                rc_live += 1
                self._last_kind = "rc"
            elif tel is not None:
                self._write_request(tel, msp.encode_v1(tel), now)
                self._last_kind = "tel"
            else:
                break
            live += 1
            total += 1

    def _keepalive(self, now: float) -> None:
        if self._armed_seen or self._rc_last is None or self._rc_slot is not None or self._landing is not None:
            return
        if now - self._rc_last_t >= 1.0 / self.config.keepalive_hz:
            self._rc_slot = self._rc_last
            self._rc_last_t = now
            self.count("keepalive")

    def _land_step(self, now: float) -> None:
        if self._landing is None or self._rc_slot is not None:
            return
        t0, hover = self._landing
        cfg = self.config
        if now - self._rc_last_t < 0.02:  # 50 Hz
            return
        thrust = land_thrust(now - t0, hover, cfg.land_descent_m_s, cfg.land_max_height_m, cfg.land_accel_fraction)
        if thrust is None:
            self._landing = None
            self._want_armed = False
            self._armed_seen = False
            self.count("landed")
            self._queue_rc(self._frame(np.zeros(3), 0.0, False), urgent=True)
            return
        R = self._att[0] if self._att is not None else np.eye(3)
        w = rate_command(R, _yaw_only(R), np.zeros(3), cfg.k_R)
        motor = float(self.thrust_scale.motor_command(thrust))
        self._queue_rc(self._frame(w, motor, True, dither=True))

    def _on_frame(self, f: msp.MspFrame, now: float) -> None:
        idx = next((i for i, r in enumerate(self._inflight) if r.cmd == f.command), None)
        name = msp.MSP_NAMES.get(f.command, str(f.command))
        if idx is None:
            self.count("unsolicited")
            return
        for _ in range(idx):  # answered out of turn: their replies were dropped (a full TX buffer)
            r = self._inflight.popleft()
            self.count("lost")
            if r.cmd == msp.MSP_SET_RAW_RC and self._rc_sent:
                self._rc_sent.popleft()
        r = self._inflight.popleft()
        sent_channels = None
        if r.cmd == msp.MSP_SET_RAW_RC and self._rc_sent:
            sent_channels = self._rc_sent.popleft()[1]
        if f.direction == "!":
            self.count(f"refused {name}")
            return
        if r.expired:
            self.count("stale")
            return
        if f.command == msp.MSP_SET_RAW_RC:
            self.count("acked MSP_SET_RAW_RC")
            self.rc_latency_s.append(now - r.t)
            if sent_channels is not None:
                self._rc_acked.append(sent_channels)
            return
        try:
            self._store(f.command, f.payload, now)
        except (msp.MspError, ValueError) as e:
            self.count(f"malformed {name}")
            self.last_malformed = str(e)
            return
        self.count(f"received {name}")

    def _store(self, cmd: int, payload: bytes, now: float) -> None:
        if cmd == msp.MSP_ATTITUDE:
            euler = msp.decode_attitude(payload)
            self._att = (rotation_from_betaflight(*euler), euler, now)
        elif cmd == msp.MSP_RAW_IMU:
            imu = msp.decode_raw_imu(payload)
            self._imu = (np.array(imu.gyro, float) * self._gyro_scale, np.array(imu.acc, float) * self._acc_scale, now)
        elif cmd == msp.MSP_STATUS_EX:
            st = msp.decode_status_ex(payload)
            was = self._status[0] if self._status is not None else None
            self._status = (st, now)
            if st.armed and self._want_armed:
                self._armed_seen = True
            if (
                self.path == "override"
                and was is not None
                and self._active(was, msp.BOX_MSP_OVERRIDE)
                and not self._active(st, msp.BOX_MSP_OVERRIDE)
                and self._want_armed
            ):  # the pilot switched the override off: the link forgets it was armed (arm() again to fly)
                self._want_armed = self._armed_seen = False
                self._landing = None
                self.count("pilot took over")
        elif cmd == msp.MSP_MOTOR:
            m = [v for v in msp.decode_motor(payload) if v > 0]
            self._motors = (np.clip((np.array(m, float) - 1000.0) / 1000.0, 0.0, 1.0), now)
        elif cmd == msp.MSP_BATTERY_STATE:
            self._battery = (msp.decode_battery_state(payload), now)
        elif cmd == msp.MSP_ANALOG:
            self._battery = (msp.decode_analog(payload), now)
        elif cmd == msp.MSP_RC:
            rc = msp.decode_u16_list(payload)
            self._rc_seen = (rc, now)
            self._verify_override(rc)

    def _active(self, st: msp.StatusEx, permanent_id: int) -> bool:
        info = self.info
        if info is None or permanent_id not in info.boxes:
            return False
        return bool(st.mode_flags >> info.boxes.index(permanent_id) & 1)

    def _verify_override(self, rc: tuple[int, ...]) -> None:
        """Count readbacks in a row in which a channel the link needs does not hold a value it sent lately."""
        if self.path != "override" or self._status is None or not self._rc_acked:
            return
        if not self._active(self._status[0], msp.BOX_MSP_OVERRIDE):
            self._mismatch = [0] * len(self._mismatch)
            return
        needed = list(range(NON_AUX_CHANNELS)) + ([self._arm_channel[0]] if self._arm_channel else [])
        for j, i in enumerate(needed):
            if i >= len(rc):
                continue
            follows = any(abs(rc[i] - ch[i]) <= 2 for ch in self._rc_acked if i < len(ch))
            self._mismatch[j] = 0 if follows else self._mismatch[j] + 1

    # -- what the agent reads --------------------------------------------------------------------------------------
    def telemetry(self) -> Telemetry | None:
        """The newest telemetry (never waits): Betaflight's attitude, gyro and accelerometer in FLU/ENU SI
        units, motors as fractions, battery voltage, armed, mode (``ACRO``, ``ANGLE``, …, with
        ``+MSP OVERRIDE`` while that is on), failsafe; None before the first attitude or status reply."""
        with self._lock:
            if self._att is None and self._status is None:
                return None
            times = [x[-1] for x in (self._att, self._imu, self._status, self._motors, self._battery) if x is not None]
            st = self._status[0] if self._status is not None else None
            return Telemetry(
                received=max(times),
                attitude=self._att[0].copy() if self._att is not None else None,
                rates=self._imu[0].copy() if self._imu is not None else None,
                acceleration=self._imu[1].copy() if self._imu is not None else None,
                battery_v=self._battery[0].voltage_v if self._battery is not None else None,
                motors=self._motors[0].copy() if self._motors is not None else None,
                armed=bool(st is not None and st.armed),
                mode=self._mode_name(st) if st is not None else "",
                failsafe=bool(st is not None and self._failsafe(st)),
            )

    def rc_readback(self) -> tuple[tuple[int, ...], float] | None:
        """The newest ``MSP_RC`` (Betaflight's ``rcData``: roll, pitch, yaw, throttle, AUX1, … in µs) and
        when it arrived, or None."""
        with self._lock:
            return self._rc_seen

    @property
    def last_channels(self) -> tuple[int, ...] | None:
        """The channels (µs, Betaflight's internal order: roll, pitch, yaw, throttle, AUX1, …) of the newest
        frame handed to the I/O thread, or None."""
        with self._lock:
            return None if self._rc_last is None else self._rc_last[1]

    def outstanding(self) -> tuple[int, int]:
        """(requests awaiting an answer, of which given up): at most ``max_outstanding`` live."""
        with self._lock:
            return sum(1 for r in self._inflight if not r.expired), sum(1 for r in self._inflight if r.expired)

    def _mode_name(self, st: msp.StatusEx) -> str:
        info = self.info
        if info is None:
            return ""
        active = {info.box_name(i) for i in range(len(info.boxes)) if st.mode_flags >> i & 1}
        primary = next(
            (m for m in ("FAILSAFE", "GPS RESCUE", "POS HOLD", "ALTHOLD", "ANGLE", "HORIZON") if m in active), "ACRO"
        )
        return primary + ("+MSP OVERRIDE" if "MSP OVERRIDE" in active else "")

    def _failsafe(self, st: msp.StatusEx) -> bool:
        return self._active(st, 27) or "FAILSAFE" in st.arming_disabled  # 27: the FAILSAFE box (FAILSAFE_MODE)

    # -- check ------------------------------------------------------------------------------------------------------
    def check(self) -> list[str]:
        """What makes flying through this link unsafe or impossible now (one line each; empty: ready)."""
        info = self.info
        if info is None or (self._io is None and not self._dead):
            return [f"{self.name}: not connected (open() first)"]
        out: list[str] = []
        if self._dead or (self._thread is not None and not self._thread.is_alive()):
            out.append(f"{self.name}: connection lost ({self._dead or 'I/O thread ended'})")
        if info.variant != "BTFL":
            out.append(f"the flight controller is {info.variant!r}, not Betaflight (BTFL)")
        out += self._configuration_lines(info)
        out += info.rate_problems()
        now = time.monotonic()
        with self._lock:
            att, status, battery = self._att, self._status, self._battery
            mismatch = list(self._mismatch)
            events = list(self._rc_events)
        ages = [now - x[-1] for x in (att, status) if x is not None]
        if len(ages) < 2 or max(ages) > self.config.telemetry_timeout_s:
            age = max(ages) if len(ages) == 2 else None
            out.append(f"no telemetry for {age:.1f} s" if age is not None else "no telemetry yet (attitude and status)")
        if status is not None:
            st = status[0]
            if self.path == "override" and not self._active(st, msp.BOX_MSP_OVERRIDE):
                r = info.mode_range(msp.BOX_MSP_OVERRIDE)
                out.append(
                    f"MSP OVERRIDE is off (the pilot's AUX{r.aux_channel + 1} switch): the link's channels are not flown"
                )
            if self._failsafe(st):
                out.append("Betaflight's failsafe is active")
            blocking = [n for n in st.arming_disabled if n not in ("ARM_SWITCH",)]
            if not st.armed and blocking:
                out.append(f"arming disabled by {', '.join(blocking)}")
        names = [*FUNCTION_NAMES, "ARM"]
        for j, n in enumerate(mismatch):
            if n >= 3:
                out.append(
                    f"{names[j]} does not follow the link's frames while MSP OVERRIDE is on: is it in "
                    f"msp_override_channels_mask? (`set msp_override_channels_mask = {self.required_override_mask()}`)"
                )
        out += self._battery_lines(info, battery)
        recent = [k for t, k in events if now - t < 2.0]
        sent, superseded = recent.count("sent"), recent.count("superseded")
        if sent + superseded >= 20 and superseded > 0.25 * (sent + superseded):
            out.append(
                f"MSP answers too slowly: {superseded} of {sent + superseded} RC frames in 2 s were superseded "
                "before they could go (`set serial_update_rate_hz = 2000`)"
            )
        return out

    def _configuration_lines(self, info: FcInfo) -> list[str]:
        out = []
        arm = info.mode_range(msp.BOX_ARM)
        override = info.mode_range(msp.BOX_MSP_OVERRIDE)
        mask = self.required_override_mask()
        if arm is None:
            out.append("no ARM mode on any AUX channel: configure `aux 0 0 0 1700 2100 0 0` (ARM on AUX1)")
        if self.path == "":
            spare = 1 if arm is None or arm.aux_channel != 1 else 2
            how = f"`aux 1 50 {spare} 1700 2100 0 0`"
            if not info.override_offered:
                out.append(
                    f"no MSP OVERRIDE mode on any AUX channel: the mode is not offered (msp_override_channels_mask "
                    f"is 0, or the firmware lacks USE_RX_MSP_OVERRIDE): configure `set msp_override_channels_mask = "
                    f"{mask}`, {how}, `save`"
                )
            else:
                out.append(f"no MSP OVERRIDE mode on any AUX channel: configure {how} (the pilot's switch)")
            if info.rx_msp:
                out.append(
                    "MSP is the receiver (feature RX_MSP): the link could fly through it with allow_msp_receiver=True, "
                    "but then nobody else can take over; the link sends nothing until configured"
                )
        if self.path == "override":
            if arm is not None and override is not None and arm.aux_channel == override.aux_channel:
                out.append(f"ARM and MSP OVERRIDE share AUX{arm.aux_channel + 1}: the link cannot arm")
            if info.rx_msp and not info.is_sitl:
                out.append(
                    "feature RX_MSP with MSP OVERRIDE: MSP is also the receiver, so the pilot has no backup "
                    "(use a real receiver: `feature -RX_MSP`, `feature RX_SERIAL`)"
                )
        return out

    def _battery_lines(self, info: FcInfo, battery: tuple[msp.Battery, float] | None) -> list[str]:
        limit = self.config.min_cell_v
        if limit is None:
            return []
        if battery is None:
            return ["no battery report yet"]
        b = battery[0]
        if not b.cells:
            return [] if info.is_sitl else ["no battery detected (0 cells, voltage meter reads 0 V)"]
        per_cell = b.voltage_v / b.cells
        return [f"battery {per_cell:.2f} V/cell below {limit:g}"] if per_cell < limit else []


def _select(r: list, timeout: float, w: list | None = None) -> tuple[list, list, list]:
    import select

    return select.select(r, w or [], [], timeout)


def link_summary(link: BetaflightLink) -> dict[str, Any]:
    """A JSON-able summary of a link: identity, path, counters and the RC acknowledgement latency."""
    info = link.info
    lat = sorted(link.rc_latency_s)
    return {
        "address": link.name,
        "variant": info.variant if info else None,
        "version": ".".join(map(str, info.version)) if info else None,
        "board": info.board.board_id if info else None,
        "path": link.path,
        "counters": dict(link.counters),
        "rc_ack_latency_ms": {"p50": round(1000 * lat[len(lat) // 2], 2), "max": round(1000 * lat[-1], 2)}
        if lat
        else {},
    }
