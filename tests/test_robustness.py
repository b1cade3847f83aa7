"""``tiltswarm robustness``: the cases it builds from a mission, and the flights of issue 15.

The slow test flies, through the command itself (each case a ``tiltswarm up --clock lockstep``
subprocess), the built-in mission nominal, with the paper's delta = 1/(s^2+s+1) on every channel
under the incremental law (the design gate must refuse it and name the reason) and under the
predictor law (certified: it must complete and settle), and with masses 0.7x-1.3x across the
agents in a 3 m/s gusting wind (it must complete within twice the nominal errors).
"""

from __future__ import annotations

import json
import subprocess

import pytest

from ground_station.design.robustness import (
    PAPER_DELTA,
    TOLERANT_LAW,
    _design_of,
    build_cases,
    stretch,
    sweep_doc,
    verdict,
)
from ground_station.mission import default_mission, mission_doc, parse_mission, write_mission
from sitl.launch import tiltswarm_argv


@pytest.fixture(scope="module")
def doc():
    return mission_doc(default_mission())


@pytest.fixture(scope="module")
def cases(doc):
    return {c.name: c for c in build_cases(doc, ["delta-incremental"])}


@pytest.fixture(scope="module")
def sweep(doc):
    return build_cases(doc, ["sweep-nominal"])


def test_uncertainty_cases_put_the_papers_delta_on_every_channel_of_every_agent(cases):
    for name, law in (("delta-incremental", "incremental"),):
        c = cases[name]
        assert c.doc["law"]["form"] == law
        (unc,) = c.doc["uncertainty"]
        assert unc["agents"] == "all" and unc["channels"] == "all" and unc["kind"] == "input"
        assert unc["num"] == PAPER_DELTA["num"] and unc["den"] == PAPER_DELTA["den"]
        m = parse_mission(c.doc)
        assert {(u.kind, tuple(u.den)) for u in m.uncertainty} == {("input", (1.0, 1.0, 1.0))}


def test_the_gate_refuses_the_incremental_law_under_the_delta_and_names_why(cases):
    d, why = _design_of(cases["delta-incremental"].doc)
    assert d is None
    assert "DC gain" in why and "incremental" in why


def test_stretch_scales_every_time_of_the_mission(doc):
    st = stretch(doc, 2.5)
    assert st["duration_s"] == pytest.approx(2.5 * doc["duration_s"])
    for key in ("formation", "reference", "faults"):
        assert [x["t"] for x in st[key]] == pytest.approx([2.5 * x["t"] for x in doc[key]])
    assert [f["name"] for f in st["formation"]] == [f["name"] for f in doc["formation"]]
    parse_mission(st)


def test_sweeps_cross_sigma_star_and_force_only_above_it(sweep):
    for group in ("sweep-nominal",):
        pts = [c for c in sweep if c.group == group]
        assert len(pts) >= 6
        below = [c for c in pts if c.sigma_factor < 1 and c.sigma_basis == "discrete"]
        above = [c for c in pts if c.sigma_factor > 1 and c.sigma_basis == "discrete"]
        assert below and above
        assert not any(c.doc["law"]["force"] for c in below)
        assert all(c.doc["law"]["force"] for c in above)
        d, _ = _design_of(above[0].doc)
        assert d is not None and d.sigma > d.sigma_star  # forced: flown anyway, with a warning


def test_sweep_mission_is_the_first_two_formations_without_faults(doc):
    s = sweep_doc(doc)
    assert [f["name"] for f in s["formation"]] == [f["name"] for f in doc["formation"][:2]]
    assert "faults" not in s
    parse_mission(s)


def test_verdicts():
    assert verdict({"expect": "refused", "flown": False}) == (True, "refused")
    assert verdict({"expect": "completes", "flown": False}) == (False, "refused")
    ok = {"expect": "completes", "flown": True, "stable": True, "diverged": None}
    assert verdict(ok) == (True, "stable")
    assert verdict({**ok, "stable": False}) == (False, "unsettled")
    assert verdict({**ok, "expect": "either", "diverged": {"t_s": 3}}) == (True, "diverged")
    slow = {**ok, "expect": "flies", "stable": False, "completed": True}
    assert verdict(slow) == (True, "unsettled")
    assert verdict({**slow, "diverged": {"t_s": 3}}) == (False, "diverged")


@pytest.mark.slow
def test_robustness_refuses_the_incremental_law_under_the_delta_and_flies_unlike_vehicles(
    tmp_path, default_up_run
):
    """Through the command: the gate refuses the incremental law under the paper's delta and
    names why; masses 0.7x-1.3x in a 3 m/s gusting wind complete within twice the errors of
    the nominal built-in mission (the session's shared lockstep run)."""
    nominal, _ = default_up_run
    out = tmp_path / "rb"
    proc = subprocess.run(
        [*tiltswarm_argv(), "robustness", "--cases", "delta-incremental,unlike", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = {r["name"]: r for r in json.loads((out / "robustness.json").read_text())["cases"]}
    refused = rows["delta-incremental"]
    assert not refused["flown"] and "DC gain" in refused["refused"], refused
    unlike = rows["unlike"]
    assert min(unlike["masses_kg"]) == pytest.approx(0.7 * 1.5)
    assert max(unlike["masses_kg"]) == pytest.approx(1.3 * 1.5)
    assert unlike["completed"] and unlike["settled"], unlike
    for key in ("err_rms_m", "err_max_m"):
        worst = max(p[key] for p in nominal["phases"] if p[key] is not None)
        assert unlike[key] <= 2.0 * worst, (key, unlike[key], worst)
    assert (out / "robustness_cases.png").stat().st_size > 10_000


@pytest.mark.slow
def test_the_predictor_law_flies_the_papers_delta_and_settles(tmp_path, doc):
    """The paper's delta on every channel of every vehicle (applied on board), the predictor
    law at the certified sigma*/2, the built-in mission's first two formations stretched as
    the robustness case stretches them: it completes, settles the triangle in the 5 cm band,
    never trips the divergence hold, and its worst error per phase stays near the linear
    prediction's. (The first phase also walks every setpoint from y to y/2: it is the whole
    mission's ``delta-predictor`` case, ``docs/robustness.md``, that shows it settle later.)"""
    from ground_station.design.predict import predict_phases
    from tests.conftest import up_out

    (case,) = build_cases(doc, ["delta-predictor"])
    short = sweep_doc(case.doc)
    short["duration_s"] = short["formation"][1]["t"] + 40.0  # the triangle settles in ~27 s
    m = parse_mission(short)
    path = write_mission(m, tmp_path / "delta_predictor.toml")
    summary, _, _ = up_out(tmp_path, str(path))
    assert summary["completed"] and not summary.get("diverged"), summary["failure"]
    design = summary["design"]
    assert design["law"] == TOLERANT_LAW and not design["forced"]
    assert 0 < design["sigma"] <= design["sigma_star"]
    triangle = summary["phases"][1]
    assert triangle["settle_s"] is not None, triangle
    pred = {p["name"]: p for p in predict_phases(m)}
    for p in summary["phases"]:
        bound = 1.5 * pred[p["name"]]["err_max_during_m"] + 0.6
        assert p["err_max_during_m"] < bound, (p, pred[p["name"]])
