"""What each ``vehicle<N>.mcap`` says: its MAVLink link counters, the end-to-end setpoint
latency, its mode / failsafe / fault events and its touchdown speeds."""

from __future__ import annotations

import numpy as np

from ground_station.view.report.logs import log_integrity
from tiltswarm.flightlog import FlightLog

#: The touchdown speed is the largest |v_down| this long before the touchdown [s].
TOUCHDOWN_WINDOW_S = 0.2


def vehicle_link(log: FlightLog) -> dict | None:
    """The vehicle's MAVLink counters at the end of its log (cumulative)."""
    msgs = log.topic("/vehicle/link")
    if not msgs:
        return None
    return {"t_s": round(msgs[-1].time_s, 4), **msgs[-1].data}


def setpoint_latency(log: FlightLog) -> dict:
    """End-to-end setpoint latency: each offboard setpoint's age on arrival [ms]."""
    ages = np.array(
        [
            m.data["age_ms"]
            for m in log.topic("/vehicle/setpoint_rx")
            if m.data.get("age_ms") is not None
        ],
        dtype=float,
    )
    if ages.size == 0:
        return {"n": 0, "median_ms": None, "p99_ms": None, "max_ms": None}
    return {
        "n": int(ages.size),
        "median_ms": float(np.median(ages)),
        "p99_ms": float(np.percentile(ages, 99)),
        "max_ms": float(ages.max()),
    }


def _mission_t(t_s: float, t0: float | None) -> float | None:
    return None if t0 is None else round(t_s - t0, 4)


def vehicle_events(log: FlightLog, t0: float | None) -> list[dict]:
    """``/vehicle/events`` (mode, failsafe, fault, command, text); ``t_mission_s`` when the
    vehicle's clock is the ground station's (``t0``: its mission start, else None)."""
    return [
        {
            "t_s": round(m.time_s, 4),
            "t_mission_s": _mission_t(m.time_s, t0),
            "kind": m.data.get("kind"),
            "mode": m.data.get("mode"),
            "severity": m.data.get("severity"),
            "text": m.data.get("text", ""),
        }
        for m in log.topic("/vehicle/events")
    ]


def touchdowns(log: FlightLog, t0: float | None) -> dict:
    """Each touchdown (``on_ground`` true after being airborne): the vertical velocity of the
    first sample on the ground and the largest ``|v_down|`` of the samples in the
    :data:`TOUCHDOWN_WINDOW_S` before it (true state)."""
    st = [
        (m.time_s, m.data)
        for m in log.topic("/vehicle/state")
        if m.data.get("on_ground") is not None
    ]
    out = []
    airborne = False
    for k, (t, d) in enumerate(st):
        if not d["on_ground"]:
            airborne = True
            continue
        if not airborne:
            continue
        airborne = False
        vds = [
            abs(dd["velocity_ned_m_s"][2])
            for tt, dd in st[:k]
            if t - TOUCHDOWN_WINDOW_S - 1e-9 <= tt and dd.get("velocity_ned_m_s") is not None
        ]
        vel = d.get("velocity_ned_m_s") or [None] * 3
        out.append(
            {
                "t_s": round(t, 4),
                "t_mission_s": _mission_t(t, t0),
                "vd_at_touchdown_m_s": vel[2],
                "max_abs_vd_m_s": max(vds) if vds else None,
                "position_ned_m": d.get("position_ned_m"),
            }
        )
    speeds = [x["max_abs_vd_m_s"] for x in out if x["max_abs_vd_m_s"] is not None]
    return {
        "touchdowns": out,
        "max_abs_vd_m_s": max(speeds) if speeds else None,
        "airborne_at_end": airborne,
        "state_samples": len(st),
    }


def vehicle_report(log: FlightLog, gs_t0: float | None) -> dict:
    lockstep = log.metadata.get("clock") == "lockstep"
    t0 = gs_t0 if lockstep else None
    return {
        "log": log_integrity(log),
        "clock": log.metadata.get("clock"),
        "link": vehicle_link(log),
        "setpoint_latency": setpoint_latency(log),
        "events": vehicle_events(log, t0),
        "touchdown": touchdowns(log, t0),
    }
