"""Drivers of a ground-station process: a :class:`~ground_station.runtime.shard.Shard`, a
:class:`~ground_station.runtime.coordinator.Coordinator`, or both. They own time; the shard and the
coordinator own what happens in it.

Realtime (and speed-up): the tick runs every control period of wall time (scaled by the
speed-up): the shard's, then the coordinator's on every shard's report, whose state the shards
follow from the next period on; each node runs as soon as a new telemetry sample of its vehicle
arrives, so the setpoint follows the measurement by the processing time only.
Lockstep (:mod:`tiltswarm.lockstep`): the coordinator's states grant the steps. At each step a
shard takes every live vehicle's messages of the step (their end-of-step markers say when all
are in), ticks, runs every node (outputs first, then each law once the outputs of the same step
are in, its own shard's and the others'), sends each vehicle its setpoints and the marker that
grants the next step in one datagram, and reports; once every shard has reported, the
coordinator decides and grants the next step. A shard in another process gets the grants and
puts its reports over zenoh (:class:`~ground_station.runtime.shard.ShardLink`); one in the same
process is called directly, with the same result.
"""

from __future__ import annotations

import gc
import math
import selectors
import time
from collections.abc import Callable

from ground_station.runtime.coordinator import Coordinator
from ground_station.runtime.shard import Shard
from ground_station.runtime.shard_follow import ShardLink
from ground_station.runtime.station import NEIGHBOUR_WAIT_S, Stage
from tiltswarm.lockstep import VehicleClock
from tiltswarm.mavlink import batched

#: Lockstep: how long (wall) a shard in another process waits for the coordinator's first
#: grant, and for each later one.
FIRST_GRANT_WAIT_S = 180.0
GRANT_WAIT_S = 30.0
#: Lockstep: how long (wall) the coordinator waits for a shard's report of a step before it goes
#: on without it (a shard waits up to MARKER_WAIT_S for a vehicle and NEIGHBOUR_WAIT_S for
#: outputs within one step).
REPORT_WAIT_S = VehicleClock.MARKER_WAIT_S + NEIGHBOUR_WAIT_S + 4.0
#: Realtime: once the mission is done, the coordinator keeps saying so this long (wall) for
#: the shards of other processes that have not ended yet [s].
DONE_LINGER_S = 3.0
#: Lockstep start: a hello report of a shard in another process this often [s of wall time].
HELLO_S = 0.1


#: Realtime: with this many vehicles or more, a wake-up on telemetry waits COALESCE_S of wall
#: time (divided by the speed-up) for the rest of the burst before the laws run.
COALESCE_MIN_VEHICLES = 4
COALESCE_S = 0.0015

#: Realtime: a look at the sockets more than this many control periods (of wall time) after
#: the last one is a stall of the station: it was not listening (run_realtime).
STALL_PERIODS = 2

#: Pace: a vehicle's factor counts once it has been measured over this much wall time [s] and
#: while it was heard within :data:`PACE_HEARD_S` (a killed or frozen one does not hold the
#: station back); the pace is re-read every :data:`PACE_UPDATE_S` of wall time.
PACE_MEASURED_S = 1.0
PACE_HEARD_S = 0.5
PACE_UPDATE_S = 0.1


class StationClock:
    """Ground-station time for the realtime driver: wall time x ``speed``, but never faster
    than the slowest vehicle being heard. A speed-up the machine cannot hold then slows the
    whole mission alike (the pilot is told, :mod:`ground_station.view.progress`) instead of the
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

    def at(self, wall_s: float) -> float:
        """Ground-station time at wall time ``wall_s`` (before or after the last call), at the
        present pace: an arrival stamp read late counts at its own time."""
        return self.sim_s + (wall_s - self.wall_s) * self.rate

    def wall_at(self, sim_s: float) -> float:
        """The wall time at which ground-station time reaches ``sim_s`` at the present pace."""
        return self.wall_s + max(0.0, sim_s - self.sim_s) / self.rate


def _freeze_start_up() -> None:
    """What start-up made (modules, the design, zenoh, ~130 000 objects) is never scanned by
    the garbage collector again: a full collection over it took 100-185 ms on this machine,
    longer than the 0.1 s of wall time a 0.3 s heartbeat window lasts at speed-up 3 (every
    agent was declared lost at once). Only what the flight makes is scanned from here on."""
    gc.freeze()


def _tick(shard, coordinator, link, t: float) -> bool:
    """One period of whatever runs in this process; False once it is over."""
    going = True
    if shard is not None:
        if link is not None and (st := link.take()) is not None:
            shard.follow(st)
        going = shard.tick(t)
    if coordinator is None:
        link.put(shard.report())
        return going
    reports = coordinator.take_remote()
    if shard is not None:
        reports.append(shard.report())
    coordinator.absorb(reports, t)
    going = coordinator.tick(t)
    st = coordinator.state()
    coordinator.publish(st)
    if shard is not None:
        shard.follow(st)
    return going


def _linger(coordinator: Coordinator) -> None:
    """Say DONE until the shards of other processes are done (or DONE_LINGER_S passes)."""
    deadline = time.monotonic() + DONE_LINGER_S
    while time.monotonic() < deadline:
        coordinator.absorb(coordinator.take_remote(), coordinator.now_s)
        others = [s for s in coordinator._live_shards() if not s.silent]
        if all(s.stage == Stage.DONE.value for s in others):
            return
        coordinator.publish(coordinator.state())
        time.sleep(0.05)


def run_realtime(
    shard: Shard | None = None,
    coordinator: Coordinator | None = None,
    link: ShardLink | None = None,
    speed: float = 1.0,
    should_stop: Callable[[], bool] = lambda: False,
    on_tick: Callable | None = None,
) -> None:
    """Tick every control period of ground-station time (:class:`StationClock`: wall time
    x ``speed``, held back to the slowest vehicle of ``shard``) until the mission is over:
    ``shard`` and/or ``coordinator`` (a shard without one follows the coordinator of another
    process over ``link``); ``on_tick(coordinator or shard)`` after each tick (the pilot's
    display).

    Each tick first reads whatever its sockets hold, so it decides on what arrived before it
    (a tick late after a pause sees the vehicles' messages of the pause, at their kernel
    arrival stamps). A tick more than a period late is not caught up with ticks back to back:
    the ones missed are skipped. Each look at the sockets more than :data:`STALL_PERIODS`
    control periods after the last one is a stall - the station was not listening - and is
    said to the shard (or the coordinator, without one), whose supervisor leaves that silence
    out (:meth:`~ground_station.runtime.supervisor.Supervisor.deaf`).
    Kept in one piece: the order of reading, ticking and counting stalls is what makes the loop
    right, and reads best in one place."""
    station = coordinator if coordinator is not None else shard
    _freeze_start_up()
    dt = station.mission.control_period_s
    links = shard.links if shard is not None else {}
    # one registration per socket (epoll where there is one): a wake-up costs the sockets
    # that are ready, not every socket of the swarm
    sel = selectors.DefaultSelector()
    for a, lk in links.items():
        sel.register(lk.link.sock, selectors.EVENT_READ, a)
    clock = StationClock(speed, links, time.monotonic())
    listener = shard if shard is not None else coordinator
    if shard is not None:
        shard.poll_in_tick = False  # the loop below reads the links
        shard.station_time = clock.at
    stall_s = STALL_PERIODS * dt / speed
    looked = time.monotonic()  # the last look at the sockets

    def look(t: float) -> None:
        nonlocal looked
        if t - looked > stall_s:
            listener.note_deaf(clock.at(looked), clock.at(t), t - looked)
        looked = t

    def take(ready: list[int], k: int) -> None:
        """The messages of the vehicles ``ready``; in the formation, their laws."""
        shard.now_s = clock.advance(time.monotonic())
        for a in ready:
            links[a].poll()
        shard.observe(ready)  # stamped on arrival, not at the next tick
        if not shard.flying_formation:
            return
        # every vehicle heard in this wake-up at once: outputs first, then the laws (each
        # with its neighbours' newest outputs)
        fresh = [a for a in ready if shard.new_telemetry(a)]
        for a in fresh:
            shard.node_publish(a, k)
        shard.node_control_all(fresh)
        sent = time.monotonic()
        for a in fresh:  # the setpoint's age at the station: from its telemetry's kernel arrival
            shard.processing_s.append(sent - links[a].state.position_wall_s)

    k, aborted = 0, False
    while True:
        if should_stop() and not aborted:
            station.abort("interrupted: landing")
            aborted = True
        if shard is not None:  # what came in since the last look, before the tick decides
            ready = [key.data for key, _ in sel.select(0)]
            if ready:
                take(ready, k)
        now = time.monotonic()
        look(now)  # (a take that ran long, starved of the CPU, was no listening either)
        late, period = now - clock.wall_at(k * dt), dt / clock.rate
        for s in (shard, coordinator):
            if s is not None:
                s.note_lateness(late, period)
        going = _tick(shard, coordinator, link, clock.advance(now))
        if on_tick is not None:
            on_tick(station)
        if not going:
            sel.close()
            if coordinator is not None:
                _linger(coordinator)
            return
        k += 1
        behind = math.floor(clock.advance(time.monotonic()) / dt)
        if behind > k:  # the ticks missed are skipped: the next is the next one due
            k = behind + 1
        while (left := clock.wall_at(k * dt) - time.monotonic()) > 0:
            if shard is None:
                time.sleep(left)
                look(time.monotonic())
                continue
            ready = [key.data for key, _ in sel.select(left)]
            t_rx = time.monotonic()
            look(t_rx)
            if not ready:
                clock.advance(t_rx)
                continue
            if shard.flying_formation and len(links) >= COALESCE_MIN_VEHICLES:
                # the vehicles' telemetry of a period comes in a burst (their streams keep
                # one wall-clock grid, docs/sitl.md): sleep the burst out and take it whole -
                # one wake-up for the swarm instead of one per vehicle
                time.sleep(max(0.0, min(COALESCE_S / speed, left - (time.monotonic() - t_rx))))
                ready = [key.data for key, _ in sel.select(0)]
            take(ready, k)
            look(time.monotonic())


def _shard_step(shard: Shard, vclock: VehicleClock, by_sysid: dict, state) -> object:
    """One lockstep step of ``shard`` under the grant ``state``; returns its report."""
    shard.begin_step(state)  # the impaired links receive at the granted time
    for msg in vclock.collect(state.step):
        by_sysid[msg.get_srcSystem()].absorb(msg)
    for _step, sysid, why in vclock.events[shard._clock_events_seen :]:
        shard.clock_event(sysid, f"{why}: the clock goes on without it")
    shard._clock_events_seen = len(vclock.events)
    with batched(vclock.links.values()):  # each vehicle's messages of the step: one datagram
        shard.tick(state.time_s)
        if shard.flying_formation:
            for a in shard.nodes:
                shard.node_publish(a, state.step)
            shard.node_wait(state.step)
            # as in realtime: the law runs on a new measurement (a lost telemetry sample
            # leaves the vehicle on its last setpoint, not a step from a stale y)
            shard.node_control_all([a for a in shard.nodes if shard.new_telemetry(a)])
        vclock.end_step(state.step, last=state.last)
    return shard.report(state.step)


def _vehicle_clock(shard: Shard, running) -> tuple[VehicleClock, dict]:
    by_sysid = {lk.target: lk for lk in shard.links.values()}
    links = {s: lk.link for s, lk in by_sysid.items()}
    shard._clock_events_seen = 0
    return VehicleClock(links, shard.mission.control_period_s, shard.killed, running), by_sysid


def run_lockstep(
    shard: Shard | None = None,
    coordinator: Coordinator | None = None,
    link: ShardLink | None = None,
    on_tick: Callable | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    running: Callable[[int], bool] | None = None,
    shards: int | None = None,
) -> VehicleClock | None:
    """Fly the mission under lockstep until it is over (module doc): ``shard`` and/or
    ``coordinator`` of this process (a shard without one follows the coordinator of another
    process over ``link``). ``shards``: how many shards the coordinator waits for before step
    0 (None: until every agent is claimed). ``on_tick(coordinator or shard)`` after each step
    (the pilot's display: it must not act on the flight); ``should_stop()``: the pilot asked
    to stop (the mission lands first, as in realtime); ``running(sysid)``: whether that
    vehicle's process still runs, if the caller knows (one that exited is not waited for).
    Returns the shard's vehicle clock (its ``dead`` and ``events``), or None."""
    _freeze_start_up()
    vclock = by_sysid = None
    if shard is not None:
        vclock, by_sysid = _vehicle_clock(shard, running)
    if coordinator is None:
        _follow_lockstep(shard, link, vclock, by_sysid, on_tick, should_stop)
        return vclock
    m = coordinator.mission
    dt_ns = round(m.control_period_s * 1e9)
    remote = _await_shards(coordinator, shard, shards)
    step, aborted = 0, False
    state = coordinator.state(0, 0, last=coordinator.stage is Stage.DONE)
    while True:
        coordinator.publish(state)
        reports = []
        if shard is not None:
            reports.append(_shard_step(shard, vclock, by_sysid, state))
        wait = REPORT_WAIT_S if step else FIRST_GRANT_WAIT_S
        for name in coordinator.wait_reports(remote, step, wait):
            coordinator.shard_dead(name, f"no report of step {step} in {wait:g} s of wall time")
            remote.remove(name)
        reports += [r for r in coordinator.take_remote() if r.step == step]
        t = step * dt_ns * 1e-9
        coordinator.absorb(reports, t)
        if state.last:
            break
        if should_stop() and not aborted:
            coordinator.abort("interrupted: landing")
            aborted = True
        going = coordinator.tick(t)
        if on_tick is not None:
            on_tick(coordinator)
        step += 1
        state = coordinator.state(step, step * dt_ns, last=not going)
    return vclock


def _await_shards(coordinator: Coordinator, shard: Shard | None, count: int | None) -> list[str]:
    """Lockstep, before step 0: the hellos of the shards of other processes, until every agent
    is claimed (and ``count`` shards are in, if given), a claim conflicts, or
    FIRST_GRANT_WAIT_S passes. Returns their names."""
    m = coordinator.mission
    local = set(shard.local) if shard is not None else set()
    if count is None and local >= set(m.sysids):
        return []
    deadline = time.monotonic() + FIRST_GRANT_WAIT_S
    while time.monotonic() < deadline:
        coordinator.absorb(coordinator.take_remote(), 0.0)
        live = coordinator._live_shards()
        claimed = local | {a for s in live for a in s.agents}
        counted = count is None or len(live) >= count
        conflict = any(len(v) > 1 for v in coordinator._claims().values()) or any(
            a in local for s in live for a in s.agents
        )
        if conflict or (claimed >= set(m.sysids) and counted):
            break
        coordinator.wait_reports(["?"], 0, 0.05)
    if shard is not None:  # the local shard's hello
        coordinator.absorb([shard.report(-1)], 0.0)
    coordinator.tick(0.0)  # a conflict or a missing agent is refused here
    return sorted(
        s.name for s in coordinator._live_shards() if shard is None or s.name != shard.name
    )


def _follow_lockstep(shard, link, vclock, by_sysid, on_tick, should_stop) -> None:
    """A shard whose coordinator runs in another process: hello until the first grant, then
    one step per grant until the last (or until the grants stop)."""
    deadline = time.monotonic() + FIRST_GRANT_WAIT_S
    state = None
    while state is None:
        if time.monotonic() > deadline or should_stop():
            from ground_station.runtime.coordinator_intake import coordinators_seen

            swarms = {w for w, _ in coordinators_seen(shard.session)}
            seen = sorted(swarms - {shard.mission.swarm})
            shard.failure = f"no coordinator for swarm {shard.mission.swarm!r} in " + (
                f"{FIRST_GRANT_WAIT_S:g} s"
                + (f" (coordinators seen: swarm {', '.join(seen)})" if seen else "")
            )
            shard._event("error", shard.failure)
            return
        link.put(shard.report(-1))
        state = link.next_grant(-1, HELLO_S)
    while True:
        link.put(_shard_step(shard, vclock, by_sysid, state))
        if on_tick is not None:
            on_tick(shard)
        if state.last:
            return
        nxt = link.next_grant(state.step, GRANT_WAIT_S)
        if nxt is None:
            shard.failure = (
                f"no grant of step {state.step + 1} from the coordinator in {GRANT_WAIT_S:g} s: "
                "the lockstep clock stopped (the vehicles stop with it)"
            )
            shard._event("error", shard.failure)
            return
        state = nxt
