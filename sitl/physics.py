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
from tiltswarm.jit import available as jit_available
from tiltswarm.jit import entry, kernel, pick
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


#: Index map of the physics constants array the kernels read (:func:`physics_constants`):
#: 1/m, drag, inertia, mass, k_t, k_d; per rotor the spin sign, the tilt direction (x, y),
#: ``r_i x (0, 0, -1)`` and ``r_i x t_i``; the actuator gains and limits; ground on/off; dt.
PC_INV_M, PC_DRAG, PC_JX, PC_JY, PC_JZ, PC_MASS, PC_KT, PC_KD = range(8)
PC_SPIN = 8  # 3
PC_TDIR = 11  # 3 x (tx, ty)
PC_RXA = 17  # 3 x 3
PC_RXT = 26  # 3 x 3
PC_WGAIN, PC_TGAIN, PC_TSTEP, PC_TMAX, PC_WMIN, PC_WMAX, PC_GROUND, PC_DT = range(35, 43)
PC_SIZE = 43

#: Index map of the physics' mutable flags and inputs besides the state and actuators:
#: on the ground (0/1), the last touchdown speed (NaN: none yet), armed (0/1), rotor dead and
#: tilt stuck (0/1 per rotor), the air velocity (N, E, D) over the next step.
PM_ON_GROUND, PM_TOUCHDOWN, PM_ARMED = range(3)
PM_DEAD = 3  # 3
PM_STUCK = 6  # 3
PM_WIND = 9  # 3
PM_SIZE = 12


def physics_constants(p: ParamTable) -> list[float]:
    """The constants array (:data:`PC_SIZE`, index map ``PC_*``) of a ``SIM_`` table."""
    geo = geometry_from_params(p)
    pos = geo.rotor_positions_m
    dirs = geo.tilt_directions
    dt = 1.0 / int(p["SIM_RATE_HZ"])
    pc = [0.0] * PC_SIZE
    pc[PC_INV_M] = 1.0 / p["SIM_MASS"]
    pc[PC_DRAG] = p["SIM_DRAG"]
    pc[PC_JX], pc[PC_JY], pc[PC_JZ] = p["SIM_JXX"], p["SIM_JYY"], p["SIM_JZZ"]
    pc[PC_MASS] = p["SIM_MASS"]
    pc[PC_KT], pc[PC_KD] = geo.k_t, geo.k_d
    for i in range(3):
        pc[PC_SPIN + i] = geo.spin[i]
        pc[PC_TDIR + 2 * i : PC_TDIR + 2 * i + 2] = dirs[i][0:2]
        pc[PC_RXA + 3 * i : PC_RXA + 3 * i + 3] = cross(pos[i], THRUST_AXIS_UNTILTED)
        pc[PC_RXT + 3 * i : PC_RXT + 3 * i + 3] = cross(pos[i], dirs[i])
    pc[PC_WGAIN] = 1.0 - math.exp(-dt / p["SIM_MOT_TAU"])
    pc[PC_TGAIN] = 1.0 - math.exp(-dt / p["SIM_TILT_TAU"])
    pc[PC_TSTEP] = p["SIM_TILT_RATE"] * dt
    pc[PC_TMAX] = p["SIM_TILT_MAX"]
    pc[PC_WMIN] = p["SIM_W_MIN"]
    pc[PC_WMAX] = p["SIM_W_MAX"]
    pc[PC_GROUND] = 1.0 if p["SIM_GROUND"] else 0.0
    pc[PC_DT] = dt
    return [float(v) for v in pc]


@dataclass(frozen=True)
class _Constants:
    """Per-run constants, derived once from the parameter table."""

    mass: float
    k_t: float
    k_d: float
    wind: Vec3
    pc: tuple[float, ...]  # physics_constants

    @classmethod
    def from_params(cls, p: ParamTable) -> _Constants:
        geo = geometry_from_params(p)
        return cls(
            mass=p["SIM_MASS"],
            k_t=geo.k_t,
            k_d=geo.k_d,
            wind=(p["SIM_WIND_N"], p["SIM_WIND_E"], p["SIM_WIND_D"]),
            pc=tuple(physics_constants(p)),
        )

    @property
    def packed(self) -> tuple[float, ...]:
        """Constants of :func:`_derivative`, as one tuple."""
        pc = self.pc
        return (pc[PC_INV_M], pc[PC_DRAG], *self.wind, pc[PC_JX], pc[PC_JY], pc[PC_JZ])


def geometry_from_params(p: ParamTable) -> TricopterGeometry:
    """The true airframe geometry from a ``SIM_`` parameter table."""
    return TricopterGeometry(arm_m=p["SIM_ARM"], k_t=p["SIM_KT"], k_d=p["SIM_KD"])


def rotor_wrench(c: _Constants, w: Sequence[float], alpha: Sequence[float]) -> tuple[float, ...]:
    """Body-frame force [N] and moment [N m] of the three rotors, ``(Fx, Fy, Fz, Mx, My, Mz)``."""
    return wrench_kernel(c.pc, w, alpha)


@kernel
def wrench_kernel(pc, w, alpha) -> tuple[float, ...]:
    """:func:`rotor_wrench` on the constants array ``pc`` (``PC_*``); ``w``, ``alpha`` three
    rotor speeds [rad/s] and tilts [rad]."""
    fx = fy = fz = mx = my = mz = 0.0
    kt, kd = pc[PC_KT], pc[PC_KD]
    for i in range(3):
        wi = w[i]
        ai = alpha[i]
        spin = pc[PC_SPIN + i]
        tx, ty = pc[PC_TDIR + 2 * i], pc[PC_TDIR + 2 * i + 1]
        ax, ay, az = pc[PC_RXA + 3 * i], pc[PC_RXA + 3 * i + 1], pc[PC_RXA + 3 * i + 2]
        bx, by, bz = pc[PC_RXT + 3 * i], pc[PC_RXT + 3 * i + 1], pc[PC_RXT + 3 * i + 2]
        w2 = wi * wi
        thrust = kt * w2
        torque = spin * kd * w2
        sa = math.sin(ai)
        ca = math.cos(ai)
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


@kernel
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


class ArrayView:
    """A fixed-length window ``[start, start + n)`` of a kernel's state array (a list in a
    plain run, a float64 array in a compiled one) that reads and writes through: indexing,
    slices, iteration and ``==`` as on a list, with Python floats (or bools) out."""

    __slots__ = ("_a", "_i", "_kind", "_n")

    def __init__(self, a, start: int, n: int = 3, kind: type = float) -> None:
        self._a, self._i, self._n, self._kind = a, start, n, kind

    def __len__(self) -> int:
        return self._n

    def _list(self) -> list:
        part = self._a[self._i : self._i + self._n]
        if self._kind is float:  # an array's tolist() gives Python floats already
            return part.tolist() if hasattr(part, "tolist") else [float(v) for v in part]
        k = self._kind
        return [k(v) for v in part]

    def __iter__(self):
        return iter(self._list())

    def __getitem__(self, i):
        if isinstance(i, slice):
            return self._list()[i]
        if not -self._n <= i < self._n:
            raise IndexError(i)
        return self._kind(self._a[self._i + i % self._n])

    def __setitem__(self, i, v) -> None:
        if isinstance(i, slice):
            idx = range(self._n)[i]
            vals = [float(x) for x in v]
            if len(vals) != len(idx):
                raise ValueError(f"{len(vals)} values for {len(idx)} places")
            for j, x in zip(idx, vals, strict=True):
                self._a[self._i + j] = x
            return
        if not -self._n <= i < self._n:
            raise IndexError(i)
        self._a[self._i + i % self._n] = float(v)

    def __eq__(self, other) -> bool:
        try:
            return self._list() == list(other)
        except TypeError:
            return NotImplemented

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        return repr(self._list())


@dataclass
class ActuatorState:
    """Rotor speeds [rad/s] and tilt angles [rad] the actuators have actually reached (lists,
    or :class:`ArrayView` windows of :class:`TricopterPhysics`'s actuator array)."""

    rotor_speed_rad_s: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    tilt_rad: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@entry(
    example=lambda: (
        np.zeros(STATE_SIZE),
        np.zeros(6),
        np.zeros(PM_SIZE),
        np.zeros(PC_SIZE),
        (0.0, 0.0, 0.0),
        (0.0, 0.0, 0.0),
    )
)
def physics_step(x, act, pm, pc, rotor_cmd, tilt_cmd) -> None:
    """One physics step in place: the actuators (``act``: rotor speeds then tilts) toward
    ``rotor_cmd`` [rad/s] and ``tilt_cmd`` [rad] held over the step, then the rigid body ``x``
    (:data:`STATE_INDEX`) by one RK4 step at the mean actuator states, then the ground.
    ``pm``: flags and wind (``PM_*``), ``pc``: constants (``PC_*``)."""
    w0, w1, w2 = act[0], act[1], act[2]
    a0, a1, a2 = act[3], act[4], act[5]
    wg, tg, tstep, tmax = pc[PC_WGAIN], pc[PC_TGAIN], pc[PC_TSTEP], pc[PC_TMAX]
    wmin, wmax = pc[PC_WMIN], pc[PC_WMAX]
    armed = pm[PM_ARMED] != 0.0
    for i in range(3):
        if armed and pm[PM_DEAD + i] == 0.0:
            cmd = rotor_cmd[i]
            cmd = wmin if cmd < wmin else (wmax if cmd > wmax else cmd)
        else:
            cmd = 0.0
        act[i] += (cmd - act[i]) * wg
        if pm[PM_STUCK + i] == 0.0:
            tc = tilt_cmd[i]
            tc = -tmax if tc < -tmax else (tmax if tc > tmax else tc)
            da = (tc - act[3 + i]) * tg
            da = -tstep if da < -tstep else (tstep if da > tstep else da)
            act[3 + i] += da
    w_mid = (0.5 * (act[0] + w0), 0.5 * (act[1] + w1), 0.5 * (act[2] + w2))
    a_mid = (0.5 * (act[3] + a0), 0.5 * (act[4] + a1), 0.5 * (act[5] + a2))
    wr = wrench_kernel(pc, w_mid, a_mid)
    k = (
        pc[PC_INV_M],
        pc[PC_DRAG],
        pm[PM_WIND],
        pm[PM_WIND + 1],
        pm[PM_WIND + 2],
        pc[PC_JX],
        pc[PC_JY],
        pc[PC_JZ],
    )
    rk4(x, k, wr, pc[PC_DT])
    if pc[PC_GROUND] != 0.0 and (pm[PM_ON_GROUND] != 0.0 or x[2] >= 0.0):
        ground_contact(x, pm, pc, wr)


@kernel
def rk4(x, k, wr, h: float) -> None:
    """Classic RK4 over the rigid body ``x`` in place with the wrench held; ``_derivative``
    inlined as :func:`_rates` on the ten states that have non-trivial derivatives."""
    n, e, d, vn, ve, vd = x[0], x[1], x[2], x[3], x[4], x[5]
    qw, qx, qy, qz, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11], x[12]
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
    x[0] = n + h6 * (6.0 * vn + h * (a1[0] + a2[0] + a3[0]))
    x[1] = e + h6 * (6.0 * ve + h * (a1[1] + a2[1] + a3[1]))
    x[2] = d + h6 * (6.0 * vd + h * (a1[2] + a2[2] + a3[2]))
    x[3] = vn + h6 * (a1[0] + 2.0 * (a2[0] + a3[0]) + a4[0])
    x[4] = ve + h6 * (a1[1] + 2.0 * (a2[1] + a3[1]) + a4[1])
    x[5] = vd + h6 * (a1[2] + 2.0 * (a2[2] + a3[2]) + a4[2])
    qw = qw + h6 * (a1[3] + 2.0 * (a2[3] + a3[3]) + a4[3])
    qx = qx + h6 * (a1[4] + 2.0 * (a2[4] + a3[4]) + a4[4])
    qy = qy + h6 * (a1[5] + 2.0 * (a2[5] + a3[5]) + a4[5])
    qz = qz + h6 * (a1[6] + 2.0 * (a2[6] + a3[6]) + a4[6])
    x[10] = p + h6 * (a1[7] + 2.0 * (a2[7] + a3[7]) + a4[7])
    x[11] = q + h6 * (a1[8] + 2.0 * (a2[8] + a3[8]) + a4[8])
    x[12] = r + h6 * (a1[9] + 2.0 * (a2[9] + a3[9]) + a4[9])
    inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    x[6] = qw * inv
    x[7] = qx * inv
    x[8] = qy * inv
    x[9] = qz * inv


@kernel
def ground_contact(x, pm, pc, wr) -> None:
    """Ground plane at down = 0: no penetration; resting contact stops the vehicle."""
    if x[2] < 0.0:  # lifted off
        pm[PM_ON_GROUND] = 0.0
        return
    if pm[PM_ON_GROUND] == 0.0:
        pm[PM_TOUCHDOWN] = x[5]
    # rests on the ground while the net force pushes it down (thrust below weight)
    f_down = body_to_ned(x[6], x[7], x[8], x[9], (wr[0], wr[1], wr[2]))[2]
    x[2] = 0.0
    if f_down + pc[PC_MASS] * GRAVITY_M_S2 >= 0.0:
        for i in (3, 4, 5, 10, 11, 12):
            x[i] = 0.0
        pm[PM_ON_GROUND] = 1.0
    else:
        if x[5] > 0.0:  # min(vd, 0)
            x[5] = 0.0
        pm[PM_ON_GROUND] = 0.0


class TricopterPhysics:
    """Fixed-step simulator of one tricopter.

    Each :meth:`step` advances ``dt = 1 / SIM_RATE_HZ``: the actuators first (exact
    first-order lag for rotor speed; rate- and angle-limited lag for the tilt servos), then
    the rigid body by one RK4 step with the rotor wrench evaluated at the actuator states
    averaged over the step (:func:`physics_step`).

    ``faults`` hooks (used by the SITL process): ``rotor_dead[i]`` forces rotor ``i`` to zero
    speed, ``tilt_stuck[i]`` freezes servo ``i`` where it is.

    ``jit``: run the step compiled (:mod:`tiltswarm.jit`; the same flight as the plain run).
    The state lives in arrays the kernels work on in place: ``_x`` (:data:`STATE_INDEX`),
    ``_act`` (rotor speeds, tilts), ``_pm`` (``PM_*``) and the constants ``_pc`` (``PC_*``).
    """

    def __init__(
        self,
        params: ParamTable | None = None,
        state: RigidBodyState | None = None,
        jit: bool = True,
    ) -> None:
        self.params = params if params is not None else sim_params()
        p = self.params
        self._c = _Constants.from_params(p)
        #: the true airframe (what a 3D view draws)
        self.geometry = geometry_from_params(p)
        self.rate_hz: int = int(p["SIM_RATE_HZ"])
        self.dt = 1.0 / self.rate_hz
        self._ground = bool(p["SIM_GROUND"])
        self.time_s = 0.0
        self.steps = 0
        self.jit = jit and jit_available()
        new = _new_array if self.jit else list
        st = state if state is not None else RigidBodyState()
        self._x = new(st.to_array().tolist())
        self._act = new([0.0] * 6)
        pm = [0.0] * PM_SIZE
        pm[PM_TOUCHDOWN] = math.nan
        pm[PM_WIND : PM_WIND + 3] = self._c.wind
        self._pm = new(pm)
        self._pc = new(list(self._c.pc))
        self._step = pick(physics_step, self.jit)
        self.actuators = ActuatorState(ArrayView(self._act, 0), ArrayView(self._act, 3))
        self.rotor_dead = ArrayView(self._pm, PM_DEAD, kind=bool)
        self.tilt_stuck = ArrayView(self._pm, PM_STUCK, kind=bool)
        self._bind_views()
        self.on_ground = self._ground and self._x[2] >= 0.0
        #: gusts and turbulence (:mod:`sitl.wind`), None for steady wind; with them
        #: :meth:`step` is :meth:`_step_in_wind` (without, a step pays nothing for them)
        self.wind: WindModel | None = None
        if needs_seed(p):
            self.wind = WindModel(p, self.dt)
            self.step = self._step_in_wind  # type: ignore[method-assign]

    def _bind_views(self) -> None:
        """Point the list-like views at the present arrays (after a fused vehicle took
        them over: :mod:`sitl.fused`)."""
        act = self.actuators
        act.rotor_speed_rad_s._a = act.tilt_rad._a = self._act
        self.rotor_dead._a = self.tilt_stuck._a = self._pm

    # ------------------------------------------------------------------------------------
    @property
    def state(self) -> RigidBodyState:
        return RigidBodyState.from_array(self._x)

    @state.setter
    def state(self, st: RigidBodyState) -> None:
        self._x[:] = st.to_array().tolist()

    @property
    def _s(self) -> list[float]:
        """The 13-state as a list (:data:`STATE_INDEX`)."""
        x = self._x
        return x if type(x) is list else x.tolist()

    @property
    def armed(self) -> bool:
        return bool(self._pm[PM_ARMED] != 0.0)

    @armed.setter
    def armed(self, armed: bool) -> None:
        self._pm[PM_ARMED] = 1.0 if armed else 0.0

    @property
    def on_ground(self) -> bool:
        return bool(self._pm[PM_ON_GROUND] != 0.0)

    @on_ground.setter
    def on_ground(self, on: bool) -> None:
        self._pm[PM_ON_GROUND] = 1.0 if on else 0.0

    @property
    def last_touchdown_speed_m_s(self) -> float | None:
        v = float(self._pm[PM_TOUCHDOWN])
        return None if math.isnan(v) else v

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
        if self.jit:
            rc, tc = rotor_cmd_rad_s, tilt_cmd_rad
            rotor_cmd_rad_s = (float(rc[0]), float(rc[1]), float(rc[2]))
            tilt_cmd_rad = (float(tc[0]), float(tc[1]), float(tc[2]))
        self._step(self._x, self._act, self._pm, self._pc, rotor_cmd_rad_s, tilt_cmd_rad)
        self.steps += 1
        self.time_s = self.steps * self.dt

    def _rk4(self, wr: tuple[float, ...]) -> None:
        """One RK4 step of the rigid body alone with the wrench ``wr`` held (:func:`rk4`, run
        as Python)."""
        pc, pm = self._pc, self._pm
        k = (pc[PC_INV_M], pc[PC_DRAG], *pm[PM_WIND : PM_WIND + 3], pc[PC_JX], pc[PC_JY], pc[PC_JZ])
        rk4(self._x, tuple(float(v) for v in k), wr, self.dt)

    def _step_in_wind(
        self, rotor_cmd_rad_s: Sequence[float], tilt_cmd_rad: Sequence[float]
    ) -> None:
        """:meth:`step` with the wind of :attr:`wind` at this step held over it."""
        self.next_wind()
        TricopterPhysics.step(self, rotor_cmd_rad_s, tilt_cmd_rad)

    def next_wind(self) -> None:
        """Advance :attr:`wind` one step and hold its air velocity over the next step (a
        caller that steps the kernel itself calls this first; without gusts or turbulence the
        steady wind stays)."""
        if self.wind is not None:
            wn, we, wd = self.wind.step()
            pm = self._pm
            pm[PM_WIND] = wn
            pm[PM_WIND + 1] = we
            pm[PM_WIND + 2] = wd


def _new_array(values: list[float]) -> np.ndarray:
    return np.array(values, dtype=np.float64)
