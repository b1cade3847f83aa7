"""The vehicle's side of the lockstep clock (``tiltswarm sitl --clock lockstep``).

Consumes: grants on ``S/clock`` (phase 0); MAVLink messages and the senders' end-of-step
markers (and, before step 0, their greetings: markers of step -1 that only teach a udpin link
its peers). Publishes: acknowledgements on ``S/clock/ack/vehicle/<sysid>``; telemetry and its
own marker on every link after each step. See :mod:`tiltswarm.lockstep` for the protocol.

Nothing the wall clock decides reaches the flight log: the links are read only at step
boundaries, the greetings are counted nowhere, messages are applied in (sender, arrival)
order at the step's start, every record is stamped with simulation time, the log is flushed by
simulation time, and the loop ends after the master's last grant (its stop, or a SIGTERM
while waiting for a grant) without reading what arrived after that grant.
"""

from __future__ import annotations

import sys

from tiltswarm.lockstep import ClockParticipant, MarkerTracker, marker
from tiltswarm.zenoh_util import open_session

#: How long a vehicle waits for an expected sender's marker before going on without it.
MARKER_TIMEOUT_S = 5.0
#: How long a vehicle waits for the master's first and every later grant.
GRANT_TIMEOUT_S = 30.0


def run_lockstep(vehicle) -> None:
    cfg = vehicle.cfg
    if not cfg.zenoh_connect and not cfg.zenoh_listen:
        raise ValueError("--clock lockstep needs --zenoh-connect or --zenoh-listen")
    session = open_session(cfg.zenoh_listen, cfg.zenoh_connect, auth=cfg.zenoh_auth)
    name = f"vehicle/{cfg.sysid}"
    part = ClockParticipant(session, cfg.swarm, name, phase=0)
    tracker = MarkerTracker()
    vehicle.poll_in_ticks = False
    ph = vehicle.physics
    try:
        part.hello()
        while vehicle.running and ph.time_s < cfg.duration_s:
            try:
                grant = part.next_grant(GRANT_TIMEOUT_S, lambda: not vehicle.running)
            except TimeoutError:
                print(
                    f"tiltswarm sitl {cfg.sysid}: no clock grant in {GRANT_TIMEOUT_S:g} s: the "
                    "clock master is gone (simulation time cannot go on); stopping",
                    file=sys.stderr,
                )
                break
            if grant is None:
                break
            senders = grant.expect.get(name, [])
            missing = tracker.collect(
                vehicle.links,
                lambda senders=senders: senders,
                grant.step - 1,
                MARKER_TIMEOUT_S,
                lambda link, msg: vehicle._reply_link.__setitem__(msg.get_srcSystem(), link),
            )
            if missing:
                print(
                    f"tiltswarm sitl {cfg.sysid}: step {grant.step}: no marker from "
                    f"{missing} in {MARKER_TIMEOUT_S} s, going on",
                    file=sys.stderr,
                )
            now = ph.time_s
            for msg in tracker.take():
                vehicle.server.handle(msg, vehicle.link_for(msg).send, now)
            target = grant.time_s
            while ph.time_s + 0.5 * ph.dt < target:
                vehicle.step()
            ms = round(grant.time_s * 1000)
            for link in vehicle.links:
                link.send(marker(grant.step, ms))
            part.ack(grant)
    finally:
        part.close()
        session.close()
