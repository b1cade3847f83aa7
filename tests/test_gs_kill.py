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

import contextlib
import math
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import tomli_w

from ground_station.vehicle_link import VehicleLink
from onboard.commander import FlightMode
from onboard.params import vehicle_params
from sitl.launch import free_tcp_port, free_udp_port, sitl_argv, tiltswarm_argv
from tiltswarm.flightlog import read_flight_log
from tiltswarm.mavlink import mav

pytestmark = pytest.mark.slow

ALT_M = 1.5
#: formation slots (north, east) around the reference, and the take-off points (0.4 m out)
SLOTS = {1: (1.0, 0.0), 2: (-0.5, 0.866), 3: (-0.5, -0.866)}
STARTS = {a: (1.4 * n, 1.4 * e) for a, (n, e) in SLOTS.items()}
OBSERVER_SYSID = 250  # not the ground station's 255: the vehicles reply to it on its own link
PARAMS = vehicle_params()
FS_SP_TIMEOUT = PARAMS["FS_SP_TIMEOUT"]
FS_GCS_TIMEOUT = PARAMS["FS_GCS_TIMEOUT"]
FS_GCS_LAND_T = PARAMS["FS_GCS_LAND_T"]
#: mission time of formation flight before the kill (the supervisor runs from 2 s on)
FLY_BEFORE_KILL_S = 2.5


def _mission(gs_ports: dict[int, int], swarm: str) -> dict:
    k = {"num": [1.0, 3.0], "den": [1.0, 1.0]}
    return {
        "name": "ground station kill -9",
        "swarm": swarm,
        "duration_s": 60.0,  # the station is killed long before it would land the formation
        "law": {"form": "incremental", "sigma": "auto", "gain_margin": 2.0},
        "controller": dict.fromkeys(("x", "y", "z", "phi", "theta", "psi"), k),
        "agents": [
            {"sysid": a, "mavlink": f"udpout:127.0.0.1:{gs_ports[a]}", "start": list(STARTS[a])}
            for a in SLOTS
        ],
        "graph": {"edges": [[1, 2, 1.0], [2, 3, 1.0], [1, 3, 1.0]], "pinning": {"1": 1.0}},
        "reference": [{"t": 0.0, "r": [0.0, 0.0, -ALT_M, 0.0, 0.0, 0.0]}],
        "formation": [
            {
                "t": 0.0,
                "name": "triangle",
                "offsets": {str(a): [n, e, 0.0, 0.0, 0.0, 0.0] for a, (n, e) in SLOTS.items()},
            }
        ],
        "health": {"heartbeat_rate_hz": 10.0, "missed_heartbeats": 3},
    }


@dataclass
class Observer:
    """A passive MAVLink listener on a vehicle's second link: it announces itself with a
    non-GCS HEARTBEAT (the vehicle answers only peers that have talked to it) and records the
    wall time of every mode change it sees."""

    sysid: int
    port: int
    link: VehicleLink = field(init=False)
    modes: list[tuple[float, int, bool]] = field(default_factory=list)  # wall, mode, armed
    _last_beat: float = -math.inf

    def __post_init__(self) -> None:
        self.link = VehicleLink(f"udpout:127.0.0.1:{self.port}", self.sysid, sysid=OBSERVER_SYSID)
        self.link.send_heartbeats = False

    def poll(self) -> None:
        now = time.monotonic()
        if now - self._last_beat >= 0.5:
            self._last_beat = now
            self.link.send(
                mav.MAVLink_heartbeat_message(
                    mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
                )
            )
        self.link.poll()
        hb = self.link.state.latest.get("HEARTBEAT")
        if hb is not None and (
            not self.modes or self.modes[-1][1:] != (hb.custom_mode, self.link.armed)
        ):
            self.modes.append((self.link.state.heartbeat_wall_s, hb.custom_mode, self.link.armed))

    @property
    def mode(self) -> int | None:
        return self.link.mode

    @property
    def armed(self) -> bool:
        return self.link.armed

    @property
    def altitude_m(self) -> float:
        p = self.link.position_ned
        return math.nan if p is None else -p[2]

    def first(self, mode: int, after: float) -> float | None:
        return next((t for t, m, _ in self.modes if m == mode and t >= after), None)


def _stderr_ok(path: Path) -> str:
    text = path.read_text(errors="replace")
    assert "Traceback" not in text, f"{path.name}:\n{text[-3000:]}"
    return text


def test_gs_kill_9_every_vehicle_holds_then_lands(tmp_path):
    gs_ports = {a: free_udp_port() for a in SLOTS}
    obs_ports = {a: free_udp_port() for a in SLOTS}
    zenoh_port = free_tcp_port()
    mission = tmp_path / "mission.toml"
    mission.write_text(tomli_w.dumps(_mission(gs_ports, f"gskill{zenoh_port}")))
    vlog, gslog = tmp_path / "vehicles", tmp_path / "gs"
    files, vehicles, observers = [], {}, {}
    gs = None

    def err_file(name: str):
        f = open(tmp_path / name, "wb")  # noqa: SIM115 (closed in the finally below)
        files.append(f)
        return f

    def poll_all() -> None:
        for o in observers.values():
            o.poll()
        for a, p in vehicles.items():
            assert p.poll() is None, f"vehicle {a} exited: {(tmp_path / f'v{a}.err').read_text()}"

    def wait(what: str, pred, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            poll_all()
            if pred():
                return
            assert time.monotonic() < deadline, f"{what} within {timeout_s} s: " + ", ".join(
                f"{a}: mode {o.mode}, {o.altitude_m:.2f} m" for a, o in observers.items()
            )
            time.sleep(0.01)

    try:
        for a, (n, e) in STARTS.items():
            extra = ["--mavlink", f"udpin:127.0.0.1:{obs_ports[a]}", f"--start={n},{e}"]
            extra += ["--seed", str(a)]
            vehicles[a] = subprocess.Popen(
                sitl_argv(a, gs_ports[a], "realtime", vlog, extra),
                stdout=subprocess.DEVNULL,
                stderr=err_file(f"v{a}.err"),
                start_new_session=True,
            )
            observers[a] = Observer(a, obs_ports[a])
        wait("a HEARTBEAT from every vehicle", lambda: all(o.modes for o in observers.values()), 30)
        assert all(o.mode == FlightMode.DISARMED for o in observers.values())
        gs_argv = [*tiltswarm_argv(), "gs", str(mission), "--log", str(gslog)]
        gs_argv += ["--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}"]
        gs = subprocess.Popen(
            gs_argv,
            stdout=err_file("gs.out"),
            stderr=err_file("gs.err"),
            start_new_session=True,
        )

        def formation_flies() -> bool:
            assert gs.poll() is None, (tmp_path / "gs.err").read_text()[-3000:]
            return all(
                o.mode == FlightMode.OFFBOARD and abs(o.altitude_m - ALT_M) < 0.2
                for o in observers.values()
            )

        wait("every vehicle OFFBOARD at altitude", formation_flies, 45)
        t_offboard = min(o.first(FlightMode.OFFBOARD, 0.0) for o in observers.values())
        wait("formation flight", lambda: time.monotonic() - t_offboard >= FLY_BEFORE_KILL_S, 10)
        assert formation_flies()
        t_kill = time.monotonic()
        os.kill(gs.pid, signal.SIGKILL)
        assert gs.wait(10) == -signal.SIGKILL
        wait("every vehicle disarmed", lambda: not any(o.armed for o in observers.values()), 40)
        t_down = time.monotonic()
        for p in vehicles.values():
            p.send_signal(signal.SIGTERM)
        codes = {a: p.wait(15) for a, p in vehicles.items()}
    finally:
        for p in [*vehicles.values(), gs]:
            if p is not None and p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
        for o in observers.values():
            o.link.close()
        for f in files:
            f.close()

    assert codes == dict.fromkeys(SLOTS, 0), codes
    _stderr_ok(tmp_path / "gs.err")
    report = [f"kill -> all disarmed {t_down - t_kill:.1f} s wall"]
    for a, o in observers.items():
        _stderr_ok(tmp_path / f"v{a}.err")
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
