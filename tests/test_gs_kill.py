"""``kill -9`` of the ground station while the formation flies (realtime, real processes).

Three ``tiltswarm sitl`` vehicles and ``tiltswarm gs`` fly a short triangle; the test watches
each vehicle on a second MAVLink link of its own (it never sends a GCS HEARTBEAT, so it does
not stand in for the ground station) and kills the ground station once the formation flies.
Every vehicle must then hold (setpoints lost after FS_SP_TIMEOUT, then the ground-station
failsafe after FS_GCS_TIMEOUT), land FS_GCS_LAND_T later at LND_SPEED and disarm; its log must
show the failsafe and read back complete after SIGTERM, and the killed station's log must read
back up to about the kill.
"""

from __future__ import annotations

import math
import os
import signal
import time

import pytest

from ground_station.view.report import build_report, read_logs
from onboard.commander import FlightMode
from onboard.params import vehicle_params
from tests.swarm_harness import ALT_M, SLOTS, Swarm, stderr_ok
from tiltswarm.flightlog import read_flight_log

pytestmark = pytest.mark.slow

PARAMS = vehicle_params()
FS_SP_TIMEOUT = PARAMS["FS_SP_TIMEOUT"]
FS_GCS_TIMEOUT = PARAMS["FS_GCS_TIMEOUT"]
FS_GCS_LAND_T = PARAMS["FS_GCS_LAND_T"]
#: mission time of formation flight before the kill (the supervisor runs from 2 s on)
FLY_BEFORE_KILL_S = 2.5


def test_gs_kill_9_every_vehicle_holds_then_lands(tmp_path):
    with Swarm(tmp_path) as sw:
        # the station is killed long before it would land the formation
        mission = sw.write_mission("ground station kill -9", 60.0, "gskill")
        sw.start_vehicles()
        observers = sw.observers
        sw.wait_heartbeats()
        assert all(o.mode == FlightMode.DISARMED for o in observers.values())
        gs = sw.start_gs(mission)

        def formation_flies() -> bool:
            assert gs.poll() is None, sw.gs_text()[-3000:]
            return all(
                o.mode == FlightMode.OFFBOARD and abs(o.altitude_m - ALT_M) < 0.2
                for o in observers.values()
            )

        sw.wait("every vehicle OFFBOARD at altitude", formation_flies, 45)
        t_offboard = min(o.first(FlightMode.OFFBOARD, 0.0) for o in observers.values())
        sw.wait("formation flight", lambda: time.monotonic() - t_offboard >= FLY_BEFORE_KILL_S, 10)
        assert formation_flies()
        t_kill = time.monotonic()
        os.kill(gs.pid, signal.SIGKILL)
        assert gs.wait(10) == -signal.SIGKILL
        sw.wait("every vehicle disarmed", lambda: not any(o.armed for o in observers.values()), 40)
        t_down = time.monotonic()
        codes = sw.stop_vehicles()
    vlog, gslog = sw.vlog, sw.gslog

    assert codes == dict.fromkeys(SLOTS, 0), codes
    stderr_ok(tmp_path / "gs.err")
    report = [f"kill -> all disarmed {t_down - t_kill:.1f} s wall"]
    for a, o in observers.items():
        stderr_ok(tmp_path / f"v{a}.err")
        # wall clock (the observer's link): OFFBOARD -> HOLD -> FAILSAFE -> LAND -> disarmed
        t_hold, t_fs = o.first(FlightMode.HOLD, t_kill), o.first(FlightMode.FAILSAFE, t_kill)
        t_land = o.first(FlightMode.LAND, t_kill)
        assert None not in (t_hold, t_fs, t_land), (a, o.modes)
        assert o.first(FlightMode.FAILSAFE, 0.0) == t_fs  # not before the kill
        assert FS_SP_TIMEOUT - 0.3 < t_hold - t_kill <= FS_SP_TIMEOUT + 0.5, (a, o.modes)
        assert FS_GCS_TIMEOUT - 0.5 < t_fs - t_kill <= FS_GCS_TIMEOUT + 0.5, (a, o.modes)
        modes_after = [m for t, m, _ in o.modes if t >= t_kill]
        assert modes_after[-1] == FlightMode.DISARMED and t_hold < t_fs < t_land, o.modes

        log = read_flight_log(vlog / f"vehicle{a}.mcap")
        assert log.complete, (a, log.problem)
        ev = [(m.time_s, m.data) for m in log.topic("/vehicle/events")]
        t_last_sp = log.topic("/vehicle/setpoint_rx")[-1].time_s  # ~ the kill, vehicle time

        def at(text: str, ev=ev, t_last_sp=t_last_sp, a=a) -> float:
            hit = [t for t, d in ev if d["text"] == text and t >= t_last_sp]
            assert hit, (a, text, [d["text"] for t, d in ev if t >= t_last_sp])
            return hit[0]

        v_hold = at("mode HOLD: offboard setpoints lost")
        v_fs = at("ground station heartbeat lost: holding")
        assert at("mode FAILSAFE: ground station lost") == v_fs
        fs_kind = next(d for t, d in ev if t == v_fs and d["text"].startswith("ground"))
        assert fs_kind["kind"] == "failsafe" and fs_kind["mode"] == "FAILSAFE"
        v_land = at("mode LAND: failsafe: ground station lost")
        v_disarm = at("disarmed: landed")
        hold_delay = v_fs - t_last_sp
        assert FS_GCS_TIMEOUT - 0.3 <= hold_delay <= FS_GCS_TIMEOUT + 0.5, (a, hold_delay)
        assert v_land - v_fs == pytest.approx(FS_GCS_LAND_T, abs=0.05)

        state = [(m.time_s, m.data) for m in log.topic("/vehicle/state")]
        held = [d["position_ned_m"] for t, d in state if v_hold <= t <= v_land]
        p0 = held[0]
        drift = max(math.dist(p, p0) for p in held)
        assert drift < 0.3, (a, drift)
        assert abs(-p0[2] - ALT_M) < 0.3, (a, p0)
        t_ground = next(t for t, d in state if t > v_land and d["on_ground"])
        assert t_ground <= v_disarm
        last = [abs(d["velocity_ned_m_s"][2]) for t, d in state if t_ground - 0.2 <= t < t_ground]
        assert last, (a, t_ground)
        touchdown = max(last)
        assert touchdown <= 0.5, (a, touchdown)
        descent = [d["velocity_ned_m_s"][2] for t, d in state if v_land <= t < t_ground]
        report.append(
            f"vehicle {a}: wall kill->HOLD {t_hold - t_kill:.2f} s, ->FAILSAFE "
            f"{t_fs - t_kill:.2f} s, ->LAND {t_land - t_kill:.2f} s; log: last setpoint->"
            f"FAILSAFE {hold_delay:.3f} s, FAILSAFE->LAND {v_land - v_fs:.3f} s, hold drift "
            f"{drift:.3f} m, descent vd max {max(descent):.3f} m/s, touchdown |vd| "
            f"{touchdown:.3f} m/s, LAND->on ground {t_ground - v_land:.2f} s"
        )

    # tiltswarm report on the vehicles' logs alone tells the same touchdowns
    doc = build_report(read_logs(vlog))
    for a in SLOTS:
        td = doc["vehicles"][str(a)]["touchdown"]
        assert not td["airborne_at_end"] and td["max_abs_vd_m_s"] <= 0.5, (a, td)
        assert doc["vehicles"][str(a)]["log"]["complete"], a
    gs_doc = build_report(read_logs(gslog))  # and on the killed ground station's cut log
    assert gs_doc["completed"] is not True and gs_doc["phases"], gs_doc["notes"]

    gs_log = read_flight_log(gslog / "gs.mcap")  # cut short by the kill
    assert {f"/gs/agent{a}" for a in SLOTS} <= gs_log.topics, gs_log.topics
    for a in SLOTS:  # the formation flew: every node sent setpoints with sigma_i > 0
        assert any(m.data["flying"] and m.data["u"] for m in gs_log.topic(f"/gs/agent{a}")), a
    t_mission_last = max(m.data["t_mission_s"] for m in gs_log.topic("/gs/agent1"))
    t_mission_kill = t_kill - t_offboard  # OFFBOARD is seen just after mission t = 0
    assert t_mission_kill - 1.5 <= t_mission_last <= t_mission_kill + 1.0, (
        t_mission_last,
        t_mission_kill,
    )
    report.append(
        f"gs.mcap: complete {gs_log.complete} ({gs_log.problem}), last /gs/agent1 at mission "
        f"time {t_mission_last:.2f} s, kill at ~{t_mission_kill:.2f} s"
    )
    print("\n".join(report))
