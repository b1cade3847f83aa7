"""What the model predicts a mission flies: per formation phase the settling time in the 5 cm
band and the RMS / peak error after it, beside what a run flew. Pure (no sockets).

Consumes: a mission (graph, pinning, reference and formation schedules, faults, uncertainty,
controller, law, control period, ``max_increment``), a model of the vehicle's closed loop (a
MODEL.toml; default the one the mission designs with) and sigma (default the design's, i.e. the
one flown); for :func:`compare` a run's summary (``tiltswarm up --summary-json``).
Publishes: :func:`predict_phases` - the summary's phase table (``name``, ``t_start_s``,
``t_end_s``, ``settle_s``, ``err_rms_m``, ``err_max_m``, ``err_max_during_m``) computed by
:func:`ground_station.summary.phase_table` on a simulated flight - and :func:`compare`, the
flown-versus-predicted table.

The simulated flight is :func:`ground_station.design.sampled.simulate_sampled`, the one
simulation of the discrete loop the ground station runs (the law of
:class:`ground_station.analysis.formation_law.FormationNode` in every form, the clip, the loop
delay, the perturbed plants, the losses and the re-formation; its doc). This module turns it into
the summary's terms: the error of an agent is its distance from its slot in x, y, z, from the
output its node read, sampled from one control period in (the ground station's first sample);
the phases start at the formation steps and at the losses' detection / rejoin times, the
faulty agent's samples inside its fault window are left out (as in the summary). With
``losses`` (a summary's ``losses``, :func:`summary_losses`) the flown detection and rejoin
times are used instead of the predicted ones (a detected fault one heartbeat window after it
is injected, :func:`ground_station.design.sampled.losses_from_faults`).

Model delay. A MODEL.toml may carry a top-level ``delay_s``: the loop delay its identification
found beyond the model (``ground_station/sitl_model_lag.toml``: the model was identified from
the setpoints the nodes sent to the telemetry they read, so it carries the whole loop's lag and
``delay_s`` = 0). Without it the design's ``delay_steps`` (the mission's ``law.delay_s`` plus
the link latency) stand for the lag the model leaves out.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ground_station.design.gate import builtin_model_path
from ground_station.design.sampled import (
    DETECTED_FAULTS,
    losses_from_faults,
    model_delay_s,
    simulate_sampled,
)
from ground_station.mission import CHANNELS, Mission
from ground_station.summary import fault_windows, phase_starts, phase_table

__all__ = [
    "DETECTED_FAULTS",
    "TOLERANCE",
    "compare",
    "lag_model_path",
    "losses_from_faults",
    "model_delay_s",
    "predict_phases",
    "summary_losses",
    "table_lines",
]

#: A prediction is "within" when each of settle, RMS and peak error is within this fraction.
TOLERANCE = 0.20
LAG_MODEL = "sitl_model_lag.toml"


def lag_model_path() -> Path:
    return builtin_model_path().with_name(LAG_MODEL)


def predict_phases(
    mission: Mission,
    model_path: Path | str | None = None,
    sigma: float | None = None,
    *,
    delay_steps: int | None = None,
    losses: list[dict] | None = None,
    clip: bool = True,
    the_design=None,
    channels: bool = False,
) -> list[dict]:
    """The summary's phase table of the simulated flight (module doc); ``model_path`` default
    the mission's design model, ``sigma`` default the design's (the one flown). ``channels``:
    each phase also gets ``channels``, per channel the RMS and peak |error| of the flying
    agents over the whole phase (``err_rms``, ``err_peak``)."""
    resp = simulate_sampled(
        mission, sigma, the_design, model=model_path, delay_steps=delay_steps, losses=losses,
        clip=clip,
    )  # fmt: skip
    losses = list(resp.losses)
    t_s, e, fly = resp.t_s[1:], resp.error[1:], resp.flying[1:]  # the first sample: one in
    err = np.linalg.norm(e[:, :, :3], axis=2)
    samples = [
        (float(t), float(err[k, i]), bool(fly[k, i]), a)
        for k, t in enumerate(t_s)
        for i, a in enumerate(resp.agents)
    ]
    faults = [(f.t_s, f.agent) for f in mission.faults]
    starts = phase_starts(mission.formation_steps, mission.duration_s, losses)
    phases = phase_table(samples, starts, mission.duration_s, fault_windows(losses, faults))
    if channels:
        for ph in phases:
            sel = (t_s >= ph["t_start_s"] - 1e-9) & (t_s < ph["t_end_s"] - 1e-9)
            ph["channels"] = {}
            for j, c in enumerate(CHANNELS):
                v = np.abs(e[sel][:, :, j])[fly[sel]]
                ph["channels"][c] = {
                    "err_rms": float(np.sqrt(np.mean(v**2))) if v.size else None,
                    "err_peak": float(v.max()) if v.size else None,
                }
    return phases


def _ratio(pred, flown):
    if pred is None or flown is None:
        return None
    if flown == 0:
        return 1.0 if pred == 0 else math.inf
    return pred / flown


def compare(summary: dict, predicted: list[dict], tolerance: float = TOLERANCE) -> list[dict]:
    """Per phase of the summary (matched to a predicted phase by name, in order): flown,
    predicted, their ratio (predicted / flown) and ``within`` (every ratio within
    ``tolerance`` of 1; a quantity one side has and the other has not is a miss)."""
    pool = list(predicted)
    out = []
    for ph in summary["phases"]:
        p = next((q for q in pool if q["name"] == ph["name"]), None)
        if p is not None:
            pool.remove(p)
        row = {"name": ph["name"], "t_start_s": ph["t_start_s"], "within": p is not None}
        for q in ("settle_s", "err_rms_m", "err_max_m"):
            f = ph.get(q)
            v = None if p is None else p.get(q)
            rt = _ratio(v, f)
            ok = (f is None and v is None) or (rt is not None and abs(rt - 1.0) <= tolerance)
            row[q] = {"flown": f, "predicted": v, "ratio": rt, "within": ok}
            row["within"] = row["within"] and ok
        out.append(row)
    return out


def summary_losses(summary: dict) -> list[dict]:
    """The losses of a run's summary in the form :func:`predict_phases` takes."""
    return [
        {
            "agent": x["agent"],
            "t_last_heard_s": x["t_last_heard_s"],
            "t_detected_s": x["t_detected_s"],
            "reason": x["reason"],
            "t_rejoined_s": x.get("t_rejoined_s"),
        }
        for x in summary.get("losses", [])
    ]


def _fmt(x, scale=1.0, f=".2f"):
    return "-" if x is None else format(x * scale, f)


def table_lines(rows: list[dict]) -> list[str]:
    lines = [
        f"{'phase':<14}{'settle s flown/pred':>22}{'rms cm flown/pred':>20}"
        f"{'max cm flown/pred':>20}  within {TOLERANCE:.0%}"
    ]
    for r in rows:
        cells = []
        for q, sc in (("settle_s", 1.0), ("err_rms_m", 100.0), ("err_max_m", 100.0)):
            c = r[q]
            cells.append(f"{_fmt(c['flown'], sc)}/{_fmt(c['predicted'], sc)} ({_fmt(c['ratio'])})")
        lines.append(
            f"{r['name']:<14}{cells[0]:>22}{cells[1]:>20}{cells[2]:>20}  "
            f"{'yes' if r['within'] else 'NO'}"
        )
    return lines
