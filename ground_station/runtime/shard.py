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

from ground_station.analysis.formation_law import FormationBank
from ground_station.design.gate import Design
from ground_station.mission import Fault, Mission, mission_hash
from ground_station.runtime.node import AgentNode, Inbox, controller_tf
from ground_station.runtime.part import StationPart
from ground_station.runtime.shard_follow import CoordinatorFollower
from ground_station.runtime.shard_nodes import NodeSchedule
from ground_station.runtime.shard_report import ShardReporting
from ground_station.runtime.shard_vehicles import VehicleSequence, _AgentSeq
from ground_station.runtime.station import (
    GCS_HEARTBEAT_S,
    Sample,
    Stage,
    StartError,
)
from ground_station.runtime.vehicle_link import VehicleLink
from tiltswarm.clock_rate import RateMeter
from tiltswarm.swarm_keys import (
    AgentOutput,
    MissionState,
)

#: The telemetry a shard reads of its vehicles (its nodes, sequence, report and the 3D scene's
#: tilts); the other streams are counted as heard, not decoded.
STATION_READS = ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "ACTUATOR_OUTPUT_STATUS")


@dataclass
class Shard(VehicleSequence, CoordinatorFollower, NodeSchedule, ShardReporting, StationPart):
    """A shard of the mission's ground station (module doc), in parts by job: its vehicles'
    sequence and faults (:class:`~ground_station.runtime.shard_vehicles.VehicleSequence`),
    following the coordinator (:class:`~ground_station.runtime.shard_follow.CoordinatorFollower`),
    its nodes' schedule (:class:`~ground_station.runtime.shard_nodes.NodeSchedule`) and its
    report (:class:`~ground_station.runtime.shard_report.ShardReporting`); the clock, the stage
    and the abort it shares with the coordinator
    (:class:`~ground_station.runtime.part.StationPart`). Here: its state, one control period
    (:meth:`tick`) and closing."""

    #: an abort before take-off ends the shard's sequence at once
    STAGES_BEFORE_FLIGHT = (Stage.CONNECT, Stage.CONFIGURE, Stage.READY)
    SAYS_LATENESS = True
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
        """Kept in one piece: the shard's state, declared where it is read from."""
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
        self.links = {
            a: VehicleLink(urls[a], a, signing_key=self.signing_key, reads=STATION_READS)
            for a in self.local
        }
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
        #: the nodes' laws as one array step (node_control_all); each node's law a row
        self.bank = FormationBank([n.law for n in self.nodes.values()])
        self._bank_row = {a: i for i, a in enumerate(self.nodes)}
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
        self.jitter_s = 0.0  # realtime: the latest a tick has started after its due time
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

    @property
    def completed(self) -> bool:
        return self.stage is Stage.DONE and self.failure is None and not self.aborted

    def _set_stage(self, stage: Stage, why: str = "") -> None:
        self._enter_stage(stage)
        for s in self.seq.values():  # the new stage's first command goes out at once
            s.last_sent_s = -math.inf
        # the mission's stages are the coordinator's; the shard's own are in its report
        self._event("shard", f"{self.name}: {stage.value}{': ' + why if why else ''}", None, False)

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

    def _end_before_flight(self, why: str) -> None:
        self._finish()

    def close(self) -> None:
        import contextlib

        for n in self.nodes.values():
            n.close()
        for s in self._subs:
            with contextlib.suppress(Exception):  # the session may already be closing
                s.undeclare()
        for lk in self.links.values():
            lk.close()
