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

import numpy as np

from onboard.estimate import StateEstimate
from onboard.params import CHANNELS, onboard_params
from onboard.setpoint import Setpoint6
from tiltswarm.airframe import GRAVITY_M_S2
from tiltswarm.jit import available as jit_available
from tiltswarm.jit import entry, kernel, pick
from tiltswarm.params import ParamTable
from tiltswarm.rotation import rotation_ned_to_body, wrap_pi

EST_SIZE = len(StateEstimate._fields)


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


#: Index map of the SMC's gains array (:meth:`SlidingModeController.configure`): per channel
#: lambda, k and the boundary layer; the model mass and inertia; the attitude limit; the force
#: law (1: the paper's); the integral gains and limits of x, y, z; the control period.
G_LAM, G_K, G_BL = 0, 6, 12  # 6 each
G_MASS = 18
G_J = 19  # 3
G_ATT_MAX, G_PAPER = 22, 23
G_KI, G_IMAX = 24, 27  # 3 each
G_DT = 30
G_SIZE = 31
#: The integrator array: the integral terms b of x, y, z, then airborne (0/1)
I_AIRBORNE = 3
I_SIZE = 4
#: Index map of the setpoint array (:func:`setpoint_array`: :class:`Setpoint6`'s fields, flat)
SP_VEL, SP_ACC, SP_ERATE, SP_EACC = 6, 9, 12, 15
SP_SIZE = 18
#: Index map of the output array (:class:`SmcOutput`'s fields, flat)
O_WRENCH, O_SLIDING, O_ACCEL, O_INTEGRAL = 0, 6, 12, 18
O_SIZE = 21


def setpoint_array(sp: Setpoint6) -> list[float]:
    """The setpoint as the flat list the kernels read (``SP_*``)."""
    return [
        sp.north_m,
        sp.east_m,
        sp.down_m,
        sp.roll_rad,
        sp.pitch_rad,
        sp.yaw_rad,
        *sp.vel_ned_m_s,
        *sp.acc_ned_m_s2,
        *sp.euler_rate_rad_s,
        *sp.euler_acc_rad_s2,
    ]


def smc_output(o) -> SmcOutput:
    """:class:`SmcOutput` from an output array (``O_*``)."""
    v = o if type(o) is list else o.tolist()
    return SmcOutput(tuple(v[0:6]), tuple(v[6:12]), tuple(v[12:18]), (v[18], v[19], v[20]))


@kernel
def smc_kernel(est, sp, integ, g, out) -> None:
    """One SMC update: the estimate ``est`` (:class:`StateEstimate`'s fields), the setpoint
    ``sp`` (``SP_*``), the integrators ``integ`` (``I_*``, updated), the gains ``g``
    (``G_*``); the wrench, sliding variables, accelerations and integrals into ``out``
    (``O_*``). The math is :meth:`SlidingModeController.update`'s (the module docstring)."""
    am = g[G_ATT_MAX]
    roll_d = -am if sp[3] < -am else (am if sp[3] > am else sp[3])
    pitch_d = -am if sp[4] < -am else (am if sp[4] > am else sp[4])
    e = (
        est[1] - sp[0],
        est[2] - sp[1],
        est[3] - sp[2],
        est[7] - roll_d,
        est[8] - pitch_d,
        wrap_pi(est[9] - sp[5]),
    )
    ed = (
        est[4] - sp[SP_VEL],
        est[5] - sp[SP_VEL + 1],
        est[6] - sp[SP_VEL + 2],
        est[10] - sp[SP_ERATE],
        est[11] - sp[SP_ERATE + 1],
        est[12] - sp[SP_ERATE + 2],
    )
    ff = (
        sp[SP_ACC],
        sp[SP_ACC + 1],
        sp[SP_ACC + 2],
        sp[SP_EACC],
        sp[SP_EACC + 1],
        sp[SP_EACC + 2],
    )
    for c in range(6):
        ei, edi, ffi = e[c], ed[c], ff[c]
        lam, k, bl = g[G_LAM + c], g[G_K + c], g[G_BL + c]
        si = edi + lam * ei
        out[O_SLIDING + c] = si
        if bl > 0.0:
            r = si / bl
            sw = -1.0 if r < -1.0 else (1.0 if r > 1.0 else r)
        else:
            sw = 1.0 if si > 0.0 else (-1.0 if si < 0.0 else 0.0)
        out[O_ACCEL + c] = -k * sw + ffi - lam * edi
    if integ[I_AIRBORNE] != 0.0:
        smc_integrate(out, integ, g)
    v0 = out[O_ACCEL] - integ[0]
    v1 = out[O_ACCEL + 1] - integ[1]
    v2 = out[O_ACCEL + 2] - integ[2]
    out[O_ACCEL], out[O_ACCEL + 1], out[O_ACCEL + 2] = v0, v1, v2
    m = g[G_MASS]
    fn, fe, fd = m * v0, m * v1, m * (v2 - GRAVITY_M_S2)
    phi, theta, psi = est[7], est[8], est[9]
    if g[G_PAPER] != 0.0:
        fx, fy, fz = _paper_force_law(fn, fe, fd, phi, theta, psi)
    else:
        r0, r1, r2 = rotation_ned_to_body(phi, theta, psi)
        fx = r0[0] * fn + r0[1] * fe + r0[2] * fd
        fy = r1[0] * fn + r1[1] * fe + r1[2] * fd
        fz = r2[0] * fn + r2[1] * fe + r2[2] * fd
    jx, jy, jz = g[G_J], g[G_J + 1], g[G_J + 2]
    p, q, r = est[13], est[14], est[15]
    out[0], out[1], out[2] = fx, fy, fz
    out[3] = jx * out[O_ACCEL + 3] - (jy - jz) * q * r
    out[4] = jy * out[O_ACCEL + 4] - (jz - jx) * p * r
    out[5] = jz * out[O_ACCEL + 5] - (jx - jy) * p * q
    out[O_INTEGRAL], out[O_INTEGRAL + 1], out[O_INTEGRAL + 2] = integ[0], integ[1], integ[2]


@kernel
def smc_integrate(out, integ, g) -> None:
    """Conditional integration of the translational sliding variables: ``b' = I s`` only
    while airborne and inside the boundary layer (``|s| <= BL``; with ``BL = 0``, always),
    clamped to ``+-IMAX``. Outside the layer the reaching law is saturated and the
    integral holds, so a large step (the reaching phase) winds nothing up."""
    dt = g[G_DT]
    for c in range(3):
        ki = g[G_KI + c]
        if ki <= 0.0:
            continue
        si, bl = out[O_SLIDING + c], g[G_BL + c]
        if bl > 0.0 and abs(si) > bl:
            continue
        m = g[G_IMAX + c]
        bc = integ[c] + ki * si * dt
        integ[c] = -m if bc < -m else (m if bc > m else bc)


@entry(example=lambda: tuple(np.zeros(n) for n in (EST_SIZE, SP_SIZE, I_SIZE, G_SIZE, O_SIZE)))
def smc_entry(est, sp, integ, g, out) -> None:
    """:func:`smc_kernel`, called from Python."""
    smc_kernel(est, sp, integ, g, out)


class SlidingModeController:
    """The inner loop of Fig. 3, pure: no I/O, no clock of its own.

    ``jit``: run :meth:`update` compiled (:mod:`tiltswarm.jit`; the same numbers). The gains
    and integrators live in the arrays ``_g`` (``G_*``) and ``_integ`` (``I_*``), changed in
    place."""

    def __init__(self, params: ParamTable | None = None, jit: bool = True) -> None:
        self.jit = jit and jit_available()
        new = _new_array if self.jit else list
        self._g = new([0.0] * G_SIZE)
        #: integral terms ``b`` of the x, y, z channels (NED acceleration bias, m/s^2) and the
        #: airborne gate: integrate only while airborne (the commander clears it on the
        #: ground: armed but not taking off or flying, and disarmed); clearing it resets them
        self._integ = new([0.0, 0.0, 0.0, 1.0])
        self._est = new([0.0] * EST_SIZE)
        self._sp = new([0.0] * SP_SIZE)
        self._out = new([0.0] * O_SIZE)
        self._update = pick(smc_entry, self.jit)
        self.configure(params if params is not None else onboard_params())

    @property
    def integral(self) -> list[float]:
        """The integral terms ``b`` of x, y, z [m/s^2]."""
        return [float(b) for b in self._integ[0:3]]

    @integral.setter
    def integral(self, b) -> None:
        self._integ[0], self._integ[1], self._integ[2] = (float(v) for v in b)

    @property
    def airborne(self) -> bool:
        return bool(self._integ[I_AIRBORNE] != 0.0)

    @airborne.setter
    def airborne(self, airborne: bool) -> None:
        self._integ[I_AIRBORNE] = 1.0 if airborne else 0.0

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
        g = [0.0] * G_SIZE
        g[G_LAM : G_LAM + 6] = self._lam
        g[G_K : G_K + 6] = self._k
        g[G_BL : G_BL + 6] = self._bl
        g[G_MASS] = self._mass
        g[G_J : G_J + 3] = self._j
        g[G_ATT_MAX] = self._att_max
        g[G_PAPER] = 1.0 if self._paper_force_law else 0.0
        g[G_KI : G_KI + 3] = self._ki
        g[G_IMAX : G_IMAX + 3] = self._imax
        g[G_DT] = self._dt
        self._g[:] = [float(v) for v in g]  # in place: a fused step holds a view of it
        self.integral = [
            max(-m, min(m, b)) if ki > 0.0 else 0.0
            for b, ki, m in zip(self.integral, self._ki, self._imax, strict=True)
        ]

    def update(self, est: StateEstimate, sp: Setpoint6) -> SmcOutput:
        """Body wrench for the estimate and setpoint (both validated by the caller)."""
        self._est[:] = est
        self._sp[:] = setpoint_array(sp)
        self._update(self._est, self._sp, self._integ, self._g, self._out)
        return smc_output(self._out)


def _new_array(values: list[float]) -> np.ndarray:
    return np.array(values, dtype=np.float64)


@kernel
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
