"""What the model predicts a mission flies: per formation phase the settling time in the 5 cm
band and the RMS / peak error after it, beside what a run flew. Pure (no sockets).

Consumes: a mission (graph, pinning, reference and formation schedules, faults, controller,
law, control period, ``max_increment``), a model of the vehicle's closed loop (a MODEL.toml;
default the one the mission designs with) and sigma (default the design's, i.e. the one
flown); for :func:`compare` a run's summary (``tiltswarm up --summary-json``).
Publishes: :func:`predict_phases` - the summary's phase table (``name``, ``t_start_s``,
``t_end_s``, ``settle_s``, ``err_rms_m``, ``err_max_m``, ``err_max_during_m``) computed by
:func:`ground_station.summary.phase_table` on a simulated flight - and :func:`compare`, the
flown-versus-predicted table.

The simulation is the discrete loop the ground station runs, not a continuous idealization:
every control period each agent's node reads its vehicle's output ``d`` periods late
(``delay_steps``: telemetry and link; default the design's loop delay, see below), forms
``e_i`` over the flying neighbours (paper eq. 35), steps ``K`` (its exact zero-order-hold
discretization, as :class:`ground_station.formation_law.DiscreteController`) and sends
``u_i = y_i + clip(sigma K e_i, +-max_increment)`` (incremental law; the printed law sends
``sigma K e_i``); the vehicle's closed loop ``M(s)`` (per channel, DC gain 1) is advanced by
its exact ZOH discretization under the held setpoint. The vehicles start hovering at their
``start`` positions at take-off altitude. A fault is a loss detected one heartbeat window after
it is injected (``tilt``: not detected, it is benign at the hover tilt); at the detection the
topology is the supervisor's (:func:`ground_station.reconfigure.reconfigure`) and the
offsets re-spaced (:func:`ground_station.supervisor.offsets_for`). With ``losses`` (a
summary's ``losses``) the flown detection and rejoin times are used instead.

The error of an agent is its distance from its slot in x, y, z, from the output its node read
(as the ground station computes it); the attitude channels are simulated too (they enter no
position error in the linear model).

Model delay. A MODEL.toml may carry a top-level ``delay_s``: the loop delay its identification
found beyond the model (``ground_station/sitl_model_lag.toml``: the model was identified from
the setpoints the nodes sent to the telemetry they read, so it carries the whole loop's lag and
``delay_s`` = 0). Without it the design's ``delay_steps`` (the mission's ``law.delay_s`` plus
the link latency) stand for the lag the model leaves out.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.signal import tf2ss

from ground_station.design import builtin_model_path, design, load_model
from ground_station.mission import CHANNELS, Mission, read_toml
from ground_station.reconfigure import reconfigure
from ground_station.summary import SETTLE_TOLERANCE_M, fault_windows, phase_starts, phase_table
from ground_station.supervisor import offsets_for
from tiltswarm.lti import discretize
from tiltswarm.swarm_keys import Topology

#: A prediction is "within" when each of settle, RMS and peak error is within this fraction.
TOLERANCE = 0.20
#: Faults the supervisor detects (a stuck tilt servo at hover is not noticed reliably).
DETECTED_FAULTS = ("kill", "link", "rotor", "sensor")
LAG_MODEL = "sitl_model_lag.toml"


def lag_model_path() -> Path:
    return builtin_model_path().with_name(LAG_MODEL)


def model_delay_s(path: Path | str) -> float | None:
    """The top-level ``delay_s`` of a MODEL.toml (None: the file has none)."""
    doc = read_toml(Path(path), ValueError, "model file")
    d = doc.get("delay_s")
    return None if d is None else float(d)


def _ss(num, den):
    A, B, C, D = tf2ss(np.asarray(num, float), np.asarray(den, float))
    return A, B.reshape(-1, 1), C.reshape(1, -1), float(np.asarray(D).reshape(-1)[0])


class _Loop:
    """The sampled loop of every agent and channel (block-diagonal over channels)."""

    def __init__(self, model, controller, dt_s: float, n_agents: int) -> None:
        self.m = len(CHANNELS)
        pm, pk = [], []
        for ch in CHANNELS:
            A, B, C, D = _ss(*model[ch])
            if D != 0.0:
                raise ValueError(f"model channel {ch} is not strictly proper")
            Ad, Bd = discretize(A, B, dt_s)
            # state of the steady hover at output 1 (DC gain 1: x = -A^-1 B)
            xs = np.linalg.solve(A, -B)[:, 0]
            pm.append((Ad, Bd[:, 0], C[0], xs))
            kn, kd = controller[ch]
            Ak, Bk, Ck, Dk = _ss(kn, kd)
            if Ak.size:
                Akd, Bkd = discretize(Ak, Bk, dt_s)
            else:
                Akd, Bkd = np.zeros((0, 0)), np.zeros((0, 1))
            pk.append((Akd, Bkd[:, 0], Ck.reshape(-1), Dk))
        self.Am, self.Bm, self.Cm, self.Xs = _blocks(pm)
        self.Ak, self.Bk, self.Ck, _ = _blocks(
            [(a, b, c, np.zeros(a.shape[0])) for a, b, c, _ in pk]
        )
        self.Dk = np.array([p[3] for p in pk])
        self.N = n_agents


def _blocks(parts):
    n = sum(p[0].shape[0] for p in parts)
    m = len(parts)
    A, B, C, X = np.zeros((n, n)), np.zeros((n, m)), np.zeros((m, n)), np.zeros((n, m))
    i = 0
    for j, (a, b, c, xs) in enumerate(parts):
        k = a.shape[0]
        A[i : i + k, i : i + k] = a
        B[i : i + k, j] = b
        C[j, i : i + k] = c
        X[i : i + k, j] = xs
        i += k
    return A, B, C, X


def _losses_from_faults(mission: Mission) -> list[dict]:
    out = []
    for f in sorted(mission.faults, key=lambda f: f.t_s):
        if f.kind not in DETECTED_FAULTS:
            continue
        t_det = f.t_s + mission.heartbeat_window_s
        rej = None
        if f.kind == "link" and f.duration_s > 0:
            rej = f.t_s + f.duration_s + 2 * mission.heartbeat_window_s
        out.append(
            {
                "agent": f.agent,
                "t_last_heard_s": f.t_s,
                "t_detected_s": t_det,
                "reason": f.kind,
                "t_rejoined_s": rej,
            }
        )
    return out


def _topology_after(mission: Mission, sigma: float, healthy: list[int], version: int):
    if len(healthy) == len(mission.sysids):
        return Topology(
            version,
            tuple(mission.sysids),
            tuple(mission.edges),
            {a: mission.pinning.get(a, 0.0) for a in mission.sysids},
            dict.fromkeys(mission.sysids, sigma),
            "",
        )
    r = reconfigure(
        version, mission.sysids, mission.edges, mission.pinning, sigma, healthy,
        mission.offsets_at(0.0),
    )  # fmt: skip
    return r.topology


def simulate_mission(
    mission: Mission,
    model_path: Path | str | None = None,
    sigma: float | None = None,
    *,
    delay_steps: int | None = None,
    losses: list[dict] | None = None,
    clip: bool = True,
    end_s: float | None = None,
):
    """The simulated flight: ``(t_s (T,), y (T, N, 6) as read by the nodes, slot (T, N, 6),
    flying (T, N) bool, losses)`` at every control period from mission time 0 (module doc)."""
    path = model_path or mission.model or builtin_model_path()
    md = model_delay_s(path) if delay_steps is None else None
    if sigma is None or (delay_steps is None and md is None):
        d = design(mission)  # the flown sigma and loop delay
        sigma = d.sigma if sigma is None else sigma
        if delay_steps is None and md is None:
            delay_steps = d.delay_steps
    if delay_steps is None:
        link_s = mission.links.loop_delay_s(mission.sysids)
        delay_steps = round((md + link_s) / mission.control_period_s)
    if losses is None:
        losses = _losses_from_faults(mission)
    dt = mission.control_period_s
    ids = mission.sysids
    N, m = len(ids), len(CHANNELS)
    loop = _Loop(load_model(path), mission.controller, dt, N)
    end_s = mission.duration_s if end_s is None else end_s
    T = round(end_s / dt) + 1
    # events: (step, healthy set) changes
    changes = []
    healthy = set(ids)
    for loss in sorted(
        [(x["t_detected_s"], "lost", x["agent"]) for x in losses]
        + [(x["t_rejoined_s"], "back", x["agent"]) for x in losses if x.get("t_rejoined_s")]
    ):
        t, kind, a = loss
        healthy = healthy - {a} if kind == "lost" else healthy | {a}
        changes.append((math.ceil(t / dt - 1e-6), sorted(healthy)))
    z0 = -mission.takeoff_altitude_m
    y0 = np.zeros((N, m))
    for i, ag in enumerate(mission.agents):
        y0[i, 0], y0[i, 1], y0[i, 2] = ag.start[0], ag.start[1], z0
    Xm = y0 @ loop.Xs.T  # (N, nm) steady hover
    Xk = np.zeros((N, loop.Ak.shape[0]))
    hist = [Xm @ loop.Cm.T] * (delay_steps + 1)  # outputs of the last d+1 steps
    lim = np.asarray(mission.max_increment, float) if clip else None
    t_s = np.arange(T) * dt
    Y, S, F = np.zeros((T, N, m)), np.zeros((T, N, m)), np.zeros((T, N), bool)
    version, topo, key, H, LG, g, fly = 0, None, None, None, None, None, None
    ci = 0
    cur = list(ids)
    for k in range(T):
        while ci < len(changes) and changes[ci][0] <= k:
            cur = changes[ci][1]
            ci += 1
            topo = None
        if topo is None:
            version += 1
            topo = _topology_after(mission, sigma, cur, version)
            idx = {a: n for n, a in enumerate(ids)}
            fly = np.array([topo.sigma.get(a, 0.0) > 0 for a in ids])
            A = np.zeros((N, N))
            for i, j, w in topo.edges:
                if fly[idx[i]] and fly[idx[j]]:
                    A[idx[i], idx[j]] += w
                    A[idx[j], idx[i]] += w
            g = np.array([topo.pinning.get(a, 0.0) if fly[idx[a]] else 0.0 for a in ids])
            LG = np.diag(A.sum(axis=1)) - A + np.diag(g)
            key = None
        t = t_s[k]
        fk = (mission.formation_index(t), version)
        if fk != key:
            key = fk
            offs = offsets_for(mission, t, topo)
            H = np.array([offs[a] for a in ids], float)
        r = np.asarray(mission.reference_at(t), float)
        ym = hist[0]  # the output d periods ago
        Y[k], S[k], F[k] = ym, r[None, :] + H, fly
        E = -LG @ (ym - H) + g[:, None] * r[None, :]
        V = sigma * (Xk @ loop.Ck.T + E * loop.Dk[None, :])
        Xk = Xk @ loop.Ak.T + E @ loop.Bk.T
        if mission.law == "incremental":
            if lim is not None:
                V = np.clip(V, -lim, lim)
            U = ym + V
        else:
            U = V
        U = np.where(fly[:, None], U, ym)  # a lost agent: not simulated further
        Xk[~fly] = 0.0
        Xm = Xm @ loop.Am.T + U @ loop.Bm.T
        hist = [*hist[1:], Xm @ loop.Cm.T]
    return t_s, Y, S, F, losses


def predict_phases(
    mission: Mission,
    model_path: Path | str | None = None,
    sigma: float | None = None,
    *,
    delay_steps: int | None = None,
    losses: list[dict] | None = None,
    clip: bool = True,
) -> list[dict]:
    """The summary's phase table of the simulated flight (module doc); ``model_path`` default
    the mission's design model, ``sigma`` default the design's (the one flown)."""
    t_s, Y, S, F, losses = simulate_mission(
        mission, model_path, sigma, delay_steps=delay_steps, losses=losses, clip=clip
    )
    ids = mission.sysids
    err = np.linalg.norm(Y[:, :, :3] - S[:, :, :3], axis=2)
    samples = [
        (float(t_s[k]), float(err[k, i]), bool(F[k, i]), a)
        for k in range(1, t_s.size)  # the ground station's first sample is one period in
        for i, a in enumerate(ids)
    ]
    faults = [(f.t_s, f.agent) for f in mission.faults]
    starts = phase_starts(mission.formation_steps, mission.duration_s, losses)
    return phase_table(samples, starts, mission.duration_s, fault_windows(losses, faults))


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


def main(argv: list[str] | None = None) -> int:
    import argparse

    from ground_station.mission import default_mission, load_mission

    ap = argparse.ArgumentParser(
        prog="python3 -m ground_station.predict",
        description="flown versus predicted phases of a run (its summary JSON)",
    )
    ap.add_argument("summary", help="a run's --summary-json")
    ap.add_argument("--mission", help="the mission flown (default: the built-in mission)")
    ap.add_argument("--model", help=f"MODEL.toml to predict with (default: {LAG_MODEL})")
    ap.add_argument("--sigma", type=float, help="default: the design's (the one flown)")
    ap.add_argument("--no-clip", action="store_true", help="leave max_increment out")
    ap.add_argument("--json", help="write the comparison here")
    a = ap.parse_args(argv)
    summary = json.loads(Path(a.summary).read_text())
    mission = load_mission(a.mission) if a.mission else default_mission()
    sigma = a.sigma if a.sigma is not None else summary.get("design", {}).get("sigma")
    model = a.model or lag_model_path()
    pred = predict_phases(mission, model, sigma, losses=summary_losses(summary), clip=not a.no_clip)
    rows = compare(summary, pred)
    print(f"model {model}, sigma {sigma:.4g}, band {SETTLE_TOLERANCE_M * 100:g} cm")
    print("\n".join(table_lines(rows)))
    if a.json:
        Path(a.json).write_text(json.dumps({"model": str(model), "rows": rows}, indent=1))
    return 0 if all(r["within"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
