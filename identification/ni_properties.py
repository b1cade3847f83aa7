"""Negative-imaginary and positive-real properties of LTI systems (paper Sections 2.3, 5).

Pure functions on python-control systems, SISO or diagonal MIMO (checked element by element).

Frequency-domain test. For a SISO ``g = n / d`` the signs of ``Im g(jw)`` and ``Re g(jw)``
are those of the polynomials ``Im[n(jw) d(-jw)] = w Q(w^2)`` and ``Re[n(jw) d(-jw)] = R(w^2)``
(``|d(jw)|^2 > 0``). The test evaluates them on a dense logarithmic grid, adds every frequency
where one of them changes sign (the positive real roots of Q and R), and takes the limits at
0 and infinity from their lowest- and highest-order coefficients - so a sign change between
grid points or beyond the grid is not missed.

* NI (Definition 1, stable systems): ``Im g(jw) <= 0`` for all ``w > 0``.
* SNI (Definition 2): no pole in ``Re s >= 0`` and ``Im g(jw) < 0`` for all ``w > 0``.
* SPR (Definition 3, with the usual conditions at infinity): Hurwitz, ``Re g(jw) > 0`` for all
  finite ``w >= 0``, and at infinity ``Re g(j inf) > 0`` or ``w^2 Re g(jw) -> c > 0``.
* 'mixed' SNI+SPR in the frequency-interval sense (G1-G3 of Section 2.3): every ``w > 0`` lies
  in an SNI band (``Im < 0``) or an SPR band (``Re > 0``), i.e. the phase stays in
  ``(-pi, pi/2)``, with the bands reported; in the diagonal sense (Definition 4, G4): some
  elements SNI and the rest SPR.

State-space test (Lemma 1, the NI lemma): for a minimal realization with ``det A != 0`` and
``D = D^T``, NI without a pole at the origin iff some ``P = P^T > 0`` has
``A P + P A^T <= 0`` and ``B + A P C^T = 0``; solved as an LMI with cvxpy + Clarabel, which
returns the certificate P.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass, field

import numpy as np

from tiltswarm.lti import PropertyError, elements, poly_jw_products, siso_polys

TOL = 1e-9  # relative tolerance on signs


# ------------------------------------------------------------------------------- helpers
def _sign_changes(poly: np.ndarray) -> list[float]:
    """Positive frequencies w where the polynomial in x = w^2 has a real positive root."""
    poly = np.trim_zeros(poly, "f")
    if poly.size <= 1:
        return []
    roots = np.roots(poly)
    xs = [r.real for r in roots if abs(r.imag) <= 1e-9 * max(1.0, abs(r)) and r.real > 0]
    return sorted(np.sqrt(xs))


def _lowest(poly: np.ndarray) -> float:
    nz = np.nonzero(np.abs(poly) > 0)[0]
    return float(poly[nz[-1]]) if nz.size else 0.0


def _highest(poly: np.ndarray) -> float:
    nz = np.nonzero(np.abs(poly) > 0)[0]
    return float(poly[nz[0]]) if nz.size else 0.0


@dataclass(frozen=True)
class SisoProperties:
    """Classification of one SISO element.

    ``sni_bands`` / ``spr_bands``: frequency intervals [rad/s] where ``Im g < 0`` / ``Re g > 0``
    (``inf`` for unbounded). ``label``: "SNI", "NI", "SPR", "mixed SNI+SPR" or "none" (the
    strongest that holds, in that order; a system both SNI and SPR is labelled SNI and has
    ``is_spr`` set too).
    """

    stable: bool
    is_ni: bool
    is_sni: bool
    is_spr: bool
    is_mixed: bool
    sni_bands: list[tuple[float, float]] = field(default_factory=list)
    spr_bands: list[tuple[float, float]] = field(default_factory=list)
    max_im: float = 0.0

    @property
    def label(self) -> str:
        if self.is_sni:
            return "SNI"
        if self.is_ni:
            return "NI"
        if self.is_spr:
            return "SPR"
        if self.is_mixed:
            return "mixed SNI+SPR"
        return "none"


def _bands(changes: list[float], sign_at) -> list[tuple[float, float]]:
    edges = [0.0, *changes, np.inf]
    out = []
    for a, b in itertools.pairwise(edges):
        mid = (
            np.sqrt(a * b)
            if a > 0 and np.isfinite(b)
            else (b / 2 if a == 0 and np.isfinite(b) else max(2 * a, 1.0))
        )
        if sign_at(mid):
            if out and out[-1][1] == a:
                out[-1] = (out[-1][0], float(b))
            else:
                out.append((float(a), float(b)))
    return out


def siso_properties(g, grid_points: int = 2000) -> SisoProperties:
    """Classify one SISO system by the frequency-domain test (module docstring)."""
    num, den = siso_polys(g)
    poles = np.roots(den) if den.size > 1 else np.array([])
    stable = bool(np.all(poles.real < 0))
    if np.any(poles.real > 1e-12):
        raise PropertyError(f"system has poles in the right half-plane: {poles[poles.real > 0]}")
    Q, R = poly_jw_products(num, den)
    scale_q = max(np.max(np.abs(Q)), 1e-300)
    scale_r = max(np.max(np.abs(R)), 1e-300)
    mags = np.abs(poles[np.abs(poles) > 0]) if poles.size else np.array([1.0])
    lo = min(mags.min() if mags.size else 1.0, 1.0) * 1e-4
    hi = max(mags.max() if mags.size else 1.0, 1.0) * 1e4
    crit_q = _sign_changes(Q)
    crit_r = _sign_changes(R)
    w = np.unique(
        np.concatenate(
            [
                np.logspace(np.log10(lo), np.log10(hi), grid_points),
                crit_q,
                crit_r,
                [c * f for c in crit_q + crit_r for f in (0.999, 1.001)],
            ]
        )
    )
    x = w * w
    q = np.polyval(Q, x) / scale_q  # sign of Im g(jw) / w
    r = np.polyval(R, x) / scale_r  # sign of Re g(jw)
    # limits: w -> 0 (lowest-order coefficient), w -> inf (highest-order)
    q0, qinf = _lowest(Q) / scale_q, _highest(Q) / scale_q
    r0, rinf = R[-1] / scale_r, _highest(R) / scale_r  # Re g(j0) itself must be > 0
    im_nonpos = bool(np.all(q <= TOL) and q0 <= TOL and qinf <= TOL)
    im_neg = bool(np.all(q < -TOL * 0) and np.all(q < 0) and q0 < 0 and qinf < 0)
    # Re g(jw) at infinity: compare the degree of R with that of |d(jw)|^2 (2 deg d)
    deg_d = den.size - 1
    deg_r = np.trim_zeros(R, "f").size - 1  # in x
    re_inf_pos = rinf > 0 and (deg_r == deg_d or deg_r == deg_d - 1)  # D > 0 or w^2 Re -> c > 0
    re_pos = bool(np.all(r > 0) and r0 > 0 and re_inf_pos)
    is_spr = stable and re_pos
    is_ni = im_nonpos
    is_sni = stable and im_neg
    sni_bands = _bands(crit_q, lambda wm: np.polyval(Q, wm * wm) < 0)
    spr_bands = _bands(crit_r, lambda wm: np.polyval(R, wm * wm) > 0)
    covered = bool(np.all((q < 0) | (r > 0)) and (q0 < 0 or r0 > 0) and (qinf < 0 or rinf > 0))
    max_im = float(np.max(np.polyval(Q, x) * w / np.abs(np.polyval(den, 1j * w)) ** 2))
    return SisoProperties(
        stable, is_ni, is_sni, is_spr, stable and covered, sni_bands, spr_bands, max_im
    )


@dataclass(frozen=True)
class Classification:
    """Per-element properties of a diagonal system and the system-level verdicts."""

    elements: list[SisoProperties]

    @property
    def is_ni(self) -> bool:
        return all(e.is_ni for e in self.elements)

    @property
    def is_sni(self) -> bool:
        return all(e.is_sni for e in self.elements)

    @property
    def is_spr(self) -> bool:
        return all(e.is_spr for e in self.elements)

    @property
    def is_mixed_diagonal(self) -> bool:
        """Definition 4: some elements SNI, the others SPR (at least one of each)."""
        kinds = [("SNI" if e.is_sni else "SPR" if e.is_spr else None) for e in self.elements]
        return (
            None not in kinds
            and "SNI" in kinds
            and "SPR" in kinds
            and (not all(e.is_sni for e in self.elements))
        )

    @property
    def is_mixed(self) -> bool:
        """Every element SNI, SPR or mixed in the frequency-interval sense."""
        return all(e.is_sni or e.is_spr or e.is_mixed for e in self.elements)

    @property
    def labels(self) -> list[str]:
        return [e.label for e in self.elements]


def classify(sys) -> Classification:
    """Classify a SISO or diagonal MIMO system, element by element."""
    return Classification([siso_properties(g) for g in elements(sys)])


# ------------------------------------------------------------------------------- Lemma 1
@dataclass(frozen=True)
class NiCertificate:
    """Outcome of the NI-lemma LMI: ``feasible`` and, if so, P and eig(A P + P A^T)."""

    feasible: bool
    P: np.ndarray | None
    lyapunov_eigs: np.ndarray | None
    status: str


def ni_lemma(A, B, C, D=None, eps: float = 1e-9) -> NiCertificate:
    """Solve Lemma 1 for a realization: find P > 0 with A P + P A^T <= 0, B = -A P C^T.

    The problem is solved on a balanced scaling of the state (``T^-1 A T`` with T diagonal)
    so that the LMI is well conditioned even for models with coefficients of 1e-5; P is
    mapped back. Raises :class:`PropertyError` if A is singular (a pole at the origin, which
    the lemma excludes) or D is not symmetric.
    """
    import cvxpy as cp

    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    C = np.asarray(C, dtype=float).reshape(-1, A.shape[0])
    n = A.shape[0]
    if D is not None:
        D = np.atleast_2d(np.asarray(D, dtype=float))
        if not np.allclose(D, D.T):
            raise PropertyError("D is not symmetric: the NI lemma needs D = D^T")
    if abs(np.linalg.det(A)) < 1e-300 or np.linalg.matrix_rank(A) < n:
        raise PropertyError("A is singular (pole at the origin): Lemma 1 does not apply")
    if np.any(np.linalg.eigvals(A).real > 0):
        raise PropertyError("A has eigenvalues in the right half-plane")
    # diagonal similarity scaling T so that A, B, C have comparable magnitudes
    from scipy.linalg import matrix_balance

    _, t = matrix_balance(
        np.block([[A, B], [C, np.zeros((C.shape[0], B.shape[1]))]]), permute=False, separate=True
    )
    T = np.diag(t[0][:n])
    Ti = np.diag(1.0 / t[0][:n])
    As, Bs, Cs = Ti @ A @ T, Ti @ B, C @ T
    sc = max(np.abs(As).max(), 1e-300)
    As_n = As / sc
    P = cp.Variable((n, n), symmetric=True)
    cons = [P >> eps * np.eye(n), As_n @ P + P @ As_n.T << 0, Bs / sc + As_n @ P @ Cs.T == 0]
    prob = cp.Problem(cp.Minimize(cp.trace(P)), cons)
    try:
        with warnings.catch_warnings():  # "solution may be inaccurate": judged below instead
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL)
    except cp.error.SolverError as exc:
        return NiCertificate(False, None, None, f"solver error: {exc}")
    if prob.status not in ("optimal", "optimal_inaccurate") or P.value is None:
        return NiCertificate(False, None, None, prob.status)
    Ps = P.value
    Pfull = T @ Ps @ T.T  # state x = T xs  ->  P = T Ps T^T
    eq_res = np.abs(B + A @ Pfull @ C.T).max() / max(np.abs(B).max(), 1e-300)
    lyap = np.linalg.eigvalsh(A @ Pfull + Pfull @ A.T)
    scale = np.linalg.norm(A, 2) * np.linalg.norm(Pfull, 2)  # solver accuracy is relative
    ok = bool(
        np.all(np.linalg.eigvalsh(Pfull) > 0) and eq_res < 1e-5 and lyap.max() <= 1e-7 * scale
    )
    return NiCertificate(
        ok, Pfull, lyap, prob.status if ok else f"{prob.status}, residual {eq_res:.1e}"
    )


def ni_lemma_siso(g) -> NiCertificate:
    """Lemma 1 on a minimal realization of a SISO system."""
    import control

    num, den = siso_polys(g)
    # cancel common roots first so that the realization is minimal (no slycot needed)
    g_min = control.minreal(control.tf(num, den), verbose=False)
    ss = control.tf2ss(g_min)
    return ni_lemma(ss.A, ss.B, ss.C, ss.D)
