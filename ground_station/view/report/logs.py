"""Reading a run folder's logs: ``gs.mcap`` and every ``vehicle<N>.mcap``, any of them missing,
unreadable or cut short, and what each file holds (complete or not, messages, last time)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from tiltswarm.flightlog import FlightLog, read_flight_log

GS_LOG = "gs.mcap"
_VEHICLE_LOG = re.compile(r"^vehicle(\d+)\.mcap$")


class ReportError(ValueError):
    """Nothing to report on; the message names the folder."""


@dataclass
class RunLogs:
    """The flight logs of one run folder (None / absent: no such file)."""

    folder: Path
    gs: FlightLog | None = None
    vehicles: dict[int, FlightLog] = field(default_factory=dict)


def _read(path: Path) -> FlightLog:
    try:
        return read_flight_log(path)
    except OSError as exc:
        return FlightLog(path, complete=False, problem=f"unreadable: {exc}")


def read_logs(logdir: Path | str) -> RunLogs:
    """Every log of a run folder; :class:`ReportError` if it holds none."""
    folder = Path(logdir)
    if not folder.is_dir():
        raise ReportError(f"{folder}: no such folder")
    vehicles = {}
    for p in folder.glob("vehicle*.mcap"):
        m = _VEHICLE_LOG.match(p.name)
        if m and p.is_file():
            vehicles[int(m.group(1))] = p
    gs = folder / GS_LOG
    if not gs.is_file() and not vehicles:
        raise ReportError(f"{folder}: no flight logs in it (gs.mcap, vehicle<N>.mcap)")
    return RunLogs(
        folder,
        _read(gs) if gs.is_file() else None,
        {a: _read(p) for a, p in sorted(vehicles.items())},
    )


def log_integrity(log: FlightLog) -> dict:
    times = [m.time_s for m in log.messages]
    return {
        "file": log.path.name,
        "status": "complete" if log.complete else "cut short",
        "complete": log.complete,
        "problem": log.problem or None,
        "bytes": log.path.stat().st_size if log.path.exists() else None,
        "messages": len(times),
        "first_time_s": round(min(times), 6) if times else None,
        "last_time_s": round(max(times), 6) if times else None,
    }
