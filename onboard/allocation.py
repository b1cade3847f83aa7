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
from tiltswarm.jit import available as jit_available
from tiltswarm.jit import entry, kernel, pick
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


#: Index map of the allocator's constants array (:meth:`Allocator.configure`): ``M^-1`` row by
#: row, the squared speed limits, the tilt limit, the feasible collective range (|F_z|).
A_MINV = 0  # 36
A_W2MIN, A_W2MAX, A_TMAX, A_FZ_LO, A_FZ_HI = 36, 37, 38, 39, 40
A_SIZE = 41
#: Index map of the result array (:class:`AllocationResult`'s fields, flat; clipped 0/1)
R_SPEED, R_TILT, R_LAT, R_YAW, R_TILT_TORQUE, R_CLIPPED = 0, 3, 6, 7, 8, 9
R_SIZE = 10


def _cpython_hypot(x: float, y: float) -> float:
    """``math.hypot(x, y)`` as CPython computes it (``vector_norm`` of Modules/mathmodule.c:
    scaling by a power of two, lossless squaring and summation, one differential correction),
    for the compiled kernels: numba's ``math.hypot`` is the C library's, which differs from
    CPython's in the last bit for about 1 input in 500. Dekker's product stands in for fma."""
    x = abs(x)
    y = abs(y)
    mx = x if x > y else y
    if math.isinf(mx):
        return mx
    if math.isnan(x) or math.isnan(y):
        return math.nan
    if mx == 0.0:
        return mx
    fac = 1.0
    e = math.frexp(mx)[1]
    if e < -1023:  # subnormal: CPython rescales by DBL_MIN first
        fac = 2.2250738585072014e-308
        x, y = x / fac, y / fac
        e = math.frexp(mx / fac)[1]
    scale = math.ldexp(1.0, -e)
    csum = 1.0
    frac1 = 0.0
    frac2 = 0.0
    for v in (x * scale, y * scale):
        hi, lo = _dl_mul(v, v)
        s = csum + hi
        frac2 += hi - (s - csum)
        csum = s
        frac1 += lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    hi, lo = _dl_mul(-h, h)
    s = csum + hi
    frac2 += hi - (s - csum)
    csum = s
    frac1 += lo
    d = csum - 1.0 + (frac1 + frac2)
    h += d / (2.0 * h)
    return fac * (h / scale)


@kernel
def _dl_mul(x: float, y: float) -> tuple[float, float]:
    """``x * y`` as a double-length (hi, lo) pair (Dekker's mul12)."""
    z = x * y
    t = 134217729.0 * x  # 2^27 + 1
    xh = t - (t - x)
    xl = x - xh
    t = 134217729.0 * y
    yh = t - (t - y)
    yl = y - yh
    return z, xh * yh - z + xh * yl + xl * yh + xl * yl


@kernel(compiled=_cpython_hypot)
def hypot(x: float, y: float) -> float:
    """``math.hypot``; compiled, :func:`_cpython_hypot` (the same bits)."""
    return math.hypot(x, y)


@kernel
def _row(ac, r: int, u) -> float:
    i = A_MINV + 6 * r
    return (
        ac[i] * u[0]
        + ac[i + 1] * u[1]
        + ac[i + 2] * u[2]
        + ac[i + 3] * u[3]
        + ac[i + 4] * u[4]
        + ac[i + 5] * u[5]
    )


@kernel
def omega_kernel(ac, u) -> tuple[float, float, float, float, float, float]:
    """``Omega = M^-1 U`` (no limits)."""
    return (
        _row(ac, 0, u),
        _row(ac, 1, u),
        _row(ac, 2, u),
        _row(ac, 3, u),
        _row(ac, 4, u),
        _row(ac, 5, u),
    )


@kernel
def _feasible(ac, om) -> bool:
    tmax = ac[A_TMAX]
    for i in range(3):
        s, c = om[i], om[i + 3]
        w2 = hypot(s, c)
        if w2 > ac[A_W2MAX] or w2 < ac[A_W2MIN] or abs(math.atan2(s, c)) > tmax:
            return False
    return True


@kernel
def _axpy(b, f: float, e) -> tuple[float, float, float, float, float, float]:
    """``b + f e`` for 6-tuples."""
    return (
        b[0] + f * e[0],
        b[1] + f * e[1],
        b[2] + f * e[2],
        b[3] + f * e[3],
        b[4] + f * e[4],
        b[5] + f * e[5],
    )


@kernel
def _largest_scale(ac, base, extra) -> float:
    """Largest f in [0, 1] with ``base + f extra`` feasible (base assumed feasible)."""
    if _feasible(ac, _axpy(base, 1.0, extra)):  # 1.0 * e is e: base + extra
        return 1.0
    lo, hi = 0.0, 1.0
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if _feasible(ac, _axpy(base, mid, extra)):
            lo = mid
        else:
            hi = mid
    return lo


@kernel
def _part(ac, c0: int, x0: float, c1: int, x1: float):
    """Column ``c0`` of ``M^-1`` times ``x0`` plus column ``c1`` times ``x1`` (c1 < 0: none)."""
    m = ac
    if c1 < 0:
        return (
            m[c0] * x0,
            m[6 + c0] * x0,
            m[12 + c0] * x0,
            m[18 + c0] * x0,
            m[24 + c0] * x0,
            m[30 + c0] * x0,
        )
    return (
        m[c0] * x0 + m[c1] * x1,
        m[6 + c0] * x0 + m[6 + c1] * x1,
        m[12 + c0] * x0 + m[12 + c1] * x1,
        m[18 + c0] * x0 + m[18 + c1] * x1,
        m[24 + c0] * x0 + m[24 + c1] * x1,
        m[30 + c0] * x0 + m[30 + c1] * x1,
    )


@kernel
def allocate_kernel(u, ac, out) -> None:
    """Rotor speeds and tilts for the wrench ``u`` into ``out`` (``R_*``); ``ac`` the
    constants (``A_*``). See the module docstring and :meth:`Allocator.allocate`."""
    om = omega_kernel(ac, u)
    # fast path: every rotor within its limits
    w2max, w2min, tmax = ac[A_W2MAX], ac[A_W2MIN], ac[A_TMAX]
    w1, w2, w3 = hypot(om[0], om[3]), hypot(om[1], om[4]), hypot(om[2], om[5])
    a1, a2, a3 = math.atan2(om[0], om[3]), math.atan2(om[1], om[4]), math.atan2(om[2], om[5])
    if (
        w2min <= w1 <= w2max
        and w2min <= w2 <= w2max
        and w2min <= w3 <= w2max
        and -tmax <= a1 <= tmax
        and -tmax <= a2 <= tmax
        and -tmax <= a3 <= tmax
    ):
        out[0], out[1], out[2] = math.sqrt(w1), math.sqrt(w2), math.sqrt(w3)
        out[3], out[4], out[5] = a1, a2, a3
        out[R_LAT] = out[R_YAW] = out[R_TILT_TORQUE] = 1.0
        out[R_CLIPPED] = 0.0
        return
    # Split the wrench into parts of falling priority and rebuild it part by part.
    lat = _part(ac, 0, u[0], 1, u[1])
    yaw = _part(ac, 5, u[5], -1, 0.0)
    tilt = _part(ac, 3, u[3], 4, u[4])
    # the body-z force nearest u[2] that the rotors can give on their own (thrust is upward,
    # F_z < 0; rotor i then carries w_i^2 = |F_z| n_i)
    lo, hi = ac[A_FZ_LO], ac[A_FZ_HI]
    mag = -u[2]
    fz = -(lo if mag < lo else (hi if mag > hi else mag))
    thrust_clipped = fz != u[2]
    base = _part(ac, 2, fz, -1, 0.0)  # collective thrust
    f_tilt = _largest_scale(ac, base, tilt)
    base = _axpy(base, f_tilt, tilt)
    f_yaw = _largest_scale(ac, base, yaw)
    base = _axpy(base, f_yaw, yaw)
    f_lat = _largest_scale(ac, base, lat)
    base = _axpy(base, f_lat, lat)
    clipped = False
    for i in range(3):
        s, c = base[i], base[i + 3]
        w2 = hypot(s, c)
        a = math.atan2(s, c)
        if w2 > w2max or w2 < w2min:
            w2 = w2min if w2min > w2 else w2  # max(w2, w2min)
            w2 = w2max if w2max < w2 else w2  # min(., w2max)
            clipped = True
        if abs(a) > tmax:
            a = math.copysign(tmax, a)
            clipped = True
        out[R_SPEED + i] = math.sqrt(w2)
        out[R_TILT + i] = a
    out[R_LAT], out[R_YAW], out[R_TILT_TORQUE] = f_lat, f_yaw, f_tilt
    out[R_CLIPPED] = 1.0 if (clipped or thrust_clipped) else 0.0


@entry(example=lambda: ((0.0,) * 6, np.zeros(A_SIZE), np.zeros(R_SIZE)))
def allocate_entry(u, ac, out) -> None:
    """:func:`allocate_kernel`, called from Python."""
    allocate_kernel(u, ac, out)


def allocation_result(r) -> AllocationResult:
    """:class:`AllocationResult` from a result array (``R_*``)."""
    v = r if type(r) is list else r.tolist()
    return AllocationResult((v[0], v[1], v[2]), (v[3], v[4], v[5]), v[6], v[7], v[8], v[9] != 0.0)


def allocation_saturated(r) -> bool:
    """:attr:`AllocationResult.saturated` of a result array (``R_*``)."""
    return bool(r[R_CLIPPED] != 0.0 or min(r[R_LAT], r[R_YAW], r[R_TILT_TORQUE]) < 1)


class Allocator:
    """Inverts the effectiveness model under rotor-speed and tilt limits.

    ``jit``: run :meth:`allocate` compiled (:mod:`tiltswarm.jit`; the same numbers). The
    constants live in the array ``_ac`` (``A_*``), changed in place by :meth:`configure`."""

    def __init__(
        self,
        geometry: TricopterGeometry,
        w_min_rad_s: float,
        w_max_rad_s: float,
        tilt_max_rad: float,
        jit: bool = True,
    ) -> None:
        self.jit = jit and jit_available()
        new = _new_array if self.jit else list
        self._ac = new([0.0] * A_SIZE)
        self._out = new([0.0] * R_SIZE)
        self._allocate = pick(allocate_entry, self.jit)
        self.configure(geometry, w_min_rad_s, w_max_rad_s, tilt_max_rad)

    def configure(
        self,
        geometry: TricopterGeometry,
        w_min_rad_s: float,
        w_max_rad_s: float,
        tilt_max_rad: float,
    ) -> None:
        """Take a geometry and limits (the constants array is rewritten in place)."""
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
        ac = [v for row in self._minv for v in row]
        ac += [
            self._w2_min,
            self._w2_max,
            self._tilt_max,
            self._w2_min / min(self._thrust_share),
            self._w2_max / max(self._thrust_share),
        ]
        self._ac[:] = [float(v) for v in ac]

    @classmethod
    def from_params(cls, p: ParamTable | None = None, jit: bool = True) -> Allocator:
        p = p if p is not None else onboard_params()
        return cls(*_limits(p), jit=jit)

    def configure_from_params(self, p: ParamTable) -> None:
        """:meth:`configure` from the ``MIX_`` parameters."""
        self.configure(*_limits(p))

    # ------------------------------------------------------------------------------------
    def omega(self, u: tuple[float, ...] | list[float]) -> list[float]:
        """``Omega = M^-1 U`` (no limits)."""
        return list(omega_kernel(self._minv_flat, tuple(u)))

    @property
    def _minv_flat(self) -> tuple[float, ...]:
        return tuple(v for row in self._minv for v in row)

    def allocate(self, u: tuple[float, ...] | list[float]) -> AllocationResult:
        """Rotor speeds and tilts for the wrench ``u`` (see the module docstring)."""
        u = (float(u[0]), float(u[1]), float(u[2]), float(u[3]), float(u[4]), float(u[5]))
        self._allocate(u, self._ac, self._out)
        return allocation_result(self._out)

    def wrench(self, rotor_speed_rad_s: tuple[float, ...], tilt_rad: tuple[float, ...]) -> list:
        """``U = M Omega`` for given actuator values (what the commands will produce)."""
        om = [w * w * math.sin(a) for w, a in zip(rotor_speed_rad_s, tilt_rad, strict=True)]
        om += [w * w * math.cos(a) for w, a in zip(rotor_speed_rad_s, tilt_rad, strict=True)]
        return (self.M @ np.array(om)).tolist()


def _limits(p: ParamTable) -> tuple:
    geo = TricopterGeometry(arm_m=p["MIX_ARM"], k_t=p["MIX_KT"], k_d=p["MIX_KD"])
    return geo, p["MIX_W_MIN"], p["MIX_W_MAX"], p["MIX_TILT_MAX"]


def _new_array(values: list[float]) -> np.ndarray:
    return np.array(values, dtype=np.float64)
