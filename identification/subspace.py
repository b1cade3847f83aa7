"""Continuous-time subspace identification from Laguerre-filtered data (paper Section 4.1).

The Laguerre-domain model. With ``u_k = L_k u`` and ``u_{k+1} = W u_k``,
``W = (s - p) / (s + p)``, a continuous system ``y = C (sI - A)^-1 B u`` gives, for every
sample time, sequences in the Laguerre index k. Substituting ``s = p (1 + W) / (1 - W)``:

    G = C (1 - W) (I - W At)^-1 (pI - A)^-1 B,     At = (A - pI)^-1 (A + pI),

so ``y_k = Dt u_k + sum_{i>=1} Ct At^(i-1) Bt u_{k+i}`` with ``Bt = (pI - A)^-1 B``,
``Ct = C (At - I)``, ``Dt = C (pI - A)^-1 B``. The output at index k depends on *higher*
indices: the model is causal and stable (``|eig At| < 1`` for stable A) in the *reversed*
index ``kappa = K - k``, with an unknown initial state that carries the inputs beyond K.
Running the recursion in the forward index instead inverts the dynamics - the classic
mistake; ``tests/test_identification_core.py`` would catch it (recovered poles).

The subspace step (PO-MOESP form). Rows: the reversed filtered outputs ``Y`` and inputs ``U``
(indices 0..K) over all N samples as columns; instruments ``Z``: the inputs filtered further,
``u_{K+1} .. u_{K+f}``, which carry the initial state and are free of output noise. Then
``Y P_U^perp Z^T`` has the column space of the extended observability matrix
``[Ct; Ct At; ...]``; its singular values give the order, shift invariance gives At, and

    A = p (At + I)(At - I)^-1,     C = Ct (At - I)^-1

map back to continuous time (``docs/identification.md``). B then comes from the time-domain
least squares of :mod:`identification.ni_fit`, NI-constrained or not; D = 0.

Sources of the method: Haverkamp, Chou, Verhaegen and Johansson, "Continuous-time subspace
model identification method using Laguerre filtering" (IFAC SYSID 1997); Ohta and Kawai,
"Continuous-time subspace system identification using generalized orthonormal basis
functions" (Int. J. Control, 2004); Verhaegen, "Identification of the deterministic part of
MIMO state space models given in innovations form from input-output data" (Automatica, 1994)
for PO-MOESP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from identification.laguerre import filter_bank


class IdentificationError(ValueError):
    """Data that cannot give a model: too short, not exciting, NaN, and so on."""


@dataclass(frozen=True)
class SubspaceResult:
    """Continuous ``A`` (n, n), ``C`` (1, n), the singular values and the Laguerre-domain At."""

    A: np.ndarray
    C: np.ndarray
    singular_values: np.ndarray
    order: int
    A_laguerre: np.ndarray


def choose_order(sv: np.ndarray, max_order: int) -> int:
    """Model order from the singular values: the largest relative gap among the first
    ``max_order`` (a floor of 1e-8 of the largest counts as zero)."""
    sv = np.asarray(sv, dtype=float)
    m = min(max_order, sv.size - 1)
    if m < 1:
        return 1
    s = np.maximum(sv[: m + 1], sv[0] * 1e-8)
    ratios = s[:-1] / s[1:]
    return int(np.argmax(ratios) + 1)


def _bank_free_responses(n_samples: int, dt_s: float, pole: float, order: int) -> np.ndarray:
    """(order + 1, N): the bank's state response to an impulse, sampled exactly; its rows span
    ``e^(-p t) t^m``, m = 0..order (the bank's A is -p I plus a nilpotent part)."""
    from identification.laguerre import bank_states, laguerre_ss
    from tiltswarm.lti import discretize

    A, B, _ = laguerre_ss(pole, order)
    Ad, _ = discretize(A, B, dt_s)
    drive = np.zeros(n_samples + 1)
    drive[0] = 1.0  # x_1 = bd: shift so that x_0 = B
    x = bank_states(Ad, Ad @ B[:, 0], drive)  # x_i = Ad^i B for i >= 1 ...
    return np.vstack([B[:, 0], x[1:n_samples]]).T if n_samples else np.zeros((A.shape[0], 0))


def laguerre_subspace(
    u: np.ndarray,
    y: np.ndarray,
    dt_s: float,
    pole: float,
    order: int | None = None,
    rows: int = 12,
    instruments: int = 12,
    max_order: int = 6,
    form: str = "po-moesp",
    initial_state: bool = False,
    columns=None,
) -> SubspaceResult:
    """A and C of a SISO channel from sampled ``u`` and ``y`` (operating point removed).

    ``form``: ``"po-moesp"`` (default) takes the higher-index filtered inputs as instruments;
    ``"eiv"``, the errors-in-variables form of the paper's Step 2, adds the higher-index
    filtered outputs - valid instruments for white output noise because the Laguerre filters
    are orthonormal, so white noise filtered by L_j and by L_k (j != k) is uncorrelated.

    ``initial_state``: the record need not start at rest. The free response ``C e^(At) x0``
    is the response to ``q = sum_j c_j delta^(j)`` (for a minimal SISO system every x0 is
    ``sum_j c_j A^j B``), whose filtered rows ``L_k q`` lie in the span of
    ``e^(-pt) t^m``, m <= k: the Laguerre functions, i.e. the free responses of the bank
    itself. Those K + 1 rows join the projected-out inputs, so the initial state leaves the
    observability estimate alone (its part beyond the window is in the column space of the
    observability matrix anyway). ``columns``: a boolean mask of the samples whose filtered
    values form the data matrices (the filters run over all of them), to hold some out.

    Two steps: :func:`observability_svd` (the data matrices and their SVD, which does not
    depend on the order: a caller that tries several orders on the same data computes it
    once) and :func:`subspace_from_svd` (the order, At, then A and C).
    """
    svd = observability_svd(u, y, dt_s, pole, rows, instruments, form, initial_state, columns)
    return subspace_from_svd(svd, pole, order, rows, max_order)


@dataclass(frozen=True)
class ObservabilitySvd:
    """``Ul`` (rows, rows) and ``sv`` (rows,): the SVD of ``Y P_U^perp Z^T / N``, whose column
    space is the extended observability matrix's."""

    Ul: np.ndarray
    sv: np.ndarray


def observability_svd(
    u: np.ndarray,
    y: np.ndarray,
    dt_s: float,
    pole: float,
    rows: int = 12,
    instruments: int = 12,
    form: str = "po-moesp",
    initial_state: bool = False,
    columns=None,
) -> ObservabilitySvd:
    """The first step of :func:`laguerre_subspace` (same arguments): the checks, the filtered
    data matrices, the projection and the SVD. Kept in one piece: the algorithm's equations one
    after another, on the same matrices."""
    if form not in ("po-moesp", "eiv"):
        raise IdentificationError(f"subspace form {form!r}: po-moesp or eiv")
    u = np.asarray(u, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if u.shape != y.shape:
        raise IdentificationError(f"u has {u.size} samples but y has {y.size}")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise IdentificationError("NaN or infinite samples")
    if u.size < 10 * (rows + instruments):
        raise IdentificationError(
            f"record too short: {u.size} samples, need at least {10 * (rows + instruments)}"
        )
    if np.std(u) < 1e-12 * max(1.0, np.abs(u).max()) or np.ptp(u) == 0:
        raise IdentificationError("the input does not excite the channel (it is constant)")
    K = rows - 1
    Fu = filter_bank(u, dt_s, pole, K + instruments)  # (N, K + f + 1)
    Fy = filter_bank(y, dt_s, pole, K + (instruments if form == "eiv" else 0))
    U = Fu[:, K::-1].T  # reversed index: row kappa = u_{K - kappa}
    Y = Fy[:, K::-1].T
    Z = Fu[:, K + 1 :].T
    if form == "eiv":
        Z = np.vstack([Z, Fy[:, K + 1 :].T])
    # an output offset left by the trim estimate is the response to a unit step at t = 0:
    # its filtered rows join the inputs that are projected out
    S = filter_bank(np.ones_like(u), dt_s, pole, K)[:, ::-1].T
    U = np.vstack([U, S])
    if initial_state:
        U = np.vstack([U, _bank_free_responses(u.size, dt_s, pole, K)])
    if columns is not None:
        cols = np.asarray(columns, dtype=bool).reshape(-1)
        if cols.size != u.size:
            raise IdentificationError(f"columns mask has {cols.size} entries for {u.size}")
        if np.count_nonzero(cols) < 10 * (rows + instruments):
            raise IdentificationError(
                f"record too short: {np.count_nonzero(cols)} samples to fit, need at least "
                f"{10 * (rows + instruments)}"
            )
        U, Y, Z = U[:, cols], Y[:, cols], Z[:, cols]
    # project out the inputs of the window (by an orthonormal basis of U's row space: the
    # transient rows make U U^T ill-conditioned)
    from scipy.linalg import qr

    Qu, Ru, _ = qr(U.T, mode="economic", pivoting=True)
    d = np.abs(np.diag(Ru))
    Qu = Qu[:, d > d[0] * 1e-10]
    Yp = Y - (Y @ Qu) @ Qu.T
    Zp = Z - (Z @ Qu) @ Qu.T
    cross = Yp @ Zp.T / Y.shape[1]
    Ul, sv, _ = np.linalg.svd(cross)
    return ObservabilitySvd(Ul, sv)


def subspace_from_svd(
    svd: ObservabilitySvd, pole: float, order: int | None, rows: int = 12, max_order: int = 6
) -> SubspaceResult:
    """The second step of :func:`laguerre_subspace`: the order (given, or by
    :func:`choose_order`), At by shift invariance, then A and C in continuous time."""
    Ul, sv = svd.Ul, svd.sv
    n = order if order is not None else choose_order(sv, max_order)
    if not 1 <= n < rows:
        raise IdentificationError(f"model order {n} must be between 1 and {rows - 1}")
    Gam = Ul[:, :n] * sv[:n]
    At, *_ = np.linalg.lstsq(Gam[:-1], Gam[1:], rcond=None)
    Ct = Gam[:1]
    eye = np.eye(n)
    Ainv = np.linalg.inv(At - eye)
    A = pole * (At + eye) @ Ainv
    C = Ct @ Ainv
    return SubspaceResult(A, C, sv, n, At)
