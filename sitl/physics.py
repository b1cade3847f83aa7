"""Nonlinear 6-DOF rigid-body physics of a multi-tilt tricopter (paper eq. 1-9), no small angles.

Consumes: rotor-speed commands [rad/s] and tilt-angle commands [rad], one per rotor.
Publishes: the true state (:class:`RigidBodyState`, local NED) and actuator states.

Pieces:

* :func:`dynamics` - the pure rigid-body right-hand side ``f(t, x, u, params) -> xdot``
  with ``x`` the 13-state of :data:`STATE_INDEX` and ``u`` the six actuator outputs
  (rotor speeds, tilt angles); eq. (7) for translation, the quaternion form of eq. (8), and
  eq. (9) for rotation.
* :class:`TricopterPhysics` - a fixed-step simulator: rotor-speed lag with speed limits,
  rate- and angle-limited tilt servos, gravity, linear drag on the velocity relative to the
  air (steady wind, plus gusts and Dryden turbulence from :mod:`sitl.wind`), an optional
  ground plane, and classic RK4 for the rigid body.

The rotor wrench is computed from the geometry (per-rotor force ``k_t w^2`` along the tilted
thrust axis, moment ``r x f`` plus drag torque) rather than from the matrix M, so the
flight software's effectiveness matrix (``onboard.allocation``) is checked against an
independent computation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from sitl.params import GRAVITY_M_S2, sim_params
from sitl.wind import WindModel, needs_seed
from tiltswarm.airframe import THRUST_AXIS_UNTILTED, TricopterGeometry, cross
from tiltswarm.params import ParamTable
from tiltswarm.rotation import Vec3, body_to_ned, euler_from_quat, quat_from_euler

#: Index map of the 13-element rigid-body state vector used by :func:`dynamics`.
STATE_INDEX: dict[str, int] = {
    "north_m": 0,
    "east_m": 1,
    "down_m": 2,
    "vn_m_s": 3,
    "ve_m_s": 4,
    "vd_m_s": 5,
    "qw": 6,
    "qx": 7,
    "qy": 8,
    "qz": 9,
    "p_rad_s": 10,
    "q_rad_s": 11,
    "r_rad_s": 12,
}
STATE_SIZE = len(STATE_INDEX)


@dataclass
class RigidBodyState:
    """True state of the vehicle. Position and velocity in local NED; ``q_wxyz`` body to NED;
    body rates (p, q, r) in FRD."""

    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    vd_m_s: float = 0.0
    q_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    p_rad_s: float = 0.0
    q_rad_s: float = 0.0
    r_rad_s: float = 0.0

    @property
    def euler_rad(self) -> Vec3:
        """ZYX Euler angles (roll, pitch, yaw) [rad]."""
        return euler_from_quat(*self.q_wxyz)

    @classmethod
    def at(
        cls,
        north_m: float = 0.0,
        east_m: float = 0.0,
        down_m: float = 0.0,
        roll_rad: float = 0.0,
        pitch_rad: float = 0.0,
        yaw_rad: float = 0.0,
    ) -> RigidBodyState:
        """A state at rest at the given position and attitude."""
        return cls(north_m, east_m, down_m, q_wxyz=quat_from_euler(roll_rad, pitch_rad, yaw_rad))

    def to_array(self) -> np.ndarray:
        """The 13-vector of :data:`STATE_INDEX`."""
        return np.array(
            [
                self.north_m,
                self.east_m,
                self.down_m,
                self.vn_m_s,
                self.ve_m_s,
                self.vd_m_s,
                *self.q_wxyz,
                self.p_rad_s,
                self.q_rad_s,
                self.r_rad_s,
            ]
        )

    @classmethod
    def from_array(cls, x: Sequence[float]) -> RigidBodyState:
        x = [float(v) for v in x]
        if len(x) != STATE_SIZE:
            raise ValueError(f"state must have {STATE_SIZE} elements, got {len(x)}")
        return cls(
            *x[0:6], q_wxyz=(x[6], x[7], x[8], x[9]), p_rad_s=x[10], q_rad_s=x[11], r_rad_s=x[12]
        )


@dataclass(frozen=True)
class _Constants:
    """Per-run constants of the fast path, derived once from the parameter table."""

    mass: float
    jx: float
    jy: float
    jz: float
    drag: float
    wind: Vec3
    k_t: float
    k_d: float
    spin: tuple[float, float, float]
    tilt_dirs: tuple[Vec3, Vec3, Vec3]
    r_x_axis: tuple[Vec3, Vec3, Vec3]  # r_i x (0, 0, -1)
    r_x_tilt: tuple[Vec3, Vec3, Vec3]  # r_i x t_i

    @classmethod
    def from_params(cls, p: ParamTable) -> _Constants:
        geo = geometry_from_params(p)
        pos = geo.rotor_positions_m
        dirs = geo.tilt_directions
        return cls(
            mass=p["SIM_MASS"],
            jx=p["SIM_JXX"],
            jy=p["SIM_JYY"],
            jz=p["SIM_JZZ"],
            drag=p["SIM_DRAG"],
            wind=(p["SIM_WIND_N"], p["SIM_WIND_E"], p["SIM_WIND_D"]),
            k_t=geo.k_t,
            k_d=geo.k_d,
            spin=geo.spin,
            tilt_dirs=dirs,
            r_x_axis=tuple(cross(r, THRUST_AXIS_UNTILTED) for r in pos),
            r_x_tilt=tuple(cross(r, t) for r, t in zip(pos, dirs, strict=True)),
        )

    @property
    def packed(self) -> tuple[float, ...]:
        """Constants of :func:`_derivative`, as one tuple."""
        return (1.0 / self.mass, self.drag, *self.wind, self.jx, self.jy, self.jz)


def geometry_from_params(p: ParamTable) -> TricopterGeometry:
    """The true airframe geometry from a ``SIM_`` parameter table."""
    return TricopterGeometry(arm_m=p["SIM_ARM"], k_t=p["SIM_KT"], k_d=p["SIM_KD"])


def rotor_wrench(c: _Constants, w: Sequence[float], alpha: Sequence[float]) -> tuple[float, ...]:
    """Body-frame force [N] and moment [N m] of the three rotors, ``(Fx, Fy, Fz, Mx, My, Mz)``."""
    fx = fy = fz = mx = my = mz = 0.0
    kt, kd = c.k_t, c.k_d
    sin, cos = math.sin, math.cos
    for wi, ai, spin, (tx, ty, _), (ax, ay, az), (bx, by, bz) in zip(
        w, alpha, c.spin, c.tilt_dirs, c.r_x_axis, c.r_x_tilt, strict=True
    ):
        w2 = wi * wi
        thrust = kt * w2
        torque = spin * kd * w2
        sa = sin(ai)
        ca = cos(ai)
        dx, dy = sa * tx, sa * ty  # thrust axis (dx, dy, -ca)
        fx += thrust * dx
        fy += thrust * dy
        fz -= thrust * ca
        mx += thrust * (ca * ax + sa * bx) + torque * dx
        my += thrust * (ca * ay + sa * by) + torque * dy
        mz += thrust * (ca * az + sa * bz) - torque * ca
    return fx, fy, fz, mx, my, mz


def _derivative(k: tuple[float, ...], s: Sequence[float], wr: Sequence[float]) -> tuple[float, ...]:
    """Fast path of :func:`dynamics`: 13-state derivative for a body wrench ``wr``.

    ``k`` is :attr:`_Constants.packed`: ``(1/m, drag, wind_n, wind_e, wind_d, Jx, Jy, Jz)``.
    Translation is eq. (7) with the quaternion rotation ``R_b^e``, attitude the quaternion
    form of eq. (8), ``q' = q (x) (0, omega) / 2``, and rates Euler's equation (9).
    """
    return (s[3], s[4], s[5], *_rates(k, wr, *s[3:]))


def _rates(
    k: tuple[float, ...],
    wr: Sequence[float],
    vn: float,
    ve: float,
    vd: float,
    qw: float,
    qx: float,
    qy: float,
    qz: float,
    p: float,
    q: float,
    r: float,
) -> tuple[float, ...]:
    """The last ten entries of :func:`_derivative` (velocity, quaternion, rates)."""
    fx, fy, fz, mx, my, mz = wr
    inv_m, d, wn, we, wd, jx, jy, jz = k
    tx = 2.0 * (qy * fz - qz * fy)
    ty = 2.0 * (qz * fx - qx * fz)
    tz = 2.0 * (qx * fy - qy * fx)
    return (
        (fx + qw * tx + (qy * tz - qz * ty) - d * (vn - wn)) * inv_m,
        (fy + qw * ty + (qz * tx - qx * tz) - d * (ve - we)) * inv_m,
        (fz + qw * tz + (qx * ty - qy * tx) - d * (vd - wd)) * inv_m + GRAVITY_M_S2,
        -0.5 * (qx * p + qy * q + qz * r),
        0.5 * (qw * p + qy * r - qz * q),
        0.5 * (qw * q + qz * p - qx * r),
        0.5 * (qw * r + qx * q - qy * p),
        ((jy - jz) * q * r + mx) / jx,
        ((jz - jx) * p * r + my) / jy,
        ((jx - jy) * p * q + mz) / jz,
    )


def dynamics(
    t: float, x: Sequence[float], u: Sequence[float], params: ParamTable | None = None
) -> np.ndarray:
    """Rigid-body state derivative.

    Parameters
    ----------
    t: time [s] (the dynamics are time-invariant; kept for the ``f(t, x, u, params)`` form).
    x: shape (13,), state ordered as :data:`STATE_INDEX` (m, m/s, unit quaternion, rad/s).
    u: shape (6,), actuator outputs: rotor speeds w_1..w_3 [rad/s], tilt angles a_1..a_3 [rad].
    params: a ``SIM_`` table (:func:`sitl.params.sim_params`); defaults when omitted.

    Returns
    -------
    xdot: shape (13,).

    >>> x = RigidBodyState.at(down_m=-10.0).to_array()
    >>> float(dynamics(0.0, x, [0.0] * 6)[STATE_INDEX["vd_m_s"]])  # free fall
    9.80665
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    u = np.asarray(u, dtype=float).reshape(-1)
    if x.shape != (STATE_SIZE,):
        raise ValueError(f"x must have shape ({STATE_SIZE},), got {x.shape}")
    if u.shape != (6,):
        raise ValueError(f"u must have shape (6,): three rotor speeds, three tilts; got {u.shape}")
    c = _Constants.from_params(params if params is not None else sim_params())
    wr = rotor_wrench(c, u[:3].tolist(), u[3:].tolist())
    return np.array(_derivative(c.packed, x.tolist(), wr))


@dataclass
class ActuatorState:
    """Rotor speeds [rad/s] and tilt angles [rad] the actuators have actually reached."""

    rotor_speed_rad_s: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    tilt_rad: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


class TricopterPhysics:
    """Fixed-step simulator of one tricopter.

    Each :meth:`step` advances ``dt = 1 / SIM_RATE_HZ``: the actuators first (exact
    first-order lag for rotor speed; rate- and angle-limited lag for the tilt servos), then
    the rigid body by one RK4 step with the rotor wrench evaluated at the actuator states
    averaged over the step.

    ``faults`` hooks (used by the SITL process): ``rotor_dead[i]`` forces rotor ``i`` to zero
    speed, ``tilt_stuck[i]`` freezes servo ``i`` where it is.
    """

    def __init__(
        self,
        params: ParamTable | None = None,
        state: RigidBodyState | None = None,
    ) -> None:
        self.params = params if params is not None else sim_params()
        p = self.params
        self._c = _Constants.from_params(p)
        #: the true airframe (what a 3D view draws)
        self.geometry = geometry_from_params(p)
        self._k = self._c.packed
        self.rate_hz: int = int(p["SIM_RATE_HZ"])
        self.dt = 1.0 / self.rate_hz
        self._w_gain = 1.0 - math.exp(-self.dt / p["SIM_MOT_TAU"])
        self._tilt_gain = 1.0 - math.exp(-self.dt / p["SIM_TILT_TAU"])
        self._tilt_step_max = p["SIM_TILT_RATE"] * self.dt
        self._tilt_max = p["SIM_TILT_MAX"]
        self._w_min = p["SIM_W_MIN"]
        self._w_max = p["SIM_W_MAX"]
        self._ground = bool(p["SIM_GROUND"])
        self.time_s = 0.0
        self.steps = 0
        st = state if state is not None else RigidBodyState()
        self._s = st.to_array().tolist()
        self.actuators = ActuatorState()
        self.armed = False
        self.rotor_dead = [False, False, False]
        self.tilt_stuck = [False, False, False]
        self.on_ground = self._ground and self._s[2] >= 0.0
        self.last_touchdown_speed_m_s: float | None = None
        #: gusts and turbulence (:mod:`sitl.wind`), None for steady wind; with them
        #: :meth:`step` is :meth:`_step_in_wind` (without, a step pays nothing for them)
        self.wind: WindModel | None = None
        if needs_seed(p):
            self.wind = WindModel(p, self.dt)
            self.step = self._step_in_wind  # type: ignore[method-assign]

    # ------------------------------------------------------------------------------------
    @property
    def state(self) -> RigidBodyState:
        return RigidBodyState.from_array(self._s)

    @state.setter
    def state(self, st: RigidBodyState) -> None:
        self._s = st.to_array().tolist()

    @property
    def hover_rotor_speed_rad_s(self) -> float:
        """Analytic hover speed: every rotor carries a third of the weight, tilted by the hover
        tilt so that the tilt moment cancels the drag torque (see ``docs/airframe.md``)."""
        c = self._c
        return math.sqrt(c.mass * GRAVITY_M_S2 / (3.0 * c.k_t * math.cos(self.hover_tilt_rad)))

    @property
    def hover_tilt_rad(self) -> float:
        c = self._c
        return math.atan2(c.k_d, c.k_t * self.params["SIM_ARM"])

    def wrench(self) -> tuple[float, ...]:
        """Body wrench of the current actuator states (Fx, Fy, Fz, Mx, My, Mz) [N, N m]."""
        return rotor_wrench(self._c, self.actuators.rotor_speed_rad_s, self.actuators.tilt_rad)

    # ------------------------------------------------------------------------------------
    def step(self, rotor_cmd_rad_s: Sequence[float], tilt_cmd_rad: Sequence[float]) -> None:
        """Advance one physics step with the given actuator commands (held over the step)."""
        act = self.actuators
        w = act.rotor_speed_rad_s
        a = act.tilt_rad
        w_prev = (w[0], w[1], w[2])
        a_prev = (a[0], a[1], a[2])
        wg, tg, tstep, tmax = self._w_gain, self._tilt_gain, self._tilt_step_max, self._tilt_max
        wmin, wmax = self._w_min, self._w_max
        for i in range(3):
            if self.armed and not self.rotor_dead[i]:
                cmd = rotor_cmd_rad_s[i]
                cmd = wmin if cmd < wmin else (wmax if cmd > wmax else cmd)
            else:
                cmd = 0.0
            w[i] += (cmd - w[i]) * wg
            if not self.tilt_stuck[i]:
                tc = tilt_cmd_rad[i]
                tc = -tmax if tc < -tmax else (tmax if tc > tmax else tc)
                da = (tc - a[i]) * tg
                da = -tstep if da < -tstep else (tstep if da > tstep else da)
                a[i] += da
        w_mid = (0.5 * (w[0] + w_prev[0]), 0.5 * (w[1] + w_prev[1]), 0.5 * (w[2] + w_prev[2]))
        a_mid = (0.5 * (a[0] + a_prev[0]), 0.5 * (a[1] + a_prev[1]), 0.5 * (a[2] + a_prev[2]))
        wr = rotor_wrench(self._c, w_mid, a_mid)
        self._rk4(wr)
        self.steps += 1
        self.time_s = self.steps * self.dt
        if self._ground and (self.on_ground or self._s[2] >= 0.0):
            self._ground_contact(wr)

    def _step_in_wind(
        self, rotor_cmd_rad_s: Sequence[float], tilt_cmd_rad: Sequence[float]
    ) -> None:
        """:meth:`step` with the wind of :attr:`wind` at this step held over it."""
        wn, we, wd = self.wind.step()
        k = self._k
        self._k = (k[0], k[1], wn, we, wd, k[5], k[6], k[7])
        TricopterPhysics.step(self, rotor_cmd_rad_s, tilt_cmd_rad)

    def _rk4(self, wr: tuple[float, ...]) -> None:
        """Classic RK4 over the rigid body with the wrench held; ``_derivative`` inlined as
        :func:`_rates` on the ten states that have non-trivial derivatives."""
        k, h = self._k, self.dt
        n, e, d, vn, ve, vd, qw, qx, qy, qz, p, q, r = self._s
        f = _rates
        h2 = 0.5 * h
        a1 = f(k, wr, vn, ve, vd, qw, qx, qy, qz, p, q, r)
        a2 = f(
            k,
            wr,
            vn + h2 * a1[0],
            ve + h2 * a1[1],
            vd + h2 * a1[2],
            qw + h2 * a1[3],
            qx + h2 * a1[4],
            qy + h2 * a1[5],
            qz + h2 * a1[6],
            p + h2 * a1[7],
            q + h2 * a1[8],
            r + h2 * a1[9],
        )
        a3 = f(
            k,
            wr,
            vn + h2 * a2[0],
            ve + h2 * a2[1],
            vd + h2 * a2[2],
            qw + h2 * a2[3],
            qx + h2 * a2[4],
            qy + h2 * a2[5],
            qz + h2 * a2[6],
            p + h2 * a2[7],
            q + h2 * a2[8],
            r + h2 * a2[9],
        )
        a4 = f(
            k,
            wr,
            vn + h * a3[0],
            ve + h * a3[1],
            vd + h * a3[2],
            qw + h * a3[3],
            qx + h * a3[4],
            qy + h * a3[5],
            qz + h * a3[6],
            p + h * a3[7],
            q + h * a3[8],
            r + h * a3[9],
        )
        h6 = h / 6.0
        # position: the derivative at each stage is that stage's velocity
        n += h6 * (6.0 * vn + h * (a1[0] + a2[0] + a3[0]))
        e += h6 * (6.0 * ve + h * (a1[1] + a2[1] + a3[1]))
        d += h6 * (6.0 * vd + h * (a1[2] + a2[2] + a3[2]))
        vn, ve, vd, qw, qx, qy, qz, p, q, r = [
            x + h6 * (b1 + 2.0 * (b2 + b3) + b4)
            for x, b1, b2, b3, b4 in zip(
                (vn, ve, vd, qw, qx, qy, qz, p, q, r), a1, a2, a3, a4, strict=True
            )
        ]
        inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        self._s = [n, e, d, vn, ve, vd, qw * inv, qx * inv, qy * inv, qz * inv, p, q, r]

    def _ground_contact(self, wr: tuple[float, ...]) -> None:
        """Ground plane at down = 0: no penetration; resting contact stops the vehicle."""
        s = self._s
        if s[2] < 0.0:  # lifted off
            self.on_ground = False
            return
        if not self.on_ground:
            self.last_touchdown_speed_m_s = s[5]
        # rests on the ground while the net force pushes it down (thrust below weight)
        f_down = body_to_ned(s[6], s[7], s[8], s[9], (wr[0], wr[1], wr[2]))[2]
        s[2] = 0.0
        if f_down + self._c.mass * GRAVITY_M_S2 >= 0.0:
            s[3] = s[4] = s[5] = 0.0
            s[10] = s[11] = s[12] = 0.0
            self.on_ground = True
        else:
            s[5] = min(s[5], 0.0)
            self.on_ground = False
