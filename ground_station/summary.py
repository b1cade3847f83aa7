"""The mission summary (DESIGN.md contract for ``tiltswarm up --summary-json``), its table and
its figures, from what the ground station recorded. Pure apart from writing files.

Phases start at each formation step of the mission and at each supervisor decision on a lost or
re-admitted agent; a phase lasts until the next one or the end of the formation flight.
``settle_s`` counts from the phase start until every agent flying the formation stays within
:data:`SETTLE_TOLERANCE_M` of its slot ``r + h_i`` to the end of the phase; ``err_rms_m`` and
``err_max_m`` cover the rest of the phase after settling. The attitude beside it:
``att_settle_s`` until every agent's roll, pitch and yaw stay within
:data:`ATT_SETTLE_TOLERANCE_RAD` of the slot's, then ``att_err_rms_rad`` and ``att_err_max_rad``
(each ``[roll, pitch, yaw]``, over every agent) for the rest of the phase. Times are mission
time (simulation seconds since the formation flight began).

A loss was *lost* at the first fault injected on that agent since its previous loss (if one was
injected before the detection), else when the agent was last heard; ``detect_latency_s`` runs
from there to the supervisor's decision. The computation works on plain records
(:func:`formation_summary`): the live summary feeds it from the station, ``tiltswarm report``
(:mod:`ground_station.view.report`) from the logs, so both give the same numbers.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

import numpy as np

SETTLE_TOLERANCE_M = 0.05
#: An attitude within this of the slot's on roll, pitch and yaw is settled [rad] (1.1 deg).
ATT_SETTLE_TOLERANCE_RAD = 0.02


def attitude_error(y, slot) -> tuple[float, float, float]:
    """Roll, pitch and yaw of ``y`` minus those of the slot (six-number outputs), each wrapped
    to [-pi, pi]."""
    return tuple(
        math.remainder(float(a) - float(b), math.tau)
        for a, b in zip(y[3:6], slot[3:6], strict=True)
    )


# ---------------------------------------------------------------- the one implementation
# over plain records (mission time, seconds): the live summary feeds it from the station, the
# after-the-fact report (ground_station/view/report.py) from the logs.


#: Losses (or rejoins) detected this close together [s of mission time] are one event: one
#: phase ("without 5, 6"), as the supervisor makes them one topology change - the same
#: control tick or adjacent ones (two 20 ms periods, and a little for a late tick).
TOGETHER_S = 0.045


def grouped(times: Iterable[tuple[float, int]], together_s: float = TOGETHER_S):
    """``(t, agent)`` pairs as ``(t of the first, [agents])`` groups: each time within
    ``together_s`` of the one before it joins its group."""
    out: list[tuple[float, list[int]]] = []
    last = -math.inf
    for t, a in sorted(times):
        if out and t - last <= together_s + 1e-9:
            if a not in out[-1][1]:
                out[-1][1].append(a)
        else:
            out.append((t, [a]))
        last = t
    return out


def agents_text(agents: Iterable[int]) -> str:
    """``5, 6`` (sorted)."""
    return ", ".join(str(a) for a in sorted(agents))


def phase_starts(
    formation_steps: Iterable[tuple[float, str]], duration_s: float, loss_records: Iterable[dict]
) -> list[tuple[float, str]]:
    """``(t, name)`` of every phase: each formation step before ``duration_s``, each loss
    detection (``without N``) and each rejoin (``N rejoined``), in time order. Agents lost
    (or back) together - within :data:`TOGETHER_S` - make one phase (``without 5, 6``).

    ``loss_records``: dicts with ``agent``, ``t_detected_s`` and ``t_rejoined_s`` (or None).
    """
    loss_records = list(loss_records)
    starts = [(t, name) for t, name in formation_steps if t < duration_s]
    lost = grouped((x["t_detected_s"], x["agent"]) for x in loss_records)
    back = grouped(
        (x["t_rejoined_s"], x["agent"]) for x in loss_records if x.get("t_rejoined_s") is not None
    )
    starts += [(t, f"without {agents_text(g)}") for t, g in lost]
    starts += [(t, f"{agents_text(g)} rejoined") for t, g in back]
    return sorted(starts)


def loss_phase_of(name: str, agent: int) -> bool:
    """Whether phase ``name`` is a ``without ...`` phase that names ``agent``."""
    if not name.startswith("without "):
        return False
    return str(agent) in [x.strip() for x in name[len("without ") :].split(",")]


def lost_times(loss_records: Iterable[dict], faults: Iterable[tuple[float, int]]) -> list[float]:
    """When each loss (in detection order) began: the first fault injected on the agent since
    its previous loss was detected and at or before this detection, else its last-heard time."""
    faults = sorted(faults)
    prev_detected: dict[int, float] = {}
    out = []
    for loss in loss_records:
        a, t_det = loss["agent"], loss["t_detected_s"]
        since = prev_detected.get(a, -math.inf)
        injected = [t for t, fa in faults if fa == a and since < t <= t_det + 1e-9]
        prev_detected[a] = t_det
        out.append(injected[0] if injected else loss["t_last_heard_s"])
    return out


def fault_windows(
    loss_records: Iterable[dict], faults: Iterable[tuple[float, int]]
) -> list[tuple[int, float, float]]:
    """``(agent, t_lost_s, t_detected_s)`` of every loss: while the supervisor has not yet seen
    it, the faulty agent still flies its slot with a fault; its error then belongs to the loss,
    not to the phase (the phase figures leave it out, the loss row reports it)."""
    loss_records = list(loss_records)
    return [
        (loss["agent"], t0, loss["t_detected_s"])
        for loss, t0 in zip(loss_records, lost_times(loss_records, faults), strict=True)
    ]


def _in_window(agent: int, t_s: float, windows: list[tuple[int, float, float]]) -> bool:
    return any(a == agent and t0 - 1e-9 <= t_s < t1 - 1e-9 for a, t0, t1 in windows)


def phase_table(
    samples: Iterable[tuple[float, float, bool, int]],
    starts: list[tuple[float, str]],
    end_s: float,
    windows: list[tuple[int, float, float]] = (),
) -> list[dict]:
    """The phases (module doc) from every agent's ``(t_s, err_m, flying, agent)`` per control
    period - or ``(t_s, err_m, flying, agent, (roll, pitch, yaw) error)`` with the attitude
    (:func:`attitude_error`; None: not known) - the phase starts (:func:`phase_starts`) and the
    end of the formation flight, leaving out each agent's samples inside its fault windows
    (:func:`fault_windows`)."""
    by_t: dict[float, list] = defaultdict(list)
    by_t_att: dict[float, list] = defaultdict(list)
    for t_s, err_m, flying, agent, *att in samples:
        if flying and not (windows and _in_window(agent, t_s, windows)):
            by_t[round(t_s, 6)].append(err_m)
            if att and att[0] is not None:
                by_t_att[round(t_s, 6)].append(att[0])
    times = np.array(sorted(by_t))
    worst = np.array([max(by_t[t]) for t in times]) if times.size else np.zeros(0)
    att_times = np.array(sorted(by_t_att))
    att_worst = np.array([np.abs(by_t_att[t]).max() for t in att_times])
    starts = [(t, n) for t, n in starts if t < end_s]
    out = []
    for k, (t_start, name) in enumerate(starts):
        t_end = starts[k + 1][0] if k + 1 < len(starts) else end_s
        sel = (times >= t_start - 1e-9) & (times < t_end - 1e-9)
        ts, ws = times[sel], worst[sel]
        rec = {
            "name": name,
            "t_start_s": round(t_start, 4),
            "t_end_s": round(t_end, 4),
            "settle_s": None,
            "err_rms_m": None,
            "err_max_m": None,
        }
        if ts.size:
            bad = np.nonzero(ws > SETTLE_TOLERANCE_M)[0]
            first_ok = 0 if bad.size == 0 else bad[-1] + 1
            if first_ok < ts.size:
                rec["settle_s"] = round(float(ts[first_ok] - t_start), 4)
                errs = np.concatenate([by_t[t] for t in ts[first_ok:]])
                rec["err_rms_m"] = float(np.sqrt(np.mean(errs**2)))
                rec["err_max_m"] = float(errs.max())
            rec["err_max_during_m"] = float(ws.max())
        rec.update(_attitude_figures(by_t_att, att_times, att_worst, t_start, t_end))
        out.append(rec)
    return out


def _attitude_figures(by_t_att, times, worst, t_start: float, t_end: float) -> dict:
    """A phase's attitude figures (module doc); None where no attitude was recorded."""
    rec = {"att_settle_s": None, "att_err_rms_rad": None, "att_err_max_rad": None}
    sel = (times >= t_start - 1e-9) & (times < t_end - 1e-9)
    ts, ws = times[sel], worst[sel]
    if not ts.size:
        return rec
    bad = np.nonzero(ws > ATT_SETTLE_TOLERANCE_RAD)[0]
    first_ok = 0 if bad.size == 0 else bad[-1] + 1
    if first_ok < ts.size:
        rec["att_settle_s"] = round(max(0.0, float(ts[first_ok] - t_start)), 4)
        errs = np.abs(np.concatenate([by_t_att[t] for t in ts[first_ok:]]))
        rec["att_err_rms_rad"] = [float(v) for v in np.sqrt(np.mean(errs**2, axis=0))]
        rec["att_err_max_rad"] = [float(v) for v in errs.max(axis=0)]
    rec["att_err_max_during_rad"] = float(ws.max())
    return rec


def loss_table(
    loss_records: Iterable[dict],
    faults: Iterable[tuple[float, int]],
    phase_list: list[dict],
    samples: Iterable[tuple[float, float, bool, int]] = (),
) -> list[dict]:
    """One row per loss. ``loss_records`` (in detection order): dicts with ``agent``,
    ``t_last_heard_s``, ``t_detected_s``, ``reason``, ``t_rejoined_s`` (or None); ``faults``:
    ``(t_s, agent)`` of every fault injected; ``samples`` as for :func:`phase_table`.

    ``t_lost_s``: :func:`lost_times`. ``t_reformed_s``: when the phase the loss opened settled
    (None: it did not). ``fault_window_err_max_m``: the agent's largest error from ``t_lost_s``
    to the detection (left out of the phases; None: no sample in the window).
    """
    loss_records = list(loss_records)
    samples = list(samples)
    out = []
    for loss, t_lost in zip(loss_records, lost_times(loss_records, faults), strict=True):
        a, t_det, t_heard = loss["agent"], loss["t_detected_s"], loss["t_last_heard_s"]
        in_window = [
            e
            for t, e, fl, ag, *_ in samples
            if ag == a and fl and t_lost - 1e-9 <= t < t_det - 1e-9 and math.isfinite(e)
        ]
        ph = next(
            (
                p
                for p in phase_list
                if loss_phase_of(p["name"], a) and -1e-3 < t_det - p["t_start_s"] <= TOGETHER_S
            ),
            None,
        )
        reformed = None
        if ph is not None and ph["settle_s"] is not None:
            reformed = round(ph["t_start_s"] + ph["settle_s"], 4)
        t_rej = loss.get("t_rejoined_s")
        out.append(
            {
                "agent": a,
                "t_lost_s": round(t_lost, 4),
                "t_last_heard_s": round(t_heard, 4),
                "t_detected_s": round(t_det, 4),
                "detect_latency_s": round(t_det - t_lost, 4),
                "t_reformed_s": reformed,
                "reason": loss["reason"],
                "t_rejoined_s": None if t_rej is None else round(t_rej, 4),
                "fault_window_err_max_m": max(in_window) if in_window else None,
            }
        )
    return out


def formation_summary(
    samples: Iterable[tuple[float, float, bool]],
    formation_steps: Iterable[tuple[float, str]],
    duration_s: float,
    end_s: float,
    loss_records: list[dict],
    faults: Iterable[tuple[float, int]],
) -> dict:
    """``{"phases", "losses", "fault_windows"}`` of the summary from plain records (see the
    functions above; ``samples``: ``(t_s, err_m, flying, agent)``)."""
    samples, faults = list(samples), list(faults)
    windows = fault_windows(loss_records, faults)
    starts = phase_starts(formation_steps, duration_s, loss_records)
    ph = phase_table(samples, starts, end_s, windows)
    return {
        "phases": ph,
        "losses": loss_table(loss_records, faults, ph, samples),
        "fault_windows": [
            {"agent": a, "t_start_s": round(t0, 4), "t_end_s": round(t1, 4)}
            for a, t0, t1 in windows
        ],
    }


# ---------------------------------------------------------------- from a live ground station


def _station_losses(station) -> list[dict]:
    if station.supervisor is None:
        return []
    t0 = station.t0_s or 0.0
    return [
        {
            "agent": loss.agent,
            "t_last_heard_s": loss.t_last_heard_s - t0,
            "t_detected_s": loss.t_detected_s - t0,
            "reason": loss.reason,
            "t_rejoined_s": None if loss.t_rejoined_s is None else loss.t_rejoined_s - t0,
        }
        for loss in station.supervisor.losses
    ]


def _station_faults(station) -> list[tuple[float, int]]:
    """Every fault injected: the event log's (rounded) times, the first of each agent exact."""
    faults = [
        (e["t_mission_s"], e["agent"])
        for e in station.events
        if e["kind"] == "fault" and e["agent"] is not None and e["t_mission_s"] is not None
    ]
    for a, t in station.injected.items():
        mine = [f for f in faults if f[1] == a]
        if mine:
            faults.remove(min(mine))
        faults.append((t, a))
    return sorted(faults)


def _station_end_s(station) -> float:
    end = station.mission.duration_s
    if station.t_land_mission_s is not None:
        end = min(end, station.t_land_mission_s)
    return end


def station_diverged(station) -> dict | None:
    """The summary's ``diverged``: when and why the supervisor held a diverging formation
    (None: it did not)."""
    sup = station.supervisor
    d = getattr(sup, "diverged", None) if sup is not None else None
    if d is None:
        return None
    t0 = station.t0_s or 0.0
    return {
        "t_mission_s": round(d.t_s - t0, 4),
        "agents": list(d.agents),
        "rule": d.rule,
        "figure": d.figure,
        "text": d.text,
        "t_land_s": None
        if station.t_land_mission_s is None
        else round(station.t_land_mission_s, 4),
    }


#: The phase that starts when the supervisor holds a diverged formation.
HELD_PHASE = "held (diverged)"


def station_formation(station) -> dict:
    """:func:`formation_summary` of a live ground station."""
    steps = list(station.mission.formation_steps)
    div = station_diverged(station)
    if div is not None:
        steps.append((div["t_mission_s"], HELD_PHASE))
    return formation_summary(
        (
            (s.t_s, s.err_m, s.flying, s.agent, getattr(s, "att_err_rad", None))
            for s in station.samples
        ),
        steps,
        station.mission.duration_s,
        _station_end_s(station),
        _station_losses(station),
        _station_faults(station),
    )


def station_clock(station, clock: str) -> dict:
    """The summary's ``clock`` record: requested and achieved (the station's ticks and each
    vehicle's telemetry stamps against wall time; :mod:`tiltswarm.clock_rate`)."""
    from tiltswarm.clock_rate import clock_summary

    vehicles = station.vehicle_factors()
    out = clock_summary(clock, station.clock.factor, vehicles)
    out["station_late_ticks"] = station.late_ticks  # realtime: ticks > one period late
    out["station_late_max_ms"] = round(station.late_max_s * 1e3, 1)
    stalls = station_stall_list(station)
    out["station_stall_count"] = len(stalls)  # realtime: pauses the station did not listen
    out["station_stall_max_ms"] = max((s["ms"] for s in stalls), default=0.0)
    out["station_stall_total_ms"] = round(sum(s["ms"] for s in stalls), 1)
    # every pause, [mission time of its start (None: before the formation), ms]
    out["station_stall_spans"] = [[s["t_mission_s"], s["ms"]] for s in stalls]
    return out


def station_stall_list(station) -> list[dict]:
    """Every interval in which the station did not listen (realtime; ``t_s``,
    ``t_mission_s``, ``ms``, ``shard``): the coordinator's record, or a lone shard's."""
    stalls = getattr(station, "stalls", None) or []
    if stalls and isinstance(stalls[0], tuple):  # a shard's own (start, end) pairs
        t0 = station.t0_s
        return [
            {
                "t_s": round(a, 4),
                "t_mission_s": None if t0 is None else round(a - t0, 4),
                "ms": round((b - a) * 1e3, 1),
                "shard": station.name,
            }
            for a, b in stalls
        ]
    return list(stalls)


def station_stalls(station) -> list[dict]:
    """The summary's ``station_stalls``: the station's pauses of a heartbeat window or more
    (each an event of its own, never a loss; the shorter ones are counted in ``clock``)."""
    window = station.mission.heartbeat_window_s
    return [s for s in station_stall_list(station) if s["ms"] >= window * 1e3 - 1e-6]


def summarize(station, extra: dict | None = None) -> dict:
    fs = station_formation(station)
    return {
        "mission": station.mission.name,
        "agents": list(station.mission.sysids),
        "mission_start_s": station.t0_s,  # ground-station (simulation) time of mission t = 0
        **fs,
        "completed": bool(station.completed and station.failure is None and not station.aborted),
        "failure": station.failure or station.aborted,
        "diverged": station_diverged(station),
        "design": station.design.to_dict(),
        "events": station.events,
        "links": station.mission.links.to_dict(),  # the simulated impairment flown
        "link_stats": station.link_stats(),
        "rejected": station.rejected(),
        "station_stalls": station_stalls(station),
        **(extra or {}),
    }


def _f(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def formation_lines(phase_list: list[dict], loss_list: list[dict]) -> list[str]:
    """The phase table and, if any agent was lost, the loss table (text lines). The attitude
    columns give the worst of roll, pitch and yaw."""
    lines = [
        f"{'phase':<16}{'start s':>9}{'settle s':>10}{'err rms cm':>12}{'err max cm':>12}"
        f"{'att settle s':>14}{'att rms deg':>13}{'att max deg':>13}"
    ]
    for p in phase_list:
        rms = None if p["err_rms_m"] is None else 100 * p["err_rms_m"]
        mx = None if p["err_max_m"] is None else 100 * p["err_max_m"]
        a_rms, a_max = p.get("att_err_rms_rad"), p.get("att_err_max_rad")
        a_rms = None if a_rms is None else math.degrees(max(a_rms))
        a_max = None if a_max is None else math.degrees(max(a_max))
        lines.append(
            f"{p['name']:<16}{p['t_start_s']:>9.2f}{_f(p['settle_s'], '.2f'):>10}"
            f"{_f(rms, '.2f'):>12}{_f(mx, '.2f'):>12}{_f(p.get('att_settle_s'), '.2f'):>14}"
            f"{_f(a_rms, '.2f'):>13}{_f(a_max, '.2f'):>13}"
        )
    if loss_list:
        lines.append(
            f"{'lost agent':<12}{'lost s':>8}{'detected s':>12}{'latency s':>11}"
            f"{'re-formed s':>13}{'err until detected cm':>23}  reason"
        )
        for loss in loss_list:
            w = loss.get("fault_window_err_max_m")
            lines.append(
                f"{loss['agent']:<12}{loss['t_lost_s']:>8.2f}{loss['t_detected_s']:>12.2f}"
                f"{loss['detect_latency_s']:>11.3f}{_f(loss['t_reformed_s'], '.2f'):>13}"
                f"{_f(None if w is None else 100 * w, '.2f'):>23}  {loss['reason']}"
            )
        lines.append(
            "(a lost agent's error from the loss to its detection is left out of the phases)"
        )
    return lines


def table(summary: dict) -> str:
    lines = [
        f"mission {summary['mission']!r}: agents {summary['agents']}",
        *formation_lines(summary["phases"], summary["losses"]),
    ]
    d = summary["design"]
    lines.append(
        f"sigma {d['sigma']:.3f} (sigma* {d['sigma_star']:.3f}, limiting channel "
        f"{d['limiting_channel']}); slowest linear mode settles in "
        f"{d['settle_estimate_s']:.2f} s"
    )
    div = summary.get("diverged")
    if div:
        lines.append(
            f"DIVERGED at t {div['t_mission_s']:.2f} s: {div['text']}; held, landing from "
            f"t {_f(div['t_land_s'], '.2f')} s"
        )
    ck = summary.get("clock")
    if isinstance(ck, dict) and ck.get("achieved_min") is not None:
        lines.append(
            f"clock {ck['requested']}: achieved {ck['achieved_min']:.2f}x at worst, "
            f"{ck['achieved_median']:.2f}x median (simulated s per wall s)"
        )
    stalls = summary.get("station_stalls") or []
    if stalls:
        worst = max(x["ms"] for x in stalls)
        lines.append(
            f"station stalled {len(stalls)} time(s) for a heartbeat window or more (worst "
            f"{worst:.0f} ms): loss checks deferred, nobody lost for it; this machine may not "
            "fly this swarm in real time (--clock lockstep flies it exactly)"
        )
    lines.append("completed" if summary["completed"] else f"NOT completed: {summary['failure']}")
    return "\n".join(lines)


def write_json(summary: dict, path: Path | str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(clean(summary), indent=1))


def clean(x):
    """JSON-ready: non-finite floats become null, numpy scalars plain numbers."""
    if isinstance(x, dict):
        return {str(k): clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def agent_records(gs) -> dict[int, list[dict]]:
    """``/gs/agent<i>`` records of a ground-station log (a :class:`tiltswarm.flightlog.FlightLog`)
    by agent, in time order."""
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
