"""Lockstep determinism, crash-safe flight logs and MAVLink 2 signing, on real processes."""

import os
import subprocess
import sys
import time

import pytest

from tests.lockstep_gcs import FLIGHT_STEPS, fly_scripted_vehicle
from tests.sitl_helpers import Sitl, free_udp_port
from tiltswarm.flightlog import log_difference, read_flight_log
from tiltswarm.mavlink import mav

pytestmark = pytest.mark.slow

STEPS = FLIGHT_STEPS  # 18 s of simulation at 20 ms a step


def _lockstep_run(tmp_path, tag: str):
    log, result = fly_scripted_vehicle(tmp_path / tag)
    assert result["dead"] == [], result["events"]
    return log, result


def test_lockstep_same_seed_same_log_under_cpu_load(tmp_path):
    quiet, _r1 = _lockstep_run(tmp_path, "quiet")
    burners = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"])
        for _ in range(os.cpu_count() or 2)
    ]
    try:
        loaded, _r2 = _lockstep_run(tmp_path, "loaded")
    finally:
        for b in burners:
            b.kill()
    a, b = read_flight_log(quiet), read_flight_log(loaded)
    assert a.complete and b.complete
    assert len(a.messages) > 2500  # 18 s at 50 Hz x 3 topics, plus state, battery, link
    # the flight really happened: took off, moved offboard, landed and disarmed
    texts = [m.data["text"] for m in a.topic("/vehicle/events")]
    assert any("mode OFFBOARD" in t for t in texts) and "disarmed: landed" in texts
    assert max(-m.data["position_ned_m"][2] for m in a.topic("/vehicle/state")) > 1.9
    # the greetings the ground station repeats until its first grant (as many as the wall
    # clock lets through) are the clock's: the first record (t = 0, the first control tick,
    # in step 1) counts the script's one message of step 0, its heartbeat, and nothing else
    # (it counted 3 in one run and 4 in the other); the log ends at the last granted step
    for log in (a, b):
        links = log.topic("/vehicle/link")
        assert links[0].time_ns == 0 and links[0].data["rx_messages"] == 1, links[0]
        assert links[-1].data["rx_messages"] > 0
        assert log.last_time_s <= STEPS * 0.02
    # the whole log: every message, the metadata and the bytes (nothing is left out)
    assert log_difference(quiet, loaded) is None, log_difference(quiet, loaded)


def test_kill_9_loses_at_most_about_a_second_of_log(tmp_path):
    s = Sitl(tmp_path, clock="realtime")
    try:
        s.fly_to_hover(1.5)
        hb = s.gcs.wait_message("ATTITUDE")
        time.sleep(2.0)
        last = s.gcs.wait_message("ATTITUDE")
        killed_at_s = last.time_boot_ms / 1000.0
        s.kill()
        assert hb.time_boot_ms < last.time_boot_ms
    finally:
        s.stop()
    log = read_flight_log(s.log_path)
    assert not log.complete and log.problem  # no footer: it says so
    topics = log.topics
    for t in (
        "/vehicle/setpoint",
        "/vehicle/output",
        "/vehicle/state",
        "/vehicle/actuators",
        "/vehicle/events",
    ):
        assert t in topics
    assert killed_at_s - log.last_time_s < 1.2, (killed_at_s, log.last_time_s)
    assert any(m.data["text"] == "armed" for m in log.topic("/vehicle/events"))


def test_signing_rejects_unsigned_and_wrongly_signed_accepts_signed(tmp_path):
    key = bytes(range(32))
    s = Sitl(tmp_path, signing_key=key)
    try:
        s.gcs.close()
        from ground_station.runtime.vehicle_link import VehicleLink

        url = f"udpout:127.0.0.1:{s.port}"
        stranger = VehicleLink(url, 1)  # unsigned
        wrong = VehicleLink(url, 1, signing_key=bytes(32), sysid=254)
        good = VehicleLink(url, 1, signing_key=key, sysid=253)
        good.wait_message("HEARTBEAT")  # the vehicle answers everyone on its link (streams)
        for bad in (stranger, wrong):
            for _ in range(5):
                bad.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        with pytest.raises(TimeoutError):
            stranger.wait_for("ack", lambda st: bool(st.acks), timeout_s=1.0)
        assert not good.armed
        # the one with the key flies
        good.wait_for("estimate", lambda st: "LOCAL_POSITION_NED" in st.latest)
        assert good.arm().accepted
        assert good.takeoff(1.0).accepted
        good.wait_for("airborne", lambda st: st.latest["LOCAL_POSITION_NED"].z < -0.5, 20)
        assert good.state.latest["HEARTBEAT"]._signed  # the vehicle signs what it sends
        stranger.close()
        wrong.close()
        good.close()
    finally:
        s.stop()
    links = read_flight_log(s.log_path).topic("/vehicle/link")
    assert links[-1].data["bad_signature"] >= 10  # every refused frame is counted


def test_lockstep_vehicle_without_a_clock_stops_on_sigterm(tmp_path):
    """A lockstep vehicle waiting for a grant that never comes still obeys SIGTERM at once
    (it used to wait out its 30 s grant timeout) and leaves a complete log."""
    import signal

    from sitl.launch import sitl_argv

    port = free_udp_port()
    log_dir = tmp_path / "logs"
    argv = sitl_argv(1, port, "lockstep", log_dir)
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not (log_dir / "vehicle1.mcap").exists():  # up and waiting for its first grant
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        time.sleep(0.5)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(5.0)
        stopped_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, proc.stderr.read()
    assert stopped_s < 2.0
    assert read_flight_log(log_dir / "vehicle1.mcap").complete
