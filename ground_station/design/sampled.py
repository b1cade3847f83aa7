"""The mission's loop as it flies, linear and sampled: one sample per control period, the
plant of the design model (perturbed by the mission's uncertainty) with the loop's delay, the
formation law with its clip, the supervisor's losses and reconfigurations
(:func:`simulate_sampled`); what the supervisor is expected to decide from the mission's faults
(:func:`losses_from_faults`); the delay a model file carries (:func:`model_delay_s`). The
prediction of a mission's phases (:mod:`ground_station.design.predict`) is built on it; the
linear network simulation without a mission is :mod:`ground_station.analysis.network_sim`."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

#: Faults the supervisor detects (a stuck tilt servo at the hover tilt is benign and noticed
#: late or never, ``docs/formation.md``: it is not predicted as a loss).
DETECTED_FAULTS = ("kill", "link", "rotor", "sensor")


def model_delay_s(path) -> float | None:
    """The top-level ``delay_s`` of a MODEL.toml (None: the file has none): the loop delay its
    identification found beyond the model."""
    from pathlib import Path

    from ground_station.mission import read_toml

    doc = read_toml(Path(path), ValueError, "model file")
    d = doc.get("delay_s")
    return None if d is None else float(d)


def losses_from_faults(mission) -> list[dict]:
    """The losses the supervisor is expected to decide, in a summary's ``losses`` form: each
    detected fault (:data:`DETECTED_FAULTS`) one heartbeat window after it is injected; a
    ``link`` cut of ``duration_s`` rejoins two windows after the link is back."""
    out = []
    for f in sorted(mission.faults, key=lambda f: f.t_s):
        if f.kind not in DETECTED_FAULTS:
            continue
        rej = None
        if f.kind == "link" and f.duration_s > 0:
            rej = f.t_s + f.duration_s + 2 * mission.heartbeat_window_s
        out.append(
            {
                "agent": f.agent,
                "t_last_heard_s": f.t_s,
                "t_detected_s": f.t_s + mission.heartbeat_window_s,
                "reason": f.kind,
                "t_rejoined_s": rej,
            }
        )
    return out


@dataclass(frozen=True)
class SampledResponse:
    """``t_s`` (T,) mission time; ``y`` (T, N, 6) the outputs the nodes read, ``u`` the
    setpoints sent, ``target`` the slots ``r + h_i`` in force; ``flying`` (T, N): the agent is
    in the formation (sigma_i > 0); ``losses``: the loss records simulated (summary form)."""

    t_s: np.ndarray
    y: np.ndarray
    u: np.ndarray
    target: np.ndarray
    flying: np.ndarray
    agents: tuple[int, ...]
    sigma: float
    losses: tuple[dict, ...] = ()
    delay_steps: int = 0

    @property
    def error(self) -> np.ndarray:
        return self.y - self.target


def _plant_block(tfs, delay_steps: int):
    """Block-diagonal discrete state space of SISO ``(num, den)`` plants in z, each with
    ``delay_steps`` samples of delay."""
    from scipy.linalg import block_diag
    from scipy.signal import tf2ss

    zd = np.r_[1.0, np.zeros(delay_steps)]
    parts = [tf2ss(n, np.polymul(d, zd)) for n, d in tfs]
    A = block_diag(*[p[0] for p in parts])
    B = block_diag(*[p[1] for p in parts])
    C = block_diag(*[p[2] for p in parts])
    if any(np.any(p[3] != 0) for p in parts):
        raise ValueError("the sampled plants must be strictly proper")
    return A, B, C


def _laplacian(topo, ids):
    """``(L_G, g, flying)`` of a topology as the nodes use it: the edges and pinning of the
    flying agents (sigma_i > 0) only (:meth:`ground_station.runtime.node.AgentNode.neighbours`)."""
    idx = {a: k for k, a in enumerate(ids)}
    fly = np.array([topo.sigma.get(a, 0.0) > 0 for a in ids])
    N = len(ids)
    Adj = np.zeros((N, N))
    for i, j, w in topo.edges:
        if fly[idx[i]] and fly[idx[j]]:
            Adj[idx[i], idx[j]] += w
            Adj[idx[j], idx[i]] += w
    g = np.array([topo.pinning.get(a, 0.0) if f else 0.0 for a, f in zip(ids, fly, strict=True)])
    return np.diag(Adj.sum(axis=1)) - Adj + np.diag(g), g, fly


def simulate_sampled(
    mission,
    sigma: float | None = None,
    the_design=None,
    *,
    model=None,
    delay_steps: int | None = None,
    losses: list[dict] | None = None,
    clip: bool = True,
    end_s: float | None = None,
) -> SampledResponse:
    """The mission's loop as the ground station flies it, linear, one sample per control
    period from mission time 0 to ``end_s`` (default the mission's duration).

    Plants: every agent's is ``model`` (a MODEL.toml; default the mission's design model)
    perturbed by the mission's ``[[uncertainty]]``, ZOH at the control period, with
    ``delay_steps`` periods of loop delay in series (default: the model file's top-level
    ``delay_s`` plus the simulated link latency when the file carries one - the lag model's
    ``delay_s = 0``, its lag being in the model - else the design's ``delay_steps``). The
    outputs ``y`` are what the nodes read, delayed.
    Law: :class:`ground_station.analysis.formation_law.FormationNode` per agent (the mission's form,
    ``max_increment`` unless ``clip`` is False, the design's predictors), run from one period
    in (the ground station's first control period), on ``e_i`` over the flying neighbours.
    Start: every agent at rest at its ``start`` position and the take-off altitude.
    Losses: ``losses`` (a summary's, :func:`losses_from_faults` by default); a supervisor
    decision at ``t_detected_s`` / ``t_rejoined_s`` takes effect on the next control period
    (as flown), with the topology of :func:`ground_station.analysis.reconfigure.reconfigure` over
    the healthy agents and the offsets of :func:`ground_station.mission.offsets_for`. A
    lost agent holds the position it had when it was excluded, level (the shard's hold); its law
    restarts from the measured output when it rejoins.
    ``sigma``: the gain (default the design's). The design is computed only when it is needed
    (default sigma, default delay, the predictor law).
    Kept in one piece: one simulation loop whose plant, law and topology state every step shares."""
    import control

    from ground_station.analysis.formation_law import FormationNode
    from ground_station.analysis.reconfigure import reconfigure
    from ground_station.analysis.uncertainty import perturbed_models
    from ground_station.design.gate import _zoh, builtin_model_path, design, load_model
    from ground_station.mission import CHANNELS, offsets_for
    from tiltswarm.lti import diagonal_tf
    from tiltswarm.swarm_keys import Topology

    d = the_design

    def the_d():
        nonlocal d
        if d is None:
            d = design(mission)
        return d

    path = model if model is not None else (mission.model or str(builtin_model_path()))
    dt = mission.control_period_s
    ids = list(mission.sysids)
    N, m = len(ids), len(CHANNELS)
    if delay_steps is None:
        md = model_delay_s(path)
        if md is None:
            delay_steps = the_d().delay_steps
        else:
            delay_steps = round((md + mission.links.loop_delay_s(mission.sysids)) / dt)
    sig = the_d().sigma if sigma is None else float(sigma)
    per = perturbed_models(load_model(path), mission.uncertainty, ids)
    zoh: dict = {}  # agents mostly share a plant: discretize each distinct one once

    def zoh_of(num, den):
        key = (tuple(np.ravel(num)), tuple(np.ravel(den)))
        if key not in zoh:
            zoh[key] = _zoh(num, den, dt)
        return zoh[key]

    tfs = [zoh_of(*per[c][a]) for a in ids for c in CHANNELS]  # (agent, channel) order
    A, B, C = _plant_block(tfs, delay_steps)
    dcs = np.array([float(np.sum(n) / np.sum(den)) for n, den in tfs])
    y0 = np.array(
        [
            [a.start[0], a.start[1], -mission.takeoff_altitude_m, 0.0, 0.0, 0.0]
            for a in mission.agents
        ]
    ).reshape(-1)
    # rest state of each block for its input u0 = y0 / dc: solve (I - A) x = B u0
    x = np.linalg.solve(np.eye(A.shape[0]) - A, B @ (y0 / dcs))
    K = diagonal_tf([control.tf(*map(list, mission.controller[c])) for c in CHANNELS])
    preds = [the_d().predictors[c] for c in CHANNELS] if mission.law == "predictor" else None
    limit = mission.max_increment if clip else None
    proto = FormationNode(ids[0], K, dt, mission.law, limit, preds)
    nodes = [copy.deepcopy(proto) for _ in ids]  # one K discretization, fresh state each
    for node, a in zip(nodes, ids, strict=True):
        node.agent = a

    losses = losses_from_faults(mission) if losses is None else list(losses)
    events = sorted(
        [(x_["t_detected_s"], 0, x_["agent"]) for x_ in losses]
        + [(x_["t_rejoined_s"], 1, x_["agent"]) for x_ in losses if x_.get("t_rejoined_s")]
    )
    changes, healthy = [], list(ids)
    for t_ev, back, a in events:
        healthy = [b for b in ids if (b in healthy and b != a) or (back and b == a)]
        changes.append((math.floor(t_ev / dt + 1e-6) + 1, healthy))  # the next period

    steps = round((mission.duration_s if end_s is None else end_s) / dt)
    T = np.arange(steps + 1) * dt
    Y, U, TGT = (np.zeros((steps + 1, N, m)) for _ in range(3))
    FLY = np.ones((steps + 1, N), bool)
    topo = Topology(
        0,
        tuple(ids),
        tuple(mission.edges),
        {a: mission.pinning.get(a, 0.0) for a in ids},
        dict.fromkeys(ids, sig),
        "mission graph",
    )
    L_G, g, fly = _laplacian(topo, ids)
    offs0 = mission.offsets_at(0.0)
    ci, key, H = 0, None, None
    u = (y0 / dcs).reshape(N, m)  # the setpoint that holds the rest state
    hold: list[np.ndarray | None] = [None] * N
    was_flying = fly.copy()
    for k, t in enumerate(T):
        changed = False
        while ci < len(changes) and changes[ci][0] <= k:
            healthy, ci, changed = changes[ci][1], ci + 1, True
        if changed:
            if healthy:
                v = topo.version + 1
                topo = reconfigure(v, ids, mission.edges, mission.pinning, sig, healthy, offs0)
                topo = topo.topology
            else:
                topo = Topology(
                    topo.version + 1, topo.agents, topo.edges, topo.pinning,
                    dict.fromkeys(ids, 0.0), "no healthy agent left",
                )  # fmt: skip
            L_G, g, fly = _laplacian(topo, ids)
        fk = (mission.formation_index(t), topo.version)
        if fk != key:
            key = fk
            offs = offsets_for(mission, t, topo)
            H = np.array([offs[a] for a in ids], float)
        r = np.asarray(mission.reference_at(t), float)
        y = (C @ x).reshape(N, m)
        if k > 0:  # the ground station's first control period is one period in
            E = -L_G @ (y - H) + g[:, None] * r[None, :]
            u = u.copy()
            for i in range(N):
                if fly[i]:
                    if not was_flying[i]:
                        nodes[i].reset()  # rejoined: from the measured output again
                    hold[i] = None
                    u[i] = nodes[i].setpoint_from_error(y[i], E[i], sig)
                else:
                    if hold[i] is None:
                        hold[i] = np.r_[y[i, :3], 0.0, 0.0, y[i, 5]]
                    u[i] = hold[i]
            was_flying = fly
        Y[k], U[k], TGT[k], FLY[k] = y, u, r[None, :] + H, fly
        x = A @ x + B @ u.reshape(-1)
    return SampledResponse(T, Y, U, TGT, FLY, tuple(ids), sig, tuple(losses), delay_steps)
