"""The state estimate the flight software consumes.

On a vehicle an estimator fuses sensors into this; in the SITL, ``sitl.sensors`` produces it
from ground truth with seeded noise and bias. Either way the flight software sees only this.
"""

from __future__ import annotations

from typing import NamedTuple


class StateEstimate(NamedTuple):
    """Vehicle state estimate. Position/velocity local NED; attitude ZYX Euler; rates FRD body.

    ``roll_rate_rad_s`` etc. are Euler-angle rates (eq. 8: ``Gamma(eta) omega_b``), which is
    what the sliding surfaces of eq. (15)-(17) differentiate; ``p_rad_s`` etc. are body rates.
    """

    time_s: float
    north_m: float
    east_m: float
    down_m: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    roll_rate_rad_s: float
    pitch_rate_rad_s: float
    yaw_rate_rad_s: float
    p_rad_s: float
    q_rad_s: float
    r_rad_s: float

    @property
    def position_ned_m(self) -> tuple[float, float, float]:
        return (self.north_m, self.east_m, self.down_m)

    @property
    def euler_rad(self) -> tuple[float, float, float]:
        return (self.roll_rad, self.pitch_rad, self.yaw_rad)

    @property
    def outputs6(self) -> tuple[float, ...]:
        """The measured 6-DOF output ``(x, y, z, phi, theta, psi)`` of the paper."""
        return (self.north_m, self.east_m, self.down_m, self.roll_rad, self.pitch_rad, self.yaw_rad)
