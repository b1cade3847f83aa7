"""MAVLink 2 signing for the swarm (realtime, real processes): a ground station without the key
cannot arm, move or disarm any vehicle; the one with the key flies the mission.

Three ``tiltswarm sitl`` vehicles sign with the same key (vehicle 1 has it from
``TILTSWARM_SIGNING_KEY``, the others from ``--signing-key``) and refuse every frame without a
valid signature. Besides ``tiltswarm gs``, *strangers* talk to each vehicle on the ground
station's own port, as a stock GCS would: one without a key, one with the wrong key. They read
everything the vehicle sends (the one with the wrong key accepts frames it cannot verify), so a
COMMAND_ACK meant for them would not go unseen, and send volleys of every command that could
hurt: GCS HEARTBEAT, ARM (also forced, param2 = 21196), TAKEOFF, SET_MODE (HOLD, LAND,
OFFBOARD, TAKEOFF), far-away offboard setpoints, LAND, forced DISARM (COMMAND_LONG and
COMMAND_INT) and a rotor failure injection. A passive observer with the key watches each
vehicle on a second link of its own.

Every scenario also checks that no process crashed, that every MCAP log reads back complete and
that every refused frame was counted (``bad_signature`` in the vehicle's ``/vehicle/link``).

Two attacks that got through once, one vehicle each, no ``gs``: a wrong key with the ground
station's address and a later signing timestamp no longer locks the ground station out
(pymavlink recorded the stream timestamp before it checked the signature: tiltswarm.mavlink
keeps it only on a good signature), and frames from more than 16 addresses no longer push the
ground station out of the vehicle's peer list (a peer is taken only once a frame is accepted).
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import dataclass, field

import pytest

from ground_station.runtime.vehicle_link import GCS_SYSID, VehicleLink
from ground_station.view.report import build_report, read_logs
from onboard.commander import FlightMode
from tests.sitl_helpers import Sitl
from tests.swarm_harness import ALT_M, SLOTS, Swarm, stderr_ok
from tiltswarm.flightlog import read_flight_log
from tiltswarm.mavlink import mav

pytestmark = pytest.mark.slow

KEY = bytes(range(7, 39))
WRONG_KEY = bytes(range(100, 132))
#: the flown mission: one formation, then the ground station lands everyone
DURATION_S = 10.0
#: a stranger's volley of frames at each vehicle, every VOLLEY_PERIOD_S of wall time
VOLLEY_PERIOD_S = 0.05
FORCE = 21196.0
#: COMMAND_INT param1-4, x, y, z of a forced disarm
FORCED_INT = (0.0, FORCE, 0.0, 0.0, 0, 0, 0.0)
#: modes a stranger asks for in turn
STRANGER_MODES = (FlightMode.HOLD, FlightMode.LAND, FlightMode.OFFBOARD, FlightMode.TAKEOFF)


def _vehicle_key_args(a: int) -> list[str]:
    return [] if a == 1 else ["--signing-key", KEY.hex()]


def _vehicle_key_env(a: int) -> dict[str, str] | None:
    return {"TILTSWARM_SIGNING_KEY": KEY.hex()} if a == 1 else None


@dataclass
class Stranger:
    """A MAVLink peer on vehicle ``target``'s ground-station port that is not the ground
    station: no key, or the wrong one."""

    target: int
    port: int
    sysid: int
    key: bytes | None
    link: VehicleLink = field(init=False)
    volleys: int = 0
    _next_s: float = -math.inf

    def __post_init__(self) -> None:
        self.link = VehicleLink(
            f"udpout:127.0.0.1:{self.port}",
            self.target,
            sysid=self.sysid,
            signing_key=self.key,
            history=("COMMAND_ACK",),
        )
        self.link.send_heartbeats = False
        if self.key is not None:  # read what it cannot verify, so no ACK goes unseen
            self.link.link.mav.signing.allow_unsigned_callback = lambda mav_, msg_id: True

    @property
    def name(self) -> str:
        return f"{'unsigned' if self.key is None else 'wrong-key'} {self.sysid}->{self.target}"

    @property
    def sent(self) -> int:
        """Frames sent to the vehicle."""
        return self.link.link.stats.tx_messages

    def acks(self) -> list:
        """COMMAND_ACKs addressed to this stranger (the vehicle answers on the whole link)."""
        return [m for m in self.link.state.history["COMMAND_ACK"] if m.target_system == self.sysid]

    def poll(self, hammer: bool) -> None:
        self.link.poll()
        now = time.monotonic()
        if hammer and now >= self._next_s:
            self._next_s = now + VOLLEY_PERIOD_S
            self.volley()

    def volley(self) -> None:
        lk, k = self.link, self.volleys
        lk.heartbeat()
        lk.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, FORCE if k % 2 else 0.0)
        lk.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 5.0)
        lk.set_mode_async(STRANGER_MODES[k % len(STRANGER_MODES)])
        lk.setpoint(40.0, -40.0, -8.0, yaw_rad=2.0)  # two frames: position and attitude
        lk.command(mav.MAV_CMD_NAV_LAND)
        lk.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE)
        frame, disarm = mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_COMPONENT_ARM_DISARM
        lk.send(mav.MAVLink_command_int_message(self.target, 1, frame, disarm, 0, 0, *FORCED_INT))
        lk.command(
            mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_OFF, 1
        )
        self.volleys += 1


def _strangers(sw: Swarm) -> list[Stranger]:
    out = []
    for a in SLOTS:
        out.append(Stranger(a, sw.gs_ports[a], 254, None))
        out.append(Stranger(a, sw.gs_ports[a], 253, WRONG_KEY))
    return out


def _link_counts(log) -> dict:
    """The vehicle's last link statistics (written once a second of vehicle time)."""
    return log.topic("/vehicle/link")[-1].data


def _check_refused(a: int, log, strangers: list[Stranger], exact: bool) -> str:
    """Every frame the strangers sent vehicle ``a`` refused as a bad signature and counted
    (``exact``: and nothing else refused, the others on the link all had the key)."""
    sent = sum(s.sent for s in strangers if s.target == a)
    c = _link_counts(log)
    assert c["bad_signature"] >= 0.9 * sent, (a, sent, c)
    assert c["by_reason"].get("bad signature") == c["bad_signature"], (a, c)
    if exact:
        assert c["bad_signature"] <= sent, (a, sent, c)
        assert c["bad_frames"] == c["bad_signature"], (a, c)
    return f"sent {sent}, bad_signature {c['bad_signature']}, rejected {c['rejected']}"


def _heard(strangers: list[Stranger]) -> str:
    """What the strangers heard of their vehicles (they are answered like any peer on the
    link, so a COMMAND_ACK for them would have reached them)."""
    return "strangers: " + ", ".join(
        f"{s.name} {s.volleys} volleys, heard {sum(s.link.state.counts.values())} messages"
        for s in strangers
    )


def _events(log) -> list[tuple[float, dict]]:
    return [(m.time_s, m.data) for m in log.topic("/vehicle/events")]


def test_ground_station_without_the_key_arms_nothing(tmp_path):
    """(a) ``tiltswarm gs`` without the key stops at CONNECT with a one-line reason naming
    signing; the strangers, around it and after it, move nothing and get no COMMAND_ACK."""
    report = []
    with Swarm(tmp_path) as sw:
        mission = sw.write_mission("signing: no key", DURATION_S, "nokey", connect_timeout_s=4.0)
        sw.start_vehicles(_vehicle_key_args, _vehicle_key_env, observer_key=KEY)
        strangers = [
            # a stock GCS: the ground station's own address, no key; and one with a wrong key
            s
            for a in SLOTS
            for s in (
                Stranger(a, sw.gs_ports[a], GCS_SYSID, None),
                Stranger(a, sw.gs_ports[a], 254, WRONG_KEY),
            )
        ]
        sw.wait_heartbeats()  # every vehicle is up: nothing the strangers send goes astray
        hammer = [True]
        sw.pollers.append(lambda: [s.poll(hammer[0]) for s in strangers])
        t0 = time.monotonic()
        gs = sw.start_gs(mission, ["--summary-json", str(tmp_path / "summary.json")])
        sw.wait("the keyless ground station's exit", lambda: gs.poll() is not None, 30)
        t_gs = time.monotonic() - t0
        # the strangers go on alone for a while
        t_end = time.monotonic() + 1.5
        sw.wait("a while", lambda: time.monotonic() >= t_end, 5)
        hammer[0] = False
        sw.wait_vehicle_time(1.3)  # the vehicles log their link counts once a second
        codes = sw.stop_vehicles()
        for s in strangers:
            s.link.close()

    assert codes == dict.fromkeys(SLOTS, 0), codes
    assert gs.returncode == 1, gs.returncode
    err = stderr_ok(tmp_path / "gs.err")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    reason = lines[0]
    # signed vehicles do not even answer it (a peer is taken only on a good signature): it
    # hears nothing, and says that signing may be why
    m = re.fullmatch(
        r"tiltswarm: mission not completed: vehicle ([\d, ]+) unreachable: no HEARTBEAT .*", reason
    )
    assert m and "MAVLink 2 signing" in reason and "--signing-key" in reason, reason
    named = {int(x) for x in m.group(1).split(",")}
    assert named and named <= set(SLOTS), reason
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] is False and "signing" in summary["failure"], summary["failure"]
    assert summary["phases"] == [] or all(p["settle_s"] is None for p in summary["phases"])
    gs_log = read_flight_log(sw.gslog / "gs.mcap")
    assert gs_log.complete, gs_log.problem
    stages = [m.data["text"] for m in gs_log.topic("/gs/events") if m.data["kind"] == "stage"]
    assert not any(t.startswith(("configure", "arm", "takeoff")) for t in stages), stages
    report.append(
        f"keyless gs: exit {gs.returncode} after {t_gs:.1f} s, names vehicles {sorted(named)}: "
        f"{reason!r}"
    )

    for s in strangers:
        assert s.volleys >= 30, (s.name, s.volleys)
        assert s.link.state.history["COMMAND_ACK"] == [], (s.name, s.link.state.acks)
        assert s.link.state.texts == [], (s.name, s.link.state.texts)
    report.append(_heard(strangers))
    for a, o in sw.observers.items():
        stderr_ok(tmp_path / f"v{a}.err")
        assert [(m, armed) for _, m, armed in o.modes] == [(FlightMode.DISARMED, False)], o.modes
        log = read_flight_log(sw.vlog / f"vehicle{a}.mcap")
        assert log.complete, (a, log.problem)
        texts = [d["text"] for _, d in _events(log)]
        assert not any(
            t == "armed" or t.startswith(("disarmed", "mode ", "injected")) for t in texts
        ), (a, texts)
        state = [m.data for m in log.topic("/vehicle/state")]
        assert state and all(d["on_ground"] for d in state), a
        assert max(abs(v) for d in state for v in d["velocity_ned_m_s"]) < 0.05, a
        c = _link_counts(log)
        assert c["rejected"] == 0, (a, c)  # nothing got as far as the command handler
        report.append(f"vehicle {a}: {_check_refused(a, log, strangers, exact=False)}")
    print("\n".join(report))


def test_ground_station_with_the_key_flies_while_strangers_hammer(tmp_path):
    """(b) ``tiltswarm gs --signing-key`` flies the mission, completes and lands everyone at
    its end, while the strangers hammer every vehicle from the ground station's start to its
    exit."""
    report = []
    hammer = [False]
    with Swarm(tmp_path) as sw:
        mission = sw.write_mission("signing: with the key", DURATION_S, "key")
        sw.start_vehicles(_vehicle_key_args, _vehicle_key_env, observer_key=KEY)
        strangers = _strangers(sw)
        sw.pollers.append(lambda: [s.poll(hammer[0]) for s in strangers])
        obs = sw.observers
        sw.wait_heartbeats()
        summary_path = tmp_path / "summary.json"
        gs = sw.start_gs(mission, ["--signing-key", KEY.hex(), "--summary-json", str(summary_path)])
        hammer[0] = True
        t_start = time.monotonic()

        def offboard() -> bool:
            assert gs.poll() is None, sw.gs_text()[-3000:]
            return all(o.mode == FlightMode.OFFBOARD for o in obs.values())

        sw.wait("every vehicle OFFBOARD", offboard, 45)
        t_offboard = time.monotonic()
        sw.wait("the ground station's exit", lambda: gs.poll() is not None, DURATION_S + 30)
        t_exit = time.monotonic()
        hammer[0] = False
        sw.wait_vehicle_time(1.3)  # the vehicles log their link counts once a second
        codes = sw.stop_vehicles()
        for s in strangers:
            s.link.close()

    assert codes == dict.fromkeys(SLOTS, 0), codes
    assert gs.returncode == 0, sw.gs_text()[-3000:]
    stderr_ok(tmp_path / "gs.err")
    summary = json.loads(summary_path.read_text())
    assert summary["completed"] is True and summary["failure"] is None, summary["failure"]
    assert summary["losses"] == [], summary["losses"]
    assert [p["name"] for p in summary["phases"]] == ["triangle"], summary["phases"]
    ph = summary["phases"][0]
    assert ph["settle_s"] is not None and ph["t_start_s"] + ph["settle_s"] < ph["t_end_s"], ph
    assert ph["err_max_m"] <= 0.05, ph
    assert ph["t_end_s"] == pytest.approx(DURATION_S, abs=0.05), ph
    land = [e for e in summary["events"] if e["kind"] == "stage" and e["text"].startswith("land")]
    assert len(land) == 1 and land[0]["t_mission_s"] >= DURATION_S - 1e-6, land
    assert not [e for e in summary["events"] if e["kind"] in ("lost", "error", "abort")]
    gs_log = read_flight_log(sw.gslog / "gs.mcap")
    assert gs_log.complete, gs_log.problem
    # tiltswarm report on the station's log alone: the same phase
    doc = build_report(read_logs(sw.gslog))
    assert [(p["name"], p["settle_s"]) for p in doc["phases"]] == [
        (p["name"], p["settle_s"]) for p in summary["phases"]
    ]
    rejected = gs_log.topic("/gs/links")[-1].data["rejected"]
    for a in SLOTS:  # the station refused none of its vehicles' frames
        assert rejected[str(a)]["mavlink_bad_signature"] == 0, rejected
        assert rejected[str(a)]["mavlink_bad_frames"] == 0, rejected
    report.append(
        f"gs with key: OFFBOARD {t_offboard - t_start:.1f} s after its start, exit 0 "
        f"{t_exit - t_offboard:.1f} s later; triangle settle {ph['settle_s']:.2f} s, err rms "
        f"{100 * ph['err_rms_m']:.2f} cm, max {100 * ph['err_max_m']:.2f} cm"
    )

    for s in strangers:
        assert s.volleys >= 200, (s.name, s.volleys)
        assert s.acks() == [], (s.name, s.acks())
    report.append(_heard(strangers))
    for a, o in obs.items():
        stderr_ok(tmp_path / f"v{a}.err")
        # the observer (wall clock): armed once, OFFBOARD without a break until the landing
        t_off = o.first(FlightMode.OFFBOARD, 0.0)
        t_land = o.first(FlightMode.LAND, 0.0)
        assert t_off is not None and t_land is not None, (a, o.modes)
        between = [(m, armed) for t, m, armed in o.modes if t_off <= t < t_land]
        assert between == [(FlightMode.OFFBOARD, True)], (a, o.modes)
        assert t_land - t_off >= DURATION_S - 0.5, (a, t_land - t_off)
        assert o.modes[-1][1:] == (FlightMode.DISARMED, False), (a, o.modes)
        log = read_flight_log(sw.vlog / f"vehicle{a}.mcap")
        assert log.complete, (a, log.problem)
        ev = _events(log)
        texts = [d["text"] for _, d in ev]
        assert texts.count("armed") == 1, (a, texts)
        disarms = [t for t in texts if t.startswith("disarmed")]
        assert disarms == ["disarmed: landed"], (a, texts)
        assert not [d for _, d in ev if d["kind"] in ("failsafe", "fault")], (a, texts)
        v_off = [t for t, d in ev if d["text"].startswith("mode OFFBOARD")]
        v_land = [t for t, d in ev if d["text"].startswith("mode LAND")]
        assert len(v_off) == 1 and len(v_land) == 1, (a, texts)
        assert texts[-1] == "disarmed: landed" and v_off[0] < v_land[0], (a, texts)
        offboard_s = v_land[0] - v_off[0]
        assert offboard_s >= DURATION_S - 0.5, (a, offboard_s)
        state = [(m.time_s, m.data) for m in log.topic("/vehicle/state")]
        flown = [d["position_ned_m"] for t, d in state if v_off[0] <= t <= v_land[0]]
        slot = (*SLOTS[a], -ALT_M)
        far = max(math.dist(p, slot) for p in flown[len(flown) // 2 :])  # settled half
        assert far < 0.1, (a, far)
        report.append(
            f"vehicle {a}: OFFBOARD -> LAND {offboard_s:.2f} s (vehicle log), farthest from "
            f"its slot in the second half {100 * far:.1f} cm; "
            f"{_check_refused(a, log, strangers, exact=True)}"
        )
    print("\n".join(report))


def test_wrong_key_in_the_ground_stations_name_does_not_lock_it_out(tmp_path):
    s = Sitl(tmp_path, clock="realtime", signing_key=KEY)
    try:
        s.gcs.close()
        url = f"udpout:127.0.0.1:{s.port}"
        with VehicleLink(url, 1, signing_key=KEY) as gcs:
            gcs.wait_message("HEARTBEAT")
            assert gcs.set_message_interval(mav.MAVLINK_MSG_ID_HEARTBEAT, 2e5).accepted
            # a stranger with the wrong key, the ground station's address and a later clock
            with VehicleLink(url, 1, signing_key=WRONG_KEY) as spoof:
                spoof.link.mav.signing.timestamp = gcs.link.mav.signing.timestamp + 100_000
                spoof.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE)
                time.sleep(0.2)
            ack = gcs.command_ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 2e5, timeout_s=2.0)
            assert ack.accepted
    finally:
        assert s.stop() == 0
        stderr_ok(s.stderr_path)


def test_strangers_from_many_addresses_do_not_cut_the_telemetry(tmp_path):
    s = Sitl(tmp_path, clock="realtime", signing_key=KEY)
    strangers: list[VehicleLink] = []
    try:
        s.gcs.close()
        url = f"udpout:127.0.0.1:{s.port}"
        # beating at the ground station's 10 Hz
        with VehicleLink(url, 1, signing_key=KEY, heartbeat_period_s=0.1) as gcs:
            gcs.wait_message("HEARTBEAT")

            def attitude_rate(seconds: float) -> float:
                n0, t_end = gcs.state.counts.get("ATTITUDE", 0), time.monotonic() + seconds
                k = 0
                while time.monotonic() < t_end:
                    gcs.poll()
                    for _ in range(len(strangers) // 10):  # about 1000 frames/s in all
                        strangers[k % len(strangers)].command(
                            mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE
                        )
                        k += 1
                    time.sleep(0.002)
                return (gcs.state.counts.get("ATTITUDE", 0) - n0) / seconds

            before = attitude_rate(1.0)
            strangers = [VehicleLink(url, 1, sysid=200 + i) for i in range(20)]  # no key
            during = attitude_rate(2.0)
        print(f"ATTITUDE at the ground station: {before:.0f}/s, {during:.0f}/s under attack")
        assert before > 40, before
        assert during >= 0.8 * before, (before, during)
    finally:
        for x in strangers:
            x.close()
        assert s.stop() == 0
        stderr_ok(s.stderr_path)
