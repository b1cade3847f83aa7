"""A ready-made Foxglove layout for the ground station's topics (docs/viewing.md): the 3D scene,
the formation error, sigma and altitude, the event log, the map and the topology.

Consumes: the mission's agent ids (the ``/gs/agent<N>`` topics it plots).
Publishes: the layout, built with the Foxglove SDK's :mod:`foxglove.layouts` (:func:`sdk_layout`,
a :class:`foxglove.layouts.Layout`, the form the SDK's embedded viewer takes), and the same
layout as the layout file the Foxglove app and Lichtblick import (:func:`layout`: what
Layouts -> "Import from file..." reads, the form the app exports). The two differ: the file has
``configById`` (panel id -> its config), a ``layout`` tree of binary splits over those ids,
``globalVariables``, ``userNodes`` and ``playbackConfig``, and names some panels otherwise
(``3D``, ``RosOut``, ``map``, ``Tab``); :func:`app_layout` converts. Lichtblick refuses a file
without ``configById``, ``globalVariables`` and ``playbackConfig.speed``.

Every topic named is one the ground station writes to ``gs.mcap`` and serves live
(:func:`ground_station.view.scene.scene_topics`, :func:`ground_station.runtime.station.gs_topics`);
:func:`layout_topics` lists them. The committed file ``docs/foxglove/tiltswarm-layout.json`` is
:func:`layout` of the built-in mission's six agents, written by :func:`write_layout`
(``tiltswarm layout``); tests/test_layout.py holds the two equal.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import foxglove.layouts as fl

#: The built-in mission's agents (ground_station.mission.default_mission).
DEFAULT_AGENTS = (1, 2, 3, 4, 5, 6)
#: The committed layout file.
LAYOUT_FILE = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "tiltswarm-layout.json"

#: Where the 3D camera looks [m, frame ``map``: east, north, up]: the middle of the built-in
#: mission's slots (north -3..2 m, east -2..4 m, 2-3 m up), and from how far [m]: a swarm
#: 10 m across fills the view (45 degree field of view: 12 m high at 15 m).
CAMERA_TARGET_MAP_M = (1.0, -0.5, 2.5)
CAMERA_DISTANCE_M = 16.0
#: Map zoom (slippy-map level): 19 is ~0.2 m a pixel at 47 N, a 10 m swarm ~50 pixels.
MAP_ZOOM = 19

#: The SDK's panel types and the layout file's (the app's panel ids are ``<type>!<name>``).
APP_PANEL_TYPE = {"ThreeDee": "3D", "Log": "RosOut", "Map": "map"}
#: Where the app keeps a panel's own title (Foxglove's key, Lichtblick's).
TITLE_KEYS = ("foxglovePanelTitle", "lichtblickPanelTitle")


def _series(agents: Iterable[int], field: str, unit: str) -> list[fl.PlotSeries]:
    return [
        fl.PlotSeries(
            value=f"/gs/agent{a}.{field}",
            label=f"agent {a} {unit}".rstrip(),
            timestamp_method="receiveTime",
            enabled=True,
        )
        for a in agents
    ]


def _plot(title: str, series: list[fl.PlotSeries], y_label: str, y_min=None) -> fl.PlotPanel:
    return fl.PlotPanel(
        title=title,
        config=fl.PlotConfig(
            paths=series,
            show_legend=True,
            legend_display="floating",
            is_synced=True,
            x_axis_val="timestamp",
            y_axis_label=y_label,
            min_y_value=y_min,
        ),
    )


def _scene() -> fl.ThreeDeePanel:
    """The swarm in 3D: frame ``map`` (z up), the scene, the slots' and the reference's poses,
    a 1 m grid on the ground."""
    return fl.ThreeDeePanel(
        title="swarm (3D)",
        config=fl.ThreeDeeConfig(
            follow_tf="map",
            camera_state=fl.ThreeDeeCameraState(
                distance=CAMERA_DISTANCE_M,
                perspective=True,
                phi=55.0,
                theta_offset=45.0,
                target=(0.0, 0.0, 0.0),
                target_offset=CAMERA_TARGET_MAP_M,
                target_orientation=(0.0, 0.0, 0.0, 1.0),
                fovy=45.0,
                near=0.1,
                far=5000.0,
            ),
            scene=fl.BaseRendererSceneSettings(
                transforms=fl.BaseRendererTransforms(show_label=False, axis_size=0.25),
            ),
            topics={
                "/gs/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/gs/tf": fl.BaseRendererBaseSettings(visible=True),
                "/gs/slots": fl.BaseRendererPosesTopicSettings(
                    visible=True, type="axis", axis_scale=0.25
                ),
                "/gs/reference_pose": fl.BaseRendererPosesTopicSettings(
                    visible=True, type="axis", axis_scale=0.5
                ),
            },
            layers={
                "grid": fl.BaseRendererGridLayerSettings(
                    visible=True,
                    instance_id="grid",
                    label="ground, 1 m squares",
                    frame_id="map",
                    size=20.0,
                    divisions=20,
                    line_width=1.0,
                    color="#248eff",
                    position=(0.0, 0.0, 0.0),
                    rotation=(0.0, 0.0, 0.0),
                    order=1,
                ),
            },
        ),
    )


def sdk_layout(agents: Iterable[int] = DEFAULT_AGENTS) -> fl.Layout:
    """The layout in the SDK's form: the 3D scene on the left; on the right the formation
    error, then sigma / altitude / topology in tabs, then the event log beside the map."""
    agents = sorted(agents)
    if not agents:
        raise ValueError("a layout needs at least one agent")
    error = _plot(
        "formation error", _series(agents, "err_m", "[m]"), "distance from slot [m]", y_min=0
    )
    sigma = _plot("sigma", _series(agents, "sigma", ""), "sigma_i [1]", y_min=0)
    # NED: y[2] is down, so the plot's line is the altitude below zero
    down = _plot("z (down)", _series(agents, "y[2]", "[m]"), "z, down [m] (NED)")
    topology = fl.RawMessagesPanel(
        title="topology", config=fl.RawMessagesConfig(topic_path="/gs/topology", expansion="all")
    )
    events = fl.LogPanel(
        title="events",
        config=fl.LogConfig(
            topic_to_render="/gs/log", search_terms=[], min_log_level=1, show_name=True
        ),
    )
    where = fl.MapPanel(
        title="map",
        config=fl.MapConfig(
            layer="map",
            zoom_level=MAP_ZOOM,
            follow_topic=f"/gs/agent{agents[0]}/fix",
            disabled_topics=[],
        ),
    )
    tabs = fl.TabContainer(
        selected_tab_index=0,
        tabs=[
            fl.TabItem(title="sigma", content=sigma),
            fl.TabItem(title="z", content=down),
            fl.TabItem(title="topology", content=topology),
        ],
    )
    right = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(proportion=1, content=error),
            fl.SplitItem(proportion=1, content=tabs),
            fl.SplitItem(
                proportion=1,
                content=fl.SplitContainer(
                    direction="row",
                    items=[
                        fl.SplitItem(proportion=1, content=events),
                        fl.SplitItem(proportion=1, content=where),
                    ],
                ),
            ),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[
                fl.SplitItem(proportion=11, content=_scene()),
                fl.SplitItem(proportion=9, content=right),
            ],
        )
    )


def app_layout(sdk: fl.Layout) -> dict:
    """The layout file the Foxglove app and Lichtblick import, from the SDK's form (the
    ``to_json()`` of :class:`foxglove.layouts.Layout`): panels keyed ``<type>!<name>``
    (deterministic names, so the file does not change from run to run), splits of n items as
    nested pairs, tab containers as ``Tab`` panels."""
    doc = json.loads(sdk.to_json())
    config_by_id: dict[str, dict] = {}
    used: dict[str, int] = {}

    def panel_id(kind: str, title: str | None) -> str:
        words = "".join(c if c.isalnum() else " " for c in (title or kind).lower()).split()
        name = "-".join(words)
        used[name] = used.get(name, 0) + 1
        suffix = "" if used[name] == 1 else f"-{used[name]}"
        return f"{kind}!{name}{suffix}"

    def node(content: dict):
        kind = content["type"]
        if kind == "split":
            items = content["items"]
            if len(items) == 1:
                return node(items[0]["content"])
            first, rest = items[0], items[1:]
            share = first["proportion"] / sum(i["proportion"] for i in items)
            return {
                "first": node(first["content"]),
                "second": node({**content, "items": rest}),
                "direction": content["direction"],
                "splitPercentage": round(100.0 * share, 3),
            }
        if kind == "tabs":
            pid = panel_id("Tab", "tabs")
            config_by_id[pid] = {
                "activeTabIdx": content["selectedTabIndex"],
                "tabs": [
                    {"title": t["title"], "layout": node(t["content"])} for t in content["tabs"]
                ],
            }
            return pid
        if kind == "panel":
            ptype = APP_PANEL_TYPE.get(content["panelType"], content["panelType"])
            pid = panel_id(ptype, content.get("title"))
            config = dict(content.get("config") or {})
            if content.get("title"):
                config.update(dict.fromkeys(TITLE_KEYS, content["title"]))
            config_by_id[pid] = config
            return pid
        raise ValueError(f"layout: no app form for a {kind!r} container")

    tree = node(doc["content"])
    return {
        "configById": config_by_id,
        "globalVariables": doc.get("variables") or {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": tree,
    }


def layout(agents: Iterable[int] = DEFAULT_AGENTS) -> dict:
    """The layout file (``json.dumps`` it, or :func:`write_layout`) for the mission's agents."""
    return app_layout(sdk_layout(agents))


def layout_text(agents: Iterable[int] = DEFAULT_AGENTS) -> str:
    """:func:`layout` as the committed file's text (2-space indent, keys in order, newline)."""
    return json.dumps(layout(agents), indent=2, allow_nan=False) + "\n"


def write_layout(path: Path | str = LAYOUT_FILE, agents: Iterable[int] = DEFAULT_AGENTS) -> Path:
    """Write :func:`layout_text` to ``path`` (its folder made if need be)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(layout_text(agents))
    return path


def layout_topics(doc: dict) -> set[str]:
    """Every topic a layout file (:func:`layout`) names: the 3D panel's topics and its
    location-fix topic, each plot series' message path up to its first ``.``, the log's, the
    map's and the raw-messages panel's topics."""
    topics: set[str] = set()

    def path_topic(p: str) -> str:
        return p.split(".", 1)[0]

    def visit(config: dict) -> None:
        topics.update(config.get("topics", {}))
        for key in ("locationFixTopic", "topicToRender", "followTopic"):
            if config.get(key):
                topics.add(config[key])
        topics.update(config.get("disabledTopics", []))
        for s in config.get("paths", []):
            topics.add(path_topic(s["value"]))
        if config.get("topicPath"):
            topics.add(path_topic(config["topicPath"]))

    for config in doc["configById"].values():
        visit(config)
    return topics
