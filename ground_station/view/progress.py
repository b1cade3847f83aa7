"""What the pilot sees while the swarm flies (``tiltswarm up`` and ``tiltswarm gs``).

Consumes: the ground station after each of its ticks (:meth:`Progress.update`, called by the
driver in the station's own thread): its events (stages, faults, losses, re-admissions,
topology decisions, errors), the formation error of every agent's last sample, the
supervisor's health, the achieved clock factor (:mod:`tiltswarm.clock_rate`).
Publishes: text on a stream, in one of three forms:

- ``live`` (a terminal): a status panel redrawn in place with rich - mission time, stage,
  phase, worst and RMS formation error, agents healthy / lost, the clock factor, and a row per
  agent (the worst ones when the swarm is large) - with each event printed above it as it
  happens;
- ``plain`` (a pipe, CI): one time-stamped line per event and a status line at most every
  :data:`PLAIN_STATUS_S` of wall time;
- ``quiet``: nothing but what the caller prints itself (the final summary).

The pace of the display is wall time (a person reads it); nothing here reaches a log.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TextIO

from ground_station.summary import HELD_PHASE, SETTLE_TOLERANCE_M, TOGETHER_S, agents_text
from tiltswarm.clock_rate import SHORTFALL, requested_factor

#: Live panel redraws per second of wall time.
LIVE_REDRAW_HZ = 4.0
#: Status line periods [s wall]: in a terminal, about once a second; in a pipe, every few.
LIVE_STATUS_S = 1.0
PLAIN_STATUS_S = 5.0
#: A phase is called settled live once every flying agent has stayed this long within the
#: tolerance (the final table gives the exact figure: within it to the end of the phase).
SETTLED_HOLD_S = 1.0
#: Node events about single neighbours (many on a lossy link): in the log, not on the screen.
QUIET_KINDS = frozenset({"stale", "fresh"})
#: At most this many agent rows in the live panel (the worst first beyond it).
LIVE_ROWS = 12
MODES = ("auto", "live", "plain", "quiet")


@dataclass
class Status:
    """One look at the flight (what the status line and the live panel show)."""

    stage: str
    t_gs_s: float
    t_mission_s: float | None
    phase: str | None
    worst_m: float | None
    rms_m: float | None
    healthy: list[int]
    lost: list[int]
    clock_station: float | None
    clock_vehicle_min: float | None
    agent_err_m: dict[int, float] = field(default_factory=dict)


def _fmt_time(st: Status) -> str:
    if st.t_mission_s is None:
        return f"gs {st.t_gs_s:7.2f} s"
    return f"t {st.t_mission_s:7.2f} s"


def _cm(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} cm"


def _clock_text(st: Status) -> str:
    parts = []
    if st.clock_station is not None:
        parts.append(f"gs {st.clock_station:.2f}x")
    if st.clock_vehicle_min is not None:
        parts.append(f"vehicles >= {st.clock_vehicle_min:.2f}x")
    return ", ".join(parts) if parts else "-"


def _status_parts(st: Status) -> tuple[str, str, str, str]:
    """Where the flight is, its formation error, its agents, its clock (status texts)."""
    lost = f", lost {','.join(map(str, st.lost))}" if st.lost else ""
    return (
        f"[{_fmt_time(st)}] {st.stage}" + (f" | phase {st.phase}" if st.phase else ""),
        f"worst {_cm(st.worst_m)} rms {_cm(st.rms_m)}",
        f"agents {len(st.healthy)} healthy{lost}",
        f"clock {_clock_text(st)}",
    )


def status_line(st: Status) -> str:
    """The one-line status (plain form)."""
    where, err, agents, clock = _status_parts(st)
    return f"{where} | err {err} | {agents} | {clock}"


class Progress:
    """The pilot's display of one ground station (module doc). ``mode``: auto (live in a
    terminal, plain otherwise), live, plain or quiet. ``clock``: the ``--clock`` flown (for the
    shortfall warning)."""

    def __init__(
        self,
        mode: str = "auto",
        stream: TextIO | None = None,
        clock: str = "realtime",
        wall: Callable[[], float] = time.monotonic,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"progress mode {mode!r}: one of {', '.join(MODES)}")
        self.stream = stream if stream is not None else sys.stdout
        self.wall = wall
        self._console = None
        if mode in ("auto", "live"):
            from rich.console import Console

            console = Console(file=self.stream)
            if mode == "live" or (console.is_terminal and not console.is_dumb_terminal):
                self._console = console
                mode = "live"
            else:
                mode = "plain"
        self.mode = mode
        self.want = requested_factor(clock)
        self._live = None
        self._events_seen = 0
        self._samples_seen = 0
        self._err: dict[int, tuple[float, float, bool]] = {}  # agent -> (t, err, flying)
        self._phase: str | None = None
        self._phase_t0 = 0.0
        #: the agents of the loss (or rejoin) phase in force, its kind and last addition
        self._group: set[int] = set()
        self._group_kind = ""
        self._group_t = -math.inf
        self._group_phase: str | None = None
        self._ok_since: float | None = None
        self._settled_said = False
        self._steps: list[tuple[float, str]] | None = None
        self._next_status = -math.inf
        self._next_draw = -math.inf
        self._slow_said = False
        self.lines: list[str] = []  # every line written (plain and live event lines)

    # ------------------------------------------------------------------ output
    def say(self, text: str) -> None:
        """One line for the pilot (events, and the caller's own messages)."""
        if self.mode == "quiet":
            return
        self.lines.append(text)
        if self._live is not None:
            self._live.console.print(text, markup=False, highlight=False, soft_wrap=True)
        else:
            print(text, file=self.stream, flush=True)

    def announce(self, text: str) -> None:
        """A line the pilot asked for (where to connect a viewer): said in every mode, quiet
        too."""
        if self.mode == "quiet":
            print(text, file=self.stream, flush=True)
        else:
            self.say(text)

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ input
    def update(self, station) -> None:
        """After a tick of ``station`` (in its thread): print new events, follow the phase,
        and draw the status when it is due."""
        if self.mode == "quiet":
            return
        if self._steps is None:
            m = station.mission
            self._steps = m.formation_steps
            if station.stage.value == "connect" and station.failure is None:
                self.say(
                    f"[gs {station.now_s:7.2f} s] stage: {station.stage.value}: "
                    f"waiting for {len(station.links)} vehicle(s)"
                )
        st = self._look(station)
        new = station.events[self._events_seen :]
        self._events_seen = len(station.events)
        for ev in _together(new):
            self._on_event(st, ev)
        self._follow_phase(st)
        self._check_clock(st, station)
        now = self.wall()
        if now >= self._next_status:
            self._next_status = now + (LIVE_STATUS_S if self.mode == "live" else PLAIN_STATUS_S)
            if self.mode == "plain" and st.t_mission_s is not None:
                self.say(status_line(st))
        if self.mode == "live" and now >= self._next_draw:
            self._next_draw = now + 1.0 / LIVE_REDRAW_HZ
            self._draw(st)

    def _look(self, station) -> Status:
        for s in station.samples[self._samples_seen :]:
            self._err[s.agent] = (s.t_s, s.err_m, s.flying)
        self._samples_seen = len(station.samples)
        sup = station.supervisor
        sysids = list(station.mission.sysids)
        healthy = sup.healthy if sup is not None else sysids
        lost = [a for a in sysids if a not in healthy]
        tm = station.t_mission_s if station.t0_s is not None else None
        latest = max((t for t, _, _ in self._err.values()), default=None)
        # the agents flying the formation in the last period (a lost agent's error stops)
        errs = {
            a: e
            for a, (t, e, fl) in self._err.items()
            if fl and latest is not None and t >= latest - 0.1 and a in healthy
        }
        worst = max(errs.values()) if errs else None
        rms = math.sqrt(sum(e * e for e in errs.values()) / len(errs)) if errs else None
        factors = station.vehicle_recent_factors()
        return Status(
            stage=station.stage.value,
            t_gs_s=station.now_s,
            t_mission_s=tm,
            phase=self._phase,
            worst_m=worst,
            rms_m=rms,
            healthy=list(healthy),
            lost=lost,
            clock_station=station.clock.recent,
            clock_vehicle_min=min(factors) if factors else None,
            agent_err_m=errs,
        )

    def _on_event(self, st: Status, ev: dict) -> None:
        kind = ev["kind"]
        if kind in QUIET_KINDS:
            return
        tm = ev.get("t_mission_s")
        when = f"t {tm:7.2f} s" if tm is not None else f"gs {ev['t_s']:7.2f} s"
        label = {"lost": "LOST", "error": "ERROR", "diverged": "DIVERGED"}.get(kind, kind)
        agents = ev.get("agents") or ([ev["agent"]] if ev.get("agent") is not None else [])
        if kind in ("lost", "rejoined") and agents:
            label += f" agent{'s' if len(agents) > 1 else ''} {agents_text(agents)}"
        self.say(f"[{when}] {label}: {ev['text']}")
        if kind in ("lost", "rejoined") and tm is not None and agents:
            # agents lost (or back) in the same or adjacent ticks: one phase
            joins = (
                self._group_kind == kind
                and self._phase == self._group_phase
                and 0 <= tm - self._group_t <= TOGETHER_S + 1e-9
            )
            self._group = (self._group | set(agents)) if joins else set(agents)
            t0 = self._phase_t0 if joins else tm
            self._group_kind, self._group_t = kind, tm
            text = agents_text(self._group)
            self._group_phase = f"without {text}" if kind == "lost" else f"{text} rejoined"
            self._start_phase(self._group_phase, t0)
        if kind == "diverged" and tm is not None:
            self._start_phase(HELD_PHASE, tm)

    def _start_phase(self, name: str, t0: float) -> None:
        if name == self._phase and t0 == self._phase_t0:
            return
        self._phase, self._phase_t0 = name, t0
        self._ok_since, self._settled_said = None, False
        self.say(f"[t {t0:7.2f} s] phase {name}: starts")

    def _follow_phase(self, st: Status) -> None:
        tm = st.t_mission_s
        if tm is None or st.stage != "formation":
            return
        due = [(t, n) for t, n in self._steps if t <= tm + 1e-9]
        if due and (self._phase is None or due[-1][0] > self._phase_t0 + 1e-9):
            self._start_phase(due[-1][1], due[-1][0])
        st.phase = self._phase
        if st.worst_m is None or self._settled_said:
            return
        if st.worst_m <= SETTLE_TOLERANCE_M:
            if self._ok_since is None:
                self._ok_since = tm
            elif tm - self._ok_since >= SETTLED_HOLD_S:
                self._settled_said = True
                self.say(
                    f"[t {tm:7.2f} s] phase {self._phase}: every agent within "
                    f"{100 * SETTLE_TOLERANCE_M:g} cm of its slot since "
                    f"{self._ok_since - self._phase_t0:.2f} s into the phase"
                )
        else:
            self._ok_since = None

    def _check_clock(self, st: Status, station) -> None:
        if self.want is None or st.stage in ("connect", "configure"):
            return
        got = [f for f in (st.clock_station, st.clock_vehicle_min) if f is not None]
        if not got:
            return
        lo = min(got)
        short = lo < (1 - SHORTFALL) * self.want
        if short and not self._slow_said:
            self._slow_said = True
            self.say(
                f"[{_fmt_time(st)}] clock: warning: achieved {lo:.2f}x of the {self.want:g}x "
                "asked (this machine cannot hold it)"
            )
        elif not short and self._slow_said and lo >= self.want * (1 - SHORTFALL / 2):
            self._slow_said = False
            self.say(f"[{_fmt_time(st)}] clock: back to {lo:.2f}x")

    # ------------------------------------------------------------------ live panel
    def _draw(self, st: Status) -> None:
        from rich.live import Live

        panel = self._panel(st)
        if self._live is None:
            self._live = Live(panel, console=self._console, auto_refresh=False, transient=True)
            self._live.start()
        self._live.update(panel, refresh=True)

    def _panel(self, st: Status):
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        where, err, agents, clock = _status_parts(st)
        head = Text(f"{where} | {clock}\nformation error {err} | {agents}")
        rows = sorted(st.agent_err_m.items(), key=lambda kv: -kv[1])
        if len(rows) <= LIVE_ROWS:
            rows = sorted(rows)
        tab = Table(box=None, pad_edge=False, show_edge=False)
        tab.add_column("agent", justify="right")
        tab.add_column("err cm", justify="right")
        tab.add_column("", justify="left")
        for a, e in rows[:LIVE_ROWS]:
            flag = "ok" if e <= SETTLE_TOLERANCE_M else ""
            tab.add_row(str(a), f"{100 * e:.1f}", flag)
        for a in st.lost:
            tab.add_row(str(a), "-", "LOST")
        return Group(head, tab) if rows or st.lost else head


def _together(events: list[dict]) -> list[dict]:
    """The events of one update, with the losses (and the rejoins) of one tick that share a
    reason made one line: ``agents`` lists them."""
    out: list[dict] = []
    for ev in events:
        prev = out[-1] if out else None
        if (
            prev is not None
            and ev["kind"] in ("lost", "rejoined")
            and prev["kind"] == ev["kind"]
            and prev.get("agent") is not None
            and ev.get("agent") is not None
            and prev["text"] == ev["text"]
            and prev.get("t_mission_s") == ev.get("t_mission_s")
        ):
            prev["agents"] = [*prev.get("agents", [prev["agent"]]), ev["agent"]]
            continue
        out.append(dict(ev))
    return out
