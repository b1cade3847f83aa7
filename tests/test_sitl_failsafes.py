"""Failsafes and hardware faults of a real ``tiltswarm sitl`` process."""

import itertools

import pytest

from onboard.commander import FlightMode
from tests.sitl_helpers import Sitl
from tiltswarm.flightlog import read_flight_log
from tiltswarm.mavlink import mav

pytestmark = pytest.mark.slow


def _status(st):
    return st.latest["HEARTBEAT"].system_status


def _mode(st):
    return st.latest["HEARTBEAT"].custom_mode


def _offboard(sitl, n, e, d):
    g = sitl.gcs
    for _ in range(5):
        g.setpoint(n, e, d)
        g.wait_message("LOCAL_POSITION_NED")
    assert g.set_mode(FlightMode.OFFBOARD).accepted


def test_gcs_heartbeat_loss_holds_then_lands(tmp_path):
    s = Sitl(tmp_path)
    try:
        g = s.gcs
        s.fly_to_hover(2.0)
        g.send_heartbeats = False
        g.wait_for("failsafe hold", lambda st: _mode(st) == FlightMode.FAILSAFE, 10)
        assert _status(g.state) == mav.MAV_STATE_CRITICAL
        p = g.wait_message("LOCAL_POSITION_NED")
        assert abs(p.z + 2.0) < 0.05  # holding
        g.wait_for("failsafe land", lambda st: _mode(st) == FlightMode.LAND, 10)
        g.wait_for("disarmed on the ground", lambda st: not g.armed, 30)
        assert any("ground station heartbeat lost" in t for _, t in g.state.texts)
    finally:
        s.stop()
    events = [m.data["text"] for m in read_flight_log(s.log_path).topic("/vehicle/events")]
    assert any("heartbeat lost" in t for t in events)
    state = read_flight_log(s.log_path).topic("/vehicle/state")
    vd = [m.data["velocity_ned_m_s"][2] for m in state]
    assert max(vd) <= 0.5  # touchdown vertical speed


def test_low_battery_lands(tmp_path):
    s = Sitl(tmp_path, extra=["--param", "SIM_BAT_START=15.6"])
    try:
        g = s.gcs
        s.wait_heartbeat()
        g.wait_for("estimate", lambda st: "LOCAL_POSITION_NED" in st.latest)
        assert g.arm().accepted
        assert g.takeoff(3.0).accepted
        g.wait_for("battery failsafe", lambda st: _mode(st) == FlightMode.LAND, 30)
        assert _status(g.state) == mav.MAV_STATE_CRITICAL
        assert any("battery low" in t for _, t in g.state.texts)
        g.wait_for("disarmed", lambda st: not g.armed, 40)
        assert g.arm().result == mav.MAV_RESULT_DENIED  # battery still low
    finally:
        s.stop()


def test_geofence_clamps_setpoints(tmp_path):
    s = Sitl(tmp_path, extra=["--param", "FENCE_N_MAX=1.5"])
    try:
        g = s.gcs
        s.fly_to_hover(2.0)
        _offboard(s, 5.0, 0.0, -2.0)

        def settled(st):
            g.setpoint(5.0, 0.0, -2.0)
            return abs(st.latest["LOCAL_POSITION_NED"].x - 1.5) < 0.02

        g.wait_for("stopped at the fence", settled, 30)
        assert any("geofence" in t for _, t in g.state.texts)
        for _ in range(20):
            g.setpoint(5.0, 0.0, -2.0)
            p = g.wait_message("LOCAL_POSITION_NED")
            assert p.x < 1.55
    finally:
        s.stop()


def test_rotor_failure_reports_emergency_and_comes_down(tmp_path):
    s = Sitl(tmp_path)
    try:
        g = s.gcs
        s.fly_to_hover(3.0)
        ack = g.command_ack(
            mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_OFF, 2
        )
        assert ack.accepted
        g.wait_for("emergency", lambda st: _status(st) == mav.MAV_STATE_EMERGENCY, 10)
        assert _mode(g.state) == FlightMode.LAND
        g.wait_for("on the ground", lambda st: st.latest["LOCAL_POSITION_NED"].z > -0.05, 30)
        assert any("rotor 2" in t for _, t in g.state.texts)
        g.wait_for("disarmed on the ground", lambda st: not g.armed, 30)
        assert g.arm().result == mav.MAV_RESULT_DENIED
    finally:
        s.stop()


def test_stuck_tilt_servo_is_detected_when_it_matters(tmp_path):
    s = Sitl(tmp_path, extra=["--fault", "tilt:1@7"])
    try:
        g = s.gcs
        s.fly_to_hover(2.0)
        g.wait_message("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > 7500)
        assert _status(g.state) == mav.MAV_STATE_ACTIVE  # stuck at the hover tilt: benign
        _offboard(s, 0.0, 2.0, -2.0)  # a sideways move needs the tilt servos

        def detected(st):
            g.setpoint(0.0, 2.0, -2.0)
            return _status(st) == mav.MAV_STATE_EMERGENCY

        g.wait_for("emergency", detected, 20)
        assert any("tilt servo 1" in t for _, t in g.state.texts)
        g.wait_for("on the ground", lambda st: st.latest["LOCAL_POSITION_NED"].z > -0.05, 40)
    finally:
        s.stop()


def test_sensor_freeze_triggers_blind_descent(tmp_path):
    s = Sitl(tmp_path, extra=["--fault", "sensor@7"])
    try:
        g = s.gcs
        s.fly_to_hover(2.0)
        g.wait_for("emergency", lambda st: _status(st) == mav.MAV_STATE_EMERGENCY, 20)
        assert any("estimate frozen" in t for _, t in g.state.texts)
        g.wait_for("disarmed", lambda st: not g.armed, 30)
    finally:
        s.stop()
    state = read_flight_log(s.log_path).topic("/vehicle/state")
    assert state[-1].data["position_ned_m"][2] == 0.0  # on the ground (truth)


def test_link_cut_window(tmp_path):
    s = Sitl(tmp_path, extra=["--fault", "link@4:2"])
    try:
        g = s.gcs
        s.wait_heartbeat()
        times = []
        g.wait_for(
            "telemetry after the cut",
            lambda st: (
                "ATTITUDE" in st.latest
                and (times.append(st.latest["ATTITUDE"].time_boot_ms) or times[-1] > 7000)
            ),
            20,
        )
        gaps = [b - a for a, b in itertools.pairwise(times) if b > a]
        assert max(gaps) >= 1900  # nothing for about 2 s of simulation time
        assert max(gaps) <= 2100
        assert s.alive()
    finally:
        s.stop()
    events = [m.data["text"] for m in read_flight_log(s.log_path).topic("/vehicle/events")]
    assert any("MAVLink cut" in t for t in events)


def test_bad_command_line_is_a_one_line_error(tmp_path):
    import subprocess

    from tests.sitl_helpers import tiltswarm_cmd

    for args, needle in (
        (["--sysid", "0"], "--sysid"),
        (["--sysid", "1", "--clock", "fast"], "--clock"),
        (["--sysid", "1", "--mavlink", "tcp:1"], "MAVLink URL"),
        (["--sysid", "1", "--fault", "wing@3"], "--fault"),
        (["--sysid", "1", "--param", "SIM_MASS=-1"], "SIM_MASS"),
        (["--sysid", "1", "--signing-key", "abc"], "--signing-key"),
    ):
        r = subprocess.run(
            [*tiltswarm_cmd(), "sitl", *args, "--no-log", "--duration", "1"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr
