"""MSP, Betaflight's configurator protocol, and its command-line interface over the same port.

MSP v1 frames: ``$M<`` + payload size (u8) + command (u8) + payload + XOR checksum of size, command
and payload; the reply starts ``$M>`` (``$M!`` for an error). A ``#`` sent on an MSP port enters the
CLI, which answers each line and prompts ``\\r\\n# ``; ``save`` stores the configuration and reboots
(the SITL process exits and must be started again).

Only what the bridge needs: :meth:`MspClient.status` (arming state and the named reasons arming is
refused, ``MSP_STATUS_EX``) and :meth:`MspClient.cli` (scripted configuration).
"""

from __future__ import annotations

import socket
import struct
import time
from dataclasses import dataclass

MSP_API_VERSION = 1
MSP_STATUS_EX = 150

ARMING_DISABLE_FLAG_NAMES = (
    "NOGYRO",
    "FAILSAFE",
    "RXLOSS",
    "NOT_DISARMED",
    "BOXFAILSAFE",
    "RUNAWAY",
    "CRASH",
    "THROTTLE",
    "ANGLE",
    "BOOTGRACE",
    "NOPREARM",
    "LOAD",
    "CALIB",
    "CLI",
    "CMS",
    "BST",
    "MSP",
    "PARALYZE",
    "GPS",
    "RESCUE_SW",
    "DSHOT_TELEM",
    "REBOOT_REQD",
    "DSHOT_BBANG",
    "NO_ACC_CAL",
    "MOTOR_PROTO",
    "FLIP_SWITCH",
    "ALT_HOLD_SW",
    "POS_HOLD_SW",
    "ARM_SWITCH",
)
"""Betaflight 4.6's ``armingDisableFlagNames`` (``fc/runtime_config.c``), bit 0 first."""


class MspError(RuntimeError):
    """The flight controller did not answer, or answered with an error frame."""


def encode_v1(command: int, payload: bytes = b"") -> bytes:
    """One MSP v1 request frame."""
    if not 0 <= command <= 255 or len(payload) > 255:
        raise ValueError(f"MSP v1 carries commands 0..255 and payloads up to 255 bytes, got {command}, {len(payload)}")
    body = bytes([len(payload), command]) + payload
    check = 0
    for b in body:
        check ^= b
    return b"$M<" + body + bytes([check])


def decode_v1(buf: bytes) -> tuple[int, bytes, int] | None:
    """``(command, payload, bytes used)`` of the first complete reply frame in ``buf``, or None if incomplete.

    Raises
    ------
    MspError
        On an error frame (``$M!``) or a bad checksum.
    """
    start = buf.find(b"$M")
    if start < 0 or len(buf) < start + 6:
        return None
    kind, size, cmd = buf[start + 2], buf[start + 3], buf[start + 4]
    end = start + 5 + size + 1
    if len(buf) < end:
        return None
    payload = buf[start + 5 : end - 1]
    check = size ^ cmd
    for b in payload:
        check ^= b
    if check != buf[end - 1]:
        raise MspError(f"MSP reply to command {cmd}: bad checksum")
    if kind == ord("!"):
        raise MspError(f"MSP command {cmd} refused by the flight controller")
    return cmd, payload, end


@dataclass(frozen=True)
class FcStatus:
    """What ``MSP_STATUS_EX`` says.

    Parameters
    ----------
    armed : bool
        The ARM mode is active (bit 0 of the flight-mode flags: ARM is always the first mode box).
    arming_disabled : tuple of str
        The reasons arming is refused now (Betaflight's names, e.g. ``RXLOSS``, ``THROTTLE``).
    cycle_time_us : int
        The PID loop's period (µs).
    """

    armed: bool
    arming_disabled: tuple[str, ...]
    cycle_time_us: int


class MspClient:
    """An MSP connection to a flight controller on TCP (the SITL's UART1 is TCP 5761).

    Parameters
    ----------
    host : str
        Address.
    port : int
        TCP port.
    timeout_s : float
        How long to wait for a reply.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 5761, timeout_s: float = 2.0) -> None:
        self.timeout_s = timeout_s
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self._buf = b""

    @staticmethod
    def connect(host: str = "127.0.0.1", port: int = 5761, timeout_s: float = 10.0) -> MspClient:
        """A connection that has answered ``MSP_API_VERSION``, retried until ``timeout_s`` (a booting SITL).

        Raises
        ------
        MspError
            If none answered in time.
        """
        deadline = time.monotonic() + timeout_s
        last: Exception | None = None
        while time.monotonic() < deadline:
            try:
                c = MspClient(host, port, timeout_s=1.0)
            except OSError as e:
                last = e
                time.sleep(0.1)
                continue
            try:
                c.request(MSP_API_VERSION)
                c.timeout_s = timeout_s
                c.sock.settimeout(timeout_s)
                return c
            except (MspError, OSError) as e:
                last = e
                c.close()
                time.sleep(0.2)
        raise MspError(f"no MSP answer on {host}:{port} within {timeout_s} s ({last})")

    def close(self) -> None:
        """Close the connection."""
        self.sock.close()

    def __enter__(self) -> MspClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, command: int, payload: bytes = b"") -> bytes:
        """Send one request and return its reply's payload."""
        self.sock.sendall(encode_v1(command, payload))
        deadline = time.monotonic() + self.timeout_s
        while True:
            got = decode_v1(self._buf)
            if got is not None:
                cmd, data, used = got
                self._buf = self._buf[used:]
                if cmd == command:
                    return data
                continue
            if time.monotonic() > deadline:
                raise MspError(f"no MSP reply to command {command} within {self.timeout_s} s")
            self._recv()

    def _recv(self) -> None:
        try:
            chunk = self.sock.recv(4096)
        except TimeoutError:
            return
        if not chunk:
            raise MspError("the flight controller closed the MSP connection")
        self._buf += chunk

    def status(self) -> FcStatus:
        """Arming state, the reasons arming is refused, and the loop period (``MSP_STATUS_EX``)."""
        d = self.request(MSP_STATUS_EX)
        cycle, _i2c, _sensors, modes = struct.unpack_from("<HHHI", d, 0)
        off = 6 + 4 + 1 + 2 + 1 + 1
        extra = d[off]
        off += 1 + extra
        count = d[off]
        (flags,) = struct.unpack_from("<I", d, off + 1)
        names = tuple(
            ARMING_DISABLE_FLAG_NAMES[i] if i < len(ARMING_DISABLE_FLAG_NAMES) else f"bit{i}"
            for i in range(count)
            if flags >> i & 1
        )
        return FcStatus(bool(modes & 1), names, cycle)

    def cli(self, commands: list[str], prompt_timeout_s: float = 3.0) -> str:
        """Enter the CLI, run ``commands`` one by one and return everything it printed.

        A command that ends the session (``save``, ``exit``: the firmware reboots) must come last; the
        connection is closed by the other side after it.
        """
        self.sock.sendall(b"#")
        out = [self._read_until(b"\r\n# ", prompt_timeout_s)]
        for c in commands:
            self.sock.sendall(c.encode() + b"\r\n")
            if c.split()[0] in ("save", "exit", "defaults"):
                out.append(self._read_until(b"Rebooting", prompt_timeout_s, eof_ok=True))
                break
            out.append(self._read_until(b"\r\n# ", prompt_timeout_s))
        return "".join(out)

    def _read_until(self, marker: bytes, timeout_s: float, eof_ok: bool = False) -> str:
        deadline = time.monotonic() + timeout_s
        while marker not in self._buf:
            if time.monotonic() > deadline:
                raise MspError(f"the CLI did not answer within {timeout_s} s (got {self._buf[-200:]!r})")
            try:
                self._recv()
            except (MspError, OSError):
                if eof_ok:
                    break
                raise
        i = self._buf.find(marker)
        i = len(self._buf) if i < 0 else i + len(marker)
        text, self._buf = self._buf[:i], self._buf[i:]
        return text.decode(errors="replace")


# -- the messages the vehicle link uses (rotorswarm.bridges.msp_link): codes, codecs, an incremental parser --
# Layouts read in Betaflight 4.6's src/main/msp/msp.c (mspCommonProcessOutCommand, mspProcessOutCommand,
# mspFcProcessInCommand) and msp_box.c; all little-endian.

MSP_FC_VARIANT = 2
MSP_FC_VERSION = 3
MSP_BOARD_INFO = 4
MSP_MODE_RANGES = 34
MSP_FEATURE_CONFIG = 36
MSP_RX_CONFIG = 44
MSP_RX_MAP = 64
MSP_RAW_IMU = 102
MSP_MOTOR = 104
MSP_RC = 105
MSP_ATTITUDE = 108
MSP_ANALOG = 110
MSP_RC_TUNING = 111
MSP_BOXNAMES = 116
MSP_BOXIDS = 119
MSP_BATTERY_STATE = 130
MSP_SET_RAW_RC = 200

MSP_NAMES = {
    MSP_API_VERSION: "MSP_API_VERSION",
    MSP_FC_VARIANT: "MSP_FC_VARIANT",
    MSP_FC_VERSION: "MSP_FC_VERSION",
    MSP_BOARD_INFO: "MSP_BOARD_INFO",
    MSP_MODE_RANGES: "MSP_MODE_RANGES",
    MSP_FEATURE_CONFIG: "MSP_FEATURE_CONFIG",
    MSP_RX_CONFIG: "MSP_RX_CONFIG",
    MSP_RX_MAP: "MSP_RX_MAP",
    MSP_RAW_IMU: "MSP_RAW_IMU",
    MSP_MOTOR: "MSP_MOTOR",
    MSP_RC: "MSP_RC",
    MSP_ATTITUDE: "MSP_ATTITUDE",
    MSP_ANALOG: "MSP_ANALOG",
    MSP_RC_TUNING: "MSP_RC_TUNING",
    MSP_BOXNAMES: "MSP_BOXNAMES",
    MSP_BOXIDS: "MSP_BOXIDS",
    MSP_BATTERY_STATE: "MSP_BATTERY_STATE",
    MSP_STATUS_EX: "MSP_STATUS_EX",
    MSP_SET_RAW_RC: "MSP_SET_RAW_RC",
}
"""Names of the message codes above (for counters and logs)."""

BOX_ARM = 0
"""Permanent id of the ARM mode box (``msp_box.c``)."""
BOX_MSP_OVERRIDE = 50
"""Permanent id of the ``MSP OVERRIDE`` mode box (``BOXMSPOVERRIDE``; offered only if
``msp_override_channels_mask`` is non-zero, and only when the firmware has ``USE_RX_MSP_OVERRIDE``)."""
FEATURE_RX_PPM = 1 << 0
FEATURE_RX_SERIAL = 1 << 3
FEATURE_RX_PARALLEL_PWM = 1 << 13
FEATURE_RX_MSP = 1 << 14
FEATURE_RX_SPI = 1 << 25
RATES_TYPE_NAMES = ("BETAFLIGHT", "RACEFLIGHT", "KISS", "ACTUAL", "QUICK")
"""``rates_type`` values (``fc/controlrate_profile.h``)."""
MAX_RC_CHANNELS = 18
"""``MAX_SUPPORTED_RC_CHANNEL_COUNT``: at most this many channels in one ``MSP_SET_RAW_RC``."""
MODE_RANGE_COUNT = 20
"""``MAX_MODE_ACTIVATION_CONDITION_COUNT``: entries in ``MSP_MODE_RANGES``."""
JUMBO_SIZE = 255
"""A v1 size byte of 255 announces a jumbo frame: the real payload size follows as u16."""


def _need(payload: bytes, n: int, what: str) -> None:
    if len(payload) < n:
        raise MspError(f"{what} payload of {len(payload)} bytes, need {n}")


def encode_set_raw_rc(channels: list[int] | tuple[int, ...]) -> bytes:
    """``MSP_SET_RAW_RC`` payload: one u16 per channel (µs), in the receiver's channel order.

    Betaflight sets channels not sent to 0 (read as ``rx_min_usec``); at most :data:`MAX_RC_CHANNELS`.

    Raises
    ------
    ValueError
        For more than :data:`MAX_RC_CHANNELS` channels or a value outside 0..65535.
    """
    if len(channels) > MAX_RC_CHANNELS:
        raise ValueError(f"MSP_SET_RAW_RC carries at most {MAX_RC_CHANNELS} channels, got {len(channels)}")
    return struct.pack(f"<{len(channels)}H", *(int(c) for c in channels))


def decode_u16_list(payload: bytes) -> tuple[int, ...]:
    """A payload of u16 values (``MSP_RC``: ``rcData`` in Betaflight's internal order roll, pitch, yaw,
    throttle, AUX1…; ``MSP_SET_RAW_RC``; ``MSP_MOTOR``: 8 motor outputs, 1000–2000, 0 = no motor)."""
    return struct.unpack(f"<{len(payload) // 2}H", payload[: len(payload) // 2 * 2])


def decode_api_version(payload: bytes) -> tuple[int, int, int]:
    """``MSP_API_VERSION``: (MSP protocol version, API major, API minor); Betaflight 4.6 says (0, 1, 47)."""
    _need(payload, 3, "MSP_API_VERSION")
    return payload[0], payload[1], payload[2]


def decode_fc_variant(payload: bytes) -> str:
    """``MSP_FC_VARIANT``: four letters, ``BTFL`` for Betaflight (``INAV``, ``EMUF``, …)."""
    _need(payload, 4, "MSP_FC_VARIANT")
    return payload[:4].decode("ascii", errors="replace")


def decode_fc_version(payload: bytes) -> tuple[int, int, int]:
    """``MSP_FC_VERSION``: (major, minor, patch)."""
    _need(payload, 3, "MSP_FC_VERSION")
    return payload[0], payload[1], payload[2]


@dataclass(frozen=True)
class BoardInfo:
    """``MSP_BOARD_INFO``.

    Parameters
    ----------
    board_id : str
        Four letters (``SITL`` for the simulator target).
    hardware_revision : int
        Board hardware revision (0 if not detected).
    target_name : str
        The firmware target (``SITL``, ``STM32F405``, …), "" if absent.
    board_name : str
        The board's name from its configuration ("" if unset).
    """

    board_id: str
    hardware_revision: int
    target_name: str = ""
    board_name: str = ""


def decode_board_info(payload: bytes) -> BoardInfo:
    """``MSP_BOARD_INFO``: board id (4 chars), hardware revision (u16), FC type (u8), capabilities (u8),
    then length-prefixed target name and board name (and more, ignored)."""
    _need(payload, 6, "MSP_BOARD_INFO")
    board = payload[:4].rstrip(b"\0").decode("ascii", errors="replace")
    (rev,) = struct.unpack_from("<H", payload, 4)
    names: list[str] = []
    off = 8
    for _ in range(2):
        if off >= len(payload):
            break
        n = payload[off]
        names.append(payload[off + 1 : off + 1 + n].decode("ascii", errors="replace"))
        off += 1 + n
    names += [""] * (2 - len(names))
    return BoardInfo(board, rev, names[0], names[1])


def decode_attitude(payload: bytes) -> tuple[float, float, float]:
    """``MSP_ATTITUDE``: Betaflight's Euler angles in degrees (roll, pitch, yaw).

    On the wire roll and pitch are int16 decidegrees and yaw is int16 whole degrees (0..359). Betaflight's
    frames (``flight/imu.c``): earth x north, y west, z up; body x forward, y left, z up; roll > 0 right
    wing down, pitch > 0 nose **down**, yaw the compass heading (clockwise from north).
    """
    _need(payload, 6, "MSP_ATTITUDE")
    roll, pitch, yaw = struct.unpack_from("<3h", payload)
    return roll / 10.0, pitch / 10.0, float(yaw)


@dataclass(frozen=True)
class RawImu:
    """``MSP_RAW_IMU`` as sent: raw sensor counts in Betaflight's body axes (x forward, y left, z up).

    Parameters
    ----------
    acc : tuple of int
        Accelerometer (``acc_1G`` counts per g: 2048 for most 16 g sensors, 256 on the SITL; ≈ +1 g on z at rest).
    gyro : tuple of int
        Gyro (``gyroRateDps`` — despite its name, counts: 16.4 per deg/s at the 2000 deg/s scale).
    mag : tuple of int
        Magnetometer counts.
    """

    acc: tuple[int, int, int]
    gyro: tuple[int, int, int]
    mag: tuple[int, int, int]


def decode_raw_imu(payload: bytes) -> RawImu:
    """``MSP_RAW_IMU``: nine int16, accelerometer, gyro, magnetometer."""
    _need(payload, 18, "MSP_RAW_IMU")
    v = struct.unpack_from("<9h", payload)
    return RawImu(v[0:3], v[3:6], v[6:9])


def decode_motor(payload: bytes) -> tuple[int, ...]:
    """``MSP_MOTOR``: eight u16 motor outputs (1000 = stopped, 2000 = full; 0 for a motor that is not there)."""
    _need(payload, 16, "MSP_MOTOR")
    return struct.unpack_from("<8H", payload)


@dataclass(frozen=True)
class Battery:
    """``MSP_BATTERY_STATE`` / ``MSP_ANALOG``.

    Parameters
    ----------
    voltage_v : float
        Battery voltage (V; 0.01 V steps on the wire).
    current_a : float
        Current (A; 0.01 A steps).
    mah_drawn : int
        Charge drawn (mAh).
    cells : int or None
        Cell count (0: no battery detected; None from ``MSP_ANALOG``, which does not say).
    state : int or None
        ``batteryState_e``: 0 OK, 1 WARNING, 2 CRITICAL, 3 NOT PRESENT, 4 INIT (None from ``MSP_ANALOG``).
    rssi : int or None
        RSSI (0..1023) from ``MSP_ANALOG``.
    """

    voltage_v: float
    current_a: float
    mah_drawn: int
    cells: int | None = None
    state: int | None = None
    rssi: int | None = None


def decode_battery_state(payload: bytes) -> Battery:
    """``MSP_BATTERY_STATE``: cells (u8), capacity (u16 mAh), voltage (u8, 0.1 V), drawn (u16 mAh),
    current (int16, 0.01 A), state (u8), voltage (u16, 0.01 V)."""
    _need(payload, 11, "MSP_BATTERY_STATE")
    cells, _capacity, _v01, mah, amps, state, v001 = struct.unpack_from("<BHBHhBH", payload)
    return Battery(v001 / 100.0, amps / 100.0, mah, cells, state)


def decode_analog(payload: bytes) -> Battery:
    """``MSP_ANALOG``: voltage (u8, 0.1 V), drawn (u16 mAh), RSSI (u16), current (int16, 0.01 A), voltage
    (u16, 0.01 V)."""
    _need(payload, 9, "MSP_ANALOG")
    _v01, mah, rssi, amps, v001 = struct.unpack_from("<BHHhH", payload)
    return Battery(v001 / 100.0, amps / 100.0, mah, rssi=rssi)


@dataclass(frozen=True)
class StatusEx:
    """``MSP_STATUS_EX`` in full (:class:`FcStatus` is the bridge's short form).

    Parameters
    ----------
    cycle_time_us : int
        PID loop period (µs).
    sensors : int
        Sensor bits (acc 1, baro 2, mag 4, GPS 8, rangefinder 16, gyro 32).
    mode_flags : int
        Active modes: bit k is the k-th box of ``MSP_BOXIDS`` / ``MSP_BOXNAMES`` (the box list's order).
    cpu_load_percent : float
        Average system load (%).
    arming_disable_flags : int
        Raw arming-disabled bits.
    arming_disabled : tuple of str
        Their names (:data:`ARMING_DISABLE_FLAG_NAMES`).
    reboot_required : bool
        A setting waits for a reboot.
    """

    cycle_time_us: int
    sensors: int
    mode_flags: int
    cpu_load_percent: float
    arming_disable_flags: int
    arming_disabled: tuple[str, ...]
    reboot_required: bool

    @property
    def armed(self) -> bool:
        """ARM is always the first box: bit 0 of the mode flags."""
        return bool(self.mode_flags & 1)


def decode_status_ex(payload: bytes) -> StatusEx:
    """``MSP_STATUS_EX``: cycle time (u16), I2C errors (u16), sensors (u16), the first 32 mode flags (u32),
    PID profile (u8), load (u16, 0.1 %), profile counts (2 u8), the count of further mode-flag bytes (u8) and
    those bytes, the arming-disable flag count (u8) and flags (u32), the configuration state (u8)."""
    _need(payload, 16, "MSP_STATUS_EX")
    cycle, _i2c, sensors, modes = struct.unpack_from("<HHHI", payload, 0)
    (load,) = struct.unpack_from("<H", payload, 11)
    extra = payload[15]
    _need(payload, 16 + extra + 5, "MSP_STATUS_EX")
    for i in range(extra):
        modes |= payload[16 + i] << (32 + 8 * i)
    off = 16 + extra
    count = payload[off]
    (flags,) = struct.unpack_from("<I", payload, off + 1)
    reboot = bool(payload[off + 5] & 1) if len(payload) > off + 5 else False
    names = tuple(
        ARMING_DISABLE_FLAG_NAMES[i] if i < len(ARMING_DISABLE_FLAG_NAMES) else f"bit{i}"
        for i in range(min(count, 32))
        if flags >> i & 1
    )
    return StatusEx(cycle, sensors, modes, load / 10.0, flags, names, reboot)


@dataclass(frozen=True)
class ModeRange:
    """One used entry of ``MSP_MODE_RANGES``: mode ``permanent_id`` is on while AUX channel ``aux_channel``
    (0 = AUX1) lies in [``start_us``, ``end_us``]."""

    permanent_id: int
    aux_channel: int
    start_us: int
    end_us: int

    def contains(self, value_us: float) -> bool:
        """Whether a channel value turns the mode on (Betaflight: ``start <= value < end``)."""
        return self.start_us <= value_us < self.end_us


def decode_mode_ranges(payload: bytes) -> tuple[ModeRange, ...]:
    """``MSP_MODE_RANGES``: 20 × (permanent id, AUX index, start step, end step), a step being 25 µs from
    900 µs; entries with ``start >= end`` are unused and left out."""
    out = []
    for i in range(len(payload) // 4):
        pid, aux, start, end = payload[4 * i : 4 * i + 4]
        if start < end:
            out.append(ModeRange(pid, aux, 900 + 25 * start, 900 + 25 * end))
    return tuple(out)


def decode_box_ids(payload: bytes) -> tuple[int, ...]:
    """``MSP_BOXIDS``: the permanent ids of the offered mode boxes (one page: at most 32)."""
    return tuple(payload)


def decode_box_names(payload: bytes) -> tuple[str, ...]:
    """``MSP_BOXNAMES``: the offered boxes' names, each followed by ``;`` (one page: at most 32)."""
    return tuple(n for n in payload.decode("ascii", errors="replace").split(";") if n)


@dataclass(frozen=True)
class RxConfig:
    """The start of ``MSP_RX_CONFIG``: serial receiver protocol and the stick and pulse limits (µs)."""

    serialrx_provider: int
    maxcheck: int
    midrc: int
    mincheck: int
    rx_min_usec: int
    rx_max_usec: int


def decode_rx_config(payload: bytes) -> RxConfig:
    """``MSP_RX_CONFIG``: provider (u8), maxcheck, midrc, mincheck (u16), spektrum bind (u8), rx_min_usec,
    rx_max_usec (u16), then more (ignored)."""
    _need(payload, 12, "MSP_RX_CONFIG")
    prov, maxc, mid, minc, _bind, lo, hi = struct.unpack_from("<BHHHBHH", payload)
    return RxConfig(prov, maxc, mid, minc, lo, hi)


def decode_rx_map(payload: bytes) -> tuple[int, ...]:
    """``MSP_RX_MAP``: for roll, pitch, yaw, throttle, AUX1–AUX4 the receiver channel that carries it
    (``rcmap``; the default ``AETR1234`` is 0, 1, 3, 2, 4, 5, 6, 7)."""
    _need(payload, 4, "MSP_RX_MAP")
    return tuple(payload)


def decode_feature_config(payload: bytes) -> int:
    """``MSP_FEATURE_CONFIG``: the enabled-feature bits (u32; :data:`FEATURE_RX_MSP`, …)."""
    _need(payload, 4, "MSP_FEATURE_CONFIG")
    return struct.unpack_from("<I", payload)[0]


@dataclass(frozen=True)
class RcTuning:
    """The rate profile from ``MSP_RC_TUNING`` (roll, pitch, yaw triples, the raw ×0.01 / ×10 values).

    Parameters
    ----------
    rc_rate : tuple of int
        ``rc_rate`` (ACTUAL rates: centre sensitivity in 10 deg/s).
    expo : tuple of int
        ``expo`` (%).
    srate : tuple of int
        ``srate`` (ACTUAL rates: maximum rate in 10 deg/s).
    rate_limit : tuple of int
        ``rate_limit`` (deg/s).
    rates_type : int
        Index into :data:`RATES_TYPE_NAMES` (3 = ACTUAL).
    thr_mid : int
        ``thr_mid`` (%).
    thr_expo : int
        ``thr_expo`` (%; 0 = linear throttle).
    """

    rc_rate: tuple[int, int, int]
    expo: tuple[int, int, int]
    srate: tuple[int, int, int]
    rate_limit: tuple[int, int, int]
    rates_type: int
    thr_mid: int
    thr_expo: int


def decode_rc_tuning(payload: bytes) -> RcTuning:
    """``MSP_RC_TUNING`` (API ≥ 1.43): rc_rate roll, expo roll, srate roll/pitch/yaw, 0, thr_mid, thr_expo,
    u16 0, expo yaw, rc_rate yaw, rc_rate pitch, expo pitch, throttle limit type and percent, rate limits
    (3 × u16), rates_type."""
    _need(payload, 23, "MSP_RC_TUNING")
    p = payload
    limits = struct.unpack_from("<3H", p, 16)
    return RcTuning(
        rc_rate=(p[0], p[12], p[11]),
        expo=(p[1], p[13], p[10]),
        srate=(p[2], p[3], p[4]),
        rate_limit=limits,
        rates_type=p[22],
        thr_mid=p[6],
        thr_expo=p[7],
    )


@dataclass(frozen=True)
class MspFrame:
    """One frame found by :class:`MspParser`: its direction (``<`` request, ``>`` reply, ``!`` error reply),
    command and payload."""

    direction: str
    command: int
    payload: bytes


class MspParser:
    """Incremental MSP v1 parser (jumbo frames too): feed it bytes as they arrive, take whole frames.

    Bytes outside a frame are skipped and counted (:attr:`garbage`); a frame whose checksum fails is
    dropped and counted (:attr:`malformed`) and the search resumes one byte after its start. Never raises.

    Parameters
    ----------
    directions : str
        The frame kinds to accept: ``"<"`` requests (a flight controller's side), ``">!"`` replies and error
        replies (the default, a client's side).
    max_payload : int
        Larger announced sizes are taken as corruption.
    """

    def __init__(self, directions: str = ">!", max_payload: int = 4096) -> None:
        self.directions = directions.encode()
        self.max_payload = max_payload
        self.buf = bytearray()
        self.garbage = 0
        self.malformed = 0

    def feed(self, data: bytes) -> list[MspFrame]:
        """Add ``data``; return the frames it completed, in order."""
        self.buf += data
        out: list[MspFrame] = []
        while True:
            start = self.buf.find(b"$M")
            if start < 0:
                keep = 1 if self.buf.endswith(b"$") else 0
                self.garbage += len(self.buf) - keep
                del self.buf[: len(self.buf) - keep]
                return out
            if start:
                self.garbage += start
                del self.buf[:start]
            if len(self.buf) < 5:
                return out
            kind, size, cmd = self.buf[2], self.buf[3], self.buf[4]
            head = 5
            if kind not in self.directions:
                self.garbage += 2
                del self.buf[:2]
                continue
            if size == JUMBO_SIZE:
                if len(self.buf) < 7:
                    return out
                size = self.buf[5] | self.buf[6] << 8
                head = 7
            if size > self.max_payload:
                self.malformed += 1
                del self.buf[:2]
                continue
            end = head + size + 1
            if len(self.buf) < end:
                return out
            check = 0
            for b in self.buf[3 : end - 1]:
                check ^= b
            if check != self.buf[end - 1]:
                self.malformed += 1
                del self.buf[:2]
                continue
            out.append(MspFrame(chr(kind), cmd, bytes(self.buf[head : end - 1])))
            del self.buf[:end]


def encode_reply_v1(command: int, payload: bytes = b"", error: bool = False) -> bytes:
    """A flight controller's MSP v1 reply frame (``$M>``, or ``$M!`` for an error); a jumbo frame for a
    payload of 255 bytes or more (for fakes and tests)."""
    if len(payload) >= JUMBO_SIZE:
        body = bytes([JUMBO_SIZE, command]) + struct.pack("<H", len(payload)) + payload
    else:
        body = bytes([len(payload), command]) + payload
    check = 0
    for b in body:
        check ^= b
    return (b"$M!" if error else b"$M>") + body + bytes([check])
