import math

import numpy as np
import pytest

from tiltswarm.rotation import (
    body_to_ned,
    euler_from_quat,
    euler_rates,
    ned_to_body,
    quat_from_euler,
    rotation_ned_to_body,
    wrap_pi,
)

rng = np.random.default_rng(1)
ANGLES = [tuple(a) for a in rng.uniform([-3, -1.5, -3], [3, 1.5, 3], size=(50, 3))]


@pytest.mark.parametrize("eta", ANGLES)
def test_euler_quaternion_round_trip(eta):
    back = euler_from_quat(*quat_from_euler(*eta))
    assert np.allclose(back, eta, atol=1e-9)


@pytest.mark.parametrize("eta", ANGLES)
def test_quaternion_rotation_matches_eq1(eta):
    R = np.array(rotation_ned_to_body(*eta))  # R_e^b of eq. (1)
    q = quat_from_euler(*eta)
    v = (0.3, -1.2, 2.5)
    assert np.allclose(ned_to_body(*q, v), R @ v, atol=1e-12)
    assert np.allclose(body_to_ned(*q, v), R.T @ v, atol=1e-12)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_euler_rates_match_numerical_derivative_of_attitude():
    eta = (0.2, -0.3, 1.0)
    omega = (0.4, -0.2, 0.7)
    q = np.array(quat_from_euler(*eta))
    h = 1e-6
    qw, qx, qy, qz = q
    p, qq, r = omega
    dq = 0.5 * np.array(
        [
            -(qx * p + qy * qq + qz * r),
            qw * p + qy * r - qz * qq,
            qw * qq + qz * p - qx * r,
            qw * r + qx * qq - qy * p,
        ]
    )
    eta2 = euler_from_quat(*(q + h * dq))
    num = (np.array(eta2) - np.array(eta)) / h
    assert np.allclose(euler_rates(eta[0], eta[1], *omega), num, atol=1e-5)


def test_wrap_pi():
    assert wrap_pi(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_pi(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert wrap_pi(0.1) == pytest.approx(0.1)
