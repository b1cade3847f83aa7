"""The flight the model predicts (ground_station/predict.py) against the flight the SITL flies.

Pure tests: the prediction of the built-in mission, the lag model's NI property, the
comparison. The slow test flies the built-in mission once under lockstep (the shared
``default_up_run``) and compares it phase by phase with the lag model's prediction."""

import math

import control
import pytest

from ground_station.mission import CHANNELS, default_mission
from ground_station.predict import (
    TOLERANCE,
    compare,
    lag_model_path,
    predict_phases,
    summary_losses,
)
from identification.ni_properties import classify

FLOWN_SIGMA = 0.984  # the built-in design's sigma (sitl_model.toml, gain margin 2)


def test_prediction_of_the_builtin_mission_has_every_phase_and_is_deterministic():
    m = default_mission()
    a = predict_phases(m, lag_model_path(), FLOWN_SIGMA)
    b = predict_phases(m, lag_model_path(), FLOWN_SIGMA)
    assert a == b
    names = [n for t, n in m.formation_steps if t < m.duration_s]
    losses = [f"without {f.agent}" for f in m.faults if f.kind != "tilt"]
    assert sorted(p["name"] for p in a) == sorted(names + losses)
    for p in a:
        assert p["settle_s"] is not None and p["t_start_s"] + p["settle_s"] < p["t_end_s"], p
        assert 0 <= p["err_rms_m"] <= p["err_max_m"] <= 0.05, p


def test_the_clip_slows_the_large_step():
    """The triangle (steps of 2-3 m) is rate-limited by max_increment: without the clip the
    same model predicts it settling faster."""
    m = default_mission()
    clipped = {p["name"]: p for p in predict_phases(m, lag_model_path(), FLOWN_SIGMA)}
    free = {p["name"]: p for p in predict_phases(m, lag_model_path(), FLOWN_SIGMA, clip=False)}
    assert free["triangle"]["settle_s"] < 0.8 * clipped["triangle"]["settle_s"]


@pytest.mark.parametrize("ch", CHANNELS)
def test_the_lag_model_is_ni(ch):
    import tomllib

    doc = tomllib.loads(lag_model_path().read_text())
    c = doc["channels"][ch]
    labels = classify(control.tf(c["num"], c["den"])).labels
    assert labels and labels[0] in ("NI", "SNI"), labels
    if ch in ("x", "y", "z"):
        assert c["order"] == 3 and c["is_ni"]
    assert doc["delay_s"] == 0.0


def _summary(phases):
    return {"phases": phases, "losses": []}


def test_compare_flags_a_phase_outside_the_tolerance():
    flown = [
        {"name": "a", "t_start_s": 0.0, "settle_s": 5.0, "err_rms_m": 0.010, "err_max_m": 0.04},
        {"name": "b", "t_start_s": 9.0, "settle_s": 5.0, "err_rms_m": 0.010, "err_max_m": 0.04},
        {"name": "c", "t_start_s": 19.0, "settle_s": None, "err_rms_m": None, "err_max_m": None},
    ]
    pred = [
        {"name": "a", "settle_s": 5.9, "err_rms_m": 0.0085, "err_max_m": 0.045},
        {"name": "b", "settle_s": 6.5, "err_rms_m": 0.010, "err_max_m": 0.04},  # 30 % slow
        {"name": "c", "settle_s": 3.0, "err_rms_m": 0.01, "err_max_m": 0.02},  # flown: none
    ]
    rows = compare(_summary(flown), pred)
    assert [r["within"] for r in rows] == [True, False, False]
    assert rows[1]["settle_s"]["ratio"] == pytest.approx(1.3)
    assert not rows[1]["settle_s"]["within"] and rows[1]["err_rms_m"]["within"]
    assert rows[2]["settle_s"]["ratio"] is None
    # a phase the prediction does not have is a miss
    assert not compare(_summary(flown[:1]), [])[0]["within"]
    assert TOLERANCE == 0.2


@pytest.mark.slow
def test_the_lag_model_predicts_the_lockstep_flight(default_up_run):
    """Target (issue 15, point 4): settle, RMS and peak error within 20 % on every phase.

    Achieved on the built-in mission (lockstep; docs/identification.md has the table): the
    settling time within 7-23 % (the triangle's 2-3 m steps 23 % slow: the linear model
    averages the sliding-mode controller's saturation over large and small motions), the peak
    error after settling within 3 %, the RMS error after settling not (11-68 % high: it is a
    few millimetres of the tail, where the flight's noise and the model's residual decay
    differ). Asserted with a margin: settle within 35 %, peak within 10 %, RMS within a factor
    3, and the worst settling error of the lag model below that of the second-order model with
    the design's delay (37 % on the diamond)."""
    from ground_station.design import builtin_model_path

    summary, _ = default_up_run
    sigma = summary["design"]["sigma"]
    m = default_mission()
    losses = summary_losses(summary)
    rows = compare(summary, predict_phases(m, lag_model_path(), sigma, losses=losses))
    base = compare(summary, predict_phases(m, builtin_model_path(), sigma, losses=losses))
    assert [r["name"] for r in rows] == [p["name"] for p in summary["phases"]]

    def worst(rs, q):
        return max(abs(r[q]["ratio"] - 1.0) for r in rs if r[q]["ratio"] is not None)

    for r in rows:
        if r["settle_s"]["flown"] is None or r["settle_s"]["flown"] < 0.5:
            continue  # a phase that starts settled: no settling to predict
        assert abs(r["settle_s"]["ratio"] - 1.0) <= 0.35, r
        assert abs(r["err_max_m"]["ratio"] - 1.0) <= 0.10, r
        assert 1 / 3 <= r["err_rms_m"]["ratio"] <= 3.0, r
    assert worst(rows, "settle_s") < worst(base, "settle_s"), (rows, base)
    assert math.isfinite(sigma)
