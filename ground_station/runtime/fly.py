"""One mission flown by this process's part of the ground station, the same way for
``tiltswarm up`` (which also starts the vehicles) and ``tiltswarm gs`` (vehicles started
elsewhere):

1. :func:`prepare`: the clock parsed and checked against the mission, the design, what the
   pilot hears before take-off (:func:`preflight`);
2. :func:`fly`: the roles this process runs - the mission's :class:`Coordinator`, a
   :class:`Shard` of agents, or a shard following a coordinator elsewhere over a
   :class:`ShardLink` - driven by the clock's driver (:mod:`ground_station.runtime.drivers`)
   until the mission is over or the pilot stops it, then closed;
3. :func:`conclude`: the summary, its table and the clock's warning, the summary JSON.

What differs between the two commands is passed in: ``up`` starts its shard processes and its
kill service once the coordinator exists (``started``) and stops its vehicles before the roles
close (``ending``).
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ground_station.design.gate import Design, design
from ground_station.mission import Mission, check_clock
from ground_station.runtime.coordinator import Coordinator
from ground_station.runtime.drivers import run_lockstep, run_realtime
from ground_station.runtime.shard import Shard
from ground_station.runtime.shard_follow import ShardLink
from ground_station.summary import station_clock, summarize, table, write_json
from ground_station.view.live import LiveServer
from sitl.process import parse_clock
from tiltswarm.clock_rate import clock_warning


def start_live(port: int | None, mission: Mission, tell=print) -> LiveServer | None:
    """The live view's server on ``port`` (None: none), and where to point a viewer."""
    if port is None:
        return None
    live = LiveServer(port, name=f"tiltswarm: {mission.name}")
    tell(f"foxglove: live view at {live.hint}")
    return live


def preflight(mission: Mission, d: Design, echo=print, clock: str | None = None) -> None:
    """What the pilot hears before take-off: the design, its warnings, the link impairment.
    With ``clock`` (``up``: the vehicles start here), whether the machine carries the swarm
    (``ground_station.runtime.capacity``: may raise the open-file limit, warn, or refuse with a
    :class:`~ground_station.runtime.capacity.CapacityError` before anything starts)."""
    echo(
        f"design: sigma {d.sigma:.3f} = sigma* {d.sigma_star:.3f} / {d.gain_margin:g} "
        f"(limiting channel {d.limiting_channel}), slowest linear mode 2 % in "
        f"{d.settle_estimate_s:.2f} s"
    )
    for w in d.warnings:
        echo(f"design warning: {w}")
    if mission.links.active:
        echo(f"simulated link impairment: {mission.links.describe()}")
    if clock is not None:
        from ground_station.runtime.capacity import check

        check(len(mission.agents), clock, echo)


def prepare(
    mission: Mission,
    clock: str,
    say=print,
    the_design: Design | None = None,
    *,
    vehicles_here: bool = False,
) -> tuple[str, float, Design]:
    """``(kind, speed, design)`` for flying ``mission`` on ``clock``, after the pilot has heard
    the preflight (with the machine's capacity when the vehicles start here)."""
    kind, speed = parse_clock(clock)
    check_clock(mission, kind)
    d = the_design or design(mission)
    preflight(mission, d, say, clock=clock if vehicles_here else None)
    return kind, speed, d


@dataclass
class Flight:
    """The roles this process ran, and the vehicle clock of its shard under lockstep."""

    coordinator: Coordinator | None = None
    shard: Shard | None = None
    link: ShardLink | None = None
    vclock: object | None = None

    @property
    def station(self) -> Coordinator | Shard:
        """What the summary is read from: the coordinator, else the shard."""
        return self.coordinator if self.coordinator is not None else self.shard


@contextlib.contextmanager
def stop_requests(stop: threading.Event, say=None, signals=(signal.SIGINT,)):
    """``stop`` is set on each of ``signals`` while inside; with ``say``, the first one is said
    and a second raises :class:`KeyboardInterrupt` (the pilot's Ctrl-C twice). The handlers
    before are restored after; outside the main thread nothing is installed."""

    def handler(signum, frame):
        if say is not None and stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        if say is not None:
            say("interrupted: landing every vehicle (Ctrl-C again to stop at once)")

    old = {}
    for s in signals:
        with contextlib.suppress(ValueError):  # not in the main thread: no handler
            old[s] = signal.signal(s, handler)
    try:
        yield stop
    finally:
        for s, h in old.items():
            with contextlib.suppress(ValueError):
                signal.signal(s, h)


def fly(
    mission: Mission,
    d: Design,
    session,
    kind: str,
    speed: float = 1.0,
    *,
    coordinator: dict | None = None,
    shard: dict | None = None,
    live: LiveServer | None = None,
    on_tick: Callable | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    started: Callable[[Flight], None] | None = None,
    ending: Callable[[Flight], None] | None = None,
    lockstep_options: dict | None = None,
) -> Flight:
    """Fly ``mission`` with this process's roles (module doc). ``coordinator``: the keyword
    arguments of this process's :class:`Coordinator` (None: the coordinator is elsewhere);
    ``shard``: those of its :class:`Shard` (None: no agents here); a shard without a local
    coordinator follows the mission's over a :class:`ShardLink`. ``kind``, ``speed``: the
    clock (:func:`prepare`). ``started(flight)`` once the roles exist; ``ending(flight)`` when
    the flight is over, before the roles close (also on an error). ``lockstep_options``: the
    lockstep driver's ``running`` and ``shards``."""
    lockstep = kind == "lockstep"
    flight = Flight()
    try:
        if coordinator is not None:
            flight.coordinator = Coordinator(
                mission, d, session, lockstep=lockstep, live=live, **coordinator
            )
        if shard is not None:
            flight.shard = Shard(mission, d, session, lockstep=lockstep, **shard)
            if flight.coordinator is None:
                flight.link = ShardLink(session, mission.swarm, flight.shard.name, lockstep)
        if started is not None:
            started(flight)
        if lockstep:
            flight.vclock = run_lockstep(
                flight.shard,
                flight.coordinator,
                flight.link,
                on_tick,
                should_stop,
                **(lockstep_options or {}),
            )
        else:
            run_realtime(flight.shard, flight.coordinator, flight.link, speed, should_stop, on_tick)
    finally:
        if ending is not None:
            ending(flight)
        for x in (flight.link, flight.shard, flight.coordinator):
            if x is not None:
                x.close()
    return flight


def conclude(station, clock: str, extra: dict | None = None, echo=print, summary_json=None) -> dict:
    """The mission's summary from ``station`` (``extra`` beside its ``clock``), its table and
    the clock's warning said (a coordinator's: a shard alone has no formation to tell), the
    JSON written when asked."""
    summary = summarize(station, {"clock": station_clock(station, clock), **(extra or {})})
    if isinstance(station, Coordinator):
        echo(table(summary))
        warn = clock_warning(summary["clock"])
        if warn:
            echo(f"warning: {warn}")
    if summary_json is not None:
        write_json(summary, Path(summary_json))
    return summary
