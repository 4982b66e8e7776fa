"""Read a motion-capture system through libmotioncapture (PyPI ``motioncapture``), bounded and validated.

:func:`open_mocap` connects to one of the systems libmotioncapture 1.1 is built with (``vicon``,
``optitrack``, ``qualisys``, ``vrpn``, ``mock``) and returns a :class:`MocapSource` whose
:meth:`~MocapSource.next_frame` gives rigid-body poses in rotorswarm's frame (position (3,) in metres,
world z up; ``R`` (3, 3) body → world).

Why a worker process: the binding's ``motioncapture.connect`` holds the GIL while it blocks (checked:
against a silent NatNet host it never returns, and no other Python thread runs meanwhile), and
``waitForNextFrame`` blocks in a receive without a timeout (it releases the GIL, but a thread stuck in it
cannot be stopped, and the object cannot be freed under it). Its parsers also trust the network (fixed
``memcpy`` offsets, ``strcpy`` of names). So the library runs in a child process that this module
starts (``python -c`` → :func:`_worker_main`): the child connects, then loops on
``waitForNextFrame`` and writes every frame to a pipe; a thread here reads the pipe. Connecting is
bounded by ``connect_timeout_s`` and every wait for a frame by ``timeout_s``; :meth:`MocapSource.close`
ends the child, and the child dies with its parent (``PR_SET_PDEATHSIG``).

OptiTrack: before the child starts, :func:`rotorswarm.sensing.natnet.query_natnet` asks the host for
its server info and rigid-body names within the timeout (a host that does not answer fails here, with
its address in the message); the names are checked against ``bodies``, and the child is given the
host's numeric address (libmotioncapture 1.1 does not resolve names) and, unless the options say
otherwise, the local address on the way to the host as ``interface_ip`` (its default ``0.0.0.0``
joins the multicast group on the machine's default interface, which receives nothing from a server
on loopback).

Validation: a pose whose position or quaternion is not finite, whose quaternion is not of unit norm
(within ``quaternion_tolerance``) or whose position is beyond ``max_position_m`` is left out of the frame
and counted per name in :attr:`MocapSource.rejected`.

The ``mock`` backend (no server) is given its rigid bodies in the option ``rigid_bodies`` as
``"name(x,y,z,qw,qx,qy,qz);name2(...)"`` and its rate as ``frequency`` (Hz, integer; every
``waitForNextFrame`` sleeps ``1/frequency``); it always reports the same poses. :func:`mock_options`
writes those options from rotorswarm poses.
"""

from __future__ import annotations

import collections
import json
import math
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from rotorswarm.errors import ConfigError
from rotorswarm.sensing.natnet import (
    Y_UP_FROM_Z_UP,
    NatNetProtocolError,
    NatNetServerInfo,
    quaternion_xyzw,
    query_natnet,
)

SYSTEMS = ("mock", "optitrack", "qualisys", "vicon", "vrpn")
"""The ``type`` names libmotioncapture 1.1's wheel is built with."""

OPTION_KEYS: dict[str, frozenset[str]] = {
    "mock": frozenset({"rigid_bodies", "pointcloud", "frequency"}),
    "optitrack": frozenset({"hostname", "interface_ip", "port_command"}),
    "qualisys": frozenset({"hostname", "port", "enable_objects", "enable_pointcloud", "enable_pointclout"}),
    "vicon": frozenset({"hostname", "enable_objects", "enable_pointcloud", "enable_pointclout"}),
    "vrpn": frozenset({"hostname"}),
}
"""Options each backend reads (libmotioncapture's ``MotionCapture::connect``; it ignores any other key, so
a misspelt one would go unnoticed there). ``enable_pointclout`` is the library's own spelling."""

MOCK_NAME_MAX = 99  # the mock parser scans a name into char[100]

_MSG = struct.Struct("<cI")  # worker → parent: kind, payload length
_FRAME_HEAD = struct.Struct("<QI")  # receive time (CLOCK_MONOTONIC ns), body count
_BODY = struct.Struct("<7f")  # x, y, z, qw, qx, qy, qz
_MAX_MESSAGE = 16 * 1024 * 1024


class MocapError(RuntimeError):
    """A motion-capture source that cannot be used; the one-line message names the system and host."""


class MocapConnectError(MocapError):
    """The motion-capture host did not answer, or refused, within the connect timeout."""


class MocapTimeout(MocapError, TimeoutError):
    """No new frame arrived within the timeout."""


def mock_options(bodies: Mapping[str, tuple[Any, Any]], rate_hz: int = 100) -> dict[str, str]:
    """The ``mock`` backend's options that make it report ``bodies`` at ``rate_hz``.

    Parameters
    ----------
    bodies : mapping of str to (position, R)
        Name → (position (3,), rotation matrix (3, 3) body → world). Names are non-empty, at most 99
        bytes, and contain none of ``( ) ; ,`` (the mock's parser splits on them).
    rate_hz : int
        Frames per second, 1 … 1000.

    Returns
    -------
    dict of str to str
        ``{"rigid_bodies": "name(x,y,z,qw,qx,qy,qz);…", "frequency": "100"}``.

    Raises
    ------
    ConfigError
        ``mocap.bodies`` for a bad name or pose, ``mocap.rate_hz`` for a bad rate.
    """
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, int) or not 1 <= rate_hz <= 1000:
        raise ConfigError("mocap.rate_hz", f"must be an integer in [1, 1000], got {rate_hz!r}")
    if not bodies:
        raise ConfigError("mocap.bodies", "the mock needs at least one rigid body")
    parts = []
    for name, pose in bodies.items():
        _check_mock_name(name)
        try:
            p = np.asarray(pose[0], float)
            R = np.asarray(pose[1], float)
        except (TypeError, ValueError, IndexError) as exc:
            raise ConfigError("mocap.bodies", f"{name!r}: a pose is (position (3,), R (3, 3)): {exc}") from None
        if p.shape != (3,) or R.shape != (3, 3) or not (np.isfinite(p).all() and np.isfinite(R).all()):
            raise ConfigError("mocap.bodies", f"{name!r}: position must be finite (3,) and R finite (3, 3)")
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise ConfigError("mocap.bodies", f"{name!r}: R is not a rotation")
        qx, qy, qz, qw = quaternion_xyzw(R.tolist())
        numbers = ",".join(f"{v:.9g}" for v in (*p.tolist(), qw, qx, qy, qz))
        parts.append(f"{name}({numbers})")
    return {"rigid_bodies": ";".join(parts), "frequency": str(rate_hz)}


def _check_mock_name(name: Any) -> None:
    if not isinstance(name, str) or not name or not name.isprintable():
        raise ConfigError("mocap.bodies", f"rigid-body name must be a non-empty printable string, got {name!r}")
    if any(c in name for c in "();,") or len(name.encode("utf-8")) > MOCK_NAME_MAX:
        raise ConfigError(
            "mocap.bodies", f"rigid-body name {name!r} must have none of '( ) ; ,' and at most {MOCK_NAME_MAX} bytes"
        )


def _option_strings(system: str, options: Mapping[str, Any] | None) -> dict[str, str]:
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ConfigError("mocap.options", f"must be a mapping of option → value, got {type(options).__name__}")
    out: dict[str, str] = {}
    known = OPTION_KEYS[system]
    for key, value in options.items():
        if key not in known:
            raise ConfigError(
                f"mocap.options.{key}", f"{system} reads no such option (it reads: {', '.join(sorted(known))})"
            )
        if isinstance(value, bool):
            out[key] = "true" if value else "false"
        elif isinstance(value, str | int | float) and not (isinstance(value, float) and not math.isfinite(value)):
            out[key] = str(value)
        else:
            raise ConfigError(f"mocap.options.{key}", f"must be a string, number or bool, got {value!r}")
        if "\0" in out[key]:
            raise ConfigError(f"mocap.options.{key}", "must not contain NUL")
    return out


def _mock_names(spec: str) -> list[str]:
    """Names in a mock ``rigid_bodies`` string (as its parser reads them), each checked."""
    names = []
    for part in spec.split(";"):
        if not part:
            continue
        name, paren, rest = part.partition("(")
        _check_mock_name(name)
        numbers = rest.rstrip(")").split(",")
        if not paren or not rest.endswith(")") or len(numbers) != 7:
            raise ConfigError("mocap.options.rigid_bodies", f"{part!r} is not name(x,y,z,qw,qx,qy,qz)")
        try:
            values = [float(v) for v in numbers]
        except ValueError:
            raise ConfigError("mocap.options.rigid_bodies", f"{part!r} has a number that is not one") from None
        if not all(math.isfinite(v) for v in values):
            raise ConfigError("mocap.options.rigid_bodies", f"{part!r} has a value that is not finite")
        names.append(name)
    return names


def open_mocap(
    system: str,
    host: str = "",
    options: Mapping[str, Any] | None = None,
    *,
    bodies: list[str] | tuple[str, ...] | None = None,
    connect_timeout_s: float = 5.0,
    up_axis: str = "z",
    quaternion_tolerance: float = 1e-3,
    max_position_m: float = 1000.0,
) -> MocapSource:
    """Connect to a motion-capture system through libmotioncapture (in a worker process).

    Parameters
    ----------
    system : str
        One of :data:`SYSTEMS`.
    host : str
        The system's host (its ``hostname`` option), e.g. ``"127.0.0.1"``; ignored by ``mock``.
    options : mapping, optional
        The backend's other options (:data:`OPTION_KEYS`; values are passed as strings, bools as
        ``"true"``/``"false"``), e.g. ``{"port_command": 1510, "interface_ip": "127.0.0.1"}`` for
        optitrack or :func:`mock_options` for the mock.
    bodies : list of str, optional
        Rigid bodies the caller needs: for optitrack they must be defined in the server's model
        definitions, for the others they must appear in the first frame.
    connect_timeout_s : float
        The longest connecting (and the first frame, when ``bodies`` is given for a non-NatNet system)
        may take.
    up_axis : {"z", "y"}
        The stream's up axis: ``"y"`` converts a Y-up stream (Motive's default) to z up
        (:func:`rotorswarm.sensing.natnet.from_y_up`).
    quaternion_tolerance : float
        A pose whose quaternion norm differs from 1 by more is rejected.
    max_position_m : float
        A pose with a coordinate beyond this is rejected.

    Returns
    -------
    MocapSource

    Raises
    ------
    ConfigError
        ``mocap.system`` for an unknown system, ``mocap.host`` for a missing or unresolvable host,
        ``mocap.options.KEY`` for an option the backend does not read, ``mocap.bodies`` for rigid
        bodies the system does not have.
    MocapConnectError
        If the host does not answer (or the library fails to connect) within ``connect_timeout_s``.
    """
    if system not in SYSTEMS:
        raise ConfigError("mocap.system", f"unknown motion-capture system {system!r} (one of: {', '.join(SYSTEMS)})")
    if not (isinstance(connect_timeout_s, int | float) and 0 < connect_timeout_s <= 600):
        raise ConfigError("mocap.connect_timeout_s", f"must be in (0, 600] s, got {connect_timeout_s!r}")
    if up_axis not in ("z", "y"):
        raise ConfigError("mocap.up_axis", f"must be 'z' or 'y', got {up_axis!r}")
    for name, value in (("quaternion_tolerance", quaternion_tolerance), ("max_position_m", max_position_m)):
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ConfigError(f"mocap.{name}", f"must be finite and > 0, got {value!r}")
    wanted = list(bodies or [])
    if not all(isinstance(b, str) and b for b in wanted):
        raise ConfigError("mocap.bodies", f"must be non-empty strings, got {wanted!r}")
    opts = _option_strings(system, options)
    deadline = time.monotonic() + connect_timeout_s
    info: NatNetServerInfo | None = None
    defined: list[str] | None = None
    where = system
    if system == "mock":
        names = _mock_names(opts.get("rigid_bodies", ""))
        if "frequency" in opts and not (opts["frequency"].isdigit() and 1 <= int(opts["frequency"]) <= 1000):
            raise ConfigError("mocap.options.frequency", f"must be an integer in [1, 1000], got {opts['frequency']!r}")
        defined = names
    else:
        host = opts.pop("hostname", host) if not host else host
        if not isinstance(host, str) or not host:
            raise ConfigError("mocap.host", f"{system} needs a host")
        opts["hostname"] = host
        where = f"{system} at {host}"
    if system == "optitrack":
        try:
            address = socket.getaddrinfo(host, None, socket.AF_INET, socket.SOCK_DGRAM)[0][4][0]
        except (socket.gaierror, UnicodeError) as exc:
            raise ConfigError("mocap.host", f"cannot resolve {host!r}: {exc}") from None
        try:
            port = int(opts.get("port_command", "1510"))
        except ValueError:
            raise ConfigError(
                "mocap.options.port_command", f"must be an integer, got {opts['port_command']!r}"
            ) from None
        if not 1 <= port <= 65535:
            raise ConfigError("mocap.options.port_command", f"must be in [1, 65535], got {port}")
        where = f"optitrack at {host}:{port}"
        try:
            info, ids, local_ip = query_natnet(address, port, connect_timeout_s)
        except TimeoutError as exc:
            raise MocapConnectError(f"{where}: {exc}") from None
        except NatNetProtocolError as exc:
            raise MocapConnectError(f"{where} does not speak NatNet: {exc}") from None
        except OSError as exc:
            raise MocapConnectError(f"{where}: {exc}") from None
        defined = sorted(ids.values())
        opts["hostname"] = address
        opts.setdefault("interface_ip", local_ip)
    if defined is not None:
        missing = [b for b in wanted if b not in defined]
        if missing:
            raise ConfigError(
                "mocap.bodies",
                f"{where} has no rigid body {', '.join(missing)} (it has: {', '.join(defined) or 'none'})",
            )
    source = MocapSource(
        system,
        host,
        opts,
        where=where,
        up_axis=up_axis,
        quaternion_tolerance=float(quaternion_tolerance),
        max_position_m=float(max_position_m),
        server_info=info,
        defined=defined,
    )
    try:
        source._start(deadline, connect_timeout_s)
        if wanted and defined is None:
            frame = source.next_frame(max(deadline - time.monotonic(), 0.0))
            missing = [b for b in wanted if b not in frame]
            if missing:
                raise ConfigError(
                    "mocap.bodies",
                    f"{where} streams no rigid body {', '.join(missing)} (it streams: {', '.join(sorted(frame)) or 'none'})",
                )
    except BaseException:
        source.close()
        raise
    return source


class MocapSource:
    """Poses from a libmotioncapture backend running in a worker process (made by :func:`open_mocap`).

    Attributes
    ----------
    system : str
        The backend.
    host : str
        Its host ("" for the mock).
    server_info : NatNetServerInfo or None
        For optitrack, what the server announced.
    defined_bodies : list of str or None
        Rigid bodies the system defines (optitrack: its model definitions; mock: its options).
    frames : int
        Frames received from the worker.
    skipped : int
        Frames received but never returned, because a newer one had arrived by the next call.
    rejected : collections.Counter
        Poses left out because they failed validation, per rigid-body name.
    last_receive_ns : int
        When the worker received the frame last returned (``time.monotonic_ns`` clock, system-wide).
    """

    def __init__(
        self,
        system: str,
        host: str,
        options: dict[str, str],
        *,
        where: str,
        up_axis: str,
        quaternion_tolerance: float,
        max_position_m: float,
        server_info: NatNetServerInfo | None,
        defined: list[str] | None,
    ) -> None:
        self.system = system
        self.host = host
        self.options = dict(options)
        self.server_info = server_info
        self.defined_bodies = defined
        self.frames = 0
        self.skipped = 0
        self.rejected: collections.Counter[str] = collections.Counter()
        self.last_receive_ns = 0
        self._where = where
        self._up_y = up_axis == "y"
        self._qtol = quaternion_tolerance
        self._pmax = max_position_m
        self._cond = threading.Condition()
        self._latest: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._latest_ns = 0
        self._seq = 0
        self._returned = 0
        self._ready = False
        self._stopped: str | None = None
        self._stderr: collections.deque[str] = collections.deque(maxlen=20)
        self._proc: subprocess.Popen[bytes] | None = None
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------ worker

    def _start(self, deadline: float, timeout_s: float) -> None:
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])  # the folder that holds the rotorswarm package
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from rotorswarm.sensing.mocap_source import _worker_main; _worker_main()"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=env,
            close_fds=True,
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None and self._proc.stderr is not None
        self._proc.stdin.write(json.dumps({"system": self.system, "options": self.options}).encode() + b"\n")
        self._proc.stdin.flush()
        for target, stream in ((self._read_frames, self._proc.stdout), (self._read_stderr, self._proc.stderr)):
            thread = threading.Thread(target=target, args=(stream,), name=f"mocap-{self.system}", daemon=True)
            thread.start()
            self._threads.append(thread)
        with self._cond:
            self._cond.wait_for(lambda: self._ready or self._stopped is not None, max(deadline - time.monotonic(), 0.0))
            ready, stopped = self._ready, self._stopped
        if ready:
            return
        if stopped is not None:
            raise MocapConnectError(f"{self._where}: {stopped}")
        raise MocapConnectError(f"{self._where} did not answer within {timeout_s:g} s")

    def _read_stderr(self, stream: BinaryIO) -> None:
        for line in stream:
            self._stderr.append(line.decode("utf-8", "replace").rstrip())

    def _read_frames(self, stream: BinaryIO) -> None:
        reason = "the worker process ended"
        try:
            while True:
                head = stream.read(_MSG.size)
                if len(head) < _MSG.size:
                    break
                kind, size = _MSG.unpack(head)
                if size > _MAX_MESSAGE:
                    reason = "the worker sent a message too large"
                    break
                payload = stream.read(size)
                if len(payload) < size:
                    break
                if kind == b"F":
                    self._take_frame(payload)
                elif kind == b"R":
                    with self._cond:
                        self._ready = True
                        self._cond.notify_all()
                elif kind == b"E":
                    reason = payload.decode("utf-8", "replace").strip() or "unknown error"
                    break
        except Exception as exc:  # a broken pipe or a bad message ends the source, with the reason
            reason = f"reading the worker failed: {exc}"
        with self._cond:
            if self._stopped is None:
                self._stopped = reason
            self._cond.notify_all()

    def _take_frame(self, payload: bytes) -> None:
        t_ns, count = _FRAME_HEAD.unpack_from(payload)
        at = _FRAME_HEAD.size
        frame: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for _ in range(count):
            n = payload[at]
            name = payload[at + 1 : at + 1 + n].decode("utf-8", "replace")
            at += 1 + n
            x, y, z, qw, qx, qy, qz = _BODY.unpack_from(payload, at)
            at += _BODY.size
            pose = self._pose(x, y, z, qw, qx, qy, qz)
            if pose is None:
                self.rejected[name] += 1
            else:
                frame[name] = pose
        with self._cond:
            self._latest, self._latest_ns = frame, t_ns
            self._seq += 1
            self.frames += 1
            self._cond.notify_all()

    def _pose(
        self, x: float, y: float, z: float, qw: float, qx: float, qy: float, qz: float
    ) -> tuple[np.ndarray, np.ndarray] | None:
        values = (x, y, z, qw, qx, qy, qz)
        if not all(math.isfinite(v) for v in values):
            return None
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if abs(norm - 1.0) > self._qtol or max(abs(x), abs(y), abs(z)) > self._pmax:
            return None
        w, a, b, c = qw / norm, qx / norm, qy / norm, qz / norm
        R = np.array(
            [
                [1 - 2 * (b * b + c * c), 2 * (a * b - w * c), 2 * (a * c + w * b)],
                [2 * (a * b + w * c), 1 - 2 * (a * a + c * c), 2 * (b * c - w * a)],
                [2 * (a * c - w * b), 2 * (b * c + w * a), 1 - 2 * (a * a + b * b)],
            ]
        )
        p = np.array([x, y, z])
        if self._up_y:
            C = Y_UP_FROM_Z_UP
            p, R = C.T @ p, C.T @ R @ C
        return p, R

    # ------------------------------------------------------------------ reading

    def next_frame(self, timeout_s: float = 1.0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """The newest frame that arrived since the last call, waiting up to ``timeout_s`` for one.

        Older frames that arrived in between are skipped (counted in :attr:`skipped`): a control loop
        wants the latest pose.

        Parameters
        ----------
        timeout_s : float
            The longest to wait (s).

        Returns
        -------
        dict of str to (ndarray, ndarray)
            Rigid-body name → (position (3,), R (3, 3) body → world) for every tracked body that passed
            validation; a lost body is absent.

        Raises
        ------
        MocapTimeout
            If no new frame arrived in time.
        MocapError
            If the worker has stopped (the message says why).
        """
        with self._cond:
            self._cond.wait_for(lambda: self._seq > self._returned or self._stopped is not None, max(timeout_s, 0.0))
            if self._seq > self._returned:
                self.skipped += self._seq - self._returned - 1
                self._returned = self._seq
                self.last_receive_ns = self._latest_ns
                return dict(self._latest)
            stopped = self._stopped
        if stopped is not None:
            tail = f" ({self._stderr[-1]})" if self._stderr else ""
            raise MocapError(f"{self._where}: stopped: {stopped}{tail}")
        raise MocapTimeout(f"{self._where}: no frame within {timeout_s:g} s")

    def next_stamped(
        self, timeout_s: float = 1.0
    ) -> tuple[float | None, dict[str, tuple[np.ndarray, np.ndarray]]] | None:
        """:meth:`next_frame` as ``(frame_time, bodies)``, or ``None`` when no frame came within ``timeout_s``.

        ``frame_time`` is always ``None``: libmotioncapture's Python binding exposes no frame time (its C++
        ``timeStamp()`` is not bound), so a caller stamps frames itself (:attr:`last_receive_ns` is when
        the worker received this one).

        Raises
        ------
        MocapError
            If the worker has stopped.
        """
        try:
            return None, self.next_frame(timeout_s)
        except MocapTimeout:
            return None

    def close(self) -> None:
        """End the worker process (idempotent)."""
        with self._cond:
            if self._stopped is None:
                self._stopped = "closed"
            self._cond.notify_all()
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=2.0)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=2.0)
            for thread in self._threads:
                thread.join(timeout=1.0)
            for stream in (proc.stdin, proc.stdout, proc.stderr):
                if stream is not None:
                    try:
                        stream.close()
                    except OSError:
                        pass

    def __enter__(self) -> MocapSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        proc = getattr(self, "_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _worker_main() -> None:
    """The worker process: connect through libmotioncapture, then write every frame to the pipe.

    Reads ``{"system": …, "options": {…}}`` as one JSON line on stdin; writes ``kind (1 byte), length
    (uint32), payload`` messages on the original stdout: ``R`` (connected), ``E`` + text (failed), ``F``
    + frame (``uint64`` receive time in ``CLOCK_MONOTONIC`` ns, ``uint32`` count, then per body a
    ``uint8`` name length, the UTF-8 name and ``float32`` x, y, z, qw, qx, qy, qz). The library's own
    prints go to stderr.
    """
    out = os.dup(1)
    os.dup2(2, 1)  # libmotioncapture prints (e.g. "Unrecognized Packet Type.") must not enter the pipe
    parent = os.getppid()
    try:
        import ctypes
        import signal

        ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG: die with the parent
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        return

    def send(kind: bytes, payload: bytes) -> None:
        _write_all(out, _MSG.pack(kind, len(payload)) + payload)

    try:
        config = json.loads(sys.stdin.readline())
        import motioncapture

        mc = motioncapture.connect(str(config["system"]), {str(k): str(v) for k, v in config["options"].items()})
    except Exception as exc:
        send(b"E", " ".join(f"{type(exc).__name__}: {exc}".split()).encode()[:1000])
        return
    try:
        send(b"R", b"")
        while True:
            mc.waitForNextFrame()
            t_ns = time.monotonic_ns()
            try:
                bodies = mc.rigidBodies
            except UnicodeDecodeError:  # a name that is not UTF-8: the frame is unreadable
                bodies = {}
            parts = [_FRAME_HEAD.pack(t_ns, len(bodies))]
            for name, rb in bodies.items():
                raw = name.encode("utf-8")[:255]
                p = rb.position
                q = rb.rotation
                parts.append(bytes((len(raw),)) + raw + _BODY.pack(p[0], p[1], p[2], q.w, q.x, q.y, q.z))
            send(b"F", b"".join(parts))
    except BrokenPipeError:
        return
    except Exception as exc:
        try:
            send(b"E", " ".join(f"{type(exc).__name__}: {exc}".split()).encode()[:1000])
        except OSError:
            pass
