"""Records that start excited, at a trim or mid-motion (issue 12, section 4).

The suite generates NI plants - real and complex poles, slow and fast, with and without a
zero - and excites them by a square wave, a PRBS and a multisine, with a quiet 2 s lead-in
or from t = 0 (at rest at a trim, or cut from a running experiment: mid-motion), output
noise at 20 dB. ``identification.identify`` estimates the output offset and the initial
state with the model; the fit is against the noise-free truth of the whole record.

Noise seeds 0, 1, 2 (seed 0 in the fast suite, 1 and 2 ``slow``). The issue's pole target,
10 %, is asserted wherever the record determines the poles that well: three standard
deviations of the Cramer-Rao bound of the model structure (:func:`pole_std`) within 10 %.
Where they are not - square waves and some multisines on the two real-pole plants, whose
poles the output-error optimum (the maximum-likelihood estimate, which ``identify`` finds:
docs/identification.md) misses by more than 10 % on some noise realisations - the test
asserts three standard deviations instead, and
:func:`test_the_mid_motion_square_wave_cannot_give_real_poles_to_10_percent` pins the bound.
"""

import warnings

import control
import numpy as np
import pytest

from identification import identify
from identification.identify import IdentificationWarning, fit_percent
from identification.ni_properties import siso_properties
from identification.subspace import IdentificationError

s = control.tf("s")

#: name: (plant, time scale): the excitation and the sampling scale with the plant
PLANTS = {
    "slow real poles, zero": ((s / 10 + 1) / ((s / 0.43 + 1) * (s / 1.49 + 1)), 1.0),
    "fast real poles": (24.0 / ((s + 3.0) * (s + 8.0)), 1.0 / 6.0),
    "slow complex poles": (4.0 / (s**2 + 0.8 * s + 4.0), 1.0),
    "slow complex poles, zero": (4.0 * (s / 10 + 1) / (s**2 + 0.8 * s + 4.0), 1.0),
    "fast complex poles, zero": (64.0 * (s / 40 + 1) / (s**2 + 4.8 * s + 64.0), 0.25),
}
SIGNALS = ("square", "prbs", "multisine")
STARTS = ("lead-in", "at rest", "mid-motion")
DURATION_S = 90.0  # of the slow plants (scaled by the time scale), 1800 samples
BASE_DT_S = 0.05
SNR_DB = 20.0
U_TRIM = 2.0
Y_OFFSET = 5.0
POLE_TOLERANCE = 0.10  # the target, relative
SEEDS = (0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow))


def excitation(kind: str, tau: np.ndarray, seed: int) -> np.ndarray:
    """A unit-amplitude excitation of the scaled time ``tau``."""
    if kind == "square":  # period 4 (fundamental 1.6 / time scale)
        return np.where(np.sin(2 * np.pi * tau / 4.0) >= 0, 1.0, -1.0)
    if kind == "prbs":  # random +-1 bits of 1 time unit
        bits = np.random.default_rng(50 + seed).choice([-1.0, 1.0], size=int(tau[-1]) + 2)
        return bits[tau.astype(int)]
    w = np.geomspace(0.2, 6.0, 10)  # multisine: 10 tones, random phases
    ph = np.random.default_rng(7 + seed).uniform(0, 2 * np.pi, w.size)
    u = np.sin(np.outer(tau, w) + ph).sum(axis=1)
    return u / np.abs(u).max()


def record(g, scale: float, kind: str, start: str, seed: int = 0):
    """(t, u, the noise-free output, the measured output) of one experiment.

    The plant rests at the trim ``U_TRIM`` (output ``Y_OFFSET + G(0) U_TRIM``) before the
    record; ``lead-in``: 2 time units at the trim, then the excitation; ``at rest``: the
    excitation from the first sample; ``mid-motion``: the record starts 23.7 time units into
    the experiment."""
    dt = BASE_DT_S * scale
    n = round(DURATION_S / BASE_DT_S)
    pre = round(23.7 / BASE_DT_S) if start == "mid-motion" else 0
    tt = np.arange(pre + n) * dt
    lead = round(2.0 / BASE_DT_S) if start == "lead-in" else 0
    u = np.full(tt.size, U_TRIM)
    u[lead:] += 0.5 * excitation(kind, tt[: tt.size - lead] / scale, seed)
    y = control.forced_response(control.c2d(g, dt, "zoh"), tt, u - U_TRIM).outputs
    clean = np.asarray(y) + float(control.dcgain(g)) * U_TRIM + Y_OFFSET
    u, clean = u[pre:], clean[pre:]
    noise = np.random.default_rng(seed).normal(size=n)
    noise *= np.std(clean) / np.std(noise) / 10 ** (SNR_DB / 20)
    return np.arange(n) * dt, u, clean, clean + noise


def truth_fit(clean: np.ndarray, yhat: np.ndarray) -> float:
    return fit_percent(clean, yhat)


def pole_errors(got, want) -> np.ndarray:
    """Relative error of each true pole to its identified one (both sorted alike)."""

    def key(z):
        return (round(abs(z), 9), z.imag)

    got = sorted(np.asarray(got, dtype=complex), key=key)
    want = sorted(np.asarray(want, dtype=complex), key=key)
    return np.array([abs(a - b) / abs(b) for a, b in zip(got, want, strict=True)])


def pole_std(g, t: np.ndarray, u: np.ndarray, clean: np.ndarray) -> np.ndarray:
    """Cramer-Rao bound of the record: the standard deviation, relative to the pole's
    magnitude, of each true pole (sorted as :func:`pole_errors` sorts) that an unbiased
    estimator of the model structure ``identify`` fits - the denominator, the numerator,
    the initial state and the output offset, the last three linear - reaches at this record's
    noise (white, ``std(clean) / 10**(SNR_DB / 20)``). From the Jacobian of the
    variable-projection residual on the noise-free data at the true denominator (the linear
    parameters projected out), by central differences in the denominator coefficients,
    mapped to the poles to first order."""
    from identification.ni_fit import _project_out, fast_regressor, free_basis

    t, u, clean = (np.asarray(v, dtype=float).reshape(-1) for v in (t, u, clean))
    dt = t[1] - t[0]
    du, yc = u - u[0], clean - clean.mean()
    sigma = np.std(clean) / 10 ** (SNR_DB / 20)
    a = np.real(np.poly(control.poles(g)))[1:]
    ones = np.ones((u.size, 1))

    def resid(coef):
        den = np.concatenate([[1.0], coef])
        Pp, yp = _project_out(
            np.hstack([ones, free_basis(den, u.size, dt)]), fast_regressor(den, du, dt), yc
        )
        return yp - Pp @ np.linalg.lstsq(Pp, yp, rcond=None)[0]

    def poles(coef):
        z = np.roots(np.concatenate([[1.0], coef]))
        return np.array(sorted(z, key=lambda v: (round(abs(v), 9), v.imag)))

    h = 1e-6 * np.maximum(np.abs(a), 1.0)
    steps = [h[j] * np.eye(a.size)[j] for j in range(a.size)]
    J = np.stack([(resid(a + e) - resid(a - e)) / (2 * e.sum()) for e in steps], axis=1)
    cov = np.linalg.inv(J.T @ J) * sigma**2
    # d pole / d coefficient (complex); the variance of |d pole| is v^H cov v
    V = np.stack([(poles(a + e) - poles(a - e)) / (2 * e.sum()) for e in steps], axis=1)
    var = np.einsum("ij,jk,ik->i", V.real, cov, V.real) + np.einsum(
        "ij,jk,ik->i", V.imag, cov, V.imag
    )
    return np.sqrt(var) / np.abs(poles(a))


def pole_limits(g, t, u, clean) -> np.ndarray:
    """Per true pole: the issue's 10 % where three Cramer-Rao standard deviations are within
    it, else those three standard deviations (the data do not give 10 %)."""
    return np.maximum(POLE_TOLERANCE, 3.0 * pole_std(g, t, u, clean))


def test_the_generated_plants_are_ni():
    for name, (g, _) in PLANTS.items():
        assert siso_properties(g).is_ni, name


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("kind", SIGNALS)
@pytest.mark.parametrize("name", list(PLANTS))
def test_any_start_gives_the_plant(name, kind, start, seed):
    g, scale = PLANTS[name]
    t, u, clean, y = record(g, scale, kind, start, seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy's conditioning notes; diagnostics tested below
        m = identify(t, u, y, laguerre_pole=1.0 / scale)
    assert m.order == 2 and m.is_ni
    assert truth_fit(clean, m.predict(u, t[1] - t[0])) >= 97.0
    errs = pole_errors(np.linalg.eigvals(m.A), control.poles(g))
    limits = pole_limits(g, t, u, clean)
    assert np.all(errs <= limits), (np.linalg.eigvals(m.A), control.poles(g), limits)
    # the estimated equilibrium: the model's output for the constant input u0 is y0
    assert m.y0 == pytest.approx(Y_OFFSET + float(control.dcgain(g)) * m.u0, abs=0.05)


@pytest.mark.parametrize("name", ["slow real poles, zero", "fast real poles"])
def test_the_mid_motion_square_wave_cannot_give_real_poles_to_10_percent(name):
    """A square wave cut mid-motion is periodic steady state: only its odd harmonics (1.6,
    4.7, 7.9 ... rad per time unit) carry the plant, and the two real poles trade against each
    other. At 20 dB over 1800 samples no unbiased estimator gets them to better than about
    6 % (one standard deviation), so some noise realisations miss 10 % whatever the unbiased
    estimator (seed 1 of the fast real poles: 16 % and 13 %, within the bound's 2 sigma)."""
    g, scale = PLANTS[name]
    t, u, clean, _ = record(g, scale, "square", "mid-motion")
    assert pole_std(g, t, u, clean).min() > 0.06
    t, u, clean, _ = record(g, scale, "prbs", "mid-motion")  # a PRBS gives them
    assert 3.0 * pole_std(g, t, u, clean).max() < POLE_TOLERANCE


@pytest.mark.slow  # four identifications: 4 s
def test_the_lead_in_trim_is_still_a_choice_and_fails_without_a_lead_in():
    """``initial_condition="lead-in"`` is the former rule (trim = the input before it first
    changes, the mean output over that lead-in, from rest): right after a quiet lead-in,
    wrong for a square wave from t = 0 on a plant at rest - the estimated initial state is
    what makes the difference."""
    g, scale = PLANTS["slow real poles, zero"]
    t, u, clean, y = record(g, scale, "square", "lead-in")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = identify(t, u, y, laguerre_pole=1.0, initial_condition="lead-in")
    assert m.initial_condition == "lead-in" and not np.any(m.x0)
    assert truth_fit(clean, m.predict(u, t[1] - t[0])) >= 97.0
    t, u, clean, y = record(g, scale, "square", "at rest")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        old = identify(t, u, y, laguerre_pole=1.0, initial_condition="lead-in")
        new = identify(t, u, y, laguerre_pole=1.0)
    assert truth_fit(clean, old.predict(u, t[1] - t[0])) < 90.0
    assert truth_fit(clean, new.predict(u, t[1] - t[0])) >= 97.0


def test_held_out_rows_are_not_fitted_but_simulated():
    """``rows``: the model is fitted on some samples and simulated over all of them."""
    g, scale = PLANTS["slow complex poles"]
    t, u, clean, y = record(g, scale, "prbs", "mid-motion")
    rows = np.arange(t.size) < int(0.6 * t.size)
    y_bad = y.copy()
    y_bad[~rows] += 50.0  # garbage where it is not fitted: it must not matter
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = identify(t, u, y_bad, laguerre_pole=1.0, rows=rows)
    yhat = m.predict(u, t[1] - t[0])
    assert truth_fit(clean[~rows], yhat[~rows]) >= 95.0


def _warnings_of(*args, **kw):
    with warnings.catch_warnings(record=True) as got:
        warnings.simplefilter("always")
        m = identify(*args, **kw)
    raised = [str(w.message) for w in got if issubclass(w.category, IdentificationWarning)]
    assert raised == list(m.warnings)  # the same findings as a warning and on the model
    return m


def test_good_data_raise_no_diagnostic():
    g, scale = PLANTS["slow complex poles"]
    t, u, _, y = record(g, scale, "prbs", "at rest")
    m = _warnings_of(t, u, y, laguerre_pole=1.0)
    assert m.warnings == ()
    assert m.excitation_ratio > 5 and m.holdout_fit_percent > 85


def test_too_little_excitation_is_said():
    """A single small step under heavy noise: the input explains little of the output."""
    g, _ = PLANTS["slow complex poles"]
    t = np.arange(0.0, 60.0, 0.05)
    u = np.where(t >= 30.0, 1.0, 0.0)
    clean = np.asarray(control.forced_response(control.c2d(g, 0.05, "zoh"), t, u).outputs)
    y = clean + np.random.default_rng(1).normal(scale=3.0 * np.std(clean), size=t.size)
    m = _warnings_of(t, u, y, laguerre_pole=1.0, order=2)
    assert any("too little excitation" in w for w in m.warnings), m.warnings


def test_a_validation_far_below_the_estimation_fit_is_said():
    """The plant's gain halves in the held-out part: the model does not carry over."""
    g, scale = PLANTS["slow complex poles"]
    t, u, clean, _ = record(g, scale, "prbs", "lead-in")
    y = clean.copy()
    late = t > 0.75 * t[-1]
    y[late] = Y_OFFSET + 0.3 * (clean[late] - Y_OFFSET)
    m = _warnings_of(t, u, y, laguerre_pole=1.0, order=2)
    assert any("hold-out fit" in w for w in m.warnings), m.warnings
    assert m.holdout_fit_percent < m.holdout_estimation_fit_percent - 10


def test_a_singular_value_gap_that_does_not_single_out_the_order_is_said():
    """Order 3 asked of a second-order plant: the gap after order 2 is the one that stands
    out."""
    g, scale = PLANTS["slow complex poles"]
    t, u, _, y = record(g, scale, "prbs", "at rest")
    m = _warnings_of(t, u, y, laguerre_pole=1.0, order=3)
    assert any("do not single out order 3" in w for w in m.warnings), m.warnings
    assert not _warnings_of(t, u, y, laguerre_pole=1.0, order=2).warnings


def test_bad_arguments_are_named():
    g, scale = PLANTS["slow complex poles"]
    t, u, _, y = record(g, scale, "prbs", "at rest")
    with pytest.raises(IdentificationError, match="initial_condition"):
        identify(t, u, y, laguerre_pole=1.0, initial_condition="zero")
    with pytest.raises(IdentificationError, match="rows mask"):
        identify(t, u, y, laguerre_pole=1.0, rows=np.ones(10, bool))
    with pytest.raises(IdentificationError, match="short"):
        identify(t, u, y, laguerre_pole=1.0, rows=np.arange(t.size) < 100)
