"""``tiltswarm report LOGDIR``: what happened in a run, from its MCAP logs alone.

Reads the ground station's ``gs.mcap`` and every ``vehicle<N>.mcap`` of the folder - any of
them may be missing or cut short (a crash, a ``kill -9``: :func:`~tiltswarm.flightlog.
read_flight_log` reads what is there and says so) - and reports:

- the ground station's events (``/gs/events``: stages, faults, lost / rejoined agents, topology
  decisions, refusals, warnings, stale / fresh neighbours, errors, aborts);
- the formation phases and the losses with their detection latencies, computed by
  :func:`ground_station.summary.formation_summary` - the code of the live summary, so the
  numbers are those of the run's ``--summary-json``;
- link statistics: the simulated impairment per link (``/gs/links``, cumulative: its last
  record counts) and each vehicle's MAVLink counters (``/vehicle/link``, cumulative too);
- per vehicle: the end-to-end setpoint latency (``/vehicle/setpoint_rx``: receive time minus
  the stamp of the telemetry the setpoint answers), the mode / failsafe / fault events
  (``/vehicle/events``), the vertical speed at each touchdown (``/vehicle/state``: the largest
  ``|v_down|`` in the :data:`TOUCHDOWN_WINDOW_S` before ``on_ground`` becomes true after the
  vehicle was airborne);
- per file: complete or cut short (and why), messages, last timestamp.

What the logs do not hold, and how it is recovered:

- The formation schedule (step times and names). It comes from the mission when one is known
  (``--mission FILE``, or the built-in mission when the log's mission name is its name) and is
  checked against the formation offsets ``h_i`` the nodes logged; otherwise the steps are
  inferred from those offsets: a change that no loss or rejoin decision explains (within
  :data:`RESPACE_WINDOW_S` after one) is a step, named ``formation 1``, ``formation 2``, ...,
  at the roundest time between the last sample with the old offsets and the first with the
  new ones. (Without the mission a first formation is taken to start at mission time 0.)
- The mission duration: the ``land`` stage event says it ("mission time 45 s reached").
- When a lost agent was last heard, which is its ``t_lost`` when no fault was injected on it:
  for a "link silent" loss the reason says how long nothing had come ("nothing for 0.30 s"),
  so it is the detection time minus that; for every other reason (EMERGENCY, CRITICAL, node
  liveliness, left OFFBOARD, HEARTBEATs missing while other messages arrive) the vehicle was
  still being heard when the supervisor decided, and the detection time stands for it (the
  live value is at most one control period earlier). ``t_last_heard_from`` says which.
- Event times are logged rounded to 0.1 ms: a phase start taken from one is moved onto the
  control-period sample it stands for.

Times are mission time where one is given (``t_mission_s``: simulation seconds since the
formation flight began), else the log's own clock (``t_s``). A vehicle's log runs on its
simulation clock, which under the lockstep clock (its ``clock`` metadata) is the ground
station's: its events then also get mission times.

The parts: :mod:`~ground_station.view.report.logs` reads the folder,
:mod:`~ground_station.view.report.gs` and :mod:`~ground_station.view.report.vehicles` say what the
ground station's and each vehicle's log hold, :mod:`~ground_station.view.report.document` puts them
in one document, :mod:`~ground_station.view.report.text` prints it and
:mod:`~ground_station.view.report.figures` draws it.
"""

from __future__ import annotations

import json
from pathlib import Path

from ground_station.summary import clean
from ground_station.view.report.document import build_report
from ground_station.view.report.figures import report_figures
from ground_station.view.report.logs import ReportError, RunLogs, read_logs
from ground_station.view.report.text import format_report
from ground_station.view.report.vehicles import TOUCHDOWN_WINDOW_S

__all__ = [
    "TOUCHDOWN_WINDOW_S",
    "ReportError",
    "RunLogs",
    "build_report",
    "format_report",
    "read_logs",
    "report",
    "report_figures",
]


def report(
    logdir: Path | str,
    json_path: Path | str | None = None,
    figures_dir: Path | str | None = None,
    mission=None,
    echo=print,
) -> dict:
    """Read a run folder, print the report, write its JSON and figures; returns the document.
    ``mission``: the :class:`~ground_station.mission.Mission` flown, if known (phase names)."""
    logs = read_logs(logdir)
    doc = build_report(logs, mission)
    echo(format_report(doc))
    if figures_dir is not None:
        written = report_figures(logs, doc, figures_dir)
        doc["figures"] = [str(p) for p in written]
        echo(f"figures: {', '.join(doc['figures']) or 'none (no formation data in the logs)'}")
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(clean(doc), indent=1))
        echo(f"report: {json_path}")
    return doc
