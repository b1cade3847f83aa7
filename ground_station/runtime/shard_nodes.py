"""A shard's formation nodes (:class:`NodeSchedule`, a part of
:class:`~ground_station.runtime.shard.Shard`): the outputs of other processes' agents taken in
(under lockstep, at the step they belong to), each node's output published and its law run
with the setpoint sent, the formation's faults and the hold when the coordinator is silent.
The drivers call the nodes: every period under lockstep, on each new telemetry sample in
realtime."""

from __future__ import annotations

import math

from ground_station.analysis.formation_law import errors
from ground_station.runtime.node import NodeStep
from ground_station.runtime.shard_vehicles import _tilts
from ground_station.runtime.station import MODE_LAND, MODE_OFFBOARD, NEIGHBOUR_WAIT_S, Sample, Stage
from tiltswarm.swarm_keys import AgentOutput, MissionState, PayloadError, agent_of_key


class NodeSchedule:
    """The shard's nodes, period by period (module doc)."""

    def _on_output(self, sample) -> None:
        """An output another process published: for every local node."""
        try:
            out = AgentOutput.decode(sample.payload.to_bytes())
            if agent_of_key(str(sample.key_expr)) != out.agent:
                raise PayloadError("agent id in the payload differs from the key")
        except PayloadError:
            for node in self.nodes.values():
                node.reject()
            return
        if out.agent in self.nodes:
            return  # another process claims one of our agents: the coordinator refuses it
        if self.lockstep:
            with self.inbox.cond:
                if out.step > self._step:  # a step we have not begun: deliver it then
                    self._early.append(out)
                    return
        self.inbox.receive(out)

    def begin_step(self, state: MissionState) -> None:
        """Lockstep: step ``state.step`` begins at its granted time: the outputs of other
        processes that came early are delivered now, then the coordinator's word is taken."""
        self.now_s = state.time_s
        with self.inbox.cond:
            self._step = state.step
            early = [o for o in self._early if o.step <= state.step]
            self._early = [o for o in self._early if o.step > state.step]
        for out in early:
            self.inbox.receive(out)
        self.follow(state)

    def _formation(self) -> None:
        """The shard-wide part of a formation period: the faults of its agents. The nodes run in
        :meth:`node_publish` / :meth:`node_control` (called by the driver: every period under
        lockstep, on each new telemetry sample in realtime)."""
        tm = self.t_mission_s
        while self._faults and self._faults[0].t_s <= tm + 1e-9:
            self._inject(self._faults.pop(0))
        if self.orphaned:
            for a, lk in self.links.items():  # hold where they are, until the failsafe
                s = self.seq[a]
                if s.hold_setpoint is None:
                    p, att = (
                        lk.state.latest.get("LOCAL_POSITION_NED"),
                        lk.state.latest.get("ATTITUDE"),
                    )
                    if p is None or att is None:
                        continue
                    s.hold_setpoint = (p.x, p.y, p.z, 0.0, 0.0, att.yaw)
                if lk.armed and lk.mode == MODE_OFFBOARD:
                    lk.setpoint(*s.hold_setpoint)

    @property
    def flying_formation(self) -> bool:
        return self.stage is Stage.FORMATION and not self.orphaned

    def new_telemetry(self, a: int) -> bool:
        """A LOCAL_POSITION_NED of vehicle ``a`` newer than the last one the law ran on
        (marks it as used)."""
        p = self.links[a].state.latest.get("LOCAL_POSITION_NED")
        s = self.seq[a]
        if p is None or p.time_boot_ms == s.law_stamp_ms:
            return False
        s.law_stamp_ms = p.time_boot_ms
        return True

    def node_publish(self, a: int, step: int) -> None:
        """Node ``a`` puts its output (with its vehicle's health) on zenoh."""
        s = self.seq[a]
        age = self.now_s - s.last_heartbeat_s if s.heartbeats_seen else math.inf
        node = self.nodes[a]
        if self.lockstep and self.state is not None:  # another shard waits for it
            node.heard_remotely = node.heard_remotely or any(
                j not in self.nodes for j in self.state.senders
            )
        out = node.publish(self.t_mission_s, step, age)
        if out is not None:
            self.inbox.receive(out)

    def node_wait(self, step: int) -> None:
        """Lockstep: wait until every local node holds its neighbours' outputs of ``step``,
        and every output put at ``step`` - here and by the other shards (the coordinator's
        ``senders``) - has reached every node (then no zenoh delivery is left to land in a
        later step)."""
        version = self.topology_version
        sent = [a for a, node in self.nodes.items() if node.published_step == step]
        if self.state is not None:
            sent += [j for j in self.state.senders if j not in self.nodes]
        for a, node in self.nodes.items():
            if not node.wait_ready(step, version, NEIGHBOUR_WAIT_S, sent):
                self._event("warning", f"node {a}: neighbour outputs of step {step} late", a)

    def node_control(self, a: int) -> None:
        """Node ``a``'s law and its setpoint (:meth:`node_control_all`)."""
        self.node_control_all([a])

    def node_control_all(self, agents) -> None:
        """The laws of the nodes ``agents`` - one array step for all of them
        (:class:`~ground_station.analysis.formation_law.FormationBank`) - and each one's
        setpoint to its vehicle, stamped with the telemetry time it was computed from (the
        vehicle's log then shows the end-to-end latency)."""
        tm = self.t_mission_s
        r = self.mission.reference_at(tm)
        taken = []
        for a in agents:
            node = self.nodes[a]
            was_flying = node.topology is not None and node.topology.sigma.get(a, 0.0) > 0
            taken.append([a, was_flying, node.gather(tm)])
        got = [t for t in taken if t[2] is not None]
        if got:  # every node's e_i in one step (formation_law.errors)
            E = errors(*([t[2][k] for t in got] for k in (0, 1, 2, 3)), r)
            for t, e in zip(got, E, strict=True):
                y, h, _nb, _g, sigma = t[2]
                t[2] = (y, h, e, sigma)
        law = [(a, inp) for a, _, inp in taken if inp is not None and inp[3] > 0.0]
        u = {}
        if law:
            rows = [self._bank_row[a] for a, _ in law]
            ys, es, sigmas = ([inp[k] for _, inp in law] for k in (0, 2, 3))
            U = self.bank.setpoints_from_errors(rows, ys, es, sigmas)
            u = {a: tuple(U[k].tolist()) for k, (a, _) in enumerate(law)}
        for a, was_flying, inp in taken:
            if inp is None:
                res = None
            else:
                y, h, e, sigma = inp
                res = NodeStep(y, h, u.get(a), sigma if a in u else 0.0, tuple(e))
            self._node_sent(a, r, tm, was_flying, res)

    def _node_sent(self, a: int, r, tm: float, was_flying: bool, res: NodeStep | None) -> None:
        """What node ``a``'s law gave (``res``; None: no telemetry yet): its events, its
        setpoint (or the hold of an excluded vehicle) and its record."""
        node, lk, s = self.nodes[a], self.links[a], self.seq[a]
        if node.stale_neighbours != s.stale:
            gone, back = node.stale_neighbours - s.stale, s.stale - node.stale_neighbours
            if gone:
                self._event("stale", f"node {a}: no output from {sorted(gone)}: left out", a)
            if back:
                self._event("fresh", f"node {a}: outputs from {sorted(back)} again", a)
            s.stale = set(node.stale_neighbours)
        if res is None:
            return
        flying = res.sigma > 0
        if flying and not was_flying:
            node.reset()
        hb = lk.state.latest.get("HEARTBEAT")
        emergency = hb is not None and hb.system_status == 6
        stamp = lk.state.latest["LOCAL_POSITION_NED"].time_boot_ms
        if res.u is not None and not emergency:
            lk.setpoint(*res.u, time_boot_ms=stamp)
            s.hold_setpoint = None
            if lk.mode != MODE_OFFBOARD and lk.armed and self._due(a):
                lk.set_mode_async(MODE_OFFBOARD)
        elif not flying and lk.armed and not emergency and lk.mode != MODE_LAND and hb:
            # excluded but reachable (or the whole formation held by the supervisor): hold
            # where it is, level, and ask to fly the law again
            if s.hold_setpoint is None:
                s.hold_setpoint = (*res.y[:3], 0.0, 0.0, res.y[5])
            lk.setpoint(*s.hold_setpoint, time_boot_ms=stamp)
            if lk.mode != MODE_OFFBOARD and self._due(a):
                lk.set_mode_async(MODE_OFFBOARD)
        slot = [ri + hi for ri, hi in zip(r, res.h, strict=True)]
        err = math.dist(res.y[:3], slot[:3])
        self.samples.append(Sample(tm, a, err, flying))
        self._records.append(
            {
                "agent": a,
                "t_s": self.now_s,
                "t_mission_s": tm,
                "y": list(res.y),
                "h": list(res.h),
                "slot": slot,
                "e": list(res.e),
                "u": None if res.u is None else list(res.u),
                "sigma": res.sigma,
                "err_m": err,
                "flying": flying,
                "tilt_rad": _tilts(lk),
            }
        )

    @property
    def topology_version(self) -> int:
        return max((n.topology.version for n in self.nodes.values() if n.topology), default=-1)

    def topology_now(self):
        return next((n.topology for n in self.nodes.values() if n.topology), None)
