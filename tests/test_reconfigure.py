"""Reconfiguration after losing agents (Section 6.2): connected, pinned, re-spaced, checked."""

import math

import control
import numpy as np
import pytest

from ground_station.analysis.loci import closed_loop_stable, pinned_laplacian
from ground_station.analysis.paper_case import L_PAPER
from ground_station.analysis.reconfigure import components, laplacian_of, reconfigure
from tiltswarm.lti import diagonal_tf

AGENTS = [1, 2, 3, 4, 5, 6]
EDGES = [(i + 1, j + 1, 1.0) for i in range(6) for j in range(i + 1, 6) if L_PAPER[i, j] < 0]
PIN = {1: 1.0}
OFFS = {
    a: (2 * math.cos(a * math.pi / 3), 2 * math.sin(a * math.pi / 3), 0, 0, 0, 0) for a in AGENTS
}
s = control.tf("s")
K = diagonal_tf([2 / (s + 5)])
M = diagonal_tf([28 / ((s + 1.4) * (s + 20))])


def _stable(topo):
    members = [a for a in topo.agents if topo.sigma[a] > 0]
    L, g = laplacian_of(topo, members)
    return closed_loop_stable(pinned_laplacian(L, g), K, M, 1.0)


def test_losing_agent_4_keeps_the_graph_and_respaces_five():
    r = reconfigure(2, AGENTS, EDGES, PIN, 1.0, [1, 2, 3, 5, 6], OFFS, _stable, "agent 4 lost")
    t = r.topology
    assert t.sigma[4] == 0.0 and all(t.sigma[a] == 1.0 for a in (1, 2, 3, 5, 6))
    assert all(4 not in (i, j) for i, j, _ in t.edges)
    assert r.added_edges == [] and r.new_pinned is None and t.pinning[1] == 1.0
    pts = [np.array(r.offsets[a][:2]) for a in (1, 2, 3, 5, 6)]
    gaps = sorted(np.linalg.norm(p - q) for i, p in enumerate(pts) for q in pts[i + 1 :])
    assert gaps[0] > 2.0  # nobody shares a point; evenly spaced on the circle of radius 2
    assert gaps[0] == pytest.approx(2 * 2 * math.sin(math.pi / 5), rel=1e-9)


def test_losing_the_pinned_agent_pins_another():
    r = reconfigure(3, AGENTS, EDGES, PIN, 1.0, [2, 3, 4, 5, 6], OFFS, _stable)
    assert r.new_pinned in (2, 3, 5)  # best connected of the remaining (degree 4)
    assert r.topology.pinning[r.new_pinned] == 1.0 and r.topology.pinning[1] == 0.0


def test_a_split_graph_is_joined_again():
    path = [(1, 2, 1.0), (2, 3, 1.0), (3, 4, 1.0)]
    r = reconfigure(2, [1, 2, 3, 4], path, {1: 1.0}, 1.0, [1, 2, 4], OFFS)
    assert len(components([1, 2, 4], r.topology.edges)) == 1
    assert r.added_edges == [(1, 4, 1.0)]


def test_a_topology_that_fails_the_check_is_not_applied():
    with pytest.raises(ValueError, match="stability check"):
        reconfigure(2, AGENTS, EDGES, PIN, 1.0, [1, 2, 3], OFFS, lambda t: False, "test")
    with pytest.raises(ValueError, match="no healthy"):
        reconfigure(2, AGENTS, EDGES, PIN, 1.0, [], OFFS)
