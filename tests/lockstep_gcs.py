"""A scripted ground station that takes part in the lockstep clock (phase 1), for tests."""

from __future__ import annotations

import threading
from collections.abc import Callable

from ground_station.vehicle_link import VehicleLink
from tiltswarm.lockstep import ClockMaster, ClockParticipant, MarkerTracker, marker
from tiltswarm.zenoh_util import open_session

Script = Callable[[int, VehicleLink], None]


def run_lockstep_flight(
    swarm: str, endpoint: str, vehicle_port: int, sysid: int, steps: int, script: Script
) -> dict:
    """Master + scripted GCS in this process, against one ``tiltswarm sitl --clock lockstep``.

    ``script(step, link)`` runs at every step after the vehicle's telemetry for that step is in.
    """
    session = open_session(listen=[endpoint])
    vname, gname = f"vehicle/{sysid}", "gcs/255"
    master = ClockMaster(
        session, swarm, {vname: 0, gname: 1}, {vname: [gname], gname: [vname]}, ack_timeout_s=10.0
    )
    part = ClockParticipant(session, swarm, gname, phase=1)
    link = VehicleLink(f"udpout:127.0.0.1:{vehicle_port}", sysid)
    link.send_heartbeats = False
    tracker = MarkerTracker()
    errors: list[BaseException] = []

    def gcs() -> None:
        try:
            part.hello()
            g = part.first_grant(30.0, link.heartbeat)
            while g is not None:
                missing = tracker.collect(
                    [link.link], lambda: [] if vname in master.dead else [sysid], g.step, 10.0
                )
                if missing:
                    raise TimeoutError(f"no marker {g.step} from the vehicle")
                for m in tracker.take():
                    link.absorb(m)
                script(g.step, link)
                link.send(marker(g.step, round(g.time_s * 1000)))
                part.ack(g)
                g = part.next_grant(30.0)
        except BaseException as exc:
            errors.append(exc)

    th = threading.Thread(target=gcs, daemon=True)
    th.start()
    try:
        master.wait_ready()
        master.run(steps)
    finally:
        master.stop()
        th.join(10)
        part.close()
        master.close()
        link.close()
        session.close()
    if errors:
        raise errors[0]
    return {"dead": sorted(master.dead), "events": master.events, "state": link.state}
