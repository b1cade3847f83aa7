"""Linear simulation of a networked formation loop, exact under piecewise-constant inputs.

Each agent i runs the plant ``M(s)`` (diagonal, m channels) and the law (37)

    u_i = sigma_i K(s) [ sum_j a_ij ((y_j - h_j) - (y_i - h_i)) + g_i (r + h_i - y_i) ]
        = sigma_i K(s) [ -(L_G (y - h))_i + g_i r ],      L_G = L + diag(g).

Channels are decoupled, so each channel is one LTI system over all agents (vectorized with
Kronecker products). A run is a list of :class:`Segment` s (topology, gains, reference and
formation constant within a segment); within a segment the state is advanced by the exact
zero-order-hold discretization of the closed loop (:func:`tiltswarm.lti.discretize`), so the
result has no integration error at the sample times whatever the stiffness (the paper's gains
of 1e7 make it stiff).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tiltswarm.lti import discretize, elements


@dataclass(frozen=True)
class Segment:
    """Constant conditions from ``t_start_s`` until the next segment.

    ``L_G``: (N, N) pinned Laplacian; ``pinning``: (N,) g_i; ``sigma``: (N,) gains;
    ``reference``: (m,) leader reference r; ``offsets``: (N, m) formation h_i.
    """

    t_start_s: float
    L_G: np.ndarray
    pinning: np.ndarray
    sigma: np.ndarray
    reference: np.ndarray
    offsets: np.ndarray


@dataclass(frozen=True)
class NetworkResponse:
    """``t_s`` (T,); ``y`` (T, N, m) outputs; ``target`` (T, N, m) ``r + h_i`` in force;
    ``error`` = y - target."""

    t_s: np.ndarray
    y: np.ndarray
    target: np.ndarray

    @property
    def error(self) -> np.ndarray:
        return self.y - self.target


def _ss(g):
    import warnings

    import control

    with warnings.catch_warnings():  # tiny leading coefficients (1e-17) are harmless here
        warnings.simplefilter("ignore")
        s = control.tf2ss(g)
    return (
        np.asarray(s.A, float),
        np.asarray(s.B, float).reshape(-1, 1),
        np.asarray(s.C, float).reshape(1, -1),
        float(np.asarray(s.D).reshape(-1)[0]),
    )


def _channel_matrices(k, m, seg: Segment, channel: int):
    """Closed-loop (A, B, C) of one channel over all agents, input w = [h_j (N); r_j]."""
    Am, Bm, Cm, Dm = _ss(m)
    Ak, Bk, Ck, Dk = _ss(k)
    if Dm != 0.0:
        raise ValueError(f"m_{channel + 1} must be strictly proper (no algebraic loop)")
    N = seg.L_G.shape[0]
    nk = Ak.shape[0]
    eye = np.eye(N)
    S = np.diag(seg.sigma)
    LG = seg.L_G
    # e = -(L_G (x) Cm) Xm + L_G h + g r ;  u = S (I (x) Ck) Xk + S Dk e
    E_x = -np.kron(LG, Cm)  # (N, N nm)
    E_w = np.hstack([LG, seg.pinning.reshape(-1, 1)])  # (N, N + 1)
    U_xm = Dk * S @ E_x
    U_xk = S @ np.kron(eye, Ck)
    U_w = Dk * S @ E_w
    A = np.block(
        [
            [np.kron(eye, Am) + np.kron(eye, Bm) @ U_xm, np.kron(eye, Bm) @ U_xk],
            [np.kron(eye, Bk) @ E_x, np.kron(eye, Ak)],
        ]
    )
    B = np.vstack([np.kron(eye, Bm) @ U_w, np.kron(eye, Bk) @ E_w])
    C = np.hstack([np.kron(eye, Cm), np.zeros((N, N * nk))])
    return A, B, C


def simulate(K, M, segments: list[Segment], t_end_s: float, dt_s: float = 0.01) -> NetworkResponse:
    """Simulate from rest (all states zero) through the segments; samples every ``dt_s``."""
    ks, ms = elements(K), elements(M)
    m = len(ms)
    if len(ks) != m:
        raise ValueError(f"K has {len(ks)} channels, M has {m}")
    segs = sorted(segments, key=lambda s: s.t_start_s)
    if not segs or segs[0].t_start_s > 0:
        raise ValueError("the first segment must start at t = 0")
    N = segs[0].L_G.shape[0]
    n_steps = round(t_end_s / dt_s)
    t = np.arange(n_steps + 1) * dt_s
    y = np.zeros((n_steps + 1, N, m))
    target = np.zeros((n_steps + 1, N, m))
    bounds = [round(s.t_start_s / dt_s) for s in segs] + [n_steps]
    for j in range(m):
        x = None
        for si, seg in enumerate(segs):
            A, B, C = _channel_matrices(ks[j], ms[j], seg, j)
            if x is None:
                x = np.zeros(A.shape[0])
            w = np.concatenate([seg.offsets[:, j], [seg.reference[j]]])
            Ad, bd = discretize(A, (B @ w)[:, None], dt_s)  # w held over the segment
            bd = bd[:, 0]
            k0, k1 = bounds[si], bounds[si + 1]
            tgt = seg.reference[j] + seg.offsets[:, j]
            for k in range(k0, k1 + (1 if si == len(segs) - 1 else 0)):
                y[k, :, j] = C @ x
                target[k, :, j] = tgt
                if k < k1:
                    x = Ad @ x + bd
    return NetworkResponse(t, y, target)


def settling(
    resp: NetworkResponse, t0_s: float, t1_s: float, agents=None, band: float = 0.02
) -> dict[str, np.ndarray]:
    """Per channel, over the window [t0, t1): 2 % settling time after t0 (every agent stays
    within ``band`` of its own step from then on), final and peak |error| over the agents."""
    sel = (resp.t_s >= t0_s) & (resp.t_s < t1_s)
    t = resp.t_s[sel] - t0_s
    e = resp.error[sel]
    if agents is not None:
        e = e[:, agents, :]
    step = np.abs(e[0])  # (N, m) error at the window start
    tol = np.maximum(band * step, 1e-6)
    inside = np.abs(e) <= tol[None]
    m = e.shape[2]
    settle = np.full(m, np.nan)
    for j in range(m):
        ok = inside[:, :, j].all(axis=1)
        # last sample where some agent was outside, settling is the sample after it
        out = np.nonzero(~ok)[0]
        settle[j] = 0.0 if out.size == 0 else (t[out[-1] + 1] if out[-1] + 1 < t.size else np.inf)
    return {
        "settle_s": settle,
        "final_err": np.abs(e[-1]).max(axis=0),
        "peak_err": np.abs(e).max(axis=(0, 1)),
    }


# ------------------------------------------------------------------ the sampled loop that flies
@dataclass(frozen=True)
class SampledResponse:
    """``t_s`` (T,) mission time; ``y``, ``u``, ``target`` (T, N, 6): outputs, setpoints and
    ``r + h_i`` in force; ``flying`` (T, N): the agent is in the formation (not lost)."""

    t_s: np.ndarray
    y: np.ndarray
    u: np.ndarray
    target: np.ndarray
    flying: np.ndarray
    agents: tuple[int, ...]
    sigma: float

    @property
    def error(self) -> np.ndarray:
        return self.y - self.target


def _plant_block(tfs, delay_steps: int):
    """Block-diagonal discrete state space of SISO ``(num, den)`` plants in z, each with
    ``delay_steps`` samples of delay; also each block's rest state per unit input."""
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


def simulate_sampled(mission, sigma: float | None = None, the_design=None) -> SampledResponse:
    """The mission's loop as it flies, linear: every agent's plant is the design's model
    perturbed by the mission's ``[[uncertainty]]`` (ZOH at the control period, the design delay
    in series), the law is :class:`ground_station.formation_law.FormationNode` (its form,
    clips and state), the graph, pinning, reference and formation schedule are the mission's,
    and a fault (kill, sensor, rotor, tilt) removes its agent after one heartbeat window
    (sigma_i = 0, the supervisor's re-formation: :func:`ground_station.reconfigure.reconfigure`).
    The agents start at rest at their ``start`` positions and the take-off altitude.
    ``sigma``: the gain (default the design's)."""
    from ground_station.design import _zoh, design, load_model
    from ground_station.formation_law import FormationNode
    from ground_station.mission import CHANNELS
    from ground_station.reconfigure import reconfigure, respaced_offsets
    from ground_station.uncertainty import perturbed_models

    d = the_design or design(mission)
    sig = d.sigma if sigma is None else float(sigma)
    dt = mission.control_period_s
    ids = list(mission.sysids)
    N, m = len(ids), len(CHANNELS)
    model = load_model(d.model_source)
    per = perturbed_models(model, mission.uncertainty, ids)
    tfs = [_zoh(*per[c][a], dt) for a in ids for c in CHANNELS]  # (agent, channel) order
    A, B, C = _plant_block(tfs, d.delay_steps)
    dcs = np.array([float(np.sum(n) / np.sum(den)) for n, den in tfs])
    # rest state of each block for its input u0: solve (I - A) x = B u0
    y0 = np.array(
        [
            [a.start[0], a.start[1], -mission.takeoff_altitude_m, 0.0, 0.0, 0.0]
            for a in mission.agents
        ]
    ).reshape(-1)
    x = np.linalg.solve(np.eye(A.shape[0]) - A, B @ (y0 / dcs))
    import control

    from tiltswarm.lti import diagonal_tf

    K = diagonal_tf([control.tf(*map(list, mission.controller[c])) for c in CHANNELS])
    preds = [d.predictors[c] for c in CHANNELS] if mission.law == "predictor" else None
    nodes = [FormationNode(a, K, dt, mission.law, mission.max_increment, preds) for a in ids]
    idx = {a: k for k, a in enumerate(ids)}
    losses = sorted(
        (f.t_s + mission.heartbeat_window_s, f.agent)
        for f in mission.faults
        if f.kind in ("kill", "sensor", "rotor", "tilt")
    )
    steps = round(mission.duration_s / dt)
    T = np.arange(steps + 1) * dt
    Y, U, TGT = (np.zeros((steps + 1, N, m)) for _ in range(3))
    FLY = np.ones((steps + 1, N), bool)
    topo_key = None
    u_hold = y0.reshape(N, m).copy()
    for k, t in enumerate(T):
        now_lost = [a for tl, a in losses if t >= tl - 1e-9]
        if topo_key != tuple(now_lost):
            topo_key = tuple(now_lost)
            healthy = [a for a in ids if a not in now_lost]
            if now_lost:
                rc = reconfigure(
                    0, ids, mission.edges, mission.pinning, sig, healthy, mission.offsets_at(t)
                )
                edges, pins = rc.topology.edges, rc.topology.pinning
            else:
                edges, pins = mission.edges, mission.pinning
            Adj = np.zeros((N, N))
            for i, j, w in edges:
                Adj[idx[i], idx[j]] = Adj[idx[j], idx[i]] = w
            g = np.array([pins.get(a, 0.0) for a in ids])
            L_G = np.diag(Adj.sum(axis=1)) - Adj + np.diag(g)
        offs = mission.offsets_at(t)
        if now_lost:
            offs = {**offs, **respaced_offsets(healthy, offs)}
        H = np.array([offs[a] for a in ids])
        r = np.asarray(mission.reference_at(t))
        y = (C @ x).reshape(N, m)
        E = -L_G @ (y - H) + g[:, None] * r[None, :]
        u = u_hold.copy()
        for i, a in enumerate(ids):
            if a in now_lost:
                FLY[k, i] = False
                continue  # sigma_i = 0: its last setpoint holds
            u[i] = nodes[i].setpoint_from_error(y[i], E[i], sig)
        u_hold = u
        Y[k], U[k], TGT[k] = y, u, r[None, :] + H
        x = A @ x + B @ u.reshape(-1)
    return SampledResponse(T, Y, U, TGT, FLY, tuple(ids), sig)


def predict(mission, sigma: float | None = None, the_design=None) -> dict:
    """The flight the design predicts (:func:`simulate_sampled`), in the summary's terms:
    ``phases`` as :func:`ground_station.summary.phase_table` (5 cm band on the position error,
    each loss detection a phase ``without N``), and per phase and channel the RMS and peak
    |error| of the flying agents over the phase (``channels``). ``sigma`` default: the
    design's."""
    from ground_station.mission import CHANNELS
    from ground_station.summary import formation_summary

    resp = simulate_sampled(mission, sigma, the_design)
    err = resp.error
    pos = np.linalg.norm(err[:, :, :3], axis=2)
    samples = [
        (float(t), float(pos[k, i]), bool(resp.flying[k, i]), a)
        for k, t in enumerate(resp.t_s)
        for i, a in enumerate(resp.agents)
    ]
    losses = [
        {
            "agent": f.agent,
            "t_detected_s": f.t_s + mission.heartbeat_window_s,
            "t_rejoined_s": None,
            "t_last_heard_s": f.t_s,
            "reason": f"{f.kind} fault (predicted: detected one heartbeat window later)",
        }
        for f in mission.faults
        if f.kind in ("kill", "sensor", "rotor", "tilt")
    ]
    faults = [(f.t_s, f.agent) for f in mission.faults]
    fs = formation_summary(
        samples, mission.formation_steps, mission.duration_s, mission.duration_s, losses, faults
    )
    for ph in fs["phases"]:
        sel = (resp.t_s >= ph["t_start_s"] - 1e-9) & (resp.t_s < ph["t_end_s"] - 1e-9)
        e = err[sel]
        fly = resp.flying[sel]
        ph["channels"] = {}
        for j, c in enumerate(CHANNELS):
            v = np.abs(e[:, :, j])[fly]
            ph["channels"][c] = {
                "err_rms": float(np.sqrt(np.mean(v**2))) if v.size else None,
                "err_peak": float(v.max()) if v.size else None,
            }
    return {"sigma": resp.sigma, **fs}
