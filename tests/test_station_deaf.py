"""A station that was not listening: the supervisor's loss rule leaves its pauses out, arrival
stamps come from the kernel, and agents lost together make one phase and one topology change.
Pure, but for the stamps (real UDP on loopback)."""

from __future__ import annotations

import math
import socket
import time

import pytest

from ground_station.runtime.supervisor import (
    MODE_OFFBOARD,
    STALL_MODE_GRACE_S,
    Supervisor,
    merge_interval,
    overlap,
)
from ground_station.runtime.vehicle_link import VehicleLink
from ground_station.summary import formation_summary, grouped, phase_starts
from tiltswarm.mavlink import MavLink, mav


def _beat(sup, agents, t, mode=MODE_OFFBOARD):
    for a in agents:
        sup.heartbeat(a, t, 4, mode)


def _fly(sup, m, t0, t1, agents=None, mode=MODE_OFFBOARD):
    """Every agent (or ``agents``) beats at 10 Hz from t0 to t1, the supervisor ticking at
    the control period; returns the decisions with their times."""
    out = []
    t = t0
    while t < t1 - 1e-9:
        if round(t / 0.1, 6).is_integer():
            _beat(sup, m.sysids if agents is None else agents, t, mode)
        out += [(t, d) for d in sup.update(t)]
        t = round(t + m.control_period_s, 6)
    return out


def test_intervals_merge_and_overlap():
    spans: list[tuple[float, float]] = []
    merge_interval(spans, 1.0, 2.0)
    merge_interval(spans, 3.0, 4.0)
    merge_interval(spans, 1.5, 3.5)
    assert spans == [(1.0, 4.0)]
    merge_interval(spans, 6.0, 7.0)
    merge_interval(spans, 5.0, 5.5)
    assert spans == [(1.0, 4.0), (5.0, 5.5), (6.0, 7.0)]
    assert overlap(spans, 0.0, 10.0) == pytest.approx(4.5)
    assert overlap(spans, 3.5, 6.5) == pytest.approx(1.5)
    merge_interval(spans, 2.0, 2.0)  # empty: nothing
    assert len(spans) == 3


def test_silence_while_the_station_was_deaf_is_not_a_loss(mission_design):
    m, d = mission_design
    sup = Supervisor(m, d.sigma, d.check)
    assert _fly(sup, m, 0.0, 1.0) == []
    # the station hears nothing from 1.0 to 2.5 s: it was stopped (five windows)
    sup.deaf(1.0, 2.5)
    assert sup.update(2.5) == []  # its own pause is no loss
    assert _fly(sup, m, 2.5, 4.0) == [] and sup.losses == []
    # without the deaf interval the same silence is everybody's loss: the test can fail
    other = Supervisor(m, d.sigma, d.check)
    _fly(other, m, 0.0, 1.0)
    assert other.update(2.5) and len(other.losses) == len(m.sysids)


def test_a_vehicle_silent_in_the_pause_is_lost_one_window_after_it(mission_design):
    m, d = mission_design
    window, dt = m.heartbeat_window_s, m.control_period_s
    sup = Supervisor(m, d.sigma, d.check)
    _fly(sup, m, 0.0, 1.0)
    # agent 3 is heard last at 0.9 s (its vehicle dies at 1.2 s, in the pause); the others
    # were heard during the pause (the kernel stamped their messages) and beat on after it
    sup.deaf(1.0, 2.5)
    others = [a for a in m.sysids if a != 3]
    for a in others:
        sup.heard(a, 2.45)
    decided = _fly(sup, m, 2.5, 4.0, others)
    (loss,) = sup.losses
    assert loss.agent == 3 and "listening" in loss.reason
    # listening time since it was last heard: 0.1 s before the pause, the rest after it
    assert 2.5 + window - 0.1 < loss.t_detected_s <= 2.5 + window - 0.1 + dt + 1e-9
    assert decided[0][0] == loss.t_detected_s


def test_a_vehicle_that_held_during_a_long_pause_is_not_lost_for_its_mode(mission_design):
    m, d = mission_design
    sup = Supervisor(m, d.sigma, d.check)
    _fly(sup, m, 0.0, 1.0)
    sup.deaf(1.0, 2.5)
    # every vehicle held on its own rule (mode 2, HOLD) and is taken back within the grace
    assert _fly(sup, m, 2.5, 2.5 + STALL_MODE_GRACE_S - 0.3, mode=2) == []
    assert _fly(sup, m, 2.5 + STALL_MODE_GRACE_S - 0.3, 6.0) == [] and sup.losses == []
    # one that stays out of OFFBOARD past the grace is lost for it
    late = Supervisor(m, d.sigma, d.check)
    _fly(late, m, 0.0, 1.0)
    late.deaf(1.0, 2.5)
    _fly(late, m, 2.5, 2.5 + STALL_MODE_GRACE_S + 0.2, mode=2)
    assert late.losses and "OFFBOARD" in late.losses[0].reason
    assert late.losses[0].t_detected_s >= 2.5 + STALL_MODE_GRACE_S - 1e-9


def test_agents_lost_in_adjacent_ticks_make_one_topology_change(mission_design):
    m, d = mission_design
    dt = m.control_period_s
    sup = Supervisor(m, d.sigma, d.check)
    _fly(sup, m, 0.0, 1.0)
    # agent 5 goes silent a tick before agent 6
    t = 1.0
    decisions = []
    while t < 1.6:
        if round(t / 0.1, 6).is_integer():
            _beat(sup, [1, 2, 3, 4], t)
        if t <= 1.0 + 1e-9:
            sup.heard(5, t)
        if t <= 1.0 + dt + 1e-9:
            sup.heard(6, t)
        decisions += [(t, x) for x in sup.update(t)]
        t = round(t + dt, 6)
    assert [x.agent for x in sup.losses] == [5, 6]
    assert sup.losses[1].t_detected_s - sup.losses[0].t_detected_s == pytest.approx(dt)
    # sigma = 0 at once for 5, then one new graph over the four left (6 with sigma = 0 in it)
    (t_zero, zero), (t_graph, graph) = decisions
    assert zero.sigma[5] == 0.0 and zero.sigma[6] > 0 and t_graph == pytest.approx(t_zero + dt)
    assert graph.sigma[5] == graph.sigma[6] == 0.0 and "lost [5, 6]" in graph.reason
    assert all(5 not in e[:2] and 6 not in e[:2] for e in graph.edges)


def test_losses_together_are_one_phase():
    assert grouped([(5.0, 6), (5.0, 5), (5.02, 2), (9.0, 1)]) == [(5.0, [5, 6, 2]), (9.0, [1])]
    losses = [
        {"agent": a, "t_detected_s": t, "t_last_heard_s": t - 0.3, "reason": "r", "t_rejoined_s": b}
        for a, t, b in ((5, 5.0, 8.0), (6, 5.02, 8.0), (1, 9.0, None))
    ]
    starts = phase_starts([(0.0, "circle")], 20.0, losses)
    assert starts == [
        (0.0, "circle"),
        (5.0, "without 5, 6"),
        (8.0, "5, 6 rejoined"),
        (9.0, "without 1"),
    ]
    dt = 0.02
    samples = [(k * dt, 0.01, True, a) for k in range(int(12 / dt)) for a in (1, 2)]
    fs = formation_summary(samples, [(0.0, "circle")], 12.0, 12.0, losses, [])
    assert [p["name"] for p in fs["phases"]] == [
        "circle",
        "without 5, 6",
        "5, 6 rejoined",
        "without 1",
    ]
    # each agent's loss row finds its phase's settling (re-formed)
    assert [x["t_reformed_s"] is not None for x in fs["losses"]] == [True, True, True]


def test_the_station_reads_the_kernel_arrival_stamp_not_the_read_time():
    """Datagrams that waited in the kernel while the station did not read them count at their
    arrival: a station that wakes late does not age them by its own delay."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    port = rx.getsockname()[1]
    rx.close()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", 7)
    link.send_heartbeats = False
    tx = MavLink(f"udpout:127.0.0.1:{port}", 7, 1)
    try:
        hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_TRICOPTER, 0, 0, 0, 4, 3)
        t_sent = time.monotonic()
        tx.send(hb)
        time.sleep(0.3)  # the station busy elsewhere: the datagram waits in the kernel
        t_read = time.monotonic()
        assert link.poll() == 1
        arrived = link.state.heartbeat_wall_s
        assert link.kernel_stamps is True  # Linux stamps (SO_TIMESTAMPNS)
        assert t_sent - 0.005 <= arrived < t_sent + 0.05 < t_read
        assert link.state.heard_wall_s == arrived
        assert math.isfinite(arrived)
    finally:
        link.close()
        tx.close()


def test_a_window_the_station_cannot_keep_is_warned_before_take_off(mission_design):
    """A heartbeat window shorter than three control periods plus the station's jitter so far
    is said before take-off, with the numbers; a window with room is not."""
    from dataclasses import replace

    from ground_station.runtime.coordinator import Coordinator
    from sitl.launch import free_tcp_port
    from tiltswarm.zenoh_util import open_session

    m, d = mission_design
    session = open_session(listen=[f"tcp/127.0.0.1:{free_tcp_port()}"])
    try:
        cases = ((10.0, 3, 0.25, True), (10.0, 3, 0.01, False), (50.0, 2, 0.0, True))
        for rate, missed, late_s, warned in cases:
            mm = replace(
                m, swarm=f"w{rate:g}{late_s:g}", heartbeat_rate_hz=rate, missed_heartbeats=missed
            )
            c = Coordinator(mm, d, session)
            try:
                c.note_lateness(late_s, mm.control_period_s)
                c._check_window()
                said = [e["text"] for e in c.events if "heartbeat window" in e["text"]]
                assert bool(said) is warned, (rate, missed, late_s, said)
                if warned:
                    need = 3 * mm.control_period_s + late_s
                    assert f"{need * 1e3:.0f} ms at least" in said[0], said
                    assert f"{mm.heartbeat_window_s * 1e3:.0f} ms" in said[0], said
            finally:
                c.close()
    finally:
        session.close()
