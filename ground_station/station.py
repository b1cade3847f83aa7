"""The ground station: vehicle links, formation nodes, supervisor and the mission sequence.

Consumes: MAVLink telemetry of the mission's vehicles (one :class:`VehicleLink` each), the
zenoh outputs of the agents it does not run itself, the zenoh liveliness of every node.
Publishes: setpoints and commands to its vehicles, its agents' outputs and liveliness tokens,
the supervisor's topology decisions (``S/supervisor/topology``), and an MCAP log (below).

:meth:`GroundStation.tick` is one control period at ground-station time ``now_s``
(simulation seconds: the granted time under the lockstep clock, the elapsed wall time scaled
by the speed-up otherwise). It never blocks except, under lockstep, to wait for the
neighbour outputs of the same step. The mission sequence:

CONNECT   every vehicle's HEARTBEAT (else: "vehicle N unreachable", nothing takes off)
CONFIGURE HEARTBEAT at the mission's rate, LOCAL_POSITION_NED and ATTITUDE at the control rate
ARM, TAKEOFF to the altitude of the first reference, all vehicles holding there
FORMATION the mission clock starts (t = 0): nodes stream u_i, vehicles go OFFBOARD, the
          supervisor watches; mission faults are injected at their times
LAND      at ``duration_s``: every vehicle still flying lands; DONE when all are disarmed

Log topics (timestamps: ground-station time): ``/gs/agent<i>`` (y_i, h_i, u_i, sigma_i, e_i,
the slot r + h_i, the formation error), ``/gs/reference``, ``/gs/topology``, ``/gs/events``.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

from ground_station.design import Design
from ground_station.mission import Fault, Mission
from ground_station.node import AgentNode, Inbox, controller_tf
from ground_station.supervisor import Supervisor, offsets_for
from ground_station.vehicle_link import VehicleLink
from sitl.launch import SIGNING_KEY_ENV
from tiltswarm.clock_rate import RateMeter
from tiltswarm.flightlog import FlightLogWriter, _num, _obj, _vec
from tiltswarm.mavlink import mav
from tiltswarm.swarm_keys import AgentOutput, PayloadError, Topology, agent_of_key, topology_key

#: Command retry period [s of ground-station time].
RETRY_S = 0.5
#: GCS HEARTBEAT period to the vehicles [s].
GCS_HEARTBEAT_S = 0.1
#: Stream-rate requests are repeated (the acknowledgements counted afresh) this often [s] on a
#: wall clock (realtime, speed-up): 30 vehicles on a busy machine answered slower than RETRY_S
#: and a retry threw their answers away before they were complete. Under lockstep a vehicle
#: answers at the next step, and the retry stays RETRY_S (of granted time).
CONFIGURE_RETRY_S = 2.0
#: How long the vehicles may take to accept their stream rates [s of wall time].
CONFIGURE_TIMEOUT_S = 20.0
TAKEOFF_TIMEOUT_S = 40.0
LAND_TIMEOUT_S = 40.0
ALT_TOLERANCE_M = 0.15
#: Lockstep: how long (wall) a node waits for its neighbours' outputs of the same step.
NEIGHBOUR_WAIT_S = 5.0
MODE_TAKEOFF, MODE_HOLD, MODE_OFFBOARD, MODE_LAND = 1, 2, 3, 4
FAULT_UNITS = {
    "rotor": (mav.FAILURE_UNIT_SYSTEM_MOTOR, mav.FAILURE_TYPE_OFF),
    "tilt": (mav.FAILURE_UNIT_SYSTEM_SERVO, mav.FAILURE_TYPE_STUCK),
    "sensor": (mav.FAILURE_UNIT_SENSOR_GPS, mav.FAILURE_TYPE_STUCK),
    "link": (mav.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL, mav.FAILURE_TYPE_OFF),
}


class Stage(Enum):
    CONNECT = "connect"
    CONFIGURE = "configure"
    ARM = "arm"
    TAKEOFF = "takeoff"
    FORMATION = "formation"
    LAND = "land"
    DONE = "done"


class StartError(RuntimeError):
    """The mission cannot start (a vehicle unreachable, refusing to arm, ...)."""


def gs_topics(agents) -> dict[str, tuple[str, dict]]:
    v6 = {
        "y": _vec("m, rad", "measured output x y z roll pitch yaw", 6),
        "h": _vec("m, rad", "formation offset", 6),
        "slot": _vec("m, rad", "formation slot r + h", 6),
        "e": _vec("m, rad", "consensus + pinning error of eq. (35)", 6),
    }
    agent_schema = _obj(
        "one agent's formation node, each control period",
        {
            "t_mission_s": _num("s", "mission time"),
            **v6,
            "u": {
                "type": ["array", "null"],
                "items": {"type": "number"},
                "unit": "m, rad",
                "description": "6-DOF setpoint sent (null: none)",
            },
            "sigma": _num("1", "sigma_i in force"),
            "err_m": _num("m", "distance of the vehicle from its formation slot"),
            "flying": {"type": "boolean", "description": "in the formation (sigma_i > 0)"},
        },
    )
    topics = {f"/gs/agent{a}": ("tiltswarm.gs.AgentStep", agent_schema) for a in agents}
    topics["/gs/reference"] = (
        "tiltswarm.gs.Reference",
        _obj(
            "leader reference r_0",
            {"t_mission_s": _num("s", "mission time"), "r": _vec("m, rad", "reference", 6)},
        ),
    )
    topics["/gs/topology"] = (
        "tiltswarm.gs.Topology",
        _obj(
            "supervisor decision",
            {
                "version": {"type": "integer", "description": "decision number"},
                "agents": {"type": "array", "description": "mission agents"},
                "edges": {"type": "array", "description": "[i, j, a_ij]"},
                "pinning": {"type": "object", "description": "g_i"},
                "sigma": {"type": "object", "description": "sigma_i"},
                "reason": {"type": "string", "description": "why"},
            },
        ),
    )
    topics["/gs/events"] = (
        "tiltswarm.gs.Event",
        _obj(
            "ground-station event",
            {
                "t_mission_s": _num("s", "mission time (negative: before the formation)"),
                "kind": {"type": "string", "description": "stage, lost, rejoined, fault, ..."},
                "agent": {"type": ["integer", "null"], "description": "agent, if one"},
                "text": {"type": "string", "description": "what happened"},
            },
        ),
    )
    topics["/gs/links"] = (
        "tiltswarm.gs.Links",
        _obj(
            "simulated link impairment per link and refused inputs per agent, cumulative "
            "(once a second and at the end)",
            {
                "links": {
                    "type": "object",
                    "description": "link name (mavlink/<agent>/up|down, zenoh/<j>-><i>) -> "
                    "offered, delivered, lost_random, lost_burst, lost_blackout, "
                    "lost_partition, delayed, reordered, loss_pct [%], mean_delay_ms [ms], "
                    "delay_max_s [s]",
                },
                "rejected": {
                    "type": "object",
                    "description": "agent -> inputs refused by reason (mavlink_bad_frames, "
                    "mavlink_bad_signature, telemetry_out_of_order, zenoh_undecodable, "
                    "zenoh_overtaken), cumulative",
                },
            },
        ),
    )
    return topics


@dataclass
class _AgentSeq:
    """Per-vehicle sequencing state."""

    last_sent_s: float = -math.inf  # last command sent (retried every RETRY_S)
    configured: bool = False
    hold_setpoint: tuple[float, ...] | None = None
    heartbeats_seen: int = 0  # HEARTBEATs / all messages already reported to the supervisor
    messages_seen: int = 0
    stale: set[int] = field(default_factory=set)  # neighbours the node leaves out (silent)
    law_stamp_ms: int = -1  # telemetry stamp the law last ran on


@dataclass
class Sample:
    """One agent, one control period, for the summary."""

    t_s: float
    agent: int
    err_m: float
    flying: bool


@dataclass
class GroundStation:
    mission: Mission
    design: Design
    session: object
    agents: list[int] | None = None  # the agents whose nodes run here (None: all)
    supervise: bool = True
    log_path: Path | None = None
    kill_hook: Callable[[int], None] | None = None
    lockstep: bool = False
    signing_key: bytes | None = None  # MAVLink 2 signing secret shared with the vehicles
    samples: list[Sample] = field(default_factory=list)
    events: list[dict] = field(default_factory=list)
    injected: dict[int, float] = field(default_factory=dict)  # agent -> fault time
    stage: Stage = Stage.CONNECT
    t0_s: float | None = None  # ground-station time of mission t = 0
    #: wall clock [s]: the achieved clock factor, and (realtime, speed-up) the waits that guard
    #: start-up (connection, stream set-up), so a speed-up does not shorten them. Under
    #: lockstep those waits count granted time instead (the master's wall-clock deadlines guard
    #: the processes' start), so even a failed start is the same in every run. Never logged.
    wall: Callable[[], float] = time.monotonic
    #: at start-up: a reason the mission cannot start that the station cannot see on its links
    #: (``tiltswarm up``: a vehicle process that exited), or None
    start_check: Callable[[], str | None] | None = None

    def __post_init__(self) -> None:
        import zenoh

        from tiltswarm.lockstep import _reliable_publisher

        m = self.mission
        self._zenoh = zenoh
        self.now_s = 0.0
        self.tokens_seen: set[int] = set()  # agents whose node token has been seen alive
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
                m, self.design, a, self.session, self.links[a], K, self.link_clock, self.inbox
            )
            for a in self.local
        }
        self._last_links_log = -math.inf
        self.seq = {a: _AgentSeq() for a in self.local}
        self.supervisor = (
            Supervisor(m, self.design.sigma, self.design.check) if self.supervise else None
        )
        # what this process publishes its own nodes get directly (no trip through zenoh);
        # one subscriber per key hands every local node what other processes publish
        remote = self._zenoh.Locality.REMOTE
        self._topo_pub = _reliable_publisher(self.session, topology_key(m.swarm), remote)
        self._remote: dict[int, AgentOutput] = {}
        self._subs = [
            self.session.liveliness().declare_subscriber(
                f"{m.swarm}/agent/*/alive", self._on_alive, history=True
            ),
            self.session.declare_subscriber(
                f"{m.swarm}/agent/*/output", self._on_output, allowed_origin=remote
            ),
            self.session.declare_subscriber(
                topology_key(m.swarm), self._on_topology, allowed_origin=remote
            ),
        ]
        self._log = (
            FlightLogWriter(
                self.log_path,
                gs_topics(m.sysids),
                metadata={
                    "mission": m.name,
                    # what a report needs to rebuild the phases from this log alone
                    "formations": json.dumps(m.formation_steps),
                    "duration_s": str(m.duration_s),
                    "heartbeat_window_s": str(m.heartbeat_window_s),
                    "links": json.dumps(m.links.to_dict()),
                },
                flush_clock=(lambda: self.now_s) if self.lockstep else None,
            )
            if self.log_path is not None
            else None
        )
        self._last_hb_sent = -math.inf
        self._stage_since = 0.0
        self._stage_since_wall = self._start_clock()
        #: the station's achieved clock factor (control periods ticked per wall second)
        self.clock = RateMeter()
        self._ticks = 0
        self._last_topology_put = -math.inf
        self._faults = list(m.faults)
        self._sup_seen = 0
        self._stage_work = {
            Stage.CONNECT: self._connect,
            Stage.CONFIGURE: self._configure,
            Stage.ARM: self._arm,
            Stage.TAKEOFF: self._takeoff,
            Stage.LAND: self._land,
        }
        #: tick() reads every link itself; the drivers of run.py read them instead (the
        #: realtime one the sockets that are ready, as they come: a tick that read the
        #: telemetry first would leave its law unrun until the vehicle's next sample)
        self.poll_in_tick = not self.lockstep
        self.late_ticks = 0  # realtime: ticks more than a control period late
        self.late_max_s = 0.0
        self.completed = False
        self.failure: str | None = None
        self.aborted: str | None = None
        self.t_land_mission_s: float | None = None  # mission time the landing began

    # ---------------------------------------------------------------- zenoh callbacks
    def _on_alive(self, sample) -> None:
        try:
            agent = agent_of_key(str(sample.key_expr))
        except PayloadError:
            return
        alive = sample.kind == self._zenoh.SampleKind.PUT
        if alive:
            self.tokens_seen.add(agent)
        if self.supervisor is not None:
            self.supervisor.liveliness(agent, alive)

    def _on_output(self, sample) -> None:
        """An output another process published: for the supervisor and every local node."""
        try:
            out = AgentOutput.decode(sample.payload.to_bytes())
            if agent_of_key(str(sample.key_expr)) != out.agent:
                raise PayloadError("agent id in the payload differs from the key")
        except PayloadError:
            for node in self.nodes.values():
                node.reject()
            return
        if out.agent not in self.local:
            self._remote[out.agent] = out
        self._deliver_output(out)

    def _deliver_output(self, out: AgentOutput) -> None:
        self.inbox.receive(out)

    def _on_topology(self, sample) -> None:
        """A supervisor decision another process published."""
        try:
            topo = Topology.decode(sample.payload.to_bytes())
        except PayloadError:
            for node in self.nodes.values():
                node.reject()
            return
        for node in self.nodes.values():
            node.receive_topology(topo)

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

    def _log_links(self) -> None:
        self._last_links_log = self.now_s
        self._log.write(
            "/gs/links", self._ns(), {"links": self.link_stats(), "rejected": self.rejected()}
        )

    def rejected(self) -> dict[str, dict[str, int]]:
        """Per agent: inputs this ground station refused (cumulative), by reason."""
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

    @property
    def t_mission_s(self) -> float:
        return -math.inf if self.t0_s is None else self.now_s - self.t0_s

    def _event(self, kind: str, text: str, agent: int | None = None) -> None:
        tm = None if self.t0_s is None else round(self.now_s - self.t0_s, 4)
        rec = {
            "t_s": round(self.now_s, 4),
            "t_mission_s": tm,
            "kind": kind,
            "agent": agent,
            "text": text,
        }
        self.events.append(rec)
        if self._log is not None:
            self._log.write(
                "/gs/events",
                self._ns(),
                {
                    "t_mission_s": tm if tm is not None else -1.0,
                    "kind": kind,
                    "agent": agent,
                    "text": text,
                },
            )

    def note_lateness(self, late_s: float, period_s: float) -> None:
        """Realtime: this tick started ``late_s`` of wall time after its due time. A tick more
        than a control period late is counted (the summary's ``clock.station_late_ticks``);
        the first one is said, with the figure, once."""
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

    def clock_event(self, agent: int, text: str) -> None:
        """The lockstep clock gave up on vehicle ``agent`` (its driver says why)."""
        self._event("clock", text, agent)

    def _ns(self) -> int:
        return max(0, round(self.now_s * 1e9))

    def _set_stage(self, stage: Stage, why: str = "") -> None:
        if stage is Stage.LAND and self.t0_s is not None and self.t_land_mission_s is None:
            self.t_land_mission_s = self.now_s - self.t0_s
        self.stage = stage
        self._stage_since = self.now_s
        self._stage_since_wall = self._start_clock()
        for s in self.seq.values():  # the new stage's first command goes out at once
            s.last_sent_s = -math.inf
        self._event("stage", f"{stage.value}{': ' + why if why else ''}")

    def _due(self, a: int, period_s: float = RETRY_S) -> bool:
        s = self.seq[a]
        if self.now_s - s.last_sent_s >= period_s:
            s.last_sent_s = self.now_s
            return True
        return False

    def _publish_topology(self, topo: Topology) -> None:
        self._topo_pub.put(topo.encode())
        for node in self.nodes.values():
            node.receive_topology(topo)
        self._last_topology_put = self.now_s
        if self._log is not None:
            self._log.write("/gs/topology", self._ns(), topo.to_dict())

    @property
    def topology_version(self) -> int:
        if self.supervisor is not None:
            return self.supervisor.topology.version
        return max((n.topology.version for n in self.nodes.values() if n.topology), default=-1)

    # ---------------------------------------------------------------- one control period
    def tick(self, now_s: float) -> bool:
        """One control period at ground-station time ``now_s``; False when the mission is over."""
        self.now_s = now_s
        self.clock.add(self._ticks * self.mission.control_period_s, self.wall())
        self._ticks += 1
        if self.poll_in_tick:  # else the driver hands over the messages as they come
            for lk in self.links.values():
                lk.poll()
        for lk in self.links.values():
            lk.link.flush()  # impaired commands / setpoints whose latency has passed
        if self._log is not None and now_s - self._last_links_log >= 1.0:
            self._log_links()
        if now_s - self._last_hb_sent >= GCS_HEARTBEAT_S - 1e-9:
            for lk in self.links.values():
                lk.heartbeat()
            self._last_hb_sent = now_s
        if self.supervisor is not None:
            self.observe()
            if self.supervisor.topology.version == 0 and self._last_topology_put == -math.inf:
                self._publish_topology(self.supervisor.topology)
            elif now_s - self._last_topology_put >= 1.0:  # for nodes that join late
                self._topo_pub.put(self.supervisor.topology.encode())
                self._last_topology_put = now_s
        try:
            if self.stage is Stage.FORMATION:
                self._formation()
            elif self.stage is not Stage.DONE:
                self._stage_work[self.stage]()
        except StartError as exc:
            self.failure = str(exc)
            self._event("error", str(exc))
            self.stage = Stage.DONE
        return self.stage is not Stage.DONE

    def observe(self, agents=None) -> None:
        """Hand the supervisor what arrived (stamped with the ground-station time now: the
        realtime driver calls this as messages arrive, for the vehicles it heard from,
        :meth:`tick` once a period for all)."""
        sup = self.supervisor
        for a in self.links if agents is None else agents:
            lk = self.links[a]
            st = lk.state
            seq = self.seq[a]
            hb = st.latest.get("HEARTBEAT")
            if hb is not None and st.counts["HEARTBEAT"] != seq.heartbeats_seen:
                seq.heartbeats_seen = st.counts["HEARTBEAT"]
                sup.heartbeat(a, self.now_s, hb.system_status, hb.custom_mode)
            if st.received != seq.messages_seen:
                seq.messages_seen = st.received
                sup.heard(a, self.now_s)
        # each output of another process once, as it arrives (a remote agent whose outputs
        # stop is not heard from again)
        remote, self._remote = self._remote, {}
        for a, out in remote.items():
            if out.system_status >= 0 and math.isfinite(out.heartbeat_age_s):
                sup.heartbeat(a, self.now_s - out.heartbeat_age_s, out.system_status, out.mode)
            sup.heard(a, self.now_s)

    def _all(self, pred) -> bool:
        return all(pred(a, lk) for a, lk in self.links.items())

    def _start_clock(self) -> float:
        """The clock of the start-up waits (see :attr:`wall`)."""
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
            self._set_stage(Stage.ARM)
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

    def _takeoff(self) -> None:
        alt = self.mission.takeoff_altitude_m
        for a, lk in self.links.items():
            climbing = lk.mode == MODE_TAKEOFF
            there = lk.mode == MODE_HOLD and self._altitude_ok(lk)
            if not (climbing or there) and self._due(a):
                lk.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)
        if self._all(lambda a, lk: lk.mode == MODE_HOLD and self._altitude_ok(lk)):
            self.t0_s = self.now_s
            self._set_stage(Stage.FORMATION, "mission clock starts")
        elif self.now_s - self._stage_since > TAKEOFF_TIMEOUT_S:
            raise StartError("take-off did not complete")

    # ---------------------------------------------------------------- the formation
    def _inject(self, f: Fault) -> None:
        self.injected.setdefault(f.agent, self.t_mission_s)
        if f.kind == "kill":
            self._event("fault", f"kill -9 of vehicle {f.agent}", f.agent)
            if self.kill_hook is not None:
                self.kill_hook(f.agent)
            return
        lk = self.links.get(f.agent)
        if lk is None:
            return  # another ground-station process runs this agent
        unit, ftype = FAULT_UNITS[f.kind]
        lk.command(mav.MAV_CMD_INJECT_FAILURE, unit, ftype, f.instance, f.duration_s)
        what = f"{f.kind} {f.instance}" + (f" for {f.duration_s:g} s" if f.duration_s else "")
        self._event("fault", f"injected on vehicle {f.agent}: {what}", f.agent)

    def _formation(self) -> None:
        """The station-wide part of a formation period: faults, supervisor, end of mission.
        The nodes run in :meth:`node_publish` / :meth:`node_control` (called by the driver:
        every period under lockstep, on each new telemetry sample in realtime)."""
        m, tm = self.mission, self.t_mission_s
        while self._faults and self._faults[0].t_s <= tm + 1e-9:
            self._inject(self._faults.pop(0))
        if self._log is not None and self.nodes:
            r = m.reference_at(tm)
            self._log.write("/gs/reference", self._ns(), {"t_mission_s": tm, "r": list(r)})
        sup = self.supervisor  # after 2 s: every vehicle has had time to switch to OFFBOARD
        if sup is not None and tm >= 2.0:
            for topo in sup.update(self.now_s):
                self._publish_topology(topo)
            for ev in sup.events[self._sup_seen :]:
                self._event(ev.kind, ev.reason, ev.agent)
            self._sup_seen = len(sup.events)
        if tm >= m.duration_s:
            self._set_stage(Stage.LAND, f"mission time {m.duration_s:g} s reached")

    @property
    def flying_formation(self) -> bool:
        return self.stage is Stage.FORMATION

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
        if self.lockstep and self.supervisor is not None:  # the same offsets in every run
            self.nodes[a].wait_topology(self.supervisor.topology.version, NEIGHBOUR_WAIT_S)
        age = math.inf
        if self.supervisor is not None and "HEARTBEAT" in self.links[a].state.latest:
            age = self.now_s - self.supervisor.health[a].last_heartbeat_s
        out = self.nodes[a].publish(self.t_mission_s, step, age)
        if out is not None:
            self._deliver_output(out)

    def node_wait(self, step: int) -> None:
        """Lockstep: wait until every local node holds its neighbours' outputs of ``step``,
        and every output put at ``step`` has reached every node (then no zenoh delivery is
        left to land in a later step)."""
        version = self.topology_version
        sent = [a for a, node in self.nodes.items() if node.published_step == step]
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
            # excluded but reachable: hold where it is and ask to fly the law again
            if s.hold_setpoint is None:
                s.hold_setpoint = res.y
            lk.setpoint(*s.hold_setpoint, time_boot_ms=stamp)
            if lk.mode != MODE_OFFBOARD and self._due(a):
                lk.set_mode_async(MODE_OFFBOARD)
        slot = [ri + hi for ri, hi in zip(r, res.h, strict=True)]
        err = math.dist(res.y[:3], slot[:3])
        self.samples.append(Sample(tm, a, err, flying))
        if self._log is not None:
            self._log.write(
                f"/gs/agent{a}",
                self._ns(),
                {
                    "t_mission_s": tm,
                    "y": list(res.y),
                    "h": list(res.h),
                    "slot": slot,
                    "e": list(res.e),
                    "u": None if res.u is None else list(res.u),
                    "sigma": res.sigma,
                    "err_m": err,
                    "flying": flying,
                },
            )

    def _land(self) -> None:
        for a, lk in self.links.items():
            hb = lk.state.latest.get("HEARTBEAT")
            alive = hb is not None and self.now_s - self._last_hb_time(a) < 2.0
            if alive and lk.armed and lk.mode != MODE_LAND and self._due(a):
                lk.command(mav.MAV_CMD_NAV_LAND)
        flying = [
            a
            for a, lk in self.links.items()
            if lk.armed and self.now_s - self._last_hb_time(a) < 2.0
        ]
        if not flying:
            self.completed = True
            self._set_stage(Stage.DONE, "every vehicle on the ground")
        elif self.now_s - self._stage_since > LAND_TIMEOUT_S:
            self._set_stage(Stage.DONE, f"vehicles {flying} still flying after the landing time")

    def _last_hb_time(self, a: int) -> float:
        if self.supervisor is not None:
            return self.supervisor.health[a].last_heartbeat_s
        return self.now_s

    # ---------------------------------------------------------------- stop
    def abort(self, why: str) -> None:
        """Ctrl-C: land whatever flies (the caller keeps ticking until DONE)."""
        if self.stage in (Stage.LAND, Stage.DONE):
            return
        self._event("abort", why)
        self.aborted = why
        self._set_stage(Stage.LAND, why)

    def close(self) -> None:
        for n in self.nodes.values():
            n.close()
        for s in self._subs:
            with contextlib.suppress(Exception):  # the session may already be closing
                s.undeclare()
        self._topo_pub.undeclare()
        if self._log is not None:
            with contextlib.suppress(Exception):  # the last counts, whatever stopped us
                self._log_links()
        for lk in self.links.values():
            lk.close()
        if self._log is not None:
            self._log.close()

    def topology_now(self) -> Topology | None:
        if self.supervisor is not None:
            return self.supervisor.topology
        return next((n.topology for n in self.nodes.values() if n.topology), None)

    def offsets_now(self) -> dict[int, tuple[float, ...]]:
        t = self.topology_now()
        return {} if t is None else offsets_for(self.mission, max(0.0, self.t_mission_s), t)
