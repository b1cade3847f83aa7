"""The MAVLink 2 surface of a real ``tiltswarm sitl`` process (DESIGN.md contract)."""

import itertools
import math

import pytest

from ground_station.runtime.vehicle_link import VehicleLink
from onboard.commander import FlightMode
from onboard.params import onboard_params
from tests.sitl_helpers import Sitl
from tiltswarm.mavlink import mav

pytestmark = pytest.mark.slow


@pytest.fixture
def sitl(tmp_path):
    s = Sitl(tmp_path, clock="speedup:5")
    yield s
    s.stop()


def test_heartbeat_identifies_a_tricopter_in_standby(sitl):
    hb = sitl.wait_heartbeat()
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == mav.MAV_COMP_ID_AUTOPILOT1
    assert hb.type == mav.MAV_TYPE_TRICOPTER
    assert hb.autopilot == mav.MAV_AUTOPILOT_GENERIC
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == FlightMode.DISARMED
    assert hb.system_status == mav.MAV_STATE_STANDBY
    assert hb.get_header().mlen is not None and hb._header is not None
    # MAVLink 2 framing
    assert hb.get_msgbuf()[0] == mav.PROTOCOL_MARKER_V2


def test_default_streams_and_their_rates(sitl):
    g = sitl.gcs
    sitl.wait_heartbeat()
    for mtype in (
        "ATTITUDE",
        "ATTITUDE_QUATERNION",
        "LOCAL_POSITION_NED",
        "GLOBAL_POSITION_INT",
        "SYS_STATUS",
        "EXTENDED_SYS_STATE",
        "HOME_POSITION",
        "SYSTEM_TIME",
    ):
        g.wait_message(mtype, timeout_s=10)
    g.state.history["ATTITUDE"] = []
    g.wait_for("ten ATTITUDE", lambda st: len(st.history["ATTITUDE"]) >= 10)
    stamps = [m.time_boot_ms for m in g.state.history["ATTITUDE"]]
    assert {b - a for a, b in itertools.pairwise(stamps)} == {20}  # 50 Hz, sim time
    sys_status = g.state.latest["SYS_STATUS"]
    assert 15_000 < sys_status.voltage_battery < 17_000 and sys_status.battery_remaining > 95
    assert g.state.latest["EXTENDED_SYS_STATE"].landed_state == mav.MAV_LANDED_STATE_ON_GROUND
    home = g.state.latest["HOME_POSITION"]
    assert home.latitude == round(47.397742 * 1e7) and home.altitude == 488000


def test_set_message_interval_and_request_message(sitl):
    g = sitl.gcs
    sitl.wait_heartbeat()
    assert g.set_message_interval(mav.MAVLINK_MSG_ID_ATTITUDE, 100_000).accepted
    g.state.history["ATTITUDE"] = []
    g.wait_for("five ATTITUDE", lambda st: len(st.history["ATTITUDE"]) >= 5)
    stamps = [m.time_boot_ms for m in g.state.history["ATTITUDE"]][1:]  # the first may be old
    assert {b - a for a, b in itertools.pairwise(stamps)} == {100}
    assert g.set_message_interval(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1).accepted
    n0 = g.state.counts.get("LOCAL_POSITION_NED", 0)
    g.wait_message("ATTITUDE")
    g.wait_message("ATTITUDE")
    g.wait_message("ATTITUDE")
    assert g.state.counts.get("LOCAL_POSITION_NED", 0) <= n0 + 1  # one may have been in flight
    ack = g.command_ack(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.accepted
    g.wait_for("AUTOPILOT_VERSION", lambda st: "AUTOPILOT_VERSION" in st.latest)
    av = g.state.latest["AUTOPILOT_VERSION"]
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    assert not av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT  # no mission protocol
    ack = g.command_ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000)
    assert ack.result == mav.MAV_RESULT_DENIED


def test_every_command_is_answered(sitl):
    g = sitl.gcs
    sitl.wait_heartbeat()
    assert g.command_ack(mav.MAV_CMD_DO_SET_SERVO, 1, 1500).result == mav.MAV_RESULT_UNSUPPORTED
    assert g.takeoff(2.0).result == mav.MAV_RESULT_DENIED  # not armed
    assert g.set_mode(FlightMode.OFFBOARD).result == mav.MAV_RESULT_DENIED
    # COMMAND_INT is answered too
    n0 = len(g.state.acks)
    g.send(
        mav.MAVLink_command_int_message(
            1, 1, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0, 0
        )
    )
    g.wait_for("COMMAND_INT ack", lambda st: len(st.acks) > n0)
    assert g.state.acks[-1].command == mav.MAV_CMD_NAV_LAND
    assert g.state.acks[-1].result == mav.MAV_RESULT_DENIED  # not armed
    # a command for another system is ignored, not acked
    n0 = len(g.state.acks)
    g.send(
        mav.MAVLink_command_long_message(
            7, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
    )
    g.wait_message("ATTITUDE")
    g.wait_message("ATTITUDE")
    assert len(g.state.acks) == n0 and not g.armed


def test_parameter_protocol(sitl):
    g = sitl.gcs
    sitl.wait_heartbeat()
    g.send(mav.MAVLink_param_request_list_message(1, 1))
    first = g.wait_message("PARAM_VALUE")
    total = first.param_count
    g.wait_for("all parameters", lambda st: len(st.params) == total, 10)
    assert g.state.params["SMC_X_LAM"] == pytest.approx(1.4)
    assert g.state.params["SMC_ROLL_K"] == pytest.approx(2.5)
    assert g.state.params["FS_GCS_TIMEOUT"] == pytest.approx(3.0)
    g.send(mav.MAVLink_param_set_message(1, 1, b"SMC_X_K", 1.2, mav.MAV_PARAM_TYPE_REAL32))
    v = g.wait_message("PARAM_VALUE", lambda m: m.param_id == "SMC_X_K")
    assert v.param_value == pytest.approx(1.2)
    g.send(mav.MAVLink_param_set_message(1, 1, b"SIM_MASS", 1.0, mav.MAV_PARAM_TYPE_REAL32))
    g.send(mav.MAVLink_param_set_message(1, 1, b"SMC_X_K", -4.0, mav.MAV_PARAM_TYPE_REAL32))
    v = g.wait_message("PARAM_VALUE", lambda m: m.param_id == "SMC_X_K")
    assert v.param_value == pytest.approx(1.2)  # refused: old value in force
    g.wait_for("refusal text", lambda st: any("SMC_X_K" in t and "range" in t for _, t in st.texts))
    g.send(mav.MAVLink_param_request_read_message(1, 1, b"SMC_Z_K", -1))
    v = g.wait_message("PARAM_VALUE", lambda m: m.param_id == "SMC_Z_K")
    assert v.param_value == pytest.approx(onboard_params()["SMC_Z_K"]) and v.param_count == total


def test_takeoff_offboard_hold_on_setpoint_loss_and_land(sitl):
    g = sitl.gcs
    sitl.fly_to_hover(2.0)
    assert g.state.latest["HEARTBEAT"].system_status == mav.MAV_STATE_ACTIVE
    assert g.disarm().result == mav.MAV_RESULT_DENIED  # in the air
    for _ in range(5):
        g.setpoint(1.0, -0.5, -2.5)
        g.wait_message("LOCAL_POSITION_NED")
    assert g.set_mode(FlightMode.OFFBOARD).accepted

    def at_target(st):
        g.setpoint(1.0, -0.5, -2.5)
        p = st.latest["LOCAL_POSITION_NED"]
        return math.dist((p.x, p.y, p.z), (1.0, -0.5, -2.5)) < 0.02

    g.wait_for("offboard target reached", at_target, 30)
    assert g.mode == FlightMode.OFFBOARD
    # setpoints stop: the vehicle falls back to HOLD where it is
    g.wait_for(
        "hold after setpoint loss",
        lambda st: st.latest["HEARTBEAT"].custom_mode == FlightMode.HOLD,
        10,
    )
    assert any("offboard setpoints lost" in t for _, t in g.state.texts)
    p = g.wait_message("LOCAL_POSITION_NED")
    assert math.dist((p.x, p.y, p.z), (1.0, -0.5, -2.5)) < 0.05
    assert g.land().accepted
    g.wait_for("landed and disarmed", lambda st: not g.armed, 30)
    g.wait_message(
        "EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND, 5
    )
    texts = [t for _, t in g.state.texts]
    for expected in ("mode TAKEOFF", "mode OFFBOARD", "mode HOLD", "mode LAND", "disarmed"):
        assert any(expected in t for t in texts), expected


def test_nan_setpoint_rejected_and_vehicle_holds(sitl):
    g = sitl.gcs
    sitl.fly_to_hover(2.0)
    for _ in range(5):
        g.setpoint(0.0, 0.0, -2.0)
        g.wait_message("LOCAL_POSITION_NED")
    assert g.set_mode(FlightMode.OFFBOARD).accepted
    for _ in range(20):
        g.setpoint(math.nan, 0.0, -2.0)
        g.setpoint(0.0, math.inf, -2.0)
    g.wait_for("hold", lambda st: st.latest["HEARTBEAT"].custom_mode == FlightMode.HOLD, 10)
    p = g.wait_message("LOCAL_POSITION_NED")
    assert math.dist((p.x, p.y, p.z), (0.0, 0.0, -2.0)) < 0.05
    assert sitl.alive()


def test_several_links_at_once(tmp_path):
    """One vehicle, a udpin link and a udpout link to a second ground station."""
    gs2 = VehicleLink("udpin:127.0.0.1:0", 1)  # bound to a free port, listening
    port2 = gs2.link.local_port
    s = Sitl(tmp_path, extra=["--mavlink", f"udpout:127.0.0.1:{port2}"])
    try:
        s.wait_heartbeat()
        gs2.wait_message("HEARTBEAT")  # the vehicle talks first on udpout
        assert gs2.arm().accepted  # commands work on either link
        s.gcs.wait_for("armed seen on the other link", lambda st: s.gcs.armed, 5)
        assert s.gcs.disarm().accepted
        gs2.wait_for("disarmed seen", lambda st: not gs2.armed, 5)
    finally:
        gs2.close()
        s.stop()


def test_velocity_setpoint_with_position_ignored(sitl):
    g = sitl.gcs
    sitl.fly_to_hover(2.0)
    mask = (
        mav.POSITION_TARGET_TYPEMASK_X_IGNORE
        | mav.POSITION_TARGET_TYPEMASK_Y_IGNORE
        | mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
        | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
        | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
        | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    )

    def send():
        g.send(
            mav.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mav.MAV_FRAME_LOCAL_NED, mask, 0, 0, -2.0, 0.3, 0.0, 0.0, 0, 0, 0, 0.0, 0
            )
        )

    for _ in range(5):
        send()
        g.wait_message("LOCAL_POSITION_NED")
    assert g.set_mode(FlightMode.OFFBOARD).accepted

    def cruising(st):
        send()
        m = st.latest["LOCAL_POSITION_NED"]
        return m.x > 1.0 and abs(m.vx - 0.3) < 0.03

    g.wait_for("north at 0.3 m/s", cruising, 30)
    m = g.state.latest["LOCAL_POSITION_NED"]
    assert abs(m.y) < 0.05 and abs(m.z + 2.0) < 0.05  # east held by position, down by z
