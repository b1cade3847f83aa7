"""What the mission's coordinator writes and answers (:class:`MissionRecord`, a part of
:class:`~ground_station.runtime.coordinator.Coordinator`): its events, the topology it
publishes and logs, the link statistics, and the figures the summary and the live display read
across the shards (links, refused inputs, the vehicles' clocks, the formation offsets)."""

from __future__ import annotations

from ground_station.mission import offsets_for
from tiltswarm.swarm_keys import Topology


class MissionRecord:
    """The coordinator's record and its read-outs (module doc)."""

    def _ns(self) -> int:
        return max(0, round(self.now_s * 1e9))

    def _event(
        self,
        kind: str,
        text: str,
        agent: int | None = None,
        t_mission_s: float | None = None,
        t_s: float | None = None,
    ) -> None:
        if t_s is None:
            t_s = round(self.now_s, 4)
            t_mission_s = None if self.t0_s is None else round(self.now_s - self.t0_s, 4)
        rec = {"t_s": t_s, "t_mission_s": t_mission_s, "kind": kind, "agent": agent, "text": text}
        self.events.append(rec)
        if self._log is not None:
            self._log.write(
                "/gs/events",
                max(0, round(t_s * 1e9)),
                {
                    "t_mission_s": t_mission_s if t_mission_s is not None else -1.0,
                    "kind": kind,
                    "agent": agent,
                    "text": text,
                },
            )
            self._scene.event(max(0, round(t_s * 1e9)), kind, agent, text)

    def _publish_topology(self, topo: Topology) -> None:
        self._topology = topo
        self._topo_pub.put(topo.encode())
        self._last_topology_put = self.now_s
        if self._log is not None:
            self._log.write("/gs/topology", self._ns(), topo.to_dict())
            self._scene.topology(topo)

    def _log_links(self) -> None:
        self._last_links_log = self.now_s
        stats = self.link_stats()
        self._log.write("/gs/links", self._ns(), {"links": stats, "rejected": self.rejected()})
        self._scene.links(stats)

    @property
    def topology(self) -> Topology:
        return self._topology

    def topology_now(self) -> Topology:
        return self._topology

    def offsets_now(self) -> dict[int, tuple[float, ...]]:
        return offsets_for(self.mission, max(0.0, self.t_mission_s), self._topology)

    def link_stats(self) -> dict[str, dict]:
        out: dict[str, dict] = {}
        for info in self.shards.values():
            out.update(info.links)
        return dict(sorted(out.items()))

    def rejected(self) -> dict[str, dict[str, int]]:
        out: dict[str, dict] = {}
        for info in self.shards.values():
            out.update(info.rejected)
        return dict(sorted(out.items(), key=lambda kv: int(kv[0])))

    def vehicle_factors(self) -> dict[int, float | None]:
        out = {}
        for info in self.shards.values():
            for a, (factor, _recent) in info.clock.items():
                out[int(a)] = factor
        return dict(sorted(out.items()))

    def vehicle_recent_factors(self) -> list[float]:
        return [
            recent
            for info in self.shards.values()
            for _factor, recent in info.clock.values()
            if recent is not None
        ]

    @property
    def links(self) -> dict:
        """The agents' vehicles (the live display counts them)."""
        return dict.fromkeys(self.mission.sysids)
