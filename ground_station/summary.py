"""The mission summary (DESIGN.md contract for ``tiltswarm up --summary-json``), its table and
its figures, from what the ground station recorded. Pure apart from writing files.

Phases start at each formation step of the mission and at each supervisor decision on a lost or
re-admitted agent; a phase lasts until the next one or the end of the formation flight.
``settle_s`` counts from the phase start until every agent flying the formation stays within
:data:`SETTLE_TOLERANCE_M` of its slot ``r + h_i`` to the end of the phase; ``err_rms_m`` and
``err_max_m`` cover the rest of the phase after settling. Times are mission time (simulation
seconds since the formation flight began).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

SETTLE_TOLERANCE_M = 0.05


def _phase_starts(station) -> list[tuple[float, str]]:
    m = station.mission
    t0 = station.t0_s or 0.0
    starts = [
        (t, name)
        for (t, _), name in zip(m.formation, m.formation_names, strict=True)
        if t < m.duration_s
    ]
    if station.supervisor is not None:
        for loss in station.supervisor.losses:
            starts.append((loss.t_detected_s - t0, f"without {loss.agent}"))
            if loss.t_rejoined_s is not None:
                starts.append((loss.t_rejoined_s - t0, f"{loss.agent} rejoined"))
    return sorted(starts)


def phases(station) -> list[dict]:
    by_t: dict[float, list] = defaultdict(list)
    for s in station.samples:
        if s.flying:
            by_t[round(s.t_s, 6)].append(s.err_m)
    times = np.array(sorted(by_t))
    worst = np.array([max(by_t[t]) for t in times]) if times.size else np.zeros(0)
    starts = _phase_starts(station)
    end = station.mission.duration_s
    if station.t_land_mission_s is not None:
        end = min(end, station.t_land_mission_s)
    starts = [(t, n) for t, n in starts if t < end]
    out = []
    for k, (t_start, name) in enumerate(starts):
        t_end = starts[k + 1][0] if k + 1 < len(starts) else end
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
        out.append(rec)
    return out


def losses(station, phase_list: list[dict]) -> list[dict]:
    if station.supervisor is None:
        return []
    t0 = station.t0_s or 0.0
    out = []
    for loss in station.supervisor.losses:
        t_det = loss.t_detected_s - t0
        t_heard = loss.t_last_heard_s - t0
        injected = station.injected.get(loss.agent)
        t_lost = injected if injected is not None and injected <= t_det + 1e-9 else t_heard
        ph = next(
            (
                p
                for p in phase_list
                if p["name"] == f"without {loss.agent}" and abs(p["t_start_s"] - t_det) < 1e-3
            ),
            None,
        )
        reformed = None
        if ph is not None and ph["settle_s"] is not None:
            reformed = round(ph["t_start_s"] + ph["settle_s"], 4)
        out.append(
            {
                "agent": loss.agent,
                "t_lost_s": round(t_lost, 4),
                "t_last_heard_s": round(t_heard, 4),
                "t_detected_s": round(t_det, 4),
                "detect_latency_s": round(t_det - t_lost, 4),
                "t_reformed_s": reformed,
                "reason": loss.reason,
                "t_rejoined_s": None
                if loss.t_rejoined_s is None
                else round(loss.t_rejoined_s - t0, 4),
            }
        )
    return out


def summarize(station, extra: dict | None = None) -> dict:
    ph = phases(station)
    return {
        "mission": station.mission.name,
        "agents": list(station.mission.sysids),
        "mission_start_s": station.t0_s,  # ground-station (simulation) time of mission t = 0
        "phases": ph,
        "losses": losses(station, ph),
        "completed": bool(station.completed and station.failure is None and not station.aborted),
        "failure": station.failure or station.aborted,
        "design": station.design.to_dict(),
        "events": station.events,
        **(extra or {}),
    }


def _f(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def table(summary: dict) -> str:
    lines = [
        f"mission {summary['mission']!r}: agents {summary['agents']}",
        f"{'phase':<16}{'start s':>9}{'settle s':>10}{'err rms cm':>12}{'err max cm':>12}",
    ]
    for p in summary["phases"]:
        rms = None if p["err_rms_m"] is None else 100 * p["err_rms_m"]
        mx = None if p["err_max_m"] is None else 100 * p["err_max_m"]
        lines.append(
            f"{p['name']:<16}{p['t_start_s']:>9.2f}{_f(p['settle_s'], '.2f'):>10}"
            f"{_f(rms, '.2f'):>12}{_f(mx, '.2f'):>12}"
        )
    if summary["losses"]:
        lines.append(
            f"{'lost agent':<12}{'lost s':>8}{'detected s':>12}{'latency s':>11}"
            f"{'re-formed s':>13}  reason"
        )
        for loss in summary["losses"]:
            lines.append(
                f"{loss['agent']:<12}{loss['t_lost_s']:>8.2f}{loss['t_detected_s']:>12.2f}"
                f"{loss['detect_latency_s']:>11.3f}{_f(loss['t_reformed_s'], '.2f'):>13}"
                f"  {loss['reason']}"
            )
    d = summary["design"]
    lines.append(
        f"sigma {d['sigma']:.3f} (sigma* {d['sigma_star']:.3f}, limiting channel "
        f"{d['limiting_channel']}); slowest linear mode settles in "
        f"{d['settle_estimate_s']:.2f} s"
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
