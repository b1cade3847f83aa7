"""Laguerre filter bank conventions and the NI-constrained fit of B (paper Section 4.1)."""

import control
import numpy as np
import pytest

from identification.laguerre import filter_bank, laguerre_ss
from identification.ni_fit import (
    InfeasibleNiError,
    fit_b_least_squares,
    fit_b_ni,
    regressor,
    stabilize,
)
from identification.ni_properties import siso_properties

DT = 0.02
T = np.arange(0.0, 60.0, DT)
U = np.where(np.sin(2 * np.pi * T / 8) >= 0, 1.0, -1.0)  # square wave, as the paper excites
s = control.tf("s")


def zoh_response(sys, u):
    return control.forced_response(control.c2d(sys, DT, "zoh"), T, u).outputs


@pytest.mark.parametrize("pole", [0.3, 1.0, 4.0])
def test_laguerre_bank_matches_its_transfer_functions(pole):
    out = filter_bank(U, DT, pole, 3)
    for k in range(4):
        Lk = np.sqrt(2 * pole) / (s + pole) * ((s - pole) / (s + pole)) ** k
        assert np.max(np.abs(out[:, k] - zoh_response(Lk, U))) < 1e-6


def test_laguerre_bank_is_orthonormal():
    """The impulse responses of L_0..L_K are orthonormal on [0, inf) (Laguerre functions)."""
    A, B, C = laguerre_ss(1.5, 4)
    dt = 1e-3
    t = np.arange(0, 40, dt)
    imp = np.array(
        [control.impulse_response(control.ss(A, B, C[k : k + 1], 0), t).outputs for k in range(5)]
    )
    G = imp @ imp.T * dt
    assert np.allclose(G, np.eye(5), atol=5e-3)


def test_laguerre_bank_refuses_bad_input():
    with pytest.raises(ValueError, match="pole"):
        filter_bank(U, DT, -1.0, 2)
    bad = U.copy()
    bad[10] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        filter_bank(bad, DT, 1.0, 2)


def test_regressor_is_the_exact_zoh_response():
    A = np.array([[-3.0, -2.0], [1.0, 0.0]])
    C = np.array([[0.5, 1.0]])
    B = np.array([[1.0], [0.3]])
    Phi = regressor(A, C, U, DT)
    y = zoh_response(control.ss(A, B, C, 0), U)
    assert np.max(np.abs(Phi @ B[:, 0] - y)) < 1e-10


def test_constraint_repairs_a_least_squares_b_that_is_not_ni():
    # the truth has a right-half-plane zero: not NI; with the same (A, C) the LS B reproduces it
    A = np.array([[-3.0, -2.0], [1.0, 0.0]])
    C = np.array([[-0.5, 1.0]])
    B = np.array([[1.0], [0.0]])
    truth = control.ss(A, B, C, 0)
    assert not siso_properties(control.ss2tf(truth)).is_ni
    y = zoh_response(truth, U) + 0.01 * np.random.default_rng(0).normal(size=T.size)
    b_ls = fit_b_least_squares(A, C, U, y, DT)
    assert not siso_properties(control.ss2tf(control.ss(A, b_ls, C, 0))).is_ni
    fit = fit_b_ni(A, C, U, y, DT)
    model = control.ss2tf(control.ss(A, fit.B, C, 0))
    assert siso_properties(model).is_ni
    assert np.all(np.linalg.eigvalsh(fit.P) > 0) and fit.lyapunov_eigs.max() < 1e-6
    assert np.allclose(fit.B, -A @ fit.P @ C.T)
    ls_res = np.linalg.norm(y - regressor(A, C, U, DT) @ b_ls[:, 0])
    assert fit.residual_norm >= ls_res - 1e-9  # the constraint costs fit, never gains it


def test_ni_fit_recovers_an_ni_truth_and_agrees_with_least_squares_when_inactive():
    A = np.array([[-3.0, -2.0], [1.0, 0.0]])
    C = np.array([[0.0, 1.0]])
    from scipy.linalg import solve_continuous_lyapunov

    P = solve_continuous_lyapunov(A, -np.eye(2))  # A P + P A^T = -I: strictly inside
    B_true = -A @ P @ C.T
    y = zoh_response(control.ss(A, B_true, C, 0), U)
    fit = fit_b_ni(A, C, U, y, DT)
    assert np.allclose(fit.B, B_true, rtol=1e-4, atol=1e-6)
    assert np.allclose(fit_b_least_squares(A, C, U, y, DT), B_true, rtol=1e-6, atol=1e-9)


def test_unstable_estimate_is_refused_and_the_repair_is_stable():
    A = np.array([[0.2, -2.0], [1.0, 0.0]])
    with pytest.raises(InfeasibleNiError, match="right half-plane"):
        fit_b_ni(A, np.array([[0.0, 1.0]]), U, U, DT)
    A2 = stabilize(A)
    lam, lam2 = np.linalg.eigvals(A), np.linalg.eigvals(A2)
    assert np.all(lam2.real < 0)
    assert np.allclose(sorted(np.abs(lam.imag)), sorted(np.abs(lam2.imag)))


# ------------------------------------------------------------------ identify()
from identification import identify  # noqa: E402
from identification.identify import fit_percent  # noqa: E402
from identification.subspace import IdentificationError, laguerre_subspace  # noqa: E402

T_ID = np.arange(0.0, 120.0, DT)
U_ID = np.where(np.sin(2 * np.pi * (T_ID - 5.0) / 10.0) >= 0, 0.3, -0.3)
U_ID[T_ID < 5.0] = 0.0  # hover first, as an excitation flight does
U_ID = U_ID + 2.0  # operating point


def _noisy(g, snr_db: float, seed: int):
    clean = zoh_response_long(g, U_ID - 2.0)
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=clean.size)
    noise *= np.std(clean) / np.std(noise) / 10 ** (snr_db / 20)
    return clean, clean + noise + 5.0


def zoh_response_long(g, u):
    return control.forced_response(control.c2d(g, DT, "zoh"), T_ID, u).outputs


def _truth_fit(model, clean):
    yhat = model.simulate(U_ID - model.u0, DT)
    return fit_percent(clean, yhat)


PLANTS = {
    "two lags": (1.0 / ((s + 0.5) * (s + 2.0)), [-2.0, -0.5]),
    "resonance": (4.0 / (s**2 + 0.8 * s + 4.0), [-0.4 + 1.96j, -0.4 - 1.96j]),
}


#: pole accuracy actually achieved over seeds 0-7 (docs/identification.md): the resonance's
#: poles come within 1 %; of the two lags, the slow pole within 4 % at 20 dB and 16 % at
#: 10 dB, the fast one (which the square wave excites least) within 10 % and 28 %
POLE_TOL = {
    ("resonance", 20.0): (0.05, 0.05),
    ("resonance", 10.0): (0.05, 0.05),
    ("two lags", 20.0): (0.05, 0.15),
    ("two lags", 10.0): (0.20, 0.35),
}


#: noise seeds: 0 in the fast suite (every plant at both SNRs), 4 and 5 ``slow`` (the slow
#: suite keeps them beside seed 0 since the tolerances were set over seeds 0-7)
SEEDS = (0, pytest.param(4, marks=pytest.mark.slow), pytest.param(5, marks=pytest.mark.slow))


@pytest.mark.parametrize("name", list(PLANTS))
@pytest.mark.parametrize(("snr_db", "target"), [(20.0, 97.0), (10.0, 90.0)])
@pytest.mark.parametrize("seed", SEEDS)
def test_identify_recovers_known_ni_plants_from_noisy_data(name, snr_db, target, seed):
    """Both plants at both SNRs: order, NI, fit against the truth and the poles within the
    tolerances measured over seeds 0-7; the fast suite flies seed 0 of each, the slow one
    adds seeds 4 and 5."""
    g, poles = PLANTS[name]
    clean, y = _noisy(g, snr_db, seed=seed)
    # at 10 dB the automatic order is not reliable (docs/identification.md): give it, as the
    # paper did from the singular values
    m = identify(T_ID, U_ID, y, laguerre_pole=1.0, order=None if snr_db >= 20 else 2)
    assert m.order == 2 and m.is_ni
    assert _truth_fit(m, clean) >= target
    got = sorted(np.linalg.eigvals(m.A), key=abs)
    want = sorted(np.asarray(poles, dtype=complex), key=abs)
    tol_slow, tol_fast = POLE_TOL[(name, snr_db)]
    assert abs(got[0] - want[0]) <= tol_slow * abs(want[0]), (got, want)
    assert abs(got[1] - want[1]) <= tol_fast * abs(want[1]), (got, want)
    assert np.all(np.linalg.eigvalsh(m.certificate) > 0)


def test_laguerre_conventions_keep_the_dynamics_the_right_way_round():
    """Noise-free, no refinement: the subspace step alone must give the true poles. Running
    the Laguerre recursion in the forward index would give anti-stable or mirrored poles."""
    g = 28.0 / ((s + 1.4) * (s + 20.0))
    y = zoh_response_long(g, U_ID - 2.0)
    for pole in (0.5, 2.0, 8.0):
        sub = laguerre_subspace(U_ID - 2.0, y, DT, pole, order=2)
        got = np.sort(np.linalg.eigvals(sub.A).real)
        assert got == pytest.approx([-20.0, -1.4], rel=0.02)
        assert np.all(np.abs(np.linalg.eigvals(sub.A_laguerre)) < 1)  # stable in reversed index


def test_identify_refuses_bad_records():
    with pytest.raises(IdentificationError, match="short"):
        identify(T_ID[:50], U_ID[:50], U_ID[:50], laguerre_pole=1.0)
    with pytest.raises(IdentificationError, match="does not excite"):
        identify(T_ID, np.full(T_ID.size, 2.0), U_ID, laguerre_pole=1.0)
    y = U_ID.copy()
    y[100] = np.nan
    with pytest.raises(IdentificationError, match="NaN"):
        identify(T_ID, U_ID, y, laguerre_pole=1.0)
    t_bad = T_ID.copy()
    t_bad[10:] += 0.5
    with pytest.raises(IdentificationError, match="uniformly"):
        identify(t_bad, U_ID, U_ID, laguerre_pole=1.0)


@pytest.mark.parametrize("form", ["po-moesp", "eiv"])
def test_both_subspace_forms_recover_the_poles(form):
    g = 1.0 / ((s + 0.5) * (s + 2.0))
    clean = zoh_response_long(g, U_ID - 2.0)
    sub = laguerre_subspace(U_ID - 2.0, clean, DT, 1.0, order=2, form=form)
    assert np.sort(np.linalg.eigvals(sub.A).real) == pytest.approx([-2.0, -0.5], rel=1e-3)
    _, y = _noisy(g, 20.0, seed=3)
    m = identify(T_ID, U_ID, y, laguerre_pole=1.0, order=2, form=form)
    assert _truth_fit(m, clean) >= 97.0
    with pytest.raises(IdentificationError, match="form"):
        laguerre_subspace(U_ID - 2.0, clean, DT, 1.0, form="n4sid")


def _prbs_record(seed: int, duration_s: float = 240.0, bit_s: float = 0.5):
    """A 240 s PRBS record (random +-0.3 bits of 0.5 s) after a 5 s hover lead-in."""
    t = np.arange(0.0, duration_s, DT)
    rng = np.random.default_rng(100 + seed)
    bits = rng.choice([-0.3, 0.3], size=int(np.ceil(duration_s / bit_s)))
    u = np.repeat(bits, round(bit_s / DT))[: t.size]
    u[t < 5.0] = 0.0
    return t, u + 2.0


@pytest.mark.slow
@pytest.mark.parametrize("name", list(PLANTS))
@pytest.mark.parametrize(("snr_db", "target"), [(20.0, 97.0), (10.0, 90.0)])
@pytest.mark.parametrize("seed", [0, 4, 5])
def test_prbs_records_give_every_pole_within_5_percent(name, snr_db, target, seed):
    """A richer excitation pins every pole down: automatic order, poles within 5 %."""
    g, poles = PLANTS[name]
    t, u = _prbs_record(seed)
    clean = control.forced_response(control.c2d(g, DT, "zoh"), t, u - 2.0).outputs
    noise = np.random.default_rng(seed).normal(size=t.size)
    noise *= np.std(clean) / np.std(noise) / 10 ** (snr_db / 20)
    m = identify(t, u, clean + noise, laguerre_pole=1.0)
    assert m.order == 2 and m.is_ni
    yhat = m.simulate(u - m.u0, DT)
    assert fit_percent(clean, yhat) >= target
    got = sorted(np.linalg.eigvals(m.A), key=abs)
    want = sorted(np.asarray(poles, dtype=complex), key=abs)
    for a, b in zip(got, want, strict=True):
        assert abs(a - b) <= 0.05 * abs(b), (got, want)


def test_column_filters_are_scipys_ss2tf_column_by_column():
    """``regressor`` and ``fast_regressor`` build each column's transfer function with the
    shared denominator computed once (``ni_fit._column_tfs``): the same numbers, to the bit, as
    ``scipy.signal.ss2tf`` column by column followed by ``lfilter``, which they did before."""
    from scipy.signal import lfilter, ss2tf

    from identification.ni_fit import _filter_columns, fast_regressor, observable_form
    from tiltswarm.lti import discretize

    rng = np.random.default_rng(11)
    u = U_ID - 2.0
    for n in (1, 2, 3):
        den = np.real(np.poly(-rng.uniform(0.3, 6.0, n)))
        A, C = observable_form(den)
        for Bc, D in ((np.eye(n), np.zeros(n)), (None, C[0])):
            Ad, Bd = discretize(A, np.eye(n) if Bc is not None else np.zeros((n, 1)), DT)
            Bd = Bd if Bc is not None else Ad  # the free response's columns
            want = np.empty((u.size, n))
            for j in range(n):
                num, dend = ss2tf(Ad, Bd[:, j : j + 1], C, np.array([[D[j]]]))
                want[:, j] = lfilter(np.ravel(num), dend, u)
            assert np.array_equal(_filter_columns(Ad, Bd, C, D, u), want)
        assert np.array_equal(fast_regressor(den, u, DT), regressor(A, C, u, DT))
