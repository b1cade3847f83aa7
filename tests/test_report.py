"""``tiltswarm report``: a run's summary from its logs alone. Fast tests on small synthetic logs
(written with the real writer and topic schemas), slow ones on a real ``tiltswarm up`` run
(the session's ``default_up_run``): the report's phases and losses are the run's summary."""

import json
import math
import subprocess
from pathlib import Path

import pytest

from ground_station.cli import main
from ground_station.runtime.station import gs_topics
from ground_station.summary import formation_summary, loss_table
from ground_station.view.report import TOUCHDOWN_WINDOW_S, read_logs, report
from tests.sitl_helpers import tiltswarm_cmd
from tiltswarm.flightlog import VEHICLE_TOPICS, FlightLogWriter, read_flight_log

DT = 0.02
T0 = 4.0  # ground-station time of mission t = 0
AGENTS = (1, 2, 3)
STEP_S, LOST_S, REJOIN_S, FAULT_S, END_S = 10.0, 12.3, 15.0, 12.0, 20.0
H = {
    "a": {1: [0.0, 1.0], 2: [1.0, 0.0], 3: [0.0, -1.0]},
    "b": {1: [1.0, 1.0], 2: [-1.0, 0.0], 3: [1.0, -1.0]},
}


def _ns(t_s: float) -> int:
    return round(t_s * 1e9)


def _h(a: int, tm: float) -> list[float]:
    h = list(H["a" if tm < STEP_S else "b"][a])
    if LOST_S <= tm - DT < REJOIN_S and a != 2:  # re-spaced one period after the decision
        h[0] += 0.25
    return [*h, 0.0, 0.0, 0.0, 0.0]


def _truth() -> list[tuple[float, int, float, bool]]:
    """(t_mission, agent, err_m, flying) of every control period."""
    out = []
    for k in range(round(END_S / DT)):
        tm = k * DT
        start = max(t for t in (0.0, STEP_S, LOST_S, REJOIN_S) if t <= tm + 1e-9)
        for a in AGENTS:
            flying = not (a == 2 and LOST_S <= tm < REJOIN_S)
            out.append((tm, a, 0.01 + 0.8 * a * math.exp(-(tm - start) / 0.5), flying))
    return out


def _write_gs(path: Path) -> None:
    with FlightLogWriter(path, gs_topics(AGENTS), metadata={"mission": "synthetic"}) as w:

        def event(tm, kind, text, agent=None):
            w.write(
                "/gs/events",
                _ns(T0 + tm),
                {"t_mission_s": round(tm, 4), "kind": kind, "agent": agent, "text": text},
            )

        w.write(
            "/gs/events",
            _ns(0.02),
            {"t_mission_s": -1.0, "kind": "stage", "agent": None, "text": "configure"},
        )
        event(0.0, "stage", "formation: mission clock starts")
        w.write(
            "/gs/topology",
            _ns(T0),
            {"version": 0, "agents": list(AGENTS), "edges": [], "pinning": {}, "sigma": {}},
        )
        pending = [
            (FAULT_S, "fault", "injected on vehicle 2: link 1 for 3 s", 2),
            (LOST_S, "lost", "link silent: nothing for 0.30 s (window 0.30 s)", 2),
            (REJOIN_S, "rejoined", "healthy for one window", 2),
        ]
        pending += [(5.0 + 0.1 * k, "warning", f"node 1: late {k}", 1) for k in range(20)]
        pending.sort()
        for tm, a, err, flying in _truth():
            while pending and pending[0][0] <= tm + 1e-9:
                t, kind, text, agent = pending.pop(0)
                event(tm if abs(t - tm) < 1e-6 else t, kind, text, agent)
            y = [0.0] * 6
            rec = {"t_mission_s": tm, "y": y, "h": _h(a, tm), "slot": y, "e": y, "u": y}
            w.write(
                f"/gs/agent{a}",
                _ns(T0 + tm),
                {**rec, "sigma": 0.9 if flying else 0.0, "err_m": err, "flying": flying},
            )
            if a == AGENTS[-1] and abs(tm - round(tm)) < 1e-6:
                n = round(tm) * 50
                w.write(
                    "/gs/links",
                    _ns(T0 + tm),
                    {
                        "links": {
                            "mavlink/1/up": {
                                "offered": n,
                                "delivered": n - n // 10,
                                "lost_random": n // 10,
                                "lost_burst": 0,
                                "lost_blackout": 0,
                                "lost_partition": 0,
                                "delayed": 0,
                                "reordered": 0,
                                "delay_sum_s": 0.0,
                                "delay_max_s": 0.0,
                                "lost": n // 10,
                                "loss_pct": 10.0 if n else 0.0,
                                "mean_delay_ms": 0.0,
                            }
                        }
                    },
                )
        event(END_S, "stage", f"land: mission time {END_S:g} s reached")
        event(END_S + 5.0, "stage", "done: every vehicle on the ground")


def _write_vehicle(path: Path, sysid: int) -> None:
    """10 Hz state: on the ground, airborne from 1 s, descending at 0.5 m/s, touchdown at
    T0 + END_S + 2 (the last airborne sample 0.7 m/s); 50 Hz setpoint ages; 1 Hz link stats."""
    clock = [0.0]
    t_td = T0 + END_S + 2.0
    with FlightLogWriter(
        path,
        VEHICLE_TOPICS,
        metadata={"sysid": str(sysid), "clock": "lockstep"},
        flush_interval_s=0.5,
        flush_clock=lambda: clock[0],
    ) as w:
        for k in range(round((t_td + 1.0) / DT)):
            t = k * DT
            clock[0] = t
            if k % 5 == 0:
                ground = t < 1.0 or t >= t_td - 1e-9
                vd = 0.0 if ground else (0.7 if t > t_td - 0.15 else 0.5 if t > t_td - 2 else 0)
                w.write(
                    "/vehicle/state",
                    _ns(t),
                    {
                        "position_ned_m": [0.0, 0.0, 0.0 if ground else -1.0],
                        "velocity_ned_m_s": [0.0, 0.0, vd],
                        "q_wxyz": [1.0, 0.0, 0.0, 0.0],
                        "body_rate_rad_s": [0.0, 0.0, 0.0],
                        "euler_rad": [0.0, 0.0, 0.0],
                        "on_ground": ground,
                    },
                )
            if T0 <= t < T0 + END_S:
                age = 60.0 if k == round((T0 + 5.0) / DT) else 20.0
                w.write("/vehicle/setpoint_rx", _ns(t), {"stamp_ms": round(t * 1e3), "age_ms": age})
            if k % 50 == 0:
                w.write(
                    "/vehicle/link",
                    _ns(t),
                    {
                        "rx_messages": 10 * k,
                        "tx_messages": 20 * k,
                        "bad_frames": 1,
                        "bad_signature": 0,
                        "rejected": 2,
                        "ignored_other_target": 0,
                        "by_reason": {"setpoint_out_of_order": 2},
                    },
                )
            if k == round(0.1 / DT):
                w.write("/vehicle/events", _ns(t), {"kind": "mode", "text": "mode HOLD: armed"})


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("synthetic") / "logs"
    _write_gs(d / "gs.mcap")
    for a in AGENTS:
        _write_vehicle(d / f"vehicle{a}.mcap", a)
    return d


def test_synthetic_run_phases_losses_links_vehicles(synthetic, tmp_path):
    doc = report(synthetic, tmp_path / "r.json", tmp_path / "fig", echo=lambda s: None)
    # the same numbers as the summary's code on the true (unrounded) records
    truth = formation_summary(
        [(t, e, f, a, (0.0, 0.0, 0.0)) for t, a, e, f in _truth()],  # y = slot: no att error
        [(0.0, "formation 1"), (STEP_S, "formation 2")],
        END_S,
        END_S,
        [
            {
                "agent": 2,
                "t_last_heard_s": LOST_S - 0.3,
                "t_detected_s": LOST_S,
                "reason": "link silent: nothing for 0.30 s (window 0.30 s)",
                "t_rejoined_s": REJOIN_S,
            }
        ],
        [(FAULT_S, 2)],
    )
    assert doc["phases"] == truth["phases"]
    assert [p["name"] for p in doc["phases"]] == [
        "formation 1",
        "formation 2",
        "without 2",
        "2 rejoined",
    ]
    assert doc["formation"]["formation_steps_from"].startswith("inferred")
    (loss,) = doc["losses"]
    assert {k: loss[k] for k in truth["losses"][0]} == truth["losses"][0]
    assert loss["t_lost_s"] == FAULT_S and loss["detect_latency_s"] == pytest.approx(0.3)
    assert loss["t_last_heard_s"] == pytest.approx(LOST_S - 0.3)
    assert doc["completed"] and doc["mission_start_s"] == pytest.approx(T0)
    assert doc["event_counts"]["warning"] == 20
    link = doc["gs_links"]["links"]["mavlink/1/up"]
    assert link["offered"] == 19 * 50 and link["loss_pct"] == pytest.approx(10.0)  # the last one
    for a in map(str, AGENTS):
        v = doc["vehicles"][a]
        assert v["log"]["status"] == "complete"
        assert v["link"]["rx_messages"] > 0 and v["link"]["by_reason"]
        sp = v["setpoint_latency"]
        assert sp["median_ms"] == 20.0 and sp["max_ms"] == 60.0 and 20.0 <= sp["p99_ms"] < 60
        (td,) = v["touchdown"]["touchdowns"]
        assert td["t_s"] == pytest.approx(T0 + END_S + 2.0)
        assert td["t_mission_s"] == pytest.approx(END_S + 2.0)  # lockstep: the gs clock
        assert v["touchdown"]["max_abs_vd_m_s"] == pytest.approx(0.7)  # within 0.2 s before
        assert TOUCHDOWN_WINDOW_S == 0.2
        assert v["events"][0]["text"] == "mode HOLD: armed"
    names = {p.name for p in (tmp_path / "fig").iterdir()}
    assert {"trajectories.png", "timeline.png", "mission.json", "links.png", "links.json"} <= names
    assert json.loads((tmp_path / "r.json").read_text())["phases"] == doc["phases"]


def test_truncated_vehicle_log_is_reported_cut_short(synthetic, tmp_path, capsys):
    d = tmp_path / "logs"
    d.mkdir()
    for p in synthetic.iterdir():
        data = p.read_bytes()
        (d / p.name).write_bytes(
            data[: int(0.6 * len(data))] if p.name == "vehicle3.mcap" else data
        )
    cut = read_flight_log(d / "vehicle3.mcap")
    assert not cut.complete and cut.messages  # the premise: a readable, cut-short file
    assert main(["report", str(d), "--json", str(tmp_path / "r.json")]) == 0
    out = capsys.readouterr().out
    doc = json.loads((tmp_path / "r.json").read_text())
    v3 = doc["vehicles"]["3"]
    assert v3["log"]["status"] == "cut short" and v3["log"]["problem"]
    assert v3["log"]["last_time_s"] < doc["vehicles"]["1"]["log"]["last_time_s"]
    assert v3["touchdown"]["airborne_at_end"]
    assert doc["vehicles"]["1"]["log"]["status"] == "complete"
    line = next(ln for ln in out.splitlines() if ln.startswith("vehicle3.mcap"))
    assert "cut short" in line
    assert any("vehicle3.mcap is cut short" in n for n in doc["notes"])
    assert doc["phases"]  # the rest of the report is there


def test_vehicle_logs_only(synthetic, tmp_path):
    d = tmp_path / "logs"
    d.mkdir()
    (d / "vehicle2.mcap").write_bytes((synthetic / "vehicle2.mcap").read_bytes())
    doc = report(d, echo=lambda s: None)
    assert doc["phases"] is None and doc["agents"] == [2]
    assert doc["vehicles"]["2"]["touchdown"]["max_abs_vd_m_s"] == pytest.approx(0.7)
    assert doc["vehicles"]["2"]["events"][0]["t_mission_s"] is None  # no gs clock to refer to
    assert any("no gs.mcap" in n for n in doc["notes"])


@pytest.mark.parametrize("make", [True, False])
def test_empty_or_missing_folder_exits_2_with_one_line(tmp_path, capsys, make):
    d = tmp_path / "nothing"
    if make:
        d.mkdir()
        (d / "notes.txt").write_text("no logs here")
    assert main(["report", str(d)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and str(d) in err[0] and captured.out == ""


def test_loss_t_lost_uses_the_fault_since_the_previous_loss():
    rec = {"reason": "vehicle CRITICAL (failsafe)", "t_rejoined_s": None}
    losses = [
        {**rec, "agent": 2, "t_last_heard_s": 5.3, "t_detected_s": 5.3, "t_rejoined_s": 8.0},
        {**rec, "agent": 2, "t_last_heard_s": 20.3, "t_detected_s": 20.3},
        {**rec, "agent": 3, "t_last_heard_s": 30.0, "t_detected_s": 30.3},
    ]
    rows = loss_table(losses, [(5.0, 2), (20.0, 2), (40.0, 3)], [])
    assert [r["t_lost_s"] for r in rows] == [5.0, 20.0, 30.0]  # 3: the fault came later
    assert [r["detect_latency_s"] for r in rows] == [0.3, 0.3, 0.3]


# ---------------------------------------------------------------- a real run (slow)


@pytest.mark.slow
def test_report_of_the_default_run_is_its_summary(default_up_run, tmp_path):
    summary, log = default_up_run
    texts = []
    doc = report(log, tmp_path / "report.json", tmp_path / "figures", echo=texts.append)
    assert [p["name"] for p in doc["phases"]] == [p["name"] for p in summary["phases"]]
    assert len(doc["losses"]) == len(summary["losses"]) >= 1
    pairs = [
        *zip(doc["phases"], summary["phases"], strict=True),
        *zip(doc["losses"], summary["losses"], strict=True),
    ]
    for mine, theirs in pairs:
        for k, v in theirs.items():  # the same numbers, within the rounding of logged times
            if isinstance(v, float):
                assert mine[k] == pytest.approx(v, abs=2e-4), (k, mine, theirs)
            else:
                assert mine[k] == v, (k, mine, theirs)
    assert doc["completed"] == summary["completed"]
    assert doc["mission_start_s"] == pytest.approx(summary["mission_start_s"], abs=1e-6)
    assert [e["text"] for e in doc["events"]] == [e["text"] for e in summary["events"]]
    assert doc["formation"]["formation_steps_from"] == "the built-in mission"
    assert set(doc["vehicles"]) == {str(a) for a in summary["agents"]}
    for a, v in doc["vehicles"].items():
        assert v["log"]["status"] == "complete", a
        assert v["link"]["rx_messages"] > 100 and v["link"]["tx_messages"] > 100, a
        assert v["setpoint_latency"]["n"] > 100 and v["setpoint_latency"]["median_ms"] > 0, a
        td = v["touchdown"]
        assert td["touchdowns"] and not td["airborne_at_end"], a
        assert 0.05 < td["max_abs_vd_m_s"] < 3.0, a
    for f in ("trajectories.png", "responses.png", "timeline.png", "mission.json"):
        assert (tmp_path / "figures" / f).stat().st_size > 1000
    assert json.loads((tmp_path / "report.json").read_text())["losses"] == doc["losses"]
    assert "formation phases" in texts[0]


@pytest.mark.slow
def test_report_cli_on_the_default_run(default_up_run, tmp_path):
    summary, log = default_up_run
    out = tmp_path / "r.json"
    r = subprocess.run(
        [*tiltswarm_cmd(), "report", str(log), "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    for p in summary["phases"]:
        assert p["name"] in r.stdout
    assert "touchdowns" in r.stdout and "vehicle6.mcap" in r.stdout
    doc = json.loads(out.read_text())
    assert [x["agent"] for x in doc["losses"]] == [x["agent"] for x in summary["losses"]]
    assert read_logs(log).gs is not None
