"""LTI helpers that identification and the ground station both use: exact zero-order-hold
discretization, diagonal transfer-function matrices and the polynomial form of ``g(jw)``.

Pure functions on numpy arrays and python-control systems (SISO, or square diagonal MIMO as
the formation law and the identified models are: one SISO system per channel). Where scipy or
python-control do the job, these are thin, shape-checked calls to them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class PropertyError(ValueError):
    """A system the checks cannot judge (unstable where stability is required, not square,
    not diagonal, improper)."""


def discretize(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization ``(A_d, B_d)`` of ``x' = A x + B u``.

    ``A`` (n, n), ``B`` (n, m), ``dt_s`` the sample time [s]; ``A_d`` (n, n), ``B_d`` (n, m):
    the matrix exponential of ``[[A, B], [0, 0]] dt`` (scipy's ``cont2discrete``, ``"zoh"``).
    """
    from scipy.signal import cont2discrete

    n, m = A.shape[0], B.shape[1]
    Ad, Bd, *_ = cont2discrete((A, B, np.zeros((0, n)), np.zeros((0, m))), dt_s, "zoh")
    return Ad, Bd


def diagonal_tf(gs: Sequence):
    """The square diagonal transfer-function matrix of SISO systems ``gs`` (zero elsewhere)."""
    import control

    n = len(gs)
    return control.combine_tf([[gs[i] if i == j else 0 for j in range(n)] for i in range(n)])


def elements(sys) -> list:
    """The diagonal elements of a square, diagonal MIMO system (a SISO system: itself)."""
    import control

    if isinstance(sys, control.StateSpace):
        sys = control.ss2tf(sys)
    if not isinstance(sys, control.TransferFunction):
        raise PropertyError(f"expected a python-control system, got {type(sys).__name__}")
    if sys.ninputs != sys.noutputs:
        raise PropertyError(f"system is not square ({sys.noutputs} outputs, {sys.ninputs} inputs)")
    m = sys.ninputs
    out = []
    for i in range(m):
        for j in range(m):
            if i != j and np.any(np.abs(np.asarray(sys.num[i][j], dtype=float)) > 0):
                raise PropertyError(f"system is not diagonal (element {i},{j} is not zero)")
        out.append(control.tf(sys.num[i][i], sys.den[i][i]))
    return out


def siso_polys(g) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator (highest power first) of a proper SISO system."""
    import control

    if isinstance(g, control.StateSpace):
        g = control.ss2tf(g)
    if not isinstance(g, control.TransferFunction):
        raise PropertyError(f"expected a python-control system, got {type(g).__name__}")
    if g.ninputs != 1 or g.noutputs != 1:
        raise PropertyError("expected a SISO system here")
    num = np.trim_zeros(np.atleast_1d(np.asarray(g.num[0][0], dtype=float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(g.den[0][0], dtype=float)), "f")
    if den.size == 0:
        raise PropertyError("denominator is zero")
    if num.size == 0:
        num = np.zeros(1)
    if num.size > den.size:
        raise PropertyError(
            f"improper transfer function (numerator degree {num.size - 1} > "
            f"denominator degree {den.size - 1})"
        )
    return num, den


def poly_jw_products(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients (in x = w^2, highest first) of Q and R with
    ``Im[n(jw) d(-jw)] = w Q(w^2)`` and ``Re[n(jw) d(-jw)] = R(w^2)``."""
    # p(s) = n(s) d(-s); on s = jw its even part is real, its odd part imaginary
    d_minus = den * np.array([(-1) ** (len(den) - 1 - k) for k in range(len(den))])
    p = np.polymul(num, d_minus)[::-1]  # ascending powers of s
    re = []  # coefficients of w^(2k): s^(2k) = (jw)^(2k) = (-1)^k w^(2k)
    im = []  # coefficients of w^(2k+1): s^(2k+1) = j (-1)^k w^(2k+1)
    for k, c in enumerate(p):
        if k % 2 == 0:
            re.append(c * (-1) ** (k // 2))
        else:
            im.append(c * (-1) ** (k // 2))
    R = np.array(re[::-1]) if re else np.zeros(1)
    Q = np.array(im[::-1]) if im else np.zeros(1)
    return Q, R
