"""``tiltswarm report LOGDIR``: what happened in a run, from its MCAP logs alone.

Reads the ground station's ``gs.mcap`` and every ``vehicle<N>.mcap`` of the folder - any of
them may be missing or cut short (a crash, a ``kill -9``: :func:`~tiltswarm.flightlog.
read_flight_log` reads what is there and says so) - and reports:

- the ground station's events (``/gs/events``: stages, faults, lost / rejoined agents, topology
  decisions, refusals, warnings, stale / fresh neighbours, errors, aborts);
- the formation phases and the losses with their detection latencies, computed by
  :func:`ground_station.summary.formation_summary` - the code of the live summary, so the
  numbers are those of the run's ``--summary-json``;
- link statistics: the simulated impairment per link (``/gs/links``, cumulative: its last
  record counts) and each vehicle's MAVLink counters (``/vehicle/link``, cumulative too);
- per vehicle: the end-to-end setpoint latency (``/vehicle/setpoint_rx``: receive time minus
  the stamp of the telemetry the setpoint answers), the mode / failsafe / fault events
  (``/vehicle/events``), the vertical speed at each touchdown (``/vehicle/state``: the largest
  ``|v_down|`` in the :data:`TOUCHDOWN_WINDOW_S` before ``on_ground`` becomes true after the
  vehicle was airborne);
- per file: complete or cut short (and why), messages, last timestamp.

What the logs do not hold, and how it is recovered:

- The formation schedule (step times and names). It comes from the mission when one is known
  (``--mission FILE``, or the built-in mission when the log's mission name is its name) and is
  checked against the formation offsets ``h_i`` the nodes logged; otherwise the steps are
  inferred from those offsets: a change that no loss or rejoin decision explains (within
  :data:`RESPACE_WINDOW_S` after one) is a step, named ``formation 1``, ``formation 2``, ...,
  at the roundest time between the last sample with the old offsets and the first with the
  new ones. (Without the mission a first formation is taken to start at mission time 0.)
- The mission duration: the ``land`` stage event says it ("mission time 45 s reached").
- When a lost agent was last heard, which is its ``t_lost`` when no fault was injected on it:
  for a "link silent" loss the reason says how long nothing had come ("nothing for 0.30 s"),
  so it is the detection time minus that; for every other reason (EMERGENCY, CRITICAL, node
  liveliness, left OFFBOARD, HEARTBEATs missing while other messages arrive) the vehicle was
  still being heard when the supervisor decided, and the detection time stands for it (the
  live value is at most one control period earlier). ``t_last_heard_from`` says which.
- Event times are logged rounded to 0.1 ms: a phase start taken from one is moved onto the
  control-period sample it stands for.

Times are mission time where one is given (``t_mission_s``: simulation seconds since the
formation flight began), else the log's own clock (``t_s``). A vehicle's log runs on its
simulation clock, which under the lockstep clock (its ``clock`` metadata) is the ground
station's: its events then also get mission times.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ground_station.summary import clean, formation_lines, formation_summary
from tiltswarm.flightlog import FlightLog, read_flight_log

GS_LOG = "gs.mcap"
_VEHICLE_LOG = re.compile(r"^vehicle(\d+)\.mcap$")
#: The touchdown speed is the largest |v_down| this long before the touchdown [s].
TOUCHDOWN_WINDOW_S = 0.2
#: Logged event times are rounded to this [s]: a phase start within it of a sample is that sample.
EVENT_ROUNDING_S = 1e-4
#: An offset change this soon after a loss / rejoin decision is its re-spacing, not a step [s].
RESPACE_WINDOW_S = 1.0
DONE_TEXT = "done: every vehicle on the ground"
#: Text report: at most this many events of one kind are listed (the JSON holds them all).
MAX_EVENTS_PER_KIND = 12
#: Text report: with more links than this, the zenoh links are summed into one row.
MAX_LINK_ROWS = 16


class ReportError(ValueError):
    """Nothing to report on; the message names the folder."""


@dataclass
class RunLogs:
    """The flight logs of one run folder (None / absent: no such file)."""

    folder: Path
    gs: FlightLog | None = None
    vehicles: dict[int, FlightLog] = field(default_factory=dict)


def _read(path: Path) -> FlightLog:
    try:
        return read_flight_log(path)
    except OSError as exc:
        return FlightLog(path, complete=False, problem=f"unreadable: {exc}")


def read_logs(logdir: Path | str) -> RunLogs:
    """Every log of a run folder; :class:`ReportError` if it holds none."""
    folder = Path(logdir)
    if not folder.is_dir():
        raise ReportError(f"{folder}: no such folder")
    vehicles = {}
    for p in folder.glob("vehicle*.mcap"):
        m = _VEHICLE_LOG.match(p.name)
        if m and p.is_file():
            vehicles[int(m.group(1))] = p
    gs = folder / GS_LOG
    if not gs.is_file() and not vehicles:
        raise ReportError(f"{folder}: no flight logs in it (gs.mcap, vehicle<N>.mcap)")
    return RunLogs(
        folder,
        _read(gs) if gs.is_file() else None,
        {a: _read(p) for a, p in sorted(vehicles.items())},
    )


# ---------------------------------------------------------------- per file


def log_integrity(log: FlightLog) -> dict:
    times = [m.time_s for m in log.messages]
    return {
        "file": log.path.name,
        "status": "complete" if log.complete else "cut short",
        "complete": log.complete,
        "problem": log.problem or None,
        "bytes": log.path.stat().st_size if log.path.exists() else None,
        "messages": len(times),
        "first_time_s": round(min(times), 6) if times else None,
        "last_time_s": round(max(times), 6) if times else None,
    }


# ---------------------------------------------------------------- ground station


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


def agent_records(gs: FlightLog) -> dict[int, list[dict]]:
    """``/gs/agent<i>`` records by agent, in time order."""
    out: dict[int, list[dict]] = {}
    for m in gs.messages:
        if m.topic.startswith("/gs/agent"):
            try:
                a = int(m.topic[len("/gs/agent") :])
            except ValueError:
                continue
            if m.data.get("t_mission_s") is not None:
                out.setdefault(a, []).append(m.data)
    return dict(sorted(out.items()))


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


def formation_report(gs: FlightLog, events: list[dict], mission=None) -> dict:
    """Phases and losses (the summary's definitions and code) from the ground-station log."""
    agents = agent_records(gs)
    samples = [
        (
            d["t_mission_s"],
            math.nan if d.get("err_m") is None else d["err_m"],
            bool(d["flying"]),
            agent,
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


# ---------------------------------------------------------------- vehicles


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


# ---------------------------------------------------------------- the report


def build_report(logs: RunLogs, mission=None) -> dict:
    """Everything the module doc lists, as one JSON-ready document."""
    gs = logs.gs
    notes = []
    doc: dict = {"log_dir": str(logs.folder)}
    t0 = None
    if gs is None:
        notes.append("no gs.mcap: no ground-station events, phases, losses or link impairment")
        doc.update(
            mission=None,
            agents=sorted(logs.vehicles),
            mission_start_s=None,
            events=[],
            phases=None,
            losses=None,
            completed=None,
            failure=None,
            gs_links=None,
        )
    else:
        t0 = mission_start_s(gs)
        events = gs_events(gs, t0)
        topo = gs.topic("/gs/topology")
        agents = sorted(
            set(topo[0].data.get("agents", [])) if topo else set(agent_records(gs))
        ) or sorted(logs.vehicles)
        fr = formation_report(gs, events, mission)
        failure = next((e["text"] for e in events if e["kind"] in ("error", "abort")), None)
        done = any(e["kind"] == "stage" and e["text"] == DONE_TEXT for e in events)
        if not done and failure is None and not gs.complete:
            failure = f"the ground-station log is cut short ({gs.problem})"
        doc.update(
            mission=gs.metadata.get("mission"),
            agents=agents,
            mission_start_s=t0,
            events=events,
            event_counts=_counts(events),
            phases=fr.pop("phases"),
            losses=fr.pop("losses"),
            completed=bool(done and failure is None),
            failure=failure,
            formation=fr,
            gs_links=gs_links(gs),
        )
        if fr["formation_steps_warning"]:
            notes.append(fr["formation_steps_warning"])
        if t0 is None:
            notes.append("the mission clock never started: no formation flight in the log")
        missing = [a for a in agents if a not in logs.vehicles]
        if missing:
            notes.append(f"no vehicle log for agent {', '.join(map(str, missing))}")
    doc["vehicles"] = {str(a): vehicle_report(v, t0) for a, v in logs.vehicles.items()}
    files = ([gs] if gs is not None else []) + list(logs.vehicles.values())
    doc["logs"] = [log_integrity(f) for f in files]
    for f in doc["logs"]:
        if not f["complete"]:
            notes.append(f"{f['file']} is cut short: {f['problem']}")
    doc["notes"] = notes
    return clean(doc)


def _counts(events: list[dict]) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in events:
        out[e["kind"]] = out.get(e["kind"], 0) + 1
    return out


def _cell(x, fmt: str = "") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and fmt:
        return format(x, fmt)
    return str(x)


def grid(header: list[str], rows: list[list], align: str = "") -> list[str]:
    """A plain text table: ``align`` one of l / r per column (default: first l, others r)."""
    cells = [header, *rows]
    n = len(header)
    align = align or "l" + "r" * (n - 1)
    widths = [max(len(r[i]) for r in cells) for i in range(n)]
    lines = []
    for r in cells:
        parts = [
            r[i].ljust(widths[i]) if align[i] == "l" else r[i].rjust(widths[i]) for i in range(n)
        ]
        lines.append("  ".join(parts).rstrip())
    return lines


def _link_rows(links: dict, max_rows: int = MAX_LINK_ROWS) -> dict:
    """The links for the text table: all of them, or with many, the zenoh ones summed."""
    if len(links) <= max_rows:
        return links
    zen = {n: s for n, s in links.items() if n.startswith("zenoh/")}
    out = {n: s for n, s in links.items() if n not in zen}
    if zen:
        offered = sum(s.get("offered", 0) for s in zen.values())
        delivered = sum(s.get("delivered", 0) for s in zen.values())
        lost = sum(s.get("lost", 0) for s in zen.values())
        delay = sum((s.get("mean_delay_ms") or 0.0) * s.get("delivered", 0) for s in zen.values())
        out[f"zenoh/* ({len(zen)} links)"] = {
            "offered": offered,
            "delivered": delivered,
            "lost": lost,
            "loss_pct": 100.0 * lost / offered if offered else 0.0,
            "mean_delay_ms": delay / delivered if delivered else 0.0,
            "delay_max_s": max((s.get("delay_max_s") or 0.0) for s in zen.values()),
        }
    return out


def _event_rows(events: list[dict], per_kind: int = MAX_EVENTS_PER_KIND) -> tuple[list, dict]:
    shown: dict[str, int] = {}
    rows, skipped = [], {}
    for e in events:
        k = e["kind"]
        shown[k] = shown.get(k, 0) + 1
        if shown[k] > per_kind:
            skipped[k] = skipped.get(k, 0) + 1
            continue
        rows.append(
            [
                _cell(e["t_s"], ".2f"),
                _cell(e["t_mission_s"], ".2f"),
                k,
                _cell(e["agent"]),
                e["text"],
            ]
        )
    return rows, skipped


def format_report(doc: dict) -> str:
    """The readable text of a report document."""
    L: list[str] = []
    head = f"run {doc['log_dir']}"
    if doc.get("mission"):
        head += f": mission {doc['mission']!r}"
    head += f", agents {doc['agents']}"
    if doc.get("mission_start_s") is not None:
        head += f"; mission clock started at ground-station time {doc['mission_start_s']:.2f} s"
    L.append(head)

    L += ["", "log files"]
    L += grid(
        ["file", "status", "messages", "last t s", "problem"],
        [
            [
                f["file"],
                f["status"],
                str(f["messages"]),
                _cell(f["last_time_s"], ".2f"),
                f["problem"] or "",
            ]
            for f in doc["logs"]
        ],
        "llrrl",
    )

    if doc.get("phases") is not None:
        ev = doc["events"]
        L += ["", f"ground-station events ({len(ev)})"]
        rows, skipped = _event_rows(ev)
        L += grid(["gs t s", "mission s", "kind", "agent", "text"], rows, "rrlrl")
        for k, n in skipped.items():
            L.append(f"... and {n} more {k!r} events (all in the JSON)")
        fr = doc["formation"]
        L += ["", f"formation phases (steps: {fr['formation_steps_from']})"]
        L += formation_lines(doc["phases"], doc["losses"])
        if doc["losses"]:
            L.append(
                "t_lost: the fault injected, else the last time heard (from "
                + "; ".join(
                    sorted({f"agent {x['agent']}: {x['t_last_heard_from']}" for x in doc["losses"]})
                )
                + ")"
            )
        L.append(
            "mission completed"
            if doc["completed"]
            else f"mission NOT completed: {doc['failure'] or 'no end in the log'}"
        )

    gl = doc.get("gs_links")
    if gl:
        L += ["", f"simulated link impairment (cumulative at {gl['t_s']:.2f} s)"]
        shown = _link_rows(gl["links"])
        L += grid(
            ["link", "offered", "delivered", "lost", "loss %", "mean delay ms", "max delay s"],
            [
                [
                    name,
                    _cell(s.get("offered")),
                    _cell(s.get("delivered")),
                    _cell(s.get("lost")),
                    _cell(s.get("loss_pct"), ".2f"),
                    _cell(s.get("mean_delay_ms"), ".1f"),
                    _cell(s.get("delay_max_s"), ".3f"),
                ]
                for name, s in shown.items()
            ],
        )
        if len(shown) < len(gl["links"]):
            L.append("(the zenoh links one by one: in the JSON and links.png)")
        if gl.get("rejected"):
            refused = {
                a: {k: v for k, v in r.items() if v} for a, r in sorted(gl["rejected"].items())
            }
            refused = {a: r for a, r in refused.items() if r}
            L.append(f"inputs the ground station refused: {refused or 'none'}")

    vs = doc["vehicles"]
    if vs:
        L += ["", "vehicles (MAVLink counters at the end of each log; setpoint age on arrival)"]
        rows = []
        for a, v in vs.items():
            lk = v["link"] or {}
            sp = v["setpoint_latency"]
            td = v["touchdown"]
            landing = _cell(td["max_abs_vd_m_s"], ".2f")
            if td["airborne_at_end"]:
                landing += " (airborne at end)"
            reasons = ", ".join(f"{k} {n}" for k, n in sorted((lk.get("by_reason") or {}).items()))
            rows.append(
                [
                    a,
                    _cell(lk.get("rx_messages")),
                    _cell(lk.get("tx_messages")),
                    _cell(lk.get("bad_frames")),
                    _cell(lk.get("bad_signature")),
                    _cell(lk.get("rejected")),
                    _cell(sp["median_ms"], ".1f"),
                    _cell(sp["p99_ms"], ".1f"),
                    _cell(sp["max_ms"], ".1f"),
                    str(len(td["touchdowns"])),
                    landing,
                    reasons,
                ]
            )
        L += grid(
            [
                "vehicle",
                "rx",
                "tx",
                "bad frames",
                "bad sig",
                "rejected",
                "age med ms",
                "p99 ms",
                "max ms",
                "touchdowns",
                "|vd| m/s",
                "refused by reason",
            ],
            rows,
            "lrrrrrrrrrll",
        )
        L.append(
            f"|vd|: largest vertical speed in the {TOUCHDOWN_WINDOW_S:g} s before touchdown "
            "(the largest of the vehicle's touchdowns)"
        )
        L += ["", "vehicle mode / failsafe / fault events"]
        rows = [
            [
                a,
                _cell(e["t_s"], ".2f"),
                _cell(e["t_mission_s"], ".2f"),
                e["kind"] or "",
                e["text"],
            ]
            for a, v in vs.items()
            for e in v["events"]
            if e["kind"] in ("mode", "failsafe", "fault")
        ]
        L += grid(["vehicle", "t s", "mission s", "kind", "text"], rows, "lrrll")
    if doc["notes"]:
        L += ["", "notes"]
        L += [f"- {n}" for n in doc["notes"]]
    return "\n".join(L)


# ---------------------------------------------------------------- figures


def link_figure(links: dict, out_dir: Path) -> list[Path]:
    """Bar chart of the simulated impairment per link (loss by cause, delay), ``links.png``
    beside ``links.json`` holding the same numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(links)
    y = np.arange(len(names))
    fig, (ax1, ax2) = plt.subplots(
        1, 2, figsize=(11, 1.2 + 0.28 * len(names)), sharey=True, layout="constrained"
    )
    left = np.zeros(len(names))
    for kind in LOST_KINDS:
        pct = np.array(
            [
                100.0 * links[n].get(kind, 0) / links[n]["offered"]
                if links[n].get("offered")
                else 0
                for n in names
            ]
        )
        if pct.any():
            ax1.barh(y, pct, left=left, label=kind[len("lost_") :])
            left += pct
    ax1.set_yticks(y, names, fontsize=7)
    ax1.invert_yaxis()
    ax1.set_xlabel("lost [% of offered]")
    ax1.grid(alpha=0.3, axis="x")
    if left.any():
        ax1.legend(fontsize=7)
    mean = [links[n].get("mean_delay_ms") or 0.0 for n in names]
    mx = [1e3 * (links[n].get("delay_max_s") or 0.0) for n in names]
    ax2.barh(y, mean, label="mean")
    ax2.plot(mx, y, "k|", ms=8, label="max")
    ax2.set_xlabel("delay [ms]")
    ax2.grid(alpha=0.3, axis="x")
    ax2.legend(fontsize=7)
    fig.suptitle("simulated link impairment per link (cumulative, end of the run)")
    png = out_dir / "links.png"
    fig.savefig(png, dpi=120, bbox_inches="tight")
    plt.close(fig)
    js = out_dir / "links.json"
    js.write_text(json.dumps(clean(links), indent=1))
    return [png, js]


def report_figures(logs: RunLogs, doc: dict, out_dir: Path | str) -> list[Path]:
    """The mission figures (:func:`ground_station.figures.mission_figures`, from gs.mcap and the
    report's phases and losses) and, with ``/gs/links``, the link chart."""
    out_dir = Path(out_dir)
    written: list[Path] = []
    if logs.gs is not None and any(m.topic.startswith("/gs/agent") for m in logs.gs.messages):
        from ground_station.figures import mission_figures

        written += mission_figures(
            logs.gs.path, out_dir, {"phases": doc["phases"], "losses": doc["losses"]}
        )
    if doc.get("gs_links") and doc["gs_links"]["links"]:
        written += link_figure(doc["gs_links"]["links"], out_dir)
    return written


def report(
    logdir: Path | str,
    json_path: Path | str | None = None,
    figures_dir: Path | str | None = None,
    mission=None,
    echo=print,
) -> dict:
    """Read a run folder, print the report, write its JSON and figures; returns the document.
    ``mission``: the :class:`~ground_station.mission.Mission` flown, if known (phase names)."""
    logs = read_logs(logdir)
    doc = build_report(logs, mission)
    echo(format_report(doc))
    if figures_dir is not None:
        written = report_figures(logs, doc, figures_dir)
        doc["figures"] = [str(p) for p in written]
        echo(f"figures: {', '.join(doc['figures']) or 'none (no formation data in the logs)'}")
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(clean(doc), indent=1))
        echo(f"report: {json_path}")
    return doc
