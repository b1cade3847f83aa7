"""Linear simulation of a networked formation loop, exact under piecewise-constant inputs.

Each agent i runs the plant ``M(s)`` (diagonal, m channels) and the law (37)

    u_i = sigma_i K(s) [ sum_j a_ij ((y_j - h_j) - (y_i - h_i)) + g_i (r + h_i - y_i) ]
        = sigma_i K(s) [ -(L_G (y - h))_i + g_i r ],      L_G = L + diag(g).

Channels are decoupled, so each channel is one LTI system over all agents (vectorized with
Kronecker products). A run is a list of :class:`Segment` s (topology, gains, reference and
formation constant within a segment); within a segment the state is advanced by the exact
zero-order-hold discretization of the closed loop (:func:`tiltswarm.lti.discretize`), so the
result has no integration error at the sample times whatever the stiffness (the paper's gains
of 1e7 make it stiff).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltswarm.lti import discretize, elements


@dataclass(frozen=True)
class Segment:
    """Constant conditions from ``t_start_s`` until the next segment.

    ``L_G``: (N, N) pinned Laplacian; ``pinning``: (N,) g_i; ``sigma``: (N,) gains;
    ``reference``: (m,) leader reference r; ``offsets``: (N, m) formation h_i.
    """

    t_start_s: float
    L_G: np.ndarray
    pinning: np.ndarray
    sigma: np.ndarray
    reference: np.ndarray
    offsets: np.ndarray


@dataclass(frozen=True)
class NetworkResponse:
    """``t_s`` (T,); ``y`` (T, N, m) outputs; ``target`` (T, N, m) ``r + h_i`` in force;
    ``error`` = y - target."""

    t_s: np.ndarray
    y: np.ndarray
    target: np.ndarray

    @property
    def error(self) -> np.ndarray:
        return self.y - self.target


def _ss(g):
    import warnings

    import control

    with warnings.catch_warnings():  # tiny leading coefficients (1e-17) are harmless here
        warnings.simplefilter("ignore")
        s = control.tf2ss(g)
    return (
        np.asarray(s.A, float),
        np.asarray(s.B, float).reshape(-1, 1),
        np.asarray(s.C, float).reshape(1, -1),
        float(np.asarray(s.D).reshape(-1)[0]),
    )


def _channel_matrices(k, m, seg: Segment, channel: int):
    """Closed-loop (A, B, C) of one channel over all agents, input w = [h_j (N); r_j]."""
    Am, Bm, Cm, Dm = _ss(m)
    Ak, Bk, Ck, Dk = _ss(k)
    if Dm != 0.0:
        raise ValueError(f"m_{channel + 1} must be strictly proper (no algebraic loop)")
    N = seg.L_G.shape[0]
    nk = Ak.shape[0]
    eye = np.eye(N)
    S = np.diag(seg.sigma)
    LG = seg.L_G
    # e = -(L_G (x) Cm) Xm + L_G h + g r ;  u = S (I (x) Ck) Xk + S Dk e
    E_x = -np.kron(LG, Cm)  # (N, N nm)
    E_w = np.hstack([LG, seg.pinning.reshape(-1, 1)])  # (N, N + 1)
    U_xm = Dk * S @ E_x
    U_xk = S @ np.kron(eye, Ck)
    U_w = Dk * S @ E_w
    A = np.block(
        [
            [np.kron(eye, Am) + np.kron(eye, Bm) @ U_xm, np.kron(eye, Bm) @ U_xk],
            [np.kron(eye, Bk) @ E_x, np.kron(eye, Ak)],
        ]
    )
    B = np.vstack([np.kron(eye, Bm) @ U_w, np.kron(eye, Bk) @ E_w])
    C = np.hstack([np.kron(eye, Cm), np.zeros((N, N * nk))])
    return A, B, C


def simulate(K, M, segments: list[Segment], t_end_s: float, dt_s: float = 0.01) -> NetworkResponse:
    """Simulate from rest (all states zero) through the segments; samples every ``dt_s``."""
    ks, ms = elements(K), elements(M)
    m = len(ms)
    if len(ks) != m:
        raise ValueError(f"K has {len(ks)} channels, M has {m}")
    segs = sorted(segments, key=lambda s: s.t_start_s)
    if not segs or segs[0].t_start_s > 0:
        raise ValueError("the first segment must start at t = 0")
    N = segs[0].L_G.shape[0]
    n_steps = round(t_end_s / dt_s)
    t = np.arange(n_steps + 1) * dt_s
    y = np.zeros((n_steps + 1, N, m))
    target = np.zeros((n_steps + 1, N, m))
    bounds = [round(s.t_start_s / dt_s) for s in segs] + [n_steps]
    for j in range(m):
        x = None
        for si, seg in enumerate(segs):
            A, B, C = _channel_matrices(ks[j], ms[j], seg, j)
            if x is None:
                x = np.zeros(A.shape[0])
            w = np.concatenate([seg.offsets[:, j], [seg.reference[j]]])
            Ad, bd = discretize(A, (B @ w)[:, None], dt_s)  # w held over the segment
            bd = bd[:, 0]
            k0, k1 = bounds[si], bounds[si + 1]
            tgt = seg.reference[j] + seg.offsets[:, j]
            for k in range(k0, k1 + (1 if si == len(segs) - 1 else 0)):
                y[k, :, j] = C @ x
                target[k, :, j] = tgt
                if k < k1:
                    x = Ad @ x + bd
    return NetworkResponse(t, y, target)


def settling(
    resp: NetworkResponse, t0_s: float, t1_s: float, agents=None, band: float = 0.02
) -> dict[str, np.ndarray]:
    """Per channel, over the window [t0, t1): 2 % settling time after t0 (every agent stays
    within ``band`` of its own step from then on), final and peak |error| over the agents."""
    sel = (resp.t_s >= t0_s) & (resp.t_s < t1_s)
    t = resp.t_s[sel] - t0_s
    e = resp.error[sel]
    if agents is not None:
        e = e[:, agents, :]
    step = np.abs(e[0])  # (N, m) error at the window start
    tol = np.maximum(band * step, 1e-6)
    inside = np.abs(e) <= tol[None]
    m = e.shape[2]
    settle = np.full(m, np.nan)
    for j in range(m):
        ok = inside[:, :, j].all(axis=1)
        # last sample where some agent was outside, settling is the sample after it
        out = np.nonzero(~ok)[0]
        settle[j] = 0.0 if out.size == 0 else (t[out[-1] + 1] if out[-1] + 1 < t.size else np.inf)
    return {
        "settle_s": settle,
        "final_err": np.abs(e[-1]).max(axis=0),
        "peak_err": np.abs(e).max(axis=(0, 1)),
    }
