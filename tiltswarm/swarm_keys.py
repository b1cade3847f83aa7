"""Zenoh key expressions and payloads of the swarm (DESIGN.md contract), defined once, with units.

Under a swarm name ``S`` (default ``tiltswarm``):

=============================== ===================================================
``S/agent/<id>/output``         :class:`AgentOutput` - the agent's measured 6-DOF output
                                y_i and its formation offset h_i, stamped
``S/agent/<id>/alive``          liveliness token of the agent's ground-station node
``S/supervisor/topology``       :class:`Topology` - graph, pinning gains, sigma_i
``S/clock``                     lockstep grants (:mod:`tiltswarm.lockstep`)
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


def clock_key(swarm: str) -> str:
    return f"{swarm}/clock"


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
