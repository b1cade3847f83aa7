"""One agent's formation node: the distributed law of eq. (35) / (37) wired to zenoh and MAVLink.

Consumes: its own vehicle's telemetry (``LOCAL_POSITION_NED`` + ``ATTITUDE`` from the
:class:`~ground_station.runtime.vehicle_link.VehicleLink` it owns); its neighbours' outputs on
``S/agent/<j>/output``; the supervisor's decisions on ``S/supervisor/topology``.
Publishes: its own output ``y_i`` and offset ``h_i`` on ``S/agent/<i>/output``, its liveliness
token ``S/agent/<i>/alive``, and the 6-DOF setpoint ``u_i`` to its vehicle over MAVLink.

A node uses only its own vehicle and the messages of the neighbours the topology gives it:
nodes can run in one process or each in its own (``tiltswarm gs --agents``), on one machine or
several. The station hands a node its inputs (:meth:`receive_output`, :meth:`receive_topology`:
from its one zenoh subscriber per key, or directly from the nodes of the same process); they
are only stored (under a lock); the law runs in :meth:`control`.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass

from ground_station.analysis.formation_law import FormationNode
from ground_station.design.gate import Design
from ground_station.mission import CHANNELS, Mission, offsets_for
from ground_station.runtime.vehicle_link import VehicleLink
from tiltswarm.swarm_keys import AgentOutput, Topology, alive_key, output_key

#: A neighbour output older than this (ground-station time since it was delivered) is
#: left out of the law: fifteen control periods at 50 Hz, three missed samples at 10 Hz.
NEIGHBOUR_STALE_S = 0.3


def controller_tf(mission: Mission):
    """The mission's diagonal K(s) as one python-control system."""
    import control

    from tiltswarm.lti import diagonal_tf

    return diagonal_tf(
        [
            control.tf(list(mission.controller[c][0]), list(mission.controller[c][1]))
            for c in CHANNELS
        ]
    )


@dataclass
class NodeStep:
    """What one control period of one node did (for the ground-station log)."""

    y: tuple[float, ...]
    h: tuple[float, ...]
    u: tuple[float, ...] | None
    sigma: float
    e: tuple[float, ...]


class Inbox:
    """The neighbour outputs of the nodes of one process, each kept once: an output that
    arrives (over zenoh from another process, or from a node of this one) is stored here, not
    once per node, so a process of N nodes does O(N) work per control period, not O(N^2).
    A node whose zenoh link from agent ``j`` is impaired (simulated loss, latency, ...) keeps
    its own copy of what that link delivered instead (:meth:`AgentNode._offer`).

    ``clock() -> (ground-station time, mission time)``. The one condition ``cond`` guards the
    inbox and every node using it (the lockstep waits sleep on it)."""

    def __init__(self, clock=None) -> None:
        self.clock = clock if clock is not None else (lambda: (0.0, 0.0))
        self.cond = threading.Condition()
        self.outputs: dict[int, AgentOutput] = {}
        self.delivered_at: dict[int, float] = {}  # agent -> ground-station time
        #: step of the latest output that arrived from each agent (delivered or not: the
        #: lockstep wait counts arrivals, the simulated impairment decides delivery)
        self.arrived: dict[int, int] = {}
        self.nodes: dict[int, AgentNode] = {}
        #: sender j -> the local nodes whose link from j is impaired
        self._impaired_from: dict[int, list[AgentNode]] = {}

    def attach(self, node: AgentNode) -> None:
        with self.cond:
            self.nodes[node.agent] = node
            for j in node.impaired:
                self._impaired_from.setdefault(j, []).append(node)

    def receive(self, out: AgentOutput) -> None:
        """An output of agent ``out.agent`` for every local node."""
        with self.cond:
            j = out.agent
            self.arrived[j] = max(self.arrived.get(j, -1), out.step)
            now = self.clock()[0]
            prev = self.outputs.get(j)
            if prev is None or (out.step, out.time_s) >= (prev.step, prev.time_s):
                self.outputs[j] = out
                self.delivered_at[j] = now
            else:  # overtaken: an older output after a newer one, refused by every node
                for node in self.nodes.values():
                    if node.agent != j and j not in node.impaired:
                        node.rejected_stale += 1
            for node in self._impaired_from.get(j, ()):
                node._offer(out)
            self.cond.notify_all()


class AgentNode:
    def __init__(
        self,
        mission: Mission,
        design: Design,
        agent: int,
        session,
        link: VehicleLink,
        K=None,
        clock=None,
        inbox: Inbox | None = None,
        lockstep: bool = True,
    ) -> None:
        """``lockstep``: the output is never dropped (a lockstep step waits for it); in real
        time a congested link drops it (the next period's supersedes it)."""
        import zenoh

        from tiltswarm.lockstep import _reliable_publisher

        self.mission, self.design, self.agent, self.link = mission, design, agent, link
        self.law = FormationNode(
            agent,
            K if K is not None else controller_tf(mission),
            design.dt_s,
            mission.law,
            mission.max_increment,
            predictor=[design.predictors[c] for c in CHANNELS]
            if mission.law == "predictor"
            else None,
        )
        self._offset_key: tuple[int, int] | None = None
        self._offset: tuple[float, ...] = ()
        self.rejected = 0  # neighbour / topology samples that did not decode
        self.rejected_stale = 0  # neighbour outputs older than one already in hand
        #: the outputs of the agents whose zenoh link to this node is impaired, as that link
        #: delivered them (the others are in the shared :class:`Inbox`)
        self._outputs: dict[int, AgentOutput] = {}
        self._delivered_at: dict[int, float] = {}  # agent -> ground-station time
        #: simulated impairment of the zenoh link from each other agent to this node, and
        #: its clock ``() -> (ground-station time, mission time)``
        self.clock = clock if clock is not None else (lambda: (0.0, 0.0))
        plan = mission.links
        self.impaired = {
            j: il
            for j in mission.sysids
            if j != agent and (il := plan.zenoh_link(j, agent)) is not None
        }
        self.inbox = inbox if inbox is not None else Inbox(self.clock)
        self._lock = self._topology_cv = self.inbox.cond
        self.stale_neighbours: set[int] = set()
        self.published_step = -1  # the step of the last output this node put on zenoh
        self.topology: Topology | None = None
        self._nb_of: Topology | None = None  # the topology self._nb is of (neighbours())
        self._nb: dict[int, float] = {}
        self.inbox.attach(self)
        # other processes hear the output over zenoh; the nodes of this process get it from
        # the station directly (:meth:`receive_output`), without a trip through zenoh
        self._pub = _reliable_publisher(
            session, output_key(mission.swarm, agent), zenoh.Locality.REMOTE, lockstep
        )
        self._token = session.liveliness().declare_token(alive_key(mission.swarm, agent))
        #: another process subscribes to this output (zenoh's matching status): with none,
        #: the output is neither encoded nor put
        self.heard_remotely = False
        self._matching = self._pub.declare_matching_listener(self._on_matching)
        self._zenoh = zenoh

    def _on_matching(self, status) -> None:
        self.heard_remotely = status.matching

    # ---------------------------------------------------------------- inputs
    def reject(self) -> None:
        """A neighbour or topology sample that did not decode."""
        with self._lock:
            self.rejected += 1

    def _offer(self, out: AgentOutput) -> None:
        """An output on this node's impaired link from ``out.agent`` (inbox lock held)."""
        now, window = self.clock()
        for o in self.impaired[out.agent].offer(out, now, window):
            self._deliver(o, now)

    def _deliver(self, out: AgentOutput, now_s: float) -> None:
        prev = self._outputs.get(out.agent)
        if prev is None or (out.step, out.time_s) >= (prev.step, prev.time_s):
            self._outputs[out.agent] = out
            self._delivered_at[out.agent] = now_s
        else:
            self.rejected_stale += 1  # overtaken: an older output after a newer one

    def release(self, now_s: float) -> None:
        """Deliver the impaired zenoh outputs whose simulated latency has passed."""
        with self._lock:
            for il in self.impaired.values():
                if il.queued:
                    for o in il.due(now_s):
                        self._deliver(o, now_s)

    def receive_topology(self, topo: Topology) -> None:
        """A supervisor decision (from zenoh, or from the station of the same process)."""
        with self._topology_cv:
            if self.topology is None or topo.version > self.topology.version:
                self.topology = topo
            self._topology_cv.notify_all()

    # ---------------------------------------------------------------- the law
    def measured_output(self) -> tuple[float, tuple[float, ...]] | None:
        """``(time_s, y)`` from the vehicle's latest telemetry (None before any)."""
        st = self.link.state.latest
        p, a = st.get("LOCAL_POSITION_NED"), st.get("ATTITUDE")
        if p is None or a is None:
            return None
        return p.time_boot_ms * 1e-3, (p.x, p.y, p.z, a.roll, a.pitch, a.yaw)

    def offset(self, t_mission_s: float, topology: Topology) -> tuple[float, ...]:
        """h_i: changes only with the formation step and the topology, so it is kept."""
        key = (self.mission.formation_index(t_mission_s), topology.version)
        if key != self._offset_key:
            self._offset_key = key
            self._offset = tuple(offsets_for(self.mission, t_mission_s, topology)[self.agent])
        return self._offset

    def publish(
        self, t_mission_s: float, step: int, heartbeat_age_s: float = float("inf")
    ) -> AgentOutput | None:
        """Put this agent's output for ``step`` on zenoh, with its vehicle's health."""
        meas = self.measured_output()
        topo = self.topology
        if meas is None or topo is None:
            return None
        hb = self.link.state.latest.get("HEARTBEAT")
        status, mode = (hb.system_status, hb.custom_mode) if hb is not None else (-1, -1)
        out = AgentOutput(
            self.agent,
            meas[0],
            meas[1],
            self.offset(t_mission_s, topo),
            step,
            heartbeat_age_s,
            status,
            mode,
        )
        if self.heard_remotely:
            self._pub.put(out.encode())
        self.published_step = step
        return out

    def neighbours(self, topology: Topology) -> dict[int, float]:
        """The flying neighbours of this agent in ``topology`` and their weights (kept for the
        topology in force: a decision is frozen, asked for twice a period)."""
        if topology is self._nb_of:
            return self._nb
        flying = {a for a in topology.agents if topology.sigma.get(a, 0.0) > 0}
        nb = {j: w for j, w in topology.neighbours(self.agent).items() if j in flying}
        self._nb_of, self._nb = topology, nb
        return nb

    def _inputs_in(self, step: int, version: int, senders: Iterable[int] = ()) -> bool:
        """Topology ``version`` and the outputs of ``step`` of every flying neighbour and of
        every agent in ``senders`` are in (call with the lock held)."""
        topo = self.topology
        arrived = self.inbox.arrived
        return (
            topo is not None
            and topo.version >= version
            and all(arrived.get(j, -1) >= step for j in self.neighbours(topo))
            and all(arrived.get(j, -1) >= step for j in senders if j != self.agent)
        )

    def wait_topology(self, version: int, timeout_s: float) -> bool:
        """Lockstep: wait until topology ``version`` is in (the offset this node publishes
        depends on it); False after ``timeout_s`` of wall time."""
        import time

        deadline = time.monotonic() + timeout_s
        with self._topology_cv:
            while self.topology is None or self.topology.version < version:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._topology_cv.wait(min(left, 0.05))
            return True

    def wait_ready(
        self, step: int, version: int, timeout_s: float, senders: Iterable[int] = ()
    ) -> bool:
        """Lockstep: wait until :meth:`_inputs_in`; False after ``timeout_s`` of wall time.
        ``senders``: every agent that put an output of ``step`` on zenoh; waiting for all of
        them (not only for the flying neighbours the law needs) means each output meets the
        simulated impairment, and is counted, in the step it was sent, not in whichever step
        zenoh's delivery thread happens to reach it."""
        import time

        senders = tuple(senders)
        deadline = time.monotonic() + timeout_s
        with self._topology_cv:
            while not self._inputs_in(step, version, senders):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._topology_cv.wait(min(left, 0.05))
            return True

    def control(self, t_mission_s: float, reference) -> NodeStep | None:
        """u_i for the coming period from the latest inputs; None before telemetry. (A shard
        runs its nodes' laws as one array step instead: :meth:`inputs`, then
        :class:`~ground_station.analysis.formation_law.FormationBank`.)"""
        inp = self.inputs(t_mission_s, reference)
        if inp is None:
            return None
        y, h, e, sigma = inp
        if sigma <= 0.0:
            return NodeStep(y, h, None, 0.0, tuple(e.tolist()))
        u = self.law.setpoint_from_error(y, e, sigma)
        return NodeStep(y, h, tuple(u.tolist()), sigma, tuple(e.tolist()))

    def inputs(self, t_mission_s: float, reference):
        """What the law of the coming period takes, from the latest inputs: ``(y_i, h_i,
        e_i, sigma_i)``; None before telemetry."""
        got = self.gather(t_mission_s)
        if got is None:
            return None
        y, h, nb, g, sigma = got
        return y, h, self.law.error(y, h, nb, g, reference), sigma

    def gather(self, t_mission_s: float):
        """What e_i is made of, from the latest inputs: ``(y_i, h_i, neighbours, g_i,
        sigma_i)`` (``neighbours[j] = (a_ij, y_j, h_j)``, :meth:`FormationNode.error`); None
        before telemetry. A shard makes the errors of all its nodes in one step
        (:func:`~ground_station.analysis.formation_law.errors`)."""
        meas = self.measured_output()
        now = self.clock()[0]
        self.release(now)
        inbox = self.inbox
        nb: dict[int, tuple[float, tuple, tuple]] = {}
        with self._lock:
            topo = self.topology
            if topo is not None:
                # a neighbour not heard from for NEIGHBOUR_STALE_S counts as absent (its last
                # output would pull this agent towards where that neighbour used to be)
                stale = set()
                for j, w in self.neighbours(topo).items():
                    if j in self.impaired:
                        o, t = self._outputs.get(j), self._delivered_at.get(j)
                    else:
                        o, t = inbox.outputs.get(j), inbox.delivered_at.get(j)
                    if o is None:
                        continue
                    if now - t <= NEIGHBOUR_STALE_S:
                        nb[j] = (w, o.y, o.h)
                    else:
                        stale.add(j)
                self.stale_neighbours = stale
        if meas is None or topo is None:
            return None
        y = meas[1]
        h = self.offset(t_mission_s, topo)
        sigma = topo.sigma.get(self.agent, 0.0)
        g = topo.pinning.get(self.agent, 0.0)
        return y, h, nb, g, sigma

    def reset(self) -> None:
        self.law.reset()

    def close(self) -> None:
        self._matching.undeclare()
        self._pub.undeclare()
        self._token.undeclare()
