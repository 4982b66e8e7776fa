"""Lockstep Betaflight SITL for the firmware-in-the-loop rig: one world process, N flight controllers.

The rig build of Betaflight 4.6.0's SITL (``find_sitl(variant="rig")``, made by ``make sitl`` from
``sitl_patches/lockstep.patch``) runs in lockstep with the simulator: every ``fdm_packet`` is one gyro +
filter + PID iteration of its 1 kHz loop (a 1 kHz virtual gyro, ``pid_process_denom = 1``), its clock
(``micros()``, ``millis()``) is the packets' simulated time, advanced by exactly the time between two
packets and standing still between them, and every task (RX, failsafe, MSP on the serial task, the
barometer) runs on that clock. Each ``fdm_packet`` is answered by exactly one ``servo_packet`` (the motor
outputs of the PID iteration it started). Nothing free-runs: a world that pauses pauses the flight
controller, and the same packets give bit-identical outputs. Consequences:

* send state packets 1 ms apart (the PID integrates with its configured 1 ms loop time whatever the
  stamps say; a packet stamped at or before the last one is a PID iteration that does not move the clock);
* MSP (and the CLI) is served by the serial task at 100 Hz *of simulated time*: a request is answered only
  while the SITL is stepped (within 10 ms of simulated time, plus up to 1 ms of wall time for the SITL's
  TCP thread to send the reply). Blocking MSP calls go in a thread beside the stepping
  (:func:`while_stepping`). The SITL closes a TCP connection idle for 120 s of *wall* time (dyad's timeout);
* Betaflight monitors the RC link only from 5 s of uptime (``FAILSAFE_POWER_ON_DELAY_US``), simulated time
  here (the boot's delays count ≈ 0.5 s of it): give the SITLs 5 s of simulated time before take-off.

RC: the UDP ``rc_packet`` receiver is the pilot's radio. The RC packets read with a state packet are
those sent before it (the SITL reads them just before applying it), and, unlike the stock SITL, only a
new RC packet is a new RX frame, so a silent radio is RXLOSS and then Betaflight's failsafe, on simulated
time. The agents fly through Betaflight's MSP override (compiled into the stock SITL already,
``USE_RX_MSP_OVERRIDE``): with the ``MSP OVERRIDE`` mode (permanent box id 50) active on the radio's
override switch, the channels of ``msp_override_channels_mask`` come from the agent's ``MSP_SET_RAW_RC``
and the others from the radio (:class:`LockstepConfig`).

Namespaces. Every SITL binds the same ports (UDP 9002–9004, TCP 5761) on all interfaces, so each one
lives in a network namespace of its own, a :class:`NetNamespace`: made with ``unshare(CLONE_NEWNET)`` in a
short-lived thread, loopback brought up, and held by a file descriptor of this process. The world reaches
it with sockets created by a thread that has entered it (``setns``; a socket stays in the namespace it was
made in), the SITL is started inside it (``setns`` in the child before ``exec``), and the agents reach its
MSP port through a :class:`TcpForwarder`, a TCP relay from a port of the world's own namespace
(``127.0.0.1`` by default) into the SITL's. Nothing is named (no ``ip netns add``, no veth): when the world
exits, however it ends, its descriptors close, its SITLs get ``SIGTERM`` (``PR_SET_PDEATHSIG``) and the
kernel frees the namespaces. Working directories are ``$TMPDIR/rotorswarm-lockstep-<pid>-*``; those of a
world that died are removed by the next :class:`LockstepSitl`. Making namespaces needs ``CAP_SYS_ADMIN``
(root, or a world run under ``unshare -r``); a :class:`LockstepSitl` without one uses the current namespace,
which must then be private (loopback only), like :class:`~rotorswarm.bridges.betaflight.BetaflightSitl`.
Start SITLs from a long-lived thread: ``PR_SET_PDEATHSIG`` fires when the *thread* that forked them ends.

Configuration: the CLI script (:meth:`LockstepConfig.cli`) runs on a launch with the wall clock
(``SITL_LOCKSTEP=0``), ``save`` reboots it (it exits); the saved ``eeprom.bin`` is kept in memory for that
binary and script, so further SITLs of the same configuration start straight in lockstep from a copy.

``python -m rotorswarm.bridges.sitl_lockstep bench`` measures lockstep steps per second (one SITL, and N
stepped together); it re-runs itself under ``unshare -rn`` when not root.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import errno
import fcntl
import hashlib
import math
import os
import selectors
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from rotorswarm.bridges.betaflight import (
    FDM,
    PORT_MSP,
    PORT_PWM,
    PORT_RC,
    PORT_STATE,
    RC,
    RC_CHANNELS,
    SERVO,
    SERVO_INDEX_OF_MOTOR,
    BetaflightConfig,
    fdm_bytes,
    in_private_netns,
    last_log_line,
)
from rotorswarm.bridges.firmware import SitlError, find_sitl
from rotorswarm.bridges.msp import MspClient, MspError
from rotorswarm.errors import ConfigError

T = TypeVar("T")

CLONE_NEWNET = 0x40000000
PR_SET_PDEATHSIG = 1
SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1
LOOP_HZ = 1000.0
"""The rig build's gyro and PID rate (Hz): one state packet every ``1 / LOOP_HZ`` s of simulated time."""
BOX_MSP_OVERRIDE = 50
"""Permanent id of Betaflight's ``MSP OVERRIDE`` mode box (``msp/msp_box.c``), for the ``aux`` CLI command."""
MSP_SET_RAW_RC = 200
WORKDIR_PREFIX = "rotorswarm-lockstep-"
_STAMP = struct.Struct("<d")
_LIBC = ctypes.CDLL(None, use_errno=True)
_EEPROM_CACHE: dict[str, bytes] = {}


def _check(ret: int, what: str) -> None:
    if ret != 0:
        e = ctypes.get_errno()
        raise OSError(e, f"{what}: {os.strerror(e)}")


class NetNamespace:
    """A new network namespace with loopback up, held by a file descriptor of this process.

    Nothing names it (no ``ip netns add``): the kernel frees it once this descriptor is closed
    (:meth:`close`, or this process's exit however it ends) and no process lives in it.

    Raises
    ------
    SitlError
        If it cannot be made (``CAP_SYS_ADMIN`` is needed: root, or a process under ``unshare -r``).
    """

    def __init__(self) -> None:
        def make() -> int:
            _check(_LIBC.unshare(CLONE_NEWNET), "unshare(CLONE_NEWNET)")
            fd = os.open("/proc/thread-self/ns/net", os.O_RDONLY | os.O_CLOEXEC)
            try:
                _loopback_up()
            except OSError:
                os.close(fd)
                raise
            return fd

        try:
            self._fd: int | None = _in_thread(make)
        except OSError as e:
            hint = " (needs CAP_SYS_ADMIN: run as root or under `unshare -r`)" if e.errno == errno.EPERM else ""
            raise SitlError(f"cannot make a network namespace: {e.strerror}{hint}") from e
        self.inode = os.fstat(self._fd).st_ino
        """The namespace's inode (``/proc/PID/ns/net`` of a process in it links to ``net:[inode]``)."""

    @property
    def fd(self) -> int:
        """The descriptor holding the namespace."""
        if self._fd is None:
            raise SitlError("the network namespace is closed")
        return self._fd

    def enter(self) -> None:
        """Move the calling thread into the namespace (``setns``; for a child before ``exec``)."""
        _check(_LIBC.setns(self.fd, CLONE_NEWNET), "setns(CLONE_NEWNET)")

    def run(self, fn: Callable[..., T], *args: object, **kwargs: object) -> T:
        """``fn(*args, **kwargs)`` in a thread inside the namespace; sockets it makes stay in the namespace."""
        fd = self.fd

        def inside() -> T:
            _check(_LIBC.setns(fd, CLONE_NEWNET), "setns(CLONE_NEWNET)")
            return fn(*args, **kwargs)

        return _in_thread(inside)

    def socket(self, family: int = socket.AF_INET, kind: int = socket.SOCK_DGRAM) -> socket.socket:
        """A socket of the namespace."""
        return self.run(socket.socket, family, kind)

    def close(self) -> None:
        """Let the namespace go (it ends with the last process and socket in it)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> NetNamespace:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _in_thread(fn: Callable[[], T]) -> T:
    box: dict[str, object] = {}

    def body() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the caller
            box["error"] = e

    t = threading.Thread(target=body, name="netns", daemon=True)
    t.start()
    t.join()
    if "error" in box:
        raise box["error"]  # type: ignore[misc]
    return box["value"]  # type: ignore[return-value]


def _loopback_up() -> None:
    """Bring ``lo`` up in the calling thread's network namespace (``SIOCSIFFLAGS``, as ``ip link set lo up``)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        ifr = struct.pack("16sH22x", b"lo", 0)
        flags = struct.unpack_from("16sH", fcntl.ioctl(s.fileno(), SIOCGIFFLAGS, ifr))[1]
        fcntl.ioctl(s.fileno(), SIOCSIFFLAGS, struct.pack("16sH22x", b"lo", flags | IFF_UP))


class TcpForwarder:
    """A TCP relay from ``host:port`` of this process's namespace to ``target_port`` inside ``netns``.

    Each accepted connection gets one connection to ``127.0.0.1:target_port`` made inside the namespace;
    bytes are relayed both ways by one thread until either side closes. A connection that finds nothing
    listening inside is closed at once. Bound to loopback by default, never to all interfaces unless asked.

    Parameters
    ----------
    netns : NetNamespace
        Where the target listens.
    target_port : int
        Its TCP port there.
    host, port : str, int
        Where to listen (port 0: any free port, see :attr:`address`).
    """

    def __init__(self, netns: NetNamespace, target_port: int, host: str = "127.0.0.1", port: int = 0) -> None:
        self.netns = netns
        self.target_port = target_port
        self._listen = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listen.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listen.bind((host, port))
        except OSError as e:
            self._listen.close()
            raise SitlError(f"cannot forward MSP: {host}:{port} is not free ({e.strerror})") from e
        self._listen.listen(8)
        self._listen.setblocking(False)
        self.address: tuple[str, int] = self._listen.getsockname()[:2]
        """The address agents connect to."""
        self._wake_r, self._wake_w = socket.socketpair()
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._listen, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._peer: dict[socket.socket, socket.socket] = {}
        self._running = True
        self._thread = threading.Thread(target=self._serve, name=f"msp-forward-{self.address[1]}", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while self._running:
            for key, _ in self._sel.select(timeout=1.0):
                s = key.fileobj
                if s is self._wake_r:
                    return
                if s is self._listen:
                    self._accept()
                    continue
                try:
                    data = s.recv(65536)  # type: ignore[union-attr]
                except OSError:
                    data = b""
                peer = self._peer.get(s)  # type: ignore[arg-type]
                if peer is None:
                    continue
                if data:
                    try:
                        peer.sendall(data)
                        continue
                    except OSError:
                        pass
                self._drop(s)  # type: ignore[arg-type]

    def _accept(self) -> None:
        try:
            client, _ = self._listen.accept()
        except BlockingIOError:
            return
        try:
            inner = self.netns.run(socket.create_connection, ("127.0.0.1", self.target_port), 2.0)
        except OSError:
            client.close()
            return
        for a, b in ((client, inner), (inner, client)):
            a.setblocking(True)
            a.settimeout(5.0)  # a peer that stops reading cannot hold the relay thread for ever
            a.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._peer[a] = b
            self._sel.register(a, selectors.EVENT_READ, None)

    def _drop(self, s: socket.socket) -> None:
        for x in (s, self._peer.get(s)):
            if x is None:
                continue
            self._peer.pop(x, None)
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(x)
            x.close()

    def close(self) -> None:
        """Stop relaying and close every connection."""
        if not self._running:
            return
        self._running = False
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")
        self._thread.join(timeout=5.0)
        for s in list(self._peer):
            self._drop(s)
        self._sel.close()
        for s in (self._listen, self._wake_r, self._wake_w):
            s.close()


@dataclass(frozen=True)
class LockstepConfig:
    """How a rig SITL is configured (through its CLI, before ``save``).

    Parameters
    ----------
    max_rate_deg_s : float
        Body rate at full stick (deg/s), linear (Betaflight's ACTUAL rates), as
        :class:`~rotorswarm.bridges.betaflight.BetaflightConfig`; its ``SITL_CLI`` comes first (QUADP
        mixer, ARM on AUX1 high, the QuadroXL's rate PIDs, no boot grace, runaway-takeoff prevention off).
    override_aux : int
        The AUX channel (1-based: AUX2 is RC channel 6) of the pilot's override switch: Betaflight's
        ``MSP OVERRIDE`` mode is active while it is high (1700–2100 µs). It cannot be overridden itself.
    override_channels : tuple of int
        RC channels (0-based, in the receiver's order AETR: 0 roll, 1 pitch, 2 throttle, 3 yaw, 4 AUX1 = ARM)
        that come from MSP (``MSP_SET_RAW_RC``) while the override is active: ``msp_override_channels_mask``.
    msp_override_failsafe : bool
        Betaflight's ``msp_override_failsafe``. Off (default): the pilot's radio must keep sending; if it
        falls silent, RXLOSS and failsafe follow even while the agent sends. On: with the override active,
        MSP frames alone keep the link up (the autonomous case), and each one is processed at once (off,
        the MSP values are taken at the radio's next frame).
    failsafe_delay_s : float
        Betaflight's ``failsafe_delay``: how long the radio may be lost (after the 0.1–0.15 s RXLOSS
        detection) before the failsafe procedure (s, 0.1 steps, simulated time).
    failsafe_procedure : str
        ``DROP`` (disarm), ``AUTO-LAND`` or ``GPS-RESCUE``.
    extra_cli : tuple of str
        CLI lines run last.
    start_timeout_s : float
        Wall time allowed for a launch to open its MSP port and for the CLI.
    reply_timeout_s : float
        Wall time :meth:`LockstepSitl.step` waits for a servo packet before it raises.
    """

    max_rate_deg_s: float = 1000.0
    override_aux: int = 2
    override_channels: tuple[int, ...] = (0, 1, 2, 3, 4)
    msp_override_failsafe: bool = False
    failsafe_delay_s: float = 1.5
    failsafe_procedure: str = "DROP"
    extra_cli: tuple[str, ...] = ()
    start_timeout_s: float = 10.0
    reply_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        for name in ("start_timeout_s", "reply_timeout_s", "failsafe_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"lockstep.{name}", f"must be a finite number > 0, got {v!r}")
        if not 0.1 <= self.failsafe_delay_s <= 20.0:
            raise ConfigError("lockstep.failsafe_delay_s", f"must lie in [0.1, 20] s, got {self.failsafe_delay_s}")
        if not (isinstance(self.override_aux, int) and 2 <= self.override_aux <= RC_CHANNELS - 4):
            raise ConfigError(
                "lockstep.override_aux",
                f"must be an AUX channel 2..{RC_CHANNELS - 4} (AUX1 is ARM), got {self.override_aux!r}",
            )
        ch = self.override_channels
        if not all(isinstance(c, int) and 0 <= c < RC_CHANNELS for c in ch) or len(set(ch)) != len(ch):
            raise ConfigError(
                "lockstep.override_channels", f"must be distinct channels 0..{RC_CHANNELS - 1}, got {ch!r}"
            )
        if self.override_aux + 3 in ch:
            raise ConfigError("lockstep.override_channels", f"must not hold the override switch AUX{self.override_aux}")
        if self.failsafe_procedure not in ("DROP", "AUTO-LAND", "GPS-RESCUE"):
            raise ConfigError(
                "lockstep.failsafe_procedure", f"must be DROP, AUTO-LAND or GPS-RESCUE, got {self.failsafe_procedure!r}"
            )
        BetaflightConfig(max_rate_deg_s=self.max_rate_deg_s)  # its checks of the rate

    @property
    def override_mask(self) -> int:
        """``msp_override_channels_mask``: bit k set for RC channel k."""
        return sum(1 << c for c in self.override_channels)

    def cli(self) -> list[str]:
        """The CLI script (before ``save``)."""
        base = BetaflightConfig(max_rate_deg_s=self.max_rate_deg_s).cli()
        return [
            *base,
            f"aux 1 {BOX_MSP_OVERRIDE} {self.override_aux - 1} 1700 2100 0 0",  # MSP OVERRIDE on the switch high
            f"set msp_override_channels_mask = {self.override_mask}",
            f"set msp_override_failsafe = {'ON' if self.msp_override_failsafe else 'OFF'}",
            f"set failsafe_delay = {round(self.failsafe_delay_s * 10)}",
            f"set failsafe_procedure = {self.failsafe_procedure}",
            "set pid_process_denom = 1",  # one PID iteration per gyro sample, i.e. per state packet
            *self.extra_cli,
        ]


def _child_setup(ns_fd: int | None, parent: int) -> None:
    """In the SITL's child before ``exec``: enter its namespace, stop with the parent (``PR_SET_PDEATHSIG``)."""
    if ns_fd is not None:
        _check(_LIBC.setns(ns_fd, CLONE_NEWNET), "setns(CLONE_NEWNET)")
    _LIBC.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the prctl
        os._exit(1)


def sweep_stale_workdirs() -> list[Path]:
    """Remove the working directories of lockstep SITLs whose world process no longer exists."""
    removed = []
    for d in Path(tempfile.gettempdir()).glob(f"{WORKDIR_PREFIX}*-*"):
        try:
            pid = int(d.name[len(WORKDIR_PREFIX) :].split("-", 1)[0])
        except ValueError:
            continue
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
            continue
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
    return removed


class LockstepSitl:
    """One rig (lockstep) SITL process, in its own working directory, and its link.

    Parameters
    ----------
    config : LockstepConfig, optional
        The configuration :meth:`start` writes.
    binary : Path, optional
        The rig SITL (default ``find_sitl(variant="rig")``).
    netns : NetNamespace, optional
        Where it runs (default: the current namespace, which must have only loopback).

    Attributes
    ----------
    steps : int
        State packets answered.
    t : float or None
        The stamp of the last state packet sent (s).
    cli_output : str
        What the CLI printed (empty when the configuration came from the cache).
    """

    def __init__(
        self, config: LockstepConfig | None = None, binary: Path | None = None, netns: NetNamespace | None = None
    ) -> None:
        self.config = config or LockstepConfig()
        self.binary = Path(binary) if binary is not None else find_sitl(variant="rig")
        if not self.binary.is_file():
            raise SitlError(f"Betaflight SITL (rig build) not found: {self.binary}")
        if netns is None and not in_private_netns():
            raise SitlError(
                "refusing to start the lockstep SITL outside a private network namespace (it listens on all "
                "interfaces): give it a NetNamespace, or run under `unshare -rn`"
            )
        self.netns = netns
        sweep_stale_workdirs()
        self.workdir = Path(tempfile.mkdtemp(prefix=f"{WORKDIR_PREFIX}{os.getpid()}-"))
        self.proc: subprocess.Popen | None = None
        self.cli_output = ""
        self.steps = 0
        self.t: float | None = None
        self.malformed = 0
        self._log = None
        self._rx: socket.socket | None = None
        self._tx: socket.socket | None = None
        self._stale = False
        self._forwarders: list[TcpForwarder] = []

    # -- processes ---------------------------------------------------------------------------------
    def _in_ns(self, fn: Callable[..., T], *args: object, **kwargs: object) -> T:
        return self.netns.run(fn, *args, **kwargs) if self.netns is not None else fn(*args, **kwargs)

    def _launch(self, lockstep: bool) -> None:
        log_path = self.workdir / "sitl.log"
        start = log_path.stat().st_size if log_path.exists() else 0
        if self._log is None:
            self._log = log_path.open("ab")
        env = {k: v for k, v in os.environ.items() if k != "SITL_LOCKSTEP"}
        if not lockstep:
            env["SITL_LOCKSTEP"] = "0"
        ns_fd = self.netns.fd if self.netns is not None else None
        parent = os.getpid()
        try:
            self.proc = subprocess.Popen(
                ["stdbuf", "-oL", str(self.binary), "127.0.0.1"],
                cwd=self.workdir,
                env=env,
                stdout=self._log,
                stderr=subprocess.STDOUT,
                preexec_fn=lambda: _child_setup(ns_fd, parent),
                pass_fds=(ns_fd,) if ns_fd is not None else (),
            )
        except (OSError, subprocess.SubprocessError) as e:
            raise SitlError(f"Betaflight SITL (rig build) could not be started: {e}") from e
        deadline = time.monotonic() + self.config.start_timeout_s
        while True:
            if self.proc.poll() is not None:
                raise SitlError(
                    f"Betaflight SITL (rig build) exited with status {self.proc.returncode} at start: {self.last_line()}"
                )
            out = log_path.read_bytes()[start:]
            if f"bind port {PORT_MSP}".encode() in out:
                if lockstep and b"[SITL] lockstep on" not in out:
                    self._kill()
                    raise SitlError(f"{self.binary} is not a lockstep build (no '[SITL] lockstep on' at start)")
                return
            if time.monotonic() > deadline:
                raise SitlError(
                    f"Betaflight SITL (rig build) did not open MSP on TCP {PORT_MSP} within "
                    f"{self.config.start_timeout_s} s: {self.last_line()}"
                )
            time.sleep(0.02)

    def last_line(self) -> str:
        """The SITL's last line of output."""
        return last_log_line(self.workdir / "sitl.log")

    def _eeprom_key(self) -> str:
        h = hashlib.sha256(self.binary.read_bytes())
        h.update("\n".join(self.config.cli()).encode())
        return h.hexdigest()

    def _configure(self) -> bytes:
        """Run the CLI script on a wall-clock launch, ``save`` (it exits); the saved ``eeprom.bin``."""
        self._launch(lockstep=False)
        try:
            msp = self._in_ns(MspClient.connect, "127.0.0.1", PORT_MSP, self.config.start_timeout_s)
            with msp:
                self.cli_output = msp.cli([*self.config.cli(), "save"])
        except (MspError, OSError) as e:
            self._kill()
            raise SitlError(f"Betaflight SITL (rig build) configuration over its CLI failed: {e}") from e
        try:
            self.proc.wait(timeout=self.config.start_timeout_s)  # save reboots: the SITL exits
        except subprocess.TimeoutExpired:
            self._kill()
        bad = [ln for ln in self.cli_output.splitlines() if "###ERROR" in ln or "Invalid" in ln]
        if bad:
            raise SitlError(f"Betaflight CLI refused a configuration line: {bad[0].strip()}")
        try:
            return (self.workdir / "eeprom.bin").read_bytes()
        except OSError as e:
            raise SitlError(f"Betaflight SITL (rig build) saved no eeprom.bin in {self.workdir}") from e

    def start(self) -> None:
        """Configure (or copy a cached configuration), open the link and start the SITL in lockstep.

        Raises
        ------
        SitlError
            One line saying what failed (start, CLI, a port taken in the namespace, not a lockstep build).
        """
        try:
            key = self._eeprom_key()
            if key not in _EEPROM_CACHE:
                _EEPROM_CACHE[key] = self._configure()
            (self.workdir / "eeprom.bin").write_bytes(_EEPROM_CACHE[key])
            self._open_link()
            self._launch(lockstep=True)
        except BaseException:
            self.stop()
            raise

    def _open_link(self) -> None:
        def make() -> tuple[socket.socket, socket.socket]:
            rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                rx.bind(("127.0.0.1", PORT_PWM))
            except OSError as e:
                rx.close()
                raise SitlError(
                    f"UDP {PORT_PWM} is taken in this network namespace: one lockstep SITL per namespace ({e.strerror})"
                ) from e
            rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            return rx, socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        self._rx, self._tx = self._in_ns(make)

    def _kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        """Stop the process, close the link and the forwarders, remove the working directory."""
        for f in self._forwarders:
            f.close()
        self._forwarders.clear()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=2)
            except subprocess.TimeoutExpired:
                self._kill()
        for s in (self._rx, self._tx):
            if s is not None:
                s.close()
        self._rx = self._tx = None
        if self._log is not None:
            self._log.close()
            self._log = None
        if not os.environ.get("ROTORSWARM_KEEP_SITL_DIR"):
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> LockstepSitl:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- the lockstep exchange -----------------------------------------------------------------------
    def send_state(self, t: float, fdm: bytes) -> None:
        """Send one ``fdm_packet`` (144 bytes, e.g. :func:`~rotorswarm.bridges.betaflight.fdm_bytes`) stamped ``t`` (s)."""
        if self._tx is None:
            raise SitlError("the lockstep SITL is not started")
        if len(fdm) != FDM.size:
            raise ValueError(f"an fdm_packet is {FDM.size} bytes, got {len(fdm)}")
        if self._stale:  # a reply that came after its step timed out must not answer this one
            self._drain()
        pkt = bytearray(fdm)
        _STAMP.pack_into(pkt, 0, t)
        self._tx.sendto(pkt, ("127.0.0.1", PORT_STATE))
        self.t = t

    def recv_motors(self, timeout_s: float | None = None) -> np.ndarray:
        """The servo packet answering the last state packet: Betaflight motors 1–4 in [0, 1], shape (4,).

        Raises
        ------
        SitlError
            If none comes within ``timeout_s`` (default ``config.reply_timeout_s``): the SITL exited
            (its status and last line) or does not answer.
        """
        if self._rx is None:
            raise SitlError("the lockstep SITL is not started")
        timeout = self.config.reply_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while True:
            self._rx.settimeout(max(deadline - time.monotonic(), 1e-4))
            try:
                data = self._rx.recv(64)
            except TimeoutError:
                self._stale = True
                if self.proc is not None and self.proc.poll() is not None:
                    raise SitlError(
                        f"Betaflight SITL (rig build) exited with status {self.proc.returncode}: {self.last_line()}"
                    ) from None
                raise SitlError(
                    f"Betaflight SITL (rig build) sent no servo packet within {timeout} s of wall time "
                    f"(at t = {self.t} s; log {self.workdir / 'sitl.log'})"
                ) from None
            if len(data) == SERVO.size:
                self.steps += 1
                return np.array(SERVO.unpack(data), float)[list(SERVO_INDEX_OF_MOTOR)]
            self.malformed += 1

    def step(self, t: float, fdm: bytes) -> np.ndarray:
        """One lockstep iteration at simulated time ``t``: send the state, return the motor outputs (4,)."""
        self.send_state(t, fdm)
        return self.recv_motors()

    def _drain(self) -> None:
        self._rx.setblocking(False)
        with contextlib.suppress(BlockingIOError):
            while True:
                self._rx.recv(64)
        self._stale = False

    def send_rc(self, t: float, channels: Sequence[int]) -> None:
        """Send one ``rc_packet`` (the pilot's radio): 16 channels in µs, AETR then AUX1…; read with the next state."""
        if self._tx is None:
            raise SitlError("the lockstep SITL is not started")
        ch = [int(min(max(c, 0), 65535)) for c in channels]
        ch += [1500] * (RC_CHANNELS - len(ch))
        self._tx.sendto(RC.pack(t, *ch[:RC_CHANNELS]), ("127.0.0.1", PORT_RC))

    # -- MSP ----------------------------------------------------------------------------------------
    def msp(self, timeout_s: float = 5.0) -> MspClient:
        """An MSP connection to the SITL (made inside its namespace). It answers only while stepped.

        The SITL takes one MSP client at a time (a second connection is closed at once).
        """
        try:
            return self._in_ns(MspClient, "127.0.0.1", PORT_MSP, timeout_s)
        except OSError as e:
            raise SitlError(f"cannot connect to the lockstep SITL's MSP port: {e}") from e

    def forward_msp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Relay ``host:port`` of this process's namespace to the SITL's MSP port; the address to connect to.

        An agent then connects with ``--vehicle betaflight:tcp:HOST:PORT``. Closed by :meth:`stop`.
        """
        if self.netns is None:
            raise SitlError("forward_msp needs a SITL in a NetNamespace of its own (this one shares the caller's)")
        f = TcpForwarder(self.netns, PORT_MSP, host, port)
        self._forwarders.append(f)
        return f.address


def step_all(sitls: Sequence[LockstepSitl], t: float, fdms: Sequence[bytes]) -> np.ndarray:
    """One lockstep iteration of every SITL at ``t``: all state packets out first, then all replies, (N, 4)."""
    for s, f in zip(sitls, fdms, strict=True):
        s.send_state(t, f)
    return np.stack([s.recv_motors() for s in sitls])


def while_stepping(fn: Callable[[], T], step: Callable[[], object], max_steps: int = 100_000) -> T:
    """Run ``fn`` (blocking MSP calls) in a thread while calling ``step()`` (one lockstep iteration) here.

    A lockstep SITL serves MSP only while it is stepped (its serial task runs at 100 Hz of simulated time).

    Raises
    ------
    SitlError
        If ``fn`` has not returned after ``max_steps`` steps; whatever ``fn`` raised, re-raised.
    """
    box: dict[str, object] = {}
    done = threading.Event()

    def body() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the caller
            box["error"] = e
        finally:
            done.set()

    th = threading.Thread(target=body, name="msp-while-stepping", daemon=True)
    th.start()
    for _ in range(max_steps):
        if done.is_set():
            break
        step()
    else:
        raise SitlError(f"MSP did not answer within {max_steps} lockstep steps")
    th.join()
    if "error" in box:
        raise box["error"]  # type: ignore[misc]
    return box["value"]  # type: ignore[return-value]


class LockstepRig:
    """N lockstep SITLs, each in a network namespace of its own, driven from this process.

    Parameters
    ----------
    n : int
        How many.
    config : LockstepConfig, optional
        The configuration of every SITL (written once; the others start from a copy of its ``eeprom.bin``).
    binary : Path, optional
        The rig SITL.
    msp_ports : sequence of int, optional
        Ports of this process's namespace forwarded to each SITL's MSP port (default: free ports), on
        ``msp_host``; see :attr:`msp_addresses`.
    msp_host : str
        Where the forwarders listen (default loopback).
    """

    def __init__(
        self,
        n: int,
        config: LockstepConfig | None = None,
        binary: Path | None = None,
        msp_ports: Sequence[int] | None = None,
        msp_host: str = "127.0.0.1",
    ) -> None:
        if not (isinstance(n, int) and n >= 1):
            raise ConfigError("rig.n", f"must be an integer >= 1, got {n!r}")
        if msp_ports is not None and len(msp_ports) != n:
            raise ConfigError("rig.msp_ports", f"must give {n} ports, got {len(msp_ports)}")
        self.config = config or LockstepConfig()
        self.binary = binary
        self.msp_ports = list(msp_ports) if msp_ports is not None else [0] * n
        self.msp_host = msp_host
        self.n = n
        self.namespaces: list[NetNamespace] = []
        self.sitls: list[LockstepSitl] = []
        self.msp_addresses: list[tuple[str, int]] = []

    def start(self) -> None:
        """Make the namespaces, start every SITL in lockstep and forward their MSP ports."""
        try:
            for i in range(self.n):
                ns = NetNamespace()
                self.namespaces.append(ns)
                s = LockstepSitl(self.config, self.binary, ns)
                self.sitls.append(s)
                s.start()
                self.msp_addresses.append(s.forward_msp(self.msp_host, self.msp_ports[i]))
        except BaseException:
            self.stop()
            raise

    def step(self, t: float, fdms: Sequence[bytes]) -> np.ndarray:
        """One lockstep iteration of every SITL at ``t``: motor outputs (N, 4)."""
        return step_all(self.sitls, t, fdms)

    def send_rc(self, t: float, channels: Sequence[Sequence[int]]) -> None:
        """One ``rc_packet`` to each SITL."""
        for s, ch in zip(self.sitls, channels, strict=True):
            s.send_rc(t, ch)

    def stop(self) -> None:
        """Stop every SITL and let the namespaces go."""
        for s in self.sitls:
            s.stop()
        for ns in self.namespaces:
            ns.close()
        self.sitls.clear()
        self.namespaces.clear()
        self.msp_addresses.clear()

    def __enter__(self) -> LockstepRig:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def still_fdm(t: float = 0.0, gyro_flu: Sequence[float] = (0.0, 0.0, 0.0)) -> bytes:
    """The state packet of a level vehicle at rest at the origin (1 g on the accelerometer), body rates ``gyro_flu``."""
    return fdm_bytes(t, np.asarray(gyro_flu, float), np.array([0.0, 0.0, 9.80665]), np.eye(3), np.zeros(3), np.zeros(3))


def sticks(
    roll: int = 1500,
    pitch: int = 1500,
    throttle: int = 1000,
    yaw: int = 1500,
    arm: bool = False,
    override: bool = False,
) -> list[int]:
    """RC channels (µs, AETR then AUX1 = ARM, AUX2 = the default override switch), the rest centred."""
    return [roll, pitch, throttle, yaw, 2000 if arm else 1000, 2000 if override else 1000] + [1500] * (RC_CHANNELS - 6)


_STILL = still_fdm()  # restamped by send_state


def _advance(rig: LockstepRig, start: int, count: int, channels: list[int]) -> tuple[int, np.ndarray]:
    """Steps ``start`` … ``start + count − 1`` of every SITL, still vehicles, RC at 100 Hz; (next step, last motors)."""
    motors = np.zeros((rig.n, 4))
    for k in range(start, start + count):
        t = k / LOOP_HZ
        if k % 10 == 0:
            rig.send_rc(t, [channels] * rig.n)
        motors = rig.step(t, [_STILL] * rig.n)
    return start + count, motors


def _bench(n_list: Sequence[int], steps: int) -> list[dict[str, float]]:
    """Lockstep steps per second of ``n`` SITLs stepped together (all armed, throttle 40 %, RC at 100 Hz)."""
    rows = []
    for n in n_list:
        with LockstepRig(n) as rig:
            k, _ = _advance(rig, 0, 3000, sticks())  # gyro and barometer calibration, arm switch seen low
            k, _ = _advance(rig, k, 500, sticks(arm=True))
            t0 = time.perf_counter()
            k, motors = _advance(rig, k, steps, sticks(throttle=1400, arm=True))
            wall = time.perf_counter() - t0
            rows.append(
                {
                    "sitls": n,
                    "steps": steps,
                    "wall_s": round(wall, 3),
                    "steps_per_s": round(steps / wall),
                    "sitl_steps_per_s": round(n * steps / wall),
                    "sim_over_wall": round(steps / LOOP_HZ / wall, 2),
                    "armed": bool(np.all(motors > 0)),
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    """``bench [--sitls 1,4] [--steps N]``: print one line per rig size (steps per second)."""
    p = argparse.ArgumentParser(prog="python -m rotorswarm.bridges.sitl_lockstep")
    p.add_argument("command", choices=["bench"])
    p.add_argument("--sitls", default="1,4", help="rig sizes, comma-separated (default 1,4)")
    p.add_argument("--steps", type=int, default=20000, help="timed lockstep steps per rig (default 20000)")
    a = p.parse_args(argv)
    if os.geteuid() != 0 and not os.environ.get("ROTORSWARM_LOCKSTEP_UNSHARED"):
        env = dict(os.environ, ROTORSWARM_LOCKSTEP_UNSHARED="1")
        cmd = ["unshare", "-rn", sys.executable, "-m", "rotorswarm.bridges.sitl_lockstep", *sys.argv[1:]]
        return subprocess.run(cmd, env=env, check=False).returncode
    try:
        rows = _bench([int(x) for x in a.sitls.split(",")], a.steps)
    except SitlError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for r in rows:
        print(
            f"{r['sitls']} SITL(s): {r['steps_per_s']} lockstep steps/s ({r['sitl_steps_per_s']} SITL steps/s, "
            f"{r['sim_over_wall']}x real time at 1 kHz), {r['steps']} steps in {r['wall_s']} s, armed: {r['armed']}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
