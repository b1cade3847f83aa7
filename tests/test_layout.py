"""The ready-made Foxglove layout (ground_station/view/layout.py, docs/viewing.md): the committed
file is what the code builds, names only topics the ground station writes, and is a layout file the
Foxglove app and Lichtblick import."""

from __future__ import annotations

import json

import pytest

from ground_station.mission import default_mission
from ground_station.runtime.station import gs_topics
from ground_station.view.layout import (
    DEFAULT_AGENTS,
    LAYOUT_FILE,
    layout,
    layout_text,
    layout_topics,
)
from ground_station.view.scene import scene_topics


def gs_written(agents) -> set[str]:
    return set(scene_topics(agents)) | set(gs_topics(agents))


def panel_ids(node) -> list[str]:
    """The panel ids of a layout tree (a binary split of ids, or an id)."""
    if isinstance(node, str):
        return [node]
    return panel_ids(node["first"]) + panel_ids(node["second"])


def test_committed_file_is_what_the_code_builds():
    assert tuple(default_mission().sysids) == DEFAULT_AGENTS
    assert LAYOUT_FILE.read_text() == layout_text(list(range(1, 7))), (
        "docs/foxglove/tiltswarm-layout.json is stale: tiltswarm layout"
    )


def test_committed_file_is_a_layout_file():
    doc = json.loads(LAYOUT_FILE.read_text())
    # what Lichtblick's import checks (and the form the Foxglove app exports)
    assert isinstance(doc["configById"], dict)
    assert isinstance(doc["globalVariables"], dict)
    assert isinstance(doc["userNodes"], dict)
    assert isinstance(doc["playbackConfig"]["speed"], float)
    # every panel of the tree, and of each tab, has a config; every config is placed once
    placed = panel_ids(doc["layout"])
    for pid in list(placed):
        if pid.startswith("Tab!"):
            for tab in doc["configById"][pid]["tabs"]:
                placed += panel_ids(tab["layout"])
    assert sorted(placed) == sorted(doc["configById"])
    kinds = {pid.split("!")[0] for pid in placed}
    assert kinds == {"3D", "Plot", "Tab", "RawMessages", "RosOut", "map"}


@pytest.mark.parametrize("agents", [[1, 2, 3, 4, 5, 6], [3], [2, 7, 11]])
def test_every_topic_named_is_written_by_the_ground_station(agents):
    doc = layout(agents)
    named = layout_topics(doc)
    assert named <= gs_written(agents), named - gs_written(agents)
    # message paths start with a topic, then a field of it
    paths = [s["value"] for c in doc["configById"].values() for s in c.get("paths", [])]
    assert {p.split(".", 1)[1] for p in paths} == {"err_m", "sigma", "y[2]"}
    for a in agents:
        assert f"/gs/agent{a}.err_m" in paths
    scene = doc["configById"]["3D!swarm-3d"]
    assert scene["followTf"] in ("map", "ned")
    assert {"/gs/scene", "/gs/tf", "/gs/slots"} <= {
        t for t, s in scene["topics"].items() if s["visible"]
    }
    assert doc["configById"]["RosOut!events"]["topicToRender"] == "/gs/log"
    assert doc["configById"]["map!map"]["followTopic"] in scene_topics(agents)


def test_layout_is_valid_json():
    def no_constant(name):  # NaN, Infinity: not JSON
        raise AssertionError(f"{name} in the layout")

    text = LAYOUT_FILE.read_text()
    assert json.loads(text, parse_constant=no_constant) == layout(DEFAULT_AGENTS)
    with pytest.raises(ValueError):
        layout([])
