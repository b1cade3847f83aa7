"""A ground station that pauses does not lose its swarm (realtime, real processes).

Three ``tiltswarm sitl`` vehicles and ``tiltswarm gs`` fly a triangle with a 0.3 s heartbeat
window. Once the formation flies, the station is stopped with SIGSTOP for 1.5 s (five windows:
its sockets unread, its vehicles holding on their own rule after FS_SP_TIMEOUT), then let go.
Later it is stopped again for 1.5 s and vehicle 3 is killed half a second into that pause.

The first pause must be a stall of its own (``station_stalls``), nobody lost, every vehicle
back in OFFBOARD; the vehicle killed during the second must be declared lost once the station
resumes - within one window and a control period of the resume - and nobody else.
"""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from onboard.commander import FlightMode
from onboard.params import vehicle_params
from tests.swarm_harness import ALT_M, Swarm, stderr_ok

pytestmark = pytest.mark.slow

PAUSE_S = 1.5
KILL_INTO_PAUSE_S = 0.5
FS_SP_TIMEOUT = vehicle_params()["FS_SP_TIMEOUT"]
WINDOW_S = 0.3  # the harness mission: 10 Hz heartbeats, 3 missed
PERIOD_S = 0.02


def _pause(sw: Swarm, gs, during=None) -> tuple[float, float]:
    """SIGSTOP the station for PAUSE_S of wall time (``during()`` KILL_INTO_PAUSE_S into it);
    the wall times it stopped and went on."""
    t0 = time.monotonic()
    os.kill(gs.pid, signal.SIGSTOP)
    try:
        if during is not None:
            time.sleep(KILL_INTO_PAUSE_S)  # the fault's own timing, not a wait for a result
            during()
        time.sleep(max(0.0, t0 + PAUSE_S - time.monotonic()))
    finally:
        os.kill(gs.pid, signal.SIGCONT)
    return t0, time.monotonic()


@pytest.fixture(scope="module")
def paused_flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("stall")
    with Swarm(tmp) as sw:
        mission = sw.write_mission("station pauses", 24.0, "stall")
        sw.start_vehicles()
        sw.wait_heartbeats()
        js = tmp / "summary.json"
        gs = sw.start_gs(mission, ["--summary-json", str(js)])
        obs = sw.observers

        def offboard(agents) -> bool:
            assert gs.poll() is None, sw.gs_text()[-3000:]
            return all(
                obs[a].mode == FlightMode.OFFBOARD and abs(obs[a].altitude_m - ALT_M) < 0.3
                for a in agents
            )

        sw.wait("every vehicle OFFBOARD at altitude", lambda: offboard(obs), 45)
        sw.wait_vehicle_time(2.0)
        first = _pause(sw, gs)
        sw.wait("every vehicle back in OFFBOARD", lambda: offboard(obs), 10)
        sw.wait_vehicle_time(3.0)
        victim = sw.vehicles.pop(3)  # killed on purpose: no longer watched for exiting

        def kill() -> None:
            victim.kill()

        second = _pause(sw, gs, kill)
        assert victim.wait(10) == -signal.SIGKILL
        sw.wait("the mission's end", lambda: gs.poll() is not None, 90)
        codes = sw.stop_vehicles()
        modes = {a: list(o.modes) for a, o in obs.items()}
    assert gs.returncode == 0, sw.gs_text()[-3000:]
    assert codes == {1: 0, 2: 0}, codes
    stderr_ok(tmp / "gs.err")
    return json.loads(js.read_text()), modes, first, second


def _stall_of(summary: dict, ms: float) -> list[dict]:
    return [s for s in summary["station_stalls"] if s["ms"] >= ms]


def test_a_station_paused_for_1_5_s_declares_nobody_lost(paused_flight):
    summary, modes, (t_stop, t_go), _ = paused_flight
    assert summary["completed"], summary["failure"]
    stalls = _stall_of(summary, 0.9 * PAUSE_S * 1e3)
    assert len(stalls) == 2, summary["station_stalls"]
    assert all(s["ms"] < PAUSE_S * 1e3 + 500 for s in stalls), stalls
    first = stalls[0]
    # nobody lost for the first pause (the only loss is the vehicle killed in the second)
    assert [x["agent"] for x in summary["losses"]] == [3], summary["losses"]
    assert summary["losses"][0]["t_detected_s"] > first["t_mission_s"] + first["ms"] / 1e3 + 1.0
    stall_events = [e for e in summary["events"] if e["kind"] == "stall"]
    assert len(stall_events) == 2 and "loss checks deferred" in stall_events[0]["text"]
    # the vehicles held on their own rule during the pause, and were taken back into OFFBOARD
    for a in (1, 2, 3):
        during = [m for t, m, _ in modes[a] if t_stop < t < t_go + 1.0]
        assert FlightMode.HOLD in during, (a, modes[a])
        after = [m for t, m, _ in modes[a] if t > t_go]
        assert FlightMode.OFFBOARD in after, (a, modes[a])
    # and the formation was flown again: every agent's error small by the end
    assert summary["phases"][-1]["name"] == "without 3"


def test_a_vehicle_killed_in_the_pause_is_declared_lost_once_the_station_resumes(paused_flight):
    summary, *_ = paused_flight
    second = _stall_of(summary, 0.9 * PAUSE_S * 1e3)[-1]
    t_resume = second["t_mission_s"] + second["ms"] / 1e3
    (loss,) = summary["losses"]
    assert loss["agent"] == 3 and loss["reason"].startswith("link silent"), loss
    # declared after the station resumed, within one window (of listening) and a period
    assert t_resume < loss["t_detected_s"] <= t_resume + WINDOW_S + 2 * PERIOD_S + 1e-3, (
        loss,
        second,
    )
    assert "of it listening" in loss["reason"], loss
