"""The mission's coordinator: what must be single in a mission flown by several ground-station
shards - the mission clock and stage, the supervisor (loss detection, reconfiguration, the
stability re-check), the topology and the mission's log and summary.

Consumes: every shard's :class:`ShardReport` (in-process from a shard of the same process, over
zenoh on ``S/gs/shard/<name>/report`` from the others): its vehicles' health and readiness,
the formation record, its events; the liveliness of every node (``S/agent/*/alive``) and shard.
Publishes: the :class:`MissionState` on ``S/gs/mission`` (stage, mission clock, topology;
under lockstep each state grants one step), the supervisor's decisions on
``S/supervisor/topology`` and the mission's MCAP log (``gs.mcap``: every agent's record).

A shard that flies another mission (its hash), an agent claimed by two shards and a second
coordinator for one swarm are refused before anything takes off. Decisions made at one control
period reach the shards at the next, in-process as over zenoh: the same mission and seed under
lockstep give the same formation record with one shard or several.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from collections import deque
from pathlib import Path

from ground_station.design.gate import Design
from ground_station.mission import Mission, mission_hash
from ground_station.runtime.coordinator_intake import ReportIntake, ShardInfo
from ground_station.runtime.coordinator_record import MissionRecord
from ground_station.runtime.part import StationPart
from ground_station.runtime.station import (
    CONFIGURE_TIMEOUT_S,
    LAND_TIMEOUT_S,
    TAKEOFF_TIMEOUT_S,
    Sample,
    Stage,
    gs_topics,
)
from ground_station.runtime.supervisor import DivergenceDetector, Supervisor
from ground_station.view.live import LiveLog
from ground_station.view.scene import SceneRecorder, scene_topics
from tiltswarm.clock_rate import RateMeter
from tiltswarm.flightlog import FlightLogWriter
from tiltswarm.swarm_keys import (
    MissionState,
    ShardReport,
    coordinator_key,
    kill_key,
    mission_key,
    topology_key,
)

#: Realtime: a shard whose reports stop for this long (wall) is said to be silent [s] (its
#: agents' health then ages in the supervisor, which declares them lost in its window).
SHARD_SILENT_S = 1.0
#: Mission time from which a vehicle out of OFFBOARD mode is a fault: every vehicle has had
#: time to switch to it [s].
OFFBOARD_GRACE_S = 2.0
#: A diverged formation: every vehicle holds where it is this long, then the swarm lands (a
#: failsafe's hold-then-land; PX4's COM_FAIL_ACT_T is the same idea) [s of mission time].
DIVERGED_HOLD_S = 3.0


class CoordinatorError(RuntimeError):
    """The coordinator cannot start (another one runs for the swarm)."""


class Coordinator(ReportIntake, MissionRecord, StationPart):
    """The mission's coordinator (module doc). ``session``: its zenoh session; ``log_path``:
    the mission's ``gs.mcap`` (None: no log); ``lockstep``: the start-up waits count granted
    time; ``supervise``: False leaves the topology the mission's graph (no loss detection)."""

    def __init__(
        self,
        mission: Mission,
        design: Design,
        session,
        name: str = "coordinator",
        log_path: Path | None = None,
        lockstep: bool = False,
        wall=time.monotonic,
        supervise: bool = True,
        live=None,
    ) -> None:
        """Kept in one piece: the coordinator's state, declared where it is read from."""
        import zenoh

        from tiltswarm.lockstep import _reliable_publisher

        m = self.mission = mission
        self.design, self.session, self.name = design, session, name
        self.lockstep, self.wall = lockstep, wall
        self.hash = mission_hash(mission)
        self.now_s = 0.0
        self.stage = Stage.CONNECT
        self.t0_s: float | None = None
        self.samples: list[Sample] = []
        self.events: list[dict] = []
        self.injected: dict[int, float] = {}
        self.failure: str | None = None
        self.aborted: str | None = None
        self.completed = False
        self.t_land_mission_s: float | None = None
        self.clock = RateMeter()
        self._ticks = 0
        self.late_ticks, self.late_max_s = 0, 0.0
        #: realtime: the latest a tick has started after its due time so far [s of wall]
        self.jitter_s = 0.0
        #: realtime: every interval in which a station (this process's loop, or a shard's)
        #: did not listen: {t_s, t_mission_s, ms, shard}; ground-station time
        self.stalls: list[dict] = []
        self.processing_s: list[float] = []
        self.tokens_seen: set[int] = set()
        steps = [t for t, _ in m.formation] + [t for t, _ in m.reference]
        self.supervisor = (
            Supervisor(m, design.sigma, design.check, detector=DivergenceDetector(steps))
            if supervise
            else None
        )
        #: the supervisor found the formation diverging: mission time it holds until
        self._hold_until: float | None = None
        self._topology = (
            self.supervisor.topology
            if self.supervisor is not None
            else Supervisor(m, design.sigma).topology
        )
        self.shards: dict[str, ShardInfo] = {}
        #: at start-up: a reason the mission cannot start that no report shows (``tiltswarm
        #: up``: a vehicle or shard process that exited), or None
        self.start_check = None
        self._seq = 0
        self._stage_since = 0.0
        self._stage_since_wall = self._start_clock()
        self._sup_seen = 0
        self._last_topology_put = -math.inf
        self._inq: deque[ShardReport] = deque()
        self._cv = threading.Condition()
        self._reported: dict[str, int] = {}  # lockstep: shard -> latest step reported
        # one coordinator a swarm: look for another before declaring our token; two that
        # start together see each other's tokens, and the one of the larger zenoh id yields
        self.zid = str(session.zid())
        others = self._other_coordinators(m.swarm)
        if others:
            raise CoordinatorError(
                f"a coordinator for swarm {m.swarm!r} already runs (zenoh id {others[0]}): "
                "one mission has one coordinator"
            )
        self.rivals: set[str] = set()
        remote = zenoh.Locality.REMOTE
        self._token = session.liveliness().declare_token(coordinator_key(m.swarm, self.zid))
        self._state_pub = _reliable_publisher(session, mission_key(m.swarm), remote, lockstep)
        #: a shard of another process subscribes to the state (zenoh's matching status): in
        #: realtime, with none (one process), the state is neither encoded nor put
        self.state_heard = False
        self._matching = self._state_pub.declare_matching_listener(self._on_matching)
        self._topo_pub = _reliable_publisher(session, topology_key(m.swarm), remote, lockstep)
        self._subs = [
            session.declare_subscriber(
                f"{m.swarm}/gs/shard/*/report", self._on_report, allowed_origin=remote
            ),
            session.liveliness().declare_subscriber(
                f"{m.swarm}/agent/*/alive", self._on_alive, history=True
            ),
            session.liveliness().declare_subscriber(
                coordinator_key(m.swarm, "*"), self._on_coordinator, history=True
            ),
        ]
        topics = {**gs_topics(m.sysids), **scene_topics(m.sysids)}
        self._log = (
            FlightLogWriter(
                log_path,
                topics,
                metadata={
                    "mission": m.name,
                    # what a report needs to rebuild the phases from this log alone
                    "formations": json.dumps(m.formation_steps),
                    "duration_s": str(m.duration_s),
                    "heartbeat_window_s": str(m.heartbeat_window_s),
                    "links": json.dumps(m.links.to_dict()),
                },
                flush_clock=(lambda: self.now_s) if lockstep else None,
                mirror=live,
            )
            if log_path is not None
            else (LiveLog(live, topics) if live is not None else None)
        )
        #: the 3D scene (ground_station.view.scene), into the log and the live view
        self._scene = SceneRecorder(m, self._log) if self._log is not None else None
        self._reference: tuple[float, ...] | None = None
        self._last_links_log = -math.inf

    @property
    def flying_formation(self) -> bool:
        return self.stage is Stage.FORMATION

    def _set_stage(self, stage: Stage, why: str = "", quiet: bool = False) -> None:
        self._enter_stage(stage)
        if not quiet:
            self._event("stage", f"{stage.value}{': ' + why if why else ''}")

    def _fail(self, why: str) -> None:
        """The mission cannot go on: before take-off nothing flies (done), else land."""
        if self.failure is None:
            self.failure = why
            if not any(e["kind"] == "error" and e["text"] == why for e in self.events):
                self._event("error", why)
        if self.stage in (Stage.CONNECT,):
            self._set_stage(Stage.DONE, quiet=True)
        elif self.stage not in (Stage.LAND, Stage.DONE):
            self._set_stage(Stage.LAND, why)

    def tick(self, now_s: float) -> bool:
        """One control period at ``now_s`` (after this period's reports are absorbed); False
        when the mission is over."""
        self.now_s = now_s
        # realtime: the station's own time (ticks a pause missed are skipped, not run late)
        self.clock.add(
            self._ticks * self.mission.control_period_s if self.lockstep else now_s, self.wall()
        )
        self._ticks += 1
        if not self.lockstep:
            wall = self.wall()
            for info in self._live_shards():
                if not info.silent and wall - info.last_wall > SHARD_SILENT_S:
                    info.silent = True
                    self._event(
                        "shard",
                        f"shard {info.name} silent for {wall - info.last_wall:.1f} s "
                        f"(agents {list(info.agents)})",
                    )
        if self._log is not None and now_s - self._last_links_log >= 1.0:
            self._log_links()
        if self._topology.version == 0 and self._last_topology_put == -math.inf:
            self._publish_topology(self._topology)
        elif now_s - self._last_topology_put >= 1.0:  # for nodes that join late
            self._topo_pub.put(self._topology.encode())
            self._last_topology_put = now_s
        work = {
            Stage.CONNECT: self._connect,
            Stage.TAKEOFF: self._takeoff,
            Stage.FORMATION: self._formation,
            Stage.LAND: self._land,
        }.get(self.stage)
        if work is not None:
            work()
        if self._scene is not None:
            self._scene.tick(now_s, self._reference)
        return self.stage is not Stage.DONE

    def _connect(self) -> None:
        why = self.start_check() if self.start_check is not None else None
        if why:
            self._fail(why)
            return
        rival = min(self.rivals, default=None)
        if rival is not None and rival < self.zid:  # started together: the smaller id goes on
            self._fail(
                f"a coordinator for swarm {self.mission.swarm!r} already runs (zenoh id "
                f"{rival}): one mission has one coordinator"
            )
            return
        claims = self._claims()
        twice = {a: names for a, names in sorted(claims.items()) if len(names) > 1}
        if twice:
            a, names = next(iter(twice.items()))
            self._fail(f"agent {a} claimed by shards {' and '.join(sorted(names))}: refused")
            return
        err = self._shard_error()
        if err:
            self._fail(err)
            return
        missing = [a for a in self.mission.sysids if a not in claims]
        shards = self._live_shards()
        if not missing and shards and all(s.configured for s in shards):
            self._check_window()
            self._set_stage(Stage.TAKEOFF, "every vehicle configured: arm and take off")
            return
        limit = self.mission.connect_timeout_s + CONFIGURE_TIMEOUT_S
        if self._start_clock() - self._stage_since_wall > limit:
            if missing:
                self._fail(
                    f"no ground-station shard runs agent {', '.join(map(str, missing))} "
                    f"after {limit:g} s (tiltswarm gs --agents ...)"
                )
            else:
                late = [s.name for s in shards if not s.configured]
                self._fail(f"shard {', '.join(late)} not ready after {limit:g} s")

    def _check_window(self) -> None:
        """Before take-off: a heartbeat window shorter than three control periods and the
        station's own jitter (its latest tick so far) is warned about, with the numbers - a
        window the station cannot keep declares healthy vehicles lost."""
        m = self.mission
        window, dt = m.heartbeat_window_s, m.control_period_s
        need = 3 * dt + self.jitter_s
        if window < need - 1e-9:
            self._event(
                "warning",
                f"heartbeat window {window * 1e3:.0f} ms is shorter than three control periods "
                f"({3 * dt * 1e3:.0f} ms) and this station's jitter ({self.jitter_s * 1e3:.0f} "
                f"ms, its latest tick so far): {need * 1e3:.0f} ms at least "
                "(health.heartbeat_rate_hz, health.missed_heartbeats)",
            )

    def _takeoff(self) -> None:
        err = self._shard_error()
        if err:
            self._fail(err)
            return
        shards = self._live_shards()
        if shards and all(s.holding for s in shards):
            self.t0_s = self.now_s
            self._set_stage(Stage.FORMATION, "mission clock starts")
        elif self.now_s - self._stage_since > TAKEOFF_TIMEOUT_S + 5.0:
            self._fail("take-off did not complete")

    def _formation(self) -> None:
        m, tm = self.mission, self.t_mission_s
        if self._log is not None:
            r = self._reference = m.reference_at(tm)
            self._log.write("/gs/reference", self._ns(), {"t_mission_s": tm, "r": list(r)})
        sup = self.supervisor
        if sup is not None:
            # a vehicle not yet in OFFBOARD is a fault only once every vehicle has had time to
            # switch; every other fault (a silent link above all) counts from the start
            for topo in sup.update(self.now_s, check_mode=tm >= OFFBOARD_GRACE_S):
                self._publish_topology(topo)
            for ev in sup.events[self._sup_seen :]:
                self._event(ev.kind, ev.reason, ev.agent)
            self._sup_seen = len(sup.events)
            if sup.diverged is not None and self._hold_until is None:
                self._hold_until = tm + DIVERGED_HOLD_S
                self.failure = sup.diverged.text
                self._event(
                    "failsafe",
                    f"every vehicle holds where it is for {DIVERGED_HOLD_S:g} s, then lands",
                )
        if self._hold_until is not None and tm >= self._hold_until - 1e-9:
            self._set_stage(Stage.LAND, f"failsafe: held {DIVERGED_HOLD_S:g} s after divergence")
        elif tm >= m.duration_s:
            self._set_stage(Stage.LAND, f"mission time {m.duration_s:g} s reached")

    def _land(self) -> None:
        shards = self._live_shards()
        silent = [s for s in shards if s.silent]
        if all(s.landed or s.silent for s in shards):
            self.completed = self.failure is None and not silent
            why = "every vehicle on the ground"
            if silent:
                why += f" (shard {', '.join(s.name for s in silent)} silent)"
            self._set_stage(Stage.DONE, why)
        elif self.now_s - self._stage_since > LAND_TIMEOUT_S:
            flying = [s.name for s in shards if not s.landed]
            self._set_stage(Stage.DONE, f"shard {', '.join(flying)}: vehicles still flying")

    def state(self, step: int = -1, time_ns: int = 0, last: bool = False) -> MissionState:
        """The coordinator's word now (under lockstep: the grant of ``step`` at ``time_ns``)."""
        self._seq += 1
        senders: tuple[int, ...] = ()
        if self.stage is Stage.FORMATION:  # every live shard's nodes put outputs each step
            senders = tuple(
                sorted(a for s in self._live_shards() if not s.silent for a in s.agents)
            )
        return MissionState(
            self.mission.swarm,
            self.mission.name,
            self.hash,
            self.name,
            self._seq,
            self.stage.value,
            self.now_s,
            self.t0_s,
            None if self.t0_s is None else self.now_s - self.t0_s,
            self._topology,
            self.failure,
            step,
            time_ns,
            senders,
            last,
        )

    def publish(self, state: MissionState) -> None:
        """``state`` to the shards of other processes (under lockstep every grant, whatever
        zenoh's matching status says yet)."""
        if self.state_heard or self.lockstep:
            self._state_pub.put(state.encode())

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        for p in (self._matching, self._state_pub, self._topo_pub, self._token):
            with contextlib.suppress(Exception):
                p.undeclare()
        if self._log is not None:
            with contextlib.suppress(Exception):
                self._log_links()
            self._log.close()


# ---------------------------------------------------------------- kill faults across processes
def serve_kills(session, swarm: str, kill) -> object:
    """``tiltswarm up``: answer a shard's request to kill vehicle ``<id>``'s process (a mission
    ``kill`` fault; the shard flying the agent injects it) once it is killed. Returns the
    queryable (undeclare it to stop)."""

    def on_query(query) -> None:
        try:
            agent = int(str(query.key_expr).rsplit("/", 1)[1])
            kill(agent)
            query.reply(str(query.key_expr), b"killed")
        except Exception as exc:
            with contextlib.suppress(Exception):
                query.reply_err(str(exc).encode())

    return session.declare_queryable(f"{swarm}/gs/launcher/kill/*", on_query)


def remote_kill(session, swarm: str, timeout_s: float = 5.0):
    """A shard's kill hook in a process that did not start the vehicles: asks the launcher
    (:func:`serve_kills`) and waits for its answer (under lockstep the step goes on only once
    the vehicle is dead, as in one process)."""

    def kill(agent: int) -> None:
        replies = list(session.get(kill_key(swarm, agent), timeout=timeout_s))
        if not any(getattr(r, "ok", None) is not None for r in replies):
            raise RuntimeError(f"no launcher killed vehicle {agent} (is tiltswarm up running?)")

    return kill
