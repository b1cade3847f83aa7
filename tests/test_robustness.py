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

from ground_station.mission import default_mission, mission_doc, parse_mission
from ground_station.robustness import (
    PAPER_DELTA,
    TOLERANT_LAW,
    _design_of,
    build_cases,
    stretch,
    sweep_doc,
    verdict,
)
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
def test_robustness_flies_the_papers_uncertainty_and_unlike_vehicles(tmp_path):
    out = tmp_path / "rb"
    proc = subprocess.run(
        [
            *tiltswarm_argv(),
            "robustness",
            "--cases",
            "nominal,delta-incremental,delta-predictor,unlike",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    doc = json.loads((out / "robustness.json").read_text())
    rows = {r["name"]: r for r in doc["cases"]}
    assert proc.returncode == (0 if doc["all_as_expected"] else 1), proc.stderr
    nominal = rows["nominal"]
    assert nominal["stable"], nominal
    refused = rows["delta-incremental"]
    assert not refused["flown"] and "DC gain" in refused["refused"], refused
    pred = rows["delta-predictor"]
    assert pred["completed"] and pred["settled"] and not pred["diverged"], pred
    assert pred["law"] == TOLERANT_LAW and pred["sigma"] <= pred["sigma_star"]
    # stretched: the phases last long enough for the slower loop to settle
    assert pred["phases"][1]["t_start_s"] > nominal["phases"][1]["t_start_s"]
    unlike = rows["unlike"]
    assert min(unlike["masses_kg"]) == pytest.approx(0.7 * 1.5)
    assert max(unlike["masses_kg"]) == pytest.approx(1.3 * 1.5)
    assert unlike["completed"] and unlike["settled"], unlike
    for key in ("err_rms_m", "err_max_m"):
        assert unlike[key] <= 2.0 * nominal[key], (key, unlike[key], nominal[key])
    assert (out / "robustness_cases.png").stat().st_size > 10_000
