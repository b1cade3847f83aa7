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

:class:`LockstepPacer` is one vehicle's side as a state machine, so that one process can pace
several vehicles (:mod:`sitl.host`), each on its own links and its own grants, exactly as a
vehicle alone in its process: the host reads a vehicle's links when they are readable
(:meth:`LockstepPacer.read`) and steps it when its grant is in (:meth:`LockstepPacer.advance`).
"""

from __future__ import annotations

import time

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


class LockstepPacer:
    """One lockstep vehicle's clock: the markers of its ground station grant its steps.

    ``vehicle``: a :class:`sitl.process.SitlVehicle`. ``done`` once the ground station's last
    step is flown, and ``why_stopped`` says why when it stopped otherwise (no grant in time).
    """

    def __init__(self, vehicle, sources=CLOCK_SOURCES) -> None:
        self.vehicle = vehicle
        self.sources = tuple(sources)
        self.tracker = MarkerTracker()
        self.step = 0
        self.done = False
        self.why_stopped: str | None = None
        vehicle.poll_in_ticks = False
        self.deadline = time.monotonic() + FIRST_GRANT_TIMEOUT_S
        #: the link each message of the step came on (by the message's id: alive until
        #: handled), which its replies go back on: two ground stations may share a system id
        #: (QGroundControl and MAVProxy are 255 as ours is) on different links (``--gcs``), and
        #: the sender's last link would answer one's command to the other
        self._came_on: dict[int, object] = {}

    def read(self, link) -> None:
        """Take every datagram waiting on ``link`` (one of the vehicle's)."""
        tracker, vehicle, came_on = self.tracker, self.vehicle, self._came_on
        for msg in link.recv():
            vehicle._reply_link[msg.get_srcSystem()] = link
            came_on[id(msg)] = link
            tracker.add(msg)

    @property
    def granted(self) -> bool:
        """The ground station's marker of the last step is in: the next step may be flown."""
        return self.tracker.complete(self.sources, self.step - 1)

    def overdue(self, now: float) -> bool:
        """No grant within the wall-clock deadline: the clock is gone (sets ``why_stopped``)."""
        if now < self.deadline:
            return False
        wait_s = FIRST_GRANT_TIMEOUT_S if self.step <= 1 else GRANT_TIMEOUT_S
        missing = [s for s in self.sources if self.tracker.latest.get(s, -2) < self.step - 1]
        self.why_stopped = (
            f"tiltswarm sitl {self.vehicle.cfg.sysid}: no end-of-step marker from ground station "
            f"{', '.join(map(str, missing))} in {wait_s:g} s: the clock is gone "
            "(simulation time cannot go on); stopping"
        )
        return True

    def advance(self) -> None:
        """Fly the granted step: apply its messages, integrate to the granted time, send the
        telemetry and this vehicle's marker (one datagram a link)."""
        vehicle, tracker = self.vehicle, self.tracker
        if tracker.ended(self.sources):
            self.done = True  # the ground station's last step was ours too
            return
        ph = vehicle.physics
        now = ph.time_s
        msgs = tracker.take()
        target = tracker.granted_s(self.sources)
        came_on = self._came_on
        with batched(vehicle.links):
            for msg in msgs:
                via = came_on.get(id(msg)) or vehicle.link_for(msg)
                vehicle.server.handle(msg, via.send, now)
            came_on.clear()
            vehicle.steps_to(target)
            for link in vehicle.links:
                link.send(marker(self.step, round(target * 1000)))
        self.step += 1
        if ph.time_s >= vehicle.cfg.duration_s:
            self.done = True
        self.deadline = time.monotonic() + (
            FIRST_GRANT_TIMEOUT_S if self.step <= 1 else GRANT_TIMEOUT_S
        )
