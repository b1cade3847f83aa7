"""A scripted ground station that takes part in the lockstep clock (phase 1), for tests, and
the scripted single-vehicle flight the determinism test and bench/lockstep_stress.py fly."""

from __future__ import annotations

import math
import subprocess
import threading
from collections.abc import Callable
from pathlib import Path

from ground_station.vehicle_link import VehicleLink
from onboard.commander import FlightMode
from sitl.launch import free_tcp_port, free_udp_port, tiltswarm_argv
from tiltswarm.lockstep import ClockMaster, ClockParticipant, MarkerTracker, greet, marker
from tiltswarm.mavlink import mav
from tiltswarm.zenoh_util import open_session

Script = Callable[[int, VehicleLink], None]


def run_lockstep_flight(
    swarm: str, endpoint: str, vehicle_port: int, sysid: int, steps: int, script: Script
) -> dict:
    """Master + scripted GCS in this process, against one ``tiltswarm sitl --clock lockstep``.

    ``script(step, link)`` runs at every step after the vehicle's telemetry for that step is in.
    """
    session = open_session(listen=[endpoint])
    vname, gname = f"vehicle/{sysid}", "gcs/255"
    master = ClockMaster(
        session, swarm, {vname: 0, gname: 1}, {vname: [gname], gname: [vname]}, ack_timeout_s=10.0
    )
    part = ClockParticipant(session, swarm, gname, phase=1)
    link = VehicleLink(f"udpout:127.0.0.1:{vehicle_port}", sysid)
    link.send_heartbeats = False
    tracker = MarkerTracker()
    errors: list[BaseException] = []

    def gcs() -> None:
        try:
            part.hello()
            g = part.first_grant(30.0, lambda: greet([link.link]))  # as the station does
            while g is not None:
                missing = tracker.collect(
                    [link.link], lambda: [] if vname in master.dead else [sysid], g.step, 10.0
                )
                if missing:
                    raise TimeoutError(f"no marker {g.step} from the vehicle")
                for m in tracker.take():
                    link.absorb(m)
                script(g.step, link)
                link.send(marker(g.step, round(g.time_s * 1000)))
                part.ack(g)
                g = part.next_grant(30.0)
        except BaseException as exc:
            errors.append(exc)

    th = threading.Thread(target=gcs, daemon=True)
    th.start()
    try:
        master.wait_ready()
        master.run(steps)
    finally:
        master.stop()
        th.join(10)
        part.close()
        master.close()
        link.close()
        session.close()
    if errors:
        raise errors[0]
    return {"dead": sorted(master.dead), "events": master.events, "state": link.state}


#: The scripted flight: 18 s of simulation at 20 ms a step.
FLIGHT_STEPS = 900


def flight_script(step: int, link: VehicleLink) -> None:
    """Arm, take off, fly an offboard ramp, land: all at fixed steps of the clock."""
    if step % 25 == 0:
        link.heartbeat()
    if step == 10:
        link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    if step == 12:
        link.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 2.0)
    if 300 <= step < 550:
        link.setpoint(0.6 * (step - 300) / 250, 0.2, -2.0, yaw_rad=0.1)
    if step == 305:
        link.command(
            mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FlightMode.OFFBOARD
        )
    if step == 550:
        link.command(mav.MAV_CMD_NAV_LAND)


def fly_scripted_vehicle(log_dir: Path, swarm: str, seed: int = 7) -> tuple[Path, dict]:
    """One ``tiltswarm sitl --clock lockstep`` (sysid 1, ``--seed seed``, logging to
    ``log_dir``) flown by :func:`flight_script` for :data:`FLIGHT_STEPS` steps; returns its
    log and :func:`run_lockstep_flight`'s result. Raises if the vehicle does not exit 0."""
    tcp, udp = free_tcp_port(), free_udp_port()
    ep = f"tcp/127.0.0.1:{tcp}"
    argv = [*tiltswarm_argv(), "sitl", "--sysid", "1", "--clock", "lockstep"]
    argv += ["--seed", str(seed), "--mavlink", f"udpin:127.0.0.1:{udp}", "--zenoh-connect", ep]
    argv += ["--log", str(log_dir), "--swarm", swarm]
    proc = subprocess.Popen(argv)
    try:
        result = run_lockstep_flight(swarm, ep, udp, 1, FLIGHT_STEPS, flight_script)
        code = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    if code != 0:
        raise RuntimeError(f"tiltswarm sitl exited with {code}")
    return Path(log_dir) / "vehicle1.mcap", result
