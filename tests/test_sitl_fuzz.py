"""A flying vehicle under a storm of random and mutated MAVLink frames."""

import math
import socket

import pytest

from onboard.commander import FlightMode
from tests.fuzz_frames import fuzz_frames
from tests.sitl_helpers import Sitl
from tiltswarm.flightlog import read_flight_log

pytestmark = pytest.mark.slow

N_FRAMES = 12_000


def test_fuzzed_vehicle_holds_position_and_obeys_land(tmp_path):
    s = Sitl(tmp_path, clock="speedup:2")
    frames = fuzz_frames(N_FRAMES, seed=11, target=1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        g = s.gcs
        s.fly_to_hover(2.0)
        p0 = g.wait_message("LOCAL_POSITION_NED")
        hold = (p0.x, p0.y, p0.z)
        worst = 0.0
        for i, frame in enumerate(frames):
            sock.sendto(frame, ("127.0.0.1", s.port))
            if i % 200 == 199:  # a flood, but paced so that the vehicle reads most of it
                p = g.wait_message("LOCAL_POSITION_NED")
                worst = max(worst, math.dist((p.x, p.y, p.z), hold))
        for _ in range(50):
            p = g.wait_message("LOCAL_POSITION_NED")
            worst = max(worst, math.dist((p.x, p.y, p.z), hold))
        assert s.alive(), s.stderr()
        print(f"worst drift under fuzzing: {worst:.4f} m")
        assert worst < 0.05, f"drifted {worst:.3f} m from the hold point"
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
