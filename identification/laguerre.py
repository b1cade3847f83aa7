"""Laguerre filter bank (paper Section 4.1, Step 1), exactly discretized.

``L_0(s) = sqrt(2p) / (s + p)``, ``L_k(s) = L_0(s) W(s)^k`` with the all-pass
``W(s) = (s - p) / (s + p)``. The bank is one LTI system with input u and outputs
``u_0 .. u_K``: a cascade of first-order sections, section k driven by the output of section
k - 1, ``W = 1 - 2p / (s + p)``. Sampled signals are taken as held between samples (zero-order
hold) and the bank is discretized exactly (matrix exponential), so the filtered sequences carry
no discretization error for piecewise-constant inputs such as square waves and PRBS.

Shapes: a signal is (N,); the bank output is (N, K + 1).
"""

from __future__ import annotations

import math

import numpy as np

from tiltswarm.lti import discretize


def laguerre_ss(pole: float, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous state space ``(A, B, C)`` of the bank ``L_0 .. L_order`` for pole ``p > 0``.

    State ``l_k`` of section k: ``l_0' = -p l_0 + sqrt(2p) u``, ``l_k' = -p l_k + u_{k-1}``;
    outputs ``u_0 = l_0``, ``u_k = u_{k-1} - 2p l_k``.
    """
    if not (math.isfinite(pole) and pole > 0):
        raise ValueError(f"Laguerre pole must be positive, got {pole}")
    if order < 0:
        raise ValueError(f"Laguerre order must be >= 0, got {order}")
    n = order + 1
    C = np.zeros((n, n))
    C[0, 0] = 1.0
    for k in range(1, n):
        C[k] = C[k - 1]
        C[k, k] -= 2.0 * pole
    A = -pole * np.eye(n)
    for k in range(1, n):
        A[k] += C[k - 1]
    B = np.zeros((n, 1))
    B[0, 0] = math.sqrt(2.0 * pole)
    return A, B, C


def filter_bank(u: np.ndarray, dt_s: float, pole: float, order: int) -> np.ndarray:
    """Laguerre-filtered sequences ``u_k(t_i)``, shape (N, order + 1), from rest.

    ``u`` is sampled every ``dt_s`` and held between samples.
    """
    u = np.asarray(u, dtype=float).reshape(-1)
    if not np.all(np.isfinite(u)):
        raise ValueError("signal has NaN or infinite samples")
    A, B, C = laguerre_ss(pole, order)
    Ad, Bd = discretize(A, B, dt_s)
    return bank_states(Ad, Bd[:, 0], u) @ C.T


def bank_states(Ad: np.ndarray, bd: np.ndarray, u: np.ndarray) -> np.ndarray:
    """States (N, n) of ``x_{i+1} = Ad x_i + bd u_i`` from rest for a lower-triangular Ad
    (the bank's: section k is driven by the sections before it): state k is a first-order
    recursive filter of ``bd_k u + sum_{j<k} Ad[k, j] x_j``, one ``lfilter`` each."""
    from scipy.signal import lfilter

    n = Ad.shape[0]
    x = np.empty((u.size, n))
    for k in range(n):
        drive = bd[k] * u + x[:, :k] @ Ad[k, :k]
        x[:, k] = lfilter([0.0, 1.0], [1.0, -Ad[k, k]], drive)
    return x
