import numpy as np
import pytest

from rotorswarm.geometry import (
    attitude_from_thrust_and_yaw,
    cross,
    euler_to_rotation,
    expm_so3,
    gram_schmidt_reference,
    hat,
    project_to_so3,
    rotation_angle,
    rotation_to_euler,
    vee,
)

rng = np.random.default_rng(0)


def test_hat_is_cross_product_and_vee_inverts_it():
    a, b = rng.normal(size=(20, 3)), rng.normal(size=(20, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", hat(a), b), np.cross(a, b), atol=1e-12)
    np.testing.assert_allclose(cross(a, b), np.cross(a, b), atol=1e-12)
    np.testing.assert_allclose(vee(hat(a)), a)
    # (3.2): the last row of Q(ω) is (−q, p, 0) — erratum 1 fixes (2.24).
    np.testing.assert_allclose(hat([1.0, 2.0, 3.0])[2], [-2.0, 1.0, 0.0])


def test_euler_round_trip_and_2_6():
    rpy = np.array([0.3, -0.4, 2.0])
    R = euler_to_rotation(*rpy)
    np.testing.assert_allclose(rotation_to_euler(R), rpy, atol=1e-12)
    ph, th, ps = rpy
    # First column and last row of (2.6), which are printed correctly.
    np.testing.assert_allclose(R[:, 0], [np.cos(ps) * np.cos(th), np.cos(th) * np.sin(ps), -np.sin(th)])
    np.testing.assert_allclose(R[2], [-np.sin(th), np.cos(th) * np.sin(ph), np.cos(ph) * np.cos(th)])


def test_expm_is_a_rotation_of_the_right_angle():
    phi = rng.normal(size=(50, 3))
    R = expm_so3(phi)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    ang = np.linalg.norm(phi, axis=1)
    expected = np.where(ang % (2 * np.pi) > np.pi, 2 * np.pi - ang % (2 * np.pi), ang % (2 * np.pi))
    np.testing.assert_allclose(rotation_angle(R), expected, atol=1e-9)
    np.testing.assert_allclose(expm_so3(np.zeros(3)), np.eye(3))


def test_project_to_so3():
    R = expm_so3(rng.normal(size=3))
    Rn = project_to_so3(R + 1e-3 * rng.normal(size=(3, 3)))
    assert abs(np.linalg.det(Rn) - 1) < 1e-12
    assert np.abs(Rn - R).max() < 5e-3


@pytest.mark.parametrize("seed", range(5))
def test_reference_attitude_derivatives_match_finite_differences(seed):
    """Ω and Ω̇ of the thrust-and-yaw attitude (2.17)–(2.19) against central differences."""
    r = np.random.default_rng(seed)
    c = r.normal(size=(4, 3)) + np.array([[0, 0, 12.0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    yc = r.normal(size=3)

    def at(t):
        f = c[0] + c[1] * t + c[2] * t**2 / 2 + c[3] * t**3 / 6
        df = c[1] + c[2] * t + c[3] * t**2 / 2
        ddf = c[2] + c[3] * t
        y = yc[0] + yc[1] * t + yc[2] * t**2 / 2
        return attitude_from_thrust_and_yaw(f, df, ddf, y, yc[1] + yc[2] * t, yc[2])

    h = 1e-5
    R, W, dW = at(0.0)
    Rp, Wp, _ = at(h)
    Rm, Wm, _ = at(-h)
    np.testing.assert_allclose(W, vee(R.T @ (Rp - Rm) / (2 * h)), atol=1e-7)
    np.testing.assert_allclose(dW, (Wp - Wm) / (2 * h), atol=1e-6)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    f0 = c[0] / np.linalg.norm(c[0])
    np.testing.assert_allclose(R[:, 2], f0, atol=1e-12)


def test_attitude_from_thrust_is_batched():
    f = rng.normal(size=(2, 5, 3)) + np.array([0.0, 0.0, 10.0])
    R, W, _ = attitude_from_thrust_and_yaw(f, np.zeros_like(f), np.zeros_like(f), np.zeros((2, 5)))
    assert R.shape == (2, 5, 3, 3) and W.shape == (2, 5, 3)
    np.testing.assert_allclose(W, 0.0, atol=1e-12)


def test_gram_schmidt_reference_keeps_heading_and_is_proper():
    """(3.8)–(3.9) with erratum 2: det R_ref = +1 and the current heading is kept."""
    R = euler_to_rotation(0.1, -0.2, 1.0)
    r3 = np.array([0.2, -0.1, 1.0])
    r3 /= np.linalg.norm(r3)
    Rr = gram_schmidt_reference(r3, R)
    assert abs(np.linalg.det(Rr) - 1) < 1e-12
    np.testing.assert_allclose(Rr[:, 2], r3)
    # The second column is the current r2 made orthogonal to r3 (3.9a–b).
    r2 = R[:, 1] - (R[:, 1] @ r3) * r3
    np.testing.assert_allclose(Rr[:, 1], r2 / np.linalg.norm(r2))


@pytest.mark.parametrize("scale", [1e-9, 1e-5, 1e-2, 1.0, 3.0])
def test_compiled_exponential_equals_the_matrix_exponential(scale):
    # expm_so3 is a compiled Rodrigues formula: it must equal the series exp(hat(φ)) at every size,
    # across the switch to the Taylor coefficients (θ² < 1e-12), and broadcast over leading dimensions.
    from scipy.linalg import expm

    phi = rng.normal(size=(4, 5, 3)) * scale
    R = expm_so3(phi)
    assert R.shape == (4, 5, 3, 3)
    for idx in np.ndindex(4, 5):
        np.testing.assert_allclose(R[idx], expm(hat(phi[idx])), atol=1e-13, rtol=0)


def test_small_kernels_broadcast_and_name_a_wrong_shape():
    a = rng.normal(size=(6, 3))
    np.testing.assert_allclose(cross(a, [0.0, 0.0, 1.0]), np.cross(a, [0.0, 0.0, 1.0]), atol=1e-15)
    np.testing.assert_allclose(vee(rng.normal(size=(2, 3, 3, 3))).shape, (2, 3, 3))
    M = rng.normal(size=(3, 3))
    np.testing.assert_allclose(vee(M), vee(0.5 * (M - M.T)))  # only the skew part counts
    for fn, bad in ((hat, np.zeros(2)), (vee, np.zeros((3, 2))), (expm_so3, np.zeros(4)), (cross, np.zeros(2))):
        args = (bad, bad) if fn is cross else (bad,)
        with pytest.raises(ValueError, match="expected shape"):
            fn(*args)


def test_integer_input_is_taken_as_float():
    np.testing.assert_allclose(hat([1, 2, 3]), hat([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(expm_so3([0, 0, 0]), np.eye(3))


def test_saturate_bounds_the_norm_and_keeps_the_direction():
    from rotorswarm.geometry import saturate

    rng = np.random.default_rng(3)
    v = rng.normal(size=(50, 3)) * 5.0
    bound = rng.uniform(0.5, 4.0, 50)
    out = saturate(v, bound)
    n_in, n_out = np.linalg.norm(v, axis=1), np.linalg.norm(out, axis=1)
    assert np.all(n_out <= bound + 1e-12)
    assert np.allclose(n_out, np.minimum(n_in, bound))
    assert np.allclose(np.cross(out, v), 0.0) and np.all(np.sum(out * v, axis=1) > 0)
    assert np.array_equal(saturate(v, 1e9), v)  # within the bound: as it is (a scalar bound)
    assert np.array_equal(saturate(np.zeros(3), 1.0), np.zeros(3))
