"""The Betaflight MSP vehicle link: codecs on hand-computed frames, the attitude-to-rate law, bad input, the
never-waiting pipeline against a fake flight controller (TCP and a pty as the serial port, and a "lockstep"
one that answers only when released), and the real Betaflight 4.6 SITL in a private network namespace.

The SITL scenario runs in a subprocess (``python tests/test_msp_link.py --sitl``, under ``unshare -n``) and
prints one JSON line that the test checks.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rotorswarm.bridges import msp
from rotorswarm.bridges.frames import rotation_from_ned_frd
from rotorswarm.bridges.link import LinkError, VehicleAddress
from rotorswarm.bridges.msp_link import (
    BetaflightLink,
    BetaflightLinkConfig,
    FcInfo,
    StickDither,
    land_thrust,
    link_summary,
    raw_channels,
    rotation_from_betaflight,
    stick_targets,
    stick_values,
)
from rotorswarm.control.laws import rate_command
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import hat, rot_x, rot_y, rot_z


def _expm(v: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3)
    K = hat(v / th)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _angle(A: np.ndarray, B: np.ndarray) -> float:
    """The angle (deg) between two rotations (‖A − B‖_F = 2√2 sin(θ/2), accurate near 0)."""
    return math.degrees(2.0 * math.asin(min(1.0, float(np.linalg.norm(A - B)) / (2.0 * math.sqrt(2.0)))))


# -- codecs ----------------------------------------------------------------------------------------------------
def test_set_raw_rc_request_is_the_hand_computed_frame():
    # size 4, command 200 (0xC8), 1500 = 0x05DC, 1000 = 0x03E8; checksum 4^0xC8^0xDC^0x05^0xE8^0x03 = 0xFE
    frame = msp.encode_v1(msp.MSP_SET_RAW_RC, msp.encode_set_raw_rc([1500, 1000]))
    assert frame == b"$M<\x04\xc8\xdc\x05\xe8\x03\xfe"
    with pytest.raises(ValueError, match="at most 18"):
        msp.encode_set_raw_rc([1500] * 19)


def test_parser_decodes_replies_skips_garbage_and_bad_checksums():
    # MSP_ATTITUDE reply: roll 100 (10.0°), pitch -150 (0xFF6A), yaw 330 (0x014A); checksum by hand 0xD0
    att = b"$M>\x06\x6c\x64\x00\x6a\xff\x4a\x01\xd0"
    bad = b"$M>\x06\x6c\x64\x00\x6a\xff\x4a\x01\xd1"
    p = msp.MspParser()
    frames = p.feed(b"xx" + bad + att[:5])
    assert frames == [] and p.malformed == 1
    f, e = p.feed(att[5:] + b"$M!\x00\x96\x96")  # and an error reply to MSP_STATUS_EX (150)
    assert (f.direction, f.command) == (">", 108) and p.garbage > 2
    assert msp.decode_attitude(f.payload) == (10.0, -15.0, 330.0)
    assert (e.direction, e.command, e.payload) == ("!", 150, b"")


def test_parser_decodes_an_error_reply_and_a_jumbo_frame():
    p = msp.MspParser()
    (e,) = p.feed(b"$M!\x00\x96\x96")
    assert (e.direction, e.command, e.payload) == ("!", 150, b"")
    names = b"".join(b"BOX%d;" % i for i in range(60))  # > 255 bytes: jumbo (size byte 255, then u16)
    frame = msp.encode_reply_v1(msp.MSP_BOXNAMES, names)
    assert frame[3] == 255 and struct.unpack_from("<H", frame, 5)[0] == len(names)
    (j,) = p.feed(frame)
    assert msp.decode_box_names(j.payload)[-1] == "BOX59"
    assert p.feed(b"$M<\x00\x01\x01") == []  # a request is not a reply
    q = msp.MspParser("<")
    assert q.feed(b"$M<\x00\x01\x01")[0].command == 1


def test_telemetry_decoders_on_hand_packed_payloads():
    imu = msp.decode_raw_imu(struct.pack("<9h", -10, 20, 2048, 164, -328, 16, 1, 2, 3))
    assert imu.acc == (-10, 20, 2048) and imu.gyro == (164, -328, 16) and imu.mag == (1, 2, 3)
    assert msp.decode_motor(struct.pack("<8H", 1000, 1500, 2000, 1055, 0, 0, 0, 0))[:4] == (1000, 1500, 2000, 1055)
    b = msp.decode_battery_state(struct.pack("<BHBHhBH", 4, 1500, 168, 321, -250, 1, 1680))
    assert (b.cells, b.voltage_v, b.current_a, b.mah_drawn, b.state) == (4, 16.8, -2.5, 321, 1)
    a = msp.decode_analog(struct.pack("<BHHhH", 168, 10, 1023, 1234, 1681))
    assert (a.voltage_v, a.current_a, a.rssi, a.cells) == (16.81, 12.34, 1023, None)
    # STATUS_EX with one extra flight-mode byte (bit 33: the 34th box) and RXLOSS + CALIB (bits 2, 12)
    st = msp.decode_status_ex(
        struct.pack("<HHHIBHBBB", 125, 0, 0x23, 0x00010001, 0, 153, 4, 0, 1)
        + b"\x02"
        + bytes([29])
        + struct.pack("<I", 1 << 2 | 1 << 12)
        + b"\x01"
    )
    assert st.cycle_time_us == 125 and st.armed and st.mode_flags == 1 << 33 | 1 << 16 | 1
    assert st.arming_disabled == ("RXLOSS", "CALIB") and st.reboot_required and st.cpu_load_percent == 15.3
    ranges = msp.decode_mode_ranges(bytes([0, 0, 32, 48, 50, 1, 32, 48]) + bytes(4 * 18))
    assert ranges == (msp.ModeRange(0, 0, 1700, 2100), msp.ModeRange(50, 1, 1700, 2100))
    assert ranges[0].contains(2000) and not ranges[0].contains(2100) and not ranges[0].contains(1000)
    assert msp.decode_box_ids(bytes([0, 1, 50])) == (0, 1, 50)
    assert msp.decode_box_names(b"ARM;ANGLE;MSP OVERRIDE;") == ("ARM", "ANGLE", "MSP OVERRIDE")
    assert msp.decode_rx_map(bytes([0, 1, 3, 2, 4, 5, 6, 7])) == (0, 1, 3, 2, 4, 5, 6, 7)
    rx = msp.decode_rx_config(bytes.fromhex("006c07dc051a0400750343080000"))  # the SITL's reply
    assert (rx.maxcheck, rx.midrc, rx.mincheck, rx.rx_min_usec, rx.rx_max_usec) == (1900, 1500, 1050, 885, 2115)
    t = msp.decode_rc_tuning(
        bytes([100, 0, 100, 100, 100, 0, 50, 0, 0, 0, 0, 100, 100, 0, 0, 100]) + _limits() + b"\x03\x32"
    )
    assert t.rates_type == 3 and t.srate == (100, 100, 100) and t.rc_rate == (100, 100, 100) and t.rate_limit[0] == 1998
    info = msp.decode_board_info(b"SITL" + struct.pack("<HBB", 0, 0, 0) + b"\x04SITL\x00")
    assert (info.board_id, info.target_name, info.board_name) == ("SITL", "SITL", "")
    assert msp.decode_api_version(b"\x00\x01\x2f") == (0, 1, 47) and msp.decode_fc_variant(b"BTFL") == "BTFL"
    with pytest.raises(msp.MspError, match="MSP_ATTITUDE payload of 4 bytes"):
        msp.decode_attitude(b"\0" * 4)


def _limits() -> bytes:
    return struct.pack("<3H", 1998, 1998, 1998)


# -- frames: Betaflight's angles → R ------------------------------------------------------------------------
def test_betaflight_angles_become_enu_flu_rotations():
    east, north, _ = np.eye(3)
    R = rotation_from_betaflight(0.0, 0.0, 0.0)  # heading 0: facing north
    np.testing.assert_allclose(R @ [1, 0, 0], north, atol=1e-12)
    np.testing.assert_allclose(rotation_from_betaflight(0.0, 0.0, 90.0) @ [1, 0, 0], east, atol=1e-12)
    R = rotation_from_betaflight(30.0, 0.0, 90.0)  # right wing down: the left wing (body +y) rises
    assert (R @ [0, 1, 0])[2] == pytest.approx(math.sin(math.radians(30)))
    R = rotation_from_betaflight(0.0, 20.0, 90.0)  # pitch > 0 is nose down in Betaflight
    assert (R @ [1, 0, 0])[2] == pytest.approx(-math.sin(math.radians(20)))
    rng = np.random.default_rng(3)
    for r, p, h in rng.uniform([-180, -89, 0], [180, 89, 360], (20, 3)):
        direct = rot_z(math.radians(90 - h)) @ rot_y(math.radians(p)) @ rot_x(math.radians(r))
        np.testing.assert_allclose(rotation_from_betaflight(r, p, h), direct, atol=1e-12)
        ned = rot_z(math.radians(h)) @ rot_y(math.radians(-p)) @ rot_x(math.radians(r))  # heading, pitch up, roll
        np.testing.assert_allclose(rotation_from_betaflight(r, p, h), rotation_from_ned_frd(ned), atol=1e-12)
    # Seen on the SITL (fed the NED/FRD quaternion of Rz(120°) Ry(-15°) Rx(10°)): MSP_ATTITUDE 100, -150, 330.
    fed = rot_z(math.radians(120)) @ rot_y(math.radians(-15)) @ rot_x(math.radians(10))
    assert _angle(rotation_from_betaflight(10.0, -15.0, 330.0), fed) < 1e-9


# -- the attitude-to-rate law --------------------------------------------------------------------------------
def test_rate_law_with_zero_error_is_the_reference_rate_in_the_body_frame():
    rng = np.random.default_rng(0)
    for _ in range(20):
        R = _expm(rng.normal(size=3))
        w = rng.normal(size=3)
        np.testing.assert_allclose(rate_command(R, R, w, np.array([4.0, 4.0, 1.5])), w, atol=1e-12)
        Rd = _expm(rng.normal(size=3))
        np.testing.assert_allclose(rate_command(Rd, Rd, w, [1.0, 1.0, 1.0]), (Rd.T @ Rd) @ w, atol=1e-12)
    # batches: (N, 3, 3) in, (N, 3) out, row by row the same
    Rs = np.stack([_expm(rng.normal(size=3)) for _ in range(5)])
    Rds = np.stack([_expm(rng.normal(size=3)) for _ in range(5)])
    ws = rng.normal(size=(5, 3))
    batch = rate_command(Rs, Rds, ws, [4.0, 4.0, 1.5])
    for i in range(5):
        np.testing.assert_allclose(batch[i], rate_command(Rs[i], Rds[i], ws[i], [4.0, 4.0, 1.5]), atol=1e-12)


def test_rate_law_opposes_a_small_rotation_error():
    rng = np.random.default_rng(1)
    k = np.array([4.0, 4.0, 1.5])
    for _ in range(50):
        Rd = _expm(rng.normal(size=3))
        xi = rng.normal(size=3)
        xi /= np.linalg.norm(xi)
        R = Rd @ _expm(0.01 * xi)  # the body rotated by 0.01 rad about xi away from R_d
        w = rate_command(R, Rd, np.zeros(3), k)
        assert float(w @ xi) < 0.0  # it turns back
        np.testing.assert_allclose(w, -k * 0.01 * xi, atol=1e-5)  # e_R ≈ 0.01 xi


def test_rate_law_is_finite_on_any_finite_input():
    rng = np.random.default_rng(2)
    R = _expm(np.array([math.pi, 0.0, 0.0]))  # the 180° error, where e_R vanishes
    assert np.isfinite(rate_command(R, np.eye(3), np.zeros(3), [4, 4, 1.5])).all()
    for scale in (1e-9, 1.0, 1e3, 1e50):
        M = scale * rng.normal(size=(200, 3, 3))  # not even rotations
        w = scale * rng.normal(size=(200, 3))
        assert np.isfinite(rate_command(M, M[::-1], w, [4, 4, 1.5])).all()


# -- RC channels -------------------------------------------------------------------------------------------
def test_sticks_are_the_sitl_bridges_mapping():
    from rotorswarm.bridges.betaflight import rc_channels

    rng = np.random.default_rng(4)
    for _ in range(30):
        w = rng.normal(scale=10.0, size=3)
        m = float(rng.uniform(-0.2, 1.2))
        roll, pitch, yaw, thr = stick_values(w, m, (700.0, 700.0, 700.0), (0.005, 0.992))
        ref = rc_channels(w, m, True, 700.0, (0.005, 0.992))  # AETR: roll, pitch, throttle, yaw
        assert [roll, pitch, thr, yaw] == ref[:4]
    # roll NaN → centre, pitch huge → full, yaw -huge → full right stick (reversed), throttle NaN → lowest
    sticks = stick_values(np.array([np.nan, 1e9, -1e9]), float("nan"), (500, 500, 500), (0, 1))
    assert sticks == (1500, 2000, 2000, 1000)


def test_dithered_sticks_carry_their_rounding_so_their_running_sum_is_the_exact_one():
    """StickDither: every frame is whole microseconds in 1000..2000, and over any run of frames the sum sent
    differs from the exact sum by at most ½ µs per channel; rounding each frame alone loses a small rate."""
    rng = np.random.default_rng(11)
    dither = StickDither()
    exact = sent = np.zeros(4)
    for _ in range(2000):
        x = np.array([1500.0, 1500.0, 1500.0, 1300.0]) + rng.normal(scale=3.0, size=4)
        got = np.array(dither(x))
        assert np.all(got == np.round(got)) and np.all((got >= 1000) & (got <= 2000))
        exact, sent = exact + x, sent + got
        assert np.abs(sent - exact).max() <= 0.5 + 1e-9
    # A steady 1.4 deg/s at 1000 deg/s full stick is 0.7 µs off centre: rounded alone, every frame says 1501
    # (2 deg/s, 43 % too much); 0.4 µs (0.8 deg/s) rounds to nothing at all. Dithered, the mean is exact.
    for rate_deg_s in (1.4, 0.8, -0.3):
        w = np.radians([rate_deg_s, 0.0, 0.0])
        target = stick_targets(w, 0.5, (1000.0, 1000.0, 1000.0), (0.0, 1.0))
        alone = stick_values(w, 0.5, (1000.0, 1000.0, 1000.0), (0.0, 1.0))[0]
        d = StickDither()
        mean = np.mean([d(target)[0] for _ in range(1000)])
        assert abs(mean - target[0]) < 1e-3 < abs(alone - target[0])
    # At the ends of the stick the residual is bounded: a long saturation leaves no wind-up.
    d = StickDither()
    for _ in range(100):
        assert d(np.array([2400.0, 600.0, 1500.0, 1000.0])) == (2000, 1000, 1500, 1000)
    assert np.abs(d.residual).max() <= 0.5
    assert d(np.full(4, 1500.0)) == (1500, 1500, 1500, 1500)


def test_channels_go_to_the_receivers_order():
    internal = [1100, 1200, 1300, 1400, 1900] + [1000] * 11  # roll, pitch, yaw, throttle, AUX1, …
    assert raw_channels(internal, (0, 1, 3, 2, 4, 5, 6, 7), 16)[:5] == [1100, 1200, 1400, 1300, 1900]  # AETR1234
    taer = (1, 2, 3, 0, 4, 5, 6, 7)  # TAER1234: throttle on receiver channel 0, roll on 1, …
    assert raw_channels(internal, taer, 16)[:5] == [1400, 1100, 1200, 1300, 1900]


def test_blind_landing_thrust_profile():
    T = 20.0
    assert land_thrust(0.0, T, 0.5, 3.0, 0.1) == pytest.approx(18.0)
    t_acc = 0.5 / (0.1 * 9.80665)
    assert land_thrust(t_acc + 0.01, T, 0.5, 3.0, 0.1) == T
    assert land_thrust(t_acc + 6.01, T, 0.5, 3.0, 0.1) is None


def test_bad_link_config_is_refused_by_name():
    with pytest.raises(ConfigError, match=r"betaflight_link\.k_R"):
        BetaflightLinkConfig(k_R=(1.0, 0.0, 1.0))
    with pytest.raises(ConfigError, match=r"betaflight_link\.max_outstanding"):
        BetaflightLinkConfig(max_outstanding=1, max_unacked_rc=2)
    with pytest.raises(ConfigError, match=r"betaflight_link\.throttle_map"):
        BetaflightLinkConfig(throttle_map=(0.0, 0.0))


# -- a fake flight controller --------------------------------------------------------------------------------
def status_payload(modes: int = 0, flags: int = 0) -> bytes:
    return (
        struct.pack("<HHHIBHBBB", 125, 0, 0x23, modes, 0, 100, 4, 0, 0) + bytes([29]) + struct.pack("<I", flags) + b"\0"
    )


BOXES = (0, 1, 2, 27, 50)  # ARM, ANGLE, HORIZON, FAILSAFE, MSP OVERRIDE
OVERRIDE_BIT = 1 << 4


def fc_replies(override: bool = True, rx_msp: bool = False, cells: int = 4, volts: float = 16.0) -> dict[int, bytes]:
    """A Betaflight 4.6 on a real board: ARM on AUX1, MSP OVERRIDE (if ``override``) on AUX2, linear rates."""
    boxes = BOXES if override else BOXES[:-1]
    ranges = [0, 0, 32, 48] + ([50, 1, 32, 48] if override else [])
    return {
        msp.MSP_API_VERSION: b"\x00\x01\x2f",
        msp.MSP_FC_VARIANT: b"BTFL",
        msp.MSP_FC_VERSION: b"\x04\x06\x00",
        msp.MSP_BOARD_INFO: b"S405" + struct.pack("<HBB", 0, 0, 0) + b"\x09STM32F405\x00",
        msp.MSP_FEATURE_CONFIG: struct.pack("<I", msp.FEATURE_RX_MSP if rx_msp else msp.FEATURE_RX_SERIAL),
        msp.MSP_RX_MAP: bytes([0, 1, 3, 2, 4, 5, 6, 7]),
        msp.MSP_MODE_RANGES: bytes(ranges) + bytes(80 - len(ranges)),
        msp.MSP_BOXIDS: bytes(boxes),
        msp.MSP_BOXNAMES: b"".join(
            n + b";" for n in (b"ARM", b"ANGLE", b"HORIZON", b"FAILSAFE", b"MSP OVERRIDE")[: len(boxes)]
        ),
        msp.MSP_RC_TUNING: bytes([100, 0, 100, 100, 100, 0, 50, 0, 0, 0, 0, 100, 100, 0, 0, 100])
        + _limits()
        + b"\x03\x32",
        msp.MSP_ATTITUDE: struct.pack("<3h", 100, -150, 330),
        msp.MSP_RAW_IMU: struct.pack("<9h", 0, 0, 2048, 164, -328, 16, 0, 0, 0),
        msp.MSP_STATUS_EX: status_payload(OVERRIDE_BIT if override else 0),
        msp.MSP_MOTOR: struct.pack("<8H", 1000, 1000, 1000, 1000, 0, 0, 0, 0),
        msp.MSP_BATTERY_STATE: struct.pack("<BHBHhBH", cells, 1500, 0, 0, 0, 0, round(100 * volts)),
        msp.MSP_RC: struct.pack("<16H", *([1500] * 3 + [1000] * 13)),
    }


class FakeFc:
    """Answers MSP requests from canned payloads, over TCP (loopback) or a pty standing in for a serial port.

    ``paused`` holds requests unanswered (a lockstep SITL whose simulated time stands still) until
    :meth:`release`. RC frames update ``MSP_RC`` (the override's effect, unless ``rc_follows`` is False).
    """

    def __init__(
        self, replies: dict[int, bytes], serial: bool = False, silent: bool = False, answers_hz: float | None = None
    ) -> None:
        self.replies = replies
        self.silent = silent
        self.answer_period = 1.0 / answers_hz if answers_hz else 0.0
        self.paused = False
        self.rc_follows = True
        self.pending: list[msp.MspFrame] = []
        self.requests: list[tuple[float, int]] = []
        self.rc_frames: list[tuple[int, ...]] = []
        self.lock = threading.Lock()
        self.stop = False
        self.parser = msp.MspParser("<")
        self.conn: socket.socket | None = None
        if serial:
            self.master, self.slave = os.openpty()
            self.address = f"{os.ttyname(self.slave)}:115200"
        else:
            self.srv = socket.socket()
            self.srv.bind(("127.0.0.1", 0))
            self.srv.listen(1)
            self.address = f"tcp:127.0.0.1:{self.srv.getsockname()[1]}"
            self.master = None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _read(self) -> bytes:
        if self.master is not None:
            r, _, _ = select.select([self.master], [], [], 0.01)
            try:
                return os.read(self.master, 4096) if r else b""
            except OSError:
                return b""
        if self.conn is None:
            r, _, _ = select.select([self.srv], [], [], 0.01)
            if r:
                self.conn, _ = self.srv.accept()
            return b""
        r, _, _ = select.select([self.conn], [], [], 0.01)
        return self.conn.recv(4096) if r else b""

    def _write(self, data: bytes) -> None:
        try:
            if self.master is not None:
                os.write(self.master, data)
            elif self.conn is not None:
                self.conn.sendall(data)
        except OSError:  # the link went away
            pass

    def _serve(self) -> None:
        while not self.stop:
            try:
                data = self._read()
            except OSError:
                return
            for f in self.parser.feed(data):
                with self.lock:
                    self.requests.append((time.monotonic(), f.command))
                    if self.silent:
                        continue
                    if self.paused:
                        self.pending.append(f)
                        continue
                self._answer(f)

    def _answer(self, f: msp.MspFrame) -> None:
        if self.answer_period:  # one message per serial task run, like Betaflight at serial_update_rate_hz
            time.sleep(self.answer_period)
        if f.command == msp.MSP_SET_RAW_RC:
            ch = msp.decode_u16_list(f.payload)
            with self.lock:
                self.rc_frames.append(ch)
                if self.rc_follows:  # receiver order AETR → rcData order roll, pitch, yaw, throttle
                    internal = [ch[0], ch[1], ch[3], ch[2], *ch[4:]]
                    self.replies[msp.MSP_RC] = struct.pack(f"<{len(internal)}H", *internal)
            self._write(msp.encode_reply_v1(f.command))
            return
        payload = self.replies.get(f.command)
        self._write(msp.encode_reply_v1(f.command, payload or b"", error=payload is None))

    def release(self) -> int:
        with self.lock:
            todo, self.pending = self.pending, []
        for f in todo:
            self._answer(f)
        return len(todo)

    def close(self) -> None:
        self.stop = True
        self.thread.join(timeout=1)
        if self.master is not None:
            os.close(self.master)
            os.close(self.slave)
        else:
            if self.conn is not None:
                self.conn.close()
            self.srv.close()


@pytest.fixture
def fc():
    fakes: list[FakeFc] = []

    def make(**kw) -> FakeFc:
        opts = {k: kw.pop(k) for k in ("serial", "silent", "answers_hz") if k in kw}
        f = FakeFc(fc_replies(**kw), **opts)
        fakes.append(f)
        return f

    yield make
    for f in fakes:
        f.close()


def _open(fake: FakeFc, **cfg) -> BetaflightLink:
    link = BetaflightLink(VehicleAddress("betaflight", fake.address), config=BetaflightLinkConfig(**cfg))
    link.open()
    return link


def _wait(cond, timeout_s: float = 2.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


LEVEL = rot_z(math.radians(120)) @ rot_y(math.radians(-15)) @ rot_x(math.radians(10))  # the fake's attitude


def test_open_reads_identity_and_telemetry_is_converted(fc):
    fake = fc()
    link = _open(fake)
    try:
        assert link.info.variant == "BTFL" and link.info.version == (4, 6, 0) and link.path == "override"
        assert link.required_override_mask() == 0b11111
        assert _wait(lambda: link.telemetry() is not None and link.telemetry().rates is not None)
        assert _wait(lambda: all(getattr(link.telemetry(), k) is not None for k in ("attitude", "battery_v", "motors")))
        tel = link.telemetry()
        assert _angle(tel.attitude, LEVEL) < 1e-9
        np.testing.assert_allclose(tel.rates, np.radians([10.0, -20.0, 16 / 16.4]), rtol=1e-12)  # 164/16.4 deg/s
        np.testing.assert_allclose(tel.acceleration, [0.0, 0.0, 9.80665])  # 2048 counts per g on a real board
        assert tel.motors.tolist() == [0.0] * 4 and tel.battery_v == 16.0
        assert tel.mode == "ACRO+MSP OVERRIDE" and not tel.armed and not tel.failsafe
        assert _wait(lambda: link.check() == []), link.check()
    finally:
        link.close()


def test_a_flight_controller_without_the_override_mode_is_named_in_check(fc):
    link = _open(fc(override=False))
    try:
        assert link.path == ""
        assert _wait(lambda: link.telemetry() is not None)
        lines = link.check()
        assert any(ln.startswith("no MSP OVERRIDE mode on any AUX channel") for ln in lines), lines
        assert any("set msp_override_channels_mask = 31" in ln and "aux 1 50 1 1700 2100 0 0" in ln for ln in lines)
        link.send(0.0, 5.0, np.eye(3), np.zeros(3), np.eye(3))
        link.arm()
        time.sleep(0.1)
        assert link.counters["not sent (no command path)"] == 2
    finally:
        link.close()


def test_msp_as_the_receiver_is_used_only_when_allowed(fc):
    link = _open(fc(override=False, rx_msp=True))
    try:
        assert link.path == "" and any("feature RX_MSP" in ln for ln in link.check())
    finally:
        link.close()
    fake = fc(override=False, rx_msp=True)
    link = _open(fake, allow_msp_receiver=True)
    try:
        assert link.path == "receiver"
        assert _wait(lambda: link.telemetry() is not None and link.telemetry().battery_v is not None)
        assert _wait(lambda: link.check() == []), link.check()
        link.send(0.0, 5.0, np.eye(3), np.zeros(3), np.eye(3))
        assert _wait(lambda: len(fake.rc_frames) >= 3)  # the keepalive repeats it while disarmed
    finally:
        link.close()


def test_a_nan_setpoint_is_refused_counted_and_never_sent(fc):
    fake = fc()
    link = _open(fake)
    try:
        link.send(0.0, float("nan"), np.eye(3), np.zeros(3), np.eye(3))
        link.send(0.0, 5.0, np.full((3, 3), np.nan), np.zeros(3), np.eye(3))
        link.send(0.0, 5.0, np.eye(3), np.array([0.0, np.inf, 0.0]), np.eye(3))
        link.send(0.0, 5.0, np.eye(3), np.zeros(3), 2 * np.eye(3))
        time.sleep(0.15)
        assert link.counters["refused setpoint"] == 4 and link.last_refused.startswith("current attitude")
        assert not fake.rc_frames
        link.send(0.0, 5.0, np.eye(3), np.zeros(3), np.eye(3))
        assert _wait(lambda: len(fake.rc_frames) >= 1)
        assert all(1000 <= c <= 2000 for c in fake.rc_frames[0][:5])
    finally:
        link.close()


def test_an_address_nobody_answers_gives_a_link_error_naming_it(fc):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(LinkError, match=rf"betaflight:tcp:127\.0\.0\.1:{port}: cannot connect"):
        BetaflightLink(VehicleAddress("betaflight", f"tcp:127.0.0.1:{port}")).open()
    with pytest.raises(LinkError, match=r"betaflight:/dev/rotorswarm-no-such-port:57600: cannot connect"):
        BetaflightLink(VehicleAddress("betaflight", "/dev/rotorswarm-no-such-port:57600")).open()
    with pytest.raises(LinkError, match=r"betaflight:udp:1\.2\.3\.4: not an MSP address"):
        BetaflightLink(VehicleAddress("betaflight", "udp:1.2.3.4")).open()
    silent = fc(silent=True)  # accepts the connection, never answers
    t0 = time.monotonic()
    with pytest.raises(LinkError, match=rf"betaflight:{silent.address}: no MSP answer to MSP_API_VERSION within 0.5 s"):
        _open(silent, connect_timeout_s=0.5)
    assert time.monotonic() - t0 < 2.0


def test_serial_port_through_a_pty(fc):
    import serial  # noqa: F401  (pyserial: the link's serial transport)

    fake = fc(serial=True)
    link = _open(fake)
    try:
        assert link.info.board.target_name == "STM32F405"
        assert _wait(lambda: link.telemetry() is not None and link.telemetry().attitude is not None)
        assert _angle(link.telemetry().attitude, LEVEL) < 1e-9
        link.send(0.0, 5.0, np.eye(3), np.zeros(3), np.eye(3))
        assert _wait(lambda: len(fake.rc_frames) >= 1)
    finally:
        link.close()


def test_send_and_telemetry_never_wait_on_a_paused_lockstep_controller(fc):
    """A lockstep SITL answers only as simulated time advances: nothing may wait for it, requests stay
    bounded, replies to requests given up on are dropped as stale."""
    fake = fc()
    cfg = BetaflightLinkConfig(reply_timeout_s=0.1)
    link = BetaflightLink(VehicleAddress("betaflight", fake.address), config=cfg)
    link.open()
    try:
        assert _wait(lambda: link.telemetry() is not None)
        fake.paused = True
        time.sleep(0.05)
        n_before = len(fake.requests)
        calls, most = [], (0, 0)
        for i in range(60):  # 0.6 s of a 100 Hz agent, six reply timeouts
            t0 = time.perf_counter()
            link.send(i * 0.01, 8.0, LEVEL, np.zeros(3), LEVEL)
            link.telemetry()
            calls.append(time.perf_counter() - t0)
            live, given_up = link.outstanding()
            most = (max(most[0], live), max(most[1], live + given_up))
            time.sleep(0.01)
        # a call that waited for a reply would take the 0.1 s reply timeout at least (margins for a loaded machine)
        assert float(np.median(calls)) < 0.002 and max(calls) < 0.05, (np.median(calls), max(calls))
        assert most[0] <= cfg.max_outstanding and most[1] <= 2 * cfg.max_outstanding, most
        assert len(fake.requests) - n_before <= 2 * cfg.max_outstanding + 1  # bounded while nobody answers
        assert link.counters["superseded MSP_SET_RAW_RC"] > 40  # newest wins in the one-frame slot
        t_paused = time.monotonic()
        fake.paused = False
        assert fake.release() > 0
        assert _wait(lambda: link.counters.get("stale", 0) > 0)
        assert _wait(lambda: link.telemetry().received > t_paused + 0.05)  # fresh again
        assert _wait(lambda: len(fake.rc_frames) >= 2)
    finally:
        link.close()


def test_bench_mode_reads_but_never_sends_rc(fc):
    fake = fc()
    link = BetaflightLink(VehicleAddress("betaflight", fake.address), bench=True)
    link.open()
    try:
        for i in range(5):
            link.send(0.1 * i, 8.0, LEVEL, np.zeros(3), LEVEL)
        link.arm()
        link.land()
        link.disarm()
        assert _wait(lambda: link.telemetry() is not None and link.telemetry().attitude is not None)
        time.sleep(0.3)
        assert not fake.rc_frames and msp.MSP_SET_RAW_RC not in {c for _, c in fake.requests}
        whats = [e["what"] for e in link.bench_log]
        assert whats == ["MSP_SET_RAW_RC"] * 5 + ["arm", "land", "disarm"]
        assert len(link.bench_log[0]["channels"]) == 16 and link.counters["bench MSP_SET_RAW_RC"] == 5
    finally:
        link.close()


def test_arm_sends_the_switch_low_first_and_holds_the_throttle_until_armed(fc):
    fake = fc()
    link = _open(fake)
    try:
        link.send(0.0, 12.0, LEVEL, np.zeros(3), LEVEL)
        assert _wait(lambda: len(fake.rc_frames) >= 1)
        link.arm()
        assert _wait(lambda: any(f[4] == 2000 for f in fake.rc_frames))
        first_high = next(i for i, f in enumerate(fake.rc_frames) if f[4] == 2000)
        assert fake.rc_frames[first_high - 1][4] == 1000
        for _ in range(5):
            link.send(0.0, 12.0, LEVEL, np.zeros(3), LEVEL)
            time.sleep(0.02)
        assert fake.rc_frames[-1][4] == 2000 and fake.rc_frames[-1][2] == 1000  # throttle held: not armed yet
        fake.replies[msp.MSP_STATUS_EX] = status_payload(OVERRIDE_BIT | 1)  # Betaflight armed
        assert _wait(lambda: link.telemetry().armed)
        link.send(0.0, 12.0, LEVEL, np.zeros(3), LEVEL)
        assert _wait(lambda: fake.rc_frames[-1][2] > 1200)  # now the throttle follows the thrust
        link.disarm()
        assert _wait(lambda: fake.rc_frames[-1][4] == 1000 and fake.rc_frames[-1][2] == 1000)
    finally:
        link.close()


def test_check_names_a_channel_that_does_not_follow_and_a_low_battery(fc):
    fake = fc(volts=12.8)  # 4 cells
    fake.rc_follows = False  # MSP_RC keeps the pilot's values: the mask lacks the link's channels
    link = _open(fake)
    try:
        for _ in range(40):
            link.send(0.0, 12.0, LEVEL, np.zeros(3), LEVEL)
            time.sleep(0.02)
        assert _wait(lambda: any("throttle does not follow" in ln for ln in link.check()), 3.0), link.check()
        assert any(ln.startswith("battery 3.20 V/cell below 3.5") for ln in link.check())
        fake.replies[msp.MSP_STATUS_EX] = status_payload(0, 1 << 2)  # override off, RXLOSS
        assert _wait(lambda: any(ln.startswith("MSP OVERRIDE is off (the pilot's AUX2") for ln in link.check()))
        assert "arming disabled by RXLOSS" in link.check()
        fake.paused = True
        assert _wait(lambda: any(ln.startswith("no telemetry for") for ln in link.check()), 2.0)
    finally:
        link.close()


def test_check_says_when_msp_answers_too_slowly_for_the_rc_rate(fc):
    link = _open(fc(answers_hz=40.0))  # Betaflight's default serial_update_rate_hz = 100, shared with telemetry
    try:
        for _ in range(150):  # 1.5 s of a 100 Hz agent
            link.send(0.0, 8.0, LEVEL, np.zeros(3), LEVEL)
            time.sleep(0.01)
        assert any("set serial_update_rate_hz = 2000" in ln for ln in link.check()), link.check()
        summary = link_summary(link)
        assert summary["path"] == "override" and summary["counters"]["superseded MSP_SET_RAW_RC"] > 30
    finally:
        link.close()


def test_a_rate_profile_that_is_not_linear_is_named_with_the_fix():
    def info(tuning: bytes) -> FcInfo:
        board = msp.BoardInfo("S405", 0)
        return FcInfo("BTFL", (4, 6, 0), (0, 1, 47), board, 0, (0, 1, 3, 2), (), (), (), msp.decode_rc_tuning(tuning))

    linear = bytes([67, 0, 67, 67, 50, 0, 50, 0, 0, 0, 0, 50, 67, 0, 0, 100]) + _limits() + b"\x03\x32"
    assert info(linear).rate_problems() == [] and info(linear).max_rates_deg_s() == (670.0, 670.0, 500.0)
    stock = bytes([100, 0, 70, 70, 70, 0, 50, 30, 0, 0, 0, 100, 100, 0, 0, 100]) + _limits() + b"\x00\x32"
    lines = info(stock).rate_problems()  # BETAFLIGHT rates, thr_expo 30
    assert (
        lines[0].startswith("rates are not linear (rates_type BETAFLIGHT)") and "`set rates_type = ACTUAL`" in lines[0]
    )
    assert "`set roll_rc_rate = 70`" in lines[0] and lines[1].startswith("thr_expo = 30")


# -- the real Betaflight 4.6 SITL ---------------------------------------------------------------------------
def _sitl_binary() -> Path | None:
    from rotorswarm.bridges.firmware import SitlError, find_sitl

    try:
        return find_sitl()
    except SitlError:
        return None


@pytest.mark.serial
@pytest.mark.skipif(_sitl_binary() is None, reason="Betaflight SITL not built (`make sitl`)")
def test_the_link_flies_the_betaflight_sitl_through_msp_override():
    """Stock Betaflight 4.6 SITL: ARM on AUX1, MSP OVERRIDE on AUX2 (the "pilot" is the SITL's UDP RC,
    which holds AUX2 high), msp_override_channels_mask = 31. The link reads the attitude fed to the SITL,
    its RC arrives (MSP_RC), it arms, the motors follow its thrust, a paused (SIGSTOP) SITL never stalls
    it, the pilot's switch takes over, and the blind landing ends disarmed. Then the stock configuration
    without the override: check() says so, and with ``allow_msp_receiver`` the link flies MSP as the receiver."""
    from rotorswarm.bridges.betaflight import private_netns_command

    t0 = time.monotonic()
    r = subprocess.run(
        private_netns_command([sys.executable, str(Path(__file__).resolve()), "--sitl"]),
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    print(json.dumps(out, indent=1))
    assert out["path"] == "override" and out["board"] == "SITL"
    assert out["attitude_error_deg"] < 1.0 and out["attitude_error_deg_2"] < 1.0
    assert out["gyro_error_rad_s"] < 0.01 and out["acc_error_m_s2"] < 0.1
    assert out["check_ready"] == [], out["check_ready"]
    assert out["rc_readback"] == out["rc_sent"]  # roll, pitch, yaw, throttle as the link sent them
    assert out["pilot_aux2"] == 2000
    assert out["armed"] and abs(out["motor_mean"] - out["motor_command"]) < 0.02, out
    assert out["disarmed"]
    assert out["pause_worst_call_s"] < 0.005 and out["pause_most_live"] <= 4 and out["pause_fresh_again"]
    assert out["takeover_disarmed"] and any(ln.startswith("MSP OVERRIDE is off") for ln in out["takeover_check"])
    assert out["takeover_counted"] == 1
    assert out["landed_disarmed"] and out["land_s"] < 3.0
    rx = out["receiver"]  # mask 0, no UDP RC: MSP is the SITL's receiver
    assert rx["refused_path"] == "" and any(
        ln.startswith("no MSP OVERRIDE mode on any AUX channel") for ln in rx["refused_check"]
    )
    assert any("feature RX_MSP" in ln for ln in rx["refused_check"])
    assert rx["path"] == "receiver" and rx["ready"] and rx["armed"] and rx["disarmed"], rx
    assert rx["rc_readback"] == rx["rc_sent"]
    assert time.monotonic() - t0 < 90


def _sitl_scenario() -> dict:
    """Run inside a private network namespace: start the SITL, feed it, fly the link; return the facts."""
    from rotorswarm.bridges import betaflight as bf
    from rotorswarm.bridges.frames import quaternion_ned_frd

    extra = ("aux 1 50 1 1700 2100 0 0", "set msp_override_channels_mask = 31", "set serial_update_rate_hz = 2000")
    sitl = bf.BetaflightSitl(bf.BetaflightConfig(extra_cli=extra))
    t0 = time.monotonic()
    sitl.start()
    out: dict = {"start_s": round(time.monotonic() - t0, 2)}
    udp = bf.SitlLink()
    sim = {"R": LEVEL, "gyro": np.array([0.3, -0.2, 0.1]), "rc": [1500, 1500, 1000, 1500, 1000, 2000] + [1000] * 10}
    stop = threading.Event()

    def simulator() -> None:  # the vehicle held still at attitude sim["R"]; the pilot's receiver on UDP
        k = 0
        while not stop.is_set():
            t = time.monotonic() - t0
            R = sim["R"]
            pkt = bf.fdm_bytes(t, sim["gyro"], R.T @ [0.0, 0.0, 9.80665], R, np.zeros(3), np.zeros(3))
            v = list(bf.FDM.unpack(pkt))
            v[7:11] = quaternion_ned_frd(R)  # the SITL's attitude is a real FC's only for the NED/FRD quaternion
            udp.exchange(bf.FDM.pack(*v), 0.002)
            if k % 10 == 0:
                udp.send_rc(t, sim["rc"])
            k += 1
            time.sleep(0.001)

    th = threading.Thread(target=simulator, daemon=True)
    th.start()
    cfg = BetaflightLinkConfig(land_max_height_m=0.3)
    link = BetaflightLink(VehicleAddress("betaflight", "tcp:127.0.0.1:5761"), config=cfg)
    try:
        link.open()
        out["path"], out["board"] = link.path, link.info.board.board_id
        f_fed = LEVEL.T @ [0.0, 0.0, 9.80665]
        _wait(lambda: link.telemetry() is not None and link.telemetry().rates is not None, 3.0)
        time.sleep(0.3)
        tel = link.telemetry()
        out["attitude_error_deg"] = _angle(tel.attitude, LEVEL)
        out["gyro_error_rad_s"] = float(np.abs(tel.rates - sim["gyro"]).max())
        out["acc_error_m_s2"] = float(np.abs(tel.acceleration - f_fed).max())
        other = rot_z(math.radians(-70)) @ rot_y(math.radians(25)) @ rot_x(math.radians(-30))
        sim["R"], sim["gyro"] = other, np.zeros(3)
        time.sleep(0.3)
        out["attitude_error_deg_2"] = _angle(link.telemetry().attitude, other)
        sim["R"] = R = LEVEL
        out["check_first"] = link.check()
        _wait(lambda: link.check() == [], 40.0)  # gyro and barometer calibration (CALIB), RX
        out["check_ready"] = link.check()
        out["ready_s"] = round(time.monotonic() - t0, 2)
        Rd = R @ rot_x(math.radians(5))  # 5° of roll error: roll stick 1510
        for i in range(20):
            link.send(i * 0.02, 10.0, Rd, np.zeros(3), R)
            time.sleep(0.02)
        time.sleep(0.3)  # MSP_RC at 5 Hz
        rc = link.rc_readback()[0]
        out["rc_readback"], out["rc_sent"] = list(rc[:4]), list(link.last_channels[:4])
        out["pilot_aux2"] = rc[5]
        link.arm()
        thrust = 15.0
        out["armed"] = _fly(link, R, thrust, lambda tel: tel.armed, 3.0)
        _fly(link, R, thrust, lambda tel: False, 0.5)
        tel = link.telemetry()
        out["motor_mean"] = float(np.mean(tel.motors))
        out["motor_command"] = float(link.thrust_scale.motor_command(thrust))
        link.disarm()
        out["disarmed"] = _wait(lambda: not link.telemetry().armed, 1.0)
        # a stalled flight controller (SIGSTOP for 0.6 s): nothing waits, requests stay bounded
        sitl.proc.send_signal(signal.SIGSTOP)
        worst, most = 0.0, 0
        try:
            for i in range(30):
                t1 = time.perf_counter()
                link.send(i * 0.02, 0.0, R, np.zeros(3), R)
                link.telemetry()
                worst = max(worst, time.perf_counter() - t1)
                most = max(most, link.outstanding()[0])
                time.sleep(0.02)
        finally:
            sitl.proc.send_signal(signal.SIGCONT)
        t_resume = time.monotonic()
        out["pause_worst_call_s"], out["pause_most_live"] = worst, most
        out["pause_fresh_again"] = _wait(lambda: link.telemetry().received > t_resume + 0.1, 2.0)
        # the pilot takes over: AUX2 low, so AUX1 is the pilot's again (low): Betaflight disarms
        _wait(lambda: link.check() == [], 5.0)
        link.arm()
        _fly(link, R, thrust, lambda tel: tel.armed, 3.0)
        sim["rc"] = [1500, 1500, 1000, 1500, 1000, 1000] + [1000] * 10
        out["takeover_disarmed"] = _fly(link, R, thrust, lambda tel: not tel.armed, 2.0)
        time.sleep(0.2)
        out["takeover_check"] = link.check()
        out["takeover_counted"] = link.counters.get("pilot took over", 0)
        sim["rc"] = [1500, 1500, 1000, 1500, 1000, 2000] + [1000] * 10
        _wait(lambda: link.check() == [], 5.0)
        link.arm()
        _fly(link, R, thrust, lambda tel: tel.armed, 3.0)
        _fly(link, R, thrust, lambda tel: False, 0.3)
        t_land = time.monotonic()
        link.land()
        out["landed_disarmed"] = _wait(lambda: not link.telemetry().armed and link.counters.get("landed", 0) > 0, 4.0)
        out["land_s"] = round(time.monotonic() - t_land, 2)
        out["counters"] = dict(link.counters)
        lat = sorted(link.rc_latency_s)
        out["rc_ack_latency_ms_p50"] = round(1000 * lat[len(lat) // 2], 2) if lat else None
    finally:
        stop.set()
        link.close()
        sitl.stop()
    return out


def _sitl_receiver_scenario() -> dict:
    """The stock configuration (no MSP OVERRIDE: mask 0) and no UDP RC, so MSP is the SITL's receiver
    (``feature RX_MSP``, its default): the link refuses it unless allowed, then flies through it."""
    from rotorswarm.bridges import betaflight as bf

    sitl = bf.BetaflightSitl(bf.BetaflightConfig())
    sitl.start()
    udp = bf.SitlLink()
    stop = threading.Event()

    def simulator() -> None:  # state only: no rc_packet ever, so the SITL's receiver stays MSP
        t0 = time.monotonic()
        while not stop.is_set():
            pkt = bf.fdm_bytes(time.monotonic() - t0, np.zeros(3), [0, 0, 9.80665], np.eye(3), np.zeros(3), np.zeros(3))
            udp.exchange(pkt, 0.002)
            time.sleep(0.001)

    threading.Thread(target=simulator, daemon=True).start()
    out: dict = {}
    address = VehicleAddress("betaflight", "tcp:127.0.0.1:5761")
    link = BetaflightLink(address)
    try:
        link.open()
        _wait(lambda: link.telemetry() is not None, 3.0)
        out["refused_path"], out["refused_check"] = link.path, link.check()
        link.close()
        link = BetaflightLink(address, config=BetaflightLinkConfig(allow_msp_receiver=True))
        link.open()
        out["path"] = link.path
        R = np.eye(3)
        link.send(0.0, 0.0, R, np.zeros(3), R)  # the keepalive carries it on: RXLOSS clears
        out["ready"] = _wait(lambda: link.check() == [], 40.0)
        out["check_ready"] = link.check()
        link.arm()
        out["armed"] = _fly(link, R, 12.0, lambda tel: tel.armed, 3.0)
        # MSP_RC (5 Hz) shows the frames the link sends (the throttle follows once Betaflight reports armed)
        _fly(link, R, 12.0, lambda tel: link.rc_readback()[0][:5] == link.last_channels[:5], 1.5)
        rc = link.rc_readback()[0]
        out["rc_readback"], out["rc_sent"] = list(rc[:5]), list(link.last_channels[:5])
        link.disarm()
        out["disarmed"] = _wait(lambda: not link.telemetry().armed, 1.0)
    finally:
        stop.set()
        link.close()
        sitl.stop()
    return out


def _fly(link: BetaflightLink, R: np.ndarray, thrust: float, until, timeout_s: float) -> bool:
    """Send a steady setpoint at 50 Hz until ``until(telemetry)`` or the timeout."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        link.send(0.0, thrust, R, np.zeros(3), R)
        tel = link.telemetry()
        if tel is not None and until(tel):
            return True
        time.sleep(0.02)
    return False


if __name__ == "__main__" and sys.argv[1:] == ["--sitl"]:
    result = _sitl_scenario()
    result["receiver"] = _sitl_receiver_scenario()
    print(json.dumps(result, default=float))
