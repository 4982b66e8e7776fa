"""The one small interface between an agent and its vehicle's flight controller.

An agent's control code is the same for every vehicle (:mod:`rotorswarm.swarm.node`: the formation stack
of chapter 5 in attitude mode). What differs is how its attitude setpoint reaches the flight controller
and what the flight controller reports back; each kind of link is one module under ``bridges/`` that
implements :class:`VehicleLink`:

=============  ==========================================  ==================================================
kind           module                                      what it drives
=============  ==========================================  ==================================================
``sim``        (the world process, :mod:`rotorswarm.swarm`) rotorswarm's own simulated autopilot over Zenoh
``betaflight`` :mod:`rotorswarm.bridges.msp_link`          Betaflight over MSP (serial port or TCP): body rates
                                                           and throttle as MSP-override RC channels
``mavlink``    :mod:`rotorswarm.bridges.mavlink_link`      PX4 / ArduPilot offboard: SET_ATTITUDE_TARGET
=============  ==========================================  ==================================================

A vehicle is named on the command line and in the swarm configuration as ``KIND:ADDRESS``
(:func:`parse_vehicle`), for example ``sim``, ``betaflight:tcp:127.0.0.1:5761``,
``betaflight:/dev/ttyACM0:115200``, ``mavlink:udpin:0.0.0.0:14540``.

Contract (every method is called from the agent's control thread; none may block for longer than a few
milliseconds once :meth:`VehicleLink.open` has returned, since the link must not stall a control step):

* :meth:`~VehicleLink.open` connects and reads what the link needs to know (the flight controller's
  identity and configuration). It raises :class:`LinkError` naming the address if nothing answers;
* :meth:`~VehicleLink.check` lists what would make flying unsafe or impossible (a configuration that lacks
  what the link needs, no heartbeat, a low battery); an empty list means ready;
* :meth:`~VehicleLink.telemetry` returns the newest :class:`Telemetry` heard (never waits);
* :meth:`~VehicleLink.send` hands over one attitude setpoint (never waits for an answer);
* :meth:`~VehicleLink.arm`, :meth:`~VehicleLink.land`, :meth:`~VehicleLink.disarm` are the vehicle
  commands; :meth:`~VehicleLink.forward_pose` passes a motion-capture pose to a flight controller that
  fuses one (MAVLink's external vision); the default does nothing.

With ``bench=True`` a link connects and reads telemetry but never arms or spins a motor: every message it
would have sent is appended to :attr:`VehicleLink.bench_log` instead (``rotorswarm agent --bench``).

Frames: everything crossing this interface is rotorswarm's (world ENU/z up, body FLU, rotation matrices,
SI units); each link converts at its own edge (:mod:`rotorswarm.bridges.frames`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from rotorswarm.errors import ConfigError

VEHICLE_KINDS = ("sim", "betaflight", "mavlink")
BENCH_LOG_MAX = 100_000  # messages kept by a bench-mode link (the log file holds them all)


class LinkError(RuntimeError):
    """A vehicle link that cannot be used: the text names the address and what failed."""


@dataclass(frozen=True)
class VehicleAddress:
    """A parsed ``KIND:ADDRESS`` (:func:`parse_vehicle`).

    Parameters
    ----------
    kind : str
        One of :data:`VEHICLE_KINDS`.
    address : str
        The rest, as the link reads it ("" for ``sim``).
    """

    kind: str
    address: str = ""

    def __str__(self) -> str:
        return self.kind if not self.address else f"{self.kind}:{self.address}"


def parse_vehicle(spec: Any, field_name: str = "vehicle") -> VehicleAddress:
    """``KIND:ADDRESS`` → :class:`VehicleAddress`; ConfigError naming ``field_name`` if it is not one.

    ``sim`` takes no address; ``betaflight`` takes ``tcp:HOST:PORT`` or ``SERIAL_DEVICE[:BAUD]``;
    ``mavlink`` takes a pymavlink connection string (``udpin:HOST:PORT``, ``udpout:…``, ``tcp:…``,
    ``/dev/…:BAUD``).
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(
            field_name, f"must be KIND[:ADDRESS] with KIND one of {', '.join(VEHICLE_KINDS)}, got {spec!r}"
        )
    kind, _, address = spec.strip().partition(":")
    if kind not in VEHICLE_KINDS:
        raise ConfigError(field_name, f"unknown vehicle kind {kind!r} in {spec!r} (one of {', '.join(VEHICLE_KINDS)})")
    if kind == "sim":
        if address:
            raise ConfigError(field_name, f"'sim' takes no address (the world process is the vehicle), got {spec!r}")
        return VehicleAddress("sim")
    if not address:
        raise ConfigError(field_name, f"{kind} needs an address, e.g. {_EXAMPLE[kind]}, got {spec!r}")
    if kind == "betaflight":
        _check_betaflight_address(address, field_name)
    return VehicleAddress(kind, address)


_EXAMPLE = {"betaflight": "betaflight:tcp:127.0.0.1:5761", "mavlink": "mavlink:udpin:0.0.0.0:14540"}


def _check_betaflight_address(address: str, field_name: str) -> None:
    if address.startswith("tcp:"):
        host, _, port = address[4:].rpartition(":")
        if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ConfigError(field_name, f"betaflight TCP address must be tcp:HOST:PORT, got {address!r}")
        return
    device, _, baud = address.partition(":")
    if not device.startswith("/"):
        raise ConfigError(
            field_name, f"betaflight address must be tcp:HOST:PORT or a serial device /dev/…[:BAUD], got {address!r}"
        )
    if baud and not (baud.isdigit() and 1200 <= int(baud) <= 4_000_000):
        raise ConfigError(field_name, f"serial baud rate must be 1200..4000000, got {baud!r}")


@dataclass(frozen=True)
class Telemetry:
    """What a flight controller reports, in rotorswarm's frames; a field it does not give is None.

    Parameters
    ----------
    received : float
        When this report was completed (``time.monotonic()`` of the agent's host, s).
    attitude : ndarray (3, 3) or None
        The flight controller's own attitude estimate, body FLU → world ENU.
    rates : ndarray (3,) or None
        Body rates from its gyro (rad/s, FLU).
    acceleration : ndarray (3,) or None
        Specific force from its accelerometer (m/s², FLU body frame; ≈ (0, 0, g) at rest).
    battery_v : float or None
        Battery voltage (V).
    motors : ndarray (M,) or None
        Motor outputs, each a fraction of full (0..1).
    armed : bool
        Whether the flight controller is armed.
    mode : str
        Its flight mode as it names it (``ACRO``, ``OFFBOARD``, ``HOLD``, ``LAND``, …).
    failsafe : bool
        Whether its own failsafe is active.
    """

    received: float
    attitude: np.ndarray | None = None
    rates: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    battery_v: float | None = None
    motors: np.ndarray | None = None
    armed: bool = False
    mode: str = ""
    failsafe: bool = False


@dataclass
class VehicleLink(ABC):
    """One vehicle's flight controller, as its agent sees it (see the module's contract).

    Parameters
    ----------
    address : VehicleAddress
        Where the flight controller is.
    bench : bool
        Bench mode: never arm or spin a motor; log what would have been sent (:attr:`bench_log`).

    Attributes
    ----------
    counters : dict of str to int
        Messages sent, received, malformed, late, per name; what the agent's summary reports.
    bench_log : list of dict
        Bench mode: each message that would have gone out (``t``, ``what``, and its fields).
    """

    kind: ClassVar[str] = ""
    lands_itself: ClassVar[bool] = True
    """Whether the flight controller lands by itself when told to (:meth:`land`): PX4 and ArduPilot do;
    Betaflight has no position and does not, so its agent flies it down (:mod:`rotorswarm.swarm.pilot`)."""

    address: VehicleAddress
    bench: bool = False
    counters: dict[str, int] = field(default_factory=dict)
    bench_log: list[dict[str, Any]] = field(default_factory=list)

    def count(self, what: str, k: int = 1) -> None:
        """Add ``k`` to counter ``what``."""
        self.counters[what] = self.counters.get(what, 0) + k

    def log_bench(self, t: float, what: str, **fields: Any) -> None:
        """Bench mode: record a message that was not sent."""
        self.count(f"bench {what}")
        if len(self.bench_log) < BENCH_LOG_MAX:
            self.bench_log.append({"t": round(float(t), 4), "what": what, **fields})

    @abstractmethod
    def open(self) -> None:
        """Connect; raise :class:`LinkError` naming the address if nothing answers."""

    @abstractmethod
    def check(self) -> list[str]:
        """What makes flying unsafe or impossible now (one line each; empty: ready)."""

    @abstractmethod
    def telemetry(self) -> Telemetry | None:
        """The newest report heard, or None before the first (never waits)."""

    @abstractmethod
    def send(self, t: float, thrust: float, attitude: np.ndarray, rate: np.ndarray, current: np.ndarray) -> None:
        """Hand over one attitude setpoint at agent time ``t`` (never waits for an answer).

        Parameters
        ----------
        t : float
            The sample's time (s, the swarm's clock).
        thrust : float
            Collective thrust (N).
        attitude : ndarray (3, 3)
            Reference attitude ``R_ref`` (body FLU → world ENU).
        rate : ndarray (3,)
            Reference body rates ``ω_ref`` (rad/s, FLU).
        current : ndarray (3, 3)
            The attitude the agent believes now (a rate-input link closes the attitude loop on it).
        """

    @abstractmethod
    def arm(self) -> None:
        """Arm (in bench mode: log, never arm)."""

    @abstractmethod
    def land(self) -> None:
        """Ask the flight controller to land by itself."""

    @abstractmethod
    def disarm(self) -> None:
        """Stop the motors now (the kill command)."""

    def forward_pose(self, t: float, position: np.ndarray, attitude: np.ndarray) -> None:  # noqa: B027
        """Pass a motion-capture pose (world ENU, body FLU → world) to the flight controller's estimator; the
        default does nothing (a flight controller that does not fuse external poses)."""

    @abstractmethod
    def close(self) -> None:
        """Release the connection (the flight controller's own failsafe applies from then on)."""


def finite_setpoint(thrust: float, attitude: np.ndarray, rate: np.ndarray) -> str | None:
    """Why a setpoint must not be sent (non-finite or negative thrust, an attitude that is not a rotation,
    non-finite rates), or None. Every link checks before it sends: a controller never emits a NaN command."""
    if not (isinstance(thrust, int | float | np.floating) and math.isfinite(thrust) and thrust >= 0.0):
        return f"thrust {thrust!r} is not a finite number >= 0"
    R = np.asarray(attitude, float)
    if R.shape != (3, 3) or not np.isfinite(R).all() or abs(float(np.linalg.det(R)) - 1.0) > 1e-3:
        return "attitude is not a rotation matrix"
    w = np.asarray(rate, float)
    if w.shape != (3,) or not np.isfinite(w).all():
        return "rates are not three finite numbers"
    return None
