"""Betaflight SITL in the loop: rotorswarm is the simulator, Betaflight 4.6 the flight controller.

Betaflight's SITL target (``src/platform/SIMULATOR/sitl.c``) takes its sensors from a simulator and
hands back its motor outputs, all UDP on loopback:

* in on 9003, ``fdm_packet`` (18 doubles): timestamp (s), gyro (rad/s, FRD), accelerometer
  (``−f`` with ``f`` the specific force in FLU, as the ``betaflight`` package's own simulator sends it),
  attitude quaternion (w, x, y, z; NED world, FRD body), velocity (ENU, for the virtual GPS), position (longitude,
  latitude, altitude for the virtual GPS), pressure (Pa);
* in on 9004, ``rc_packet``: timestamp and 16 RC channels (1000–2000 µs);
* out on 9002, ``servo_packet``: four motor outputs in [0, 1], in the order FR, RL, FL, RR of the
  Betaflight motors 2, 3, 4, 1 (``pwmCompleteMotorUpdate``).

Clock: the SITL runs on its wall clock scaled by ``simRate``, the ratio of simulated to real time between
two consecutive ``fdm_packet`` (when they are < 20 ms apart); each ``fdm_packet`` releases one
``servo_packet``. There is no lockstep in the stock target (``SIMULATOR_GYROPID_SYNC`` is commented out
in ``target.h``): the PID loop free-runs. So the bridge runs the physics paced to the wall clock
(:class:`~rotorswarm.sim.clock.WallClock`, ``simRate`` ≈ 1) and measures the round trip
fdm → servo (the loop's latency, :attr:`BetaflightLoop.latency_s`).

The loop (:class:`BetaflightLoop`, a :class:`~rotorswarm.sim.runner.Simulation` ``command_source``):
at every exchange (500 Hz) rotorswarm's IMU measures the plant and the bridge sends it, reads the
motor outputs and turns them into rotor speeds (``Ω = Ω_max m``, :class:`~rotorswarm.bridges.frames.ThrustScale`).
At the outer rate (100 Hz, the rate of rotorswarm's own controller) rotorswarm's position law (GeoTrack's
desired force (2.16)–(2.18) on the estimate) gives a thrust vector, (2.17)–(2.19) the desired attitude
``R_d`` and its rate ``Ω_d``, and the attitude-to-rate law

    ω_c = RᵀR_d Ω_d − k_R e_R,   e_R = ½ vee(R_dᵀR − RᵀR_d)                      (2.22)

the body rates sent as roll, pitch and yaw sticks in Betaflight's acro (rate) mode with linear rates
(``rates_type = ACTUAL``, centre = maximum rate). The collective thrust ``T = f · R e3`` becomes the
throttle stick through the motor command ``m = √(T/T_max)`` and Betaflight's throttle → motor map,
measured on the armed SITL before take-off (:meth:`BetaflightLoop.calibrate`).

Arming and the configuration (mixer, rates, arm switch on AUX1) go through Betaflight's CLI over MSP
(:mod:`rotorswarm.bridges.msp`), scripted (:data:`SITL_CLI`). The SITL listens on all interfaces:
:class:`BetaflightSitl` refuses to start unless the process is in a network namespace of its own that
has only loopback (``unshare -rn``; :func:`private_netns_command`).
"""

from __future__ import annotations

import ctypes
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rotorswarm.bridges.firmware import SitlError, find_sitl
from rotorswarm.bridges.frames import ThrustScale, flu_to_frd, quaternion_ned_frd
from rotorswarm.bridges.msp import MspClient, MspError
from rotorswarm.control.base import Reference, StateEstimate
from rotorswarm.control.geotrack import GeoTrack
from rotorswarm.control.laws import rate_command
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import E3
from rotorswarm.sensing.imu import IMU
from rotorswarm.vehicle.airframe import Airframe
from rotorswarm.vehicle.dynamics import Multirotors

PORT_PWM, PORT_STATE, PORT_RC, PORT_MSP = 9002, 9003, 9004, 5761
RC_CHANNELS = 16
FDM = struct.Struct("<d3d3d4d3d3dd")  # 144 bytes, sitl.c fdm_packet
RC = struct.Struct(f"<d{RC_CHANNELS}H")  # 40 bytes, rc_packet
SERVO = struct.Struct("<4f")  # 16 bytes, servo_packet
# servo_packet index of Betaflight motor k (0-based): motor_speed[3] = motor 1, [0] = motor 2, [1] = 3, [2] = 4.
SERVO_INDEX_OF_MOTOR = (3, 0, 1, 2)
# Betaflight's QUADP mixer (flight/mixer_init.c): motor 1 REAR, 2 RIGHT, 3 LEFT, 4 FRONT, as body FLU directions.
QUADP_DIRECTIONS = np.array([[-1.0, 0.0], [0.0, -1.0], [0.0, 1.0], [1.0, 0.0]])
ORIGIN_LAT_LON = (47.397742, 8.545594)  # where the virtual GPS puts the world origin
SKIP_S = 0.021  # > the 20 ms beyond which sitl.c does not update its clock rate from two packets
# After this many unanswered exchanges in a row the bridge stops skipping, so that sitl.c measures its clock
# rate again from packets 2 ms apart. Skipping on every miss could lock a slowed SITL: a starved moment
# leaves sitl.c with a clock rate ≪ 1, its PID loop then answers too late, every exchange misses, every
# packet is stamped 23 ms after the last, and sitl.c never updates the rate again (modelled in
# tests/test_betaflight.py; CI's "arming disabled by CALIB" turned out to be the barometer, see arm_timeout_s).
RESYNC_AFTER_MISSES = 10


@dataclass(frozen=True)
class BetaflightConfig:
    """How the SITL is configured and flown.

    Parameters
    ----------
    max_rate_deg_s : float
        Body rate at full stick (deg/s), the same on every axis; the rates are linear (Betaflight's
        ACTUAL rates with centre sensitivity = maximum rate, no expo).
    k_R : tuple of float
        Gains of the attitude-to-rate law (1/s), roll, pitch, yaw.
    exchange_hz : float
        Rate of the fdm/servo exchange (Hz), at most the physics rate.
    outer_hz : float
        Rate of the position and attitude-to-rate loops and of the RC packets (Hz).
    reply_timeout_s : float
        How long one exchange waits for the servo packet before holding the last motor outputs (keep
        exchanges < 20 ms apart: the SITL only updates its clock rate from packets closer than that).
    extra_cli : tuple of str
        CLI lines run after :data:`SITL_CLI` (e.g. PID gains).
    start_timeout_s : float
        How long to wait for the SITL's MSP port and its CLI.
    arm_timeout_s : float
        How long to wait for it to arm. The SITL build always has a virtual barometer (``baroInit`` ignores
        ``baro_hardware``), and arming waits for its calibration (``CALIB``): 100 samples from a low-priority
        task that the 8 kHz gyro loop leaves a few runs a second, about 12 s here on an idle machine, longer
        on a busy one.
    """

    max_rate_deg_s: float = 1000.0
    k_R: tuple[float, float, float] = (4.0, 4.0, 1.5)
    exchange_hz: float = 500.0
    outer_hz: float = 100.0
    reply_timeout_s: float = 0.005
    extra_cli: tuple[str, ...] = ()
    start_timeout_s: float = 10.0
    arm_timeout_s: float = 45.0

    def __post_init__(self) -> None:
        names = ("max_rate_deg_s", "exchange_hz", "outer_hz", "reply_timeout_s", "start_timeout_s", "arm_timeout_s")
        for name in names:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"betaflight.{name}", f"must be a finite number > 0, got {v!r}")
        if not 10 <= self.max_rate_deg_s <= 1998:
            raise ConfigError(
                "betaflight.max_rate_deg_s", f"must lie in [10, 1998] (Betaflight's limit), got {self.max_rate_deg_s}"
            )
        if len(self.k_R) != 3 or not all(math.isfinite(k) and k > 0 for k in self.k_R):
            raise ConfigError("betaflight.k_R", f"must be three finite gains > 0, got {self.k_R!r}")
        if self.outer_hz > self.exchange_hz:
            raise ConfigError("betaflight.outer_hz", f"must not exceed exchange_hz ({self.exchange_hz:g})")

    def cli(self) -> list[str]:
        """The CLI script: :data:`SITL_CLI` with this configuration's rates, then :attr:`extra_cli`."""
        r = round(self.max_rate_deg_s / 10)
        rates = [f"set {ax}_{k} = {r}" for ax in ("roll", "pitch", "yaw") for k in ("rc_rate", "srate")]
        rates += [f"set {ax}_expo = 0" for ax in ("roll", "pitch", "yaw")]
        return [*SITL_CLI, *rates, *self.extra_cli]


SITL_CLI: tuple[str, ...] = (
    "mixer QUADP",  # rotorswarm's quadrotors are "+" (rotor 1 on +x)
    "aux 0 0 0 1700 2100 0 0",  # ARM on AUX1 high
    "set rates_type = ACTUAL",
    "set pwr_on_arm_grace = 0",
    "set throttle_boost = 0",  # the throttle stick is a thrust command: no high-pass boost
    "set small_angle = 180",  # may arm at any attitude (the vehicle arms in the air, frozen)
    # RC lost for 2 s -> Betaflight's failsafe (it drops the vehicle). Shorter, a loaded machine that stalls
    # the bridge for half a second (CPU starvation, not a lost radio) made the SITL disarm in the air.
    "set failsafe_delay = 20",
    # Runaway-takeoff prevention disarms when the PID sum saturates with the gyro turning soon after arming:
    # a stalled bridge (stale gyro, I-term winding) tripped it mid-hover. The bridge, not a pilot, flies here.
    "set runaway_takeoff_prevention = OFF",
    # Betaflight's default PIDs are for 5-inch racers; the QuadroXL (0.027 kg m², 10-inch) needs more gain,
    # and feed-forward off (the sticks move in 100 Hz steps). Chosen by flying the circle (docs/bridges.md).
    "set p_roll = 150",
    "set p_pitch = 150",
    "set i_roll = 120",
    "set i_pitch = 120",
    "set d_roll = 60",
    "set d_pitch = 60",
    "set p_yaw = 200",
    "set i_yaw = 100",
    "set f_roll = 0",
    "set f_pitch = 0",
    "set f_yaw = 0",
)
"""Betaflight configuration for the bridge (CLI lines), before ``save``."""


def _die_with_parent() -> None:
    """In the SITL's child process: have the kernel stop it if the bridge dies (Linux ``PR_SET_PDEATHSIG``)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    except OSError:
        pass


def last_log_line(path: Path) -> str:
    """The last non-empty line of a SITL's log (what a one-line error quotes), or ``(no output)``."""
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "(no output)"
    return lines[-1] if lines else "(no output)"


def in_private_netns() -> bool:
    """True if this process's network namespace has only the loopback interface."""
    try:
        names = [ln.split(":")[0].strip() for ln in Path("/proc/net/dev").read_text().splitlines()[2:]]
    except OSError:
        return False
    return names == ["lo"]


def private_netns_command(argv: list[str]) -> list[str]:
    """``argv`` wrapped to run in a new network namespace with loopback up (``unshare -rn``).

    Raises
    ------
    SitlError
        If ``unshare`` or ``ip`` is missing.
    """
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            raise SitlError(f"cannot isolate the Betaflight SITL: `{tool}` is not installed (util-linux, iproute2)")
    script = 'ip link set lo up && exec "$@"'
    flags = "-n" if os.geteuid() == 0 else "-rn"
    return ["unshare", flags, "sh", "-c", script, "sh", *argv]


class BetaflightSitl:
    """One SITL process in its own working directory (its ``eeprom.bin`` lives there).

    Parameters
    ----------
    config : BetaflightConfig
        The configuration written through the CLI by :meth:`start`.
    binary : Path, optional
        The SITL binary (default the cached build, :func:`~rotorswarm.bridges.firmware.find_sitl`).
    allow_shared_network : bool
        Start even if the network namespace has interfaces other than loopback (the SITL then listens
        on them); default False: refuse.

    Attributes
    ----------
    relaunches : int
        How many times the configured SITL had to be launched again because its PID loop stalled at boot.
    """

    def __init__(
        self, config: BetaflightConfig | None = None, binary: Path | None = None, allow_shared_network: bool = False
    ) -> None:
        self.config = config or BetaflightConfig()
        self.binary = Path(binary) if binary is not None else find_sitl()
        if not self.binary.is_file():
            raise SitlError(f"Betaflight SITL binary not found: {self.binary}")
        if not allow_shared_network and not in_private_netns():
            raise SitlError(
                "refusing to start the Betaflight SITL outside a private network namespace "
                "(it listens on all interfaces): run under `unshare -rn` (see private_netns_command)"
            )
        self.workdir = Path(tempfile.mkdtemp(prefix="rotorswarm-sitl-"))
        self.proc: subprocess.Popen | None = None
        self.cli_output = ""
        self.launches = 3
        self.relaunches = 0

    def _launch(self) -> None:
        log_path = self.workdir / "sitl.log"
        start = log_path.stat().st_size if log_path.exists() else 0
        self._log = log_path.open("ab")
        try:
            self.proc = subprocess.Popen(
                ["stdbuf", "-oL", str(self.binary), "127.0.0.1"],
                cwd=self.workdir,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                preexec_fn=_die_with_parent,
            )
        except OSError as e:
            raise SitlError(f"Betaflight SITL could not be started: {e}") from e
        deadline = time.monotonic() + self.config.start_timeout_s
        while True:
            if self.proc.poll() is not None:
                raise SitlError(
                    f"Betaflight SITL exited with status {self.proc.returncode} at start: {self._last_line()}"
                )
            # Wait for its own word that the MSP port is bound (a probing connection confuses its TCP serial).
            if f"bind port {PORT_MSP}".encode() in log_path.read_bytes()[start:]:
                time.sleep(0.3)
                return
            if time.monotonic() > deadline:
                raise SitlError(
                    f"Betaflight SITL did not open MSP on TCP {PORT_MSP} within {self.config.start_timeout_s} s: "
                    f"{self._last_line()}"
                )
            time.sleep(0.05)

    def _last_line(self) -> str:
        return last_log_line(self.workdir / "sitl.log")

    def start(self) -> None:
        """Start, write the configuration through the CLI and ``save`` (it reboots: exits), start again."""
        self._launch()
        try:
            with MspClient.connect(port=PORT_MSP, timeout_s=self.config.start_timeout_s) as msp:
                self.cli_output = msp.cli([*self.config.cli(), "save"])
        except (MspError, OSError) as e:
            self.stop()
            raise SitlError(f"Betaflight SITL configuration over its CLI failed: {e}") from e
        bad = [ln for ln in self.cli_output.splitlines() if "###ERROR" in ln or "Invalid" in ln]
        try:
            self.proc.wait(timeout=self.config.start_timeout_s)  # save reboots: the SITL exits
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if bad:
            self.stop()
            raise SitlError(f"Betaflight CLI refused a configuration line: {bad[0].strip()}")
        # Now and then the SITL's scheduler stalls at boot (its PID task never runs, MSP may not answer):
        # sitl.c's micros64() keeps unlocked static state that its threads update at once. Relaunch then.
        for _ in range(self.launches):
            self._launch()
            if self._pid_loop_running():
                self.relaunches = _
                return
            self._kill()
        self.stop()
        raise SitlError(
            f"Betaflight SITL's PID loop did not start in {self.launches} launches (scheduler stalled at boot)"
        )

    def _pid_loop_running(self, timeout_s: float = 3.0) -> bool:
        deadline = time.monotonic() + timeout_s
        try:
            with MspClient.connect(port=PORT_MSP, timeout_s=timeout_s) as msp:
                while time.monotonic() < deadline:
                    if msp.status().cycle_time_us > 0:
                        return True
                    time.sleep(0.1)
        except (MspError, OSError):
            return False
        return False

    def _kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc = None

    def stop(self) -> None:
        """Stop the process and remove its working directory."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=2)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None
        if getattr(self, "_log", None) is not None:
            self._log.close()
        if not os.environ.get("ROTORSWARM_KEEP_SITL_DIR"):
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> BetaflightSitl:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def rc_channels(
    rates_flu: np.ndarray, motor: float, armed: bool, max_rate_deg_s: float, throttle_map: tuple[float, float]
) -> list[int]:
    """RC channels (µs) for body rates ``rates_flu`` (rad/s, FLU), a motor command and the arm switch.

    Betaflight's internal axes are FLU with yaw stick reversed (``updateRcCommands``): roll and pitch
    sticks are ``1500 + 500 ω/ω_max`` of the FLU rates, yaw ``1500 − 500 r/ω_max``. The throttle stick
    comes from the motor command through the measured map ``m = a + b (ch − 1000)/1000``.
    """
    w = np.asarray(rates_flu, float)
    w = np.where(np.isfinite(w), w, 0.0)
    s = np.clip(w / np.deg2rad(max_rate_deg_s), -1.0, 1.0)
    a, b = throttle_map
    thr = (float(motor) - a) / b if math.isfinite(motor) else 0.0
    ch = [
        1500.0 + 500.0 * s[0],
        1500.0 + 500.0 * s[1],
        1000.0 + 1000.0 * min(max(thr, 0.0), 1.0),
        1500.0 - 500.0 * s[2],
    ]
    ch = [round(c) for c in ch] + [2000 if armed else 1000] + [1000] * (RC_CHANNELS - 5)
    # channel order AETR: roll, pitch, throttle, yaw, AUX1
    return [int(min(max(c, 1000), 2000)) for c in ch]


def pressure_at(altitude_m: float) -> float:
    """Standard-atmosphere pressure (Pa) at ``altitude_m`` above sea level."""
    return 101325.0 * (1.0 - 2.25577e-5 * altitude_m) ** 5.25588


def fdm_bytes(
    t: float,
    gyro_flu: np.ndarray,
    specific_force_flu: np.ndarray,
    R: np.ndarray,
    position: np.ndarray,
    velocity: np.ndarray,
) -> bytes:
    """One ``fdm_packet`` of the vehicle's state (rotorswarm frames in, Betaflight's conventions out).

    The attitude goes as the NED/FRD quaternion (:func:`~rotorswarm.bridges.frames.quaternion_ned_frd`): fed
    the ENU/FLU one, the SITL reports its pitch inverted and the ENU yaw instead of the heading
    (MSP_ATTITUDE, checked against the SITL in ``tests/test_msp_link.py``), and its angle mode — that of
    Betaflight's failsafe landing — levels on that. The rate (acro) loop uses the gyro only.
    """
    q = quaternion_ned_frd(R)
    lat0, lon0 = ORIGIN_LAT_LON
    lat = lat0 + math.degrees(position[1] / 6378137.0)
    lon = lon0 + math.degrees(position[0] / (6378137.0 * math.cos(math.radians(lat0))))
    return FDM.pack(
        t,
        *flu_to_frd(gyro_flu),
        *(-np.asarray(specific_force_flu, float)),
        *q,
        *velocity,
        lon,
        lat,
        float(position[2]),
        pressure_at(float(position[2])),
    )


class SitlLink:
    """The three UDP sockets of the simulator interface (loopback only)."""

    def __init__(self, host: str = "127.0.0.1") -> None:
        self.host = host
        self.tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rx.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.rx.bind((host, PORT_PWM))
        self.rx.setblocking(False)
        self.malformed = 0

    def send_rc(self, t: float, channels: list[int]) -> None:
        """Send one ``rc_packet``."""
        self.tx.sendto(RC.pack(t, *channels), (self.host, PORT_RC))

    def exchange(self, fdm: bytes, timeout_s: float) -> np.ndarray | None:
        """Send an ``fdm_packet`` and wait for the next ``servo_packet``: Betaflight motors 1–4, or None."""
        self.drain()
        self.tx.sendto(fdm, (self.host, PORT_STATE))
        deadline = time.perf_counter() + timeout_s
        while True:
            try:
                data = self.rx.recv(64)
            except BlockingIOError:
                if time.perf_counter() > deadline:
                    return None
                time.sleep(0.0)
                continue
            if len(data) != SERVO.size:
                self.malformed += 1
                continue
            m = np.array(SERVO.unpack(data), float)
            return m[list(SERVO_INDEX_OF_MOTOR)]

    def drain(self) -> None:
        """Drop servo packets that arrived since the last exchange."""
        while True:
            try:
                self.rx.recv(64)
            except BlockingIOError:
                return

    def close(self) -> None:
        """Close the sockets."""
        self.tx.close()
        self.rx.close()


def motor_to_rotor_order(airframe: Airframe) -> np.ndarray:
    """For each Betaflight QUADP motor (REAR, RIGHT, LEFT, FRONT), the index of the airframe's rotor there.

    Raises
    ------
    ConfigError
        ``airframe`` if it is not a "+" quadrotor (rotors on ±x and ±y).
    """
    p = airframe.rotor_positions[:, :2]
    if airframe.n_rotors != 4:
        raise ConfigError(
            "airframe", f"the Betaflight bridge flies quadrotors, {airframe.name} has {airframe.n_rotors} rotors"
        )
    d = p / np.linalg.norm(p, axis=1, keepdims=True)
    order = [int(np.argmax(d @ u)) for u in QUADP_DIRECTIONS]
    if sorted(order) != [0, 1, 2, 3] or min(float(d[o] @ u) for o, u in zip(order, QUADP_DIRECTIONS)) < 0.99:
        raise ConfigError("airframe", f"{airframe.name} is not a '+' quadrotor (Betaflight mixer QUADP)")
    return np.array(order)


@dataclass
class BetaflightLoop:
    """The bridge as a :class:`~rotorswarm.sim.runner.Simulation` ``command_source``.

    Parameters
    ----------
    position_law : GeoTrack
        rotorswarm's position law on the nominal model: its :meth:`~rotorswarm.control.geotrack.GeoTrack.attitude_reference`
        gives R_d, Ω_d and the thrust, :func:`~rotorswarm.control.laws.rate_command` the body rates.
    airframe : Airframe
        The flown airframe (rotor order, thrust scale).
    imu : IMU
        rotorswarm's IMU model, sampled at every exchange and sent to Betaflight.
    config : BetaflightConfig
        Rates and gains.
    link : SitlLink
        The UDP link to the SITL.
    plant : Multirotors, optional
        The simulated vehicle (set before the flight): what the IMU measures and the fdm packet carries.

    Attributes
    ----------
    latency_s : list of float
        Round-trip time of every exchange, fdm packet out → servo packet in (s).
    missed : int
        Exchanges without a servo packet in time (the last motor outputs were held).
    throttle_map : tuple of float
        ``(a, b)`` of the measured throttle → motor map ``m = a + b (ch − 1000)/1000``.
    msp : MspClient or None
        If set, Betaflight's status is read every 0.25 s of flight to catch a disarm in the air.
    disarmed_at : float or None
        Simulation time (s) at which Betaflight was first seen disarmed in flight.
    disarm_reasons : tuple of str
        Betaflight's arming-disabled flags then (e.g. ``FAILSAFE``, ``RUNAWAY``).
    log : dict of str to list
        ``t``, the body-rate command ``rates_cmd`` (FLU), ``motor`` outputs, ``channels``.
    """

    position_law: GeoTrack
    airframe: Airframe
    imu: IMU
    config: BetaflightConfig
    link: SitlLink
    plant: Multirotors | None = None
    latency_s: list[float] = field(default_factory=list)
    missed: int = 0
    throttle_map: tuple[float, float] = (0.0, 1.0)
    log: dict[str, list] = field(default_factory=lambda: {"t": [], "rates_cmd": [], "motor": [], "channels": []})

    def __post_init__(self) -> None:
        self.order = motor_to_rotor_order(self.airframe)
        self.scale = ThrustScale.of(self.airframe)
        self.t0 = time.monotonic()
        self.t_offset = 0.0
        self.motors = np.zeros(4)
        self.channels = rc_channels(np.zeros(3), 0.0, False, self.config.max_rate_deg_s, (0.0, 1.0))
        self._next_outer = 0.0
        self._next_status = 0.0
        self._skip = 0.0
        self._misses_in_row = 0
        self.k_R = np.asarray(self.config.k_R, float)
        self.msp: MspClient | None = None
        self.disarmed_at: float | None = None
        self.disarm_reasons: tuple[str, ...] = ()

    def _stamp_skip(self, replied: bool) -> float:
        """Seconds to add to the next packets' timestamps after an exchange that was (not) answered.

        An unanswered packet may still sit in the SITL's queue: if the next one reached it right behind,
        sitl.c would take their 2 ms over a few µs for its clock rate (simRate ≫ 1, its clock racing past
        the RC failsafe). Stamping the next packets :data:`SKIP_S` later makes it skip that update. After
        :data:`RESYNC_AFTER_MISSES` misses in a row the SITL is slowed, not bursting: no skip then, so its
        rate is measured again from packets 2 ms apart.
        """
        if replied:
            self._misses_in_row = 0
            return 0.0
        self._misses_in_row += 1
        return SKIP_S if self._misses_in_row <= RESYNC_AFTER_MISSES else 0.0

    # -- before the flight: arm and measure the throttle map on the frozen vehicle ----------------
    def _still(
        self, state: tuple[np.ndarray, np.ndarray, np.ndarray], seconds: float, channels: list[int]
    ) -> list[np.ndarray]:
        """Exchange at the exchange rate for ``seconds`` of wall time with the vehicle held still."""
        R, pos, vel = state
        f = R.T @ (self.position_law.model.gravity * E3)
        period = 1.0 / self.config.exchange_hz
        out = []
        end = time.monotonic() + seconds
        k = 0
        while time.monotonic() < end:
            t = time.monotonic() - self.t0
            if k % max(1, round(self.config.exchange_hz / self.config.outer_hz)) == 0:
                self.link.send_rc(t, channels)
            m = self.link.exchange(fdm_bytes(t + self._skip, np.zeros(3), f, R, pos, vel), self.config.reply_timeout_s)
            if m is not None:
                out.append(m)
            self._skip += self._stamp_skip(m is not None)
            k += 1
            time.sleep(max(0.0, period - (time.monotonic() - self.t0 - t)))
        return out

    def arm(self, msp: MspClient, state: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """Stream the still vehicle and RC with the arm switch off, then on, until Betaflight is armed.

        Raises
        ------
        SitlError
            If it does not arm within ``arm_timeout_s``, naming Betaflight's reasons.
        """
        cfg = self.config
        off = rc_channels(np.zeros(3), 0.0, False, cfg.max_rate_deg_s, (0.0, 1.0))
        on = rc_channels(np.zeros(3), 0.0, True, cfg.max_rate_deg_s, (0.0, 1.0))
        on[2] = off[2] = 1000
        # The SITL's first fdm packet only starts its clock, and the second sets its rate against an unset
        # previous wall time (sitl.c updateState): a rate of ~0 that freezes its scheduler until a packet
        # arrives < 20 ms after the one before. So three packets go out 2 ms apart before any exchange.
        R, pos, vel = state
        f = R.T @ (self.position_law.model.gravity * E3)
        for _ in range(3):
            self.link.drain()
            self.link.tx.sendto(
                fdm_bytes(time.monotonic() - self.t0, np.zeros(3), f, R, pos, vel), (self.link.host, PORT_STATE)
            )
            time.sleep(0.002)
        deadline = time.monotonic() + cfg.arm_timeout_s
        st = None
        while time.monotonic() < deadline:  # wait for the gyro and barometer calibrations and RX to settle
            self._still(state, 0.2, off)
            st = msp.status()
            if set(st.arming_disabled) <= {"ARM_SWITCH"}:
                break
        while time.monotonic() < deadline:
            self._still(state, 0.1, on)
            st = msp.status()
            if st.armed:
                return
        reasons = ", ".join(st.arming_disabled) if st is not None else "no status"
        raise SitlError(f"Betaflight SITL did not arm within {cfg.arm_timeout_s} s: arming disabled by {reasons}")

    def calibrate(
        self, state: tuple[np.ndarray, np.ndarray, np.ndarray], sticks: tuple[float, ...] = (0.3, 0.5, 0.7)
    ) -> None:
        """Measure Betaflight's throttle → motor map on the armed, frozen vehicle (a least-squares line)."""
        xs, ys = [], []
        for u in sticks:
            ch = rc_channels(np.zeros(3), 0.0, True, self.config.max_rate_deg_s, (0.0, 1.0))
            ch[2] = round(1000 + 1000 * u)
            ms = self._still(state, 0.25, ch)[-20:]
            if len(ms) < 5:
                raise SitlError("Betaflight SITL sent no motor outputs while armed (calibration)")
            xs.append((ch[2] - 1000) / 1000.0)
            ys.append(float(np.mean(ms)))
        b, a = np.polyfit(xs, ys, 1)
        if not (b > 0.1 and math.isfinite(a)):
            raise SitlError(f"Betaflight's throttle → motor map is not increasing (slope {b:.3f}): check the mixer")
        self.throttle_map = (float(a), float(b))
        self.t_offset = time.monotonic() - self.t0 + self._skip

    # -- the flight ------------------------------------------------------------------------------
    def outer(self, est: StateEstimate, ref: Reference) -> tuple[np.ndarray, float]:
        """Body-rate command (FLU, rad/s) and motor command of rotorswarm's position and attitude-to-rate laws."""
        Rd, Wd, _, thrust = self.position_law.attitude_reference(est, ref)
        w = rate_command(est.attitude, Rd, Wd, self.k_R)
        return w[0], float(self.scale.motor_command(float(thrust[0])))

    def __call__(self, t: float, est: StateEstimate, ref: Reference) -> np.ndarray:
        """One exchange at simulation time ``t``: rotor speeds (1, 4) from Betaflight's motor outputs."""
        p = self.plant
        ts = self.t_offset + t
        if t + 1e-9 >= self._next_outer:
            rates, motor = self.outer(est, ref)
            self.channels = rc_channels(rates, motor, True, self.config.max_rate_deg_s, self.throttle_map)
            self.link.send_rc(ts, self.channels)
            self._next_outer += 1.0 / self.config.outer_hz
            self.log["t"].append(t)
            self.log["rates_cmd"].append(rates)
            self.log["channels"].append(self.channels)
            self.log["motor"].append(self.motors.copy())
        if self.msp is not None and self.disarmed_at is None and t + 1e-9 >= self._next_status:
            self._next_status = t + 0.25
            st = self.msp.status()
            if not st.armed:  # Betaflight disarmed in flight: when, and its reasons
                self.disarmed_at, self.disarm_reasons = t, st.arming_disabled
        gyro, accel = self.imu.measure(p.angular_velocity, p.acceleration, p.attitude)
        pkt = fdm_bytes(ts, gyro[0], accel[0], p.attitude[0], p.position[0], p.velocity[0])
        t_send = time.perf_counter()
        m = self.link.exchange(pkt, self.config.reply_timeout_s)
        self.t_offset += self._stamp_skip(m is not None)
        if m is None:
            self.missed += 1
        else:
            self.latency_s.append(time.perf_counter() - t_send)
            self.motors = m
        rotor = np.empty(4)
        rotor[self.order] = self.scale.rotor_speed(self.motors)
        return rotor[None, :]
