"""Figures of a mission from the ground-station log: trajectories, per-channel responses (as
the paper's Fig. 17-23) and the formation-error timeline, each a PNG beside ``mission.json``
holding the same numbers (10 Hz).

Up to :data:`SPREAD_ABOVE` agents every agent has its own line and a legend entry (outside the
axes). With more, the responses and the timeline show the spread across the agents instead
(:func:`spread`: the median, the 10-90 % band, the min-max band and the worst agent's own line)
and ``mission.json`` holds those numbers per time sample (``figures``); the trajectories keep
a thin line per agent, without a legend, each agent's id written beside its final position.

``mission.json``: ``agents`` (each agent's samples, :func:`series`), ``phases``, ``losses``,
``fault_windows`` and ``figures``: per PNG its form and, in the spread form, the spread.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from ground_station.mission import CHANNELS
from ground_station.summary import agents_text, clean, grouped
from tiltswarm.flightlog import read_flight_log

UNITS = {"x": "m", "y": "m", "z": "m", "phi": "rad", "theta": "rad", "psi": "rad"}
#: More agents than this: the responses and the timeline show the spread across agents.
SPREAD_ABOVE = 8
#: Smallest formation error drawn on the timeline's log axis [m].
ERR_FLOOR_M = 1e-4
_ANGLES = {"phi", "theta", "psi"}


def series(gs_log: Path | str, hz: float = 10.0) -> dict:
    """Each agent's ``/gs/agent<N>`` records, the first of every ``1 / hz`` s: ``{agent: {t_s
    (T,) [s], y (T, 6), slot (T, 6) [m, rad], err_m (T,) [m], flying (T,)}}``, agents in
    numerical order."""
    log = read_flight_log(gs_log)
    out = {}
    topics = [t for t in log.topics if t.startswith("/gs/agent")]
    for topic in sorted(topics, key=lambda t: int(t[len("/gs/agent") :])):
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


def on_grid(s: dict, hz: float = 10.0) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """The agents' samples (:func:`series`) on one time grid of ``1 / hz`` s: the grid's times
    ``(T,)`` [s] and, per agent, the grid index of each of its samples (a sample goes to the
    nearest grid time: the series keeps the first sample of every grid interval, a control
    period or less after its start; a second sample on one index is dropped)."""
    idx = {a: np.rint(np.asarray(d["t_s"], dtype=float) * hz).astype(int) for a, d in s.items()}
    if not idx or not any(len(k) for k in idx.values()):
        return np.zeros(0), {a: np.zeros(0, dtype=int) for a in s}
    k0 = min(int(k.min()) for k in idx.values() if len(k))
    k1 = max(int(k.max()) for k in idx.values() if len(k))
    return np.arange(k0, k1 + 1) / hz, {a: k - k0 for a, k in idx.items()}


def _gridded(s: dict, per_agent, hz: float, *shape: int):
    """``per_agent(d)`` of every agent's series ``d`` (an array, first axis its samples) on the
    grid of :func:`on_grid`: (times ``(T,)`` [s], agents ``(A,)``, values ``(A, T, *shape)``,
    NaN where the agent has no sample)."""
    t, idx = on_grid(s, hz)
    agents = list(s)
    out = np.full((len(agents), len(t), *shape), np.nan)
    for i, a in enumerate(agents):
        if s[a]["t_s"]:
            k, first = np.unique(idx[a], return_index=True)
            out[i, k] = per_agent(s[a])[first]
    return t, agents, out


def _output_error(d: dict) -> np.ndarray:
    """``y - slot`` of one agent's series ``(K, 6)`` [m, rad], angles wrapped into [-pi, pi),
    NaN where it is not flying."""
    err = np.asarray(d["y"], dtype=float) - np.asarray(d["slot"], dtype=float)
    for j, ch in enumerate(CHANNELS):
        if ch in _ANGLES:
            err[:, j] = (err[:, j] + np.pi) % (2 * np.pi) - np.pi
    err[~np.asarray(d["flying"], dtype=bool)] = np.nan
    return err


def channel_errors(s: dict, hz: float = 10.0) -> tuple[np.ndarray, list[int], np.ndarray]:
    """Each flying agent's output error ``y_i - (r + h_i)`` per channel on the grid of
    :func:`on_grid`: (times ``(T,)`` [s], agents ``(A,)``, errors ``(A, T, 6)`` [m, rad],
    angles wrapped into [-pi, pi), NaN where the agent has no sample or is not flying)."""
    return _gridded(s, _output_error, hz, len(CHANNELS))


def formation_errors(s: dict, hz: float = 10.0) -> tuple[np.ndarray, list[int], np.ndarray]:
    """Each flying agent's distance from its slot on the grid of :func:`on_grid`: (times
    ``(T,)`` [s], agents ``(A,)``, ``err_m`` ``(A, T)`` [m], NaN where the agent has no sample
    or is not flying)."""
    return _gridded(s, lambda d: np.where(d["flying"], np.asarray(d["err_m"], float), np.nan), hz)


def spread(v: np.ndarray, agents: list[int]) -> dict:
    """The spread across agents of ``v`` ``(A, T)`` (NaN: no value), per time sample ``(T,)``:
    ``median``, ``p10`` / ``p90`` (10th / 90th percentile), ``min``, ``max``, ``worst`` (the
    value farthest from zero) and ``worst_agent`` (whose it is), ``n`` (agents with a value;
    the others are NaN / None there); and ``worst_rms_agent``, the agent of the largest RMS
    over the whole run (``None`` without data) - the worst agent's line in the figures."""
    v = np.asarray(v, dtype=float).reshape(len(agents), -1)
    n = np.sum(np.isfinite(v), axis=0)
    cols = n > 0
    out = {k: np.full(v.shape[1], np.nan) for k in ("median", "p10", "p90", "min", "max", "worst")}
    worst_agent: list[int | None] = [None] * v.shape[1]
    if cols.any():
        w = v[:, cols]
        out["median"][cols] = np.nanmedian(w, axis=0)
        out["p10"][cols], out["p90"][cols] = np.nanpercentile(w, [10, 90], axis=0)
        out["min"][cols], out["max"][cols] = np.nanmin(w, axis=0), np.nanmax(w, axis=0)
        k = np.nanargmax(np.abs(w), axis=0)
        out["worst"][cols] = w[k, np.arange(w.shape[1])]
        for c, kk in zip(np.flatnonzero(cols), k, strict=True):
            worst_agent[c] = agents[kk]
    with warnings.catch_warnings():  # an agent without any value: its RMS is NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        rms = np.sqrt(np.nanmean(v**2, axis=1)) if v.size else np.zeros(len(agents))
    rms = np.where(np.isfinite(rms), rms, -1.0)
    worst_rms = agents[int(np.argmax(rms))] if len(agents) and rms.max() >= 0 else None
    return {
        **{k: np.round(x, 6).tolist() for k, x in out.items()},
        "worst_agent": worst_agent,
        "n": n.tolist(),
        "worst_rms_agent": worst_rms,
    }


def _draw_spread(
    ax, t: np.ndarray, sp: dict, worst: np.ndarray | None, floor=None, agent_in_label=False
) -> None:
    """The spread ``sp`` (:func:`spread`) over times ``t`` ``(T,)``: min-max band, 10-90 % band,
    median line; ``worst`` ``(T,)``: the worst agent's line (red; ``agent_in_label``: its id in
    the legend). ``floor``: values below it are drawn at it (a log axis)."""

    def arr(key):
        x = np.array(sp[key], dtype=float)
        return x if floor is None else np.maximum(x, floor)

    ax.fill_between(t, arr("min"), arr("max"), color="C0", alpha=0.15, lw=0, label="min-max")
    ax.fill_between(t, arr("p10"), arr("p90"), color="C0", alpha=0.35, lw=0, label="10-90 %")
    ax.plot(t, arr("median"), color="C0", lw=1.2, label="median")
    if worst is not None:
        w = worst if floor is None else np.maximum(worst, floor)
        who = f" {sp['worst_rms_agent']}" if agent_in_label else ""
        ax.plot(t, w, color="C3", lw=0.8, label=f"worst agent{who} (largest RMS)")


def _legend_outside(ax, fig=None, **kw):
    """A legend of what ``ax`` labels, if anything is (a run that ended before the formation has
    nothing): right of ``ax``, or below the axes of ``fig`` when it is given (a figure with
    constrained layout). Returns it, or None."""
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return None
    if fig is not None:
        return fig.legend(handles, labels, loc="outside lower center", **kw)
    return ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0, **kw)


def _phase_end_slots(d: dict, phases: list[dict]) -> list[list[float]]:
    """An agent's slots [north, east] [m] at the end of each phase it was flying at."""
    t = np.array(d["t_s"])
    out = []
    for p in phases:
        k = np.searchsorted(t, p["t_end_s"]) - 1
        if 0 <= k < len(t) and d["flying"][k]:
            out.append([float(d["slot"][k][0]), float(d["slot"][k][1])])
    return out


def trajectory_figure(s: dict, phases: list[dict]):
    """Top view of every agent's path (a thin line) and its slots at the end of each phase
    (circles), each agent's id beside its final position (on the side away from the middle of
    its own path, which is where the other lines are least); a legend right of the axes up to
    :data:`SPREAD_ABOVE` agents, none above. Returns (the figure, its numbers for
    ``mission.json``)."""
    import matplotlib.pyplot as plt
    from matplotlib import patheffects

    halo = [patheffects.withStroke(linewidth=2.0, foreground="white")]  # legible over lines
    many = len(s) > SPREAD_ABOVE
    size = 6.5 if len(s) <= 24 else 9.0
    fig, ax = plt.subplots(figsize=(size, size), layout="constrained")
    finals = {a: d["y"][-1][:2] for a, d in s.items() if d["y"]}
    slots = {}
    for a, d in s.items():
        if not d["y"]:
            continue
        y = np.array(d["y"])
        (ln,) = ax.plot(y[:, 1], y[:, 0], lw=0.7 if many else 1.0, label=f"agent {a}")
        slots[a] = _phase_end_slots(d, phases)
        for north, east in slots[a]:
            ax.plot(
                east, north, "o", ms=4 if many else 7, mfc="none", mew=0.8, color=ln.get_color()
            )
        ax.plot(y[-1, 1], y[-1, 0], ".", ms=3, color=ln.get_color())
        away = y[-1, :2] - y[:, :2].mean(axis=0)  # [north, east]: off the agent's own path
        norm = np.linalg.norm(away)
        u = away / norm if norm > 1e-6 else np.array([1.0, 0.0])
        ax.annotate(
            str(a),
            (y[-1, 1], y[-1, 0]),
            xytext=(9 * u[1], 9 * u[0]),
            textcoords="offset points",
            ha="center",
            va="center",
            fontsize=6.5 if many else 8,
            color=ln.get_color(),
            zorder=5,
            path_effects=halo,
        )
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_aspect("equal")
    ax.margins(0.06)
    ax.grid(alpha=0.3)
    legend = None if many else _legend_outside(ax, fontsize=8)
    ax.set_title(
        f"trajectories of {len(s)} agents (circles: formation slots at the end of each phase; "
        "dot and id: final position)",
        fontsize=9,
    )
    meta = {
        "form": "labelled" if many else "legend",
        "legend": "outside" if legend is not None else "none",
        "final_north_east_m": finals,
        "phase_end_slots_north_east_m": slots,
    }
    return fig, meta


def response_figure(s: dict):
    """Per channel: up to :data:`SPREAD_ABOVE` agents each agent's output ``y_i`` (solid) and
    slot ``r + h_i`` (dashed), a legend below the axes; above, the spread of the error
    ``y_i - (r + h_i)`` across the flying agents (:func:`spread`) with the line of the
    channel's worst agent (largest RMS). Returns (the figure, its numbers for
    ``mission.json``: the spread per channel, or a pointer to ``agents``)."""
    import matplotlib.pyplot as plt

    many = len(s) > SPREAD_ABOVE
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True, layout="constrained")
    if many:
        t, agents, e = channel_errors(s)
        meta = {
            "form": "spread",
            "quantity": "y_i - (r + h_i) of the flying agents [m, rad], angles wrapped",
            "t_s": np.round(t, 3).tolist(),
            "channels": {},
        }
    else:
        meta = {"form": "per_agent", "numbers": "agents (y, slot)"}
    for j, ch in enumerate(CHANNELS):
        ax = axes[j % 3, j // 3]
        if many:
            sp = spread(e[:, :, j], agents)
            meta["channels"][ch] = sp
            w = sp["worst_rms_agent"]
            _draw_spread(ax, t, sp, None if w is None else e[agents.index(w), :, j])
            ax.set_ylabel(f"{ch} error [{UNITS[ch]}]")
            ax.set_title(f"{ch}: worst agent {w}" if w is not None else ch, fontsize=8)
        else:
            for a, d in s.items():
                (ln,) = ax.plot(d["t_s"], [v[j] for v in d["y"]], lw=1, label=f"agent {a}")
                ax.plot(d["t_s"], [v[j] for v in d["slot"]], "--", lw=0.8, color=ln.get_color())
            ax.set_ylabel(f"{ch} [{UNITS[ch]}]")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("mission time [s]")
    axes[-1, 1].set_xlabel("mission time [s]")
    _legend_outside(axes[0, 0], fig, fontsize=8, ncol=4 if many else min(len(s), 8))
    fig.suptitle(
        f"output error y_i - (r + h_i) across {len(s)} agents (flying samples), local NED"
        if many
        else "outputs y_i (solid) and slots r + h_i (dashed), local NED"
    )
    return fig, meta


def timeline_figure(s: dict, summary: dict | None = None):
    """Each agent's distance from its slot over mission time (log axis; the spread across the
    flying agents above :data:`SPREAD_ABOVE` agents, :func:`spread`), the 5 cm line, the losses
    (lost / detected / re-formed) and the fault windows shaded; a legend right of the axes.
    Returns (the figure, its numbers for ``mission.json``)."""
    import matplotlib.pyplot as plt

    many = len(s) > SPREAD_ABOVE
    fig, ax = plt.subplots(figsize=(11, 4), layout="constrained")
    if many:
        t, agents, e = formation_errors(s)
        sp = spread(e, agents)
        w = sp["worst_rms_agent"]
        worst = None if w is None else e[agents.index(w)]
        _draw_spread(ax, t, sp, worst, floor=ERR_FLOOR_M, agent_in_label=True)
        ax.set_yscale("log")
        meta = {"form": "spread", "quantity": "err_m of the flying agents [m]"}
        meta.update(t_s=np.round(t, 3).tolist(), err_m=sp)
    else:
        for a, d in s.items():
            err = np.where(d["flying"], d["err_m"], np.nan)
            ax.semilogy(d["t_s"], np.maximum(err, ERR_FLOOR_M), lw=1, label=f"agent {a}")
        meta = {"form": "per_agent", "numbers": "agents (err_m, flying)"}
    ax.axhline(0.05, color="k", lw=0.8, ls=":", label="5 cm")
    for win in (summary or {}).get("fault_windows", []):
        ax.axvspan(win["t_start_s"], win["t_end_s"], color="r", alpha=0.12, lw=0)
    losses = (summary or {}).get("losses", [])
    for loss in losses:
        ax.axvline(loss["t_lost_s"], color="r", lw=0.8)
        ax.axvline(loss["t_detected_s"], color="r", lw=0.8, ls="--")
        if loss.get("t_reformed_s") is not None:
            ax.axvline(loss["t_reformed_s"], color="g", lw=0.8, ls="--")
    # agents lost together (detected in the same or adjacent ticks): one label
    for _t, group in grouped((x["t_detected_s"], k) for k, x in enumerate(losses)):
        first = min(losses[k]["t_lost_s"] for k in group)
        who = agents_text({losses[k]["agent"] for k in group})
        plural = "s" if len(group) > 1 else ""
        ax.text(first, 1.0, f" agent{plural} {who} lost", color="r", fontsize=8)
    ax.set_xlabel("mission time [s]")
    ax.set_ylabel("distance from slot [m]")
    ax.grid(alpha=0.3, which="both")
    _legend_outside(ax, fontsize=7)
    what = f"spread across {len(s)} agents" if many else "per agent"
    ax.set_title(
        f"formation error, {what} (red: lost / detected, shaded: not yet detected, out of the "
        "phase figures; green: re-formed)",
        fontsize=9,
    )
    return fig, meta


def mission_figures(gs_log: Path | str, out_dir: Path, summary: dict | None = None) -> list[Path]:
    """``trajectories.png``, ``responses.png``, ``timeline.png`` and ``mission.json`` (module
    doc) in ``out_dir`` from the ground-station log ``gs_log``; ``summary``: the run's
    ``phases``, ``losses`` and ``fault_windows`` (any may be missing). Returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = series(gs_log)
    summary = summary or {}
    drawn = {
        "trajectories.png": trajectory_figure(s, summary.get("phases", [])),
        "responses.png": response_figure(s),
        "timeline.png": timeline_figure(s, summary),
    }
    written = []
    for name, (fig, _) in drawn.items():
        written.append(out_dir / name)
        fig.savefig(written[-1], dpi=120, bbox_inches="tight")
        plt.close(fig)
    doc = {
        "agents": {str(a): d for a, d in s.items()},
        "phases": summary.get("phases", []),
        "losses": summary.get("losses", []),
        "fault_windows": summary.get("fault_windows", []),
        "figures": {name: meta for name, (_, meta) in drawn.items()},
    }
    written.append(out_dir / "mission.json")
    written[-1].write_text(json.dumps(clean(doc)))
    return written
