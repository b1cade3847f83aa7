"""A flying vehicle under a storm of random and mutated MAVLink frames: >= 100,000 of them,
and its position stays within 5 cm of where it hovered undisturbed just before."""

import math
import socket

import pytest

from ground_station.view.report import build_report, read_logs
from onboard.commander import FlightMode
from tests.fuzz_frames import fuzz_frames
from tests.sitl_helpers import Sitl
from tiltswarm.flightlog import read_flight_log

pytestmark = pytest.mark.slow

N_FRAMES = 100_000
BATCH = 500  # frames between two looks at the vehicle's position


def test_fuzzed_vehicle_holds_position_and_obeys_land(tmp_path):
    # The storm is sent by this process, which also sends the ground-station heartbeats: on a
    # loaded machine it can be off the CPU for longer than FS_GCS_TIMEOUT (3 s of simulation,
    # 1.5 s here at speedup:2), and the vehicle then rightly fails safe - a hold, then a landing
    # - which is this test's scheduling, not the fuzzing. The heartbeat failsafe has its own
    # tests (test_sitl_failsafes); here it waits a minute.
    s = Sitl(tmp_path, clock="speedup:2", extra=["--param", "FS_GCS_TIMEOUT=60"])
    frames = fuzz_frames(N_FRAMES, seed=11, target=1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        g = s.gcs
        s.fly_to_hover(2.0)
        # the undisturbed run: the same hover for 2 s before the storm
        quiet = []
        for _ in range(40):
            p = g.wait_message("LOCAL_POSITION_NED")
            quiet.append((p.x, p.y, p.z))
        hold = tuple(sum(c) / len(c) for c in zip(*quiet, strict=True))
        quiet_worst = max(math.dist(q, hold) for q in quiet)
        worst = 0.0
        for i, frame in enumerate(frames):
            sock.sendto(frame, ("127.0.0.1", s.port))
            if i % BATCH == BATCH - 1:  # a flood, but paced so that the vehicle reads most of it
                p = g.wait_message("LOCAL_POSITION_NED")
                worst = max(worst, math.dist((p.x, p.y, p.z), hold))
        for _ in range(50):
            p = g.wait_message("LOCAL_POSITION_NED")
            worst = max(worst, math.dist((p.x, p.y, p.z), hold))
        assert s.alive(), s.stderr()
        print(f"undisturbed: {quiet_worst:.4f} m; worst under fuzzing: {worst:.4f} m")
        if worst >= 0.05:
            s.stop()
            events = [
                f"{m.time_s:.2f} s {m.data['text']}"
                for m in read_flight_log(s.log_path).topic("/vehicle/events")
            ]
            pytest.fail(f"drifted {worst:.3f} m from the undisturbed hover; events: {events}")
        assert g.mode == FlightMode.HOLD and g.armed
        assert g.land().accepted
        g.wait_for("landed and disarmed", lambda st: not g.armed, 40)
    finally:
        sock.close()
        s.stop()
    assert "Traceback" not in s.stderr()
    log = read_flight_log(s.log_path)
    link = log.topic("/vehicle/link")[-1].data
    assert link["rx_messages"] + link["bad_frames"] > 0.9 * N_FRAMES  # it did read the storm
    assert link["bad_frames"] > 0.3 * N_FRAMES  # refused frames are counted...
    assert link["rejected"] > 0.05 * N_FRAMES  # ...and so are refused messages
    assert link["ignored_other_target"] > 0
    assert {"truncated frame", "setpoint: not finite", "command UNSUPPORTED"} <= set(
        link["by_reason"]
    )
    assert len(link["by_reason"]) < 40  # counted by category, not one key per value
    # tiltswarm report on the vehicle's log: the same counts, the landing
    doc = build_report(read_logs(s.log_dir))
    (v,) = doc["vehicles"].values()
    assert v["link"]["bad_frames"] == link["bad_frames"] and v["log"]["complete"]
    assert v["touchdown"]["max_abs_vd_m_s"] <= 0.5
