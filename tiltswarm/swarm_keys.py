"""Zenoh key expressions and payloads of the swarm (DESIGN.md contract), defined once, with units.

Under a swarm name ``S`` (default ``tiltswarm``):

=============================== ===================================================
``S/agent/<id>/output``         :class:`AgentOutput` - the agent's measured 6-DOF output
                                y_i and its formation offset h_i, stamped
``S/agent/<id>/alive``          liveliness token of the agent's ground-station node
``S/supervisor/topology``       :class:`Topology` - graph, pinning gains, sigma_i
=============================== ===================================================

One mission over several ground-station processes (:mod:`ground_station.runtime.coordinator`) adds,
beside the contract keys:

=============================== ===================================================
``S/gs/coordinator/<zid>``      liveliness token of the mission's coordinator (one a swarm;
                                ``<zid>``: its zenoh session id)
``S/gs/mission``                :class:`MissionState` - the coordinator's stage, mission
                                clock and topology; under lockstep each one grants a step
``S/gs/shard/<name>/report``    :class:`ShardReport` - what a shard's vehicles and nodes
                                did (health, readiness, the formation record, events);
                                under lockstep the acknowledgement of a step
``S/gs/shard/<name>/alive``     liveliness token of a shard
``S/gs/launcher/kill/<id>``     queryable of ``tiltswarm up``: kills vehicle ``<id>``'s
                                process (a mission's ``kill`` fault, injected by the shard
                                that flies the agent) and answers when it is done
=============================== ===================================================

Payloads are JSON. Vectors of six are ``(x [m], y [m], z [m], roll [rad], pitch [rad],
yaw [rad])`` in local NED. Decoding checks every field and raises :class:`PayloadError`
naming what is wrong, so a node never acts on a malformed sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import orjson

DEFAULT_SWARM = "tiltswarm"


def output_key(swarm: str, agent: int) -> str:
    return f"{swarm}/agent/{agent}/output"


def alive_key(swarm: str, agent: int) -> str:
    return f"{swarm}/agent/{agent}/alive"


def topology_key(swarm: str) -> str:
    return f"{swarm}/supervisor/topology"


def coordinator_key(swarm: str, zid: str) -> str:
    return f"{swarm}/gs/coordinator/{zid}"


def mission_key(swarm: str) -> str:
    return f"{swarm}/gs/mission"


def shard_report_key(swarm: str, shard: str) -> str:
    return f"{swarm}/gs/shard/{shard}/report"


def shard_alive_key(swarm: str, shard: str) -> str:
    return f"{swarm}/gs/shard/{shard}/alive"


def kill_key(swarm: str, agent: int | str) -> str:
    return f"{swarm}/gs/launcher/kill/{agent}"


def check_name(name: str, what: str) -> str:
    """A swarm or shard name: one key chunk (no '/', no wildcard)."""
    if not name or any(c in name for c in "/*$?#"):
        raise ValueError(
            f"{what}: a non-empty name without '/', '*', '$', '?' or '#', got {name!r}"
        )
    return name


def agent_of_key(key: str) -> int:
    """The agent id in ``S/agent/<id>/...``."""
    parts = str(key).split("/")
    try:
        return int(parts[parts.index("agent") + 1])
    except (ValueError, IndexError):
        raise PayloadError(f"key {key!r} names no agent") from None


class PayloadError(ValueError):
    """A zenoh sample that does not decode into the payload its key promises."""


def _vec6(d: dict, name: str) -> tuple[float, ...]:
    v = d.get(name)
    if not isinstance(v, list) or len(v) != 6:
        raise PayloadError(f"{name} must be a list of 6 numbers")
    try:
        out = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        raise PayloadError(f"{name} must be a list of 6 numbers") from None
    if not all(math.isfinite(x) for x in out):
        raise PayloadError(f"{name} has a NaN or infinite entry")
    return out


@dataclass(frozen=True)
class AgentOutput:
    """``y`` (6,) measured output [m, rad]; ``h`` (6,) formation offset [m, rad];
    ``time_s`` simulation time of the measurement [s]; ``step`` lockstep step (-1: none)."""

    agent: int
    time_s: float
    y: tuple[float, ...]
    h: tuple[float, ...]
    step: int = -1
    #: the vehicle's last HEARTBEAT as the node saw it: its age [s] when this was sent (inf:
    #: never), ``system_status`` and ``custom_mode`` (-1: unknown) - so that a supervisor in
    #: another process judges this agent's health too
    heartbeat_age_s: float = float("inf")
    system_status: int = -1
    mode: int = -1

    def encode(self) -> bytes:
        return orjson.dumps(
            {
                "agent": self.agent,
                "time_s": self.time_s,
                "y": list(self.y),
                "h": list(self.h),
                "step": self.step,
                "heartbeat_age_s": self.heartbeat_age_s
                if math.isfinite(self.heartbeat_age_s)
                else None,
                "system_status": self.system_status,
                "mode": self.mode,
            }
        )

    @classmethod
    def decode(cls, data: bytes) -> AgentOutput:
        try:
            d = orjson.loads(data)
        except orjson.JSONDecodeError as exc:
            raise PayloadError(f"agent output is not JSON: {exc}") from None
        if not isinstance(d, dict):
            raise PayloadError("agent output must be a JSON object")
        try:
            agent, t, step = int(d["agent"]), float(d["time_s"]), int(d.get("step", -1))
            age = d.get("heartbeat_age_s")
            age = float("inf") if age is None else float(age)
            status, mode = int(d.get("system_status", -1)), int(d.get("mode", -1))
        except (KeyError, TypeError, ValueError):
            raise PayloadError(
                "agent output needs integer agent, step, status, mode and numeric times"
            ) from None
        if not math.isfinite(t) or math.isnan(age) or age < 0:
            raise PayloadError("time_s is not finite or heartbeat_age_s is negative")
        return cls(agent, t, _vec6(d, "y"), _vec6(d, "h"), step, age, status, mode)


@dataclass(frozen=True)
class Topology:
    """The supervisor's decision: ``agents`` in use, undirected weighted ``edges``
    ``(i, j, a_ij)``, ``pinning`` g_i, ``sigma`` sigma_i per agent, and why."""

    version: int
    agents: tuple[int, ...]
    edges: tuple[tuple[int, int, float], ...]
    pinning: dict[int, float]
    sigma: dict[int, float]
    reason: str = ""

    def to_dict(self) -> dict:
        """The JSON object of :meth:`encode` (also the ground-station log's record)."""
        return {
            "version": self.version,
            "agents": list(self.agents),
            "edges": [list(e) for e in self.edges],
            "pinning": {str(k): v for k, v in self.pinning.items()},
            "sigma": {str(k): v for k, v in self.sigma.items()},
            "reason": self.reason,
        }

    def encode(self) -> bytes:
        return orjson.dumps(self.to_dict())

    @classmethod
    def decode(cls, data: bytes) -> Topology:
        try:
            d = orjson.loads(data)
            agents = tuple(int(a) for a in d["agents"])
            edges = tuple((int(i), int(j), float(w)) for i, j, w in d["edges"])
            pinning = {int(k): float(v) for k, v in d["pinning"].items()}
            sigma = {int(k): float(v) for k, v in d["sigma"].items()}
            version = int(d["version"])
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as exc:
            raise PayloadError(f"topology does not decode: {type(exc).__name__}: {exc}") from None
        for i, j, w in edges:
            if i not in agents or j not in agents or not (math.isfinite(w) and w > 0):
                raise PayloadError(f"edge ({i}, {j}, {w}) joins unknown agents or has a bad weight")
        for k, v in (*pinning.items(), *sigma.items()):
            if k not in agents or not (math.isfinite(v) and v >= 0):
                raise PayloadError(f"gain for agent {k} is unknown or not a finite number >= 0")
        return cls(version, agents, edges, pinning, sigma, str(d.get("reason", "")))

    def neighbours(self, agent: int) -> dict[int, float]:
        out: dict[int, float] = {}
        for i, j, w in self.edges:
            if i == agent:
                out[j] = out.get(j, 0.0) + w
            elif j == agent:
                out[i] = out.get(i, 0.0) + w
        return out


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _obj_of(data: bytes, what: str) -> dict:
    try:
        d = orjson.loads(data)
    except orjson.JSONDecodeError as exc:
        raise PayloadError(f"{what} is not JSON: {exc}") from None
    if not isinstance(d, dict):
        raise PayloadError(f"{what} must be a JSON object")
    return d


@dataclass
class MissionState:
    """The coordinator's word to its shards (``S/gs/mission``), put every control period.

    ``stage``: the mission's stage (``connect`` ... ``done``: ground_station.runtime.station.Stage);
    ``t0_s``: the coordinator time of mission t = 0 (None before the formation flight) and
    ``t_mission_s`` the mission time when this was put [s]; ``topology``: the supervisor's
    decision in force; ``failure``: why the mission cannot go on (every shard lands, or stays on
    the ground). Lockstep: ``step`` is the step this state grants and ``time_ns`` its time,
    ``senders`` the agents whose outputs of the step every shard waits for, ``last`` the run's
    last step. ``mission_hash`` (:func:`ground_station.mission.mission_hash`): a shard that
    flies another mission refuses to start."""

    swarm: str
    mission: str
    mission_hash: str
    coordinator: str
    seq: int
    stage: str
    now_s: float
    t0_s: float | None = None
    t_mission_s: float | None = None
    topology: Topology | None = None
    failure: str | None = None
    step: int = -1
    time_ns: int = 0
    senders: tuple[int, ...] = ()
    last: bool = False

    @property
    def time_s(self) -> float:
        return self.time_ns * 1e-9

    def encode(self) -> bytes:
        return orjson.dumps(
            {
                "swarm": self.swarm,
                "mission": self.mission,
                "mission_hash": self.mission_hash,
                "coordinator": self.coordinator,
                "seq": self.seq,
                "stage": self.stage,
                "now_s": self.now_s,
                "t0_s": self.t0_s,
                "t_mission_s": self.t_mission_s,
                "topology": None if self.topology is None else self.topology.to_dict(),
                "failure": self.failure,
                "step": self.step,
                "time_ns": self.time_ns,
                "senders": list(self.senders),
                "last": self.last,
            }
        )

    @classmethod
    def decode(cls, data: bytes) -> MissionState:
        d = _obj_of(data, "mission state")
        try:
            topo = d.get("topology")
            out = cls(
                str(d["swarm"]),
                str(d["mission"]),
                str(d["mission_hash"]),
                str(d["coordinator"]),
                int(d["seq"]),
                str(d["stage"]),
                float(d["now_s"]),
                None if d.get("t0_s") is None else float(d["t0_s"]),
                None if d.get("t_mission_s") is None else float(d["t_mission_s"]),
                None if topo is None else Topology.decode(orjson.dumps(topo)),
                None if d.get("failure") is None else str(d["failure"]),
                int(d.get("step", -1)),
                int(d.get("time_ns", 0)),
                tuple(int(a) for a in d.get("senders", ())),
                d.get("last") is True,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise PayloadError(f"mission state: {type(exc).__name__}: {exc}") from None
        return out


@dataclass
class AgentHealthReport:
    """One vehicle as its shard sees it: the ages [s] of its last HEARTBEAT and of its last
    message of any kind (None: never), the HEARTBEAT's ``system_status`` and ``custom_mode``
    (-1: none yet) and how many HEARTBEATs have arrived."""

    heartbeat_age_s: float | None
    heard_age_s: float | None
    system_status: int
    mode: int
    heartbeats: int

    def to_list(self) -> list:
        return [
            self.heartbeat_age_s,
            self.heard_age_s,
            self.system_status,
            self.mode,
            self.heartbeats,
        ]

    @classmethod
    def from_list(cls, v) -> AgentHealthReport:
        hb, heard, status, mode, n = v
        return cls(
            None if hb is None else float(hb),
            None if heard is None else float(heard),
            int(status),
            int(mode),
            int(n),
        )


@dataclass
class ShardReport:
    """A shard's word to the coordinator (``S/gs/shard/<name>/report``), put every control
    period (under lockstep: at the end of each step, acknowledging it).

    ``agents``: the agents whose vehicle links and nodes the shard runs; ``stage``: the shard's
    own stage; ``configured`` / ``holding`` / ``landed``: all its vehicles connected with their
    streams set, all holding at the take-off altitude, none flying; ``error``: why it cannot
    start (a vehicle unreachable, refusing to arm, ...). ``health``: agent ->
    :class:`AgentHealthReport`. ``records``: the formation record since the last report (each
    agent's ``/gs/agent<i>`` log record, with ``agent`` and ``t_s``, ground-station time [s]);
    ``events``: its events since then (``t_s``, ``kind``, ``agent``, ``text``); ``injected``:
    agent -> mission time of the first fault it injected; ``links`` / ``rejected``: the
    cumulative link statistics (once a second, else None); ``clock``: agent -> [achieved clock
    factor, recent factor] of its vehicle (None: not measured yet); ``poses``: outside the
    formation (take-off, landing), agent -> its vehicle's pose and tilts as last streamed
    (north, east, down [m], roll, pitch, yaw [rad], then the three tilt angles [rad] if known),
    ten times a second, for the 3D view. ``deaf``: the intervals since the last report in
    which the shard did not listen to its vehicles (its loop stalled), each as [age of its
    start, age of its end] at ``now_s`` [s]: the supervisor does not count silence in them."""

    shard: str
    swarm: str
    mission: str
    mission_hash: str
    agents: tuple[int, ...]
    seq: int
    stage: str
    now_s: float
    step: int = -1
    configured: bool = False
    holding: bool = False
    landed: bool = False
    error: str | None = None
    health: dict[int, AgentHealthReport] | None = None
    records: list[dict] | None = None
    events: list[dict] | None = None
    injected: dict[int, float] | None = None
    links: dict | None = None
    rejected: dict | None = None
    clock: dict[int, list] | None = None
    poses: dict[int, list[float]] | None = None
    deaf: list[list[float]] | None = None

    def encode(self) -> bytes:
        return orjson.dumps(
            {
                "shard": self.shard,
                "swarm": self.swarm,
                "mission": self.mission,
                "mission_hash": self.mission_hash,
                "agents": list(self.agents),
                "seq": self.seq,
                "stage": self.stage,
                "now_s": self.now_s,
                "step": self.step,
                "configured": self.configured,
                "holding": self.holding,
                "landed": self.landed,
                "error": self.error,
                "health": {str(a): h.to_list() for a, h in (self.health or {}).items()},
                "records": self.records or [],
                "events": self.events or [],
                "injected": {str(a): t for a, t in (self.injected or {}).items()},
                "links": self.links,
                "rejected": self.rejected,
                "clock": {str(a): v for a, v in (self.clock or {}).items()},
                "poses": {str(a): v for a, v in (self.poses or {}).items()},
                "deaf": self.deaf or [],
            }
        )

    @classmethod
    def decode(cls, data: bytes) -> ShardReport:
        d = _obj_of(data, "shard report")
        try:
            return cls(
                str(d["shard"]),
                str(d["swarm"]),
                str(d["mission"]),
                str(d["mission_hash"]),
                tuple(int(a) for a in d["agents"]),
                int(d["seq"]),
                str(d["stage"]),
                float(d["now_s"]),
                int(d.get("step", -1)),
                d.get("configured") is True,
                d.get("holding") is True,
                d.get("landed") is True,
                None if d.get("error") is None else str(d["error"]),
                {int(a): AgentHealthReport.from_list(v) for a, v in d["health"].items()},
                list(d.get("records", [])),
                list(d.get("events", [])),
                {int(a): float(t) for a, t in d.get("injected", {}).items()},
                d.get("links"),
                d.get("rejected"),
                {int(a): v for a, v in d.get("clock", {}).items()},
                {int(a): [float(x) for x in v] for a, v in d.get("poses", {}).items()},
                [[float(a0), float(a1)] for a0, a1 in d.get("deaf", [])],
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise PayloadError(f"shard report: {type(exc).__name__}: {exc}") from None
