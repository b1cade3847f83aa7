"""Rotations in the paper's conventions (Section 2.1), as plain-Python scalar math.

Frames: the earth frame is local NED (x north, y east, z down); the body frame is FRD
(x forward, y right, z down). Attitude is a unit quaternion ``q_wxyz`` that rotates body
vectors into NED, and equivalently the ZYX Euler angles ``(phi, theta, psi)`` = (roll, pitch,
yaw) of eq. (1): ``R_e^b(eta)`` takes NED vectors into the body frame and ``R_b^e`` is its
transpose.

Scalars and tuples are used on purpose: these functions run several times per physics step,
where small numpy arrays cost more than the arithmetic. They are flight kernels
(:mod:`tiltswarm.jit`): the compiled vehicle step calls them compiled.
"""

from __future__ import annotations

import math

from tiltswarm.jit import kernel

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@kernel
def quat_from_euler(phi: float, theta: float, psi: float) -> Quat:
    """Quaternion (w, x, y, z), body to NED, from ZYX Euler angles in radians."""
    cr, sr = math.cos(0.5 * phi), math.sin(0.5 * phi)
    cp, sp = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cy, sy = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


@kernel
def euler_from_quat(qw: float, qx: float, qy: float, qz: float) -> Vec3:
    """ZYX Euler angles (phi, theta, psi) in radians from a unit quaternion (w, x, y, z)."""
    sinp = 2.0 * (qw * qy - qz * qx)
    sinp = 1.0 if sinp > 1.0 else (-1.0 if sinp < -1.0 else sinp)
    return (
        math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy)),
        math.asin(sinp),
        math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz)),
    )


@kernel
def body_to_ned(qw: float, qx: float, qy: float, qz: float, v: Vec3) -> Vec3:
    """Rotate a body-frame vector into NED (``R_b^e v``)."""
    x, y, z = v
    # v + 2 w (u x v) + 2 u x (u x v), u = (qx, qy, qz)
    tx = 2.0 * (qy * z - qz * y)
    ty = 2.0 * (qz * x - qx * z)
    tz = 2.0 * (qx * y - qy * x)
    return (
        x + qw * tx + (qy * tz - qz * ty),
        y + qw * ty + (qz * tx - qx * tz),
        z + qw * tz + (qx * ty - qy * tx),
    )


@kernel
def ned_to_body(qw: float, qx: float, qy: float, qz: float, v: Vec3) -> Vec3:
    """Rotate a NED vector into the body frame (``R_e^b v``, eq. 1)."""
    return body_to_ned(qw, -qx, -qy, -qz, v)


@kernel
def rotation_ned_to_body(phi: float, theta: float, psi: float) -> tuple[Vec3, Vec3, Vec3]:
    """The matrix ``R_e^b(eta)`` of eq. (1), as three rows."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cs, ss = math.cos(psi), math.sin(psi)
    return (
        (ct * cs, ct * ss, -st),
        (sf * st * cs - cf * ss, sf * st * ss + cf * cs, sf * ct),
        (cf * st * cs + sf * ss, cf * st * ss - sf * cs, cf * ct),
    )


@kernel
def euler_rates(phi: float, theta: float, p: float, q: float, r: float) -> Vec3:
    """Euler-angle rates from body rates, ``eta_dot = Gamma(eta) omega_b`` (eq. 2, 8)."""
    sf, cf = math.sin(phi), math.cos(phi)
    ct = math.cos(theta)
    tt = math.tan(theta)
    return (
        p + (sf * q + cf * r) * tt,
        cf * q - sf * r,
        (sf * q + cf * r) / ct,
    )


@kernel
def wrap_pi(angle: float) -> float:
    """Wrap an angle in radians to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
