"""Records that start excited, at a trim or mid-motion (issue 12, section 4).

The suite generates NI plants - real and complex poles, slow and fast, with and without a
zero - and excites them by a square wave, a PRBS and a multisine, with a quiet 2 s lead-in
or from t = 0 (at rest at a trim, or cut from a running experiment: mid-motion), output
noise at 20 dB. ``identification.identify`` estimates the output offset and the initial
state with the model; the fit is against the noise-free truth of the whole record.
"""

import warnings

import control
import numpy as np
import pytest

from identification import identify
from identification.identify import IdentificationWarning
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
    return float(100 * (1 - np.linalg.norm(clean - yhat) / np.linalg.norm(clean - clean.mean())))


def pole_errors(got, want) -> np.ndarray:
    """Relative error of each true pole to its identified one (both sorted alike)."""

    def key(z):
        return (round(abs(z), 9), z.imag)

    got = sorted(np.asarray(got, dtype=complex), key=key)
    want = sorted(np.asarray(want, dtype=complex), key=key)
    return np.array([abs(a - b) / abs(b) for a, b in zip(got, want, strict=True)])


def test_the_generated_plants_are_ni():
    for name, (g, _) in PLANTS.items():
        assert siso_properties(g).is_ni, name


@pytest.mark.parametrize("start", STARTS)
@pytest.mark.parametrize("kind", SIGNALS)
@pytest.mark.parametrize("name", list(PLANTS))
def test_any_start_gives_the_plant(name, kind, start):
    g, scale = PLANTS[name]
    t, u, clean, y = record(g, scale, kind, start)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy's conditioning notes; diagnostics tested below
        m = identify(t, u, y, laguerre_pole=1.0 / scale)
    assert m.order == 2 and m.is_ni
    assert truth_fit(clean, m.predict(u, t[1] - t[0])) >= 97.0
    errs = pole_errors(np.linalg.eigvals(m.A), control.poles(g))
    assert errs.max() <= 0.10, (np.linalg.eigvals(m.A), control.poles(g))
    # the estimated equilibrium: the model's output for the constant input u0 is y0
    assert m.y0 == pytest.approx(Y_OFFSET + float(control.dcgain(g)) * m.u0, abs=0.05)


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
