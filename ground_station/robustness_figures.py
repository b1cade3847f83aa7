"""Figures of ``tiltswarm robustness`` (matplotlib, Agg), from its ``robustness.json`` document:
the sigma sweeps (settling and peak error against sigma / sigma*, flown beside the linear
prediction, divergence marked) and the cases beside the nominal flight."""

from __future__ import annotations

import math
from pathlib import Path

SWEEPS = (("sweep-nominal", "nominal model", "C0"), ("sweep-delta", "paper's delta", "C3"))


def _pred(row: dict, key: str) -> float | None:
    pred = row.get("predicted") or []
    vals = [p.get(key) for p in pred if isinstance(p, dict) and p.get(key) is not None]
    return max(vals) if vals else None


def _x(row: dict) -> float | None:
    s, star = row.get("sigma"), row.get("sigma_star")
    if s is None or not star:
        return None
    return s / star


def write_figures(doc: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    rows = doc["cases"]
    fig, (ax_s, ax_e) = plt.subplots(1, 2, figsize=(12, 4.6))
    for group, label, colour in SWEEPS:
        pts = sorted(
            (r for r in rows if r["group"] == group and _x(r) is not None), key=lambda r: _x(r)
        )
        if not pts:
            continue
        xs = [_x(r) for r in pts]
        for ax, key, pkey in ((ax_s, "settle_max_s", "settle_s"), (ax_e, "err_peak_m", None)):
            flown = [r.get(key) if r.get("flown") else None for r in pts]
            ax.plot(
                xs,
                [math.nan if v is None else v for v in flown],
                "o-",
                color=colour,
                label=f"{label}: SITL",
            )
            if pkey is not None:
                pred = [_pred(r, pkey) for r in pts]
                ax.plot(
                    xs,
                    [math.nan if v is None else v for v in pred],
                    "s--",
                    color=colour,
                    alpha=0.6,
                    label=f"{label}: linear prediction",
                )
            for x, r in zip(xs, pts, strict=True):
                if r.get("diverged") or (r.get("flown") and not r.get("stable")):
                    ax.axvline(x, color=colour, alpha=0.15, lw=6)
        for ax in (ax_s, ax_e):
            ax.axvline(1.0, color="k", lw=0.8, ls=":")
    ax_s.set_xscale("log")
    ax_e.set_xscale("log")
    ax_s.set_xlabel("sigma / sigma* (design, discrete)")
    ax_e.set_xlabel("sigma / sigma* (design, discrete)")
    ax_s.set_ylabel("slowest phase settling, 5 cm band [s]")
    ax_e.set_ylabel("peak formation error [m]")
    ax_e.set_yscale("log")
    ax_s.set_title("settling against sigma (shaded: not stable on the SITL)")
    ax_e.set_title("peak error against sigma")
    if ax_s.get_legend_handles_labels()[0]:
        ax_s.legend(fontsize=8)
    fig.tight_layout()
    p = out / "robustness_sweep.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    cases = [r for r in rows if r["group"] == "case"]
    fig, ax = plt.subplots(figsize=(9, 4.2))
    names = [r["name"] for r in cases]
    rms = [r.get("err_rms_m") or 0.0 for r in cases]
    mx = [r.get("err_max_m") or 0.0 for r in cases]
    xs = range(len(cases))
    ax.bar([x - 0.2 for x in xs], [v * 100 for v in rms], 0.4, label="RMS after settling")
    ax.bar([x + 0.2 for x in xs], [v * 100 for v in mx], 0.4, label="max after settling")
    for x, r in zip(xs, cases, strict=True):
        if not r.get("flown"):
            ax.text(x, 0.2, "refused by\nthe gate", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(list(xs), names, rotation=15)
    ax.set_ylabel("formation error [cm]")
    ax.set_title("robustness cases (lockstep SITL)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "robustness_cases.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
