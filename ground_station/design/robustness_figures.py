"""Figures of ``tiltswarm robustness`` (matplotlib, Agg), from its ``robustness.json`` document:
the sigma sweeps (settling and peak error against sigma / sigma*, flown beside the linear
prediction, divergence marked) and the cases beside the nominal flight."""

from __future__ import annotations

import math
from pathlib import Path

SWEEPS = (("sweep-nominal", "nominal model", "C0"), ("sweep-delta", "paper's delta", "C3"))


def _phase(row: dict, key: str, k: int) -> float | None:
    """Settling of phase ``k`` of a row's flown (``phases``) or predicted phase table."""
    table = [p for p in (row.get(key) or []) if isinstance(p, dict) and "held" not in p["name"]]
    return table[k].get("settle_s") if table else None


def _x(row: dict) -> float | None:
    s, star = row.get("sigma"), row.get("sigma_star")
    if s is None or not star:
        return None
    return s / star


def write_figures(doc: dict, out: Path) -> list[Path]:
    """Kept in one piece: figure after figure, each a few lines of matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    rows = doc["cases"]
    fig, (ax_s, ax_d) = plt.subplots(1, 2, figsize=(12, 4.6))
    top = 1.0
    for group, label, colour in SWEEPS:
        pts = sorted(
            (r for r in rows if r["group"] == group and _x(r) is not None), key=lambda r: _x(r)
        )
        if not pts:
            continue
        xs = [_x(r) for r in pts]
        flown = [_phase(r, "phases", -1) for r in pts]
        pred = [_phase(r, "predicted", -1) for r in pts]
        top = max([top, *(v for v in flown + pred if v is not None)])
        ax_s.plot(
            xs,
            [math.nan if v is None else v for v in flown],
            "o-",
            color=colour,
            label=f"{label}: SITL",
        )
        ax_s.plot(
            xs,
            [math.nan if v is None else v for v in pred],
            "s--",
            color=colour,
            alpha=0.6,
            label=f"{label}: linear prediction",
        )
        for x, r, v in zip(xs, pts, flown, strict=True):
            if r.get("diverged"):
                ax_d.plot(x, r["diverged_t_s"] or 0.0, "X", color=colour, ms=10)
            if v is None:
                mark = "X" if r.get("diverged") else "^"
                ax_s.plot(x, top * 1.08, mark, color=colour, ms=9)
        ax_d.plot([], [], "X", color=colour, label=f"{label}: held by the supervisor")
    for ax in (ax_s, ax_d):
        ax.axvline(1.0, color="k", lw=0.8, ls=":")
        ax.set_xlabel("sigma / sigma* (the design's, sampled loop)")
    ax_s.set_ylabel("settling of the last phase, 5 cm band [s]")
    ax_s.set_title("settling against sigma (top: ^ not settled, X diverged)")
    ax_d.set_ylabel("mission time of the divergence hold [s]")
    ax_d.set_title("where the SITL diverges (the supervisor holds, then lands)")
    if ax_s.get_legend_handles_labels()[0]:
        ax_s.legend(fontsize=8)
    if ax_d.get_legend_handles_labels()[0]:
        ax_d.legend(fontsize=8)
    fig.tight_layout()
    p = out / "robustness_sweep.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    cases = [r for r in rows if r["group"] == "case"]
    phase_names = []
    for r in cases:
        for ph in r.get("phases") or []:
            if "held" not in ph["name"] and ph["name"] not in phase_names:
                phase_names.append(ph["name"])
    fig, (ax_t, ax_e) = plt.subplots(1, 2, figsize=(13, 4.4))
    width = 0.8 / max(1, len(phase_names))
    for k, name in enumerate(phase_names):
        xs, ts = [], []
        for x, r in enumerate(cases):
            ph = {p["name"]: p for p in r.get("phases") or []}.get(name)
            if ph is None:
                continue
            pos = x - 0.4 + (k + 0.5) * width
            if ph.get("settle_s") is None:
                ax_t.text(pos, 0.3, "not\nsettled", ha="center", fontsize=6, rotation=90)
            else:
                xs.append(pos)
                ts.append(ph["settle_s"])
        ax_t.bar(xs, ts, width, label=name)
    for x, r in enumerate(cases):
        if not r.get("flown"):
            ax_t.text(x, 0.3, "refused by\nthe gate", ha="center", va="bottom", fontsize=8)
    names = [r["name"] for r in cases]
    ax_t.set_xticks(range(len(cases)), names, rotation=15)
    ax_t.set_ylabel("settling into the 5 cm band [s]")
    ax_t.set_title("settling per phase (lockstep SITL)")
    ax_t.legend(fontsize=7)
    rms = [100 * (r.get("err_rms_m") or 0.0) for r in cases]
    ax_e.bar(range(len(cases)), rms, 0.5, color="C7")
    ax_e.set_xticks(range(len(cases)), names, rotation=15)
    ax_e.set_ylabel("worst phase's RMS error after settling [cm]")
    ax_e.set_title("formation error once settled")
    fig.tight_layout()
    p = out / "robustness_cases.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
