"""``identification.identify``: one SISO channel from sampled input and output.

Steps (paper Section 4, with the initial condition estimated as mature tools do): the
input's reference ``u0`` (its first sample) is removed; the output offset ``y0`` and the
initial state ``x0`` are estimated jointly with the model - in the subspace step (their
filtered responses are projected out, :func:`identification.subspace.laguerre_subspace`), in
the output-error refinement of the poles and in the NI-constrained fit of B (nuisance columns,
:mod:`identification.ni_fit`) - so a record that starts at rest, at a trim or mid-motion
gives the same model. ``initial_condition="lead-in"`` keeps the former trim instead: the
input before it first changes and the mean output over that quiet lead-in
(:func:`operating_point`), the model simulated from rest.

The data's support for the model is checked (:func:`_diagnose`): the excitation (the
input-driven part of the output against the residual, and the input's richness for the
order), the hold-out fit against the estimation fit, and the singular-value gap at the
order. A shortfall is a :class:`IdentificationWarning` and ``IdentifiedModel.warnings``.
"""

from __future__ import annotations

import contextlib
import warnings
from dataclasses import dataclass, field, replace

import numpy as np

from identification.ni_fit import (
    _project_out,
    fit_b_least_squares,
    fit_b_ni,
    free_response,
    least_squares_inequality,
    ni_rows,
    nuisance_columns,
    nuisance_fit,
    observable_form,
    refine_output_error,
    regressor,
    stabilize,
)
from identification.subspace import IdentificationError, observability_svd, subspace_from_svd

INITIAL_CONDITIONS = ("estimate", "lead-in")


class IdentificationWarning(UserWarning):
    """The data do not support the model well (the message says how)."""


@dataclass(frozen=True)
class IdentifiedModel:
    """Continuous-time ``A`` (n, n), ``B`` (n, 1), ``C`` (1, n), ``D`` (1, 1).

    ``fit_percent``: ``100 (1 - ||y - yhat|| / ||y - mean y||)`` of the free-run simulation
    (:meth:`predict`) on the fitted samples; ``is_ni`` by the frequency test;
    ``certificate``: P of the NI lemma when the fit was constrained; ``singular_values`` of
    the subspace step. ``u0`` the input reference, ``y0`` the output offset (together an
    equilibrium: the model's output is y0 for the constant input u0), ``x0`` (n,) the initial
    state (zero with ``initial_condition="lead-in"``).

    Diagnostics: ``holdout_fit_percent`` - a model of the same order estimated without the
    last share of the record's movement, judged on it - beside ``holdout_estimation_fit_percent``
    (the same model on its own data); ``excitation_ratio`` - the input-driven part of the output
    (beyond what the initial state and offset explain) over the residual; ``input_richness``
    - the smallest relative singular value of that input-driven regressor (0: some mode is not
    excited); ``singular_value_gap`` - ``sv[n-1] / sv[n]``; ``warnings`` - what the data do
    not support.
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
    x0: np.ndarray = field(default_factory=lambda: np.zeros(0))
    initial_condition: str = "estimate"
    holdout_fit_percent: float = float("nan")
    holdout_estimation_fit_percent: float = float("nan")
    excitation_ratio: float = float("nan")
    input_richness: float = float("nan")
    singular_value_gap: float = float("nan")
    warnings: tuple[str, ...] = ()

    def to_control(self):
        import control

        return control.ss(self.A, self.B, self.C, self.D)

    def transfer_function(self):
        import control

        return control.ss2tf(self.to_control())

    def simulate(self, u: np.ndarray, dt_s: float) -> np.ndarray:
        """Free-run output from rest for ``u`` (operating point removed), ZOH-exact."""
        return regressor(self.A, self.C, u, dt_s) @ self.B[:, 0]

    def predict(self, u: np.ndarray, dt_s: float) -> np.ndarray:
        """The free-run output for the input ``u`` (raw, not offset) of a record that starts
        where the identification data did: ``y0 + C e^(At) x0 + (response to u - u0)``."""
        u = np.asarray(u, dtype=float).reshape(-1)
        y = self.y0 + self.simulate(u - self.u0, dt_s)
        if self.x0.size:
            y = y + free_response(self.A, self.C, u.size, dt_s) @ self.x0
        return y

    def dc_gain(self) -> float:
        return float(-(self.C @ np.linalg.solve(self.A, self.B))[0, 0] + self.D[0, 0])

    def bandwidth_rad_s(self) -> float:
        """The frequency [rad/s] where the gain first falls 3 dB below the DC gain."""
        import control

        return float(control.bandwidth(self.to_control()))


def operating_point(u: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """The trim ``(u0, y0)``: the input before it first changes, and the mean output over that
    quiet lead-in (an excitation flight hovers before it excites; the mean averages noise)."""
    moved = np.nonzero(np.abs(u - u[0]) > 1e-12 * max(1.0, abs(u[0])))[0]
    lead = int(moved[0]) if moved.size else u.size
    return float(u[0]), float(np.mean(y[: max(1, lead)]))


ORDER_TOLERANCE_PERCENT = 0.5  # a higher order must fit this much better to be chosen
MAX_AUTO_ORDER = 3
HOLDOUT_SHARE = 0.3  # the share of the record's movement held out to judge a model
HOLDOUT_SETTLE_S = 1.0  # the held-out block ends this long after the movement does
HOLDOUT_MIN_SPREAD = 0.8  # the held-out block's output spread against the record's
#: a warning when the data do not support the model (docs/identification.md)
MIN_EXCITATION_RATIO = 3.0  # input-driven output over residual (about 10 dB)
MIN_INPUT_RICHNESS = 1e-3
MAX_HOLDOUT_DROP_PERCENT = 10.0  # hold-out fit this far below the estimation fit
SV_GAP_FACTOR = 2.0  # another order's singular-value gap this much larger: a warning
SV_GAP_ORDERS = MAX_AUTO_ORDER  # the orders the search would consider
SV_ORDER_MARGIN_PERCENT = 1.0


def fit_percent(y: np.ndarray, yhat: np.ndarray) -> float:
    y = np.asarray(y, dtype=float)
    den = np.linalg.norm(y - y.mean())
    if den == 0:
        raise IdentificationError("the output does not move: nothing to fit")
    return float(100.0 * (1.0 - np.linalg.norm(y - yhat) / den))


def movement(u: np.ndarray, dt_s: float, pole: float) -> np.ndarray:
    """Cumulative movement (N,) of the input: the total variation of u low-passed at the
    Laguerre pole (``L_0``, the identification's time scale), so jitter faster than the
    model counts little and a step counts as one move."""
    from identification.laguerre import filter_bank

    u = np.asarray(u, dtype=float).reshape(-1)
    smooth = filter_bank(u - u[0], dt_s, pole, 0)[:, 0]
    return np.concatenate([[0.0], np.cumsum(np.abs(np.diff(smooth)))])


def holdout_block(
    u: np.ndarray,
    y: np.ndarray,
    dt_s: float,
    pole: float,
    rows: np.ndarray | None = None,
    share: float = HOLDOUT_SHARE,
) -> tuple[np.ndarray, str]:
    """(mask (N,) of the samples to hold out, ``"last"`` or ``"interleaved"``): a part of the
    ``rows`` (default all) that moves, for validation.

    First choice, the strictest test: the block that holds the last ``share`` of the input's
    movement (:func:`movement`, counted over the rows), up to ``HOLDOUT_SETTLE_S`` after the
    movement ends (99 % of it); the still rest after it stays with the estimation data, where
    it pins the steady state down. If the output moves less in that block than
    ``HOLDOUT_MIN_SPREAD`` times over all the rows (a formation flight's last moves can be
    small, and a fit over a nearly still part means little), the held-out part is instead the
    tenths of the movement 3, 6 and 9, spread over the record."""
    u = np.asarray(u, dtype=float).reshape(-1)
    y = np.asarray(y, dtype=float).reshape(-1)
    r = np.ones(u.size, bool) if rows is None else np.asarray(rows, bool)
    m = np.cumsum(np.diff(movement(u, dt_s, pole), prepend=0.0) * r)
    idx = np.arange(u.size)
    if m[-1] <= 0:  # no movement: the last share of the rows
        k = np.nonzero(r)[0]
        return (r & (idx >= k[int((1.0 - share) * k.size)]) if k.size else r), "last"
    a = int(np.searchsorted(m, (1.0 - share) * m[-1]))
    b = int(np.searchsorted(m, 0.99 * m[-1])) + round(HOLDOUT_SETTLE_S / dt_s)
    last = r & (idx >= a) & (idx <= b)
    if np.std(y[last]) >= HOLDOUT_MIN_SPREAD * np.std(y[r]):
        return last, "last"
    tenth = np.clip(np.floor(m / m[-1] * 10.0 - 1e-12), 0, 9)
    return r & np.isin(tenth, (2, 5, 8)), "interleaved"


@dataclass(frozen=True)
class _Fit:
    """One model on some rows: A, C, B, the nuisance coefficients, its free-run output."""

    A: np.ndarray
    C: np.ndarray
    B: np.ndarray
    theta: np.ndarray
    yhat: np.ndarray
    P: np.ndarray | None = None


def _observable_form(A: np.ndarray, C: np.ndarray) -> bool:
    """Is (A, C) the observable canonical form (B then holds the numerator coefficients)?"""
    n = A.shape[0]
    return bool(
        np.array_equal(C.reshape(-1), np.eye(n)[0])
        and np.array_equal(A[: n - 1, 1:], np.eye(n - 1))
        and not np.any(A[n - 1, 1:])
    )


class _Problem:
    """One record (operating point removed) and how the initial condition is treated."""

    def __init__(self, du, dy, dt, pole, initial_state: bool, form: str, ni: bool):
        self.du, self.dy, self.dt, self.pole = du, dy, dt, pole
        self.initial_state, self.form, self.ni = initial_state, form, ni
        self._svds: dict = {}  # (pole, rows) -> the subspace SVD, the same for every order

    def nuisance(self, A, C) -> np.ndarray:
        """Psi: initial state and offset (estimated), nothing (from rest after a lead-in)."""
        if not self.initial_state:
            return np.zeros((self.du.size, 0))
        return nuisance_columns(A, C, self.du.size, self.dt, True)

    def refine(self, A0, rows=None) -> tuple[np.ndarray, np.ndarray]:
        """Output-error refinement from a subspace A (an unstable estimate reflected first)."""
        den = refine_output_error(
            np.real(np.poly(stabilize(A0))),
            self.du,
            self.dy,
            self.dt,
            self.initial_state,
            rows,
            ni=self.ni,
        )
        return observable_form(den)

    def fit_b(self, A, C, rows=None, final: bool = False) -> _Fit:
        """B and the nuisance: for an NI model by the SDP (``final``) or, to compare
        candidates, under the NI conditions on a frequency grid; else least squares."""
        Psi = self.nuisance(A, C)
        Phi = regressor(A, C, self.du, self.dt)
        P = None
        if self.ni and final:
            f = fit_b_ni(A, C, self.du, self.dy, self.dt, nuisance=Psi, rows=rows)
            B, theta, P = f.B, f.theta, f.P
        elif self.ni and not _observable_form(A, C):
            return self.fit_b(A, C, rows, final=True)
        elif self.ni:
            r = np.ones(self.du.size, bool) if rows is None else rows
            Pp, yp = _project_out(Psi[r], Phi[r], self.dy[r])
            Q, R = np.linalg.qr(Pp, mode="reduced")
            den = np.real(np.poly(A))
            B = least_squares_inequality(R, Q.T @ yp, ni_rows(den)).reshape(-1, 1)
            theta = nuisance_fit(Phi, B, Psi, self.dy, rows)
        else:
            B = fit_b_least_squares(A, C, self.du, self.dy, self.dt, nuisance=Psi, rows=rows)
            theta = nuisance_fit(Phi, B, Psi, self.dy, rows)
        return _Fit(A, C, B, theta, Phi @ B[:, 0] + Psi @ theta, P)

    def model(self, order, rows=None, refine=True, final=False, starts=()):
        """The model of ``order`` fitted on ``rows``: the subspace step at the pole p and at
        3p, each (and the A matrices ``starts``, e.g. from a fit on part of the record)
        refined, the one with the least residual kept - the output-error fit has local minima,
        and the subspace estimate's quality depends on p against the data's bandwidth.
        Returns (the subspace result the model came from, the fit)."""
        r = np.ones(self.du.size, bool) if rows is None else rows
        subs = []
        for p in (self.pole, self.pole * 3.0) if refine else (self.pole,):
            try:
                subs.append(self._subspace_at(p, order, rows))
            except IdentificationError:
                if p == self.pole:
                    raise
        if not refine:
            sub = subs[0]
            return sub, self.fit_b(sub.A, sub.C, rows, final=final)
        best = None
        cands = [(sub, sub.A) for sub in subs] + [(subs[0], A) for A in starts]
        for sub, A0 in cands:
            A, C = self.refine(A0, rows)
            f = self.fit_b(A, C, rows)
            err = float(np.linalg.norm((self.dy - f.yhat)[r]))
            if best is None or err < best[0]:
                best = (err, sub, A, C)
        _, sub, A, C = best
        return sub, self.fit_b(A, C, rows, final=final)

    def _subspace_at(self, pole, order, rows):
        """:func:`identification.subspace.laguerre_subspace` of the record at ``pole`` on
        ``rows``; its data matrices and their SVD computed once for all the orders tried."""
        key = (pole, None if rows is None else np.packbits(rows).tobytes())
        if key not in self._svds:
            try:
                self._svds[key] = observability_svd(
                    self.du,
                    self.dy,
                    self.dt,
                    pole,
                    form=self.form,
                    initial_state=self.initial_state,
                    columns=rows,
                )
            except IdentificationError as exc:
                self._svds[key] = exc
        svd = self._svds[key]
        if isinstance(svd, IdentificationError):
            raise svd
        return subspace_from_svd(svd, pole, order)


def _holdout_fits(prob: _Problem, order: int, est_rows, val_rows, refine: bool):
    """(hold-out fit, estimation fit, A) of a model of ``order`` estimated on ``est_rows`` and
    simulated on through the ``val_rows``."""
    _, f = prob.model(order, est_rows, refine=refine)
    return (
        fit_percent(prob.dy[val_rows], f.yhat[val_rows]),
        fit_percent(prob.dy[est_rows], f.yhat[est_rows]),
        f.A,
    )


def _order_by_fit(prob: _Problem, est_rows, val_rows) -> tuple[int, dict]:
    """The smallest order whose hold-out fit is within ORDER_TOLERANCE_PERCENT of the best up
    to MAX_AUTO_ORDER. Each order is estimated on ``est_rows`` and judged on ``val_rows`` (the
    last HOLDOUT_SHARE of the record's movement) of the free-run simulation (the singular
    values alone, or the fit on the estimation data, pick too high an order under noise)."""
    fits: dict[int, tuple[float, float, np.ndarray]] = {}
    for n in range(1, MAX_AUTO_ORDER + 1):
        try:
            fits[n] = _holdout_fits(prob, n, est_rows, val_rows, refine=True)
        except IdentificationError:
            if n == 1:
                raise
            break
        if n > 1 and fits[n][0] < fits[n - 1][0] + ORDER_TOLERANCE_PERCENT:
            break  # one more state did not pay: higher orders are not tried
    best = max(f[0] for f in fits.values())
    return min(n for n, f in fits.items() if f[0] >= best - ORDER_TOLERANCE_PERCENT), fits


def _diagnose(prob: _Problem, f: _Fit, sv, order, holdout, rows, holdout_at) -> dict:
    """The data's support for the model (module docstring): figures and warnings.

    ``holdout_at(k)``: the hold-out fit of a model of order k (or NaN). The singular values
    do not single out the order when the gap after another order k is more than
    ``SV_GAP_FACTOR`` times the gap after it, unless the hold-out fit decides for the order
    (``SV_ORDER_MARGIN_PERCENT`` better than at k): a weak fast pole hides in the singular
    values but shows in the fit."""
    r = np.ones(prob.du.size, bool) if rows is None else rows
    Phi = regressor(f.A, f.C, prob.du, prob.dt)
    Psi = prob.nuisance(f.A, f.C)
    (Phi_r,) = _project_out(Psi[r], Phi[r])  # what the input explains beyond x0 and offset
    driven = float(np.linalg.norm(Phi_r @ f.B[:, 0]))
    resid = float(np.linalg.norm((prob.dy - f.yhat)[r]))
    ratio = driven / max(resid, 1e-300)
    cols = Phi_r / np.maximum(np.linalg.norm(Phi_r, axis=0), 1e-300)
    s_in = np.linalg.svd(cols, compute_uv=False)
    richness = float(s_in[-1] / s_in[0]) if s_in[0] > 0 else 0.0
    sv = np.maximum(np.asarray(sv, float), 1e-300)
    gaps = sv[:-1] / sv[1:]  # gaps[k - 1]: the gap after order k
    gap = float(gaps[order - 1]) if gaps.size >= order else float("inf")
    k_best = int(np.argmax(gaps[:SV_GAP_ORDERS])) + 1 if gaps.size else order
    out = []
    if ratio < MIN_EXCITATION_RATIO or richness < MIN_INPUT_RICHNESS:
        out.append(
            f"too little excitation: the input explains {ratio:.2g} times the residual "
            f"(want >= {MIN_EXCITATION_RATIO:g}); richness {richness:.2g} for order {order} "
            f"(want >= {MIN_INPUT_RICHNESS:g})"
        )
    if np.isfinite(holdout[0]) and holdout[0] < holdout[1] - MAX_HOLDOUT_DROP_PERCENT:
        out.append(
            f"the hold-out fit {holdout[0]:.1f} % is far below the estimation fit "
            f"{holdout[1]:.1f} %: the model does not carry over to the rest of the record"
        )
    if (
        k_best != order
        and gap < gaps[k_best - 1] / SV_GAP_FACTOR
        and not holdout[0] >= holdout_at(k_best) + SV_ORDER_MARGIN_PERCENT
    ):
        out.append(
            f"the singular values do not single out order {order}: their gap after it, "
            f"sv[{order - 1}] / sv[{order}] = {gap:.2f}, is less than 1/{SV_GAP_FACTOR:g} of "
            f"the gap after order {k_best} ({gaps[k_best - 1]:.2f})"
        )
    return {
        "excitation_ratio": ratio,
        "input_richness": richness,
        "singular_value_gap": gap,
        "holdout_fit_percent": holdout[0],
        "holdout_estimation_fit_percent": holdout[1],
        "warnings": tuple(out),
    }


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
    initial_condition: str = "estimate",
    rows: np.ndarray | None = None,
) -> IdentifiedModel:
    """Identify one channel. ``t`` (N,) uniformly sampled [s]; ``u``, ``y`` (N,).

    ``refine``: polish the subspace poles by an output-error fit of the denominator (B, the
    offset and the initial state by linear least squares inside) before the NI-constrained B;
    the subspace estimate alone is biased by output noise on short records. An unstable
    subspace estimate is reflected into the left half-plane first (the documented repair,
    :func:`identification.ni_fit.stabilize`).
    ``form``: the subspace instruments, ``"po-moesp"`` or ``"eiv"``
    (:func:`identification.subspace.laguerre_subspace`).
    ``order=None``: with ``refine``, the smallest order (up to 3) whose hold-out fit is within
    0.5 % of the best; without, the largest singular-value gap.
    ``initial_condition``: ``"estimate"`` (default: output offset and initial state estimated
    with the model) or ``"lead-in"`` (the trim of a quiet lead-in, from rest).
    ``rows``: boolean mask (N,) of the samples to fit (default all); the model is simulated
    over all of them, so the others can validate it (``IdentifiedModel.predict``).
    Kept in one piece: the steps of Section 4 in the paper's order, each a few lines on the data of
    the one before.
    """
    from identification.ni_properties import siso_properties

    if initial_condition not in INITIAL_CONDITIONS:
        raise IdentificationError(
            f"initial_condition {initial_condition!r}: one of {', '.join(INITIAL_CONDITIONS)}"
        )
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
    if rows is not None:
        rows = np.asarray(rows, dtype=bool).reshape(-1)
        if rows.size != t.size:
            raise IdentificationError(f"rows mask has {rows.size} entries for {t.size} samples")
    estimate = initial_condition == "estimate"
    if estimate:
        u0 = float(u[0])
        y_ref = float(np.mean(y if rows is None else y[rows]))
    else:
        u0, y_ref = operating_point(u, y)
    prob = _Problem(u - u0, y - y_ref, dt, laguerre_pole, estimate, form, ni)
    # the hold-out: the last HOLDOUT_SHARE of the fitted samples' movement
    fit_rows = np.ones(t.size, bool) if rows is None else rows
    if np.count_nonzero(fit_rows) < 3:
        raise IdentificationError("record too short: fewer than 3 samples to fit")
    val_rows, _ = holdout_block(u, y, dt, laguerre_pole, fit_rows)
    est_rows = fit_rows & ~val_rows
    holdout = (float("nan"), float("nan"), None)
    order_fits = None
    if order is None and refine:
        order, order_fits = _order_by_fit(prob, est_rows, val_rows)
        holdout = order_fits[order]
    elif refine:
        with contextlib.suppress(IdentificationError):  # too short to hold a part out
            holdout = _holdout_fits(prob, order, est_rows, val_rows, refine)
    starts = () if holdout[2] is None else (holdout[2],)
    sub, f = prob.model(order, rows, refine=refine, final=True, starts=starts)
    n = sub.order
    x0 = f.theta[:n] if estimate else np.zeros(n)
    offset = float(f.theta[-1]) if estimate else 0.0

    def holdout_at(k: int) -> float:
        if order_fits is not None and k in order_fits:
            return order_fits[k][0]
        if not refine:
            return float("nan")
        try:
            return _holdout_fits(prob, k, est_rows, val_rows, refine)[0]
        except IdentificationError:
            return float("nan")

    diag = _diagnose(prob, f, sub.singular_values, n, holdout, rows, holdout_at)
    D = np.zeros((1, 1))
    model = IdentifiedModel(
        f.A,
        f.B,
        f.C,
        D,
        0.0,
        False,
        laguerre_pole,
        n,
        sub.singular_values,
        f.P,
        float(u0),
        float(y_ref + offset),
        x0=np.asarray(x0, float),
        initial_condition=initial_condition,
        **diag,
    )
    import control

    with warnings.catch_warnings():  # near-zero numerator terms: harmless for the sign test
        warnings.simplefilter("ignore")
        is_ni = siso_properties(control.ss2tf(control.ss(f.A, f.B, f.C, D))).is_ni
    r = slice(None) if rows is None else rows
    yhat = model.predict(u, dt)
    model = replace(model, fit_percent=fit_percent(y[r], yhat[r]), is_ni=is_ni)
    for w in model.warnings:
        warnings.warn(w, IdentificationWarning, stacklevel=2)
    return model
