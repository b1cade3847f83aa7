"""Reference trajectories for the inner loop (pure functions of time).

Each returns a :class:`~onboard.setpoint.Setpoint6` carrying its velocity and acceleration
feed-forward, so that the SMC tracks it with the derivatives of eq. (15)-(23).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.setpoint import Setpoint6


def smooth_ramp(t_s: float, ramp_s: float) -> tuple[float, float, float]:
    """``(G, G', G'')`` of a time warp whose rate rises smoothly from 0 to 1 over ``ramp_s``.

    ``G' = 3 x^2 - 2 x^3`` with ``x = t / ramp_s`` (smoothstep), then 1.
    """
    if t_s <= 0.0:
        return 0.0, 0.0, 0.0
    if ramp_s <= 0.0 or t_s >= ramp_s:
        return t_s - 0.5 * ramp_s, 1.0, 0.0
    x = t_s / ramp_s
    return ramp_s * (x**3 - 0.5 * x**4), 3 * x * x - 2 * x**3, (6 * x - 6 * x * x) / ramp_s


@dataclass(frozen=True)
class Spiral:
    """A climbing helix with zero attitude (the paper's Fig. 4-5 case).

    Starts at ``(centre_north_m + radius_m, centre_east_m, start_down_m)`` at rest; the
    angular speed and the climb rate ramp up smoothly over ``ramp_s``.
    """

    radius_m: float = 2.0
    period_s: float = 20.0
    climb_m_s: float = 0.1
    start_down_m: float = -2.0
    centre_north_m: float = 0.0
    centre_east_m: float = 0.0
    ramp_s: float = 5.0

    @property
    def start(self) -> tuple[float, float, float]:
        return (self.centre_north_m + self.radius_m, self.centre_east_m, self.start_down_m)

    def __call__(self, t_s: float) -> Setpoint6:
        w0 = 2.0 * math.pi / self.period_s
        g, gd, gdd = smooth_ramp(t_s, self.ramp_s)
        th, thd, thdd = w0 * g, w0 * gd, w0 * gdd
        c, s = math.cos(th), math.sin(th)
        r = self.radius_m
        return Setpoint6(
            north_m=self.centre_north_m + r * c,
            east_m=self.centre_east_m + r * s,
            down_m=self.start_down_m - self.climb_m_s * g,
            vel_ned_m_s=(-r * s * thd, r * c * thd, -self.climb_m_s * gd),
            acc_ned_m_s2=(
                -r * c * thd * thd - r * s * thdd,
                -r * s * thd * thd + r * c * thdd,
                -self.climb_m_s * gdd,
            ),
        )
