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
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from identification.laguerre import discretize


def regressor(A: np.ndarray, C: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """``Phi`` of shape (N, n) for a SISO channel: row i is ``C X(t_i)``, ``X' = A X + I u``."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    C = np.asarray(C, dtype=float).reshape(1, -1)
    u = np.asarray(u, dtype=float).reshape(-1)
    n = A.shape[0]
    Ad, Bd = discretize(A, np.eye(n), dt_s)  # X_{i+1} = Ad X_i + Bd u_i (Bd is n x n)
    X = np.zeros((n, n))
    Phi = np.empty((u.size, n))
    for i, ui in enumerate(u):
        Phi[i] = (C @ X)[0]
        X = Ad @ X + Bd * ui
    return Phi


def fit_b_least_squares(A, C, u, y, dt_s: float) -> np.ndarray:
    """Unconstrained B (n, 1) minimizing ``||y - Phi B||``."""
    Phi = regressor(A, C, u, dt_s)
    b, *_ = np.linalg.lstsq(Phi, np.asarray(y, dtype=float).reshape(-1), rcond=None)
    return b.reshape(-1, 1)


@dataclass(frozen=True)
class NiFit:
    """``B`` (n, 1), certificate ``P`` (n, n), eigenvalues of ``A P + P A^T`` and the status."""

    B: np.ndarray
    P: np.ndarray
    lyapunov_eigs: np.ndarray
    status: str
    residual_norm: float


class InfeasibleNiError(ValueError):
    """The NI constraints cannot hold for this A (an unstable subspace estimate)."""


def fit_b_ni(A, C, u, y, dt_s: float, eps: float = 1e-9) -> NiFit:
    """NI-constrained B (module docstring), solved with cvxpy + Clarabel."""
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
    Phi = regressor(A, C, u, dt_s)
    Q, R = np.linalg.qr(Phi, mode="reduced")
    qy = Q.T @ y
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
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prob.solve(solver=cp.CLARABEL)
    if P.value is None:
        raise InfeasibleNiError(f"NI-constrained fit failed: {prob.status}")
    Pv = (P.value + P.value.T) / 2
    B = -(An @ Pv @ C.T) * sa
    lyap = np.linalg.eigvalsh(A @ Pv + Pv @ A.T)
    res = float(np.linalg.norm(y - Phi @ B[:, 0]))
    return NiFit(B, Pv, lyap, prob.status, res)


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
    ``s^(n-1-i) / den(s)``, by exact discretization and a recursive filter (fast)."""
    from scipy.signal import cont2discrete, lfilter

    den = np.asarray(den, dtype=float) / den[0]
    n = den.size - 1
    out = np.empty((np.asarray(u).size, n))
    for i in range(n):
        num = np.zeros(n)
        num[i] = 1.0  # s^(n-1-i)
        numd, dend, _ = cont2discrete((num, den), dt_s, method="zoh")
        out[:, i] = lfilter(np.ravel(numd), dend, u)
    return out


def refine_output_error(den0: np.ndarray, u: np.ndarray, y: np.ndarray, dt_s: float) -> np.ndarray:
    """Denominator minimizing the free-run output error ``||y - Phi(den) B_LS(den)||`` (B by
    linear least squares inside: variable projection), started from ``den0``. Returns den0 if
    the refinement would leave the stable region."""
    from scipy.optimize import least_squares

    den0 = np.asarray(den0, dtype=float) / den0[0]
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)

    ones = np.ones((y.size, 1))  # an output offset left by the trim estimate

    def resid(theta):
        den = np.concatenate([[1.0], theta])
        if np.any(np.roots(den).real >= 0):  # outside the stable region: a wall, not a NaN
            return np.full(y.size, 10.0 * (np.abs(y).max() + 1.0))
        Phi = np.hstack([fast_regressor(den, u, dt_s), ones])
        if not np.all(np.isfinite(Phi)):
            return np.full(y.size, 10.0 * (np.abs(y).max() + 1.0))
        b, *_ = np.linalg.lstsq(Phi, y, rcond=None)
        return y - Phi @ b

    sol = least_squares(resid, den0[1:], method="lm", max_nfev=60)
    den = np.concatenate([[1.0], sol.x])
    if np.any(np.roots(den).real >= 0):
        return den0
    return den
