"""The 6-DOF reference the inner loop tracks.

A multi-tilt tricopter tracks position and attitude independently, so one setpoint carries
both: position (local NED) with optional velocity and acceleration feed-forward, and ZYX
attitude with optional rate and acceleration feed-forward. Derivatives not given are zero,
which makes the SMC regulate to the point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from tiltswarm.rotation import Vec3

_ZERO: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class Setpoint6:
    """6-DOF setpoint. Units: m, m/s, m/s^2 (NED); rad, rad/s, rad/s^2 (ZYX Euler)."""

    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    vel_ned_m_s: Vec3 = _ZERO
    acc_ned_m_s2: Vec3 = _ZERO
    euler_rate_rad_s: Vec3 = _ZERO
    euler_acc_rad_s2: Vec3 = _ZERO

    @property
    def values6(self) -> tuple[float, ...]:
        """The reference ``(x_d, y_d, z_d, phi_d, theta_d, psi_d)``."""
        return (self.north_m, self.east_m, self.down_m, self.roll_rad, self.pitch_rad, self.yaw_rad)

    def invalid_field(self) -> str | None:
        """Name of the first field that is not finite, or None if every field is."""
        v, a, r, ra = (
            self.vel_ned_m_s,
            self.acc_ned_m_s2,
            self.euler_rate_rad_s,
            self.euler_acc_rad_s2,
        )
        total = (
            self.north_m + self.east_m + self.down_m + self.roll_rad + self.pitch_rad + self.yaw_rad
            + v[0] + v[1] + v[2] + a[0] + a[1] + a[2] + r[0] + r[1] + r[2] + ra[0] + ra[1] + ra[2]
        )  # fmt: skip
        if math.isfinite(total):  # an infinite or NaN field makes the sum infinite or NaN
            return None
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                for i, x in enumerate(v):
                    if not math.isfinite(x):
                        return f"{f.name}[{i}]"
            elif not math.isfinite(v):
                return f.name
        return None
