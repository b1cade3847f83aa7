"""Wind the airframe flies in: steady, 1-cosine gusts and Dryden turbulence, seeded.

Consumes: the ``SIM_WIND_*`` parameters (:mod:`sitl.params`) and the physics step ``dt``.
Publishes: the air velocity in local NED [m/s] at each physics step (:meth:`WindModel.step`);
:mod:`sitl.physics` subtracts it from the vehicle's velocity in the drag term, which is where
this airframe model sees the air (there is no rotor-inflow model: wind acts through drag).

Components, summed:

* **steady** ``(SIM_WIND_N, SIM_WIND_E, SIM_WIND_D)``;
* **gusts**: the discrete 1-cosine gust of MIL-F-8785C (3.7.2.1) in time,
  ``v(t) = (A / 2) (1 - cos(2 pi (t - t0) / T_g))`` for ``t0 <= t <= t0 + T_g``, amplitude
  ``A = SIM_WIND_GUST`` along the steady wind's direction (north when there is none), length
  ``T_g = SIM_WIND_GUSTDUR`` (``--param SIM_WIND_GUST_DUR`` sets it too); the quiet time
  between one gust's end and the next's start is exponential with mean ``SIM_WIND_GUST_T``;
* **turbulence**: the Dryden forms of MIL-F-8785C (3.7.2) / MIL-HDBK-1797, with the
  turbulence field frozen and carried past the vehicle at speed V (Taylor's hypothesis), so
  that with tau = L / V

      H_u(s) = sigma sqrt(2 L / (pi V)) / (1 + tau s)                       (longitudinal)
      H_v(s) = H_w(s) = sigma sqrt(L / (pi V)) (1 + sqrt(3) tau s) / (1 + tau s)^2

  driven by white noise of unit (one-sided) spectral density: each component has standard
  deviation sigma, ``R_u(r) = sigma^2 exp(-r / L)`` and ``R_v(r) = sigma^2 exp(-r / L)
  (1 - r / (2 L))`` at separation r = V t. The intensity ``sigma = SIM_WIND_TURB`` and the
  length ``L = SIM_WIND_TURB_L`` are parameters, the same on the three axes (at low altitude
  MIL-HDBK-1797 gives ``L_w = h``, ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2`` and
  ``sigma_w = 0.1 W_20``, ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``, h and L
  in feet: pick sigma and L from them for the height flown). The u axis is the steady wind's
  horizontal direction (north without one), v horizontal to its right, w down. V is the
  steady wind's speed, at least :data:`MIN_CONVECTION_M_S` (a hovering multirotor in still
  air has no airspeed to carry the field; the floor keeps tau finite).

  The filters are discretised exactly for white-noise input: u as the AR(1) process
  ``u[k+1] = a u[k] + sigma sqrt(1 - a^2) n[k]``, ``a = exp(-dt / tau)``; v and w as the
  two-state chain ``1 / (1 + tau s)`` twice, whose discrete noise covariance is
  ``Q = P - Phi P Phi^T`` with P the stationary covariance and Phi = exp(A dt), so the
  sampled process has exactly the continuous one's variance and correlation at every dt.
  Each starts from a draw of its stationary distribution.

Randomness: :class:`random.Random` streams seeded from ``SIM_WIND_SEED`` (one for gust times,
one for turbulence), advanced once per physics step and only by it: a seed fixes the wind of
a run whatever the clock. Seed 0 means none (the stream is seeded from the OS and the seed
drawn is reported in :attr:`WindModel.seed`); ``tiltswarm sitl --clock lockstep`` refuses it.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping

__all__ = [
    "MIN_CONVECTION_M_S",
    "DrydenTurbulence",
    "GustSchedule",
    "WindModel",
    "needs_seed",
]

#: Lowest speed at which the frozen turbulence field is carried past the vehicle [m/s].
MIN_CONVECTION_M_S = 1.0


def needs_seed(p: Mapping[str, float]) -> bool:
    """The parameters ask for random wind (gusts or turbulence)."""
    return p["SIM_WIND_GUST"] > 0.0 or p["SIM_WIND_TURB"] > 0.0


def _unit_or_north(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return (v[0] / n, v[1] / n, v[2] / n) if n > 0.0 else (1.0, 0.0, 0.0)


class GustSchedule:
    """1-cosine gusts of amplitude ``amp`` [m/s] lasting ``dur`` [s], exponential quiet times of
    mean ``mean_gap`` [s] between them, the first one a quiet time after t = 0."""

    def __init__(self, amp: float, mean_gap: float, dur: float, rng: random.Random) -> None:
        self.amp = amp
        self.mean_gap = mean_gap
        self.dur = dur
        self._rng = rng
        self.start_s = rng.expovariate(1.0 / mean_gap)
        self.starts: list[float] = [self.start_s]  # every gust scheduled so far

    def value(self, t: float) -> float:
        """Gust speed at time ``t`` (``t`` must not go back)."""
        while t > self.start_s + self.dur:
            self.start_s += self.dur + self._rng.expovariate(1.0 / self.mean_gap)
            self.starts.append(self.start_s)
        if t < self.start_s:
            return 0.0
        return 0.5 * self.amp * (1.0 - math.cos(2.0 * math.pi * (t - self.start_s) / self.dur))


class DrydenTurbulence:
    """Dryden turbulence (u, v, w) [m/s] of intensity ``sigma`` and length ``length_m`` carried
    at ``speed_m_s``, sampled every ``dt`` (see the module docstring for the forms)."""

    def __init__(
        self, sigma: float, length_m: float, speed_m_s: float, dt: float, rng: random.Random
    ) -> None:
        self.sigma = sigma
        self.length_m = length_m
        self.speed_m_s = speed_m_s
        self.tau_s = length_m / speed_m_s
        self.dt = dt
        g = self._g = rng.gauss
        alpha = 1.0 / self.tau_s
        a = math.exp(-dt * alpha)
        self._a = a
        self._su = sigma * math.sqrt(1.0 - a * a)
        # v, w: x1 = 1/(1 + tau s) n, x2 = 1/(1 + tau s) x1, y = sigma sqrt(tau) (sqrt3 x1 +
        # (1 - sqrt3) x2) for unit two-sided white noise; stationary covariance P (unit noise):
        p11, p12, p22 = alpha / 2.0, alpha / 4.0, alpha / 4.0
        # Phi = exp(A dt) = a [[1, 0], [alpha dt, 1]]
        self._f21 = a * alpha * dt
        f11, f21, f22 = a, self._f21, a
        # Q = P - Phi P Phi^T
        q11 = p11 - f11 * f11 * p11
        q12 = p12 - (f11 * (f21 * p11 + f22 * p12))
        q22 = p22 - (f21 * f21 * p11 + 2.0 * f21 * f22 * p12 + f22 * f22 * p22)
        self._l11 = math.sqrt(q11)
        self._l21 = q12 / self._l11
        self._l22 = math.sqrt(max(q22 - self._l21 * self._l21, 0.0))
        k = sigma * math.sqrt(self.tau_s)
        self._c1 = k * math.sqrt(3.0)
        self._c2 = k * (1.0 - math.sqrt(3.0))
        # start stationary: u ~ N(0, sigma^2), (x1, x2) ~ N(0, P)
        self.u = sigma * g()
        m11 = math.sqrt(p11)
        m21 = p12 / m11
        m22 = math.sqrt(p22 - m21 * m21)
        self._x = []
        for _ in range(2):
            z1, z2 = g(), g()
            self._x.append([m11 * z1, m21 * z1 + m22 * z2])
        self.v, self.w = (self._c1 * x1 + self._c2 * x2 for x1, x2 in self._x)

    def step(self) -> tuple[float, float, float]:
        """Advance one ``dt``; the new (u, v, w)."""
        g = self._g
        self.u = self._a * self.u + self._su * g()
        a, f21, l11, l21, l22, c1, c2 = (
            self._a,
            self._f21,
            self._l11,
            self._l21,
            self._l22,
            self._c1,
            self._c2,
        )
        out = []
        for x in self._x:
            z1, z2 = g(), g()
            x1, x2 = x
            x[0] = a * x1 + l11 * z1
            x[1] = f21 * x1 + a * x2 + l21 * z1 + l22 * z2
            out.append(c1 * x[0] + c2 * x[1])
        self.v, self.w = out
        return self.u, self.v, self.w


class WindModel:
    """Steady + gusts + turbulence in local NED, advanced by the physics step."""

    def __init__(self, p: Mapping[str, float], dt: float) -> None:
        self.steady = (p["SIM_WIND_N"], p["SIM_WIND_E"], p["SIM_WIND_D"])
        seed = int(p["SIM_WIND_SEED"])
        self.seed = seed if seed != 0 else random.SystemRandom().randrange(1, 2**31)
        self.dt = dt
        self.time_s = 0.0
        self.gust_dir = _unit_or_north(self.steady)
        self.gusts = None
        if p["SIM_WIND_GUST"] > 0.0:
            self.gusts = GustSchedule(
                p["SIM_WIND_GUST"],
                p["SIM_WIND_GUST_T"],
                p["SIM_WIND_GUSTDUR"],
                random.Random(f"{self.seed}:gust"),
            )
        self.turbulence = None
        hn, he = self.steady[0], self.steady[1]
        h = math.hypot(hn, he)
        self._u_axis = (hn / h, he / h) if h > 0.0 else (1.0, 0.0)
        if p["SIM_WIND_TURB"] > 0.0:
            speed = max(math.sqrt(sum(v * v for v in self.steady)), MIN_CONVECTION_M_S)
            self.turbulence = DrydenTurbulence(
                p["SIM_WIND_TURB"],
                p["SIM_WIND_TURB_L"],
                speed,
                dt,
                random.Random(f"{self.seed}:turbulence"),
            )
        self.gust_m_s = 0.0
        self.turbulence_ned = (0.0, 0.0, 0.0)
        self.ned = self.steady

    def step(self) -> tuple[float, float, float]:
        """Advance one physics step; the air velocity (N, E, D) [m/s] over it."""
        n, e, d = self.steady
        if self.gusts is not None:
            gv = self.gust_m_s = self.gusts.value(self.time_s)
            gn, ge, gd = self.gust_dir
            n, e, d = n + gv * gn, e + gv * ge, d + gv * gd
        tb = self.turbulence
        if tb is not None:
            u, v, w = tb.u, tb.v, tb.w
            cu, su = self._u_axis
            tn, te = cu * u - su * v, su * u + cu * v
            self.turbulence_ned = (tn, te, w)
            n, e, d = n + tn, e + te, d + w
            tb.step()
        self.time_s += self.dt
        self.ned = (n, e, d)
        return self.ned
