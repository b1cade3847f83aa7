"""``identification.identify``: one SISO channel from sampled input and output.

Steps (paper Section 4): the operating point (the hover trim: the input before it first
changes and the mean output over that lead-in, :func:`operating_point`) is removed; A and C
come from the Laguerre-domain subspace step (:mod:`identification.subspace`), polished by an
output-error refinement; B from the time-domain least squares, NI-constrained
(:mod:`identification.ni_fit`) or not; D = 0. The fit is the free-run simulation of the
model from rest against the data.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np

from identification.ni_fit import (
    fit_b_least_squares,
    fit_b_ni,
    observable_form,
    refine_output_error,
    regressor,
    stabilize,
)
from identification.subspace import IdentificationError, laguerre_subspace


@dataclass(frozen=True)
class IdentifiedModel:
    """Continuous-time ``A`` (n, n), ``B`` (n, 1), ``C`` (1, n), ``D`` (1, 1).

    ``fit_percent``: ``100 (1 - ||y - yhat|| / ||y - mean y||)`` of the free-run simulation on
    the identification data; ``is_ni`` by the frequency test; ``certificate``: P of the NI
    lemma when the fit was constrained; ``singular_values`` of the subspace step.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    fit_percent: float
    is_ni: bool
    laguerre_pole: float
    order: int
    singular_values: np.ndarray
    certificate: np.ndarray | None
    u0: float
    y0: float

    def to_control(self):
        import control

        return control.ss(self.A, self.B, self.C, self.D)

    def transfer_function(self):
        import control

        return control.ss2tf(self.to_control())

    def simulate(self, u: np.ndarray, dt_s: float) -> np.ndarray:
        """Free-run output from rest for ``u`` (operating point removed), ZOH-exact."""
        return regressor(self.A, self.C, u, dt_s) @ self.B[:, 0]


def operating_point(u: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The trim ``(u0, y0)``: the input before it first changes, and the mean output over that
    quiet lead-in (an excitation flight hovers before it excites; the mean averages noise)."""
    moved = np.nonzero(np.abs(u - u[0]) > 1e-12 * max(1.0, abs(u[0])))[0]
    lead = int(moved[0]) if moved.size else u.size
    return float(u[0]), float(np.mean(y[: max(1, lead)]))


ORDER_TOLERANCE_PERCENT = 0.5  # a higher order must fit this much better to be chosen
MAX_AUTO_ORDER = 3
HOLDOUT_SPLIT = 0.7


def _refined(A0: np.ndarray, du, dy, dt) -> tuple[np.ndarray, np.ndarray]:
    """Output-error refinement from a subspace A (an unstable estimate reflected first)."""
    den = refine_output_error(np.real(np.poly(stabilize(A0))), du, dy, dt)
    return observable_form(den)


def _refined_multistart(sub, du, dy, dt, pole) -> tuple[np.ndarray, np.ndarray]:
    """Refine from the subspace estimates at the pole p and at 3p, keep the best: the
    output-error fit has local minima and one start can land in one under heavy noise."""
    best = None
    for p in (pole, pole * 3.0):
        try:
            start = sub.A if p == pole else laguerre_subspace(du, dy, dt, p, sub.order).A
        except IdentificationError:
            continue
        A, C = _refined(start, du, dy, dt)
        b = fit_b_least_squares(A, C, du, dy, dt)
        err = float(np.linalg.norm(dy - regressor(A, C, du, dt) @ b[:, 0]))
        if best is None or err < best[0]:
            best = (err, A, C)
    assert best is not None
    return best[1], best[2]


def _order_by_fit(du, dy, dt, pole) -> int:
    """The smallest order whose hold-out fit is within ORDER_TOLERANCE_PERCENT of the best up
    to MAX_AUTO_ORDER. Each order is estimated on the first HOLDOUT_SPLIT of the record and
    judged on the rest of the free-run simulation (the singular values alone, or the fit on
    the estimation data, pick too high an order under noise)."""
    n_est = int(HOLDOUT_SPLIT * du.size)
    fits = {}
    for n in range(1, MAX_AUTO_ORDER + 1):
        try:
            sub = laguerre_subspace(du[:n_est], dy[:n_est], dt, pole, n)
        except IdentificationError:
            if n == 1:
                raise
            break
        A, C = _refined(sub.A, du[:n_est], dy[:n_est], dt)
        b = fit_b_least_squares(A, C, du[:n_est], dy[:n_est], dt)
        yhat = regressor(A, C, du, dt) @ b[:, 0]
        fits[n] = fit_percent(dy[n_est:], yhat[n_est:])
        if n > 1 and fits[n] < fits[n - 1] + ORDER_TOLERANCE_PERCENT:
            break  # one more state did not pay: higher orders are not tried
    best = max(fits.values())
    return min(n for n, f in fits.items() if f >= best - ORDER_TOLERANCE_PERCENT)


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    y = np.asarray(y, dtype=float)
    den = np.linalg.norm(y - y.mean())
    if den == 0:
        raise IdentificationError("the output does not move: nothing to fit")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


def identify(
    t: np.ndarray,
    u: np.ndarray,
    y: np.ndarray,
    *,
    laguerre_pole: float,
    order: int | None = None,
    ni: bool = True,
    refine: bool = True,
    form: str = "po-moesp",
) -> IdentifiedModel:
    """Identify one channel. ``t`` (N,) uniformly sampled [s]; ``u``, ``y`` (N,).

    ``refine``: polish the subspace poles by an output-error fit of the denominator (B by
    linear least squares inside) before the NI-constrained B; the subspace estimate alone is
    biased by output noise on short records. An unstable subspace estimate is reflected into
    the left half-plane first (the documented repair, :func:`identification.ni_fit.stabilize`).
    ``form``: the subspace instruments, ``"po-moesp"`` or ``"eiv"``
    (:func:`identification.subspace.laguerre_subspace`).
    ``order=None``: with ``refine``, the smallest order (up to 3) whose hold-out fit is within
    0.5 % of the best; without, the largest singular-value gap.
    """
    from identification.ni_properties import siso_properties

    t = np.asarray(t, dtype=float).reshape(-1)
    u = np.asarray(u, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    if not (t.size == u.size == y.size):
        raise IdentificationError(f"t, u, y have {t.size}, {u.size}, {y.size} samples")
    if t.size < 3:
        raise IdentificationError("record too short")
    dts = np.diff(t)
    dt = float(np.median(dts))
    if not dt > 0 or np.max(np.abs(dts - dt)) > 1e-3 * dt:
        raise IdentificationError("samples are not uniformly spaced in time")
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise IdentificationError("NaN or infinite samples")
    u0, y0 = operating_point(u, y)
    du, dy = u - u0, y - y0
    if order is None and refine:
        order = _order_by_fit(du, dy, dt, laguerre_pole)
    sub = laguerre_subspace(du, dy, dt, laguerre_pole, order, form=form)
    A, C = sub.A, sub.C
    if refine:
        A, C = _refined_multistart(sub, du, dy, dt, laguerre_pole)
    cert = None
    if ni:
        f = fit_b_ni(A, C, du, dy, dt)
        B, cert = f.B, f.P
    else:
        B = fit_b_least_squares(A, C, du, dy, dt)
    D = np.zeros((1, 1))
    model = IdentifiedModel(
        A,
        B,
        C,
        D,
        0.0,
        False,
        laguerre_pole,
        sub.order,
        sub.singular_values,
        cert,
        float(u0),
        float(y0),
    )
    import control

    with warnings.catch_warnings():  # near-zero numerator terms: harmless for the sign test
        warnings.simplefilter("ignore")
        is_ni = siso_properties(control.ss2tf(control.ss(A, B, C, D))).is_ni
    return replace(model, fit_percent=fit_percent(dy, model.simulate(du, dt)), is_ni=is_ni)
