"""The report as one JSON-ready document, from a run folder's logs (:func:`build_report`)."""

from __future__ import annotations

from ground_station.summary import agent_records, clean
from ground_station.view.report.gs import (
    DONE_TEXT,
    formation_report,
    gs_events,
    gs_links,
    mission_start_s,
)
from ground_station.view.report.logs import RunLogs, log_integrity
from ground_station.view.report.vehicles import vehicle_report


def build_report(logs: RunLogs, mission=None) -> dict:
    """Everything the package doc lists, as one JSON-ready document."""
    gs = logs.gs
    notes = []
    doc: dict = {"log_dir": str(logs.folder)}
    t0 = None
    if gs is None:
        notes.append("no gs.mcap: no ground-station events, phases, losses or link impairment")
        doc.update(
            mission=None,
            agents=sorted(logs.vehicles),
            mission_start_s=None,
            events=[],
            phases=None,
            losses=None,
            completed=None,
            failure=None,
            gs_links=None,
        )
    else:
        t0 = mission_start_s(gs)
        events = gs_events(gs, t0)
        topo = gs.topic("/gs/topology")
        agents = sorted(
            set(topo[0].data.get("agents", [])) if topo else set(agent_records(gs))
        ) or sorted(logs.vehicles)
        fr = formation_report(gs, events, mission)
        failure = next((e["text"] for e in events if e["kind"] in ("error", "abort")), None)
        done = any(e["kind"] == "stage" and e["text"] == DONE_TEXT for e in events)
        if not done and failure is None and not gs.complete:
            failure = f"the ground-station log is cut short ({gs.problem})"
        doc.update(
            mission=gs.metadata.get("mission"),
            agents=agents,
            mission_start_s=t0,
            events=events,
            event_counts=_counts(events),
            phases=fr.pop("phases"),
            losses=fr.pop("losses"),
            completed=bool(done and failure is None),
            failure=failure,
            formation=fr,
            gs_links=gs_links(gs),
        )
        if fr["formation_steps_warning"]:
            notes.append(fr["formation_steps_warning"])
        if t0 is None:
            notes.append("the mission clock never started: no formation flight in the log")
        missing = [a for a in agents if a not in logs.vehicles]
        if missing:
            notes.append(f"no vehicle log for agent {', '.join(map(str, missing))}")
    doc["vehicles"] = {str(a): vehicle_report(v, t0) for a, v in logs.vehicles.items()}
    files = ([gs] if gs is not None else []) + list(logs.vehicles.values())
    doc["logs"] = [log_integrity(f) for f in files]
    for f in doc["logs"]:
        if not f["complete"]:
            notes.append(f"{f['file']} is cut short: {f['problem']}")
    doc["notes"] = notes
    return clean(doc)


def _counts(events: list[dict]) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in events:
        out[e["kind"]] = out.get(e["kind"], 0) + 1
    return out
