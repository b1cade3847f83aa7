"""The distributed formation law (eq. 35 / 37) and the swarm's zenoh payloads."""

import control
import numpy as np
import pytest

from ground_station.analysis.formation_law import DiscreteController, FormationNode
from ground_station.analysis.loci import laplacian_from_adjacency, pinned_laplacian
from ground_station.analysis.network_sim import Segment, simulate
from tiltswarm.lti import diagonal_tf
from tiltswarm.swarm_keys import (
    AgentOutput,
    PayloadError,
    Topology,
    agent_of_key,
    alive_key,
    output_key,
)

s = control.tf("s")


def test_error_is_the_papers_expression():
    e = FormationNode.error(
        y_i=[1.0, 0, 0, 0, 0, 0],
        h_i=[0.5, 0, 0, 0, 0, 0],
        neighbours={2: (2.0, [3.0, 0, 0, 0, 0, 0], [1.0, 0, 0, 0, 0, 0])},
        pinning=1.0,
        reference=[4.0, 0, 0, 0, 0, 0],
    )
    # 2 ((3 - 1) - (1 - 0.5)) + 1 (4 + 0.5 - 1) = 3 + 3.5
    assert e[0] == pytest.approx(6.5) and np.all(e[1:] == 0)


@pytest.mark.parametrize("k", [10 / (s + 5), 3 * (s + 2) / (s + 10)])
def test_discrete_controller_is_the_exact_zoh_of_k(k):
    dt = 0.02
    ctl = DiscreteController(diagonal_tf([k]), dt)
    t = np.arange(0, 3, dt)
    e = np.sin(2 * t) + 0.5
    out = np.array([ctl.step([x])[0] for x in e])
    ref = control.forced_response(control.c2d(k, dt, "zoh"), t, e).outputs
    assert np.max(np.abs(out - ref)) < 1e-9


def _node_loop(plant, K, law, LG_adj, pinning, offsets, reference, t_end, dt):
    """Agents' plants discretized (setpoint held), one FormationNode each, SISO channel 0."""
    n = len(pinning)
    pd = control.c2d(control.tf2ss(plant), dt, "zoh")
    A, B, C = np.asarray(pd.A), np.asarray(pd.B)[:, 0], np.asarray(pd.C)[0]
    x = np.zeros((n, A.shape[0]))
    nodes = [FormationNode(i, diagonal_tf([K]), dt, law) for i in range(n)]
    ys = []
    for _ in range(round(t_end / dt)):
        y = x @ C
        ys.append(y.copy())
        u = np.empty(n)
        for i, node in enumerate(nodes):
            nb = {
                j: (LG_adj[i, j], [y[j]] + [0] * 5, [offsets[j]] + [0] * 5)
                for j in range(n)
                if LG_adj[i, j] > 0
            }
            u[i] = node.setpoint(
                [y[i]] + [0] * 5, [offsets[i]] + [0] * 5, nb, pinning[i], [reference] + [0] * 5, 1.0
            )[0]
        x = x @ A.T + np.outer(u, B)
    return np.array(ys)


def test_printed_law_of_the_nodes_is_the_networked_loop():
    """Node by node, the law equals u = sigma K [ -(L_G (y - h)) + g r ] of the analysis."""
    adj = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], float)
    g = np.array([1.0, 0.0, 0.0])
    h = np.array([0.0, 1.0, -1.0])
    plant, K = 2 / ((s + 1) * (s + 2)), 5 / (s + 3)
    dt = 0.001
    ys = _node_loop(plant, K, "printed", adj, g, h, 2.0, 8.0, dt)
    LG = pinned_laplacian(laplacian_from_adjacency(adj), g)
    seg = Segment(0.0, LG, g, np.ones(3), np.array([2.0]), h.reshape(3, 1))
    ref = simulate(diagonal_tf([K]), diagonal_tf([plant]), [seg], 8.0, dt)
    assert np.max(np.abs(ys - ref.y[: ys.shape[0], :, 0])) < 2e-2


def test_incremental_law_removes_the_steady_formation_error():
    """On a unit-DC-gain vehicle loop the printed law leaves an error, the incremental not."""
    adj = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], float)
    g = np.array([1.0, 0.0, 0.0])
    h = np.array([0.0, 1.0, -1.0])
    plant = 28 / ((s + 1.4) * (s + 20))  # the SMC channel near the sliding surface
    K = 2.0 / (s + 5)
    target = 2.0 + h
    printed = _node_loop(plant, K, "printed", adj, g, h, 2.0, 60.0, 0.02)[-1]
    incr = _node_loop(plant, K, "incremental", adj, g, h, 2.0, 150.0, 0.02)[-1]
    assert np.max(np.abs(printed - target)) > 0.1
    assert np.max(np.abs(incr - target)) < 1e-3


def test_bad_law_or_period_refused():
    with pytest.raises(ValueError, match="law"):
        FormationNode(1, diagonal_tf([1 / (s + 1)]), 0.02, law="magic")
    with pytest.raises(ValueError, match="period"):
        DiscreteController(diagonal_tf([1 / (s + 1)]), 0.0)


# ------------------------------------------------------------------ payloads
def test_keys_and_output_payload_round_trip():
    assert output_key("sw", 3) == "sw/agent/3/output" and alive_key("sw", 3) == "sw/agent/3/alive"
    assert agent_of_key("sw/agent/12/alive") == 12
    p = AgentOutput(3, 1.25, (1, 2, -3, 0.1, 0, 0.2), (0.5, 0, 0, 0, 0, 0), step=62)
    assert AgentOutput.decode(p.encode()) == p


@pytest.mark.parametrize(
    "raw",
    [
        b"not json",
        b"[1, 2]",
        b'{"agent": 1, "time_s": 0}',
        b'{"agent": 1, "time_s": 0, "y": [1,2,3], "h": [0,0,0,0,0,0]}',
        b'{"agent": 1, "time_s": 0, "y": [1,2,3,4,5,"x"], "h": [0,0,0,0,0,0]}',
    ],
)
def test_malformed_outputs_are_refused(raw):
    with pytest.raises(PayloadError):
        AgentOutput.decode(raw)


def test_topology_round_trip_and_checks():
    t = Topology(
        2, (1, 2, 3), ((1, 2, 1.0), (2, 3, 0.5)), {1: 1.0}, {1: 1.0, 2: 1.0, 3: 0.0}, "agent 3 lost"
    )
    back = Topology.decode(t.encode())
    assert back == t and back.neighbours(2) == {1: 1.0, 3: 0.5}
    bad = Topology(2, (1, 2), ((1, 9, 1.0),), {1: 1.0}, {1: 1.0, 2: 1.0})
    with pytest.raises(PayloadError, match="edge"):
        Topology.decode(bad.encode())
