"""Lockstep clock across processes.

Two levels, both deterministic (the result does not depend on machine load):

**Vehicles follow their ground station over MAVLink.** A ground-station process (its
:class:`VehicleClock`) paces the vehicles it flies on the links it flies them on; a lockstep
vehicle has no other clock (no zenoh session). One step ``k`` of ``step_s`` simulation seconds:

1. each vehicle, holding its ground station's end-of-step marker of step ``k - 1``, takes every
   MAVLink message that arrived before that marker - in (sender, arrival) order - integrates to
   the time the marker grants (``t_k``), streams its telemetry stamped ``t_k``, and sends its own
   marker ``k``; all of it in one datagram;
2. the ground station, holding the vehicles' markers ``k``, takes their messages, computes,
   sends its setpoints and commands and then its marker ``k`` granting ``t_{k+1}`` (again one
   datagram per vehicle).

Markers are MAVLink ``NAMED_VALUE_INT`` messages named ``lockstep`` with ``value = k``; a
vehicle's ``time_boot_ms`` is its ``t_k``, a ground station's is the time it grants next,
``t_{k+1}`` (:data:`END_OF_RUN_MS`: none, the run ends after step ``k``). UDP on loopback keeps
one sender's datagrams in order, and each side waits for the other's marker, so every message
of a step is in before the step is computed. Per step and vehicle: two datagrams, two wake-ups.

Before the first step a ground station greets its vehicles (:func:`greet`): a marker of step
-1 granting ``t_0 = 0``, repeated at wall-time pace until every vehicle's marker 0 is in (a
udpin vehicle learns its peers only from their datagrams). Like every marker it is the clock's
plumbing: no link counter counts it and no vehicle acts on it, so the number of greetings the
wall clock let through never reaches a log. A vehicle whose marker does not come within a
wall-clock deadline is dead: the ground station goes on without it (and logs it), exactly as its
heartbeats stop in flight. A vehicle that hears nothing from its ground station for
``GRANT_TIMEOUT_S`` stops (simulation time cannot go on).

**Ground-station processes follow the mission's coordinator**
(:mod:`ground_station.runtime.coordinator`, :mod:`ground_station.runtime.drivers`): its mission
states on ``S/gs/mission`` grant the steps, the shards' reports acknowledge them; a shard of the
coordinator's own process is called directly.
"""

from __future__ import annotations

import select
import selectors
import time
from collections.abc import Callable, Iterable, Sequence

from tiltswarm.mavlink import CLOCK_MARKER_NAME, is_clock_marker, mav

MARKER_NAME = CLOCK_MARKER_NAME.encode()


def _reliable_publisher(session, key: str, destination=None, lockstep: bool = True):
    """Clock traffic must never be dropped: zenoh's default congestion control drops samples
    when a queue is full (it did, under CPU load); under lockstep block instead, and send at
    once. In real time (``lockstep`` False) a sample that a congested link cannot take is
    dropped: every stream put this way (states, reports, outputs) is superseded one control
    period later, and a put that blocks behind a link going dead stalls the whole tick (a
    host cut off from the others held the coordinator's tick up to 0.25 s, so the cut host's
    agents were declared lost 0.55 s after they were last heard instead of 0.3 s).
    ``destination``: a ``zenoh.Locality`` (``REMOTE``: only other sessions hear it)."""
    import zenoh

    cc = zenoh.CongestionControl
    return session.declare_publisher(
        key,
        congestion_control=cc.BLOCK if lockstep else cc.DROP,
        reliability=zenoh.Reliability.RELIABLE,
        express=True,
        **({} if destination is None else {"allowed_destination": destination}),
    )


def marker(step: int, time_ms: int):
    """The end-of-step marker message."""
    return mav.MAVLink_named_value_int_message(time_ms & 0xFFFFFFFF, MARKER_NAME, step)


is_marker = is_clock_marker

#: The step of a start-up greeting (a marker of no step).
GREETING_STEP = -1
#: A ground station's marker granting this time: no further step, the run ends.
END_OF_RUN_MS = 0xFFFFFFFF


def greet(links: Iterable) -> None:
    """Send the start-up greeting on every link (:class:`tiltswarm.mavlink.MavLink`): a marker
    of step -1, which tells a udpin vehicle where we are and counts as having heard from us
    (:meth:`MarkerTracker.complete` of step -1) without being a message of the link."""
    for link in links:
        link.send(marker(GREETING_STEP, 0))


class MarkerTracker:
    """Collects MAVLink messages per sender until each expected sender's marker arrives."""

    def __init__(self) -> None:
        self.latest: dict[int, int] = {}  # sysid -> last marker step
        self.granted_ms: dict[int, int] = {}  # sysid -> time_boot_ms of that marker
        self.pending: dict[int, list] = {}
        #: while collect() runs: the senders whose marker moved on since it last looked (None
        #: otherwise: a caller that only adds and takes keeps nothing of it)
        self._marked: list[int] | None = None

    def add(self, msg) -> None:
        src = msg.get_srcSystem()
        if is_marker(msg):
            step = int(msg.value)
            if step >= self.latest.get(src, -2):
                self.latest[src] = step
                self.granted_ms[src] = int(msg.time_boot_ms)
                if self._marked is not None:
                    self._marked.append(src)
        else:
            self.latest.setdefault(src, -1)  # heard from
            self.pending.setdefault(src, []).append(msg)

    def complete(self, senders, step: int) -> bool:
        """Every sender's marker ``step`` is in; ``step = -1``: every sender's greeting (or a
        later marker) is in (before step 0, when a udpin link learns its peers). Any other
        message does not count: another ground station of the same system id (QGroundControl
        and MAVProxy are 255, as ours is) talking first would otherwise start a step that no
        marker granted."""
        return all(s in self.granted_ms and self.latest[s] >= step for s in senders)

    def collect(
        self,
        links: Sequence,
        senders: Callable[[], Iterable[int]],
        step: int,
        timeout_s: float,
        on_message: Callable | None = None,
        should_stop: Callable[[], bool] | None = None,
        meanwhile: Callable[[], None] | None = None,
        selector: selectors.BaseSelector | None = None,
        until_marker: bool = False,
    ) -> list[int]:
        """Read ``links`` (:class:`tiltswarm.mavlink.MavLink`) until every sender's marker
        ``step`` is in, or ``timeout_s`` of wall time passes, or ``should_stop()`` holds;
        returns the senders still missing. ``senders()`` is asked again whenever every sender
        it last named is in and on each wait that ends with nothing read (one may be given up
        on meanwhile); between, a pass looks only at the senders whose marker came in it (a
        pass per datagram, the swarm's datagrams one by one: no pass over the whole swarm).
        ``on_message(link, msg)`` sees every message as it arrives; ``meanwhile()`` is called
        first and then every 0.1 s of waiting (a greeting). ``selector``: ``links``
        registered in it, each with itself as its data (one registration for the whole run:
        epoll where there is one), instead of a ``select`` over every socket at each wait.
        ``until_marker``: a link's read stops at its sender's marker (a peer that waits for our
        marker before it sends again: :meth:`tiltswarm.mavlink.MavLink.recv`); what came
        after it is read on the next pass."""
        deadline = time.monotonic() + timeout_s
        by_fd = {lk.sock.fileno(): lk for lk in links} if selector is None else None
        ready = list(links)
        next_meanwhile = -1.0
        waiting: set[int] | None = None  # the senders named whose marker is not in yet
        marked = self._marked = []
        try:
            while True:
                for lk in ready:
                    for msg in lk.recv(until_marker=until_marker):
                        if on_message is not None:
                            on_message(lk, msg)
                        self.add(msg)
                if waiting and ready:
                    for s in marked:
                        if s in waiting and self.latest[s] >= step:
                            waiting.discard(s)
                marked.clear()
                if not waiting or not ready:
                    expected = list(senders())
                    if self.complete(expected, step):
                        return []
                    waiting = {s for s in expected if not self.complete((s,), step)}
                now = time.monotonic()
                left = deadline - now
                if left <= 0 or (should_stop is not None and should_stop()):
                    return [s for s in senders() if self.latest.get(s, -2) < step]
                if meanwhile is not None and now >= next_meanwhile:
                    meanwhile()
                    next_meanwhile = now + 0.1
                wait = min(left, 0.05 if should_stop or meanwhile else left)
                if selector is not None:
                    ready = [key.data for key, _ in selector.select(wait)]
                else:
                    fds, _, _ = select.select(list(by_fd), [], [], wait)
                    ready = [by_fd[fd] for fd in fds]
        finally:
            self._marked = None

    def ended(self, senders: Iterable[int]) -> bool:
        """A sender's latest marker grants no further step (:data:`END_OF_RUN_MS`)."""
        return any(self.granted_ms.get(s) == END_OF_RUN_MS for s in senders)

    def granted_s(self, senders: Iterable[int]) -> float:
        """The time the senders' latest markers grant (the earliest, if they differ) [s]."""
        return min(self.granted_ms[s] for s in senders) * 1e-3

    def take(self) -> list:
        """Every pending message in (sender, arrival) order."""
        out = []
        for src in sorted(self.pending):
            out.extend(self.pending[src])
        self.pending.clear()
        return out


def step_time_ms(step: int, step_s: float) -> int:
    """``t_step`` in whole milliseconds (the time a marker carries)."""
    return round(step * step_s * 1000)


class VehicleClock:
    """A ground station's side of its vehicles' clock (module doc): collects the vehicles'
    messages of a step, declares dead a vehicle whose marker does not come, and ends each
    step with its own marker on every link.

    ``links``: sysid -> :class:`tiltswarm.mavlink.MavLink`; ``step_s``: the step;
    ``dead``: sysids given up on (a caller that kills a vehicle adds it at once);
    ``running(sysid)``: whether its process still runs, where the caller knows."""

    #: wall time a vehicle's marker 0 may take (its process starts meanwhile), and more per
    #: vehicle: the processes of a large swarm start one after another
    START_WAIT_S = 60.0
    START_WAIT_PER_VEHICLE_S = 2.0
    #: wall time any later marker may take before the vehicle is declared dead
    MARKER_WAIT_S = 3.0

    def __init__(
        self,
        links: dict,
        step_s: float,
        dead: set[int] | None = None,
        running: Callable[[int], bool] | None = None,
    ) -> None:
        self.links = links
        self.step_s = step_s
        self.dead: set[int] = dead if dead is not None else set()
        #: ``running(sysid)``: the vehicle's process still runs (None: not known here)
        self.running = running
        self.tracker = MarkerTracker()
        self.events: list[tuple[int, int, str]] = []  # (step, sysid, why) of each death
        self._selector = selectors.DefaultSelector()
        for lk in links.values():
            self._selector.register(lk.sock, selectors.EVENT_READ, lk)

    def expected(self) -> list[int]:
        return [s for s in self.links if s not in self.dead]

    def _expected_at_start(self) -> list[int]:
        """Before step 0: a vehicle whose process has exited is not waited for (later steps
        leave that to the marker deadline, which does not depend on when the exit is seen)."""
        if self.running is not None:
            for s in self.links:
                if s not in self.dead and not self.running(s):
                    self.dead.add(s)
                    self.events.append((0, s, f"vehicle {s}: its process exited at start"))
        return self.expected()

    def collect(self, step: int) -> list:
        """Wait for every live vehicle's marker ``step`` (greeting them before step 0); returns
        their messages of the step in (sender, arrival) order."""
        links = list(self.links.values())
        start = self.START_WAIT_S + self.START_WAIT_PER_VEHICLE_S * len(self.links)
        wait = start if step == 0 else self.MARKER_WAIT_S
        missing = self.tracker.collect(
            links,
            self._expected_at_start if step == 0 else self.expected,
            step,
            wait,
            meanwhile=(lambda: greet(links)) if step == 0 else None,
            selector=self._selector,
            until_marker=True,  # a vehicle sends nothing after its marker until ours
        )
        for s in missing:
            self.dead.add(s)
            what = "never started" if step == 0 else f"no end-of-step marker {step}"
            self.events.append((step, s, f"vehicle {s}: {what} in {wait:g} s of wall time"))
        return [m for m in self.tracker.take() if m.get_srcSystem() in self.links]

    def end_step(self, step: int, last: bool = False) -> None:
        """Our marker ``step`` on every link: it grants the next step (or ends the run); sent
        by its fields (:func:`marker`'s message, without making one per link)."""
        ms = END_OF_RUN_MS if last else step_time_ms(step + 1, self.step_s)
        fields = (ms & 0xFFFFFFFF, step, MARKER_NAME)
        for lk in self.links.values():
            lk.send_marker_fields(fields)
