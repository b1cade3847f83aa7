"""``tiltswarm excite``: fly an identification flight and leave its MCAP log.

Consumes: a vehicle's MAVLink telemetry (its simulation time paces the schedule) and an
:class:`identification.excite.ExcitationPlan` (what each channel's setpoint does, when).
Publishes: arm, takeoff, OFFBOARD 6-DOF setpoints, land.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np

from ground_station.runtime.vehicle_link import VehicleLink
from identification.excite import CHANNELS, ExcitationPlan, mls


def fly(link: VehicleLink, plan: ExcitationPlan, progress=print) -> None:
    """Fly the plan with a vehicle on ``link`` (blocking; raises TimeoutError on trouble)."""
    if plan.signal == "prbs":
        mls(plan.prbs_order)  # before take-off: scipy's import would stall the link in flight
    link.wait_message("HEARTBEAT", timeout_s=30)
    link.wait_for("estimate", lambda st: "LOCAL_POSITION_NED" in st.latest, 30)
    if not link.arm().accepted:
        raise RuntimeError(f"arming refused: {link.state.texts[-2:]}")
    if not link.takeoff(plan.hover_m).accepted:
        raise RuntimeError(f"takeoff refused: {link.state.texts[-2:]}")
    link.wait_for(
        "hover",
        lambda st: (
            st.latest["HEARTBEAT"].custom_mode == 2
            and abs(st.latest["LOCAL_POSITION_NED"].z + plan.hover_m) < 0.01
        ),
        120,
    )
    p = link.state.latest["LOCAL_POSITION_NED"]
    att = link.state.latest.get("ATTITUDE")
    base = np.array([p.x, p.y, -plan.hover_m, 0.0, 0.0, att.yaw if att else 0.0])
    t0_ms = p.time_boot_ms

    def send(offs: np.ndarray) -> None:
        sp = base + offs
        link.setpoint(sp[0], sp[1], sp[2], sp[3], sp[4], sp[5])

    for _ in range(5):
        send(np.zeros(6))
        link.wait_message("LOCAL_POSITION_NED")
    if not link.set_mode(3).accepted:  # OFFBOARD
        raise RuntimeError(f"OFFBOARD refused: {link.state.texts[-2:]}")
    last_report = -1
    while True:
        m = link.wait_message("LOCAL_POSITION_NED", timeout_s=10)
        t = (m.time_boot_ms - t0_ms) / 1000.0
        if t >= plan.duration_s:
            break
        send(plan.offsets(t))
        k = int(max(0.0, t - plan.gap_s) // plan.per_channel_s)
        if k != last_report and k < 6:
            progress(f"exciting {CHANNELS[k]} ({k + 1}/6), t = {t:.0f} s of {plan.duration_s:.0f}")
            last_report = k
    if not link.land().accepted:
        raise RuntimeError("land refused")
    link.wait_for("landed", lambda st: not link.armed, 120)
    progress("landed")


def start_sitl(sysid: int, port: int, log_dir: Path, clock: str, seed: int) -> subprocess.Popen:
    """Start a ``tiltswarm sitl`` for the flight (``tiltswarm excite --start-sitl``)."""
    from sitl.launch import sitl_argv

    return subprocess.Popen(
        sitl_argv(sysid, port, clock, log_dir, ("--seed", str(seed))), stdout=subprocess.DEVNULL
    )
