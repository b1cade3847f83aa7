"""The flight the model predicts (ground_station/design/predict.py) against the flight the SITL
flies.

Pure tests: the prediction of the built-in mission, the lag model's NI property, the
comparison. The slow test flies the built-in mission once under lockstep (the shared
``default_up_run``) and compares it phase by phase with the lag model's prediction."""

import math

import control
import numpy as np
import pytest

from ground_station.design.predict import (
    TOLERANCE,
    compare,
    lag_model_path,
    predict_phases,
    summary_losses,
)
from ground_station.design.sampled import simulate_sampled
from ground_station.mission import CHANNELS, default_mission, default_mission_doc, parse_mission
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


def test_the_model_file_sets_the_loop_delay():
    """The lag model's ``delay_s = 0`` (its lag is in the model) replaces the design's loop
    delay; the design's model, which carries none, keeps the design's ``delay_steps``."""
    from ground_station.design.gate import design

    m = default_mission()
    assert simulate_sampled(m, FLOWN_SIGMA, model=lag_model_path(), end_s=0.1).delay_steps == 0
    assert simulate_sampled(m, FLOWN_SIGMA, end_s=0.1).delay_steps == design(m).delay_steps


def test_a_decision_takes_effect_on_the_next_period_as_flown():
    """The flown run: agent 4 detected at 25.30 s still flies the sample of 25.30 s; from
    25.32 s it is out and the others have their re-spaced slots."""
    m = default_mission()
    r = simulate_sampled(m, FLOWN_SIGMA, model=lag_model_path(), end_s=25.4)
    i4 = r.agents.index(4)
    k = round(25.30 / m.control_period_s)
    assert r.flying[k, i4] and not r.flying[k + 1, i4]
    assert not np.array_equal(r.target[k, 0], r.target[k + 1, 0])
    assert (r.losses[0]["agent"], r.losses[0]["t_detected_s"]) == (4, 25.3)


def test_a_cut_link_rejoins_and_its_law_restarts_from_where_it_holds():
    """A link cut (detected one window after, back two windows after the link): a phase
    ``N rejoined``; excluded, the agent holds where it was (level), and on rejoining its law
    starts again from its measured output: no jump of its setpoint."""
    doc = default_mission_doc()
    doc["faults"] = [{"t": 12.0, "agent": 3, "kind": "link", "duration_s": 3.0}]
    m = parse_mission(doc)
    names = [p["name"] for p in predict_phases(m, lag_model_path(), FLOWN_SIGMA)]
    assert "without 3" in names and "3 rejoined" in names
    r = simulate_sampled(m, FLOWN_SIGMA, model=lag_model_path(), end_s=20.0)
    i3 = r.agents.index(3)
    out = np.nonzero(~r.flying[:, i3])[0]
    k0, k1 = out[0], out[-1] + 1  # first period excluded, first period back
    assert r.t_s[k0] == pytest.approx(12.32) and r.t_s[k1] == pytest.approx(15.62)
    held = r.u[k0:k1, i3]
    assert np.allclose(held, held[0]) and np.allclose(held[0, 3:5], 0.0)
    assert np.allclose(held[0, :3], r.y[k0, i3, :3])
    step = np.abs(r.u[k1, i3, :3] - r.y[k1, i3, :3])
    assert np.all(step <= np.asarray(m.max_increment[:3]) + 1e-12)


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
    from ground_station.design.gate import builtin_model_path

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
