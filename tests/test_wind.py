"""Wind (``sitl/wind.py``): Dryden turbulence statistics, 1-cosine gusts, lockstep repeatability
and a vehicle holding position in a steady gusting wind."""

from __future__ import annotations

import math
import random
import subprocess

import numpy as np
import pytest

from sitl.launch import free_udp_port, tiltswarm_argv
from sitl.params import sim_params
from sitl.physics import RigidBodyState, TricopterPhysics
from sitl.wind import DrydenTurbulence, GustSchedule, WindModel
from tests.lockstep_gcs import FLIGHT_STEPS, flight_script, offboard_script, run_lockstep_flight
from tiltswarm.flightlog import read_flight_log

# ------------------------------------------------------------------ pure


def _autocorr(x: np.ndarray, lag: int) -> float:
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x) * len(x) / (len(x) - lag))


@pytest.mark.parametrize(("dt", "length_m", "speed"), [(1 / 400, 1.0, 8.0), (0.02, 4.0, 4.0)])
def test_dryden_has_its_sigma_and_correlation_length(dt, length_m, speed):
    """sigma = 1.5 m/s, 3000 correlation times tau = L / V at the physics step and at a coarse
    one: each component's standard deviation is sigma within 6 %; the longitudinal
    autocorrelation at r = L is exp(-1) = 0.368 and the transverse exp(-1) (1 - 1/2) = 0.184,
    within 0.045; L read off where R_u falls to exp(-1) within 12 %. (Over 20 seeds the
    estimates average 0.369 / 0.186 / 0.185 and spread by 2 %, 0.015 and 4 % (1 sigma): the
    tolerances are 3 of those; seed 11 is a 3.5-sigma draw of R_w. A spectral density
    off by pi or 2, tau off by 2, a first-order transverse form or noise not scaled with dt
    fails them.)"""
    sigma = 1.5
    tau = length_m / speed
    n = round(3000 * tau / dt)
    tb = DrydenTurbulence(sigma, length_m, speed, dt, random.Random(1))
    uvw = np.array([tb.step() for _ in range(n)])
    assert np.std(uvw, axis=0) == pytest.approx([sigma] * 3, rel=0.06)
    lag = round(tau / dt)
    assert _autocorr(uvw[:, 0], lag) == pytest.approx(math.exp(-1), abs=0.045)
    for k in (1, 2):
        assert _autocorr(uvw[:, k], lag) == pytest.approx(0.5 * math.exp(-1), abs=0.045)
    u = uvw[:, 0] - uvw[:, 0].mean()
    lags = np.arange(1, 3 * lag)
    r = np.array([np.dot(u[:-k], u[k:]) for k in lags]) / np.dot(u, u)
    l_est = lags[np.argmax(r < math.exp(-1))] * dt * speed
    assert l_est == pytest.approx(length_m, rel=0.12)


def test_gusts_are_one_minus_cosine_at_exponential_intervals():
    g = GustSchedule(3.0, 5.0, 2.0, random.Random(2))
    dt = 0.05
    values = [g.value(k * dt) for k in range(round(20000 / dt))]
    starts = np.array(g.starts[:-1])
    gaps = np.diff(starts) - 2.0  # quiet time between one gust's end and the next start
    assert gaps.min() >= 0.0
    assert np.mean(gaps) == pytest.approx(5.0, rel=0.06)  # ~2800 gaps
    assert np.std(gaps) == pytest.approx(5.0, rel=0.1)  # exponential: std = mean
    assert max(values) == pytest.approx(3.0, abs=0.01) and min(values) == 0.0
    t0 = starts[3]
    g2 = GustSchedule(3.0, 5.0, 2.0, random.Random(2))
    assert g2.value(t0 + 0.5) == pytest.approx(1.5 * (1 - math.cos(math.pi / 2)), abs=1e-9)
    assert g2.value(t0 + 1.0) == pytest.approx(3.0, abs=1e-9)


def test_wind_model_directions_and_seeds():
    dt = 1 / 400
    w = WindModel(sim_params(SIM_WIND_E=3.0, SIM_WIND_GUST=2.0, SIM_WIND_SEED=4), dt)
    samples = [w.step() for _ in range(400 * 60)]
    gust = max(samples, key=lambda v: v[1])
    assert gust == pytest.approx((0.0, 5.0, 0.0), abs=1e-3)  # along the steady wind
    calm = WindModel(sim_params(SIM_WIND_GUST=1.0, SIM_WIND_SEED=4), dt)
    peak = max((calm.step() for _ in range(400 * 60)), key=lambda v: v[0])
    assert peak == pytest.approx((1.0, 0.0, 0.0), abs=1e-3)  # north without a steady wind
    p = sim_params(SIM_WIND_TURB=1.0, SIM_WIND_GUST=1.0, SIM_WIND_SEED=9)
    a, b = WindModel(p, dt), WindModel(p, dt)
    assert [a.step() for _ in range(2000)] == [b.step() for _ in range(2000)]
    c = WindModel(sim_params(SIM_WIND_TURB=1.0, SIM_WIND_GUST=1.0, SIM_WIND_SEED=10), dt)
    assert [a.step() for _ in range(10)] != [c.step() for _ in range(10)]
    free = WindModel(sim_params(SIM_WIND_TURB=1.0), dt)  # seed 0: one drawn, and reported
    assert free.seed > 0
    # the 17-character name of the gust duration is an alias of the declared 16-character one
    from sitl.process import split_params

    assert split_params({"SIM_WIND_GUST_DUR": 3.0})[0]["SIM_WIND_GUSTDUR"] == 3.0


def test_physics_flies_in_the_wind_through_drag():
    """A vehicle in free flight with rotors off drifts with the air: horizontal velocity tends
    to the wind (drag acts on the velocity relative to the air), and without gusts or
    turbulence the plain step runs."""
    p = sim_params(SIM_WIND_N=2.0, SIM_WIND_GUST=1.0, SIM_WIND_GUST_T=1000, SIM_WIND_SEED=1)
    p = sim_params(**{**dict(p), "SIM_GROUND": 0, "SIM_DRAG": 3.0})
    ph = TricopterPhysics(p, RigidBodyState.at(down_m=-100.0))
    assert ph.wind is not None
    for _ in range(400 * 5):  # 5 s: tau = m / drag = 0.5 s, the first gust starts later
        ph.step((0.0,) * 3, (0.0,) * 3)
    assert ph.wind.gusts.start_s > 5.0  # (seed 1)
    assert ph.state.vn_m_s == pytest.approx(2.0, abs=0.02)
    assert TricopterPhysics(sim_params()).wind is None


# ------------------------------------------------------------------ lockstep vehicles


def _fly(tmp_path, params: dict[str, float], script=flight_script, steps=FLIGHT_STEPS):
    udp = free_udp_port()
    argv = [*tiltswarm_argv(), "sitl", "--sysid", "1", "--clock", "lockstep", "--seed", "7"]
    argv += ["--mavlink", f"udpin:127.0.0.1:{udp}", "--log", str(tmp_path)]
    for k, v in params.items():
        argv += ["--param", f"{k}={v}"]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    try:
        run_lockstep_flight(udp, 1, steps, script)
        assert proc.wait(60) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    return tmp_path / "vehicle1.mcap"


@pytest.mark.slow
def test_lockstep_same_wind_seed_same_log_another_seed_another(tmp_path):
    wind = {"SIM_WIND_N": 2.0, "SIM_WIND_TURB": 1.0, "SIM_WIND_GUST": 2.0, "SIM_WIND_GUST_T": 3}
    a = _fly(tmp_path / "a", {**wind, "SIM_WIND_SEED": 5})
    b = _fly(tmp_path / "b", {**wind, "SIM_WIND_SEED": 5})
    c = _fly(tmp_path / "c", {**wind, "SIM_WIND_SEED": 6})
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()
    la, lc = read_flight_log(a), read_flight_log(c)
    assert la.metadata["wind_seed"] == "5" and lc.metadata["wind_seed"] == "6"
    wa = [m.data["wind_ned_m_s"] for m in la.topic("/vehicle/wind")]
    wc = [m.data["wind_ned_m_s"] for m in lc.topic("/vehicle/wind")]
    assert len(wa) == len(wc) > 100 and wa != wc
    sa = [m.data["position_ned_m"] for m in la.topic("/vehicle/state")]
    sc = [m.data["position_ned_m"] for m in lc.topic("/vehicle/state")]
    assert sa != sc  # the flight differs, not only the wind's record


#: Holding-position bound in a steady 3 m/s wind with 2 m/s gusts [m]: drag 0.1 N/(m/s) at
#: 5 m/s needs 0.33 m/s^2, which the boundary layer of the x reaching law (k / BL = 20 / s,
#: lambda = 1.4 / s) gives at about 1.2 cm of error; 4 cm leaves room for the transients.
HOLD_BOUND_M = 0.04


@pytest.mark.slow
def test_vehicle_holds_position_in_steady_wind_with_gusts(tmp_path):

    script = offboard_script(lambda step: (1.0, 1.0, -2.0))
    wind = {"SIM_WIND_N": 3.0, "SIM_WIND_GUST": 2.0, "SIM_WIND_GUST_T": 2.0}
    log = read_flight_log(_fly(tmp_path, {**wind, "SIM_WIND_SEED": 3}, script, 1500))
    w = log.topic("/vehicle/wind")
    t_hold = 10e9  # 4 s into OFFBOARD
    gusts = [m.data["gust_m_s"] for m in w if m.time_ns >= t_hold]
    assert max(gusts) > 1.9 and min(gusts) == 0.0  # gusts came and went while it held
    pos = np.array(
        [m.data["position_ned_m"] for m in log.topic("/vehicle/state") if m.time_ns >= t_hold]
    )
    err = np.abs(pos - [1.0, 1.0, -2.0]).max(axis=0)
    assert np.all(err < HOLD_BOUND_M), err
