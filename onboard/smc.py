"""Sliding-mode controller for the six channels of a multi-tilt tricopter (paper Section 3.3).

Consumes: a :class:`~onboard.estimate.StateEstimate` and a :class:`~onboard.setpoint.Setpoint6`.
Publishes: the body wrench ``U = (F_x, F_y, F_z, tau_phi, tau_theta, tau_psi)`` [N, N m] that
the allocator turns into rotor speeds and tilts, and the sliding variables.

Per channel ``c`` with error ``e = y - y_d`` (yaw error wrapped to [-pi, pi)), the sliding
surface is ``s = e' + lambda e`` and the reaching law ``s' = -k sgn(s)`` (eq. 13), or
``s' = -k sat(s / BL)`` with a boundary layer of width ``BL``. Solving ``s'`` for the channel's
second derivative gives the commanded acceleration

    v_c = -k sgn(s) + y_d'' - lambda e'.

Attitude (eq. 15-17): ``tau = J v_eta - (gyroscopic term)``, exactly as printed with the
gyroscopic coupling taken from Euler's equation (9) in body rates; the paper's eq. (15) and
(16) print the rate products of (10) and (11) swapped, and eq. (10)-(12) are used here.

Translation (eq. 21-23): the body force must give the NED acceleration ``v_xi`` through
eq. (7). ``SMC_FORCE_LAW = 0`` inverts eq. (7) exactly, ``F_b = R_e^b m (v_xi - g e_z)``;
``SMC_FORCE_LAW = 1`` uses eq. (21)-(23) as printed, which drop the ``F_y`` (resp. ``F_x``)
coupling of eq. (18)-(19) and divide by ``cos(theta) cos(psi)`` (the factor of eq. 18; the
print of eq. 21 shows ``cos(phi)``), singular at yaw = +-90 deg.
The two agree at zero attitude; away from it the printed law is an approximation (it drops
cross-couplings the paper's motion assumptions neglect). The exact law is the default because
a flight stack must fly at any heading.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from onboard.estimate import StateEstimate
from onboard.params import CHANNELS, onboard_params
from onboard.setpoint import Setpoint6
from tiltswarm.airframe import GRAVITY_M_S2
from tiltswarm.params import ParamTable
from tiltswarm.rotation import rotation_ned_to_body, wrap_pi


class SmcOutput(NamedTuple):
    """Result of one SMC update.

    ``wrench`` - ``(F_x, F_y, F_z, tau_phi, tau_theta, tau_psi)`` in the body frame [N, N m].
    ``sliding`` - the six sliding variables ``s`` (m/s or rad/s).
    ``accel_cmd`` - the six commanded channel accelerations ``v_c`` (m/s^2 or rad/s^2), the
    integral terms included.
    ``integral`` - the integral terms ``b`` of x, y, z (NED, m/s^2) after this update.
    """

    wrench: tuple[float, ...]
    sliding: tuple[float, ...]
    accel_cmd: tuple[float, ...]
    integral: tuple[float, float, float] = (0.0, 0.0, 0.0)


class SlidingModeController:
    """The inner loop of Fig. 3, pure: no I/O, no clock of its own."""

    def __init__(self, params: ParamTable | None = None) -> None:
        #: integral terms ``b`` of the x, y, z channels (NED acceleration bias, m/s^2)
        self.integral = [0.0, 0.0, 0.0]
        #: integrate only while True (the commander clears it on the ground: armed but not
        #: taking off or flying, and disarmed); clearing it resets the integrals
        self.airborne = True
        self.configure(params if params is not None else onboard_params())

    def set_airborne(self, airborne: bool) -> None:
        """Gate the integral action; on the ground (False) the integrals are reset to zero."""
        self.airborne = airborne
        if not airborne:
            self.reset_integrators()

    def reset_integrators(self) -> None:
        self.integral = [0.0, 0.0, 0.0]

    def configure(self, p: ParamTable) -> None:
        """Take gains and the airframe model from a parameter table (``SMC_`` names)."""
        self.params = p
        self._lam = tuple(p[f"SMC_{c}_LAM"] for c in CHANNELS)
        self._k = tuple(p[f"SMC_{c}_K"] for c in CHANNELS)
        self._bl = tuple(p[f"SMC_{c}_BL"] for c in CHANNELS)
        self._mass = p["SMC_MASS"]
        self._j = (p["SMC_JXX"], p["SMC_JYY"], p["SMC_JZZ"])
        self._att_max = p["SMC_ATT_MAX"]
        self._paper_force_law = int(p["SMC_FORCE_LAW"]) == 1
        self._ki = tuple(p[f"SMC_{c}_I"] for c in CHANNELS[:3])
        self._imax = tuple(p[f"SMC_{c}_IMAX"] for c in CHANNELS[:3])
        self._dt = 1.0 / p["SMC_RATE_HZ"]
        self.integral = [
            max(-m, min(m, b)) if ki > 0.0 else 0.0
            for b, ki, m in zip(self.integral, self._ki, self._imax, strict=True)
        ]

    def update(self, est: StateEstimate, sp: Setpoint6) -> SmcOutput:
        """Body wrench for the estimate and setpoint (both validated by the caller)."""
        am = self._att_max
        roll_d = -am if sp.roll_rad < -am else (am if sp.roll_rad > am else sp.roll_rad)
        pitch_d = -am if sp.pitch_rad < -am else (am if sp.pitch_rad > am else sp.pitch_rad)
        vel, acc = sp.vel_ned_m_s, sp.acc_ned_m_s2
        erate, eacc = sp.euler_rate_rad_s, sp.euler_acc_rad_s2
        e = (
            est.north_m - sp.north_m,
            est.east_m - sp.east_m,
            est.down_m - sp.down_m,
            est.roll_rad - roll_d,
            est.pitch_rad - pitch_d,
            wrap_pi(est.yaw_rad - sp.yaw_rad),
        )
        ed = (
            est.vn_m_s - vel[0],
            est.ve_m_s - vel[1],
            est.vd_m_s - vel[2],
            est.roll_rate_rad_s - erate[0],
            est.pitch_rate_rad_s - erate[1],
            est.yaw_rate_rad_s - erate[2],
        )
        ff = (acc[0], acc[1], acc[2], eacc[0], eacc[1], eacc[2])
        s = []
        v = []
        for ei, edi, ffi, lam, k, bl in zip(e, ed, ff, self._lam, self._k, self._bl, strict=True):
            si = edi + lam * ei
            s.append(si)
            if bl > 0.0:
                r = si / bl
                sw = -1.0 if r < -1.0 else (1.0 if r > 1.0 else r)
            else:
                sw = (si > 0.0) - (si < 0.0)
            v.append(-k * sw + ffi - lam * edi)
        self._integrate(s)
        b = self.integral
        v[0] -= b[0]
        v[1] -= b[1]
        v[2] -= b[2]
        m = self._mass
        fn, fe, fd = m * v[0], m * v[1], m * (v[2] - GRAVITY_M_S2)
        phi, theta, psi = est.roll_rad, est.pitch_rad, est.yaw_rad
        if self._paper_force_law:
            fx, fy, fz = _paper_force_law(fn, fe, fd, phi, theta, psi)
        else:
            r0, r1, r2 = rotation_ned_to_body(phi, theta, psi)
            fx = r0[0] * fn + r0[1] * fe + r0[2] * fd
            fy = r1[0] * fn + r1[1] * fe + r1[2] * fd
            fz = r2[0] * fn + r2[1] * fe + r2[2] * fd
        jx, jy, jz = self._j
        p, q, r = est.p_rad_s, est.q_rad_s, est.r_rad_s
        tx = jx * v[3] - (jy - jz) * q * r
        ty = jy * v[4] - (jz - jx) * p * r
        tz = jz * v[5] - (jx - jy) * p * q
        return SmcOutput((fx, fy, fz, tx, ty, tz), tuple(s), tuple(v), (b[0], b[1], b[2]))

    def _integrate(self, s: list[float]) -> None:
        """Conditional integration of the translational sliding variables: ``b' = I s`` only
        while airborne and inside the boundary layer (``|s| <= BL``; with ``BL = 0``, always),
        clamped to ``+-IMAX``. Outside the layer the reaching law is saturated and the
        integral holds, so a large step (the reaching phase) winds nothing up."""
        if not self.airborne:
            return
        b, dt = self.integral, self._dt
        for c in range(3):
            ki = self._ki[c]
            if ki <= 0.0:
                continue
            si, bl = s[c], self._bl[c]
            if bl > 0.0 and abs(si) > bl:
                continue
            m = self._imax[c]
            bc = b[c] + ki * si * dt
            b[c] = -m if bc < -m else (m if bc > m else bc)


def _paper_force_law(
    fn: float, fe: float, fd: float, phi: float, theta: float, psi: float
) -> tuple[float, float, float]:
    """Eq. (21)-(23) as printed: ``fn, fe, fd`` are ``m v_x``, ``m v_y``, ``m (v_z - g)``."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cs, ss = math.cos(psi), math.sin(psi)
    fz = fd / (cf * ct)
    fx = (fn - fz * (cf * st * cs + sf * ss)) / (ct * cs)
    fy = (fe - fz * (cf * st * ss - sf * cs)) / (sf * st * ss + cf * cs)
    return fx, fy, fz
