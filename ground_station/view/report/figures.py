"""The report's figures: the mission figures of :mod:`ground_station.view.figures` and the chart of
the simulated link impairment per link."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ground_station.summary import clean
from ground_station.view.report.gs import LOST_KINDS
from ground_station.view.report.logs import RunLogs


def link_figure(links: dict, out_dir: Path) -> list[Path]:
    """Bar chart of the simulated impairment per link (loss by cause, delay), ``links.png``
    beside ``links.json`` holding the same numbers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(links)
    y = np.arange(len(names))
    fig, (ax1, ax2) = plt.subplots(
        1, 2, figsize=(11, 1.2 + 0.28 * len(names)), sharey=True, layout="constrained"
    )
    left = np.zeros(len(names))
    for kind in LOST_KINDS:
        pct = np.array(
            [
                100.0 * links[n].get(kind, 0) / links[n]["offered"]
                if links[n].get("offered")
                else 0
                for n in names
            ]
        )
        if pct.any():
            ax1.barh(y, pct, left=left, label=kind[len("lost_") :])
            left += pct
    ax1.set_yticks(y, names, fontsize=7)
    ax1.invert_yaxis()
    ax1.set_xlabel("lost [% of offered]")
    ax1.grid(alpha=0.3, axis="x")
    if left.any():
        ax1.legend(fontsize=7)
    mean = [links[n].get("mean_delay_ms") or 0.0 for n in names]
    mx = [1e3 * (links[n].get("delay_max_s") or 0.0) for n in names]
    ax2.barh(y, mean, label="mean")
    ax2.plot(mx, y, "k|", ms=8, label="max")
    ax2.set_xlabel("delay [ms]")
    ax2.grid(alpha=0.3, axis="x")
    ax2.legend(fontsize=7)
    fig.suptitle("simulated link impairment per link (cumulative, end of the run)")
    png = out_dir / "links.png"
    fig.savefig(png, dpi=120, bbox_inches="tight")
    plt.close(fig)
    js = out_dir / "links.json"
    js.write_text(json.dumps(clean(links), indent=1))
    return [png, js]


def report_figures(logs: RunLogs, doc: dict, out_dir: Path | str) -> list[Path]:
    """The mission figures (:func:`ground_station.view.figures.mission_figures`, from gs.mcap and
    the report's phases, losses and fault windows: the figures of ``tiltswarm up``, drawn by the
    same code, the spread form above eight agents included) and, with ``/gs/links``, the link
    chart."""
    out_dir = Path(out_dir)
    written: list[Path] = []
    if logs.gs is not None and any(m.topic.startswith("/gs/agent") for m in logs.gs.messages):
        from ground_station.view.figures import mission_figures

        windows = (doc.get("formation") or {}).get("fault_windows", [])
        written += mission_figures(
            logs.gs.path,
            out_dir,
            {"phases": doc["phases"], "losses": doc["losses"], "fault_windows": windows},
        )
    if doc.get("gs_links") and doc["gs_links"]["links"]:
        written += link_figure(doc["gs_links"]["links"], out_dir)
    return written
