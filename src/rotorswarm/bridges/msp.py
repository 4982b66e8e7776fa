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
