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
                                (body), acceleration 3 (world, gravity removed)           = 21
STATE      agent i → neighbours  position 3, velocity 3, mode 1                            = 7
MOTOR      agent i → world      rotor speed commands (rad/s) × M                          = M
CONTROL    world → all          code 1 (1 start, 2 stop)                                  = 1
=========  ==================  ========================================================================

:func:`decode` rejects a wrong magic, an unknown schema version or kind, a truncated or over-long
payload, a bad checksum and non-finite numbers, each with a :class:`MessageError` that says which.
Operator commands and status reports are not on the control path; they are JSON (see
:mod:`rotorswarm.swarm.operator`).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

SCHEMA_VERSION = 1
MAGIC = b"RS"
_HEADER = struct.Struct("<2sBBHIddI")
_CRC = struct.Struct("<I")


class Kind(IntEnum):
    SENSOR = 1
    STATE = 2
    MOTOR = 3
    CONTROL = 4


class Mode(IntEnum):
    """What an agent is doing (in STATE messages and status reports)."""

    STARTING = 0
    FLYING = 1
    HOLDING = 2  # a neighbour's or its own data are missing: hold position / hover
    LANDING = 3
    LANDED = 4


# Fixed body lengths (None: variable, e.g. MOTOR has one value per rotor).
_BODY = {Kind.SENSOR: 21, Kind.STATE: 7, Kind.MOTOR: None, Kind.CONTROL: 1}
MAX_ROTORS = 12


class MessageError(ValueError):
    """A message that cannot be trusted; the text says why (it is logged, the message dropped)."""


@dataclass(frozen=True)
class Message:
    kind: Kind
    sender: int
    seq: int
    stamp: float
    sent: float
    nonce: int
    body: np.ndarray


def encode(kind: Kind, sender: int, seq: int, stamp: float, sent: float, nonce: int, body: np.ndarray) -> bytes:
    body = np.ascontiguousarray(body, dtype="<f8").ravel()
    n = _BODY[kind]
    if n is not None and len(body) != n:
        raise MessageError(f"{kind.name} carries {n} numbers, got {len(body)}")
    head = _HEADER.pack(MAGIC, SCHEMA_VERSION, int(kind), sender, seq & 0xFFFFFFFF, stamp, sent, nonce & 0xFFFFFFFF)
    data = head + body.tobytes()
    return data + _CRC.pack(zlib.crc32(data))


def decode(data: bytes) -> Message:
    """Parse and check one message; raise :class:`MessageError` with the reason if it is bad."""
    data = bytes(data)
    if len(data) < _HEADER.size + _CRC.size:
        raise MessageError(f"truncated: {len(data)} bytes, a header and checksum need {_HEADER.size + _CRC.size}")
    magic, version, kind, sender, seq, stamp, sent, nonce = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise MessageError(f"not a rotorswarm message (magic {magic!r})")
    if version != SCHEMA_VERSION:
        raise MessageError(f"schema version {version}, this build speaks version {SCHEMA_VERSION}")
    try:
        kind = Kind(kind)
    except ValueError:
        raise MessageError(f"unknown message kind {kind}") from None
    payload = len(data) - _HEADER.size - _CRC.size
    if payload % 8:
        raise MessageError(f"{kind.name}: body of {payload} bytes is not a whole number of float64")
    n = payload // 8
    want = _BODY[kind]
    if (want is not None and n != want) or (want is None and not 1 <= n <= MAX_ROTORS):
        raise MessageError(f"{kind.name}: {n} numbers, expected {want if want is not None else f'1..{MAX_ROTORS}'}")
    (crc,) = _CRC.unpack_from(data, len(data) - _CRC.size)
    if crc != zlib.crc32(data[: -_CRC.size]):
        raise MessageError(f"{kind.name} from {sender}: checksum mismatch (corrupted payload)")
    body = np.frombuffer(data, dtype="<f8", count=n, offset=_HEADER.size).astype(float)
    if not (np.isfinite(body).all() and np.isfinite(stamp)):
        raise MessageError(f"{kind.name} from {sender}: non-finite numbers")
    return Message(kind, sender, seq, stamp, sent, nonce, body)


def sensor_body(position, velocity, attitude, angular_velocity, acceleration) -> np.ndarray:
    return np.concatenate(
        [
            np.ravel(position),
            np.ravel(velocity),
            np.ravel(attitude),
            np.ravel(angular_velocity),
            np.ravel(acceleration),
        ]
    )


def state_body(position, velocity, mode: Mode) -> np.ndarray:
    """A STATE body: position, velocity and the sender's mode."""
    return np.concatenate([np.ravel(position), np.ravel(velocity), [float(mode)]])


def split_sensor(body: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(position, velocity, R, ω, acceleration) from a SENSOR body."""
    return body[0:3], body[3:6], body[6:15].reshape(3, 3), body[15:18], body[18:21]
