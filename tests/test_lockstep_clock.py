"""The lockstep clock's own rules, in one process: what its start-up greeting and markers do to
a link's counters, and how a run ends (no child processes; the end-to-end determinism tests
are in test_sitl_clock_log_signing.py and test_hostile_network.py)."""

import select
import threading
import time
from pathlib import Path

import pytest

from tests.sitl_helpers import free_udp_port
from tiltswarm.lockstep import MarkerTracker, greet, marker
from tiltswarm.mavlink import MavLink, mav


def _recv_until(link: MavLink, n: int, timeout_s: float = 5.0) -> list:
    """Every message ``link`` receives until ``n`` have arrived (deadline ``timeout_s``)."""
    out: list = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        left = deadline - time.monotonic()
        assert left > 0, f"{len(out)} of {n} messages in {timeout_s} s"
        select.select([link.sock], [], [], left)
        out += link.recv()
    return out


def test_greetings_and_markers_teach_the_peer_but_are_not_counted():
    """However many greetings the wall clock lets through before the first grant, the
    vehicle's counters start from the same zero; a peer learnt from a greeting is answered."""
    port = free_udp_port()
    vehicle = MavLink(f"udpin:127.0.0.1:{port}", 1, mav.MAV_COMP_ID_AUTOPILOT1)
    gcs = MavLink(f"udpout:127.0.0.1:{port}", 255, mav.MAV_COMP_ID_MISSIONPLANNER)
    try:
        for _ in range(5):
            greet([gcs])
        gcs.send(marker(0, 20))
        gcs.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, 8, 0, 0, 4, 3))
        got = _recv_until(vehicle, 7)
        assert [m.get_type() for m in got] == ["NAMED_VALUE_INT"] * 6 + ["HEARTBEAT"]
        tracker = MarkerTracker()
        for m in got[:5]:
            tracker.add(m)
        assert tracker.complete([255], -1) and not tracker.complete([255], 0)
        assert tracker.take() == []  # a greeting is nothing to act on
        early = MarkerTracker()  # another GCS of system id 255 speaks before the greeting
        early.add(got[-1])
        assert not early.complete([255], -1), "a heartbeat grants no step"
        early.add(got[0])
        assert early.complete([255], -1) and early.granted_s([255]) == 0.0
        assert [m.get_type() for m in early.take()] == ["HEARTBEAT"]
        assert len(vehicle.peers) == 1  # learnt from the greeting
        s = vehicle.stats
        assert (s.rx_messages, s.rx_datagrams, s.bad_frames) == (1, 1, 0)
        assert gcs.stats.tx_messages == 1
        vehicle.send(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_TRICOPTER, 0, 0, 0, 3, 3))
        vehicle.send(marker(0, 20))
        assert [m.get_type() for m in _recv_until(gcs, 2)] == ["HEARTBEAT", "NAMED_VALUE_INT"]
        assert vehicle.stats.tx_messages == 1 and gcs.stats.rx_messages == 1
    finally:
        vehicle.close()
        gcs.close()


def test_a_vehicle_that_stops_answering_is_left_out_and_the_run_ends_on_a_marker():
    """The station's side of the vehicle clock: it greets a vehicle until its marker 0 comes,
    grants each step with its own marker, gives up on a vehicle whose marker does not come in
    time (and says so), and its last marker grants no further step."""
    from tiltswarm.lockstep import END_OF_RUN_MS, VehicleClock

    ports = [free_udp_port(), free_udp_port()]
    vehicles = [MavLink(f"udpin:127.0.0.1:{p}", s, 1) for s, p in zip((1, 2), ports, strict=True)]
    gcs = {
        s: MavLink(f"udpout:127.0.0.1:{p}", 255, 190) for s, p in zip((1, 2), ports, strict=True)
    }
    clock = VehicleClock(gcs, 0.02)
    clock.MARKER_WAIT_S = 0.5
    trackers = [MarkerTracker(), MarkerTracker()]
    answered: dict[int, list[int]] = {1: [], 2: []}
    stop = threading.Event()

    def vehicle(i: int, last_step: int) -> None:  # answers each grant up to last_step
        link, tracker, step = vehicles[i], trackers[i], 0
        while not stop.is_set() and step <= last_step:
            if tracker.collect([link], lambda: [255], step - 1, 0.1):
                continue
            if tracker.ended([255]):
                return
            assert tracker.granted_s([255]) == pytest.approx(0.02 * step)
            link.send(marker(step, round(20 * step)))
            answered[i + 1].append(step)
            step += 1

    threads = [
        threading.Thread(target=vehicle, args=(i, n), daemon=True) for i, n in ((0, 99), (1, 3))
    ]
    try:
        for th in threads:
            th.start()
        for step in range(10):
            clock.collect(step)
            clock.end_step(step, last=step == 9)
        assert clock.dead == {2}
        assert [(st, s) for st, s, _ in clock.events] == [(4, 2)]
        assert "no end-of-step marker 4" in clock.events[0][2]
        threads[0].join(5)
        assert answered == {1: list(range(10)), 2: list(range(4))}
        assert trackers[0].granted_ms[255] == END_OF_RUN_MS
    finally:
        stop.set()
        for lk in [*vehicles, *gcs.values()]:
            lk.close()


def _udp_rx_queue(port: int) -> int | None:
    """Bytes waiting in the receive queue of the UDP socket bound to 127.0.0.1:``port``
    (``/proc/net/udp``), None if there is none."""
    want = f"0100007F:{port:04X}"
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        f = line.split()
        if f[1] == want:
            return int(f[4].split(":")[1], 16)
    return None


def test_a_gcs_that_speaks_before_the_clock_does_not_start_it(tmp_path):
    """A lockstep vehicle hears another ground station of system id 255 (QGroundControl and
    MAVProxy are 255, as ours is) before its clock's greeting: it waits for the greeting, then
    flies the steps it is granted and takes the early heartbeats as messages of step 0."""
    from tests.lockstep_gcs import run_lockstep_flight
    from tests.sitl_helpers import Sitl, wait_until

    v = Sitl(tmp_path, clock="lockstep")
    try:
        # the log is opened after the links: the vehicle's socket is bound
        wait_until("the vehicle's log", v.log_path.exists, timeout_s=20)
        for _ in range(3):
            v.gcs.heartbeat()
        # the vehicle has read them (its socket's receive queue is empty) before any greeting
        wait_until("the heartbeats read", lambda: _udp_rx_queue(v.port) == 0, timeout_s=20)
        got = run_lockstep_flight(v.port, 1, 60, lambda step, link: None)
        assert got["dead"] == [] and got["state"].counts.get("HEARTBEAT", 0) >= 1
        assert v.alive(), v.stderr()
    finally:
        v.stop()
    assert "Traceback" not in v.stderr(), v.stderr()
