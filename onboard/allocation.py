"""Control allocation of the multi-tilt tricopter: effectiveness model plus allocator.

Consumes: the body wrench ``U = (F_x, F_y, F_z, tau_phi, tau_theta, tau_psi)`` [N, N m].
Publishes: rotor-speed commands [rad/s], tilt commands [rad], and a saturation report.

*Effectiveness* (eq. 5-7): with the virtual input
``Omega = (w1^2 sin a1, w2^2 sin a2, w3^2 sin a3, w1^2 cos a1, w2^2 cos a2, w3^2 cos a3)``
the wrench is linear, ``U = M Omega``. :func:`effectiveness_matrix` builds M column by column
from the geometry (force ``k_t`` times the thrust direction, moment ``k_t r x d`` plus the
drag torque ``k_d spin d``); for the paper's airframe it is the printed matrix M.

*Allocator*: ``Omega = M^-1 U``; each rotor's (sin, cos) pair gives ``w_i^2 = |pair|`` and
``a_i = atan2(sin part, cos part)``. When a rotor speed or tilt leaves its limits the
allocator gives up, in this order, the lateral force (F_x, F_y), then the yaw torque, then
the roll and pitch torques, each scaled by the largest factor in [0, 1] that is feasible
(bisection; Omega is linear in the factor). The collective thrust is kept to the last: it is
limited only to what the rotors can give with no torque at all. What is still infeasible is
clipped per rotor. Every step reports what it gave up.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from onboard.params import onboard_params
from tiltswarm.airframe import THRUST_AXIS_UNTILTED, TricopterGeometry, cross
from tiltswarm.params import ParamTable

_BISECTION_STEPS = 12  # factor resolution 2^-12


def effectiveness_matrix(geo: TricopterGeometry) -> np.ndarray:
    """The 6x6 matrix M of ``U = M Omega`` (eq. 5-7) for a geometry.

    Columns 0-2 act on ``w_i^2 sin a_i`` (thrust axis leaning along ``t_i``), columns 3-5 on
    ``w_i^2 cos a_i`` (thrust axis ``(0, 0, -1)``).
    """
    cols = []
    dirs = [*geo.tilt_directions, *([THRUST_AXIS_UNTILTED] * 3)]
    for j, d in enumerate(dirs):
        i = j % 3
        r = geo.rotor_positions_m[i]
        m = cross(r, d)
        spin = geo.spin[i]
        cols.append(
            [
                geo.k_t * d[0],
                geo.k_t * d[1],
                geo.k_t * d[2],
                geo.k_t * m[0] + geo.k_d * spin * d[0],
                geo.k_t * m[1] + geo.k_d * spin * d[1],
                geo.k_t * m[2] + geo.k_d * spin * d[2],
            ]
        )
    return np.array(cols).T


class AllocationResult(NamedTuple):
    """Actuator commands and what the allocator had to give up to reach them.

    ``lateral_scale``, ``yaw_scale``, ``tilt_torque_scale``: factors in [0, 1] applied to the
    lateral force, the yaw torque and the roll/pitch torques (1 = delivered in full).
    ``clipped``: some rotor was still clipped after scaling (thrust not delivered in full).
    """

    rotor_speed_rad_s: tuple[float, float, float]
    tilt_rad: tuple[float, float, float]
    lateral_scale: float = 1.0
    yaw_scale: float = 1.0
    tilt_torque_scale: float = 1.0
    clipped: bool = False

    @property
    def saturated(self) -> bool:
        return self.clipped or min(self.lateral_scale, self.yaw_scale, self.tilt_torque_scale) < 1


class Allocator:
    """Inverts the effectiveness model under rotor-speed and tilt limits."""

    def __init__(
        self,
        geometry: TricopterGeometry,
        w_min_rad_s: float,
        w_max_rad_s: float,
        tilt_max_rad: float,
    ) -> None:
        if not 0.0 <= w_min_rad_s < w_max_rad_s:
            raise ValueError(f"need 0 <= w_min < w_max, got {w_min_rad_s}, {w_max_rad_s}")
        self.geometry = geometry
        self.M = effectiveness_matrix(geometry)
        self.M_inv = np.linalg.inv(self.M)
        self._minv = tuple(tuple(float(x) for x in row) for row in self.M_inv)
        self._w2_min = w_min_rad_s * w_min_rad_s
        self._w2_max = w_max_rad_s * w_max_rad_s
        self._tilt_max = tilt_max_rad
        col = [row[2] for row in self._minv]
        self._thrust_share = tuple(math.hypot(col[i], col[i + 3]) for i in range(3))

    @classmethod
    def from_params(cls, p: ParamTable | None = None) -> Allocator:
        p = p if p is not None else onboard_params()
        geo = TricopterGeometry(arm_m=p["MIX_ARM"], k_t=p["MIX_KT"], k_d=p["MIX_KD"])
        return cls(geo, p["MIX_W_MIN"], p["MIX_W_MAX"], p["MIX_TILT_MAX"])

    # ------------------------------------------------------------------------------------
    def omega(self, u: tuple[float, ...] | list[float]) -> list[float]:
        """``Omega = M^-1 U`` (no limits)."""
        u0, u1, u2, u3, u4, u5 = u
        return [
            r[0] * u0 + r[1] * u1 + r[2] * u2 + r[3] * u3 + r[4] * u4 + r[5] * u5
            for r in self._minv
        ]

    def _feasible(self, om: list[float]) -> bool:
        tmax = self._tilt_max
        for i in range(3):
            s, c = om[i], om[i + 3]
            w2 = math.hypot(s, c)
            if w2 > self._w2_max or w2 < self._w2_min or abs(math.atan2(s, c)) > tmax:
                return False
        return True

    def _largest_scale(self, base: list[float], extra: list[float]) -> float:
        """Largest f in [0, 1] with ``base + f extra`` feasible (base assumed feasible)."""
        if self._feasible([b + e for b, e in zip(base, extra, strict=True)]):
            return 1.0
        lo, hi = 0.0, 1.0
        for _ in range(_BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            if self._feasible([b + mid * e for b, e in zip(base, extra, strict=True)]):
                lo = mid
            else:
                hi = mid
        return lo

    def allocate(self, u: tuple[float, ...] | list[float]) -> AllocationResult:
        """Rotor speeds and tilts for the wrench ``u`` (see the module docstring)."""
        om = self.omega(u)
        # fast path: every rotor within its limits
        w2max, w2min, tmax = self._w2_max, self._w2_min, self._tilt_max
        hypot, atan2 = math.hypot, math.atan2
        w1, w2, w3 = hypot(om[0], om[3]), hypot(om[1], om[4]), hypot(om[2], om[5])
        a1, a2, a3 = atan2(om[0], om[3]), atan2(om[1], om[4]), atan2(om[2], om[5])
        if (
            w2min <= w1 <= w2max
            and w2min <= w2 <= w2max
            and w2min <= w3 <= w2max
            and -tmax <= a1 <= tmax
            and -tmax <= a2 <= tmax
            and -tmax <= a3 <= tmax
        ):
            sq = math.sqrt
            return AllocationResult((sq(w1), sq(w2), sq(w3)), (a1, a2, a3))
        # Split the wrench into parts of falling priority and rebuild it part by part.
        minv = self._minv
        lat = [row[0] * u[0] + row[1] * u[1] for row in minv]
        yaw = [row[5] * u[5] for row in minv]
        tilt = [row[3] * u[3] + row[4] * u[4] for row in minv]
        fz = self._feasible_collective(u[2])
        thrust_clipped = fz != u[2]
        base = [row[2] * fz for row in minv]  # collective thrust
        scales = [0.0, 0.0, 0.0]
        for idx, part in ((2, tilt), (1, yaw), (0, lat)):
            f = self._largest_scale(base, part)
            scales[idx] = f
            base = [b + f * p for b, p in zip(base, part, strict=True)]
        res = self._commands(base, scales[0], scales[1], scales[2], clip=True)
        if thrust_clipped and not res.clipped:
            res = res._replace(clipped=True)
        return res

    def _feasible_collective(self, fz: float) -> float:
        """The body-z force nearest ``fz`` that the rotors can give on their own (thrust is
        upward, ``F_z < 0``; rotor ``i`` then carries ``w_i^2 = |F_z| n_i``)."""
        lo = self._w2_min / min(self._thrust_share)
        hi = self._w2_max / max(self._thrust_share)
        mag = -fz
        return -(lo if mag < lo else (hi if mag > hi else mag))

    def _commands(
        self,
        om: list[float],
        lat: float = 1.0,
        yaw: float = 1.0,
        tilt: float = 1.0,
        clip: bool = False,
    ) -> AllocationResult:
        speeds = [0.0, 0.0, 0.0]
        tilts = [0.0, 0.0, 0.0]
        clipped = False
        tmax = self._tilt_max
        for i in range(3):
            s, c = om[i], om[i + 3]
            w2 = math.hypot(s, c)
            a = math.atan2(s, c)
            if clip:
                if w2 > self._w2_max or w2 < self._w2_min:
                    w2 = min(max(w2, self._w2_min), self._w2_max)
                    clipped = True
                if abs(a) > tmax:
                    a = math.copysign(tmax, a)
                    clipped = True
            speeds[i] = math.sqrt(w2)
            tilts[i] = a
        return AllocationResult(
            (speeds[0], speeds[1], speeds[2]),
            (tilts[0], tilts[1], tilts[2]),
            lat,
            yaw,
            tilt,
            clipped,
        )

    def wrench(self, rotor_speed_rad_s: tuple[float, ...], tilt_rad: tuple[float, ...]) -> list:
        """``U = M Omega`` for given actuator values (what the commands will produce)."""
        om = [w * w * math.sin(a) for w, a in zip(rotor_speed_rad_s, tilt_rad, strict=True)]
        om += [w * w * math.cos(a) for w, a in zip(rotor_speed_rad_s, tilt_rad, strict=True)]
        return (self.M @ np.array(om)).tolist()
