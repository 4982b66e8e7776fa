"""A NatNet server: rigid-body poses streamed the way OptiTrack Motive streams them.

A simulated world (or a replay) can stand in for a motion-capture room: :class:`NatNetServer` answers
the requests a NatNet client makes on the command port and streams ``NAT_FRAMEOFDATA`` packets, so
that unmodified OptiTrack clients read rotorswarm's poses. It is checked against two independent
clients: libmotioncapture's ``optitrack`` backend (PyPI ``motioncapture`` 1.1, also what
:func:`rotorswarm.sensing.mocap_source.open_mocap` wraps) and the pure-Python ``natnet`` 0.3.0 package.
Pure Python (``socket``, ``struct``); no dependency.

Protocol, as those clients implement it (all integers little-endian; every packet is a 4-byte header
``uint16 message id, uint16 payload bytes`` and then the payload, one packet per UDP datagram):

* **Command port** (UDP, default 1510): the client sends ``NAT_CONNECT`` (0) and the server answers from
  the same port with ``NAT_SERVERINFO`` (1): ``char[256]`` application name, ``uint8[4]`` application
  version, ``uint8[4]`` NatNet version, then (NatNet 3+) ``uint64`` high-resolution clock frequency,
  ``uint16`` data port, ``uint8`` multicast flag and ``uint8[4]`` multicast group (283 bytes in all).
  libmotioncapture takes the data port, the multicast flag and the group from there; ``natnet`` reads
  only the name and versions. ``NAT_REQUEST_MODELDEF`` (4; libmotioncapture sends no payload,
  ``natnet`` one NUL byte; a 4-byte payload is read as a mask of description types, bit 1 = rigid
  bodies, which Motive 3.1 is reported to want) is answered with ``NAT_MODELDEF``
  (5): ``int32`` dataset count, then per dataset ``int32`` type (1 = rigid body), from NatNet 4.1 an
  ``int32`` byte count, and the rigid-body description: NUL-terminated name, ``int32`` streaming id,
  ``int32`` parent id (−1), ``float32[3]`` offset (0: libmotioncapture *adds* the offset to every
  streamed position), from NatNet 3.0 ``int32`` marker count (0). This is the only place names travel:
  frames carry the streaming id. ``NAT_KEEPALIVE`` (10), sent by unicast clients, and
  ``NAT_REQUEST_FRAMEOFDATA`` (6, answered with the latest frame) are honoured too; any other message
  id gets ``NAT_UNRECOGNIZED_REQUEST`` (100).
* **Data** (default port 1511): ``NAT_FRAMEOFDATA`` (7): ``int32`` frame number; marker sets (0);
  legacy unlabeled markers (0); rigid bodies: ``int32`` id, ``float32`` x, y, z, ``float32`` qx, qy, qz,
  qw, ``float32`` mean marker error, ``int16`` flags (bit 0: tracked in this frame); skeletons (0);
  from NatNet 4.1 assets (0); labeled markers (0); force plates (0); devices (0); then ``uint32``
  timecode and sub-timecode, ``float64`` timestamp (s), three ``uint64`` high-resolution stamps
  (camera mid-exposure, data received, transmit; here all the frame's timestamp in clock ticks),
  ``int16`` frame flags (bit 1: tracked models changed) and an ``int32`` end-of-data tag (0). Each
  "(0)" is an ``int32`` count of zero; from NatNet 4.1 every count is followed by an ``int32`` byte
  count of its section.
* **Multicast** (Motive's default and what libmotioncapture 1.1 expects): frames go to the group
  (default 239.255.42.99) at the data port. libmotioncapture binds ``0.0.0.0:data_port`` and joins
  the group on its ``interface_ip`` option (default ``0.0.0.0``, which on a machine with a network
  interface joins on *that* interface: give ``interface_ip=127.0.0.1`` on loopback); ``natnet``
  binds ``group:data_port`` and joins on its ``local_ip_address``. The server sends from
  ``host`` with ``IP_MULTICAST_IF=host``, loop-back on and TTL ``multicast_ttl``, so on 127.0.0.1 the
  stream never leaves the loopback interface.
* **Unicast** (``multicast_group=None``): Motive streams to the address a client's ``NAT_CONNECT``
  came from, from its command port, and drops clients that fall silent; ``natnet`` (with
  ``use_multicast=False``) therefore reads frames on its command socket and sends ``NAT_KEEPALIVE``
  continually. This server does the same: an address that sent ``NAT_CONNECT`` or ``NAT_KEEPALIVE``
  gets frames from ``unicast_holdoff_s`` after its last ``NAT_CONNECT`` (so that its handshake replies
  are not interleaved with frames) until ``unicast_timeout_s`` after it was last heard.
  libmotioncapture 1.1 in unicast mode reads its command socket only during the handshake (a frame
  that arrives there instead of the model definitions leaves every name empty) and then listens on
  ``0.0.0.0:data_port`` without sending a keep-alive, so it cannot be reached this way (nor, in unicast,
  by Motive); ``extra_destinations``
  sends every frame to fixed ``(host, port)`` pairs as well, e.g. ``("127.0.0.1", data_port)``.

Versions: NatNet 3.0, 3.1, 4.0 and 4.1 are encoded (default 4.1, Motive 3.1's); both clients read each
of them (``tests/test_natnet.py``).

Axes: rotorswarm's world is z up (x, y horizontal) and ``R`` maps body to world. Motive streams Y up by
default and Z up when its streaming "Up Axis" is set to Z; libmotioncapture passes positions and the
quaternion through untouched (``Eigen::Quaternionf(qw, qx, qy, qz)``, plus the description offset,
which is 0 here), so with ``up_axis="z"`` (default) a pose round-trips exactly (to float32) to
rotorswarm's frame: ``p`` as it is and ``q = quaternion(R)`` sent as ``qx, qy, qz, qw``. With
``up_axis="y"`` the server emulates Motive's Y-up stream: ``p_Y = C p``, ``R_Y = C R Cᵀ`` with
``C = [[1, 0, 0], [0, 0, 1], [0, −1, 0]]`` (x kept, Y-up's y is z, Y-up's z is −y), so a body aligned with
the world still streams the identity quaternion; :func:`from_y_up` undoes it.

Lost bodies: a body named in ``rigid_bodies`` but absent from a :meth:`NatNetServer.publish` call is
lost in that frame. With ``lost_bodies="untracked"`` (default, what Motive does) it is sent with the
tracking flag clear and a zero pose (libmotioncapture then leaves it out of ``rigidBodies``; ``natnet``
reports ``tracking_valid=False``); with ``"omit"`` it is not sent at all.

Robustness: the serving thread reads at most :data:`MAX_REQUEST_BYTES` per datagram; a request that is
shorter than its header, whose declared length disagrees with its size, or that is larger is counted
(:attr:`NatNetServerStats.malformed`, ``.oversized``) and ignored. Replies are rate-limited
(``reply_rate_hz``; a flood of requests cannot turn the server into an amplifier), the unicast table is
bounded (``max_clients``), and no exception leaves the serving thread (it is counted in
``.internal_errors``).
"""

from __future__ import annotations

import ipaddress
import math
import socket
import struct
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from rotorswarm.errors import ConfigError

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

DATASET_MARKERSET = 0
DATASET_RIGIDBODY = 1

SUPPORTED_VERSIONS: tuple[tuple[int, int], ...] = ((3, 0), (3, 1), (4, 0), (4, 1))
"""NatNet versions :class:`NatNetServer` encodes (major, minor)."""
DEFAULT_MULTICAST_GROUP = "239.255.42.99"
"""Motive's default multicast group."""
MAX_REQUEST_BYTES = 1024
"""A longer datagram on the command port is counted as oversized and ignored."""
MAX_PACKET_BYTES = 65503
"""The largest packet a NatNet client reads (libmotioncapture's ``MAX_PACKETSIZE``)."""
MAX_NAME_BYTES = 255
"""Rigid-body and application names: libmotioncapture copies them into ``char[256]``."""
MAX_RIGID_BODIES = 1024
CLOCK_HZ = 1_000_000_000
"""High-resolution clock frequency announced in ``NAT_SERVERINFO`` (ticks of 1 ns)."""

Y_UP_FROM_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""``C``: rotorswarm's z-up world → Motive's Y-up world (``p_Y = C p``, ``R_Y = C R Cᵀ``)."""

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_RB_TRACKED = 0x01
_FRAME_MODELS_CHANGED = 0x02


def _section(count: int, body: bytes, sized: bool) -> bytes:
    """A frame or description section: ``int32`` count [, ``int32`` byte count], then its bytes."""
    if sized:
        return struct.pack("<ii", count, len(body)) + body
    return _I32.pack(count) + body


def _packet(message_id: int, payload: bytes) -> bytes:
    return _HEADER.pack(message_id, len(payload)) + payload


def _name_bytes(name: Any, what: str, field_name: str) -> bytes:
    if not isinstance(name, str) or not name:
        raise ConfigError(field_name, f"{what} must be a non-empty string, got {name!r}")
    raw = name.encode("utf-8")
    if b"\0" in raw or len(raw) > MAX_NAME_BYTES:
        raise ConfigError(field_name, f"{what} {name!r} must have no NUL and at most {MAX_NAME_BYTES} UTF-8 bytes")
    return raw


def quaternion_xyzw(R: Any) -> tuple[float, float, float, float]:
    """The unit quaternion ``(x, y, z, w)``, ``w ≥ 0``, of a rotation matrix (Shepperd's method).

    Parameters
    ----------
    R : array_like, (3, 3)
        A rotation matrix (body → world).

    Returns
    -------
    tuple of float
        ``(qx, qy, qz, qw)``, NatNet's order, Hamilton convention: ``R(q) v`` rotates a body vector
        into the world.
    """
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = R
    tr = a00 + a11 + a22
    if tr >= a00 and tr >= a11 and tr >= a22:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        w, x, y, z = 0.25 * s, (a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s
    elif a00 >= a11 and a00 >= a22:
        s = 2.0 * math.sqrt(max(1.0 + a00 - a11 - a22, 0.0))
        w, x, y, z = (a21 - a12) / s, 0.25 * s, (a01 + a10) / s, (a02 + a20) / s
    elif a11 >= a22:
        s = 2.0 * math.sqrt(max(1.0 + a11 - a00 - a22, 0.0))
        w, x, y, z = (a02 - a20) / s, (a01 + a10) / s, 0.25 * s, (a12 + a21) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + a22 - a00 - a11, 0.0))
        w, x, y, z = (a10 - a01) / s, (a02 + a20) / s, (a12 + a21) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return x / n, y / n, z / n, w / n


def rotation_from_xyzw(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """The rotation matrix (3, 3) of a quaternion in NatNet's order ``(x, y, z, w)`` (normalised first)."""
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    x, y, z, w = qx / n, qy / n, qz / n, qw / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def from_y_up(position: Any, R: Any) -> tuple[np.ndarray, np.ndarray]:
    """A pose streamed Y up (Motive's default) → rotorswarm's z-up world: ``Cᵀ p``, ``Cᵀ R C``."""
    C = Y_UP_FROM_Z_UP
    return C.T @ np.asarray(position, float), C.T @ np.asarray(R, float) @ C


@dataclass
class NatNetServerStats:
    """Counters of a :class:`NatNetServer` (a snapshot: :meth:`NatNetServer.stats`).

    Attributes
    ----------
    requests : int
        Well-formed requests received on the command port.
    malformed : int
        Datagrams shorter than a header or whose declared payload length disagrees with their size.
    oversized : int
        Datagrams longer than :data:`MAX_REQUEST_BYTES`.
    unrecognized : int
        Well-formed requests with a message id the server does not serve (answered with
        ``NAT_UNRECOGNIZED_REQUEST``).
    rate_limited : int
        Replies not sent because ``reply_rate_hz`` was exceeded.
    clients_refused : int
        Unicast registrations refused because ``max_clients`` addresses were registered.
    internal_errors : int
        Exceptions caught in the serving thread (none is expected).
    frames : int
        Frames published.
    datagrams_sent : int
        Frame datagrams handed to the kernel (one per destination).
    send_errors : int
        Failed sends (frames and replies).
    """

    requests: int = 0
    malformed: int = 0
    oversized: int = 0
    unrecognized: int = 0
    rate_limited: int = 0
    clients_refused: int = 0
    internal_errors: int = 0
    frames: int = 0
    datagrams_sent: int = 0
    send_errors: int = 0

    @property
    def ignored(self) -> int:
        """Datagrams dropped unread: malformed plus oversized."""
        return self.malformed + self.oversized


@dataclass
class _Client:
    last_heard: float
    stream_from: float


class NatNetServer:
    """Stream rigid-body poses as OptiTrack Motive does (NatNet over UDP); see the module docstring.

    The command socket is bound at construction and a daemon thread answers requests until
    :meth:`close`; :meth:`publish` encodes and sends one frame from the caller's thread (calls from
    several threads are serialised).

    Parameters
    ----------
    rigid_bodies : mapping of str to int
        Rigid-body name → NatNet streaming id (unique, ``0 ≤ id < 2³¹``). Names are what the clients
        report (non-empty, no NUL, at most 255 UTF-8 bytes).
    host : str
        IPv4 address to bind the command socket to and send from (default loopback).
    command_port : int
        Command port (Motive: 1510); 0 picks a free one (see :attr:`command_port`).
    data_port : int
        Port frames are sent to (Motive: 1511), announced in ``NAT_SERVERINFO``.
    multicast_group : str or None
        IPv4 multicast group for frames (Motive's default 239.255.42.99); ``None`` streams unicast to
        registered clients (module docstring).
    natnet_version : tuple of int
        ``(major, minor)``, one of :data:`SUPPORTED_VERSIONS`.
    up_axis : {"z", "y"}
        Axes of the stream: ``"z"`` sends rotorswarm's frame as it is; ``"y"`` emulates Motive's Y-up.
    lost_bodies : {"untracked", "omit"}
        What a frame carries for a body absent from :meth:`publish`'s poses.
    extra_destinations : iterable of (str, int)
        Fixed ``(IPv4 address, port)`` pairs that get every frame as well.
    multicast_ttl : int
        TTL of multicast frames (1: the local network only).
    app_name : str
        Application name announced in ``NAT_SERVERINFO``.
    app_version : tuple of int
        Application version announced (4 bytes; Motive 3.1 → ``(3, 1, 0, 0)``).
    unicast_timeout_s : float
        A unicast client silent for this long gets no more frames.
    unicast_holdoff_s : float
        Frames to a unicast client start this long after its last ``NAT_CONNECT``.
    max_clients : int
        Unicast clients registered at once.
    reply_rate_hz : float
        Replies per second (burst of the same size divided by 5, at least 20).
    """

    def __init__(
        self,
        rigid_bodies: Mapping[str, int],
        host: str = "127.0.0.1",
        command_port: int = 1510,
        data_port: int = 1511,
        multicast_group: str | None = DEFAULT_MULTICAST_GROUP,
        *,
        natnet_version: tuple[int, int] = (4, 1),
        up_axis: str = "z",
        lost_bodies: str = "untracked",
        extra_destinations: Iterable[tuple[str, int]] = (),
        multicast_ttl: int = 1,
        app_name: str = "Motive",
        app_version: tuple[int, int, int, int] = (3, 1, 0, 0),
        unicast_timeout_s: float = 3.0,
        unicast_holdoff_s: float = 0.25,
        max_clients: int = 32,
        reply_rate_hz: float = 500.0,
    ) -> None:
        self._bodies = self._check_bodies(rigid_bodies)
        self.host = _ipv4(host, "natnet.host")
        self.data_port = _port(data_port, "natnet.data_port", allow_zero=False)
        _port(command_port, "natnet.command_port", allow_zero=True)
        if multicast_group is not None:
            group = _ipv4(multicast_group, "natnet.multicast_group")
            if not ipaddress.IPv4Address(group).is_multicast:
                raise ConfigError("natnet.multicast_group", f"{group} is not a multicast address (224.0.0.0/4)")
            multicast_group = group
        self.multicast_group = multicast_group
        version = tuple(natnet_version)
        if version not in SUPPORTED_VERSIONS:
            raise ConfigError("natnet.natnet_version", f"{natnet_version!r} is not one of {list(SUPPORTED_VERSIONS)}")
        self.natnet_version: tuple[int, int] = version  # type: ignore[assignment]
        if up_axis not in ("z", "y"):
            raise ConfigError("natnet.up_axis", f"must be 'z' or 'y', got {up_axis!r}")
        self.up_axis = up_axis
        if lost_bodies not in ("untracked", "omit"):
            raise ConfigError("natnet.lost_bodies", f"must be 'untracked' or 'omit', got {lost_bodies!r}")
        self.lost_bodies = lost_bodies
        self.extra_destinations = [
            (_ipv4(h, "natnet.extra_destinations"), _port(p, "natnet.extra_destinations", allow_zero=False))
            for h, p in extra_destinations
        ]
        if not (isinstance(multicast_ttl, int) and 0 <= multicast_ttl <= 255):
            raise ConfigError("natnet.multicast_ttl", f"must be an integer in [0, 255], got {multicast_ttl!r}")
        app = _name_bytes(app_name, "application name", "natnet.app_name")
        if len(app_version) != 4 or not all(isinstance(v, int) and 0 <= v <= 255 for v in app_version):
            raise ConfigError("natnet.app_version", f"must be 4 integers in [0, 255], got {app_version!r}")
        for name, value in (
            ("unicast_timeout_s", unicast_timeout_s),
            ("unicast_holdoff_s", unicast_holdoff_s),
            ("reply_rate_hz", reply_rate_hz),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"natnet.{name}", f"must be finite and >= 0, got {value!r}")
        if not (isinstance(max_clients, int) and max_clients >= 0):
            raise ConfigError("natnet.max_clients", f"must be an integer >= 0, got {max_clients!r}")
        self.unicast_timeout_s = float(unicast_timeout_s)
        self.unicast_holdoff_s = float(unicast_holdoff_s)
        self.max_clients = max_clients
        self._reply_rate = float(reply_rate_hz)
        self._burst = max(20.0, self._reply_rate / 5.0)
        self._tokens = self._burst
        self._tokens_at = time.monotonic()

        self._sized = self.natnet_version >= (4, 1)
        self._server_info = self._encode_server_info(app, tuple(app_version))
        self._modeldef_all = self._encode_modeldef(True)
        self._modeldef_none = self._encode_modeldef(False)
        if len(self._modeldef_all) > MAX_PACKET_BYTES:
            raise ConfigError(
                "natnet.rigid_bodies", f"the model definitions take {len(self._modeldef_all)} bytes, more than a packet"
            )
        self._rb_structs: dict[int, struct.Struct] = {}
        self._tail = self._encode_tail_sections()
        self._last_tracked: frozenset[str] | None = None
        self._last_frame: bytes | None = None

        self._stats = NatNetServerStats()
        self._lock = threading.Lock()
        self._clients: dict[tuple[str, int], _Client] = {}
        self._closed = threading.Event()
        self._publish_lock = threading.Lock()

        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._cmd.bind((self.host, command_port))
            self._cmd.settimeout(0.1)
            self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._data.bind((self.host, 0))
            if self.multicast_group is not None:
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.host))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, multicast_ttl)
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        except OSError as exc:
            self._cmd.close()
            raise ConfigError("natnet.command_port", f"cannot bind {self.host}:{command_port}: {exc}") from exc
        self.command_port: int = self._cmd.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, name=f"natnet-{self.command_port}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ configuration

    @staticmethod
    def _check_bodies(rigid_bodies: Mapping[str, int]) -> dict[str, tuple[int, bytes]]:
        if not isinstance(rigid_bodies, Mapping) or not rigid_bodies:
            raise ConfigError("natnet.rigid_bodies", "must be a non-empty mapping of name → streaming id")
        if len(rigid_bodies) > MAX_RIGID_BODIES:
            raise ConfigError("natnet.rigid_bodies", f"at most {MAX_RIGID_BODIES} bodies, got {len(rigid_bodies)}")
        out: dict[str, tuple[int, bytes]] = {}
        seen: dict[int, str] = {}
        for name, sid in rigid_bodies.items():
            raw = _name_bytes(name, "rigid-body name", "natnet.rigid_bodies")
            if isinstance(sid, bool) or not isinstance(sid, int | np.integer) or not 0 <= int(sid) < 2**31:
                raise ConfigError("natnet.rigid_bodies", f"streaming id of {name!r} must be an integer in [0, 2³¹)")
            if int(sid) in seen:
                raise ConfigError("natnet.rigid_bodies", f"{name!r} and {seen[int(sid)]!r} share streaming id {sid}")
            seen[int(sid)] = name
            out[name] = (int(sid), raw)
        return out

    @property
    def rigid_bodies(self) -> dict[str, int]:
        """Name → streaming id, as given."""
        return {name: sid for name, (sid, _) in self._bodies.items()}

    def _encode_server_info(self, app: bytes, app_version: tuple[int, ...]) -> bytes:
        group = socket.inet_aton(self.multicast_group) if self.multicast_group else b"\0\0\0\0"
        payload = (
            app.ljust(256, b"\0")
            + bytes(app_version)
            + bytes((*self.natnet_version, 0, 0))
            + struct.pack("<QHB", CLOCK_HZ, self.data_port, 1 if self.multicast_group else 0)
            + group
        )
        return _packet(NAT_SERVERINFO, payload)

    def _encode_modeldef(self, rigid_bodies: bool) -> bytes:
        datasets = []
        if rigid_bodies:
            for sid, raw in self._bodies.values():
                desc = raw + b"\0" + struct.pack("<ii3f", sid, -1, 0.0, 0.0, 0.0)
                if self.natnet_version >= (3, 0):
                    desc += _I32.pack(0)  # markers: none (NatNet 4 would list positions, labels and names)
                head = struct.pack("<ii", DATASET_RIGIDBODY, len(desc)) if self._sized else _I32.pack(DATASET_RIGIDBODY)
                datasets.append(head + desc)
        return _packet(NAT_MODELDEF, _I32.pack(len(datasets)) + b"".join(datasets))

    def _encode_tail_sections(self) -> bytes:
        """The empty sections after the rigid bodies, up to the frame suffix."""
        sized = self._sized
        out = _section(0, b"", sized)  # skeletons (2.1+)
        if self.natnet_version >= (4, 1):
            out += _section(0, b"", sized)  # assets (4.1+)
        out += _section(0, b"", sized)  # labeled markers (2.3+)
        out += _section(0, b"", sized)  # force plates (2.9+)
        out += _section(0, b"", sized)  # devices (2.11+)
        return out

    # ------------------------------------------------------------------ streaming

    def publish(self, frame_number: int, timestamp_s: float, poses: Mapping[str, tuple[Any, Any]]) -> int:
        """Encode and send one frame of rigid-body poses.

        Parameters
        ----------
        frame_number : int
            The frame's number (``0 ≤ n < 2³¹``), as a client reports it.
        timestamp_s : float
            The frame's time (s, finite, ≥ 0): the suffix timestamp and the high-resolution stamps.
        poses : mapping of str to (position, R)
            Name → (position (3,) in metres in rotorswarm's z-up world, rotation matrix (3, 3) body →
            world). A body of ``rigid_bodies`` that is absent is lost in this frame (``lost_bodies``).

        Returns
        -------
        int
            Datagrams sent (one per destination; failures are counted in :meth:`stats`).

        Raises
        ------
        ConfigError
            ``natnet.poses`` for an unknown name or a pose that is not finite, not (3,) / (3, 3), or
            whose matrix is not a rotation (``|RᵀR − I| > 1e-6`` or ``det R < 0``);
            ``natnet.frame_number`` / ``natnet.timestamp_s`` for values out of range.
        """
        if self._closed.is_set():
            raise ConfigError("natnet.publish", "the server is closed")
        if isinstance(frame_number, bool) or not isinstance(frame_number, int | np.integer):
            raise ConfigError("natnet.frame_number", f"must be an integer, got {frame_number!r}")
        if not 0 <= frame_number < 2**31:
            raise ConfigError("natnet.frame_number", f"must be in [0, 2³¹), got {frame_number}")
        t = float(timestamp_s)
        if not (math.isfinite(t) and t >= 0.0):
            raise ConfigError("natnet.timestamp_s", f"must be finite and >= 0, got {timestamp_s!r}")
        unknown = [name for name in poses if name not in self._bodies]
        if unknown:
            raise ConfigError("natnet.poses", f"unknown rigid bodies {sorted(map(str, unknown))}")
        with self._publish_lock:
            return self._publish(frame_number, t, poses)

    def _publish(self, frame_number: int, t: float, poses: Mapping[str, tuple[Any, Any]]) -> int:

        values: list[float | int] = []
        count = 0
        for name, (sid, _) in self._bodies.items():
            pose = poses.get(name)
            if pose is None:
                if self.lost_bodies == "omit":
                    continue
                values += (sid, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0)
            else:
                p, q = self._convert(name, pose)
                values += (sid, *p, *q, 0.0, _RB_TRACKED)
            count += 1
        rb_struct = self._rb_structs.get(count)
        if rb_struct is None:
            rb_struct = self._rb_structs[count] = struct.Struct("<" + "i3f4ffh" * count)
        bodies = rb_struct.pack(*values)

        tracked = frozenset(poses)
        params = _FRAME_MODELS_CHANGED if tracked != self._last_tracked else 0
        self._last_tracked = tracked
        sized = self._sized
        ticks = round(t * CLOCK_HZ)
        payload = b"".join(
            (
                _I32.pack(frame_number),
                _section(0, b"", sized),  # marker sets
                _section(0, b"", sized),  # legacy unlabeled markers
                _section(count, bodies, sized),
                self._tail,
                struct.pack("<IIdQQQhi", 0, 0, t, ticks, ticks, ticks, params, 0),
            )
        )
        packet = _packet(NAT_FRAMEOFDATA, payload)
        self._last_frame = packet
        return self._send_frame(packet)

    def _convert(self, name: str, pose: tuple[Any, Any]) -> tuple[tuple[float, ...], tuple[float, ...]]:
        try:
            position, R = pose
            p = np.asarray(position, dtype=float)
            m = np.asarray(R, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigError("natnet.poses", f"{name!r}: a pose is (position (3,), R (3, 3)): {exc}") from None
        if p.shape != (3,) or m.shape != (3, 3):
            raise ConfigError("natnet.poses", f"{name!r}: position must be (3,) and R (3, 3), got {p.shape}, {m.shape}")
        x, y, z = p.tolist()
        rows = m.tolist()
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = rows
        if not all(map(math.isfinite, (x, y, z, a00, a01, a02, a10, a11, a12, a20, a21, a22))):
            raise ConfigError("natnet.poses", f"{name!r}: pose is not finite")
        # RᵀR = I (columns orthonormal) and det R = +1 (third column = first × second), in plain floats:
        # numpy's per-call overhead would be most of the frame's cost
        err = max(
            abs(a00 * a00 + a10 * a10 + a20 * a20 - 1.0),
            abs(a01 * a01 + a11 * a11 + a21 * a21 - 1.0),
            abs(a02 * a02 + a12 * a12 + a22 * a22 - 1.0),
            abs(a00 * a01 + a10 * a11 + a20 * a21),
            abs(a00 * a02 + a10 * a12 + a20 * a22),
            abs(a01 * a02 + a11 * a12 + a21 * a22),
        )
        det = a00 * (a11 * a22 - a12 * a21) - a01 * (a10 * a22 - a12 * a20) + a02 * (a10 * a21 - a11 * a20)
        if err > 1e-6 or det < 0:
            raise ConfigError("natnet.poses", f"{name!r}: R is not a rotation (|RᵀR − I| = {err:.2e}, det = {det:.3g})")
        qx, qy, qz, qw = quaternion_xyzw(rows)
        if self.up_axis == "y":  # p_Y = C p; the vector part of q turns the same way (R_Y = C R Cᵀ)
            return (x, z, -y), (qx, qz, -qy, qw)
        return (x, y, z), (qx, qy, qz, qw)

    def _send_frame(self, packet: bytes) -> int:
        destinations: list[tuple[socket.socket, tuple[str, int]]] = []
        if self.multicast_group is not None:
            destinations.append((self._data, (self.multicast_group, self.data_port)))
        else:
            now = time.monotonic()
            with self._lock:
                for addr, client in list(self._clients.items()):
                    if now - client.last_heard > self.unicast_timeout_s:
                        del self._clients[addr]
                    elif now >= client.stream_from:
                        destinations.append((self._cmd, addr))
        destinations += [(self._data, addr) for addr in self.extra_destinations]
        sent = errors = 0
        for sock, addr in destinations:
            try:
                sock.sendto(packet, addr)
                sent += 1
            except OSError:
                errors += 1
        with self._lock:
            self._stats.frames += 1
            self._stats.datagrams_sent += sent
            self._stats.send_errors += errors
        return sent

    # ------------------------------------------------------------------ serving

    def stats(self) -> NatNetServerStats:
        """A snapshot of the counters."""
        with self._lock:
            return NatNetServerStats(**{f.name: getattr(self._stats, f.name) for f in fields(NatNetServerStats)})

    def clients(self) -> list[tuple[str, int]]:
        """Unicast clients registered now (address, port)."""
        with self._lock:
            return list(self._clients)

    def _count(self, name: str) -> None:
        with self._lock:
            setattr(self._stats, name, getattr(self._stats, name) + 1)

    def _serve(self) -> None:
        buf = bytearray(MAX_REQUEST_BYTES + 1)
        view = memoryview(buf)
        while not self._closed.is_set():
            try:
                n, addr = self._cmd.recvfrom_into(buf)
            except TimeoutError:
                continue
            except OSError:
                if self._closed.is_set():
                    return
                self._count("internal_errors")
                time.sleep(0.01)
                continue
            try:
                self._handle(bytes(view[:n]), addr)
            except Exception:  # the serving thread must survive anything a request does
                self._count("internal_errors")

    def _handle(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(data) > MAX_REQUEST_BYTES:
            self._count("oversized")
            return
        if len(data) < _HEADER.size:
            self._count("malformed")
            return
        message_id, size = _HEADER.unpack_from(data)
        payload = data[_HEADER.size :]
        if size != len(payload):
            self._count("malformed")
            return
        self._count("requests")
        if message_id == NAT_CONNECT:
            self._register(addr, connect=True)
            self._reply(self._server_info, addr)
        elif message_id == NAT_KEEPALIVE:
            self._register(addr, connect=False)
        elif message_id == NAT_REQUEST_MODELDEF:
            self._touch(addr)
            wants_bodies = True
            if len(payload) == 4:  # Motive 3.1 clients send a mask of description types (bit 1: rigid bodies)
                wants_bodies = bool(_I32.unpack(payload)[0] & (1 << DATASET_RIGIDBODY))
            self._reply(self._modeldef_all if wants_bodies else self._modeldef_none, addr)
        elif message_id == NAT_REQUEST_FRAMEOFDATA:
            self._touch(addr)
            frame = self._last_frame
            if frame is not None:
                self._reply(frame, addr)
        elif message_id == NAT_DISCONNECT:
            with self._lock:
                self._clients.pop(addr, None)
        else:
            self._count("unrecognized")
            self._reply(_packet(NAT_UNRECOGNIZED_REQUEST, b""), addr)

    def _register(self, addr: tuple[str, int], connect: bool) -> None:
        if self.multicast_group is not None:
            return
        now = time.monotonic()
        with self._lock:
            client = self._clients.get(addr)
            if client is None:
                if len(self._clients) >= self.max_clients:  # forget the silent ones first
                    for old in [a for a, c in self._clients.items() if now - c.last_heard > self.unicast_timeout_s]:
                        del self._clients[old]
                if len(self._clients) >= self.max_clients:
                    self._stats.clients_refused += 1
                    return
                hold = self.unicast_holdoff_s if connect else 0.0
                self._clients[addr] = _Client(last_heard=now, stream_from=now + hold)
                return
            client.last_heard = now
            if connect:
                client.stream_from = now + self.unicast_holdoff_s

    def _touch(self, addr: tuple[str, int]) -> None:
        with self._lock:
            client = self._clients.get(addr)
            if client is not None:
                client.last_heard = time.monotonic()

    def _reply(self, packet: bytes, addr: tuple[str, int]) -> None:
        now = time.monotonic()
        with self._lock:
            self._tokens = min(self._burst, self._tokens + (now - self._tokens_at) * self._reply_rate)
            self._tokens_at = now
            if self._tokens < 1.0:
                self._stats.rate_limited += 1
                return
            self._tokens -= 1.0
        try:
            self._cmd.sendto(packet, addr)
        except OSError:
            self._count("send_errors")

    def close(self) -> None:
        """Stop the serving thread and close the sockets (idempotent)."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._thread.join(timeout=2.0)
        self._cmd.close()
        self._data.close()

    def __enter__(self) -> NatNetServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ipv4(value: Any, field_name: str) -> str:
    try:
        return str(ipaddress.IPv4Address(value))
    except (ipaddress.AddressValueError, ValueError, TypeError):
        raise ConfigError(field_name, f"must be an IPv4 address, got {value!r}") from None


def _port(value: Any, field_name: str, allow_zero: bool) -> int:
    low = 0 if allow_zero else 1
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= 65535:
        raise ConfigError(field_name, f"must be an integer port in [{low}, 65535], got {value!r}")
    return value


# ---------------------------------------------------------------------- client side (a bounded handshake)


@dataclass(frozen=True)
class NatNetServerInfo:
    """What a NatNet server announces in ``NAT_SERVERINFO``.

    Attributes
    ----------
    app_name : str
        Application name ("Motive").
    app_version : tuple of int
        Application version (4 numbers).
    natnet_version : tuple of int
        NatNet version (4 numbers).
    clock_hz : int or None
        High-resolution clock frequency (None if the reply is a pre-3.0 one without it).
    data_port : int or None
        Port frames are sent to.
    multicast : bool or None
        Whether frames go to a multicast group.
    multicast_group : str or None
        The group, as a dotted quad.
    """

    app_name: str
    app_version: tuple[int, ...]
    natnet_version: tuple[int, ...]
    clock_hz: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None


class NatNetProtocolError(ValueError):
    """A NatNet packet that cannot be decoded (the message says where it stops)."""


def parse_server_info(packet: bytes) -> NatNetServerInfo:
    """Decode a ``NAT_SERVERINFO`` packet (header included).

    Raises
    ------
    NatNetProtocolError
        If it is not one, or too short.
    """
    if len(packet) < 4 + 264:
        raise NatNetProtocolError(f"NAT_SERVERINFO needs at least 268 bytes, got {len(packet)}")
    message_id, _ = _HEADER.unpack_from(packet)
    if message_id != NAT_SERVERINFO:
        raise NatNetProtocolError(f"expected NAT_SERVERINFO (1), got message id {message_id}")
    name = packet[4:260].split(b"\0", 1)[0].decode("utf-8", "replace")
    app_version = tuple(packet[260:264])
    natnet_version = tuple(packet[264:268])
    if len(packet) < 283:
        return NatNetServerInfo(name, app_version, natnet_version)
    clock, data_port, multicast = struct.unpack_from("<QHB", packet, 268)
    group = socket.inet_ntoa(packet[279:283])
    return NatNetServerInfo(name, app_version, natnet_version, clock, data_port, bool(multicast), group)


def parse_model_definitions(packet: bytes, natnet_version: tuple[int, ...]) -> dict[int, str]:
    """Rigid-body streaming id → name from a ``NAT_MODELDEF`` packet (header included).

    Marker sets and rigid bodies are decoded in every version; other description types are skipped by
    their byte count from NatNet 4.1 on, and stop the decoding before it (what was read is returned).

    Raises
    ------
    NatNetProtocolError
        If it is not a ``NAT_MODELDEF`` or is cut short.
    """
    version = tuple(natnet_version[:2])
    sized = version >= (4, 1)
    try:
        message_id, _ = _HEADER.unpack_from(packet)
        if message_id != NAT_MODELDEF:
            raise NatNetProtocolError(f"expected NAT_MODELDEF (5), got message id {message_id}")
        (count,) = _I32.unpack_from(packet, 4)
        at = 8
        names: dict[int, str] = {}

        def cstring(at: int) -> tuple[str, int]:
            end = packet.index(b"\0", at)
            return packet[at:end].decode("utf-8", "replace"), end + 1

        for _ in range(max(count, 0)):
            (kind,) = _I32.unpack_from(packet, at)
            at += 4
            size = None
            if sized:
                (size,) = _I32.unpack_from(packet, at)
                at += 4
            start = at
            if kind == DATASET_MARKERSET:
                _, at = cstring(at)
                (n,) = _I32.unpack_from(packet, at)
                at += 4
                for _ in range(n):
                    _, at = cstring(at)
            elif kind == DATASET_RIGIDBODY:
                name, at = cstring(at) if version >= (2, 0) else ("", at)
                sid, _parent, _ox, _oy, _oz = struct.unpack_from("<ii3f", packet, at)
                at += 20
                if version >= (4, 2):
                    at += 16
                if version >= (3, 0):
                    (n,) = _I32.unpack_from(packet, at)
                    at += 4 + 16 * n
                    if version >= (4, 0):
                        for _ in range(n):
                            _, at = cstring(at)
                names[sid] = name
            elif size is None:
                break
            if size is not None:
                at = start + size
            if at > len(packet):
                raise NatNetProtocolError("NAT_MODELDEF is cut short")
        return names
    except (struct.error, ValueError) as exc:
        if isinstance(exc, NatNetProtocolError):
            raise
        raise NatNetProtocolError(f"NAT_MODELDEF is cut short or malformed: {exc}") from None


def query_natnet(
    host: str, command_port: int = 1510, timeout_s: float = 2.0
) -> tuple[NatNetServerInfo, dict[int, str], str]:
    """Ask a NatNet server for its server info and rigid-body names, waiting at most ``timeout_s``.

    Sends ``NAT_CONNECT`` and ``NAT_REQUEST_MODELDEF`` (with the 4-byte type mask Motive 3.1 wants, and
    without it if that is not answered), then ``NAT_DISCONNECT``.

    Parameters
    ----------
    host : str
        The server's IPv4 address.
    command_port : int
        Its command port.
    timeout_s : float
        The longest the whole exchange may take.

    Returns
    -------
    info : NatNetServerInfo
    names : dict of int to str
        Streaming id → rigid-body name.
    local_ip : str
        This machine's address on the way to ``host`` (the interface a client should listen on).

    Raises
    ------
    TimeoutError
        If the server does not answer in time.
    NatNetProtocolError
        If it answers with something that is not NatNet.
    """
    deadline = time.monotonic() + timeout_s
    refused = False
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.connect((host, command_port))
        local_ip = sock.getsockname()[0]

        def ask(requests: list[bytes], expected: int) -> bytes | None:
            """Send the requests in turn, spread over the time left, until a reply of type ``expected``."""
            nonlocal refused
            for attempt, request in enumerate(requests):
                wait_until = time.monotonic() + (deadline - time.monotonic()) / (len(requests) - attempt)
                sock.send(request)
                while (left := wait_until - time.monotonic()) > 0:
                    sock.settimeout(left)
                    try:
                        reply = sock.recv(MAX_PACKET_BYTES + 32)
                    except TimeoutError:
                        break
                    except ConnectionRefusedError:  # ICMP port unreachable: nothing listens (yet)
                        refused = True
                        time.sleep(left)
                        break
                    if len(reply) >= 4 and _HEADER.unpack_from(reply)[0] == expected:
                        return reply
            return None

        def silent(what: str) -> TimeoutError:
            why = " (port unreachable: nothing listens there)" if refused else ""
            return TimeoutError(f"no {what} from {host}:{command_port} within {timeout_s:g} s{why}")

        reply = ask([_packet(NAT_CONNECT, b"")] * 3, NAT_SERVERINFO)
        if reply is None:
            raise silent("NAT_SERVERINFO")
        info = parse_server_info(reply)
        masked = _packet(NAT_REQUEST_MODELDEF, _I32.pack((1 << DATASET_MARKERSET) | (1 << DATASET_RIGIDBODY)))
        reply = ask([masked, _packet(NAT_REQUEST_MODELDEF, b""), masked], NAT_MODELDEF)
        try:
            sock.send(_packet(NAT_DISCONNECT, b""))
        except OSError:
            pass
        if reply is None:
            raise silent("NAT_MODELDEF")
        return info, parse_model_definitions(reply, info.natnet_version), local_ip
