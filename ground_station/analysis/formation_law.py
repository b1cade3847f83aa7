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
        self._x[:] = self._A @ self._x + self._B @ e  # in place: a bank's row (FormationBank)
        return out


class _Predictor:
    """``y_hat = P_hat(z) u`` per channel: discrete SISO ``(num, den)`` in z, strictly proper;
    every channel in one block-diagonal state space (``A``, ``B``, ``C``), its state one
    vector (a bank's row, :class:`FormationBank`)."""

    def __init__(self, tfs) -> None:
        from scipy.signal import tf2ss

        parts = []
        for num, den in tfs:
            A, B, C, D = tf2ss(np.asarray(num, float), np.asarray(den, float))
            if np.any(D != 0):
                raise ValueError("the predictor must be strictly proper")
            # the state a constant input u0 holds at rest: x = (I - A)^-1 B u0
            x1 = np.linalg.solve(np.eye(A.shape[0]) - A, B[:, 0])
            parts.append((A, B[:, 0], C[0], x1))
        n, m = sum(p[0].shape[0] for p in parts), len(parts)
        self.A, self.B, self.C = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n))
        self.X1 = np.zeros((n, m))  # rest state per unit of each channel's input
        i = 0
        for j, (A, b, c, x1) in enumerate(parts):
            k = A.shape[0]
            self.A[i : i + k, i : i + k] = A
            self.B[i : i + k, j] = b
            self.C[j, i : i + k] = c
            self.X1[i : i + k, j] = x1
            i += k
        self._x = np.zeros(n)
        self._on = np.zeros(1, bool)  # started (a bank's flag)

    def start(self, u0) -> None:
        self._x[:] = self.X1 @ np.asarray(u0, float)
        self._on[0] = True

    @property
    def started(self) -> bool:
        return bool(self._on[0])

    def output(self) -> np.ndarray:
        return self.C @ self._x

    def advance(self, u) -> None:
        self._x[:] = self.A @ self._x + self.B @ np.asarray(u, float)

    def reset(self) -> None:
        self._on[0] = False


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


class _Rows:
    """``X -> X @ M.T`` over the rows of ``X`` (one agent each), as elementwise sums over the
    non-zero entries of each row of ``M`` in column order: the same operations whatever the
    number of rows (the realised K is block diagonal, mostly zeros, and tiny: a matrix product
    per agent cost more in numpy's dispatch than in arithmetic)."""

    def __init__(self, M: np.ndarray) -> None:
        self.rows = M.shape[0]
        nz = [np.flatnonzero(M[i]) for i in range(self.rows)]
        width = max((len(z) for z in nz), default=0)
        self._cols = np.zeros((width, self.rows), int)
        self._vals = np.zeros((width, self.rows))
        for i, z in enumerate(nz):
            self._cols[: len(z), i] = z
            self._vals[: len(z), i] = M[i, z]

    def __call__(self, X: np.ndarray) -> np.ndarray:
        if not len(self._cols):
            return np.zeros((X.shape[0], self.rows))
        acc = X[:, self._cols[0]] * self._vals[0]
        for cols, vals in zip(self._cols[1:], self._vals[1:], strict=True):
            acc += X[:, cols] * vals
        return acc


class FormationBank:
    """The laws of several agents (one :class:`FormationNode` each, the same K, period, form,
    limit and predictor) stepped as one array step: :meth:`setpoints_from_errors` for any
    subset of them gives what each node's :meth:`FormationNode.setpoint_from_error` gives
    (``tests/test_formation_bank.py``), at the cost of one step for all. The nodes keep
    working alone: their states are rows of the bank's arrays (a node's :meth:`reset` or its
    own step acts on its row)."""

    def __init__(self, laws: Sequence[FormationNode]) -> None:
        if not laws:
            raise ValueError("a bank of no laws")
        first = laws[0]
        for law in laws[1:]:
            same = (
                law.law == first.law
                and law.dt_s == first.dt_s
                and np.array_equal(law.controller._A, first.controller._A)
                and np.array_equal(law.controller._B, first.controller._B)
                and np.array_equal(law.controller._C, first.controller._C)
                and np.array_equal(law.controller._D, first.controller._D)
                and _same_limit(law.limit, first.limit)
            )
            if not same:
                raise ValueError("a bank's laws share K, the period, the form and the limit")
        self.laws = list(laws)
        self.law, self.dt_s, self.limit = first.law, first.dt_s, first.limit
        c = first.controller
        self._m = c._D.size
        self._D = c._D
        self._A, self._B, self._C = _Rows(c._A), _Rows(c._B), _Rows(c._C)
        n = len(laws)
        self.X = np.stack([law.controller._x for law in laws]) if c._x.size else np.zeros((n, 0))
        for i, law in enumerate(laws):
            law.controller._x = self.X[i]
        self._p = first._predictor
        if self._p is not None:
            p = self._p
            self._pA, self._pB, self._pC = _Rows(p.A), _Rows(p.B), _Rows(p.C)
            self._pX1 = _Rows(p.X1)
            self.P = np.stack([law._predictor._x for law in laws])
            self.started = np.array([law._predictor.started for law in laws])
            for i, law in enumerate(laws):
                law._predictor._x = self.P[i]
                law._predictor._on = self.started[i : i + 1]

    def reset(self, rows) -> None:
        """:meth:`FormationNode.reset` of the laws at ``rows``."""
        self.X[rows] = 0.0
        if self._p is not None:
            self.started[rows] = False

    def setpoints_from_errors(self, rows, Y, E, sigma) -> np.ndarray:
        """u of the laws at ``rows`` (indices into :attr:`laws`, each once) from their measured
        outputs ``Y`` (k, >= m), errors ``E`` (k, >= m) and ``sigma`` (k,); (k, m)."""
        rows = np.asarray(rows, int)
        E = np.asarray(E, float)[:, : self._m]
        X = self.X[rows]
        out = self._C(X) + self._D * E
        self.X[rows] = self._A(X) + self._B(E)
        v = np.asarray(sigma, float)[:, None] * out
        if self.law == "printed":
            return v
        if self.law == "setpoint":
            v = self.dt_s * v
        if self.limit is not None:
            v = np.clip(v, -self.limit, self.limit)
        y = np.asarray(Y, float)[:, : v.shape[1]]
        if self.law == "incremental":
            return y + v
        P, fresh = self.P[rows], ~self.started[rows]
        if fresh.any():
            P[fresh] = self._pX1(y[fresh])
            self.started[rows] = True
        u = self._pC(P) + v
        self.P[rows] = self._pA(P) + self._pB(u)
        return u


#: From this many rows on :func:`errors` sums over numpy arrays; below, per row in floats
#: (numpy's per-call cost is larger than a few rows' sums).
ERRORS_ARRAY_ROWS = 16


def errors(
    ys: Sequence[Sequence[float]],
    hs: Sequence[Sequence[float]],
    neighbours: Sequence[Mapping[int, tuple[float, Sequence[float], Sequence[float]]]],
    pinnings: Sequence[float],
    reference: Sequence[float],
) -> list[list[float]]:
    """:meth:`FormationNode.error` of every row ``k`` (``ys[k]``, ``hs[k]``,
    ``neighbours[k]``, ``pinnings[k]``; one ``reference``) in one step, as lists of floats.
    Each row's neighbour terms are added in its own order, each element in the same order of
    operations as the per-node sums, so the same result to the bit: from
    :data:`ERRORS_ARRAY_ROWS` rows on over arrays (the k-th neighbour of every row that has
    one, a slot at a time), below it per row in floats."""
    if len(ys) < ERRORS_ARRAY_ROWS:
        ref = [float(v) for v in reference]
        out = []
        for y_i, h_i, nb, g in zip(ys, hs, neighbours, pinnings, strict=True):
            yi = [float(v) for v in y_i]
            hi = [float(v) for v in h_i]
            di = [yc - hc for yc, hc in zip(yi, hi, strict=True)]  # y_i - h_i
            e = [g * ((rc + hc) - yc) for rc, hc, yc in zip(ref, hi, yi, strict=True)]
            for a, yj, hj in nb.values():
                e = [
                    ec + a * ((float(yc) - float(hc)) - dc)
                    for ec, yc, hc, dc in zip(e, yj, hj, di, strict=True)
                ]
            out.append(e)
        return out
    Y = np.array(ys, float)
    H = np.array(hs, float)
    D = Y - H  # y_i - h_i
    E = np.array(pinnings, float)[:, None] * ((np.asarray(reference, float) + H) - Y)
    slots = [list(nb.values()) for nb in neighbours]
    n = len(slots)
    for k in range(max(map(len, slots), default=0)):
        rows = [i for i in range(n) if len(slots[i]) > k]
        terms = [slots[i][k] for i in rows]
        A = np.array([t[0] for t in terms], float)[:, None]
        YJ = np.array([t[1] for t in terms], float)
        HJ = np.array([t[2] for t in terms], float)
        if len(rows) == n:
            E = E + A * ((YJ - HJ) - D)
        else:
            E[rows] = E[rows] + A * ((YJ - HJ) - D[rows])
    return E.tolist()


def _same_limit(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
