"""The vehicle's side of the lockstep clock (``tiltswarm sitl --clock lockstep``).

Consumes: MAVLink messages and the end-of-step markers of its clock's ground station
(:data:`CLOCK_SOURCES`; before step 0 its greetings, markers of step -1 that grant ``t = 0``
and teach a udpin link its peer). Publishes: telemetry and its own marker on every link after
each step, in one datagram. See :mod:`tiltswarm.lockstep` for the protocol: the vehicle has no
clock of its own and no zenoh session; its ground station's markers pace it.

Nothing the wall clock decides reaches the flight log: the links are read only at step
boundaries, the greetings are counted nowhere, messages are applied in (sender, arrival)
order at the step's start, every record is stamped with simulation time, the log is flushed by
simulation time, and the loop ends after the step its ground station called the last (or on a
SIGTERM while waiting) without reading what arrived after it.
"""

from __future__ import annotations

import sys

from tiltswarm.lockstep import MarkerTracker, marker
from tiltswarm.mavlink import batched

#: The MAVLink system ids whose markers pace a lockstep vehicle: the ground station's.
CLOCK_SOURCES = (255,)
#: How long (wall) a vehicle waits for its ground station's next marker before it stops.
GRANT_TIMEOUT_S = 30.0
#: ... for the greeting and the first marker: the station grants step 1 only once every
#: vehicle of the swarm has started and answered step 0 (a hundred processes starting on a
#: busy two-core machine took over 30 s).
FIRST_GRANT_TIMEOUT_S = 600.0


def run_lockstep(vehicle, sources=CLOCK_SOURCES) -> None:
    cfg = vehicle.cfg
    tracker = MarkerTracker()
    vehicle.poll_in_ticks = False
    ph = vehicle.physics
    step = 0
    sources = tuple(sources)

    #: the link each message of the step came on (by the message's id: alive until handled),
    #: which its replies go back on: two ground stations may share a system id (QGroundControl
    #: and MAVProxy are 255 as ours is) on different links (``--gcs``), and the sender's last
    #: link would answer one's command to the other
    came_on: dict[int, object] = {}

    def learn_link(link, msg) -> None:
        vehicle._reply_link[msg.get_srcSystem()] = link
        came_on[id(msg)] = link

    while vehicle.running and ph.time_s < cfg.duration_s:
        wait_s = FIRST_GRANT_TIMEOUT_S if step <= 1 else GRANT_TIMEOUT_S
        missing = tracker.collect(
            vehicle.links,
            lambda: sources,
            step - 1,
            wait_s,
            learn_link,
            should_stop=lambda: not vehicle.running,
        )
        if not vehicle.running:
            break
        if missing:
            print(
                f"tiltswarm sitl {cfg.sysid}: no end-of-step marker from ground station "
                f"{', '.join(map(str, missing))} in {wait_s:g} s: the clock is gone "
                "(simulation time cannot go on); stopping",
                file=sys.stderr,
            )
            break
        if tracker.ended(sources):
            break  # the ground station's last step was ours too
        now = ph.time_s
        msgs = tracker.take()
        target = tracker.granted_s(sources)
        with batched(vehicle.links):
            for msg in msgs:
                via = came_on.get(id(msg)) or vehicle.link_for(msg)
                vehicle.server.handle(msg, via.send, now)
            came_on.clear()
            while ph.time_s + 0.5 * ph.dt < target:
                vehicle.step()
            for link in vehicle.links:
                link.send(marker(step, round(target * 1000)))
        step += 1
