"""The paper's Section 7 linear case study, reproduced (``tiltswarm paper``).

Six agents with the identified models m_1..m_6 of eq. (28)-(33), the Laplacian of eq. (38)
with only agent 1 pinned (g_1 = 1), the 'mixed' SNI+SPR controller
``k_1 = 1e7 / (s + rho_1)``, ``k_j = c (s + 2) / (s + rho_j)`` (j = 2..6),
rho = (15, 100, 80, 90, 95, 49), sigma = 1, the leader reference of Section 7.1 and the
diamond-to-triangle formation switch at 10 s (gamma = 2 m):

* ``ideal`` - Fig. 17-23;
* ``uncertain`` - input-multiplicative ``delta = 1 / (s^2 + s + 1)`` on every axis, Fig. 24;
* ``fault`` - agent 4's loop opened (sigma_4 = 0) at 10 s and the other five reconfigured:
  agent 4 leaves the graph and the five take a pentagon of radius gamma, Fig. 25.

Our copy prints the SPR gain ``c`` both as 8e7 and as 1e6; :func:`k_coefficient_evidence`
simulates both and the docs say which reproduces the paper's "within 5 seconds".
"""

from __future__ import annotations

import math

import numpy as np

from ground_station.analysis.loci import (
    closed_loop_stable,
    laplacian_from_adjacency,
    pinned_laplacian,
    sigma_star,
    slowest_pole,
    with_uncertainty,
)
from ground_station.analysis.network_sim import NetworkResponse, Segment, settling, simulate
from identification.ni_properties import classify
from tiltswarm.lti import diagonal_tf

CHANNELS = ("x", "y", "z", "phi", "theta", "psi")
M_COEFFS = (  # (b1, b0, a1, a0) of m_j = (b1 s + b0) / (s^2 + a1 s + a0), eq. (28)-(33)
    (2.3662e-5, 3.515e-5, 0.006301, 4.357e-5),
    (2.659e-14, 2.714e-5, 0.006625, 3.682e-5),
    (8.769e-14, 2.38e-5, 0.006368, 3.067e-5),
    (6.114e-17, 4.827e-5, 0.01231, 5.206e-5),
    (7.62e-14, 5.676e-5, 0.01357, 5.849e-5),
    (1.419e-14, 1.49e-4, 0.003192, 1.325e-4),
)
RHO = (15.0, 100.0, 80.0, 90.0, 95.0, 49.0)
K1_GAIN = 1e7
L_PAPER = np.array(
    [
        [2, -1, -1, 0, 0, 0],
        [-1, 4, -1, -1, -1, 0],
        [-1, -1, 4, 0, -1, -1],
        [0, -1, 0, 2, -1, 0],
        [0, -1, -1, -1, 4, -1],
        [0, 0, -1, 0, -1, 2],
    ],
    dtype=float,
)
G_PAPER = np.array([1.0, 0, 0, 0, 0, 0])
GAMMA_M = 2.0
SWITCH_S = 10.0
T_END_S = 20.0
FAULT_AGENT = 3  # agent 4, 0-based
DELTA = ([1.0], [1.0, 1.0, 1.0])  # 1 / (s^2 + s + 1)


def paper_plant():
    import control

    return diagonal_tf([control.tf([b1, b0], [1.0, a1, a0]) for b1, b0, a1, a0 in M_COEFFS])


def paper_controller(spr_gain: float = 8e7):
    import control

    ks = [control.tf([K1_GAIN], [1.0, RHO[0]])]
    ks += [control.tf([spr_gain, 2 * spr_gain], [1.0, r]) for r in RHO[1:]]
    return diagonal_tf(ks)


def reference(phase: int) -> np.ndarray:
    """Leader reference r_0 of Section 7.1 (x, y, z [m], attitude [rad])."""
    return np.array([4.0, 3.0, 2.0, 0, 0, 0]) if phase == 0 else np.array([-1.0, 5.0, 3.2, 0, 0, 0])


def offsets(phase: int, n: int = 6) -> np.ndarray:
    """Formation h_i: the diamond before 10 s, the triangle after (Section 7.1)."""
    h = np.zeros((n, 6))
    for i in range(1, n + 1):
        if phase == 0:
            a = (i + 1) * math.pi / 3
            h[i - 1] = [
                GAMMA_M * math.cos(a),
                GAMMA_M * math.sin(a),
                0,
                GAMMA_M * math.sin(a),
                GAMMA_M * math.cos(a),
                0,
            ]
        else:
            beta = GAMMA_M if i % 2 == 1 else GAMMA_M / 2
            a = (2 * i + 1) * math.pi / 6
            h[i - 1] = [beta * math.cos(a), beta * math.sin(a), 0, 0, 0, 0]
    return h


def fault_offsets(healthy: list[int]) -> np.ndarray:
    """The five healthy agents re-spaced on a circle of radius gamma (agent 4 keeps zeros)."""
    h = np.zeros((6, 6))
    for k, i in enumerate(healthy):
        a = 2 * math.pi * k / len(healthy) + math.pi / 2
        h[i, 0], h[i, 1] = GAMMA_M * math.cos(a), GAMMA_M * math.sin(a)
    return h


def segments(case: str) -> tuple[list[Segment], list[int]]:
    """The run's segments and the agents whose errors count after the switch."""
    LG = pinned_laplacian(L_PAPER, G_PAPER)
    ones = np.ones(6)
    seg0 = Segment(0.0, LG, G_PAPER, ones, reference(0), offsets(0))
    if case != "fault":
        return [seg0, Segment(SWITCH_S, LG, G_PAPER, ones, reference(1), offsets(1))], list(
            range(6)
        )
    healthy = [i for i in range(6) if i != FAULT_AGENT]
    A = -(L_PAPER - np.diag(np.diag(L_PAPER)))
    A[FAULT_AGENT, :] = 0.0
    A[:, FAULT_AGENT] = 0.0
    L_red = laplacian_from_adjacency(A)
    sub = np.ix_(healthy, healthy)
    pinned_laplacian(L_red[sub], G_PAPER[healthy])  # the reduced graph is checked
    sigma = ones.copy()
    sigma[FAULT_AGENT] = 0.0
    LG1 = L_red + np.diag(G_PAPER)
    return [
        seg0,
        Segment(SWITCH_S, LG1, G_PAPER, sigma, reference(1), fault_offsets(healthy)),
    ], healthy


def run(case: str, spr_gain: float = 8e7, dt_s: float = 0.01) -> tuple[NetworkResponse, list[int]]:
    M = paper_plant()
    if case == "uncertain":
        import control

        M = with_uncertainty(M, control.tf(*DELTA))
    segs, agents = segments(case)
    return simulate(paper_controller(spr_gain), M, segs, T_END_S, dt_s), agents


def records(case: str, resp: NetworkResponse, agents_after: list[int]) -> list[dict]:
    out = []
    for phase, (t0, t1, agents) in enumerate(
        ((0.0, SWITCH_S, list(range(6))), (SWITCH_S, T_END_S + 1e-9, agents_after))
    ):
        st = settling(resp, t0, t1, agents)
        for j, ch in enumerate(CHANNELS):
            out.append(
                {
                    "case": case,
                    "channel": ch,
                    "phase": phase,
                    "settle_s": _num(st["settle_s"][j]),
                    "final_err": float(st["final_err"][j]),
                    "peak_err": float(st["peak_err"][j]),
                }
            )
    return out


def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else round(float(x), 4)


def k_coefficient_evidence() -> dict:
    """Settling of the ideal case with each reading of the SPR gain."""
    LG = pinned_laplacian(L_PAPER, G_PAPER)
    out = {}
    for label, c in (("8e7", 8e7), ("1e6", 1e6)):
        resp, agents = run("ideal", c)
        recs = records("ideal", resp, agents)
        worst = max(
            (r["settle_s"] if r["settle_s"] is not None else math.inf)
            for r in recs
            if r["peak_err"] > 1e-6
        )
        out[label] = {
            "slowest_pole": slowest_pole(LG, paper_controller(c), paper_plant(), 1.0),
            "max_settle_s": _num(worst),  # None: some channel does not settle within its phase
            "settles_within_5_s": bool(worst <= 5.0),
        }
    return out


def study() -> tuple[dict, dict]:
    """The three cases and their figures' numbers: ``(doc, runs)``, ``doc`` what ``paper.json``
    holds, ``runs`` each case's :class:`NetworkResponse` and agents after the fault
    (:func:`ground_station.analysis.paper_figures.reproduce` writes both)."""
    M, K = paper_plant(), paper_controller()
    LG = pinned_laplacian(L_PAPER, G_PAPER)
    ss = sigma_star(LG, K, M)
    classes = {}
    for j, e in enumerate(classify(M).elements):
        classes[f"m{j + 1}"] = e.label
    for j, e in enumerate(classify(K).elements):
        classes[f"k{j + 1}"] = e.label
    runs = {case: run(case) for case in ("ideal", "uncertain", "fault")}
    recs = [r for case, (resp, ag) in runs.items() for r in records(case, resp, ag)]
    evidence = k_coefficient_evidence()
    import control

    M_u = with_uncertainty(M, control.tf(*DELTA))
    ss_u = sigma_star(LG, K, M_u)
    doc = {
        "sigma_star": None if not math.isfinite(ss.sigma_star) else ss.sigma_star,
        "sigma_star_unbounded": not math.isfinite(ss.sigma_star),
        # with delta the loci cross the negative real axis far out: sigma* is tiny, and
        # sigma = 1 is stable only conditionally (unstable for sigma in between)
        "sigma_star_uncertain": None if not math.isfinite(ss_u.sigma_star) else ss_u.sigma_star,
        "uncertain_crossing": {
            "channel": CHANNELS[ss_u.channel] if ss_u.channel is not None else None,
            "omega_rad_s": ss_u.omega_rad_s,
            "x": ss_u.x_min,
        },
        "sigma": 1.0,
        "stable_at_sigma_1": {
            "ideal": closed_loop_stable(LG, K, M, 1.0),
            "uncertain": closed_loop_stable(LG, K, M_u, 1.0),
        },
        "slowest_pole": {
            "ideal": slowest_pole(LG, K, M, 1.0),
            "uncertain": slowest_pole(LG, K, M_u, 1.0),
        },
        "laplacian_eigenvalues": np.linalg.eigvalsh(LG).round(6).tolist(),
        "spr_gain_used": 8e7,
        "spr_gain_evidence": evidence,
        "records": recs,
        "classes": classes,
        "series": {case: _series(resp) for case, (resp, _) in runs.items()},
    }
    return doc, runs


def _series(resp: NetworkResponse, hz: float = 10.0) -> dict:
    step = max(1, round(1.0 / (hz * (resp.t_s[1] - resp.t_s[0]))))
    return {
        "t_s": resp.t_s[::step].round(3).tolist(),
        "y": resp.y[::step].round(5).tolist(),
        "target": resp.target[::step].round(5).tolist(),
    }
