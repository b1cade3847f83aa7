"""``tiltswarm up`` on real processes under the lockstep clock: six ``tiltswarm sitl``, the
ground station's nodes over zenoh, the supervisor; figures read back from the summary and logs."""

import json
import subprocess
from pathlib import Path

import pytest

from ground_station.mission import load_mission
from tests.conftest import phase, settled, up_cmd, up_run
from tiltswarm.flightlog import read_flight_log

pytestmark = pytest.mark.slow
MISSIONS = Path(__file__).parent / "missions"
SLOT_TOLERANCE_M = 0.05


def _up(tmp_path: Path, *mission: str) -> tuple[dict, Path]:
    return up_run(tmp_path, *mission)


_phase = phase


def _settled(p: dict) -> None:
    settled(p, SLOT_TOLERANCE_M)
    assert p["err_rms_m"] < 0.03, p


def _logs_readable(log: Path, agents) -> None:
    gs = read_flight_log(log / "gs.mcap")
    assert gs.complete, gs.problem
    assert {f"/gs/agent{a}" for a in agents} | {"/gs/topology", "/gs/events"} <= gs.topics
    for a in agents:
        v = read_flight_log(log / f"vehicle{a}.mcap")
        assert len(v.messages) > 1000 and "/vehicle/setpoint" in v.topics, a


@pytest.fixture(scope="module")
def default_run(default_up_run):
    return default_up_run


def test_default_mission_reaches_each_formation(default_run):
    summary, log = default_run
    assert summary["completed"] and summary["agents"] == [1, 2, 3, 4, 5, 6]
    for name in ("diamond", "triangle", "without 4"):
        _settled(_phase(summary, name))
    _logs_readable(log, range(1, 7))
    for f in ("trajectories.png", "responses.png", "timeline.png", "mission.json"):
        assert (log / "figures" / f).stat().st_size > 1000


def test_default_mission_hardware_fault_excludes_agent_4(default_run):
    summary, log = default_run
    (loss,) = summary["losses"]
    assert loss["agent"] == 4 and "EMERGENCY" in loss["reason"]
    assert loss["t_lost_s"] == pytest.approx(25.0, abs=0.03)
    assert loss["t_reformed_s"] - loss["t_detected_s"] <= 10.0
    gs = read_flight_log(log / "gs.mcap")
    topo = [m.data for m in gs.topic("/gs/topology")]
    assert topo[-1]["sigma"]["4"] == 0.0 and all(4 not in e[:2] for e in topo[-1]["edges"])
    assert "lost" in topo[-1]["reason"]
    v4 = read_flight_log(log / "vehicle4.mcap")
    texts = [m.data["text"] for m in v4.topic("/vehicle/events")]
    assert "mode LAND: blind descent" in texts  # it came down by itself
    assert texts[-1] == "disarmed: blind descent finished"


def test_kill_and_link_drop(tmp_path):
    """Scenario: one agent's link blacked out for 3 s (the simulated impairment of its MAVLink
    link, both ways): the vehicle holds, the supervisor excludes it, the others re-form; when the
    link returns it rejoins and the full formation is restored. Then a kill -9."""
    mission = load_mission(MISSIONS / "link_drop_and_kill.toml")
    summary, log = _up(tmp_path, str(MISSIONS / "link_drop_and_kill.toml"))
    assert summary["completed"]
    cut, kill = summary["losses"]
    window = mission.heartbeat_window_s + mission.control_period_s
    # the blackout (22-25 s): excluded within the window, re-admitted once the link is back
    assert cut["agent"] == 2 and cut["reason"].startswith("link silent")
    assert 22.0 - 0.03 <= cut["t_lost_s"] <= 22.0
    assert cut["t_detected_s"] - 22.0 <= window + 1e-6
    assert 25.0 < cut["t_rejoined_s"] <= 25.0 + 2.0
    _settled(_phase(summary, "2 rejoined"))  # the full formation is restored
    v2 = read_flight_log(log / "vehicle2.mcap")
    t0 = summary["mission_start_s"]
    holds = [
        m.time_s - t0
        for m in v2.topic("/vehicle/events")
        if m.data["text"] == "mode HOLD: offboard setpoints lost"
    ]
    assert any(22.0 < t < 25.0 for t in holds), holds  # the vehicle held on its own
    links = read_flight_log(log / "gs.mcap").topic("/gs/links")[-1].data["links"]
    # telemetry down (> 100 messages/s), the ground station's 10 Hz heartbeats up
    for d, rate in (("down", 100), ("up", 10)):
        assert links[f"mavlink/2/{d}"]["lost_blackout"] >= 0.9 * 3.0 * rate, links
        assert links[f"mavlink/2/{d}"]["lost"] == links[f"mavlink/2/{d}"]["lost_blackout"]
    # kill -9: detected within the heartbeat window plus one control period; five re-form
    assert kill["agent"] == 5 and kill["t_lost_s"] == pytest.approx(38.0, abs=0.03)
    assert kill["detect_latency_s"] <= window + 1e-6
    assert kill["t_reformed_s"] - kill["t_detected_s"] <= 10.0
    _settled(_phase(summary, "without 5"))
    assert summary["vehicle_exit_codes"]["5"] == -9
    _logs_readable(log, [1, 2, 3, 4, 6])
    v5 = read_flight_log(log / "vehicle5.mcap")  # killed: readable to within its last second
    assert v5.last_time_s >= summary["mission_start_s"] + kill["t_lost_s"] - 1.0


def test_ctrl_c_lands_every_vehicle_first(tmp_path):
    import signal
    import time

    log = tmp_path / "logs"
    summary = tmp_path / "summary.json"
    proc = subprocess.Popen(
        [*up_cmd(), "--log", str(log), "--no-figures", "--summary-json", str(summary)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while True:  # wait until the formation flies (its first node records are on disk)
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            gs = log / "gs.mcap"
            if gs.exists() and any(m.topic == "/gs/agent1" for m in read_flight_log(gs).messages):
                break
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    s = json.loads(summary.read_text())
    texts = [e["text"] for e in s["events"]]
    assert s["completed"] is False and s["failure"].startswith("interrupted")
    assert (
        "land: interrupted: landing" in texts and texts[-1] == "done: every vehicle on the ground"
    )
    assert all(code == 0 for code in s["vehicle_exit_codes"].values())
    for a in range(1, 7):  # each vehicle landed and disarmed before it was stopped
        ev = [
            m.data["text"]
            for m in read_flight_log(log / f"vehicle{a}.mcap").topic("/vehicle/events")
        ]
        assert "disarmed: landed" in ev, a
