"""What a shard tells (:class:`ShardReporting`, a part of
:class:`~ground_station.runtime.shard.Shard`): its :class:`ShardReport` a control period for
the coordinator (health, readiness, records, events, link statistics, clocks, poses, the
times it was not listening), its events, and the clock of the simulated link impairment."""

from __future__ import annotations

import math

from ground_station.runtime.shard_vehicles import _tilts, health_report
from ground_station.runtime.station import ACTUATOR_STREAM_S, Stage
from tiltswarm.swarm_keys import ShardReport

#: Link statistics go into the report this often [s of ground-station time].
LINKS_REPORT_S = 1.0


class ShardReporting:
    """The shard's report and events (module doc)."""

    def report(self, step: int = -1) -> ShardReport:
        """What happened since the last report (:class:`ShardReport`)."""
        now = self.now_s
        health = health_report(self.seq, now)
        links = rejected = None
        if now - self._last_links_report >= LINKS_REPORT_S or self.stage is Stage.DONE:
            self._last_links_report = now
            links, rejected = self.link_stats(), self.rejected()
        self._report_seq += 1
        records, self._records = self._records, []
        events, self._new_events = self._new_events, []
        clock = {}
        for a, lk in self.links.items():
            c = lk.state.clock
            clock[a] = [c.factor, c.recent]
        deaf, self._deaf_new = self._deaf_new, []
        poses = None
        if self.stage is not Stage.FORMATION and now - self._last_poses >= ACTUATOR_STREAM_S:
            self._last_poses = now
            poses = self.poses()
        return ShardReport(
            self.name,
            self.mission.swarm,
            self.mission.name,
            self.hash,
            tuple(self.local),
            self._report_seq,
            self.stage.value,
            now,
            step,
            configured=self.stage not in (Stage.CONNECT, Stage.CONFIGURE),
            # (read in the take-off only: the formation has begun once every shard held)
            holding=self.stage is Stage.FORMATION
            or (self.stage is Stage.TAKEOFF and self._holding()),
            landed=self.stage is Stage.DONE or (self.stage is Stage.LAND and not self._flying()),
            error=self.failure,
            health=health,
            records=records,
            events=events,
            injected=dict(self.injected),
            links=links,
            rejected=rejected,
            clock=clock,
            poses=poses,
            deaf=[[round(now - t0, 6), round(now - t1, 6)] for t0, t1 in deaf],
        )

    def poses(self) -> dict[int, list[float]]:
        """Each vehicle's pose and tilts as last streamed (:class:`ShardReport` ``poses``)."""
        out = {}
        for a, lk in self.links.items():
            latest = lk.state.latest
            p, att = latest.get("LOCAL_POSITION_NED"), latest.get("ATTITUDE")
            if p is None or att is None:
                continue
            out[a] = [p.x, p.y, p.z, att.roll, att.pitch, att.yaw, *(_tilts(lk) or ())]
        return out

    def link_clock(self) -> tuple[float, float]:
        """Clock of the simulated link impairment: (ground-station time for latency,
        mission time for blackouts and partitions)."""
        return self.now_s, self.t_mission_s

    def link_stats(self) -> dict[str, dict]:
        """Per impaired link: what the impairment did (tiltswarm.impair.ImpairStats)."""
        links = [il for lk in self.links.values() for il in (lk.link.impair_rx, lk.link.impair_tx)]
        links += [il for n in self.nodes.values() for il in n.impaired.values()]
        return dict(sorted((il.name, il.stats.to_dict()) for il in links if il is not None))

    def rejected(self) -> dict[str, dict[str, int]]:
        """Per agent: inputs this shard refused (cumulative), by reason."""
        out = {}
        for a, lk in self.links.items():
            node = self.nodes.get(a)
            out[str(a)] = {
                "mavlink_bad_frames": lk.link.stats.bad_frames,
                "mavlink_bad_signature": lk.link.stats.bad_signature,
                "telemetry_out_of_order": lk.state.out_of_order,
                "zenoh_undecodable": node.rejected if node else 0,
                "zenoh_overtaken": node.rejected_stale if node else 0,
            }
        return out

    def vehicle_factors(self) -> dict[int, float | None]:
        """Each vehicle's achieved clock factor."""
        return {a: lk.state.clock.factor for a, lk in self.links.items()}

    def vehicle_recent_factors(self) -> list[float]:
        return [f for lk in self.links.values() if (f := lk.state.clock.recent) is not None]

    def _event(self, kind: str, text: str, agent: int | None = None, forward: bool = True) -> None:
        """An event of this shard; ``forward``: also for the coordinator (the mission's log)."""
        tm = None if self.t0_s is None else round(self.now_s - self.t0_s, 4)
        rec = {
            "t_s": round(self.now_s, 4),
            "t_mission_s": tm,
            "kind": kind,
            "agent": agent,
            "text": text,
        }
        self.events.append(rec)
        if forward:
            self._new_events.append(rec)

    def note_deaf(self, t0_s: float, t1_s: float, wall_s: float = 0.0) -> None:
        """Realtime: the shard did not look at its vehicles' sockets from ``t0_s`` to ``t1_s``
        (ground-station time; ``wall_s`` of wall time; the driver measures it): the supervisor
        is told with the next report, and does not count the silence then against a vehicle;
        nor does the shard count the coordinator's silence then against the coordinator."""
        self.stalls.append((t0_s, t1_s))
        self._deaf_new.append((t0_s, t1_s))
        if math.isfinite(self._state_wall):
            self._state_wall = min(self.wall(), self._state_wall + wall_s)

    def clock_event(self, agent: int, text: str) -> None:
        """The lockstep clock gave up on vehicle ``agent`` (its driver says why)."""
        self._event("clock", text, agent)
