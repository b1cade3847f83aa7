"""Drivers of a :class:`~ground_station.station.GroundStation`: the realtime loop and the
lockstep participant. They own time; the station owns what happens in it.

Realtime (and speed-up): the station-wide tick runs every control period of wall time (scaled
by the speed-up); each node runs as soon as a new telemetry sample of its vehicle arrives, so
the setpoint follows the measurement by the processing time only.
Lockstep (:mod:`tiltswarm.lockstep`): at each step the station takes every live vehicle's
messages of the step (their end-of-step markers say when all are in), ticks, runs every node
(outputs first, then each law once its neighbours' outputs of the same step are in), and sends
each vehicle its setpoints and the marker that grants the next step, in one datagram.
"""

from __future__ import annotations

import selectors
import time
from collections.abc import Callable

from ground_station.station import GroundStation
from tiltswarm.lockstep import StepClock, VehicleClock
from tiltswarm.mavlink import batched

GCS_PARTICIPANT = "gcs/255"
#: Lockstep: how long (wall) the station waits for the master's first grant.
FIRST_GRANT_WAIT_S = 120.0


#: Realtime: with this many vehicles or more, a wake-up on telemetry waits COALESCE_S of wall
#: time (divided by the speed-up) for the rest of the burst before the laws run.
COALESCE_MIN_VEHICLES = 4
COALESCE_S = 0.0015

#: Pace: a vehicle's factor counts once it has been measured over this much wall time [s] and
#: while it was heard within :data:`PACE_HEARD_S` (a killed or frozen one does not hold the
#: station back); the pace is re-read every :data:`PACE_UPDATE_S` of wall time.
PACE_MEASURED_S = 1.0
PACE_HEARD_S = 0.5
PACE_UPDATE_S = 0.1


class StationClock:
    """Ground-station time for the realtime driver: wall time x ``speed``, but never faster
    than the slowest vehicle being heard. A speed-up the machine cannot hold then slows the
    whole mission alike (the pilot is told, :mod:`ground_station.progress`) instead of the
    station's loss windows and timeouts running ahead of the vehicles' time."""

    def __init__(self, speed: float, links, wall_s: float) -> None:
        self.speed = speed
        self.links = links
        self.sim_s, self.wall_s = 0.0, wall_s
        self.rate = speed
        self._next_pace = wall_s

    def pace(self, wall_s: float) -> float:
        """``speed``, or the slowest recent factor of the vehicles heard, if lower."""
        rates = []
        for lk in self.links.values():
            c = lk.state.clock
            if (
                c.last is not None
                and wall_s - c.last[1] < PACE_HEARD_S
                and c.recent_span_s >= PACE_MEASURED_S
                and (r := c.recent) is not None
            ):
                rates.append(r)
        return max(1e-3, min([self.speed, *rates]))

    def advance(self, wall_s: float) -> float:
        """Ground-station time at wall time ``wall_s`` (not before the last call)."""
        if wall_s > self.wall_s:
            self.sim_s += self.rate * (wall_s - self.wall_s)
            self.wall_s = wall_s
        if wall_s >= self._next_pace:
            self.rate = self.pace(wall_s)
            self._next_pace = wall_s + PACE_UPDATE_S
        return self.sim_s

    def wall_at(self, sim_s: float) -> float:
        """The wall time at which ground-station time reaches ``sim_s`` at the present pace."""
        return self.wall_s + max(0.0, sim_s - self.sim_s) / self.rate


def run_realtime(
    station: GroundStation,
    speed: float = 1.0,
    should_stop: Callable[[], bool] = lambda: False,
    on_tick: Callable[[GroundStation], None] | None = None,
) -> None:
    """Tick ``station`` every control period of its time (:class:`StationClock`: wall time
    x ``speed``, held back to the slowest vehicle) until the mission is over;
    ``on_tick(station)`` after each tick (the pilot's display)."""
    dt = station.mission.control_period_s
    links = station.links
    # one registration per socket (epoll where there is one): a wake-up costs the sockets
    # that are ready, not every socket of the swarm
    sel = selectors.DefaultSelector()
    for a, lk in links.items():
        sel.register(lk.link.sock, selectors.EVENT_READ, a)
    clock = StationClock(speed, links, time.monotonic())
    station.poll_in_tick = False  # the loop below reads the links
    k, aborted = 0, False
    while True:
        if should_stop() and not aborted:
            station.abort("interrupted: landing")
            aborted = True
        now = time.monotonic()
        station.note_lateness(now - clock.wall_at(k * dt), dt / clock.rate)
        going = station.tick(clock.advance(now))
        if on_tick is not None:
            on_tick(station)
        if not going:
            sel.close()
            return
        k += 1
        while (left := clock.wall_at(k * dt) - time.monotonic()) > 0:
            ready = [key.data for key, _ in sel.select(left)]
            if not ready:
                clock.advance(time.monotonic())
                continue
            t_rx = time.monotonic()
            if station.flying_formation and len(links) >= COALESCE_MIN_VEHICLES:
                # the vehicles' telemetry of a period comes in a burst (their streams keep
                # one wall-clock grid, docs/sitl.md): sleep the burst out and take it whole -
                # one wake-up for the swarm instead of one per vehicle
                time.sleep(max(0.0, min(COALESCE_S / speed, left - (time.monotonic() - t_rx))))
                ready = [key.data for key, _ in sel.select(0)]
            station.now_s = clock.advance(time.monotonic())
            for a in ready:
                links[a].poll()
            if station.supervisor is not None:
                station.observe(ready)  # stamped on arrival, not at the next tick
            if not station.flying_formation:
                continue
            # every vehicle heard in this wake-up at once: outputs first, then the laws (each
            # with its neighbours' newest outputs)
            fresh = [a for a in ready if station.new_telemetry(a)]
            for a in fresh:
                station.node_publish(a, k)
            for a in fresh:
                station.node_control(a)
                station.processing_s.append(time.monotonic() - t_rx)


def run_lockstep(
    station: GroundStation,
    part=None,
    dead: set[int] | None = None,
    on_tick: Callable[[GroundStation], None] | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    running: Callable[[int], bool] | None = None,
) -> VehicleClock:
    """Fly the mission under lockstep until it is over (or ``part``'s master stops).

    ``part``: where the steps come from - a :class:`~tiltswarm.lockstep.ClockParticipant` of
    a clock master (several ground-station processes), or None: this process grants itself
    every step (:class:`~tiltswarm.lockstep.StepClock`). The station paces its own vehicles
    over their MAVLink links (:class:`~tiltswarm.lockstep.VehicleClock`). ``dead``: the
    vehicles given up on (a caller that kills one adds it, so no step waits for it);
    ``on_tick(station)`` after each step's work (the pilot's display: it must not act on the
    flight); ``should_stop()``: the pilot asked to stop (the station lands first, as in
    realtime); ``running(sysid)``: whether that vehicle's process still runs, if the caller
    knows (one that exited is not waited for). Returns the vehicle clock (its ``dead`` and
    ``events``)."""
    m = station.mission
    if part is None:
        part = StepClock(m.control_period_s)
    by_sysid = {lk.target: lk for lk in station.links.values()}
    links = {s: lk.link for s, lk in by_sysid.items()}
    vclock = VehicleClock(links, m.control_period_s, dead, running)
    part.hello()
    grant = part.first_grant(FIRST_GRANT_WAIT_S, lambda: None)
    seen_deaths, aborted = 0, False
    while grant is not None:
        if should_stop() and not aborted:
            station.abort("interrupted: landing")
            aborted = True
        station.now_s = grant.time_s  # the impaired links receive at the granted time
        for msg in vclock.collect(grant.step):
            by_sysid[msg.get_srcSystem()].absorb(msg)
        for _step, sysid, why in vclock.events[seen_deaths:]:
            station.clock_event(sysid, f"{why}: the clock goes on without it")
        seen_deaths = len(vclock.events)
        with batched(links.values()):  # each vehicle's messages of the step: one datagram
            going = station.tick(grant.time_s)
            if station.flying_formation:
                for a in station.nodes:
                    station.node_publish(a, grant.step)
                station.node_wait(grant.step)
                for a in station.nodes:
                    # as in realtime: the law runs on a new measurement (a lost telemetry
                    # sample leaves the vehicle on its last setpoint, not a step from a stale y)
                    if station.new_telemetry(a):
                        station.node_control(a)
            vclock.end_step(grant.step, last=not going)
        part.ack(grant, last=not going)
        if on_tick is not None:
            on_tick(station)
        if not going:
            return vclock
        grant = part.next_grant(60.0)
    return vclock
