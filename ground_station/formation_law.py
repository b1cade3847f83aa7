"""The distributed formation law of one agent (paper eq. 35 / 37), pure, in discrete time.

Consumes (each control period): the agent's own output ``y_i``, its neighbours' outputs and
offsets ``(y_j, h_j)`` with weights ``a_ij``, its pinning gain ``g_i``, the leader reference
``r`` and its own offset ``h_i``.
Publishes: the 6-DOF setpoint ``u_i`` for its vehicle.

    e_i = sum_j a_ij ((y_j - h_j) - (y_i - h_i)) + g_i (r + h_i - y_i)
    printed law (eq. 37):      u_i = sigma_i K(s) e_i
    incremental law:           u_i = y_i + sigma_i K(s) e_i

``K(s)`` is diagonal (one SISO controller per channel) and realized by the exact zero-order-
hold discretization of its state-space form at the control period; ``sigma_i = 0`` opens the
loop (Proposition 1). Why the incremental form: ``docs/formation.md`` (to come with the ground
station); on a vehicle whose closed loop has unit DC gain the printed law leaves a steady
formation error, while the incremental one sees the integrator-like plant ``M / (1 - M)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from tiltswarm.lti import discretize, elements

LAWS = ("printed", "incremental")


class DiscreteController:
    """A diagonal K(s) (m channels) at sample time ``dt_s``: ``step(e) -> K e``, shape (m,)."""

    def __init__(self, K, dt_s: float) -> None:
        import warnings

        import control

        if not dt_s > 0:
            raise ValueError(f"control period must be positive, got {dt_s}")
        self.dt_s = dt_s
        self._parts = []
        for j, k in enumerate(elements(K)):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                ss = control.tf2ss(k)
            A = np.atleast_2d(np.asarray(ss.A, float))
            B = np.asarray(ss.B, float).reshape(A.shape[0], 1)
            C = np.asarray(ss.C, float).reshape(1, A.shape[0])
            D = float(np.asarray(ss.D).reshape(-1)[0])
            if A.size and np.any(np.linalg.eigvals(A).real > 0):
                raise ValueError(f"k_{j + 1} is unstable")
            Ad, Bd = discretize(A, B, dt_s) if A.size else (A, B)
            self._parts.append((Ad, Bd[:, 0], C[0], D))
        # every channel in one state-space system (block diagonal): one step is two small
        # matrix products instead of two per channel
        n = sum(p[0].shape[0] for p in self._parts)
        m = len(self._parts)
        self._A, self._B = np.zeros((n, n)), np.zeros((n, m))
        self._C, self._D = np.zeros((m, n)), np.zeros(m)
        i = 0
        for j, (Ad, bd, c, d) in enumerate(self._parts):
            k = Ad.shape[0]
            self._A[i : i + k, i : i + k] = Ad
            self._B[i : i + k, j] = bd
            self._C[j, i : i + k] = c
            self._D[j] = d
            i += k
        self._x = np.zeros(n)

    @property
    def channels(self) -> int:
        return len(self._parts)

    def reset(self) -> None:
        self._x[:] = 0.0

    def step(self, e: Sequence[float]) -> np.ndarray:
        """Output for the input held over the coming period (``u_k = C x_k + D e_k``)."""
        e = np.asarray(e, float)[: self._D.size]
        out = self._C @ self._x + self._D * e
        self._x = self._A @ self._x + self._B @ e
        return out


class FormationNode:
    """The law of agent ``agent``: :meth:`setpoint` once per control period."""

    def __init__(self, agent: int, K, dt_s: float, law: str = "incremental", limit=None) -> None:
        """``limit`` (m,) the largest increment ``|u_i - y_i|`` per channel of the incremental
        law (None: no limit); see :meth:`setpoint`."""
        if law not in LAWS:
            raise ValueError(f"law {law!r}: one of {', '.join(LAWS)}")
        self.agent = agent
        self.law = law
        self.controller = DiscreteController(K, dt_s)
        self.limit = None if limit is None else np.asarray(limit, float)

    @staticmethod
    def error(
        y_i: Sequence[float],
        h_i: Sequence[float],
        neighbours: Mapping[int, tuple[float, Sequence[float], Sequence[float]]],
        pinning: float,
        reference: Sequence[float],
    ) -> np.ndarray:
        """``e_i`` of the module docstring; ``neighbours[j] = (a_ij, y_j, h_j)``. Plain float
        arithmetic per channel (six numbers: numpy's per-call cost is larger than the sums),
        in the same order of operations as the vector form, so the same result to the bit."""
        yi = [float(v) for v in y_i]
        di = [yc - float(hc) for yc, hc in zip(yi, h_i, strict=True)]  # y_i - h_i
        e = [
            pinning * ((float(rc) + float(hc)) - yc)
            for rc, hc, yc in zip(reference, h_i, yi, strict=True)
        ]
        for a, yj, hj in neighbours.values():
            e = [
                ec + a * ((float(yc) - float(hc)) - dc)
                for ec, yc, hc, dc in zip(e, yj, hj, di, strict=True)
            ]
        return np.array(e)

    def setpoint(self, y_i, h_i, neighbours, pinning: float, reference, sigma: float) -> np.ndarray:
        """u_i for the coming period. With a ``limit`` the incremental law's step ahead of the
        measurement is clipped per channel: the vehicle's inner loop is linear (the model the
        design rests on) only for small tracking errors, and a large error drives the sliding
        law into its speed limit, whose phase lag can sustain an oscillation. A clip is a
        static gain in (0, 1] and adds no lag; sigma* holds for every gain below sigma."""
        return self.setpoint_from_error(
            y_i, self.error(y_i, h_i, neighbours, pinning, reference), sigma
        )

    def setpoint_from_error(self, y_i, e, sigma: float) -> np.ndarray:
        """:meth:`setpoint` from an ``e_i`` already computed (:meth:`error`)."""
        v = sigma * self.controller.step(e)
        if self.law != "incremental":
            return v
        if self.limit is not None:
            v = np.clip(v, -self.limit, self.limit)
        return np.asarray(y_i, float) + v
