"""The frames module against hand-worked cases (rotation matrices inside, quaternions at the edge)."""

from __future__ import annotations

import numpy as np
import pytest

from rotorswarm.bridges import frames as fr
from rotorswarm.errors import ConfigError
from rotorswarm.geometry import euler_to_rotation, rot_x, rot_z


def test_vectors_enu_ned_and_flu_frd_by_hand():
    # 1 m east, 2 m north, 3 m up  ->  2 m north, 1 m east, 3 m down.
    np.testing.assert_allclose(fr.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(fr.ned_to_enu([2.0, 1.0, -3.0]), [1.0, 2.0, 3.0])
    # 1 forward, 2 left, 3 up  ->  1 forward, 2 right negative, 3 down negative.
    np.testing.assert_allclose(fr.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    np.testing.assert_allclose(fr.frd_to_flu(fr.flu_to_frd([[1.0, 2.0, 3.0]])), [[1.0, 2.0, 3.0]])


def test_level_facing_east_is_heading_90_deg_in_ned():
    # rotorswarm yaw 0 faces +x = east; in NED that is heading +90 deg (clockwise from north).
    R_ned = fr.rotation_to_ned_frd(np.eye(3))
    np.testing.assert_allclose(R_ned @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # body forward -> east
    np.testing.assert_allclose(R_ned @ [0, 0, 1], [0, 0, 1], atol=1e-12)  # body down -> world down
    q = fr.quaternion_ned_frd(np.eye(3))
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-12)
    # facing north in rotorswarm (yaw +90 deg, counter-clockwise) is heading 0 in NED: identity.
    np.testing.assert_allclose(fr.rotation_to_ned_frd(rot_z(np.pi / 2)), np.eye(3), atol=1e-12)


def test_roll_right_is_positive_roll_in_both():
    # A right-wing-down roll of 10 deg: FLU rotation about x by +10 deg; FRD roll also +10 deg.
    a = np.deg2rad(10.0)
    R_ned = fr.rotation_to_ned_frd(rot_z(np.pi / 2) @ rot_x(a))  # facing north, rolled right
    np.testing.assert_allclose(R_ned, rot_x(a), atol=1e-12)
    # the body's right wing (FRD +y) points down-east: +y east component cos a, down component +sin a.
    np.testing.assert_allclose(R_ned @ [0, 1, 0], [0, np.cos(a), np.sin(a)], atol=1e-12)


def test_quaternion_known_values_and_orders():
    # 90 deg about z: q = (cos 45, 0, 0, sin 45).
    q = fr.quaternion_from_rotation(rot_z(np.pi / 2))
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(fr.wxyz_to_xyzw(q), [0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-12)
    np.testing.assert_allclose(fr.xyzw_to_wxyz(fr.wxyz_to_xyzw(q)), q)
    # 180 deg about x (trace -1, the branch that divides by a diagonal entry): q = (0, 1, 0, 0).
    np.testing.assert_allclose(fr.quaternion_from_rotation(np.diag([1.0, -1.0, -1.0])), [0, 1, 0, 0], atol=1e-12)


def test_quaternion_round_trip_many_attitudes():
    rng = np.random.default_rng(4)
    R = euler_to_rotation(*rng.uniform(-np.pi, np.pi, (3, 200)))
    q = fr.quaternion_from_rotation(R)
    assert q.shape == (200, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(fr.rotation_from_quaternion(q), R, atol=1e-10)
    # NED/FRD round trip is the identity.
    np.testing.assert_allclose(fr.rotation_from_ned_frd(fr.rotation_to_ned_frd(R)), R, atol=1e-12)


def test_bad_quaternion_is_refused_by_name():
    with pytest.raises(ConfigError, match="quaternion"):
        fr.rotation_from_quaternion([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ConfigError, match="quaternion"):
        fr.rotation_from_quaternion([np.nan, 0.0, 0.0, 1.0])


def test_thrust_scale_by_hand():
    s = fr.ThrustScale(4, 2e-5, 1000.0)  # T_max = 4 * 2e-5 * 1e6 = 80 N
    assert s.max_thrust == pytest.approx(80.0)
    assert s.normalized(20.0) == pytest.approx(0.25)
    assert s.motor_command(20.0) == pytest.approx(0.5)  # thrust goes with the square of the command
    assert s.thrust(0.5) == pytest.approx(40.0)
    assert s.normalized(-5.0) == 0.0 and s.normalized(500.0) == 1.0
    np.testing.assert_allclose(s.rotor_speed(np.array([0.5, 1.2, np.nan])), [500.0, 1000.0, 0.0])
    with pytest.raises(ConfigError, match="thrust"):
        s.normalized(np.nan)
    with pytest.raises(ConfigError, match=r"thrust\.c_T"):
        fr.ThrustScale(4, -1.0, 1000.0)
