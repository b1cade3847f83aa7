"""What the ground station's ``gs.mcap`` says: its events, the mission clock's start, the
formation phases and schedule, the losses and their detection latencies, the simulated link
impairment (the package doc says how what the log does not hold is recovered)."""

from __future__ import annotations

import json
import math
import re

import numpy as np

from ground_station.summary import HELD_PHASE, agent_records, attitude_error, formation_summary
from tiltswarm.flightlog import FlightLog

#: Logged event times are rounded to this [s]: a phase start within it of a sample is that sample.
EVENT_ROUNDING_S = 1e-4
#: An offset change this soon after a loss / rejoin decision is its re-spacing, not a step [s].
RESPACE_WINDOW_S = 1.0
DONE_TEXT = "done: every vehicle on the ground"


def mission_start_s(gs: FlightLog) -> float | None:
    """Ground-station time of mission t = 0: the ``formation`` stage event, else the first
    agent record (its log time minus its mission time)."""
    for m in gs.topic("/gs/events"):
        if m.data.get("kind") == "stage" and str(m.data.get("text", "")).startswith("formation"):
            return round(m.time_s, 6)
    firsts = [
        m.time_s - m.data["t_mission_s"]
        for m in gs.messages
        if m.topic.startswith("/gs/agent") and m.data.get("t_mission_s") is not None
    ][:1]
    return round(firsts[0], 6) if firsts else None


def gs_events(gs: FlightLog, t0: float | None) -> list[dict]:
    """The ground station's events as the summary lists them (``t_mission_s`` None before the
    mission clock started; ``t_s``: ground-station time)."""
    out = []
    for m in gs.topic("/gs/events"):
        d = m.data
        tm = d.get("t_mission_s")
        if tm is not None and tm < 0 and (t0 is None or m.time_s < t0 - 1e-6):
            tm = None  # the station logs -1 before the mission clock starts
        out.append(
            {
                "t_s": round(m.time_s, 4),
                "t_mission_s": tm,
                "kind": d.get("kind"),
                "agent": d.get("agent"),
                "text": d.get("text", ""),
            }
        )
    return out


def _snap(t: float, times: np.ndarray, tol: float = EVENT_ROUNDING_S) -> float:
    """The sample time within ``tol`` of ``t`` (a rounded logged time), else ``t``."""
    if times.size == 0:
        return t
    k = int(np.searchsorted(times, t))
    near = [times[j] for j in (k - 1, k) if 0 <= j < times.size]
    best = min(near, key=lambda x: abs(x - t))
    return float(best) if abs(best - t) <= tol + 1e-12 else t


_SILENT = re.compile(r"nothing for ([0-9.]+) s")
_WINDOW = re.compile(r"\(window ([0-9.]+) s\)")
_DURATION = re.compile(r"mission time ([0-9.eE+-]+) s reached")


def loss_records(events: list[dict], times: np.ndarray) -> list[dict]:
    """The supervisor's losses from its ``lost`` / ``rejoined`` events (module doc: how the
    last-heard time is recovered), for :func:`~ground_station.summary.formation_summary`."""
    out: list[dict] = []
    for e in events:
        if e["agent"] is None or e["t_mission_s"] is None:
            continue
        if e["kind"] == "lost":
            t_det = _snap(e["t_mission_s"], times)
            silent = _SILENT.search(e["text"]) if e["text"].startswith("link silent") else None
            if silent:
                heard = _snap(t_det - float(silent.group(1)), times, 0.005)
                source = "the reason (silent for)"
            else:
                heard, source = t_det, "the detection (still heard then)"
            out.append(
                {
                    "agent": e["agent"],
                    "t_last_heard_s": heard,
                    "t_detected_s": t_det,
                    "reason": e["text"],
                    "t_rejoined_s": None,
                    "t_last_heard_from": source,
                }
            )
        elif e["kind"] == "rejoined":
            for loss in reversed(out):
                if loss["agent"] == e["agent"] and loss["t_rejoined_s"] is None:
                    loss["t_rejoined_s"] = _snap(e["t_mission_s"], times)
                    break
    return out


def _differs(h, prev) -> bool:
    if h is None or prev is None or len(h) != len(prev):
        return False
    pairs = zip(h, prev, strict=True)
    return any(a is not None and b is not None and abs(a - b) > 1e-9 for a, b in pairs)


def offset_changes(agents: dict[int, list[dict]]) -> list[tuple[float, float]]:
    """``(t_old, t_new)`` of every change of the logged formation offsets, the agents' changes
    of one moment merged: the last sample with the old offsets and the first with the new."""
    changes = []
    for recs in agents.values():
        prev = None
        for d in recs:
            h = d.get("h")
            if h is None:
                continue
            if prev is not None and _differs(h, prev[1]):
                changes.append((prev[0], d["t_mission_s"]))
            prev = (d["t_mission_s"], h)
    merged: list[list[float]] = []
    for lo, hi in sorted(changes, key=lambda c: (c[1], c[0])):
        if merged and lo < merged[-1][1] - 1e-9:  # overlaps: the same moment
            merged[-1] = [max(merged[-1][0], lo), min(merged[-1][1], hi)]
        else:
            merged.append([lo, hi])
    return [(lo, hi) for lo, hi in merged]


def _roundest(lo: float, hi: float) -> float:
    """The number with the fewest decimals in ``(lo, hi]``."""
    for d in range(7):
        q = 10.0**-d
        k = math.floor(lo / q)
        c = round(k * q, d)
        while c <= lo:
            k += 1
            c = round(k * q, d)
        if c <= hi + 1e-12:
            return c
    return hi


def _distinct_steps(mission, end_s: float) -> list[float]:
    out, prev = [], None
    for t, h in mission.formation:
        if prev is not None and t < end_s and h != prev:
            out.append(t)
        prev = h
    return out


def formation_schedule(
    agents: dict[int, list[dict]],
    decisions: list[float],
    end_s: float,
    mission=None,
    mission_source: str = "",
) -> tuple[list[tuple[float, str]], str, str | None]:
    """``([(t, name)], where the schedule came from, a warning or None)``: the mission's
    schedule if it agrees with the logged offsets, else the inferred one (module doc)."""

    def explained(hi: float) -> bool:
        return any(d - EVENT_ROUNDING_S <= hi <= d + RESPACE_WINDOW_S for d in decisions)

    changes = [(lo, hi) for lo, hi in offset_changes(agents) if not explained(hi)]
    inferred = [(0.0, "formation 1")] + [
        (_roundest(lo, hi), f"formation {k + 2}") for k, (lo, hi) in enumerate(changes)
    ]
    source = "inferred from the formation offsets the nodes logged"
    if mission is None:
        return inferred, source, None
    t_last = max((r[-1]["t_mission_s"] for r in agents.values() if r), default=-math.inf)
    steps = _distinct_steps(mission, min(end_s, t_last + 1e-9))
    problems = []
    if set(agents) - set(mission.sysids):
        problems.append(f"agents {sorted(set(agents) - set(mission.sysids))} not in it")
    for lo, hi in changes:
        if not any(lo - 1e-6 < t <= hi + 1e-6 for t in steps):
            problems.append(f"an offset change at {hi:.2f} s that is no formation step")
    for t in steps:
        if not explained(t) and not any(lo - 1e-6 < t <= hi + 1e-6 for lo, hi in changes):
            problems.append(f"no offset change at its step at {t:g} s")
    if problems:
        warning = f"the schedule of {mission_source} does not match the log: " + "; ".join(
            problems[:3]
        )
        return inferred, source, warning
    names = mission.formation_names or tuple(
        f"formation {k + 1}" for k in range(len(mission.formation))
    )
    return (
        [(t, n) for (t, _), n in zip(mission.formation, names, strict=True)],
        mission_source,
        None,
    )


def _known_mission(name: str | None, mission):
    if mission is not None:
        return mission, f"mission {mission.name!r} (given)"
    from ground_station.mission import default_mission

    m = default_mission()
    if name is not None and name == m.name:
        return m, "the built-in mission"
    return None, ""


def _attitude_error(d: dict):
    """A record's roll, pitch and yaw error to its slot (None: a log without them)."""
    y, slot = d.get("y"), d.get("slot")
    if y is None or slot is None or len(y) < 6 or len(slot) < 6:
        return None
    return attitude_error(y, slot)


def formation_report(gs: FlightLog, events: list[dict], mission=None) -> dict:
    """Phases and losses (the summary's definitions and code) from the ground-station log."""
    agents = agent_records(gs)
    samples = [
        (
            d["t_mission_s"],
            math.nan if d.get("err_m") is None else d["err_m"],
            bool(d["flying"]),
            agent,
            _attitude_error(d),
        )
        for agent, recs in agents.items()
        for d in recs
    ]
    times = np.array(sorted({s[0] for s in samples}))
    losses = loss_records(events, times)
    known, known_source = _known_mission(gs.metadata.get("mission"), mission)
    land = next((e for e in events if e["kind"] == "stage" and e["text"].startswith("land")), None)
    duration = None
    if known is not None:
        duration = known.duration_s
    elif gs.metadata.get("duration_s"):
        duration = float(gs.metadata["duration_s"])
    elif land is not None and (m := _DURATION.search(land["text"])):
        duration = float(m.group(1))
    t_land = None
    if land is not None and land["t_mission_s"] is not None:
        t_land = _snap(land["t_mission_s"], times)
    ends = [x for x in (duration, t_land) if x is not None]
    end = min(ends) if ends else (float(times[-1]) + 1e-6 if times.size else 0.0)
    decisions = [
        x for loss in losses for x in (loss["t_detected_s"], loss["t_rejoined_s"]) if x is not None
    ]
    logged = gs.metadata.get("formations")
    if known is None and logged:  # the ground station wrote its schedule into the log
        steps = [(float(t), str(n)) for t, n in json.loads(logged)]
        source, warning = "the ground-station log's metadata", None
    else:
        steps, source, warning = formation_schedule(agents, decisions, end, known, known_source)
    faults = [
        (e["t_mission_s"], e["agent"])
        for e in events
        if e["kind"] == "fault" and e["agent"] is not None and e["t_mission_s"] is not None
    ]
    held = next(
        (e for e in events if e["kind"] == "diverged" and e["t_mission_s"] is not None), None
    )
    if held is not None:  # the supervisor held a diverging formation: the summary's phase
        steps = [*steps, (held["t_mission_s"], HELD_PHASE)]
    fs = formation_summary(
        samples, steps, duration if duration is not None else end, end, losses, faults
    )
    for row, rec in zip(fs["losses"], losses, strict=True):
        row["t_last_heard_from"] = rec["t_last_heard_from"]
    window = next((float(m.group(1)) for e in events if (m := _WINDOW.search(e["text"]))), None)
    if window is None and gs.metadata.get("heartbeat_window_s"):
        window = float(gs.metadata["heartbeat_window_s"])
    if window is None and known is not None:
        window = known.heartbeat_window_s
    return {
        **fs,
        "formation_steps": [{"t_s": t, "name": n} for t, n in steps],
        "formation_steps_from": source,
        "formation_steps_warning": warning,
        "duration_s": duration,
        "t_land_s": None if t_land is None else round(t_land, 4),
        "heartbeat_window_s": window,
        "samples": len(samples),
    }


def gs_links(gs: FlightLog) -> dict | None:
    """The simulated link impairment per link, from the last (cumulative) ``/gs/links``."""
    msgs = gs.topic("/gs/links")
    if not msgs:
        return None
    last = msgs[-1]
    links = {}
    for name, st in sorted((last.data.get("links") or {}).items()):
        st = dict(st)
        lost = st.get("lost")
        if lost is None:
            lost = sum(st.get(k, 0) for k in LOST_KINDS)
            st["lost"] = lost
        if st.get("loss_pct") is None:
            st["loss_pct"] = 100.0 * lost / st["offered"] if st.get("offered") else 0.0
        links[name] = st
    plan = gs.metadata.get("links")
    return {
        "t_s": round(last.time_s, 4),
        "records": len(msgs),
        "links": links,
        "rejected": last.data.get("rejected"),
        "plan": json.loads(plan) if plan else None,  # the impairment configured
    }


LOST_KINDS = ("lost_random", "lost_burst", "lost_blackout", "lost_partition")
