"""The distributed formation law of one agent (paper eq. 35 / 37), pure, in discrete time.

Consumes (each control period): the agent's own output ``y_i``, its neighbours' outputs and
offsets ``(y_j, h_j)`` with weights ``a_ij``, its pinning gain ``g_i``, the leader reference
``r`` and its own offset ``h_i``.
Publishes: the 6-DOF setpoint ``u_i`` for its vehicle.

    e_i = sum_j a_ij ((y_j - h_j) - (y_i - h_i)) + g_i (r + h_i - y_i)
    printed law (eq. 37):      u_i = sigma_i K(s) e_i
    incremental law:           u_i = y_i + sigma_i K(s) e_i
    setpoint law:              u_i[k] = u_i[k-1] + sigma_i dt K e_i[k]
    predictor law:             u_i = y_hat_i + sigma_i K e_i,  y_hat_i = z^-d M_d(z) u_i

``K(s)`` is diagonal (one SISO controller per channel) and realized by the exact zero-order-
hold discretization of its state-space form at the control period; ``sigma_i = 0`` opens the
loop (Proposition 1). Why the incremental form: ``docs/formation.md`` (to come with the ground
station); on a vehicle whose closed loop has unit DC gain the printed law leaves a steady
formation error, while the incremental one sees the integrator-like plant ``M / (1 - M)``.

The two setpoint forms integrate on the setpoint path instead of on the measured output, so a
vehicle whose DC gain is not 1 (an uncertainty ``delta(0) != 0``) still ends with zero error:
the setpoint law on the setpoint it last sent, the predictor law on the nominal model's
response ``y_hat`` to the setpoints it sent, delayed by the design delay (with the nominal model
it is the incremental law's loop exactly, ``docs/formation.md``). Their state (the last
setpoint, the predictor) starts from the measured output on the first period and after
:meth:`FormationNode.reset` (bumpless), and is kept through topology changes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from tiltswarm.lti import discretize, elements

LAWS = ("printed", "incremental", "setpoint", "predictor")
SETPOINT_FORMS = ("setpoint", "predictor")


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


class _Predictor:
    """``y_hat = P_hat(z) u`` per channel: discrete SISO ``(num, den)`` in z, strictly proper."""

    def __init__(self, tfs) -> None:
        from scipy.signal import tf2ss

        self._parts = []
        for num, den in tfs:
            A, B, C, D = tf2ss(np.asarray(num, float), np.asarray(den, float))
            if np.any(D != 0):
                raise ValueError("the predictor must be strictly proper")
            # the state a constant input u0 holds at rest: x = (I - A)^-1 B u0
            x1 = np.linalg.solve(np.eye(A.shape[0]) - A, B[:, 0])
            self._parts.append((A, B[:, 0], C[0], x1))
        self._x = None

    def start(self, u0) -> None:
        self._x = [x1 * float(u) for (_, _, _, x1), u in zip(self._parts, u0, strict=True)]

    @property
    def started(self) -> bool:
        return self._x is not None

    def output(self) -> np.ndarray:
        return np.array([c @ x for (_, _, c, _), x in zip(self._parts, self._x, strict=True)])

    def advance(self, u) -> None:
        self._x = [
            A @ x + b * float(v) for (A, b, _, _), x, v in zip(self._parts, self._x, u, strict=True)
        ]

    def reset(self) -> None:
        self._x = None


class FormationNode:
    """The law of agent ``agent``: :meth:`setpoint` once per control period."""

    def __init__(
        self,
        agent: int,
        K,
        dt_s: float,
        law: str = "incremental",
        limit=None,
        predictor=None,
    ) -> None:
        """``limit`` (m,) per channel: the largest ``|u_i - y_i|`` of the incremental law, the
        largest ``|u_i - y_hat_i|`` of the predictor law, the largest step ``|u_i[k] -
        u_i[k-1]|`` of the setpoint law (None: no limit); see :meth:`setpoint`. ``predictor``
        (predictor law): per channel the discrete ``(num, den)`` in z of ``z^-d M_d``
        (:attr:`ground_station.design.gate.Design.predictors`)."""
        if law not in LAWS:
            raise ValueError(f"law {law!r}: one of {', '.join(LAWS)}")
        self.agent = agent
        self.law = law
        self.dt_s = dt_s
        self.controller = DiscreteController(K, dt_s)
        self.limit = None if limit is None else np.asarray(limit, float)
        self._predictor = None
        if law == "setpoint":
            self._predictor = _Predictor([((1.0,), (1.0, 0.0))] * self.controller.channels)
        elif law == "predictor":
            if predictor is None or len(predictor) != self.controller.channels:
                raise ValueError("the predictor law needs P_hat for every channel")
            self._predictor = _Predictor(predictor)

    def reset(self) -> None:
        """Forget the controller's state and (setpoint forms) the setpoint history: the next
        period starts again from the measured output."""
        self.controller.reset()
        if self._predictor is not None:
            self._predictor.reset()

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
        if self.law == "printed":
            return v
        if self.law == "setpoint":
            v = self.dt_s * v
        if self.limit is not None:
            v = np.clip(v, -self.limit, self.limit)
        y = np.asarray(y_i, float)[: v.size]
        if self.law == "incremental":
            return y + v
        p = self._predictor
        if not p.started:
            p.start(y)
        u = p.output() + v
        p.advance(u)
        return u
