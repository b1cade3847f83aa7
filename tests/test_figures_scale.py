"""Mission figures that scale (issue 16): up to eight agents a line and a legend entry per
agent, the legends outside the axes; above, the responses and the timeline show the spread
across agents (median, bands, worst agent) and ``mission.json`` holds it per time sample. Fast:
small synthetic ``gs.mcap`` logs written with the project's writer and topic schemas."""

import json
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from ground_station.runtime.station import gs_topics
from ground_station.view.figures import (
    SPREAD_ABOVE,
    mission_figures,
    response_figure,
    series,
    spread,
    timeline_figure,
    trajectory_figure,
)
from ground_station.view.report import report
from tiltswarm.flightlog import FlightLogWriter

DT = 0.02  # control period [s]
END_S = 6.0
WORST = 7  # the agent that flies worst (three times the others' error)
LOST = 3  # not flying from LOST_FROM_S on
LOST_FROM_S = 4.0
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _error(a: int, t: float) -> np.ndarray:
    """Agent ``a``'s output error at mission time ``t`` [m, rad] (6,): a decaying oscillation,
    its phase and size by agent."""
    size = 3.0 if a == WORST else 1.0 + 0.01 * a
    decay = 0.5 * size * math.exp(-t / 1.5) * math.cos(2.0 * t + 0.3 * a)
    return np.array([decay, -decay, 0.1 * decay, 0.01 * decay, -0.01 * decay, 0.005 * decay])


def _slot(a: int, n: int) -> np.ndarray:
    ang = 2 * math.pi * (a - 1) / n
    return np.array([3.0 * math.cos(ang), 3.0 * math.sin(ang), -2.0, 0.0, 0.0, 0.0])


def _gs_log(path, n: int):
    """A ``gs.mcap`` of ``n`` agents on a ring of 3 m, ``END_S`` of mission time at ``DT``;
    agent ``LOST`` stops flying at ``LOST_FROM_S`` when it exists."""
    agents = list(range(1, n + 1))
    with FlightLogWriter(path, gs_topics(agents), metadata={"mission": f"ring of {n}"}) as w:
        for k in range(round(END_S / DT) + 1):
            t = k * DT
            for a in agents:
                slot = _slot(a, n)
                e = _error(a, t)
                flying = not (a == LOST and t >= LOST_FROM_S)
                w.write(
                    f"/gs/agent{a}",
                    round(t * 1e9),
                    {
                        "t_mission_s": t,
                        "y": (slot + e).tolist(),
                        "h": [*slot[:2].tolist(), 0.0, 0.0, 0.0, 0.0],
                        "slot": slot.tolist(),
                        "e": e.tolist(),
                        "u": None,
                        "sigma": 1.0 if flying else 0.0,
                        "err_m": float(np.linalg.norm(e[:3])),
                        "flying": flying,
                    },
                )
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("gs")
    return {n: _gs_log(d / f"gs{n}.mcap", n) for n in (4, 24)}


def _assert_png(path):
    raw = path.read_bytes()
    assert raw[:8] == PNG_MAGIC, path
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200, (path, img.shape)


def _outside(legend, axes) -> bool:
    """The legend's box overlaps none of the axes' boxes (display coordinates, drawn)."""
    fig = legend.figure
    fig.canvas.draw()
    box = legend.get_window_extent()
    return not any(box.overlaps(ax.get_window_extent()) for ax in axes)


def test_24_agents_draw_the_spread_and_json_holds_it_per_sample(logs, tmp_path):
    assert SPREAD_ABOVE == 8  # more agents than this: the spread (the threshold)
    written = mission_figures(logs[24], tmp_path, {"phases": [], "losses": []})
    names = {p.name for p in written}
    assert names == {"trajectories.png", "responses.png", "timeline.png", "mission.json"}
    for p in written:
        if p.suffix == ".png":
            _assert_png(p)
    doc = json.loads((tmp_path / "mission.json").read_text())
    figs = doc["figures"]
    resp = figs["responses.png"]
    assert resp["form"] == "spread"
    assert "agents" not in resp and "numbers" not in resp  # no per-agent series
    t = resp["t_s"]
    assert len(t) == round(END_S * 10) + 1 and t[0] == 0.0 and t[-1] == END_S
    for ch, sp in resp["channels"].items():
        assert set(sp) >= {"median", "p10", "p90", "min", "max", "worst", "worst_agent", "n"}, ch
        assert all(len(sp[k]) == len(t) for k in ("median", "worst", "worst_agent", "n")), ch
        assert sp["worst_rms_agent"] == WORST, ch
        assert set(sp) & {str(a) for a in range(1, 25)} == set(), ch
    # the numbers are the spread of the logged errors: sample 1 s (every agent flying)
    k = t.index(1.0)
    x = resp["channels"]["x"]
    ex = np.array([_error(a, 1.0)[0] for a in range(1, 25)])
    assert x["median"][k] == pytest.approx(np.median(ex), abs=1e-6)
    assert x["p10"][k] == pytest.approx(np.percentile(ex, 10), abs=1e-6)
    assert x["min"][k] == pytest.approx(ex.min(), abs=1e-6)
    assert x["max"][k] == pytest.approx(ex.max(), abs=1e-6)
    assert abs(x["worst"][k]) == pytest.approx(np.abs(ex).max(), abs=1e-6)
    assert x["worst_agent"][k] == 1 + int(np.argmax(np.abs(ex))) and x["n"][k] == 24
    # a sample after agent LOST stopped flying: it is not counted
    k5 = t.index(5.0)
    assert x["n"][k5] == 23
    assert all(w != LOST for w in x["worst_agent"][k5:])
    tl = figs["timeline.png"]
    assert tl["form"] == "spread" and tl["err_m"]["worst_rms_agent"] == WORST
    assert tl["err_m"]["max"][k] == pytest.approx(
        max(np.linalg.norm(_error(a, 1.0)[:3]) for a in range(1, 25)), abs=1e-6
    )
    tr = figs["trajectories.png"]
    assert tr["form"] == "labelled" and tr["legend"] == "none"
    assert set(tr["final_north_east_m"]) == {str(a) for a in range(1, 25)}
    # the trajectory numbers stay per agent
    assert set(doc["agents"]) == {str(a) for a in range(1, 25)}


def test_24_agents_figures_have_no_legend_over_the_data(logs):
    s = series(logs[24])
    fig, _ = trajectory_figure(s, [])
    assert fig.axes[0].get_legend() is None and not fig.legends
    ids = {t.get_text() for t in fig.axes[0].texts}
    assert ids == {str(a) for a in range(1, 25)}  # every agent's id at its final position
    plt.close(fig)
    fig, _ = response_figure(s)
    assert all(ax.get_legend() is None for ax in fig.axes)
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == [
        "min-max",
        "10-90 %",
        "median",
        "worst agent (largest RMS)",
    ]
    assert _outside(legend, fig.axes)
    plt.close(fig)
    fig, _ = timeline_figure(s, {})
    legend = fig.axes[0].get_legend()
    texts = [t.get_text() for t in legend.get_texts()]
    assert f"worst agent {WORST} (largest RMS)" in texts and len(texts) == 5
    assert _outside(legend, fig.axes)
    plt.close(fig)


def test_4_agents_keep_a_line_per_agent_with_the_legends_outside(logs, tmp_path):
    written = mission_figures(logs[4], tmp_path, {"phases": [], "losses": []})
    for p in written:
        if p.suffix == ".png":
            _assert_png(p)
    figs = json.loads((tmp_path / "mission.json").read_text())["figures"]
    assert figs["responses.png"]["form"] == "per_agent"
    assert figs["timeline.png"]["form"] == "per_agent"
    tr = figs["trajectories.png"]
    assert tr["form"] == "legend" and tr["legend"] == "outside"
    assert tr["final_north_east_m"]["2"] == pytest.approx(
        list((_slot(2, 4) + _error(2, END_S))[:2])
    )
    s = series(logs[4])
    fig, _ = trajectory_figure(s, [{"t_end_s": 3.0}])
    legend = fig.axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == [f"agent {a}" for a in range(1, 5)]
    assert _outside(legend, fig.axes)
    plt.close(fig)
    fig, _ = response_figure(s)
    (legend,) = fig.legends
    assert len(legend.get_texts()) == 4 and _outside(legend, fig.axes)
    assert len(fig.axes[0].lines) == 2 * 4  # output and slot of every agent
    plt.close(fig)


def test_spread_counts_only_agents_with_a_value():
    v = np.array([[1.0, np.nan, -5.0], [2.0, np.nan, np.nan], [4.0, np.nan, 1.0]])
    sp = spread(v, [10, 20, 30])
    assert sp["median"][0] == 2.0 and sp["min"][0] == 1.0 and sp["max"][0] == 4.0
    assert sp["worst"][0] == 4.0 and math.isnan(sp["worst"][1]) and sp["worst"][2] == -5.0
    assert sp["worst_agent"] == [30, None, 10] and sp["n"] == [3, 0, 2]
    assert sp["worst_rms_agent"] == 10  # RMS 3.6 over its two values


def test_report_draws_the_same_spread_figures(logs, tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    (d / "gs.mcap").write_bytes(logs[24].read_bytes())
    doc = report(d, figures_dir=tmp_path / "fig", echo=lambda *_: None)
    assert {p.rsplit("/", 1)[-1] for p in doc["figures"]} >= {"responses.png", "mission.json"}
    figs = json.loads((tmp_path / "fig" / "mission.json").read_text())["figures"]
    assert figs["responses.png"]["form"] == "spread"
    assert figs["timeline.png"]["form"] == "spread"
    _assert_png(tmp_path / "fig" / "responses.png")
