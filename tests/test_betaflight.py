"""Betaflight SITL in the loop: packets, channel mapping, clear errors, and real flights that must track.

The flights start the real Betaflight 4.6 SITL (built and cached by ``make sitl``) in a private network
namespace, arm it through MSP, and fly hover and a 1 m circle through its rate loop and mixer.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rotorswarm.bridges import betaflight as bf
from rotorswarm.bridges import sitl_flight
from rotorswarm.bridges.firmware import SitlError, find_sitl
from rotorswarm.bridges.msp import MspError, decode_v1, encode_v1
from rotorswarm.errors import ConfigError
from rotorswarm.vehicle.airframe import load_airframe


def test_packets_have_the_sitl_struct_sizes():
    assert bf.FDM.size == 144 and bf.RC.size == 40 and bf.SERVO.size == 16
    pkt = bf.fdm_bytes(1.5, np.array([0.1, 0.2, 0.3]), np.array([0, 0, 9.81]), np.eye(3), np.zeros(3), np.zeros(3))
    v = bf.FDM.unpack(pkt)
    assert v[0] == 1.5
    np.testing.assert_allclose(v[1:4], [0.1, -0.2, -0.3])  # gyro FRD
    np.testing.assert_allclose(v[4:7], [0, 0, -9.81])  # -specific force (FLU), the package simulator's sign
    # level, facing east (rotorswarm's yaw 0): NED heading 90°, the NED/FRD quaternion Betaflight reads
    np.testing.assert_allclose(v[7:11], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])
    assert v[-1] == pytest.approx(101325.0)


def test_rc_channels_map_rates_throttle_and_arm():
    ch = bf.rc_channels(np.deg2rad([250.0, -500.0, 100.0]), 0.5, True, 500.0, (0.0, 1.0))
    assert ch[:5] == [1750, 1000, 1500, 1400, 2000]  # roll, pitch, throttle, yaw (reversed), AUX1
    ch = bf.rc_channels(np.array([np.nan, 9e9, 0.0]), float("nan"), False, 500.0, (0.0, 1.0))
    assert ch[0] == 1500 and ch[1] == 2000 and ch[2] == 1000 and ch[4] == 1000  # never a NaN, always in range


def test_quadp_motor_order_of_the_quadroxl():
    order = bf.motor_to_rotor_order(load_airframe("quadroxl"))
    # Betaflight REAR, RIGHT, LEFT, FRONT -> rotors 2 (-x), 3 (-y), 4 (+y), 1 (+x).
    assert order.tolist() == [1, 2, 3, 0]
    with pytest.raises(ConfigError, match="airframe"):
        bf.motor_to_rotor_order(load_airframe("hexarotor"))


class _SlowedSitl:
    """sitl.c's clock-rate rule (updateState): two packets < 20 ms apart in their stamps set the rate to
    their stamps' gap over the real gap (here the bridge's 2 ms pacing); the PID loop answers only while
    the rate is near 1. It starts slowed, as a starved moment on a loaded machine leaves it."""

    host = "127.0.0.1"

    def __init__(self) -> None:
        self.rate, self.last, self.answered = 0.01, None, 0
        self.tx = self

    def sendto(self, data: bytes, addr: object) -> None:
        pass

    def drain(self) -> None:
        pass

    def send_rc(self, t: float, channels: list[int]) -> None:
        pass

    def exchange(self, fdm: bytes, timeout_s: float) -> np.ndarray | None:
        ts = bf.FDM.unpack(fdm)[0]
        if self.last is not None and 0.0 < ts - self.last < 0.02:
            self.rate = (ts - self.last) / 0.002
        self.last = ts
        if self.rate < 0.5:
            return None
        self.answered += 1
        return np.zeros(4)


def test_a_slowed_sitl_is_brought_back_to_its_clock_rate():
    """Skipping stamps on every missed reply would keep a slowed SITL slowed for ever (a modelled lock-up)."""
    from rotorswarm.control.registry import make_controller
    from rotorswarm.disturbance.mismatch import ModelMismatch
    from rotorswarm.sensing.imu import IMU
    from rotorswarm.sim.assembly import nominal_model

    af = load_airframe("quadroxl")
    law = make_controller("geotrack", nominal_model(af, ModelMismatch())[0], 1, {}, 100.0)
    sitl = _SlowedSitl()
    loop = bf.BetaflightLoop(law, af, IMU(1, 500.0), bf.BetaflightConfig(), sitl)
    still = (np.eye(3), np.zeros(3), np.zeros(3))
    replies = loop._still(still, 0.2, [1500] * bf.RC_CHANNELS)
    assert sitl.rate == pytest.approx(1.0, rel=0.3)
    assert len(replies) > 0.5 * 0.2 * 500  # most of the 0.2 s answered once resynchronised
    assert loop._misses_in_row == 0


def test_msp_frames_round_trip_and_bad_checksum():
    f = encode_v1(150, b"\x01\x02")
    assert f[:3] == b"$M<" and f[3] == 2 and f[4] == 150
    reply = b"$M>" + f[3:]
    assert decode_v1(reply) == (150, b"\x01\x02", len(reply))
    assert decode_v1(reply[:-1]) is None
    with pytest.raises(MspError, match="checksum"):
        decode_v1(reply[:-1] + bytes([reply[-1] ^ 0xFF]))


def test_bad_config_is_refused_by_name():
    with pytest.raises(ConfigError, match=r"betaflight\.max_rate_deg_s"):
        bf.BetaflightConfig(max_rate_deg_s=5000.0)
    with pytest.raises(ConfigError, match=r"betaflight\.arm_timeout_s"):
        bf.BetaflightConfig(arm_timeout_s=0.0)
    with pytest.raises(ConfigError, match=r"betaflight\.k_R"):
        bf.BetaflightConfig(k_R=(1.0, -1.0, 1.0))


def test_missing_sitl_gives_one_clear_line(tmp_path, monkeypatch, capsys):
    with pytest.raises(SitlError, match="make sitl"):
        find_sitl(tmp_path)
    monkeypatch.setenv("ROTORSWARM_SITL_DIR", str(tmp_path))
    monkeypatch.setattr(sitl_flight, "in_private_netns", lambda: True)
    assert sitl_flight.main(["hover@1"]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "Betaflight SITL not built" in lines[0], lines


def test_a_build_or_start_that_fails_says_why_in_one_line(tmp_path, monkeypatch):
    from rotorswarm.bridges import firmware

    monkeypatch.setattr(firmware.shutil, "which", lambda tool: None)
    with pytest.raises(SitlError, match=r"`gcc` is not installed") as e:
        firmware.build_sitl(tmp_path)
    assert "\n" not in str(e.value)
    # A "firmware" that exits at once (it opens no port, so the shared network is no exposure).
    sitl = bf.BetaflightSitl(binary=Path("/bin/false"), allow_shared_network=True)
    try:
        with pytest.raises(SitlError, match="exited with status 1 at start") as e:
            sitl.start()
        assert "\n" not in str(e.value)
    finally:
        sitl.stop()


def test_refuses_to_start_outside_a_private_namespace(monkeypatch):
    monkeypatch.setattr(bf, "in_private_netns", lambda: False)
    with pytest.raises(SitlError, match="private network namespace"):
        bf.BetaflightSitl(binary=find_sitl())


@pytest.mark.slow
def test_betaflight_sitl_flies_hover_and_circle_and_tracks():
    """The real firmware in the loop: it arms, hovers and flies the 1 m circle at 1 m/s, and tracks.

    Bounds (margins for a loaded machine; measured 0.6-0.8 cm and 2.1-2.9 cm, docs/bridges.md): hover
    within 10 cm RMS, the circle (after its 5 s settle window) within 15 cm RMS and within 3x the error of
    rotorswarm's own attitude loop on the same flight + 5 cm, Betaflight armed to the end. A wrong sign,
    motor order or thrust map loses the vehicle (metres of error).
    """
    r = subprocess.run(
        [sys.executable, "-m", "rotorswarm.bridges.sitl_flight", "hover@3", "circle@8"],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {row["scenario"]: row for row in map(json.loads, r.stdout.strip().splitlines())}
    hover, circle = rows["hover"], rows["circle"]
    for row in (hover, circle):
        assert row["armed_at_end"] and not row["betaflight"]["lost"], (row["disarmed_at_s"], row["disarm_reasons"])
        assert row["missed"] < 0.25 * row["exchanges"]
    assert hover["betaflight"]["sim_time_s"] == pytest.approx(3.0)
    assert circle["betaflight"]["sim_time_s"] == pytest.approx(8.0)
    assert hover["betaflight"]["rmse_m"] < 0.10
    assert circle["betaflight"]["rmse_m"] < 0.15
    assert circle["betaflight"]["rmse_m"] < 3 * circle["own"]["rmse_m"] + 0.05
    assert circle["betaflight"]["max_tilt_deg"] > 3.0  # it really banked around the circle
