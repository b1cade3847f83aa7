"""The report as text: the tables ``tiltswarm report`` prints (:func:`format_report`)."""

from __future__ import annotations

from ground_station.summary import formation_lines
from ground_station.view.report.vehicles import TOUCHDOWN_WINDOW_S

#: Text report: at most this many events of one kind are listed (the JSON holds them all).
MAX_EVENTS_PER_KIND = 12
#: Text report: with more links than this, the zenoh links are summed into one row.
MAX_LINK_ROWS = 16


def _cell(x, fmt: str = "") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and fmt:
        return format(x, fmt)
    return str(x)


def grid(header: list[str], rows: list[list], align: str = "") -> list[str]:
    """A plain text table: ``align`` one of l / r per column (default: first l, others r)."""
    cells = [header, *rows]
    n = len(header)
    align = align or "l" + "r" * (n - 1)
    widths = [max(len(r[i]) for r in cells) for i in range(n)]
    lines = []
    for r in cells:
        parts = [
            r[i].ljust(widths[i]) if align[i] == "l" else r[i].rjust(widths[i]) for i in range(n)
        ]
        lines.append("  ".join(parts).rstrip())
    return lines


def _link_rows(links: dict, max_rows: int = MAX_LINK_ROWS) -> dict:
    """The links for the text table: all of them, or with many, the zenoh ones summed."""
    if len(links) <= max_rows:
        return links
    zen = {n: s for n, s in links.items() if n.startswith("zenoh/")}
    out = {n: s for n, s in links.items() if n not in zen}
    if zen:
        offered = sum(s.get("offered", 0) for s in zen.values())
        delivered = sum(s.get("delivered", 0) for s in zen.values())
        lost = sum(s.get("lost", 0) for s in zen.values())
        delay = sum((s.get("mean_delay_ms") or 0.0) * s.get("delivered", 0) for s in zen.values())
        out[f"zenoh/* ({len(zen)} links)"] = {
            "offered": offered,
            "delivered": delivered,
            "lost": lost,
            "loss_pct": 100.0 * lost / offered if offered else 0.0,
            "mean_delay_ms": delay / delivered if delivered else 0.0,
            "delay_max_s": max((s.get("delay_max_s") or 0.0) for s in zen.values()),
        }
    return out


def _event_rows(events: list[dict], per_kind: int = MAX_EVENTS_PER_KIND) -> tuple[list, dict]:
    shown: dict[str, int] = {}
    rows, skipped = [], {}
    for e in events:
        k = e["kind"]
        shown[k] = shown.get(k, 0) + 1
        if shown[k] > per_kind:
            skipped[k] = skipped.get(k, 0) + 1
            continue
        rows.append(
            [
                _cell(e["t_s"], ".2f"),
                _cell(e["t_mission_s"], ".2f"),
                k,
                _cell(e["agent"]),
                e["text"],
            ]
        )
    return rows, skipped


def format_report(doc: dict) -> str:
    """The readable text of a report document.
    Kept in one piece: the report's sections in the order they print."""
    L: list[str] = []
    head = f"run {doc['log_dir']}"
    if doc.get("mission"):
        head += f": mission {doc['mission']!r}"
    head += f", agents {doc['agents']}"
    if doc.get("mission_start_s") is not None:
        head += f"; mission clock started at ground-station time {doc['mission_start_s']:.2f} s"
    L.append(head)

    L += ["", "log files"]
    L += grid(
        ["file", "status", "messages", "last t s", "problem"],
        [
            [
                f["file"],
                f["status"],
                str(f["messages"]),
                _cell(f["last_time_s"], ".2f"),
                f["problem"] or "",
            ]
            for f in doc["logs"]
        ],
        "llrrl",
    )

    if doc.get("phases") is not None:
        ev = doc["events"]
        L += ["", f"ground-station events ({len(ev)})"]
        rows, skipped = _event_rows(ev)
        L += grid(["gs t s", "mission s", "kind", "agent", "text"], rows, "rrlrl")
        for k, n in skipped.items():
            L.append(f"... and {n} more {k!r} events (all in the JSON)")
        fr = doc["formation"]
        L += ["", f"formation phases (steps: {fr['formation_steps_from']})"]
        L += formation_lines(doc["phases"], doc["losses"])
        if doc["losses"]:
            L.append(
                "t_lost: the fault injected, else the last time heard (from "
                + "; ".join(
                    sorted({f"agent {x['agent']}: {x['t_last_heard_from']}" for x in doc["losses"]})
                )
                + ")"
            )
        L.append(
            "mission completed"
            if doc["completed"]
            else f"mission NOT completed: {doc['failure'] or 'no end in the log'}"
        )

    gl = doc.get("gs_links")
    if gl:
        L += ["", f"simulated link impairment (cumulative at {gl['t_s']:.2f} s)"]
        shown = _link_rows(gl["links"])
        L += grid(
            ["link", "offered", "delivered", "lost", "loss %", "mean delay ms", "max delay s"],
            [
                [
                    name,
                    _cell(s.get("offered")),
                    _cell(s.get("delivered")),
                    _cell(s.get("lost")),
                    _cell(s.get("loss_pct"), ".2f"),
                    _cell(s.get("mean_delay_ms"), ".1f"),
                    _cell(s.get("delay_max_s"), ".3f"),
                ]
                for name, s in shown.items()
            ],
        )
        if len(shown) < len(gl["links"]):
            L.append("(the zenoh links one by one: in the JSON and links.png)")
        if gl.get("rejected"):
            refused = {
                a: {k: v for k, v in r.items() if v} for a, r in sorted(gl["rejected"].items())
            }
            refused = {a: r for a, r in refused.items() if r}
            L.append(f"inputs the ground station refused: {refused or 'none'}")

    vs = doc["vehicles"]
    if vs:
        L += ["", "vehicles (MAVLink counters at the end of each log; setpoint age on arrival)"]
        rows = []
        for a, v in vs.items():
            lk = v["link"] or {}
            sp = v["setpoint_latency"]
            td = v["touchdown"]
            landing = _cell(td["max_abs_vd_m_s"], ".2f")
            if td["airborne_at_end"]:
                landing += " (airborne at end)"
            reasons = ", ".join(f"{k} {n}" for k, n in sorted((lk.get("by_reason") or {}).items()))
            rows.append(
                [
                    a,
                    _cell(lk.get("rx_messages")),
                    _cell(lk.get("tx_messages")),
                    _cell(lk.get("bad_frames")),
                    _cell(lk.get("bad_signature")),
                    _cell(lk.get("rejected")),
                    _cell(sp["median_ms"], ".1f"),
                    _cell(sp["p99_ms"], ".1f"),
                    _cell(sp["max_ms"], ".1f"),
                    str(len(td["touchdowns"])),
                    landing,
                    reasons,
                ]
            )
        L += grid(
            [
                "vehicle",
                "rx",
                "tx",
                "bad frames",
                "bad sig",
                "rejected",
                "age med ms",
                "p99 ms",
                "max ms",
                "touchdowns",
                "|vd| m/s",
                "refused by reason",
            ],
            rows,
            "lrrrrrrrrrll",
        )
        L.append(
            f"|vd|: largest vertical speed in the {TOUCHDOWN_WINDOW_S:g} s before touchdown "
            "(the largest of the vehicle's touchdowns)"
        )
        L += ["", "vehicle mode / failsafe / fault events"]
        rows = [
            [
                a,
                _cell(e["t_s"], ".2f"),
                _cell(e["t_mission_s"], ".2f"),
                e["kind"] or "",
                e["text"],
            ]
            for a, v in vs.items()
            for e in v["events"]
            if e["kind"] in ("mode", "failsafe", "fault")
        ]
        L += grid(["vehicle", "t s", "mission s", "kind", "text"], rows, "lrrll")
    if doc["notes"]:
        L += ["", "notes"]
        L += [f"- {n}" for n in doc["notes"]]
    return "\n".join(L)
