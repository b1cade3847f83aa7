"""What reaches the mission's coordinator (:class:`ReportIntake`, a part of
:class:`~ground_station.runtime.coordinator.Coordinator`): the shards' reports - admitted when
they fly this mission and claim agents no other shard claims, then their health to the
supervisor and their records and events to the log, in (time, agent) order - the nodes'
liveliness, the other coordinators of the swarm, and the times a station was not listening.
What it knows of each shard is a :class:`ShardInfo`."""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field

from ground_station.runtime.station import Sample
from ground_station.runtime.supervisor import Supervisor
from ground_station.summary import attitude_error
from tiltswarm.swarm_keys import PayloadError, ShardReport, agent_of_key, coordinator_key

#: How long a coordinator looks for another one of its swarm before it starts [s].
PEER_LOOKUP_S = 0.5


@dataclass
class FormationSample(Sample):
    """A :class:`Sample` with the attitude error to the slot (roll, pitch, yaw) [rad]."""

    att_err_rad: tuple[float, float, float] | None = None


@dataclass
class ShardInfo:
    """What the coordinator knows of one shard (its latest report)."""

    name: str
    agents: tuple[int, ...] = ()
    stage: str = ""
    configured: bool = False
    holding: bool = False
    landed: bool = False
    error: str | None = None
    last_wall: float = -math.inf
    step: int = -1
    links: dict = field(default_factory=dict)
    rejected: dict = field(default_factory=dict)
    clock: dict = field(default_factory=dict)
    heartbeats: dict[int, int] = field(default_factory=dict)
    refused: str | None = None
    silent: bool = False


def apply_health(sup: Supervisor, seen: dict[int, int], agents, health, now_s: float) -> None:
    """A shard's health report (agent -> :class:`AgentHealthReport`) to the supervisor at
    ``now_s``: a HEARTBEAT not seen before (``seen``: agent -> HEARTBEATs counted so far) at
    its arrival time, and the last time the agent was heard from."""
    for a, h in (health or {}).items():
        if a not in agents:
            continue
        if h.heartbeats != seen.get(a, 0) and h.heartbeat_age_s is not None:
            seen[a] = h.heartbeats
            sup.heartbeat(a, now_s - h.heartbeat_age_s, h.system_status, h.mode)
        if h.heard_age_s is not None:
            sup.heard(a, now_s - h.heard_age_s)


def coordinators_seen(session, swarm: str = "*") -> list[tuple[str, str]]:
    """``(swarm, zenoh id)`` of every coordinator token (of ``swarm``, or of any) this
    session sees now."""
    out = []
    for r in session.liveliness().get(coordinator_key(swarm, "*"), timeout=PEER_LOOKUP_S):
        with contextlib.suppress(Exception):  # an error reply: no token
            key = str(r.ok.key_expr)
            out.append((key.split("/", 1)[0], key.rsplit("/", 1)[1]))
    return sorted(out)


class ReportIntake:
    """The coordinator's intake (module doc)."""

    def _other_coordinators(self, swarm: str) -> list[str]:
        """The zenoh ids of the coordinators of ``swarm`` this session sees now."""
        return [z for w, z in coordinators_seen(self.session, swarm) if z != self.zid]

    def _on_matching(self, status) -> None:
        self.state_heard = status.matching

    def _on_coordinator(self, sample) -> None:
        import zenoh

        zid = str(sample.key_expr).rsplit("/", 1)[1]
        if zid == self.zid:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.rivals.add(zid)
        else:
            self.rivals.discard(zid)

    def _on_alive(self, sample) -> None:
        try:
            agent = agent_of_key(str(sample.key_expr))
        except PayloadError:
            return
        import zenoh

        alive = sample.kind == zenoh.SampleKind.PUT
        if alive:
            self.tokens_seen.add(agent)
        if self.supervisor is not None:
            self.supervisor.liveliness(agent, alive)

    def _on_report(self, sample) -> None:
        try:
            r = ShardReport.decode(sample.payload.to_bytes())
        except PayloadError as exc:
            self._event("refused", f"a shard report that does not decode: {exc}")
            return
        with self._cv:
            self._inq.append(r)
            self._reported[r.shard] = max(self._reported.get(r.shard, -2), r.step)
            self._cv.notify_all()

    def take_remote(self) -> list[ShardReport]:
        """The reports of other processes that arrived since the last call."""
        out = []
        while self._inq:
            out.append(self._inq.popleft())
        return out

    def wait_reports(self, names, step: int, timeout_s: float) -> list[str]:
        """Lockstep: wait until every shard in ``names`` reported ``step``; the late ones."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                late = [n for n in names if self._reported.get(n, -2) < step]
                left = deadline - time.monotonic()
                if not late or left <= 0:
                    return late
                self._cv.wait(min(left, 0.05))

    def absorb(self, reports: list[ShardReport], now_s: float) -> None:
        """The reports of one round (any order) at ground-station time ``now_s``: health to
        the supervisor, the formation record and the events to the log, in (time, agent)
        order."""
        self.now_s = now_s
        records, events = [], []
        for r in sorted(reports, key=lambda r: (r.shard, r.seq)):
            if not self._admit(r):
                continue
            info = self.shards[r.shard]
            info.last_wall = self.wall()
            if info.silent:
                info.silent = False
                self._event("shard", f"shard {r.shard} reports again")
            info.stage, info.step = r.stage, r.step
            info.configured, info.holding, info.landed = r.configured, r.holding, r.landed
            if r.error and not info.error:
                info.error = r.error
            if r.links is not None:
                info.links, info.rejected = r.links, r.rejected or {}
            info.clock = r.clock or {}
            for a, t in (r.injected or {}).items():
                self.injected.setdefault(a, t)
            for a0, a1 in r.deaf or ():
                self._deaf(now_s - a0, now_s - a1, info.agents, r.shard)
            if self.supervisor is not None:
                apply_health(self.supervisor, info.heartbeats, info.agents, r.health, now_s)
            records.extend(r.records or ())
            events.extend(r.events or ())
            if self._scene is not None:
                for a, pose in sorted((r.poses or {}).items()):
                    if a in info.agents:
                        self._scene.pose(a, pose, now_s)
        records.sort(key=lambda d: (d["t_s"], d["agent"]))
        for d in records:
            self._record(d)
        for ev in sorted(events, key=lambda e: (e["t_s"], e["agent"] or 0)):
            self._event(ev["kind"], ev["text"], ev["agent"], ev.get("t_mission_s"), ev["t_s"])

    def _admit(self, r: ShardReport) -> bool:
        """A report of this mission from a shard whose agents no other shard claims."""
        info = self.shards.get(r.shard)
        if info is not None and info.refused:
            return False
        why = None
        if r.swarm != self.mission.swarm:
            why = f"swarm {r.swarm!r}, the coordinator's is {self.mission.swarm!r}"
        elif r.mission_hash != self.hash:
            why = (
                f"it flies mission {r.mission!r} ({r.mission_hash}), the coordinator "
                f"{self.mission.name!r} ({self.hash})"
            )
        if info is None:
            info = self.shards[r.shard] = ShardInfo(r.shard, tuple(r.agents))
            if why is None:
                self._event("shard", f"shard {r.shard} joined: agents {list(r.agents)}")
        if why is not None:
            info.refused = why
            self._event("refused", f"shard {r.shard} refused: {why}")
            return False
        return True

    def _record(self, d: dict) -> None:
        a, tm = d["agent"], d["t_mission_s"]
        y, slot = d.get("y"), d.get("slot")
        att = attitude_error(y, slot) if y is not None and slot is not None else None
        self.samples.append(FormationSample(tm, a, d["err_m"], d["flying"], att))
        if self.supervisor is not None and y is not None and slot is not None:
            self.supervisor.formation_error(
                a, tm, [y[k] - slot[k] for k in range(3)], d["flying"], -y[2]
            )
        if self._log is None:
            return
        self._scene.record(d, self.now_s)
        t = self.t0_s + tm if self.t0_s is not None else d["t_s"]
        rec = {k: v for k, v in d.items() if k not in ("agent", "t_s")}
        self._log.write(f"/gs/agent{a}", max(0, round(t * 1e9)), rec)

    def note_deaf(self, t0_s: float, t1_s: float, wall_s: float = 0.0) -> None:
        """Realtime: this process's loop did not run from ``t0_s`` to ``t1_s`` (ground-station
        time; ``wall_s`` of wall time): no report was taken, for any agent (a coordinator
        without a local shard); a shard's silence then does not count against it."""
        self._deaf(t0_s, t1_s, None, self.name)
        now = self.wall()
        for info in self.shards.values():
            if math.isfinite(info.last_wall):
                info.last_wall = min(now, info.last_wall + wall_s)

    def _deaf(self, t0_s: float, t1_s: float, agents, where: str) -> None:
        """A station did not listen (for ``agents``; None: all): the supervisor leaves the
        silence out, and a pause of a heartbeat window or more is an event of its own."""
        if self.supervisor is not None:
            self.supervisor.deaf(t0_s, t1_s, agents)
        ms = (t1_s - t0_s) * 1e3
        tm = None if self.t0_s is None else round(t0_s - self.t0_s, 4)
        self.stalls.append(
            {"t_s": round(t0_s, 4), "t_mission_s": tm, "ms": round(ms, 1), "shard": where}
        )
        if t1_s - t0_s >= self.mission.heartbeat_window_s:
            whose = (
                " (coordinator)"
                if where == self.name
                else (f" (shard {where})" if len(self.shards) > 1 else "")
            )
            self._event("stall", f"station stalled {ms:.0f} ms{whose}: loss checks deferred")

    def shard_dead(self, name: str, why: str) -> None:
        """Lockstep: a shard that did not acknowledge a step: the clock goes on without it."""
        info = self.shards.get(name)
        if info is not None and not info.silent:
            info.silent = True
            self._event("clock", f"shard {name} (agents {list(info.agents)}): {why}")

    def _live_shards(self) -> list[ShardInfo]:
        return [s for s in self.shards.values() if not s.refused]

    def _claims(self) -> dict[int, list[str]]:
        claims: dict[int, list[str]] = {}
        for info in self._live_shards():
            for a in info.agents:
                claims.setdefault(a, []).append(info.name)
        return claims

    def _shard_error(self) -> str | None:
        return next((s.error for s in self._live_shards() if s.error), None)
