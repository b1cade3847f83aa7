"""The supervisor: the decision-making unit of paper Section 6.2, pure (no sockets).

Consumes (from the ground station that owns it): each agent's MAVLink HEARTBEAT (arrival time
on the ground-station clock, ``system_status``, ``custom_mode``), the arrival time of any other
message from its vehicle, and the zenoh liveliness of its formation node.
Publishes: :class:`~tiltswarm.swarm_keys.Topology` decisions (the caller puts them on
``S/supervisor/topology``) and an event list with the reason of every decision.

An agent is *lost* when any of these holds (the first one found is the reason):

- the link silent - no HEARTBEAT nor any other message - for ``missed_heartbeats /
  heartbeat_rate_hz`` seconds (the mission's window: a random loss of a few heartbeats on a
  lossy link is not a loss while the telemetry streams get through);
- no HEARTBEAT (which carries the status) for three windows while other messages arrive;
- its vehicle reports ``system_status`` EMERGENCY (hardware fault) or CRITICAL (a failsafe);
- its node's liveliness token is gone;
- its vehicle left OFFBOARD (it is not flying the formation law any more).

On a loss: ``sigma_i = 0`` at once (Proposition 1: the agent is open-loop and drops out), then
a new topology over the healthy agents from :func:`ground_station.reconfigure.reconfigure` -
connected, pinned, re-checked by the design's sigma* gate before it is applied. If the gate
refuses, every healthy agent is pinned and the gate asked again; if it still refuses, the
sigma_i = 0 topology stays and the refusal is logged. An agent whose vehicle again beats,
reports ACTIVE, flies OFFBOARD and whose node is alive, for one whole heartbeat window,
rejoins; its edges and pinning come back from the mission graph.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from ground_station.mission import Mission
from ground_station.reconfigure import reconfigure, respaced_offsets
from tiltswarm.swarm_keys import Topology

MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 4, 5, 6
MODE_OFFBOARD = 3
#: Telemetry that keeps coming while the HEARTBEATs (with the vehicle's status) do not: lost
#: after this many windows.
HEARTBEAT_WINDOWS = 3


@dataclass
class AgentHealth:
    agent: int
    last_heartbeat_s: float = -math.inf
    last_heard_s: float = -math.inf
    system_status: int | None = None
    mode: int | None = None
    alive: bool = True
    lost: bool = False
    reason: str = ""
    ok_since_s: float | None = None


@dataclass(frozen=True)
class Event:
    t_s: float
    kind: str  # "lost" | "rejoined" | "topology" | "refused"
    agent: int | None
    reason: str


@dataclass
class Loss:
    agent: int
    t_last_heard_s: float
    t_detected_s: float
    reason: str
    t_rejoined_s: float | None = None


@dataclass
class Supervisor:
    """Health of every mission agent and the topology in force (module doc).

    ``stable(topology) -> bool`` is the sigma* re-check (:meth:`Design.check`).
    """

    mission: Mission
    sigma: float
    stable: Callable[[Topology], bool] | None = None
    health: dict[int, AgentHealth] = field(default_factory=dict)
    events: list[Event] = field(default_factory=list)
    losses: list[Loss] = field(default_factory=list)

    def __post_init__(self) -> None:
        m = self.mission
        for a in m.sysids:
            self.health.setdefault(a, AgentHealth(a))
        self.topology = Topology(
            0,
            tuple(m.sysids),
            tuple(m.edges),
            {a: m.pinning.get(a, 0.0) for a in m.sysids},
            dict.fromkeys(m.sysids, self.sigma),
            "mission graph",
        )

    # ---------------------------------------------------------------- observations
    def heartbeat(self, agent: int, now_s: float, system_status: int, mode: int) -> None:
        h = self.health.get(agent)
        if h is None:
            return
        h.last_heartbeat_s = h.last_heard_s = now_s
        h.system_status, h.mode = int(system_status), int(mode)

    def heard(self, agent: int, now_s: float) -> None:
        h = self.health.get(agent)
        if h is not None:
            h.last_heard_s = max(h.last_heard_s, now_s)

    def liveliness(self, agent: int, alive: bool) -> None:
        h = self.health.get(agent)
        if h is not None:
            h.alive = alive

    # ---------------------------------------------------------------- decisions
    @property
    def healthy(self) -> list[int]:
        return [a for a in self.mission.sysids if not self.health[a].lost]

    def _fault(self, h: AgentHealth, now_s: float) -> str | None:
        window = self.mission.heartbeat_window_s
        if now_s - h.last_heard_s > window:
            since = now_s - h.last_heard_s
            return f"link silent: nothing for {since:.2f} s (window {window:.2f} s)"
        if now_s - h.last_heartbeat_s > HEARTBEAT_WINDOWS * window:
            since = now_s - h.last_heartbeat_s
            return f"heartbeat: none for {since:.2f} s while other messages arrive"
        if h.system_status == MAV_STATE_EMERGENCY:
            return "vehicle EMERGENCY (hardware fault)"
        if h.system_status == MAV_STATE_CRITICAL:
            return "vehicle CRITICAL (failsafe)"
        if not h.alive:
            return "liveliness: formation node gone"
        if h.mode != MODE_OFFBOARD:
            return f"vehicle left OFFBOARD (mode {h.mode})"
        return None

    def update(self, now_s: float) -> list[Topology]:
        """Check every agent at ``now_s``; returns the topologies decided (in order)."""
        lost_now, back_now = [], []
        for a in self.mission.sysids:
            h = self.health[a]
            why = self._fault(h, now_s)
            if not h.lost and why is not None:
                h.lost, h.reason, h.ok_since_s = True, why, None
                lost_now.append(a)
                self.losses.append(Loss(a, h.last_heard_s, now_s, why))
                self.events.append(Event(now_s, "lost", a, why))
            elif h.lost and why is None:
                if h.ok_since_s is None:
                    h.ok_since_s = now_s
                if now_s - h.ok_since_s >= self.mission.heartbeat_window_s:
                    h.lost, h.reason = False, ""
                    back_now.append(a)
                    for loss in reversed(self.losses):
                        if loss.agent == a and loss.t_rejoined_s is None:
                            loss.t_rejoined_s = now_s
                            break
                    self.events.append(Event(now_s, "rejoined", a, "healthy for one window"))
            elif h.lost:
                h.ok_since_s = None
        out: list[Topology] = []
        if lost_now:
            t = self.topology
            sig = {a: (0.0 if a in lost_now else s) for a, s in t.sigma.items()}
            names = ", ".join(str(a) for a in lost_now)
            out.append(
                self._decide(
                    Topology(
                        t.version + 1,
                        t.agents,
                        t.edges,
                        t.pinning,
                        sig,
                        f"agent {names} lost: sigma = 0",
                    ),
                    now_s,
                )
            )
        if lost_now or back_now:
            what = (f"lost {lost_now}" if lost_now else "") + (
                f" rejoined {back_now}" if back_now else ""
            )
            new = self._reconfigured(now_s, what.strip())
            if new is not None:
                out.append(new)
        return out

    def _decide(self, topo: Topology, now_s: float) -> Topology:
        self.topology = topo
        self.events.append(Event(now_s, "topology", None, f"v{topo.version}: {topo.reason}"))
        return topo

    def _reconfigured(self, now_s: float, what: str) -> Topology | None:
        m, healthy = self.mission, self.healthy
        if not healthy:
            self.events.append(Event(now_s, "refused", None, "no healthy agent left"))
            return None
        version = self.topology.version + 1
        for attempt, pins in enumerate((m.pinning, dict.fromkeys(healthy, 1.0))):
            try:
                r = reconfigure(
                    version,
                    m.sysids,
                    m.edges,
                    pins,
                    self.sigma,
                    healthy,
                    m.offsets_at(0.0),
                    self.stable,
                    what,
                )
            except ValueError as exc:
                self.events.append(Event(now_s, "refused", None, f"{exc}"))
                continue
            extra = []
            if r.added_edges:
                extra.append(f"edges added {r.added_edges}")
            if r.new_pinned is not None:
                extra.append(f"agent {r.new_pinned} pinned")
            if attempt:
                extra.append("every healthy agent pinned")
            reason = f"{what}: graph over {healthy}" + (f" ({'; '.join(extra)})" if extra else "")
            t = r.topology
            return self._decide(
                Topology(t.version, t.agents, t.edges, t.pinning, t.sigma, reason), now_s
            )
        return None


def offsets_for(mission: Mission, t_s: float, topology: Topology) -> dict[int, tuple[float, ...]]:
    """Formation offsets at mission time ``t_s`` for the agents the topology flies (sigma > 0):
    the mission's own offsets when every agent flies, else re-spaced (reconfigure module)."""
    template = mission.offsets_at(t_s)
    flying = [a for a in topology.agents if topology.sigma.get(a, 0.0) > 0]
    if len(flying) == len(mission.sysids) or not flying:
        return dict(template)
    out = dict(template)
    out.update(respaced_offsets(flying, template))
    return out
