"""Reconfiguration after a loss (paper Section 6.2), pure: the decision-making unit's graph work.

Consumes: the mission's graph (agents, weighted undirected edges, pinning gains), the set of
healthy agents, the formation offsets, and a stability check.
Publishes: a :class:`Reconfiguration` - the new graph over the healthy agents, kept connected
(edges added between the components if the removal split it), a pinned agent (a new one if
every pinned agent was lost), re-spaced offsets, and sigma_i (0 for the lost agents).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from tiltswarm.swarm_keys import Topology


@dataclass(frozen=True)
class Reconfiguration:
    topology: Topology
    offsets: dict[int, tuple[float, ...]]
    added_edges: list[tuple[int, int, float]] = field(default_factory=list)
    new_pinned: int | None = None


def components(agents: Sequence[int], edges: Sequence[tuple[int, int, float]]) -> list[set[int]]:
    """Connected components of the undirected graph restricted to ``agents``."""
    alive = set(agents)
    adj: dict[int, set[int]] = {a: set() for a in agents}
    for i, j, _ in edges:
        if i in alive and j in alive:
            adj[i].add(j)
            adj[j].add(i)
    out, seen = [], set()
    for a in agents:
        if a in seen:
            continue
        comp, stack = set(), [a]
        while stack:
            k = stack.pop()
            if k in comp:
                continue
            comp.add(k)
            stack.extend(adj[k] - comp)
        seen |= comp
        out.append(comp)
    return out


def respaced_offsets(
    healthy: Sequence[int], template: Mapping[int, Sequence[float]]
) -> dict[int, tuple[float, ...]]:
    """Offsets for the healthy agents: evenly spaced on a circle of the template's mean radius
    (in the x-y plane, attitude offsets kept), in the order of their template angles."""
    pts = {a: np.asarray(template[a], float) for a in healthy}
    radius = float(np.mean([math.hypot(p[0], p[1]) for p in pts.values()])) if pts else 0.0
    order = sorted(healthy, key=lambda a: math.atan2(pts[a][1], pts[a][0]))
    start = math.atan2(pts[order[0]][1], pts[order[0]][0]) if order else 0.0
    out = {}
    for k, a in enumerate(order):
        ang = start + 2 * math.pi * k / len(order)
        h = pts[a].copy()
        h[0], h[1] = radius * math.cos(ang), radius * math.sin(ang)
        out[a] = tuple(float(v) for v in h)
    return out


def reconfigure(
    version: int,
    agents: Sequence[int],
    edges: Sequence[tuple[int, int, float]],
    pinning: Mapping[int, float],
    sigma: float,
    healthy: Sequence[int],
    offsets: Mapping[int, Sequence[float]],
    stable: Callable[[Topology], bool] | None = None,
    reason: str = "",
) -> Reconfiguration:
    """The new topology over ``healthy`` (module docstring).

    ``stable(topology)`` is the stability re-check (for example sigma* of the new Laplacian);
    when it refuses, :class:`ValueError` is raised rather than a topology applied blindly.
    """
    healthy = [a for a in agents if a in set(healthy)]
    if not healthy:
        raise ValueError("no healthy agent left")
    kept = [(i, j, w) for i, j, w in edges if i in healthy and j in healthy]
    added = []
    comps = components(healthy, kept)
    while len(comps) > 1:  # join each component to the first with one unit edge
        a, b = min(comps[0]), min(comps[1])
        kept.append((a, b, 1.0))
        added.append((a, b, 1.0))
        comps = components(healthy, kept)
    pins = {a: g for a, g in pinning.items() if a in healthy and g > 0}
    new_pinned = None
    if not pins:
        degree = {a: sum(w for i, j, w in kept if a in (i, j)) for a in healthy}
        new_pinned = max(healthy, key=lambda a: (degree[a], -a))  # best connected, lowest id
        pins = {new_pinned: max(pinning.values(), default=1.0) or 1.0}
    sig = {a: (sigma if a in healthy else 0.0) for a in agents}
    topo = Topology(
        version, tuple(agents), tuple(kept), {a: pins.get(a, 0.0) for a in agents}, sig, reason
    )
    if stable is not None and not stable(topo):
        raise ValueError(f"the reconfigured topology fails the stability check ({reason})")
    lost = [a for a in agents if a not in healthy]
    new_offsets = dict(offsets) if not lost else respaced_offsets(healthy, offsets)
    for a in lost:
        new_offsets[a] = tuple(float(v) for v in offsets[a])
    return Reconfiguration(topo, new_offsets, added, new_pinned)


def laplacian_of(topology: Topology, members: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """``(L, g)`` of the topology over ``members`` (in that order)."""
    idx = {a: k for k, a in enumerate(members)}
    n = len(members)
    A = np.zeros((n, n))
    for i, j, w in topology.edges:
        if i in idx and j in idx:
            A[idx[i], idx[j]] += w
            A[idx[j], idx[i]] += w
    L = np.diag(A.sum(axis=1)) - A
    g = np.array([topology.pinning.get(a, 0.0) for a in members])
    return L, g
