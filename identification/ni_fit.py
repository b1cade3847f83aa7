"""The input matrix B given (A, C): least squares, and NI-constrained (paper eq. 25-27).

With D = 0 the output is linear in B: ``y(t) = C int_0^t e^{A(t - tau)} u(tau) dtau B = Phi(t) B``
(eq. 24-25). :func:`regressor` computes Phi by exact zero-order-hold simulation of
``X' = A X + I u`` (each column of X is the state response for one unit vector as B), not by
a first-order approximation of the integral.

The NI constraint of Lemma 1, ``B = -A P C^T`` with ``A P + P A^T <= 0`` and ``P = P^T > 0``
(as ``P >= eps I``), turns the fit into an SDP in P (eq. 26-27). Eq. (27) as printed,
``min || Phi^T y + Phi^T Phi A P C^T ||``, squares the conditioning of Phi and has the size of
the record in it; here Phi is first compressed by a thin QR factorization, ``Phi = Q R``, and
the SDP solves

    min || Q^T y + R A P C^T ||^2   s.t.  A P + P A^T <= 0,  P >= eps I.

Since ``||y - Phi b||^2 = ||Q^T y - R b||^2 + ||(I - Q Q^T) y||^2`` this has the least-squares
minimizer, and ``Phi^T y + Phi^T Phi b = R^T (Q^T y - R b)`` with R invertible, so both vanish
at the same b: when no constraint is active, eq. (27) and this problem have the same
minimizer (``docs/identification.md``), and the SDP has n unknowns in n x n matrices whatever
the record length.

Initial state and output offset. A record need not start at rest: ``y = y_off + C e^(At) x0 +
Phi B``. The offset and the initial state enter linearly, unconstrained (nuisance columns
``Psi``: :func:`free_response` and a column of ones); they are projected out of Phi and y
before the SDP and recovered afterwards, ``theta = Psi^+ (y - Phi B)``, so the constrained
problem keeps its n unknowns. ``rows`` (a boolean mask) restricts every fit to some samples
while the simulation runs over all of them: the rest is held out for validation.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from tiltswarm.lti import discretize


def regressor(A: np.ndarray, C: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """``Phi`` of shape (N, n) for a SISO channel: row i is ``C X(t_i)``, ``X' = A X + I u``
    (column j: the exact ZOH response of ``(A, e_j, C)``, by a recursive filter)."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.asarray(C, dtype=float).reshape(1, -1)
    u = np.asarray(u, dtype=float).reshape(-1)
    n = A.shape[0]
    Ad, Bd = discretize(A, np.eye(n), dt_s)  # X_{i+1} = Ad X_i + Bd u_i (Bd is n x n)
    return _filter_columns(Ad, Bd, C, np.zeros(n), u)


def _filter_columns(Ad, Bd, C, D, u) -> np.ndarray:
    """(N, m): column j the output of the discrete system ``(Ad, Bd[:, j], C, D[j])`` for the
    input ``u`` from rest, by ``lfilter`` on its transfer function."""
    from scipy.signal import lfilter

    den, nums = _column_tfs(Ad, Bd, C, D)
    out = np.empty((u.size, Bd.shape[1]))
    for j, num in enumerate(nums):
        out[:, j] = lfilter(num, den, u)
    return out


def _column_tfs(Ad, Bd, C, D) -> tuple[np.ndarray, list[np.ndarray]]:
    """The shared denominator and the numerator of each column j of ``(Ad, Bd[:, j], C,
    D[j])``, as scipy's ``ss2tf`` computes them column by column (``poly(Ad)``, ``poly(Ad -
    Bd_j C) + (D_j - 1) poly(Ad)``: the same numbers) with the denominator's eigenvalues
    computed once and without its input checks: the output-error refinement calls this for
    every trial denominator."""
    den = np.poly(Ad)
    return den, [
        np.poly(Ad - Bd[:, j : j + 1] @ C) + (D[j] - 1.0) * den for j in range(Bd.shape[1])
    ]


def free_response(A: np.ndarray, C: np.ndarray, n_samples: int, dt_s: float) -> np.ndarray:
    """Free response basis of shape (N, n): row i is ``C e^(A t_i)``, so ``y_free = Psi x0``
    (column j: the impulse response of ``(Ad, Ad e_j, C, C e_j)``)."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.asarray(C, dtype=float).reshape(1, -1)
    Ad, _ = discretize(A, np.zeros((A.shape[0], 1)), dt_s)
    imp = np.zeros(n_samples)
    imp[0] = 1.0
    return _filter_columns(Ad, Ad, C, C[0], imp)


def nuisance_columns(
    A: np.ndarray, C: np.ndarray, n_samples: int, dt_s: float, initial_state: bool
) -> np.ndarray:
    """``Psi``: the free response (if ``initial_state``) and a column of ones (the offset)."""
    ones = np.ones((n_samples, 1))
    if not initial_state:
        return ones
    return np.hstack([free_response(A, C, n_samples, dt_s), ones])


def _rows(rows, n: int) -> np.ndarray:
    if rows is None:
        return np.ones(n, dtype=bool)
    rows = np.asarray(rows, dtype=bool).reshape(-1)
    if rows.size != n:
        raise ValueError(f"rows mask has {rows.size} entries for {n} samples")
    return rows


def _project_out(Psi: np.ndarray | None, *mats: np.ndarray) -> list[np.ndarray]:
    """``(I - Psi Psi^+) M`` for each M (Psi by an orthonormal basis of its columns)."""
    if Psi is None or Psi.shape[1] == 0:
        return list(mats)
    Qp, sv, _ = np.linalg.svd(Psi, full_matrices=False)
    Qp = Qp[:, sv > sv[0] * 1e-10]
    return [M - Qp @ (Qp.T @ M) for M in mats]


def fit_b_least_squares(
    A, C, u, y, dt_s: float, nuisance: np.ndarray | None = None, rows=None
) -> np.ndarray:
    """Unconstrained B (n, 1) minimizing ``||y - Phi B - Psi theta||`` over the ``rows``."""
    y = np.asarray(y, dtype=float).reshape(-1)
    r = _rows(rows, y.size)
    Phi = regressor(A, C, u, dt_s)
    Psi = None if nuisance is None else nuisance[r]
    Pr, yr = _project_out(Psi, Phi[r], y[r])
    b, *_ = np.linalg.lstsq(Pr, yr, rcond=None)
    return b.reshape(-1, 1)


def nuisance_fit(Phi, B, nuisance, y, rows=None) -> np.ndarray:
    """``theta`` minimizing ``||y - Phi B - Psi theta||`` over the ``rows`` (B given)."""
    y = np.asarray(y, dtype=float).reshape(-1)
    r = _rows(rows, y.size)
    if nuisance.shape[1] == 0:
        return np.zeros(0)
    th, *_ = np.linalg.lstsq(nuisance[r], (y - Phi @ np.asarray(B)[:, 0])[r], rcond=None)
    return th


@dataclass(frozen=True)
class NiFit:
    """``B`` (n, 1), certificate ``P`` (n, n), eigenvalues of ``A P + P A^T``, the status, the
    residual norm over the fitted rows and ``theta``, the nuisance coefficients (if any)."""

    B: np.ndarray
    P: np.ndarray
    lyapunov_eigs: np.ndarray
    status: str
    residual_norm: float
    theta: np.ndarray = field(default_factory=lambda: np.zeros(0))


class InfeasibleNiError(ValueError):
    """The NI constraints cannot hold for this A (an unstable subspace estimate)."""


def fit_b_ni(
    A, C, u, y, dt_s: float, eps: float = 1e-9, nuisance: np.ndarray | None = None, rows=None
) -> NiFit:
    """NI-constrained B (module docstring), solved with cvxpy + Clarabel; ``nuisance``
    (N, m) columns fitted unconstrained beside it (``NiFit.theta``), ``rows`` the samples
    fitted (all by default)."""
    import cvxpy as cp

    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.asarray(C, dtype=float).reshape(1, -1)
    y = np.asarray(y, dtype=float).reshape(-1)
    eig = np.linalg.eigvals(A)
    if np.any(eig.real >= 0):
        raise InfeasibleNiError(
            f"A has eigenvalues {np.round(eig[eig.real >= 0], 6).tolist()} in the closed right "
            "half-plane: no P > 0 gives A P + P A^T <= 0 (repair: reflect them, see "
            "identification.ni_fit.stabilize)"
        )
    r = _rows(rows, y.size)
    Phi_all = regressor(A, C, u, dt_s)
    Psi = None if nuisance is None else nuisance[r]
    Phi, yr = _project_out(Psi, Phi_all[r], y[r])
    Q, R = np.linalg.qr(Phi, mode="reduced")
    qy = Q.T @ yr
    n = A.shape[0]
    # scale to order one: the SDP solver works in relative accuracy
    sa = np.abs(A).max()
    An = A / sa
    sr = max(np.abs(R).max(), 1e-300)
    sy = max(np.abs(qy).max(), 1e-300)
    P = cp.Variable((n, n), symmetric=True)
    # b = -A P C^T = -(sa An) P C^T ;  residual / sy = qy/sy + (R/sr) (sa sr / sy) An P C^T
    k = sa * sr / sy
    resid = qy / sy + k * (R / sr) @ An @ P @ C.T[:, 0]
    cons = [An @ P + P @ An.T << 0, P >> eps * np.eye(n)]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(resid)), cons)
    failures = []
    for solver in (cp.CLARABEL, cp.SCS):  # SCS (first order) when Clarabel's steps fail
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                prob.solve(solver=solver)
            except cp.error.SolverError as exc:
                failures.append(f"{solver}: {exc}")
                continue
        if P.value is not None:
            break
        failures.append(f"{solver}: {prob.status}")
    if P.value is None:
        raise InfeasibleNiError(f"NI-constrained fit failed: {'; '.join(failures)}")
    Pv = (P.value + P.value.T) / 2
    B = -(An @ Pv @ C.T) * sa
    lyap = np.linalg.eigvalsh(A @ Pv + Pv @ A.T)
    res = float(np.linalg.norm(yr - Phi @ B[:, 0]))
    theta = np.zeros(0) if nuisance is None else nuisance_fit(Phi_all, B, nuisance, y, r)
    return NiFit(B, Pv, lyap, prob.status, res, theta)


def stabilize(A: np.ndarray) -> np.ndarray:
    """The documented repair for an unstable estimate: reflect eigenvalues with ``Re >= 0`` into
    the left half-plane (``lambda -> -|Re lambda| + j Im lambda``, a zero real part moved to
    ``-1e-6``), keeping the eigenvectors."""
    A = np.asarray(A, dtype=float)
    lam, V = np.linalg.eig(A)
    re = np.where(lam.real >= 0, -np.maximum(np.abs(lam.real), 1e-6), lam.real)
    lam2 = re + 1j * lam.imag
    return np.real(V @ np.diag(lam2) @ np.linalg.inv(V))


def observable_form(den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A, C)`` of the observable canonical form of ``1 / den`` (den monic, highest power
    first): ``C (sI - A)^-1 B = (B_0 s^(n-1) + ... + B_(n-1)) / den(s)``, so B holds the
    numerator coefficients."""
    den = np.asarray(den, dtype=float)
    den = den / den[0]
    n = den.size - 1
    A = np.zeros((n, n))
    A[:, 0] = -den[1:]
    A[: n - 1, 1:] = np.eye(n - 1)
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    return A, C


def fast_regressor(den: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """:func:`regressor` of :func:`observable_form` ``(den)``: column i is the ZOH response of
    ``s^(n-1-i) / den(s)``, by one exact discretization and a recursive filter per column
    (fast)."""
    A, C = observable_form(den)
    n = A.shape[0]
    Ad, Bd = discretize(A, np.eye(n), dt_s)
    return _filter_columns(Ad, Bd, C, np.zeros(n), np.asarray(u, dtype=float).reshape(-1))


def free_basis(den: np.ndarray, n_samples: int, dt_s: float, roots=None) -> np.ndarray:
    """A basis (N, n) of the sampled free responses of ``1 / den`` (any initial state): the
    impulse response h of the ZOH-discretized denominator, shifted, ``h[i + j]``, j = 1..n
    (each solves the homogeneous recursion for every i >= 0), columns scaled to unit norm.
    ``roots``: ``np.roots(den)`` if the caller has them."""
    from scipy.signal import lfilter

    if roots is None:
        roots = np.roots(np.asarray(den, dtype=float))
    z = np.exp(roots * dt_s)
    dend = np.real(np.poly(z))
    n = dend.size - 1
    imp = np.zeros(n_samples + n)
    imp[0] = 1.0
    h = lfilter([1.0], dend, imp)
    out = np.stack([h[j : j + n_samples] for j in range(1, n + 1)], axis=1)
    return out / np.maximum(np.linalg.norm(out, axis=0), 1e-300)


def ni_rows(den: np.ndarray, n_freq: int = 120, roots=None) -> np.ndarray:
    """Linear NI conditions on the numerator for a fixed denominator: ``G b <= 0`` (rows
    ``Im[s^(n-1-i) den(-s)] / w`` at ``s = jw``, normalized), so that ``Im g(jw) <= 0`` on a
    logarithmic grid around the poles. A grid, not a certificate: the refinement uses it to
    keep its poles where the NI-constrained B fits well; the final B is the exact SDP.
    ``roots``: ``np.roots(den)`` if the caller has them."""
    den = np.asarray(den, dtype=float)
    n = den.size - 1
    mag = np.abs(np.roots(den) if roots is None else roots)
    w = np.geomspace(max(mag.min(), 1e-6) / 100.0, max(mag.max(), 1e-6) * 100.0, n_freq)
    s = 1j * w
    dconj = np.polyval(den, -s)
    G = np.stack([np.imag(s ** (n - 1 - i) * dconj) / w for i in range(n)], axis=1)
    return G / np.maximum(np.linalg.norm(G, axis=1, keepdims=True), 1e-300)


def least_squares_inequality(R: np.ndarray, q: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``b`` minimizing ``||R b - q||`` subject to ``G b <= 0`` (R square, invertible): the
    least-distance form ``z = R b - q``, ``min ||z||`` s.t. ``-G R^-1 z >= G R^-1 q``, solved
    through its dual as a non-negative least squares problem (Lawson and Hanson, ch. 23)."""
    from scipy.optimize import nnls

    Ri = np.linalg.inv(R)
    E = -G @ Ri  # E z >= f
    f = G @ Ri @ q
    if np.all(f <= 0):  # z = 0 (the unconstrained minimizer) is feasible
        return Ri @ q
    m, n = E.shape
    M = np.vstack([E.T, f.reshape(1, -1)])
    e = np.zeros(n + 1)
    e[-1] = 1.0
    uu, _ = nnls(M, e, maxiter=50 * m)
    r = M @ uu - e
    if abs(r[-1]) < 1e-12:  # infeasible: cannot happen for G b <= 0 (b = 0 is feasible)
        return np.zeros(n)
    z = -r[:n] / r[-1]
    return Ri @ (z + q)


def refine_output_error(
    den0: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    dt_s: float,
    initial_state: bool = False,
    rows=None,
    ni: bool = False,
) -> np.ndarray:
    """Denominator minimizing the free-run output error ``||y - Phi(den) B(den) - Psi
    theta||`` over the ``rows`` (B, the output offset and, with ``initial_state``, the initial
    state by linear least squares inside: variable projection), started from ``den0``. With
    ``ni`` the inner B keeps the NI conditions of :func:`ni_rows`, so the poles are chosen
    for the constrained numerator, not for one the constraint will change.
    Returns den0 if the refinement would leave the stable region."""
    from scipy.optimize import least_squares

    den0 = np.asarray(den0, dtype=float) / den0[0]
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    r = _rows(rows, y.size)
    yr = y[r]
    ones = np.ones((y.size, 1))  # the output offset
    wall = np.full(yr.size, 10.0 * (np.abs(yr).max() + 1.0))

    def resid(theta):
        den = np.concatenate([[1.0], theta])
        roots = np.roots(den)  # once for the stability test, the free basis and the NI grid
        if np.any(roots.real >= 0):  # outside the stable region: a wall, not a NaN
            return wall
        Phi = fast_regressor(den, u, dt_s)[r]
        cols = [ones]
        if initial_state:
            cols.append(free_basis(den, y.size, dt_s, roots))
        Psi = np.hstack(cols)[r]
        if not (np.all(np.isfinite(Phi)) and np.all(np.isfinite(Psi))):
            return wall
        Pp, yp = _project_out(Psi, Phi, yr)
        if not ni:
            b, *_ = np.linalg.lstsq(Pp, yp, rcond=None)
            return yp - Pp @ b
        Q, R = np.linalg.qr(Pp, mode="reduced")
        if np.min(np.abs(np.diag(R))) < 1e-12 * np.max(np.abs(np.diag(R))):
            return wall
        b = least_squares_inequality(R, Q.T @ yp, ni_rows(den, roots=roots))
        return yp - Pp @ b

    sol = least_squares(resid, den0[1:], method="lm", max_nfev=60)
    den = np.concatenate([[1.0], sol.x])
    if np.any(np.roots(den).real >= 0):
        return den0
    return den
