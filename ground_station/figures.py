"""Figures of a mission from the ground-station log: trajectories, per-channel responses (as
the paper's Fig. 17-23) and the loss timeline, each a PNG beside ``mission.json`` holding the
same numbers (10 Hz)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ground_station.mission import CHANNELS
from ground_station.summary import clean
from tiltswarm.flightlog import read_flight_log

UNITS = {"x": "m", "y": "m", "z": "m", "phi": "rad", "theta": "rad", "psi": "rad"}


def series(gs_log: Path | str, hz: float = 10.0) -> dict:
    log = read_flight_log(gs_log)
    out = {}
    for topic in sorted(log.topics):
        if not topic.startswith("/gs/agent"):
            continue
        msgs = log.topic(topic)
        if not msgs:
            continue
        t = np.array([m.data["t_mission_s"] for m in msgs])
        keep = np.r_[True, np.diff(np.floor(t * hz)) > 0]
        d = [m.data for m, k in zip(msgs, keep, strict=True) if k]
        out[int(topic[len("/gs/agent") :])] = {
            "t_s": [round(x["t_mission_s"], 3) for x in d],
            "y": [x["y"] for x in d],
            "slot": [x["slot"] for x in d],
            "err_m": [x["err_m"] for x in d],
            "flying": [x["flying"] for x in d],
        }
    return out


def _legend(ax, **kw) -> None:
    """A legend if anything is labelled (a run that ended before the formation has nothing)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**kw)


def mission_figures(gs_log: Path | str, out_dir: Path, summary: dict | None = None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    s = series(gs_log)
    losses = (summary or {}).get("losses", [])
    phases = (summary or {}).get("phases", [])
    written = []

    fig, ax = plt.subplots(figsize=(6.5, 6))
    for a, d in s.items():
        y = np.array(d["y"])
        slot = np.array(d["slot"])
        (ln,) = ax.plot(y[:, 1], y[:, 0], lw=1, label=f"agent {a}")
        for p in phases:  # the slot each agent held at the end of each phase
            t = np.array(d["t_s"])
            k = np.searchsorted(t, p["t_end_s"]) - 1
            if 0 <= k < len(t) and d["flying"][k]:
                ax.plot(slot[k, 1], slot[k, 0], "o", ms=7, mfc="none", color=ln.get_color())
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    _legend(ax, fontsize=8)
    ax.set_title("trajectories (circles: formation slots at the end of each phase)")
    written.append(out_dir / "trajectories.png")
    fig.savefig(written[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for j, ch in enumerate(CHANNELS):
        ax = axes[j % 3, j // 3]
        for a, d in s.items():
            (ln,) = ax.plot(d["t_s"], [v[j] for v in d["y"]], lw=1, label=f"agent {a}")
            ax.plot(d["t_s"], [v[j] for v in d["slot"]], "--", lw=0.8, color=ln.get_color())
        ax.set_ylabel(f"{ch} [{UNITS[ch]}]")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("mission time [s]")
    axes[-1, 1].set_xlabel("mission time [s]")
    _legend(axes[0, 0], fontsize=7, ncol=3)
    fig.suptitle("outputs y_i (solid) and slots r + h_i (dashed), local NED")
    written.append(out_dir / "responses.png")
    fig.savefig(written[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 4))
    for a, d in s.items():
        err = np.where(d["flying"], d["err_m"], np.nan)
        ax.semilogy(d["t_s"], np.maximum(err, 1e-4), lw=1, label=f"agent {a}")
    ax.axhline(0.05, color="k", lw=0.8, ls=":", label="5 cm")
    for w in (summary or {}).get("fault_windows", []):
        ax.axvspan(w["t_start_s"], w["t_end_s"], color="r", alpha=0.12, lw=0)
    for loss in losses:
        ax.axvline(loss["t_lost_s"], color="r", lw=0.8)
        ax.axvline(loss["t_detected_s"], color="r", lw=0.8, ls="--")
        if loss.get("t_reformed_s") is not None:
            ax.axvline(loss["t_reformed_s"], color="g", lw=0.8, ls="--")
        ax.text(loss["t_lost_s"], 1.0, f" agent {loss['agent']} lost", color="r", fontsize=8)
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel("distance from slot [m]")
    ax.grid(alpha=0.3, which="both")
    _legend(ax, fontsize=7, ncol=4)
    ax.set_title(
        "formation error (red: lost / detected, shaded: not yet detected, out of the phase "
        "figures; green: re-formed)",
        fontsize=9,
    )
    written.append(out_dir / "timeline.png")
    fig.savefig(written[-1], dpi=120, bbox_inches="tight")
    plt.close(fig)

    doc = {
        "agents": {str(a): d for a, d in s.items()},
        "phases": phases,
        "losses": losses,
        "fault_windows": (summary or {}).get("fault_windows", []),
    }
    written.append(out_dir / "mission.json")
    written[-1].write_text(json.dumps(clean(doc)))
    return written
