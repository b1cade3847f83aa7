"""The design gate (sigma from the model, the re-check of topologies) and the supervisor's
decisions, pure; and liveliness seen across two real zenoh sessions."""

import copy
import math
import time
from dataclasses import replace

import numpy as np
import pytest

from ground_station.analysis.reconfigure import components
from ground_station.design.gate import DesignError, design, load_model
from ground_station.mission import (
    MissionError,
    default_mission_doc,
    offsets_for,
    parse_mission,
)
from ground_station.runtime.supervisor import Supervisor
from tiltswarm.swarm_keys import Topology


def test_auto_sigma_is_sigma_star_over_the_margin(mission_design):
    m, d = mission_design
    assert d.sigma == pytest.approx(d.sigma_star / m.gain_margin)
    assert 0.5 < d.sigma_star < 5.0 and d.delay_steps == 3
    assert d.slowest_radius < 1.0 and 2.0 < d.settle_estimate_s < 15.0
    # sigma* is where the sampled loop loses stability: just below stable, just above not
    L = m.pinned_laplacian()
    assert d.radius(L, 0.999 * d.sigma_star) < 1.0 < d.radius(L, 1.01 * d.sigma_star)
    # continuous-time loci of P = M/(1-M) indented at the origin: no bound without sampling
    assert all(c.sigma_star_continuous == math.inf for c in d.channels.values())


def test_more_delay_means_a_smaller_sigma_star(mission_design):
    m, d = mission_design
    assert design(m, delay_steps=1).sigma_star > d.sigma_star > design(m, 5).sigma_star


def test_given_sigma_above_sigma_star_is_refused(mission_design):
    m, d = mission_design
    with pytest.raises(DesignError, match="not below sigma"):
        design(replace(m, sigma=1.5 * d.sigma_star))
    assert design(replace(m, sigma=0.5 * d.sigma_star)).sigma == 0.5 * d.sigma_star


def test_bad_model_files_are_named(tmp_path):
    p = tmp_path / "MODEL.toml"
    with pytest.raises(DesignError, match="no such model file"):
        load_model(p)
    p.write_text("[channels.x]\nnum = [1.0]\nden = [1.0, 1.0]\n")
    with pytest.raises(DesignError, match=r"channels\.y missing"):
        load_model(p)
    chans = "".join(
        f"[channels.{c}]\nnum = [1.0]\nden = [1.0, 1.0]\n"
        for c in ["y", "z", "phi", "theta", "psi"]
    )
    p.write_text("[channels.x]\nnum = [3.0]\nden = [1.0, 1.0]\n" + chans)
    with pytest.raises(DesignError, match=r"channels\.x has DC gain 3\.000"):
        load_model(p)
    p.write_text("[channels.x]\nnum = [1.0]\nden = [1.0, -1.0]\n" + chans)
    with pytest.raises(DesignError, match=r"channels\.x is not stable"):
        load_model(p)


def test_check_refuses_a_split_or_unpinned_topology(mission_design):
    m, d = mission_design
    t = Topology(
        0, tuple(m.sysids), tuple(m.edges), dict(m.pinning), dict.fromkeys(m.sysids, d.sigma)
    )
    assert d.check(t)
    assert not d.check(replace(t, pinning={}))
    assert not d.check(replace(t, edges=((1, 2, 1.0),)))


# ------------------------------------------------------------------------- supervisor
def _beat(sup, agents, t, status=4, mode=3):
    for a in agents:
        sup.heartbeat(a, t, status, mode)


def test_silent_agent_is_lost_after_the_window_then_rejoins(mission_design):
    m, d = mission_design
    sup = Supervisor(m, d.sigma, d.check)
    dt, window = m.control_period_s, m.heartbeat_window_s
    t = 0.0
    while t < 1.0:  # everybody beats at the mission's rate
        _beat(sup, m.sysids, t)
        assert sup.update(t) == []
        t = round(t + dt, 6)
    last = t - dt
    lost_at = None
    while lost_at is None:
        if round(t / 0.1, 6).is_integer():
            _beat(sup, [a for a in m.sysids if a != 3], t)
        decisions = sup.update(t)
        if decisions:
            lost_at = t
        t = round(t + dt, 6)
    assert window < lost_at - last <= window + dt + 1e-9
    (first,) = decisions  # sigma_3 = 0 at once; the new graph one tick later
    (second,) = sup.update(t)
    t = round(t + dt, 6)
    assert first.sigma[3] == 0.0 and first.edges == tuple(m.edges)  # sigma_3 = 0 at once
    assert second.sigma[3] == 0.0 and all(3 not in e[:2] for e in second.edges)
    assert len(components([a for a in m.sysids if a != 3], second.edges)) == 1
    assert d.check(second) and sup.losses[0].agent == 3
    # agent 3 beats again: re-admitted after one whole window
    back = t
    rejoined = None
    while rejoined is None and t < back + 2.0:
        _beat(sup, m.sysids, t)
        if sup.update(t):
            rejoined = t
        t = round(t + dt, 6)
    assert rejoined is not None and window <= rejoined - back <= window + 2 * dt
    assert sup.topology.sigma[3] == d.sigma and sup.topology.edges == tuple(m.edges)
    assert sup.losses[0].t_rejoined_s == rejoined


def test_emergency_and_losing_the_pinned_agent(mission_design):
    m, d = mission_design
    sup = Supervisor(m, d.sigma, d.check)
    _beat(sup, m.sysids, 0.0)
    sup.update(0.0)
    sup.heartbeat(1, 0.02, 6, 4)  # agent 1, the only pinned one: EMERGENCY
    _beat(sup, [2, 3, 4, 5, 6], 0.02)
    (first,) = sup.update(0.02)
    _beat(sup, [2, 3, 4, 5, 6], 0.04)
    (second,) = sup.update(0.04)
    assert first.sigma[1] == 0.0
    assert "EMERGENCY" in sup.losses[0].reason
    assert second.pinning[1] == 0.0 and sum(g > 0 for g in second.pinning.values()) == 1
    assert "pinned" in second.reason
    sup.liveliness(5, False)
    _beat(sup, [2, 3, 4, 5, 6], 0.06)
    (zero,) = sup.update(0.06)
    _beat(sup, [2, 3, 4, 5, 6], 0.08)
    (third,) = sup.update(0.08)
    assert zero.sigma[5] == 0.0 and third.sigma[5] == 0.0
    assert "liveliness" in sup.losses[1].reason


def test_offsets_are_respaced_without_the_lost_agent(mission_design):
    m, _ = mission_design
    t = Topology(1, tuple(m.sysids), (), {}, {a: (0.0 if a == 4 else 1.0) for a in m.sysids})
    h = offsets_for(m, 0.0, t)
    pts = np.array([h[a][:2] for a in m.sysids if a != 4])
    assert np.allclose(np.hypot(pts[:, 0], pts[:, 1]), 2.0)
    gaps = sorted(np.linalg.norm(pts[i] - pts[j]) for i in range(5) for j in range(i + 1, 5))
    assert gaps[0] == pytest.approx(2 * 2.0 * math.sin(math.pi / 5), rel=1e-6)


# ------------------------------------------------------------------------- mission faults
@pytest.mark.parametrize(
    ("fault", "needle"),
    [
        ({"t": 5.0, "agent": 9, "kind": "kill"}, "faults[0].agent"),
        ({"t": 5.0, "agent": 2, "kind": "meteor"}, "faults[0].kind"),
        ({"t": 5.0, "agent": 2, "kind": "link"}, "faults[0].duration_s"),
        ({"t": 5.0, "agent": 2, "kind": "rotor", "instance": 4}, "faults[0].instance"),
        ({"agent": 2, "kind": "kill"}, "faults[0].t"),
    ],
)
def test_bad_faults_are_named(fault, needle):
    doc = copy.deepcopy(default_mission_doc())
    doc["faults"] = [fault]
    with pytest.raises(MissionError) as err:
        parse_mission(doc)
    assert needle in str(err.value)


# ------------------------------------------------------------------------- zenoh liveliness
def test_supervisor_sees_a_node_process_go(mission_design, tmp_path):
    from ground_station.runtime.coordinator import Coordinator
    from ground_station.runtime.shard import Shard
    from sitl.launch import free_tcp_port, free_udp_port
    from tiltswarm.zenoh_util import open_session

    m, d = mission_design
    m = replace(
        m, agents=tuple(replace(a, mavlink=f"udpout:127.0.0.1:{free_udp_port()}") for a in m.agents)
    )
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    s1 = open_session(listen=[ep])
    s2 = open_session(connect=[ep])
    here = Coordinator(m, d, s1)
    ours = Shard(m, d, s1, agents=[1, 2, 3])
    there = Shard(m, d, s2, agents=[4, 5, 6])
    try:
        deadline = time.monotonic() + 10
        while not {1, 4, 5, 6} <= here.tokens_seen:
            assert time.monotonic() < deadline, f"tokens seen: {here.tokens_seen}"
            time.sleep(0.01)
        there.close()  # the other process's nodes go: their tokens are withdrawn
        deadline = time.monotonic() + 10
        while any(here.supervisor.health[a].alive for a in (4, 5, 6)):
            assert time.monotonic() < deadline, "the other process's tokens never went"
            time.sleep(0.01)
        assert all(here.supervisor.health[a].alive for a in (1, 2, 3))  # ours stay
    finally:
        ours.close()
        here.close()
        s2.close()
        s1.close()
