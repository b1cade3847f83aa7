"""A ground-station shard: the vehicle links and formation nodes of some of the mission's
agents (all of them, in a single process), following the mission's coordinator.

Consumes: MAVLink telemetry of its vehicles (one :class:`VehicleLink` each), the zenoh outputs
of the agents other processes run, and the coordinator's :class:`MissionState` (stage, mission
clock, topology; from :mod:`ground_station.runtime.coordinator`, in-process or over zenoh).
Publishes: setpoints and commands to its vehicles, its agents' outputs and liveliness tokens,
and a :class:`ShardReport` a control period (its vehicles' health and readiness, the formation
record, its events) for the coordinator, which decides and logs for the whole mission.

A shard sequences its own vehicles (:mod:`ground_station.runtime.station`): it connects them and
sets their streams on its own, arms and takes off when the coordinator says (every shard ready),
flies the formation from the coordinator's mission time t = 0, lands when it says. Without a
coordinator it keeps its vehicles on the ground and says so; if the coordinator goes silent in
flight (realtime) its vehicles hold where they are for :data:`COORDINATOR_HOLD_S`, then land.

:meth:`Shard.tick` is one control period at ground-station time ``now_s`` (simulation seconds:
the granted time under lockstep, the elapsed wall time scaled by the speed-up otherwise).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from ground_station.design.gate import Design
from ground_station.mission import Fault, Mission, mission_hash
from ground_station.runtime.node import AgentNode, Inbox, controller_tf
from ground_station.runtime.station import (
    ACTUATOR_STREAM_S,
    ALT_TOLERANCE_M,
    CONFIGURE_RETRY_S,
    CONFIGURE_TIMEOUT_S,
    FAULT_UNITS,
    GCS_HEARTBEAT_S,
    MODE_HOLD,
    MODE_LAND,
    MODE_OFFBOARD,
    MODE_TAKEOFF,
    NEIGHBOUR_WAIT_S,
    RETRY_S,
    TAKEOFF_TIMEOUT_S,
    Sample,
    Stage,
    StartError,
)
from ground_station.runtime.vehicle_link import VehicleLink
from sitl.launch import SIGNING_KEY_ENV
from tiltswarm.clock_rate import RateMeter
from tiltswarm.mavlink import mav
from tiltswarm.swarm_keys import (
    AgentHealthReport,
    AgentOutput,
    MissionState,
    PayloadError,
    ShardReport,
    agent_of_key,
)

#: Realtime: the coordinator is silent after this much wall time without a mission state [s].
COORDINATOR_LOST_S = 1.0
#: ... and the shard's flying vehicles hold where they are this long before they land [s]. Long
#: enough for a host cut off from the coordinator to come back after the rest of the swarm has
#: re-formed without it (that takes 6-8 s: 7.5 s for four agents in tests/test_hosts.py, where
#: 5 s landed the host's vehicles before the other four had settled).
COORDINATOR_HOLD_S = 15.0
#: Link statistics go into the report this often [s of ground-station time].
LINKS_REPORT_S = 1.0


@dataclass
class _AgentSeq:
    """Per-vehicle sequencing state and health (what the report says of it)."""

    last_sent_s: float = -math.inf  # last command sent (retried every RETRY_S)
    configured: bool = False
    hold_setpoint: tuple[float, ...] | None = None
    heartbeats_seen: int = 0  # HEARTBEATs / all messages already taken into the health
    messages_seen: int = 0
    stale: set[int] = field(default_factory=set)  # neighbours the node leaves out (silent)
    law_stamp_ms: int = -1  # telemetry stamp the law last ran on
    last_heartbeat_s: float = -math.inf  # ground-station time of the last HEARTBEAT
    last_heard_s: float = -math.inf  # ... and of the last message of any kind
    system_status: int = -1
    mode: int = -1


def health_report(seq: dict[int, _AgentSeq], now_s: float) -> dict[int, AgentHealthReport]:
    """The vehicles' health as a report says it at ``now_s`` (ages, not times: the
    coordinator's clock may start elsewhere)."""
    return {
        a: AgentHealthReport(
            now_s - s.last_heartbeat_s if s.heartbeats_seen else None,
            now_s - s.last_heard_s if s.messages_seen else None,
            s.system_status,
            s.mode,
            s.heartbeats_seen,
        )
        for a, s in seq.items()
    }


@dataclass
class Shard:
    mission: Mission
    design: Design
    session: object
    agents: list[int] | None = None  # the agents whose vehicles and nodes run here (None: all)
    name: str = "gs"
    kill_hook: Callable[[int], None] | None = None
    lockstep: bool = False
    signing_key: bytes | None = None  # MAVLink 2 signing secret shared with the vehicles
    #: wall clock [s]: the achieved clock factor and, in realtime, the start-up waits and the
    #: coordinator's silence (under lockstep the start-up waits count granted time)
    wall: Callable[[], float] = time.monotonic
    #: at start-up: a reason the mission cannot start that the shard cannot see on its links
    #: (``tiltswarm up``: a vehicle process that exited), or None
    start_check: Callable[[], str | None] | None = None
    samples: list[Sample] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    injected: dict[int, float] = field(default_factory=dict)  # agent -> fault time
    stage: Stage = Stage.CONNECT
    t0_s: float | None = None  # ground-station time of mission t = 0

    def __post_init__(self) -> None:
        import zenoh

        m = self.mission
        self._zenoh = zenoh
        self.hash = mission_hash(m)
        self.now_s = 0.0
        #: realtime: wall seconds from a telemetry datagram's arrival to the setpoint sent
        self.processing_s: list[float] = []
        self.local = list(m.sysids if self.agents is None else self.agents)
        unknown = [a for a in self.local if a not in m.sysids]
        if unknown:
            raise ValueError(f"--agents: {unknown} not in the mission ({m.sysids})")
        urls = {a.sysid: a.mavlink for a in m.agents}
        self.links = {a: VehicleLink(urls[a], a, signing_key=self.signing_key) for a in self.local}
        for lk in self.links.values():
            lk.send_heartbeats = False  # tick() beats on the ground-station clock
        #: simulated link impairment, applied here at both ends of each vehicle's link
        #: (telemetry as it arrives, commands and setpoints as they leave) and at each
        #: node's receiving end of the zenoh links
        for a, lk in self.links.items():
            lk.link.impair_clock = self.link_clock
            lk.link.impair_rx = m.links.mavlink_link(a, "down")
            lk.link.impair_tx = m.links.mavlink_link(a, "up")
        K = controller_tf(m)
        self.inbox = Inbox(self.link_clock)  # the neighbour outputs, kept once for all nodes
        self.nodes = {
            a: AgentNode(
                m,
                self.design,
                a,
                self.session,
                self.links[a],
                K,
                self.link_clock,
                self.inbox,
                lockstep=self.lockstep,
            )
            for a in self.local
        }
        self.seq = {a: _AgentSeq() for a in self.local}
        #: vehicles whose process a ``kill`` fault ended (the lockstep clock no longer waits)
        self.killed: set[int] = set()
        #: outputs of other processes for a lockstep step this shard has not begun yet
        self._early: list[AgentOutput] = []
        self._step = -1
        remote = zenoh.Locality.REMOTE
        self._subs = [
            self.session.declare_subscriber(
                f"{m.swarm}/agent/*/output", self._on_output, allowed_origin=remote
            )
        ]
        self.state: MissionState | None = None  # the coordinator's latest word
        self._state_wall = -math.inf
        self._coordinator_seen = False
        self._silent_since: float | None = None  # wall time the coordinator went silent
        self._last_hb_sent = -math.inf
        self._stage_since = 0.0
        self._stage_since_wall = self._start_clock()
        self._started_wall = self.wall()
        self._waiting_said = False
        self.clock = RateMeter()  # the shard's achieved clock factor
        self._ticks = 0
        self._faults: list[Fault] = [f for f in m.faults if f.agent in self.local]
        self._records: list[dict] = []
        self._new_events: list[dict] = []
        self._report_seq = 0
        self._last_links_report = -math.inf
        self._last_poses = -math.inf
        self._stage_work = {
            Stage.CONNECT: self._connect,
            Stage.CONFIGURE: self._configure,
            Stage.ARM: self._arm,
            Stage.TAKEOFF: self._takeoff,
            Stage.LAND: self._land,
        }
        #: tick() reads every link itself; the drivers of run.py read them instead
        self.poll_in_tick = not self.lockstep
        self.late_ticks = 0  # realtime: ticks more than a control period late
        self.late_max_s = 0.0
        #: realtime: wall time (monotonic) -> ground-station time, for the arrival stamps of
        #: what the links read (the driver's clock; None: a message counts at ``now_s``)
        self.station_time: Callable[[float], float] | None = None
        #: realtime: when this shard did not listen to its vehicles, (start, end) in
        #: ground-station time: all of them, and those not reported yet
        self.stalls: list[tuple[float, float]] = []
        self._deaf_new: list[tuple[float, float]] = []
        self._stamps_said = False
        self.failure: str | None = None
        self.aborted: str | None = None
        self.t_land_mission_s: float | None = None
        self.supervisor = None  # the coordinator supervises (the live display asks)

    # ---------------------------------------------------------------- zenoh callbacks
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

    # ---------------------------------------------------------------- the coordinator
    def follow(self, state: MissionState) -> None:
        """The coordinator's latest state (in-process, or from zenoh)."""
        if state.mission_hash != self.hash:
            if self.failure is None:
                self.failure = (
                    f"the coordinator flies mission {state.mission!r} ({state.mission_hash}), "
                    f"this shard {self.mission.name!r} ({self.hash}): refusing"
                )
                self._event("error", self.failure)
                self._finish()
            return
        self.state = state
        self._state_wall = self.wall()
        self._coordinator_seen = True
        if state.topology is not None:
            for node in self.nodes.values():
                node.receive_topology(state.topology)
        stage = state.stage
        if self._silent_since is not None:
            self._silent_since = None
            self._event("coordinator", "the coordinator is back")
        if state.failure is not None and self.failure is None and stage == Stage.DONE.value:
            self.failure = state.failure
        if stage in (Stage.TAKEOFF.value,) and self.stage is Stage.READY:
            self._set_stage(Stage.ARM, "the coordinator says take off")
        elif stage == Stage.FORMATION.value and self.stage in (Stage.TAKEOFF, Stage.FORMATION):
            if self.stage is Stage.TAKEOFF:
                if self.lockstep and state.t0_s is not None:
                    self.t0_s = state.t0_s
                else:  # our own clock, at the coordinator's mission time
                    self.t0_s = self.now_s - (state.t_mission_s or 0.0)
                self._set_stage(Stage.FORMATION, "mission clock starts")
        elif stage == Stage.LAND.value and self.stage not in (Stage.LAND, Stage.DONE):
            if self.stage in (Stage.CONNECT, Stage.CONFIGURE, Stage.READY):
                self._finish()
            else:
                self._set_stage(Stage.LAND, "the coordinator says land")
        elif stage == Stage.DONE.value and self.stage is not Stage.DONE:
            self._finish()

    def _finish(self) -> None:
        self._set_stage(Stage.DONE, self.failure or self.aborted or "")

    def _coordinator_silent(self) -> None:
        """Realtime: no mission state for COORDINATOR_LOST_S of wall time."""
        wall = self.wall()
        if self._coordinator_seen and wall - self._state_wall <= COORDINATOR_LOST_S:
            return
        if not self._coordinator_seen:
            waited = wall - self._started_wall
            if not self._waiting_said and waited > COORDINATOR_LOST_S:
                self._waiting_said = True
                self._event(
                    "coordinator",
                    f"no coordinator for swarm {self.mission.swarm!r} yet: the vehicles stay "
                    "on the ground (tiltswarm gs --coordinator, or tiltswarm up)",
                )
            if waited > self.mission.connect_timeout_s:
                from ground_station.runtime.coordinator import coordinators_seen

                swarms = {w for w, _ in coordinators_seen(self.session)}
                seen = sorted(swarms - {self.mission.swarm})
                raise StartError(
                    f"no coordinator for swarm {self.mission.swarm!r} in "
                    f"{self.mission.connect_timeout_s:g} s"
                    + (
                        f" (a coordinator of swarm {', '.join(map(repr, seen))} runs: the "
                        "mission files name different swarms)"
                        if seen
                        else ""
                    )
                    + ": nothing took off"
                )
            return
        if self._silent_since is None:
            self._silent_since = wall
            if self.stage in (Stage.ARM, Stage.TAKEOFF, Stage.FORMATION):
                self._event(
                    "coordinator",
                    f"the coordinator is silent ({wall - self._state_wall:.1f} s): the vehicles "
                    f"hold where they are, landing in {COORDINATOR_HOLD_S:g} s",
                )
        elif wall - self._silent_since > COORDINATOR_HOLD_S and self.stage in (
            Stage.ARM,
            Stage.TAKEOFF,
            Stage.FORMATION,
        ):
            self.failure = f"the coordinator silent for {wall - self._state_wall:.1f} s"
            self._set_stage(Stage.LAND, f"failsafe: {self.failure}: landing")

    @property
    def orphaned(self) -> bool:
        """Realtime: the coordinator is silent; the vehicles hold."""
        return self._silent_since is not None

    # ---------------------------------------------------------------- the report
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

    # ---------------------------------------------------------------- helpers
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

    @property
    def t_mission_s(self) -> float:
        return -math.inf if self.t0_s is None else self.now_s - self.t0_s

    @property
    def completed(self) -> bool:
        return self.stage is Stage.DONE and self.failure is None and not self.aborted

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

    def note_lateness(self, late_s: float, period_s: float) -> None:
        """Realtime: this tick started ``late_s`` of wall time after its due time. A tick more
        than a control period late is counted; the first one is said, with the figure, once."""
        if late_s <= period_s:
            return
        self.late_ticks += 1
        self.late_max_s = max(self.late_max_s, late_s)
        if self.late_ticks == 1:
            self._event(
                "warning",
                f"ground station behind its control period: a tick {late_s * 1e3:.0f} ms late "
                f"(period {period_s * 1e3:.0f} ms of wall time); this machine may not fly "
                "this swarm in real time (--clock lockstep does, at its own pace)",
            )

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

    def _set_stage(self, stage: Stage, why: str = "") -> None:
        if stage is Stage.LAND and self.t0_s is not None and self.t_land_mission_s is None:
            self.t_land_mission_s = self.now_s - self.t0_s
        self.stage = stage
        self._stage_since = self.now_s
        self._stage_since_wall = self._start_clock()
        for s in self.seq.values():  # the new stage's first command goes out at once
            s.last_sent_s = -math.inf
        # the mission's stages are the coordinator's; the shard's own are in its report
        self._event("shard", f"{self.name}: {stage.value}{': ' + why if why else ''}", None, False)

    def _due(self, a: int, period_s: float = RETRY_S) -> bool:
        s = self.seq[a]
        if self.now_s - s.last_sent_s >= period_s:
            s.last_sent_s = self.now_s
            return True
        return False

    @property
    def topology_version(self) -> int:
        return max((n.topology.version for n in self.nodes.values() if n.topology), default=-1)

    def topology_now(self):
        return next((n.topology for n in self.nodes.values() if n.topology), None)

    # ---------------------------------------------------------------- one control period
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

    def tick(self, now_s: float) -> bool:
        """One control period at ground-station time ``now_s``; False once the shard is done."""
        self.now_s = now_s
        # realtime: the station's own time (ticks a pause missed are skipped, not run late)
        self.clock.add(
            self._ticks * self.mission.control_period_s if self.lockstep else now_s, self.wall()
        )
        self._ticks += 1
        if self.poll_in_tick:  # else the driver hands over the messages as they come
            for lk in self.links.values():
                lk.poll()
        for lk in self.links.values():
            lk.link.flush()  # impaired commands / setpoints whose latency has passed
        if now_s - self._last_hb_sent >= GCS_HEARTBEAT_S - 1e-9:
            for lk in self.links.values():
                lk.heartbeat()
            self._last_hb_sent = now_s
        self.observe()
        try:
            if not self.lockstep:
                self._coordinator_silent()
            if self.stage is Stage.FORMATION:
                self._formation()
            elif self.stage in self._stage_work:
                self._stage_work[self.stage]()
            elif self.stage is Stage.READY:
                self._check_start()
        except StartError as exc:
            self.failure = str(exc)
            self._event("error", str(exc))
            self._finish()
        return self.stage is not Stage.DONE

    def observe(self, agents=None) -> None:
        """Take what arrived into the vehicles' health (the realtime driver calls this as
        messages arrive, for the vehicles it heard from, :meth:`tick` once a period for all).
        In realtime each message counts at its arrival (the kernel's receive stamp, mapped to
        ground-station time by :attr:`station_time`), so a station that read its sockets late
        does not age what had come in meanwhile; under lockstep, at the step's time."""
        now, at = self.now_s, self.station_time
        for a in self.links if agents is None else agents:
            lk = self.links[a]
            st = lk.state
            s = self.seq[a]
            hb = st.latest.get("HEARTBEAT")
            if hb is not None and st.counts["HEARTBEAT"] != s.heartbeats_seen:
                s.heartbeats_seen = st.counts["HEARTBEAT"]
                t = now if at is None else min(now, at(st.heartbeat_wall_s))
                s.last_heartbeat_s = t
                s.last_heard_s = max(s.last_heard_s, t)
                s.system_status, s.mode = int(hb.system_status), int(hb.custom_mode)
            if st.received != s.messages_seen:
                s.messages_seen = st.received
                t = now if at is None else min(now, at(st.heard_wall_s))
                s.last_heard_s = max(s.last_heard_s, t)
                if not self._stamps_said and at is not None and lk.kernel_stamps is False:
                    self._stamps_said = True
                    self._event(
                        "warning",
                        "no kernel receive stamps on this platform (SO_TIMESTAMPNS): messages "
                        "count as arrived when read, so a station that pauses sees its vehicles "
                        "late (the loss rule still leaves out the time it was not listening)",
                    )

    def _all(self, pred) -> bool:
        return all(pred(a, lk) for a, lk in self.links.items())

    def _start_clock(self) -> float:
        """The clock of the start-up waits: granted time under lockstep, else wall time."""
        return self.now_s if self.lockstep else self.wall()

    def _check_start(self) -> None:
        why = self.start_check() if self.start_check is not None else None
        if why:
            raise StartError(why)

    def _connect(self) -> None:
        self._check_start()
        if self.signing_key is None:
            signed = [
                a
                for a, lk in self.links.items()
                if "HEARTBEAT" in lk.state.latest
                and lk.state.latest["HEARTBEAT"]._header.incompat_flags & mav.MAVLINK_IFLAG_SIGNED
            ]
            if signed:
                raise StartError(
                    f"vehicle {', '.join(map(str, signed))} signs its MAVLink (MAVLink 2 "
                    "signing) and refuses unsigned commands: give the ground station the key "
                    f"(--signing-key or {SIGNING_KEY_ENV})"
                )
        if self._all(lambda a, lk: "HEARTBEAT" in lk.state.latest):
            self._set_stage(Stage.CONFIGURE)
        elif self._start_clock() - self._stage_since_wall > self.mission.connect_timeout_s:
            missing = [a for a, lk in self.links.items() if "HEARTBEAT" not in lk.state.latest]
            hint = "is tiltswarm sitl running on its MAVLink URL?"
            if self.signing_key is None:
                hint += (
                    " A vehicle that signs (MAVLink 2 signing) answers only a ground station "
                    f"with its key: --signing-key or {SIGNING_KEY_ENV}"
                )
            raise StartError(
                f"vehicle {', '.join(map(str, missing))} unreachable: no HEARTBEAT in "
                f"{self.mission.connect_timeout_s:g} s ({hint})"
            )

    def _configure(self) -> None:
        self._check_start()
        m = self.mission
        rates = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: 1e6 / m.heartbeat_rate_hz,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1e6 * m.control_period_s,
            mav.MAVLINK_MSG_ID_ATTITUDE: 1e6 * m.control_period_s,
            mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 1e6 * ACTUATOR_STREAM_S,
        }
        for a, lk in self.links.items():
            s = self.seq[a]
            acks = [k for k in lk.state.acks if k.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL]
            s.configured = sum(k.accepted for k in acks) >= len(rates)
            retry = RETRY_S if self.lockstep else CONFIGURE_RETRY_S
            if not s.configured and self._due(a, retry):
                lk.state.acks[:] = [k for k in lk.state.acks if k not in acks]
                for mid, iv in rates.items():
                    lk.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mid, iv)
        if all(s.configured for s in self.seq.values()):
            self._set_stage(Stage.READY, "waiting for the coordinator's take-off")
            if self.state is not None:
                self.follow(self.state)  # it may have said so already
        elif self._start_clock() - self._stage_since_wall > CONFIGURE_TIMEOUT_S:
            late = [a for a, s in self.seq.items() if not s.configured]
            raise StartError(
                f"vehicle {', '.join(map(str, late))} did not accept its stream rates in "
                f"{CONFIGURE_TIMEOUT_S:g} s"
            )

    def _arm(self) -> None:
        for a, lk in self.links.items():
            if not lk.armed and self._due(a):
                lk.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            refused = [
                k
                for k in lk.state.acks
                if k.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and not k.accepted
            ]
            if refused and self.now_s - self._stage_since > 3.0:
                texts = "; ".join(t for _, t in lk.state.texts[-3:])
                raise StartError(f"vehicle {a} refuses to arm ({texts})")
        if self._all(lambda a, lk: lk.armed):
            self._set_stage(Stage.TAKEOFF)

    def _altitude_ok(self, lk: VehicleLink) -> bool:
        p = lk.position_ned
        return p is not None and abs(-p[2] - self.mission.takeoff_altitude_m) < ALT_TOLERANCE_M

    def _holding(self) -> bool:
        return self._all(lambda a, lk: lk.mode == MODE_HOLD and self._altitude_ok(lk))

    def _takeoff(self) -> None:
        alt = self.mission.takeoff_altitude_m
        for a, lk in self.links.items():
            climbing = lk.mode == MODE_TAKEOFF
            there = lk.mode == MODE_HOLD and self._altitude_ok(lk)
            if not (climbing or there) and self._due(a):
                lk.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)
        if not self._holding() and self.now_s - self._stage_since > TAKEOFF_TIMEOUT_S:
            raise StartError(f"{self.name}: take-off did not complete")

    # ---------------------------------------------------------------- the formation
    def _inject(self, f: Fault) -> None:
        self.injected.setdefault(f.agent, self.t_mission_s)
        if f.kind == "kill":
            if self.kill_hook is None:
                self._event("warning", f"kill -9 of vehicle {f.agent}: no launcher here", f.agent)
                return
            try:
                self.kill_hook(f.agent)
            except Exception as exc:  # a fault not injected is said, not a crash
                self._event("warning", f"kill -9 of vehicle {f.agent} not done: {exc}", f.agent)
                return
            self._event("fault", f"kill -9 of vehicle {f.agent}", f.agent)
            self.killed.add(f.agent)  # no lockstep step waits for it
            return
        lk = self.links[f.agent]
        unit, ftype = FAULT_UNITS[f.kind]
        lk.command(mav.MAV_CMD_INJECT_FAILURE, unit, ftype, f.instance, f.duration_s)
        what = f"{f.kind} {f.instance}" + (f" for {f.duration_s:g} s" if f.duration_s else "")
        self._event("fault", f"injected on vehicle {f.agent}: {what}", f.agent)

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
        """Node ``a``'s law and the setpoint to its vehicle, stamped with the telemetry time it
        was computed from (the vehicle's log then shows the end-to-end latency)."""
        tm = self.t_mission_s
        r = self.mission.reference_at(tm)
        node, lk, s = self.nodes[a], self.links[a], self.seq[a]
        was_flying = node.topology is not None and node.topology.sigma.get(a, 0.0) > 0
        res = node.control(tm, r)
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

    def _flying(self) -> list[int]:
        return [
            a
            for a, lk in self.links.items()
            if lk.armed and self.now_s - self.seq[a].last_heartbeat_s < 2.0
        ]

    def _land(self) -> None:
        for a, lk in self.links.items():
            hb = lk.state.latest.get("HEARTBEAT")
            alive = hb is not None and self.now_s - self.seq[a].last_heartbeat_s < 2.0
            if alive and lk.armed and lk.mode != MODE_LAND and self._due(a):
                lk.command(mav.MAV_CMD_NAV_LAND)
        if not self._coordinator_seen or (self.orphaned and not self._flying()):
            self._finish()  # no coordinator to say done: landed is done

    # ---------------------------------------------------------------- stop
    def abort(self, why: str) -> None:
        """Ctrl-C: land whatever flies (the caller keeps ticking until DONE)."""
        if self.stage in (Stage.LAND, Stage.DONE):
            return
        self._event("abort", why)
        self.aborted = why
        if self.stage in (Stage.CONNECT, Stage.CONFIGURE, Stage.READY):
            self._finish()
        else:
            self._set_stage(Stage.LAND, why)

    def close(self) -> None:
        import contextlib

        for n in self.nodes.values():
            n.close()
        for s in self._subs:
            with contextlib.suppress(Exception):  # the session may already be closing
                s.undeclare()
        for lk in self.links.values():
            lk.close()


class ShardLink:
    """A shard's zenoh link to a coordinator in another process: the latest
    :class:`MissionState` from ``S/gs/mission`` (every one, in order, under lockstep) and its
    reports to ``S/gs/shard/<name>/report``; the shard's liveliness token."""

    def __init__(self, session, swarm: str, name: str, lockstep: bool = True) -> None:
        import collections
        import threading

        import zenoh

        from tiltswarm.lockstep import _reliable_publisher
        from tiltswarm.swarm_keys import mission_key, shard_alive_key, shard_report_key

        self.session, self.swarm, self.name = session, swarm, name
        self.latest: MissionState | None = None
        self.undecodable = 0
        self._q: collections.deque[MissionState] = collections.deque()
        self._cv = threading.Condition()
        remote = zenoh.Locality.REMOTE
        self._pub = _reliable_publisher(session, shard_report_key(swarm, name), remote, lockstep)
        self._token = session.liveliness().declare_token(shard_alive_key(swarm, name))
        self._sub = session.declare_subscriber(
            mission_key(swarm), self._on_state, allowed_origin=remote
        )

    def _on_state(self, sample) -> None:
        try:
            st = MissionState.decode(sample.payload.to_bytes())
        except PayloadError:
            self.undecodable += 1
            return
        with self._cv:
            self.latest = st
            self._q.append(st)
            self._cv.notify_all()

    def take(self) -> MissionState | None:
        """Realtime: the newest state not taken yet (None: nothing new)."""
        with self._cv:
            if not self._q:
                return None
            self._q.clear()
            return self.latest

    def next_grant(self, after: int, timeout_s: float, should_stop=None) -> MissionState | None:
        """Lockstep: the first state granting a step after ``after``; None after ``timeout_s``
        of wall time (or once ``should_stop()``)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                while self._q:
                    st = self._q.popleft()
                    if st.step > after:
                        return st
                left = deadline - time.monotonic()
                if left <= 0 or (should_stop is not None and should_stop()):
                    return None
                self._cv.wait(min(left, 0.05))

    def put(self, report: ShardReport) -> None:
        self._pub.put(report.encode())

    def close(self) -> None:
        import contextlib

        for x in (self._sub, self._pub, self._token):
            with contextlib.suppress(Exception):
                x.undeclare()


def _tilts(lk: VehicleLink) -> list[float] | None:
    """The tilt angles [rad] its vehicle last streamed (ACTUATOR_OUTPUT_STATUS ``actuator[3:6]``,
    onboard.mavlink_server), None before the first."""
    act = lk.state.latest.get("ACTUATOR_OUTPUT_STATUS")
    return list(act.actuator[3:6]) if act is not None else None
