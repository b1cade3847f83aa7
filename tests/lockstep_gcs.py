"""A scripted ground station that paces a lockstep vehicle over MAVLink, for tests, and
the scripted single-vehicle flight the determinism test and bench/lockstep_stress.py fly."""

from __future__ import annotations

import math
import subprocess
from collections.abc import Callable
from pathlib import Path

from ground_station.runtime.vehicle_link import VehicleLink
from onboard.commander import FlightMode
from sitl.launch import free_udp_port, tiltswarm_argv
from tiltswarm.lockstep import VehicleClock
from tiltswarm.mavlink import batched, mav

Script = Callable[[int, VehicleLink], None]


def run_lockstep_flight(vehicle_port: int, sysid: int, steps: int, script: Script) -> dict:
    """A scripted GCS in this process that paces one ``tiltswarm sitl --clock lockstep``
    over MAVLink, as the station does (:class:`tiltswarm.lockstep.VehicleClock`).

    ``script(step, link)`` runs at every step after the vehicle's telemetry for that step is in.
    """
    link = VehicleLink(f"udpout:127.0.0.1:{vehicle_port}", sysid)
    link.send_heartbeats = False
    clock = VehicleClock({sysid: link.link}, 0.02)
    try:
        for step in range(steps):
            for m in clock.collect(step):
                link.absorb(m)
            if sysid in clock.dead:
                raise TimeoutError(f"no marker {step} from the vehicle")
            with batched([link.link]):
                script(step, link)
                clock.end_step(step, last=step == steps - 1)
    finally:
        link.close()
    return {"dead": sorted(clock.dead), "events": clock.events, "state": link.state}


def _beat_arm_take_off(step: int, link: VehicleLink) -> None:
    """Every scripted flight's start: a heartbeat every 25 steps, arm at 10, take off to 2 m
    at 12."""
    if step % 25 == 0:
        link.heartbeat()
    if step == 10:
        link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    if step == 12:
        link.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, 2.0)


def offboard_script(setpoint: Callable[[int], tuple[float, float, float]]) -> Script:
    """Arm at step 10, take off to 2 m at 12, from step 290 stream ``setpoint(step)`` (north,
    east, down) and switch to OFFBOARD at 300: a vehicle held at a setpoint of the test's."""

    def script(step: int, link: VehicleLink) -> None:
        _beat_arm_take_off(step, link)
        if step >= 290:
            link.setpoint(*setpoint(step))
        if step == 300:
            link.command(
                mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FlightMode.OFFBOARD
            )

    return script


#: The scripted flight: 18 s of simulation at 20 ms a step.
FLIGHT_STEPS = 900


def flight_script(step: int, link: VehicleLink) -> None:
    """Arm, take off, fly an offboard ramp, land: all at fixed steps of the clock."""
    _beat_arm_take_off(step, link)
    if 300 <= step < 550:
        link.setpoint(0.6 * (step - 300) / 250, 0.2, -2.0, yaw_rad=0.1)
    if step == 305:
        link.command(
            mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, FlightMode.OFFBOARD
        )
    if step == 550:
        link.command(mav.MAV_CMD_NAV_LAND)


def fly_scripted_vehicle(log_dir: Path, seed: int = 7) -> tuple[Path, dict]:
    """One ``tiltswarm sitl --clock lockstep`` (sysid 1, ``--seed seed``, logging to
    ``log_dir``) flown by :func:`flight_script` for :data:`FLIGHT_STEPS` steps; returns its
    log and :func:`run_lockstep_flight`'s result. Raises if the vehicle does not exit 0."""
    udp = free_udp_port()
    argv = [*tiltswarm_argv(), "sitl", "--sysid", "1", "--clock", "lockstep"]
    argv += ["--seed", str(seed), "--mavlink", f"udpin:127.0.0.1:{udp}"]
    argv += ["--log", str(log_dir)]
    proc = subprocess.Popen(argv)
    try:
        result = run_lockstep_flight(udp, 1, FLIGHT_STEPS, flight_script)
        code = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    if code != 0:
        raise RuntimeError(f"tiltswarm sitl exited with {code}")
    return Path(log_dir) / "vehicle1.mcap", result
