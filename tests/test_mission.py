"""Mission files: the built-in mission, and every bad input named before take-off."""

import copy

import numpy as np
import pytest

from ground_station.mission import (
    MissionError,
    default_mission,
    default_mission_doc,
    load_mission,
    parse_mission,
)


def test_default_mission_is_the_paper_case_on_the_sitl():
    m = default_mission()
    assert m.sysids == [1, 2, 3, 4, 5, 6] and m.law == "incremental"
    assert m.pinning == {1: 1.0}
    assert np.linalg.eigvalsh(m.pinned_laplacian()) == pytest.approx(
        [0.1158, 1.697, 2.283, 4.217, 5.303, 5.385], abs=2e-3
    )
    assert m.reference_at(5.0)[2] == -2.0 and m.reference_at(12.0)[:3] == (-1.0, 2.0, -3.0)
    assert m.offsets_at(12.0)[1][:2] == pytest.approx((0.0, 2.0), abs=1e-12)  # triangle


def _bad(mutate):
    doc = copy.deepcopy(default_mission_doc())
    mutate(doc)
    return doc


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda d: d.update(speed=3), "unknown key 'speed'"),
        (lambda d: d["law"].update(form="magic"), "law.form"),
        (lambda d: d["agents"][2].update(sysid="three"), "agents[2].sysid"),
        (lambda d: d["agents"][1].update(start=[1.0]), "agents[1].start"),
        (lambda d: d["graph"].update(edges=[[1, 2, 1.0]]), "not connected"),
        (lambda d: d["graph"].update(pinning={}), "pinned"),
        (lambda d: d["graph"]["edges"].append([1, 9, 1.0]), "graph.edges"),
        (
            lambda d: d["formation"][1]["offsets"].update({"2": d["formation"][1]["offsets"]["1"]}),
            "agents 1 and 2",
        ),
        (lambda d: d["controller"].pop("psi"), "controller.psi"),
        (lambda d: d["controller"].update(x={"num": [1.0], "den": [1.0, -1.0]}), "not stable"),
        (lambda d: d["reference"][0].update(r=[0, 0, float("nan"), 0, 0, 0]), "reference[0].r[2]"),
    ],
)
def test_bad_missions_are_named(mutate, needle):
    with pytest.raises(MissionError) as err:
        parse_mission(_bad(mutate))
    assert needle in str(err.value)


def test_bad_files(tmp_path):
    with pytest.raises(MissionError, match="no such file"):
        load_mission(tmp_path / "nope.toml")
    p = tmp_path / "broken.toml"
    p.write_text("agents = [ [\n")
    with pytest.raises(MissionError, match="not valid TOML"):
        load_mission(p)
