"""Ground stations on several links of one vehicle (issue 16, point 5: any ground station on
one port)."""

from __future__ import annotations

import os
import signal
import subprocess

from ground_station.vehicle_link import VehicleLink
from sitl.launch import sitl_argv
from tests.sitl_helpers import free_udp_port
from tiltswarm.lockstep import VehicleClock
from tiltswarm.mavlink import batched, mav


def test_lockstep_vehicle_answers_on_the_link_a_command_came_on(tmp_path):
    """Two ground stations of system id 255 (ours, and a QGroundControl or MAVProxy on a
    ``--gcs`` port: a udpout link, as here) on two links of a lockstep vehicle: our command's
    COMMAND_ACK comes back to us, not to the other, also when the other's heartbeat is read
    after our command in the same step. The vehicle is held (SIGSTOP) while both arrive, so
    that it reads both links in one pass, ours first - the order that answered on the other's
    link before."""
    vport, gport = free_udp_port(), free_udp_port()
    argv = sitl_argv(1, vport, "lockstep", None, ["--mavlink", f"udpout:127.0.0.1:{gport}"])
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    ours = VehicleLink(f"udpout:127.0.0.1:{vport}", 1)
    other = VehicleLink(f"udpin:127.0.0.1:{gport}", 1)
    ours.send_heartbeats = other.send_heartbeats = False
    clock = VehicleClock({1: ours.link}, 0.02)
    request = (mav.MAV_CMD_REQUEST_MESSAGE, float(mav.MAVLINK_MSG_ID_HOME_POSITION))
    try:
        for step in range(30):
            for m in clock.collect(step):
                ours.absorb(m)
            assert not clock.dead, clock.events
            other.poll()  # takes the vehicle's telemetry (and so learns where it is)
            if step != 10:
                clock.end_step(step, last=step == 29)
                continue
            assert other.state.received > 0  # the second link streams under lockstep
            os.kill(proc.pid, signal.SIGSTOP)
            try:
                with batched([ours.link]):
                    ours.command(*request)
                    clock.end_step(step)
                other.heartbeat()
            finally:
                os.kill(proc.pid, signal.SIGCONT)
        assert proc.wait(30) == 0, proc.stderr.read()[-2000:]
        other.poll()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ours.close()
        other.close()
    assert [(a.command, a.accepted) for a in ours.state.acks] == [(request[0], True)]
    assert other.state.acks == []
    assert other.state.counts.get("HEARTBEAT", 0) > 0
