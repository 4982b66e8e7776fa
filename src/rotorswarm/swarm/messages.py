"""The swarm runtime's wire format: versioned, compact, checked.

Every message on the control path is little-endian binary (never JSON)::

    header  magic "RS" | version u8 | kind u8 | sender u16 | seq u32 | stamp f64 | sent f64 | nonce u32
    body    float64 × n (the layout of ``kind``, below)
    trailer CRC-32 of header + body, u32

``stamp`` is simulation time (the world's clock, s); ``sent`` is the sender's wall clock (s since the
epoch), used only to measure message age; ``nonce`` is drawn by each process when it starts, so a second
process with the same id, or a restarted one, can be told apart. Layouts (float64 fields):

=========  ==================  ========================================================================
kind       key (see transport)  body
=========  ==================  ========================================================================
SENSOR     world → agent i      position 3, velocity 3, attitude R 9 (row-major), angular velocity 3
                                (body), acceleration 3 (world, gravity removed), flown 1
                                (the stamp of the sample the command the vehicle flies
                                answered; −1: the autopilot's own, or none)              = 22
STATE      agent i → neighbours  position 3, velocity 3, mode 1, heard 1 (a bit mask of the
                                sender's linked agents it heard lately: swarm/hearing.py) = 8
MOTOR      agent i → world      rotor speed commands (rad/s) × M                          = M
SETPOINT   agent i → world      thrust 1 (N), attitude quaternion 4 (w, x, y, z; body to
           (the motor key)      world), body rates 3 (rad/s): autopilot mode               = 8
CONTROL    world → all          code 1 (1 start, 2 stop)                                  = 1
                                or code 3 (waiting: before the start, the world has not
                                heard agent i yet) and i                                  = 2
=========  ==================  ========================================================================

:func:`decode` checks the size first (more than :data:`MAX_MESSAGE_BYTES` is refused unread), then
rejects a wrong magic, an unknown schema version or kind, a truncated or over-long payload, a bad
checksum, non-finite or implausibly large numbers, a STATE whose mode is not a :class:`Mode` or whose
heard mask is not an integer in [0, 2**52), a CONTROL
code that is not start or stop, negative rotor speeds, and a SETPOINT with a negative thrust or a
quaternion whose norm is not within [0.5, 2] (one near 1 is normalised by :func:`split_setpoint`): each with a :class:`MessageError` whose
``reason`` is one short category (what receivers count) and whose text says the details.

:class:`ReplayWindow` is the receivers' per-sender sequence check ([swarm-safety] 3): from one process
(one nonce) the sequence number must rise, by at most ``window`` at a time; an older or repeated number is
"replayed/old", a far-future one is dropped *without* moving the window, so a forged 2³²−1 locks nobody
out; a new nonce (a restarted process) starts a new window once the old process has gone silent.
Authentication is Zenoh's (TLS and access
control), not this module's.

Operator commands and status reports are not on the control path; they are JSON (see
:mod:`rotorswarm.swarm.operator`).
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

SCHEMA_VERSION = 3  # 2 (2026-12-18): SENSOR carries the stamp of the command flown; 3: STATE its heard mask
MAGIC = b"RS"
_HEADER = struct.Struct("<2sBBHIddI")
_CRC = struct.Struct("<I")


class Kind(IntEnum):
    SENSOR = 1
    STATE = 2
    MOTOR = 3
    CONTROL = 4
    SETPOINT = 5


class Mode(IntEnum):
    """What an agent is doing (in STATE messages and status reports)."""

    STARTING = 0
    FLYING = 1
    HOLDING = 2  # a neighbour's or its own data are missing: hold position / hover
    LANDING = 3
    LANDED = 4


# Body lengths (None: variable, e.g. MOTOR has one value per rotor; a tuple: one of those, by the CONTROL code).
_BODY = {Kind.SENSOR: 22, Kind.STATE: 8, Kind.MOTOR: None, Kind.CONTROL: (1, 2), Kind.SETPOINT: 8}
MAX_ROTORS = 12
MAX_MESSAGE_BYTES = _HEADER.size + 8 * max(22, MAX_ROTORS) + _CRC.size  # the largest message (a SENSOR)
MAX_ABS = 1e6  # no number on the control path is this large (m, m/s, rad/s, s of world time)
STATE_MODE = 6  # index of the mode in a STATE body
STATE_HEARD = 7  # index of the heard mask (not bounded by MAX_ABS: a mask of up to 52 bits)
HEARD_LIMIT = float(1 << 52)
CONTROL_START, CONTROL_STOP, CONTROL_WAITING = 1, 2, 3
REPLAY_WINDOW = 1 << 16  # the largest sequence step a receiver follows (10 min of one agent's traffic)
# A new process under a sender's id is taken only after the one heard so far has been silent this long (s,
# wall time): a restart takes seconds (a process starts, loads and warms up), while a stall of the running
# process under load must not let a made-up nonce take over its vehicle.
RESTART_AFTER_S = 2.0


_MODE_VALUES = frozenset(float(m) for m in Mode)


class MessageError(ValueError):
    """A message that cannot be trusted; the text says why (it is logged, the message dropped), and
    ``reason`` is its category (``"oversized"``, ``"truncated"``, ``"checksum"``, …: what is counted)."""

    def __init__(self, text: str, reason: str) -> None:
        super().__init__(text)
        self.reason = reason


@dataclass(frozen=True)
class Message:
    kind: Kind
    sender: int
    seq: int
    stamp: float
    sent: float
    nonce: int
    body: np.ndarray


def _length_ok(kind: Kind, n: int) -> bool:
    """Whether a body of ``n`` numbers has a length ``kind`` can have (:data:`_BODY`)."""
    want = _BODY[kind]
    if want is None:
        return 1 <= n <= MAX_ROTORS
    return n in want if isinstance(want, tuple) else n == want


def encode(kind: Kind, sender: int, seq: int, stamp: float, sent: float, nonce: int, body: np.ndarray) -> bytes:
    body = np.ascontiguousarray(body, dtype="<f8").ravel()
    if not _length_ok(kind, len(body)):
        raise MessageError(f"{kind.name} carries {_BODY[kind]} numbers, got {len(body)}", "bad length")
    head = _HEADER.pack(MAGIC, SCHEMA_VERSION, int(kind), sender, seq & 0xFFFFFFFF, stamp, sent, nonce & 0xFFFFFFFF)
    data = head + body.tobytes()
    return data + _CRC.pack(zlib.crc32(data))


def decode(data: bytes) -> Message:
    """Parse and check one message; raise :class:`MessageError` with the reason if it is bad. The size is
    checked before anything is read or copied."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageError(f"oversized: {len(data)} bytes, no message is above {MAX_MESSAGE_BYTES}", "oversized")
    data = bytes(data)
    if len(data) < _HEADER.size + _CRC.size:
        raise MessageError(
            f"truncated: {len(data)} bytes, a header and checksum need {_HEADER.size + _CRC.size}", "truncated"
        )
    magic, version, kind, sender, seq, stamp, sent, nonce = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MessageError("not a rotorswarm message (wrong magic)", "bad magic")  # no bytes of it: one text
    if version != SCHEMA_VERSION:
        raise MessageError(
            f"schema version {version}, this build speaks version {SCHEMA_VERSION}", "unknown schema version"
        )
    try:
        kind = Kind(kind)
    except ValueError:
        raise MessageError(f"unknown message kind {kind}", "unknown kind") from None
    payload = len(data) - _HEADER.size - _CRC.size
    if payload % 8:
        raise MessageError(f"{kind.name}: body of {payload} bytes is not a whole number of float64", "bad length")
    n = payload // 8
    if not _length_ok(kind, n):
        want = _BODY[kind]
        expected = want if want is not None else f"1..{MAX_ROTORS}"
        raise MessageError(f"{kind.name}: {n} numbers, expected {expected}", "bad length")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if crc != zlib.crc32(data[: -_CRC.size]):
        raise MessageError(f"{kind.name} from {sender}: checksum mismatch (corrupted payload)", "checksum")
    body = np.frombuffer(data, dtype="<f8", count=n, offset=_HEADER.size).astype(float)
    bounded = body[:STATE_HEARD] if kind == Kind.STATE else body  # a STATE's mask is checked below
    # One vector test for the common case (NaN fails every comparison); the reason only when it fails.
    if not ((np.abs(bounded) <= MAX_ABS).all() and abs(stamp) <= MAX_ABS and math.isfinite(sent)):
        if not (np.isfinite(body).all() and math.isfinite(stamp) and math.isfinite(sent)):
            raise MessageError(f"{kind.name} from {sender}: non-finite numbers", "non-finite")
        raise MessageError(f"{kind.name} from {sender}: a number beyond {MAX_ABS:g}", "out of range")
    if kind == Kind.STATE:
        if float(body[STATE_MODE]) not in _MODE_VALUES:
            raise MessageError(
                f"STATE from {sender}: mode {float(body[STATE_MODE])!r} is not a known mode", "unknown mode"
            )
        heard = float(body[STATE_HEARD])
        if not math.isfinite(heard):
            raise MessageError(f"STATE from {sender}: non-finite numbers", "non-finite")
        if not (0.0 <= heard < HEARD_LIMIT and heard.is_integer()):
            raise MessageError(f"STATE from {sender}: heard mask {heard!r} is not an integer in [0, 2**52)", "bad mask")
    if kind == Kind.CONTROL:
        if body[0] not in (CONTROL_START, CONTROL_STOP, CONTROL_WAITING):
            raise MessageError(
                f"CONTROL from {sender}: code {float(body[0])!r} is not start, stop or waiting", "unknown code"
            )
        if n != (2 if body[0] == CONTROL_WAITING else 1):
            raise MessageError(f"CONTROL from {sender}: {n} numbers for code {int(body[0])}", "bad length")
        if n == 2 and not (float(body[1]).is_integer() and 0 <= body[1] <= 0xFFFF):
            raise MessageError(
                f"CONTROL from {sender}: waiting for {float(body[1])!r}, not an agent id", "out of range"
            )
    if kind == Kind.MOTOR and body.min() < 0:
        raise MessageError(f"MOTOR from {sender}: negative rotor speed", "out of range")
    if kind == Kind.SETPOINT:
        if body[0] < 0:
            raise MessageError(f"SETPOINT from {sender}: negative thrust", "out of range")
        q = float(np.sqrt(np.sum(body[1:5] ** 2)))
        if not 0.5 <= q <= 2.0:
            raise MessageError(f"SETPOINT from {sender}: attitude quaternion of norm {q:.3g}", "bad quaternion")
    return Message(kind, sender, seq, stamp, sent, nonce, body)


def mode_of(body: np.ndarray) -> Mode | None:
    """The :class:`Mode` a STATE body reports, or None if its value is not one (never raises)."""
    value = float(body[STATE_MODE])
    if not value.is_integer():
        return None
    try:
        return Mode(int(value))
    except ValueError:
        return None


def _who(msg: Message) -> str:
    return f"{msg.kind.name} from {msg.sender}"


class ReplayWindow:
    """Per-sender sequence numbers with a replay window ([swarm-safety] 3).

    For each sender id it keeps the nonce of the process last heard, the highest sequence number and stamp
    accepted from it, and the wall time it was accepted. A message from the same process is refused as
    ``"replayed/old"`` if its number is not above that one, ``"far-future"`` if it is more than ``window``
    above (and the window does not move: a forged 2³²−1 is dropped and the sender's next genuine message
    is still accepted), and ``"stamp goes back"`` if its stamp is older than the last one accepted.

    A new nonce is a restarted process and starts a new window, once the process heard so far has been
    silent for ``restart_after_s`` (wall time; a process that is still talking is not replaced:
    ``"second process"``), and — if ``max_regress`` is set — unless its stamp is more than that much older
    than the last one accepted from the id (``"old stamp"``: a replayed old message under a made-up nonce;
    a restarted agent's messages carry the world's current time).

    :meth:`check` looks without changing anything, :meth:`commit` records an accepted message, so that a
    message refused by a later check does not move the window. Not thread-safe: the owner serialises.
    """

    def __init__(
        self, window: int = REPLAY_WINDOW, max_regress: float | None = None, restart_after_s: float = RESTART_AFTER_S
    ) -> None:
        if window < 1:
            raise ValueError("window must be at least 1")
        self.window = window
        self.max_regress = max_regress
        self.restart_after_s = restart_after_s
        self._last: dict[int, tuple[int, int, float, float]] = {}  # sender → (nonce, seq, stamp, wall time)

    def check(self, msg: Message, now: float) -> tuple[str, str] | None:
        """None if ``msg`` may be taken at wall time ``now``, else (category, text)."""
        last = self._last.get(msg.sender)
        if last is None:
            return None
        nonce, seq, stamp, heard = last
        if msg.nonce != nonce:
            if now - heard < self.restart_after_s:
                return "second process", f"{_who(msg)}: another process (nonce {msg.nonce:08x}) while {nonce:08x} talks"
            if self.max_regress is not None and msg.stamp < stamp - self.max_regress:
                return (
                    "old stamp",
                    f"{_who(msg)}: new process with a stamp {stamp - msg.stamp:.2f} s older than the last",
                )
            return None
        if msg.seq <= seq:
            return "replayed/old", f"{_who(msg)}: sequence {msg.seq} not above {seq}"
        if msg.seq > seq + self.window:
            return "far-future", f"{_who(msg)}: sequence {msg.seq} beyond the window ({seq} + {self.window})"
        if msg.stamp < stamp - 1e-9:
            return "stamp goes back", f"{_who(msg)}: stamp {msg.stamp:.3f} s before the last {stamp:.3f} s"
        return None

    def commit(self, msg: Message, now: float) -> None:
        """Record ``msg`` as accepted at wall time ``now``."""
        self._last[msg.sender] = (msg.nonce, msg.seq, msg.stamp, now)

    def last_seq(self, sender: int) -> int | None:
        got = self._last.get(sender)
        return None if got is None else got[1]


def sensor_body(position, velocity, attitude, angular_velocity, acceleration, flown: float = -1.0) -> np.ndarray:
    """A SENSOR body. ``flown``: the stamp (simulation time) of the sample that the agent's command the
    vehicle flies at this instant answered; −1 when the vehicle's autopilot flies it (a hold, a descent) or
    no command came yet. It tells the agent its control loop's delay on the world's clock, on which it
    schedules its observer (:mod:`rotorswarm.control.delay_margin`)."""
    return np.concatenate(
        [
            np.ravel(position),
            np.ravel(velocity),
            np.ravel(attitude),
            np.ravel(angular_velocity),
            np.ravel(acceleration),
            [float(flown)],
        ]
    )


def state_body(position, velocity, mode: Mode, heard: int = 0) -> np.ndarray:
    """A STATE body: position, velocity, the sender's mode and the mask of its links it heard lately."""
    if not 0 <= heard < 1 << 52:
        raise MessageError(f"heard mask {heard} is not in [0, 2**52)", "bad mask")
    return np.concatenate([np.ravel(position), np.ravel(velocity), [float(mode), float(heard)]])


def heard_of(body: np.ndarray) -> int:
    """The heard mask of a STATE body (:func:`decode` has checked it is an integer in range)."""
    return int(body[STATE_HEARD])


def setpoint_body(thrust: float, attitude: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """A SETPOINT body: thrust (N), the attitude as a unit quaternion (w, x, y, z) and body rates (rad/s)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(attitude, float)).as_quat(scalar_first=True)
    return np.concatenate([[float(thrust)], q, np.ravel(rate)])


def split_setpoint(body: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(thrust, R, ω) from a SETPOINT body (the quaternion normalised: :func:`decode` has bounded its norm)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat(np.asarray(body[1:5], float), scalar_first=True).as_matrix()
    return float(body[0]), R, np.asarray(body[5:8], float)


def split_sensor(body: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(position, velocity, R, ω, acceleration) from a SENSOR body."""
    return body[0:3], body[3:6], body[6:15].reshape(3, 3), body[15:18], body[18:21]


def sensor_flown(body: np.ndarray) -> float | None:
    """The stamp of the sample answered by the command a SENSOR body's vehicle flies; None: not the agent's."""
    s = float(body[21])
    return s if s >= 0.0 else None
