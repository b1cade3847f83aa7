"""Characteristic loci of networked loops and the largest stabilizing gain sigma* (Section 2.4,
Lemma 2, Theorem 3, Proposition 1).

The loop is the negative-feedback interconnection of ``L_G (x) sigma K(s)`` and ``I (x) M(s)``
with ``L_G = L + G`` (Laplacian plus pinning gains), ``K`` and ``M`` square and diagonal with
``m`` channels.

Why the loci are products: ``L_G`` is symmetric (the graph is undirected), so
``L_G = V diag(lambda_i) V^T`` with V orthogonal, and
``(V^T (x) I) (L_G (x) K(jw) M(jw)) (V (x) I) = diag(lambda_i) (x) K(jw) M(jw)``. For diagonal K
and M that matrix is diagonal, so the N m characteristic loci are exactly
``rho_ij(jw) = lambda_i(L_G) k_j(jw) m_j(jw)``. :func:`loci` uses this; for non-diagonal K M
:func:`loci_general` computes the eigenvalues of the full matrix at each frequency.

sigma*: with K and M stable the closed loop is stable iff no locus encircles ``-1/sigma``
(Theorem 1 with no open-loop RHP poles). As sigma grows from 0 the critical point moves in from
``-inf`` along the negative real axis, so sigma* is set by the most negative real-axis
crossing over all loci: ``sigma* = 1 / (lambda_max |x_min|)`` with ``x_min`` the most negative
crossing of ``k_j m_j`` over all channels. Crossings are found exactly, from the positive real
roots of ``Im[k_j(jw) m_j(jw)] = 0``; :func:`closed_loop_stable` confirms with closed-loop poles.
A pole of ``k m`` at the origin (an integrator-like plant) is handled by indenting the contour
around it: for one integrator with positive gain the small arc sweeps the right half-plane
and adds no crossing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tiltswarm.lti import PropertyError, elements, poly_jw_products, siso_polys


class GraphError(ValueError):
    """A communication graph the formation law cannot use (directed, split, unpinned)."""


def pinned_laplacian(laplacian, pinning) -> np.ndarray:
    """``L_G = L + diag(g)`` after checking the graph (undirected, connected, pinned)."""
    L = np.asarray(laplacian, dtype=float)
    g = np.asarray(pinning, dtype=float).reshape(-1)
    if L.ndim != 2 or L.shape[0] != L.shape[1]:
        raise GraphError(f"Laplacian must be square, got shape {L.shape}")
    n = L.shape[0]
    if g.shape != (n,):
        raise GraphError(f"{g.size} pinning gains for {n} agents")
    if not np.allclose(L, L.T):
        raise GraphError("Laplacian is not symmetric: the graph must be undirected")
    if np.any(np.abs(L.sum(axis=1)) > 1e-9 * max(1.0, np.abs(L).max())):
        raise GraphError("Laplacian rows do not sum to zero")
    off = L - np.diag(np.diag(L))
    if np.any(off > 1e-12):
        raise GraphError("Laplacian has positive off-diagonal entries (negative edge weights)")
    if np.any(g < 0):
        raise GraphError("pinning gains must be non-negative")
    if not np.any(g > 0):
        raise GraphError("no agent is pinned to the leader (every g_i is 0)")
    if n > 1 and not connected(-off):
        raise GraphError("the graph is not connected")
    return L + np.diag(g)


def connected(adjacency) -> bool:
    """True if the undirected graph with this adjacency is connected (breadth-first)."""
    A = np.asarray(adjacency) > 0
    n = A.shape[0]
    seen = {0}
    frontier = [0]
    while frontier:
        i = frontier.pop()
        for j in np.nonzero(A[i])[0]:
            if j not in seen:
                seen.add(int(j))
                frontier.append(int(j))
    return len(seen) == n


def laplacian_from_adjacency(adjacency) -> np.ndarray:
    A = np.asarray(adjacency, dtype=float)
    return np.diag(A.sum(axis=1)) - A


def _check_stable(num: np.ndarray, den: np.ndarray, what: str, allow_origin: bool) -> None:
    poles = np.roots(den) if den.size > 1 else np.array([])
    at0 = np.abs(poles) < 1e-12
    bad = poles[(poles.real > 1e-12) | ((np.abs(poles.real) <= 1e-12) & ~(at0 & allow_origin))]
    if bad.size:
        raise PropertyError(f"{what} is not stable (poles {np.round(bad, 6).tolist()})")


def _channel_pairs(K, M, allow_origin: bool = False):
    ks, ms = elements(K), elements(M)
    if len(ks) != len(ms):
        raise PropertyError(f"K has {len(ks)} channels but M has {len(ms)}")
    out = []
    for j, (k, m) in enumerate(zip(ks, ms, strict=True)):
        nk, dk = siso_polys(k)
        nm, dm = siso_polys(m)
        _check_stable(nk, dk, f"k_{j + 1}", False)
        _check_stable(nm, dm, f"m_{j + 1}", allow_origin)
        out.append((np.polymul(nk, nm), np.polymul(dk, dm)))
    return out


def negative_crossings(num: np.ndarray, den: np.ndarray) -> list[tuple[float, float]]:
    """``(w, x)`` where ``g = num/den`` crosses the negative real axis at ``x < 0``, ``w >= 0``
    (including ``w = 0`` and ``w = inf`` when the locus ends there on the negative axis)."""
    Q, _ = poly_jw_products(num, den)
    out = []
    Qt = np.trim_zeros(Q, "f")
    ws: list[float] = [0.0]
    if Qt.size > 1:
        for r in np.roots(Qt):
            if abs(r.imag) <= 1e-7 * max(1.0, abs(r)) and r.real > 0:
                ws.append(math.sqrt(r.real))
    for w in ws:
        val = (
            np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
            if np.polyval(den, 1j * w) != 0
            else np.inf
        )
        if np.isfinite(val) and val.real < 0 and abs(val.imag) <= 1e-6 * abs(val):
            out.append((w, float(val.real)))
    # w -> inf: proper g tends to the ratio of leading coefficients (if same degree)
    if num.size == den.size and num[0] / den[0] < 0:
        out.append((math.inf, float(num[0] / den[0])))
    return out


@dataclass(frozen=True)
class SigmaStar:
    """``sigma_star`` (inf: no bound) with the channel and frequency that set it.

    ``x_min``: the most negative crossing of ``k_j m_j``; ``lambda_max``: of L_G (or of the
    scaled ``Sigma^1/2 L_G Sigma^1/2``).
    """

    sigma_star: float
    channel: int | None
    omega_rad_s: float | None
    x_min: float | None
    lambda_max: float
    lambda_min: float


def sigma_star(L_G, K, M, allow_integrator: bool = False) -> SigmaStar:
    """The largest sigma for which ``L_G (x) sigma K`` stabilizes ``I (x) M`` (module doc)."""
    lam = np.linalg.eigvalsh(np.asarray(L_G, dtype=float))
    if lam.min() <= 0:
        raise GraphError(
            f"L_G is not positive definite (smallest eigenvalue {lam.min():.3g}); "
            "is an agent pinned and the graph connected?"
        )
    worst = (None, None, 0.0)
    for j, (num, den) in enumerate(_channel_pairs(K, M, allow_integrator)):
        for w, x in negative_crossings(num, den):
            if x < worst[2]:
                worst = (j, w, x)
    j, w, x = worst
    lam_max = float(lam.max())
    if j is None:
        return SigmaStar(math.inf, None, None, None, lam_max, float(lam.min()))
    return SigmaStar(1.0 / (lam_max * abs(x)), j, w, x, lam_max, float(lam.min()))


def closed_loop_poles(L_G, K, M, sigma: float | np.ndarray = 1.0) -> np.ndarray:
    """All closed-loop poles of the networked loop for a common sigma or per-agent sigmas.

    Per-agent gains ``Sigma = diag(sigma_i)`` give the loop ``(Sigma L_G) (x) K M``, whose
    eigenvalues are those of ``Sigma^1/2 L_G Sigma^1/2`` (real, >= 0). Each eigenvalue mu and
    channel j contributes the roots of ``den_k den_m + mu num_k num_m``.
    """
    L_G = np.asarray(L_G, dtype=float)
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), (L_G.shape[0],))
    if np.any(sig < 0):
        raise ValueError("sigma must be non-negative")
    s_half = np.sqrt(sig)
    mus = np.linalg.eigvalsh(s_half[:, None] * L_G * s_half[None, :])
    poles = []
    for num, den in _channel_pairs(K, M, allow_origin=True):
        for mu in mus:
            poles.append(np.roots(np.polyadd(den, mu * num)))
    return np.concatenate(poles)


def closed_loop_stable(L_G, K, M, sigma=1.0) -> bool:
    return bool(np.all(closed_loop_poles(L_G, K, M, sigma).real < -1e-9))


def slowest_pole(L_G, K, M, sigma=1.0) -> float:
    """Real part of the slowest closed-loop pole (the one closest to the imaginary axis)."""
    return float(np.max(closed_loop_poles(L_G, K, M, sigma).real))


# ------------------------------------------------------------------------------- loci for plots
def loci(L_G, K, M, omega: np.ndarray) -> np.ndarray:
    """Characteristic loci, shape (N, m, len(omega)): ``lambda_i k_j(jw) m_j(jw)``."""
    lam = np.linalg.eigvalsh(np.asarray(L_G, dtype=float))
    km = np.array(
        [
            np.polyval(n, 1j * omega) / np.polyval(d, 1j * omega)
            for n, d in _channel_pairs(K, M, allow_origin=True)
        ]
    )
    return lam[:, None, None] * km[None, :, :]


def loci_general(L_G, KM_at, omega: np.ndarray) -> np.ndarray:
    """Eigenvalues of ``L_G (x) KM(jw)`` for a general (non-diagonal) ``KM_at(w) -> (m, m)``
    complex matrix, shape (len(omega), N m), each frequency sorted by real part."""
    L_G = np.asarray(L_G, dtype=float)
    out = []
    for w in omega:
        ev = np.linalg.eigvals(np.kron(L_G, KM_at(w)))
        out.append(ev[np.argsort(ev.real)])
    return np.array(out)


# ------------------------------------------------------------------------------- Section 6
def in_u_class(delta, n_grid: int = 4000) -> bool:
    """Membership of eq. (36): stable, ``delta(0) > 0`` and phase in ``[-pi, pi/2]`` for w >= 0."""
    num, den = siso_polys(delta)
    _check_stable(num, den, "delta", False)
    if not np.polyval(num, 0.0) / np.polyval(den, 0.0) > 0:
        return False
    poles = np.abs(np.roots(den)) if den.size > 1 else np.array([1.0])
    w = np.logspace(np.log10(poles.min() * 1e-4), np.log10(poles.max() * 1e4), n_grid)
    val = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
    # unwrap the phase continuously from delta(0) > 0 (angle 0)
    ph = np.unwrap(np.angle(val))
    return bool(np.all(ph >= -np.pi - 1e-9) and np.all(ph <= np.pi / 2 + 1e-9))


def with_uncertainty(M, delta):
    """``M_Delta = M (I + Delta)`` with the same SISO ``delta`` on every channel."""
    import control

    return control.tf(
        [
            [
                np.polymul(
                    *[siso_polys(m)[0], np.polyadd(siso_polys(delta)[0], siso_polys(delta)[1])]
                )
                if i == j
                else [0]
                for j, m in enumerate(elements(M))
            ]
            for i in range(len(elements(M)))
        ],
        [
            [
                np.polymul(siso_polys(m)[1], siso_polys(delta)[1]) if i == j else [1]
                for j, m in enumerate(elements(M))
            ]
            for i in range(len(elements(M)))
        ],
    )
