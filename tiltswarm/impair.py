"""Simulated link impairment: loss, burst loss, latency with jitter, reordering, blackouts and
partitions, seeded and deterministic under the lockstep clock.

A :class:`LinkSpec` says what a link suffers; a :class:`ImpairedLink` applies it to the
messages of one direction of one link, in the order they are offered. Every decision is drawn
from a random stream seeded by ``(seed, link name)`` and consumed one draw per message, so the
n-th message of a link meets the same fate in every run with the same seed and the same
traffic: under the lockstep clock the traffic is the same, so the run is the same.

Times are simulation seconds of the side that applies the impairment: ``now_s`` for latency
(a delayed message is released by :meth:`ImpairedLink.due` once ``now_s`` reaches its due
time), ``window_s`` (mission time) for blackout windows and partitions.

Models, as network emulators define them (``tc netem`` names in brackets):

* random loss ``loss_pct`` [loss random]: each message lost with that probability;
* burst loss [loss gemodel]: the Gilbert-Elliott chain, state good or bad, moving good -> bad
  with ``p_enter_pct`` and bad -> good with ``p_exit_pct`` per message, losing
  ``loss_good_pct`` / ``loss_bad_pct`` of the messages in each state; mean burst length
  ``100 / p_exit_pct`` messages;
* latency ``latency_ms`` with uniform jitter +- ``jitter_ms`` [delay]; messages keep their
  order (a queue, like a radio link) unless ``reorder_pct`` > 0: that share of the messages is
  held ``reorder_ms`` longer and the ones behind it overtake [reorder];
* blackout windows ``blackouts = [(t_s, duration_s), ...]``: everything lost;
* partitions (zenoh only): ``[(t_s, duration_s, groups)]`` - no message between agents of
  different groups while one is in force.
"""

from __future__ import annotations

import heapq
import math
import random
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace

_BURST_KEYS = ("p_enter_pct", "p_exit_pct", "loss_good_pct", "loss_bad_pct")


class LinkSpecError(ValueError):
    """A link impairment that cannot be: the message names the field and the value."""


@dataclass(frozen=True)
class Burst:
    """Gilbert-Elliott burst loss (percentages per message)."""

    p_enter_pct: float
    p_exit_pct: float
    loss_good_pct: float = 0.0
    loss_bad_pct: float = 100.0


@dataclass(frozen=True)
class LinkSpec:
    loss_pct: float = 0.0
    burst: Burst | None = None
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder_pct: float = 0.0
    reorder_ms: float = 40.0
    blackouts: tuple[tuple[float, float], ...] = ()

    @property
    def active(self) -> bool:
        return bool(
            self.loss_pct
            or self.burst
            or self.latency_ms
            or self.jitter_ms
            or self.reorder_pct
            or self.blackouts
        )

    @property
    def mean_delay_s(self) -> float:
        return 1e-3 * (self.latency_ms + self.reorder_pct / 100.0 * self.reorder_ms)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["blackouts"] = [list(b) for b in self.blackouts]
        return d

    def describe(self) -> str:
        parts = []
        if self.loss_pct:
            parts.append(f"{self.loss_pct:g} % loss")
        if self.burst:
            b = self.burst
            parts.append(
                f"bursts (enter {b.p_enter_pct:g} %, leave {b.p_exit_pct:g} %, "
                f"lose {b.loss_bad_pct:g} % in a burst)"
            )
        if self.latency_ms or self.jitter_ms:
            parts.append(f"{self.latency_ms:g} +- {self.jitter_ms:g} ms")
        if self.reorder_pct:
            parts.append(f"{self.reorder_pct:g} % held {self.reorder_ms:g} ms (reordered)")
        for t, d in self.blackouts:
            parts.append(f"blackout {t:g}-{t + d:g} s")
        return ", ".join(parts) or "none"

    # -------------------------------------------------------------------- reading
    @classmethod
    def from_mapping(cls, d: Mapping, what: str = "link") -> LinkSpec:
        """From a mission table (``{loss_pct = 20, latency_ms = 200, ...}``)."""
        known = {f for f in cls.__dataclass_fields__}
        extra = set(d) - known
        if extra:
            raise LinkSpecError(
                f"{what}: unknown key {sorted(extra)[0]!r} (expected {', '.join(sorted(known))})"
            )
        kw: dict = {}
        for k in ("loss_pct", "latency_ms", "jitter_ms", "reorder_pct", "reorder_ms"):
            if k in d:
                kw[k] = _number(d[k], f"{what}.{k}")
        if "burst" in d:
            b = d["burst"]
            if not isinstance(b, Mapping):
                raise LinkSpecError(f"{what}.burst: expected a table {{p_enter_pct, p_exit_pct}}")
            bk = {"p_enter_pct", "p_exit_pct", "loss_good_pct", "loss_bad_pct"}
            if set(b) - bk or not {"p_enter_pct", "p_exit_pct"} <= set(b):
                raise LinkSpecError(
                    f"{what}.burst: expected keys p_enter_pct, p_exit_pct "
                    f"[, loss_good_pct, loss_bad_pct], got {sorted(b)}"
                )
            kw["burst"] = Burst(**{k: _number(v, f"{what}.burst.{k}") for k, v in b.items()})
        if "blackouts" in d:
            kw["blackouts"] = _windows(d["blackouts"], f"{what}.blackouts")
        spec = cls(**kw)
        spec.check(what)
        return spec

    @classmethod
    def parse(cls, text: str, what: str = "--link") -> LinkSpec:
        """From the command line: ``loss=20,latency=200,jitter=50,reorder=5,
        burst=2:30[:0:100],blackout=22+3`` (percent, milliseconds, seconds)."""
        names = {
            "loss": "loss_pct",
            "latency": "latency_ms",
            "jitter": "jitter_ms",
            "reorder": "reorder_pct",
            "reorder_delay": "reorder_ms",
        }
        d: dict = {}
        blackouts = []
        for item in filter(None, (s.strip() for s in text.split(","))):
            key, eq, val = item.partition("=")
            if not eq:
                raise LinkSpecError(f"{what} {text!r}: {item!r} is not KEY=VALUE")
            if key in names:
                d[names[key]] = _parse_float(val, f"{what} {key}")
            elif key == "burst":
                parts = [_parse_float(v, f"{what} burst") for v in val.split(":")]
                if len(parts) not in (2, 4):
                    raise LinkSpecError(
                        f"{what} burst={val!r}: expected P_ENTER:P_EXIT[:LOSS_GOOD:LOSS_BAD] (%)"
                    )
                d["burst"] = dict(zip(_BURST_KEYS, parts, strict=False))
            elif key == "blackout":
                t, plus, dur = val.partition("+")
                if not plus:
                    raise LinkSpecError(f"{what} blackout={val!r}: expected T+DURATION (s)")
                blackouts.append(
                    [_parse_float(t, f"{what} blackout"), _parse_float(dur, f"{what} blackout")]
                )
            else:
                raise LinkSpecError(
                    f"{what} {text!r}: unknown key {key!r} (expected loss, burst, latency, "
                    "jitter, reorder, reorder_delay, blackout)"
                )
        if blackouts:
            d["blackouts"] = blackouts
        return cls.from_mapping(d, what)

    def check(self, what: str) -> None:
        for k in ("loss_pct", "reorder_pct"):
            _pct(getattr(self, k), f"{what}.{k}")
        for k in ("latency_ms", "jitter_ms", "reorder_ms"):
            v = getattr(self, k)
            if not (math.isfinite(v) and 0.0 <= v <= 60_000.0):
                raise LinkSpecError(f"{what}.{k}: {v} must be in [0, 60000] ms")
        if self.jitter_ms > self.latency_ms:
            raise LinkSpecError(
                f"{what}.jitter_ms: {self.jitter_ms} exceeds latency_ms {self.latency_ms} "
                "(a message cannot arrive before it is sent)"
            )
        if self.burst is not None:
            b = self.burst
            for k, v in asdict(b).items():
                _pct(v, f"{what}.burst.{k}")
            if b.p_exit_pct <= 0:
                raise LinkSpecError(f"{what}.burst.p_exit_pct: must be > 0 (a burst must end)")


def _number(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise LinkSpecError(f"{what}: expected a number, got {v!r}")
    return float(v)


def _parse_float(s: str, what: str) -> float:
    try:
        return float(s)
    except ValueError:
        raise LinkSpecError(f"{what}: {s!r} is not a number") from None


def _pct(v: float, what: str) -> None:
    if not (math.isfinite(v) and 0.0 <= v <= 100.0):
        raise LinkSpecError(f"{what}: {v} must be a percentage in [0, 100]")


def _windows(v, what: str) -> tuple[tuple[float, float], ...]:
    if not isinstance(v, Sequence) or isinstance(v, str):
        raise LinkSpecError(f"{what}: expected a list of [t_s, duration_s]")
    out = []
    for i, w in enumerate(v):
        if not isinstance(w, Sequence) or len(w) != 2:
            raise LinkSpecError(f"{what}[{i}]: expected [t_s, duration_s], got {w!r}")
        t, d = _number(w[0], f"{what}[{i}]"), _number(w[1], f"{what}[{i}]")
        if not (math.isfinite(t) and math.isfinite(d) and d > 0):
            raise LinkSpecError(f"{what}[{i}]: t must be finite and duration positive")
        out.append((t, d))
    return tuple(sorted(out))


def in_window(windows: Iterable[tuple[float, float]], t_s: float) -> bool:
    return any(t0 <= t_s < t0 + d for t0, d in windows)


# ------------------------------------------------------------------------------ partitions
@dataclass(frozen=True)
class Partition:
    """From ``t_s`` for ``duration_s``: agents hear only the agents of their own group
    (an agent in no group is alone)."""

    t_s: float
    duration_s: float
    groups: tuple[frozenset[int], ...]

    def separates(self, a: int, b: int, t_s: float) -> bool:
        if not self.t_s <= t_s < self.t_s + self.duration_s:
            return False
        return not any(a in g and b in g for g in self.groups)

    def to_dict(self) -> dict:
        return {
            "t_s": self.t_s,
            "duration_s": self.duration_s,
            "groups": [sorted(g) for g in self.groups],
        }

    @classmethod
    def from_mapping(cls, d: Mapping, what: str) -> Partition:
        if set(d) != {"t", "duration_s", "groups"}:
            raise LinkSpecError(f"{what}: expected keys t, duration_s, groups, got {sorted(d)}")
        (t, dur) = _windows([[d["t"], d["duration_s"]]], what)[0]
        g = d["groups"]
        if not isinstance(g, Sequence) or len(g) < 2:
            raise LinkSpecError(f"{what}.groups: expected at least two lists of agents")
        groups = []
        seen: set[int] = set()
        for i, grp in enumerate(g):
            if not isinstance(grp, Sequence) or not all(
                isinstance(a, int) and not isinstance(a, bool) for a in grp
            ):
                raise LinkSpecError(f"{what}.groups[{i}]: expected a list of agent ids")
            if seen & set(grp):
                raise LinkSpecError(f"{what}.groups: agent {sorted(seen & set(grp))[0]} twice")
            seen |= set(grp)
            groups.append(frozenset(grp))
        return cls(t, dur, tuple(groups))


# ------------------------------------------------------------------------------ the model
@dataclass
class ImpairStats:
    """What an impaired link did to its traffic (cumulative)."""

    offered: int = 0
    delivered: int = 0
    lost_random: int = 0
    lost_burst: int = 0
    lost_blackout: int = 0
    lost_partition: int = 0
    delayed: int = 0
    reordered: int = 0
    delay_sum_s: float = 0.0
    delay_max_s: float = 0.0

    @property
    def lost(self) -> int:
        return self.lost_random + self.lost_burst + self.lost_blackout + self.lost_partition

    def to_dict(self) -> dict:
        d = asdict(self)
        d["lost"] = self.lost
        d["loss_pct"] = 100.0 * self.lost / self.offered if self.offered else 0.0
        d["mean_delay_ms"] = 1e3 * self.delay_sum_s / self.delivered if self.delivered else 0.0
        return d


@dataclass
class ImpairedLink:
    """One direction of one link. ``offer(item, now_s, window_s)`` takes a message in;
    ``due(now_s)`` returns, in delivery order, every message whose time has come.

    With no latency configured a message that survives is due at once (``offer`` returns it
    and nothing is queued)."""

    name: str
    spec: LinkSpec
    seed: int = 0
    partitions: tuple[Partition, ...] = ()
    ends: tuple[int, int] | None = None  # (sender, receiver) agents, for partitions
    stats: ImpairStats = field(default_factory=ImpairStats)

    def __post_init__(self) -> None:
        self._rng = random.Random(f"tiltswarm-link/{self.seed}/{self.name}")
        self._bad = False
        self._queue: list[tuple[float, int, object]] = []
        self._n = 0
        self._last_due = -math.inf

    def _fate(self, window_s: float) -> str | None:
        """Why the next message is lost (None: it is not). Draws the same number of random
        values for every message, whatever happens to it, so one decision never shifts the
        stream of the next."""
        r = self._rng
        u_loss, u_ge, u_ge_loss = r.random(), r.random(), r.random()
        s = self.spec
        why = None
        if s.burst is not None:
            b = s.burst
            self._bad = (
                (u_ge >= b.p_exit_pct / 100.0) if self._bad else (u_ge < b.p_enter_pct / 100.0)
            )
            if u_ge_loss < (b.loss_bad_pct if self._bad else b.loss_good_pct) / 100.0:
                why = "burst"
        if u_loss < s.loss_pct / 100.0:
            why = why or "random"
        if s.blackouts and in_window(s.blackouts, window_s):
            why = "blackout"
        if self.ends is not None and any(
            p.separates(self.ends[0], self.ends[1], window_s) for p in self.partitions
        ):
            why = "partition"
        return why

    def _delay_s(self) -> tuple[float, bool]:
        r = self._rng
        u_jit, u_re = r.random(), r.random()
        s = self.spec
        d = s.latency_ms + (2.0 * u_jit - 1.0) * s.jitter_ms
        held = u_re < s.reorder_pct / 100.0
        if held:
            d += s.reorder_ms
        return max(0.0, d) * 1e-3, held

    def offer(self, item, now_s: float, window_s: float | None = None) -> list:
        """Take ``item`` in at ``now_s``; returns the messages due now (see :meth:`due`)."""
        st = self.stats
        st.offered += 1
        why = self._fate(now_s if window_s is None else window_s)
        delay, held = self._delay_s()
        if why is not None:
            setattr(st, f"lost_{why}", getattr(st, f"lost_{why}") + 1)
            return self.due(now_s)
        due = now_s + delay
        if held:
            st.reordered += 1
        else:  # in order: never before the message ahead of it (held ones excepted)
            due = max(due, self._last_due)
            self._last_due = due
        if due <= now_s and not self._queue:
            self._account(0.0)
            return [item]
        st.delayed += 1
        self._n += 1
        heapq.heappush(self._queue, (due, self._n, item, now_s))
        return self.due(now_s)

    def due(self, now_s: float) -> list:
        out = []
        q = self._queue
        while q and q[0][0] <= now_s + 1e-9:
            due, _, item, t_in = heapq.heappop(q)
            self._account(max(0.0, due - t_in))
            out.append(item)
        return out

    def _account(self, delay_s: float) -> None:
        st = self.stats
        st.delivered += 1
        st.delay_sum_s += delay_s
        st.delay_max_s = max(st.delay_max_s, delay_s)

    @property
    def queued(self) -> int:
        return len(self._queue)


# ------------------------------------------------------------------------------ a network
@dataclass(frozen=True)
class LinkPlan:
    """Every link of a swarm: the MAVLink link of each agent (``mavlink[a]``, both ways) and
    the zenoh links between nodes (``zenoh``: every node-to-node link), plus partitions.

    Mission file::

        [links]
        seed = 7
        mavlink = { loss_pct = 20 }           # every vehicle <-> ground-station link
        zenoh = { latency_ms = 50 }           # every node -> node link
        [links.agent.2]                       # agent 2's MAVLink link (over `mavlink`)
        blackouts = [[22.0, 3.0]]
        [[links.partition]]
        t = 20.0
        duration_s = 5.0
        groups = [[1, 2, 3], [4, 5, 6]]
    """

    seed: int = 0
    mavlink: LinkSpec = field(default_factory=LinkSpec)
    zenoh: LinkSpec = field(default_factory=LinkSpec)
    agent: Mapping[int, LinkSpec] = field(default_factory=dict)
    partitions: tuple[Partition, ...] = ()

    @property
    def active(self) -> bool:
        return (
            self.mavlink.active
            or self.zenoh.active
            or any(s.active for s in self.agent.values())
            or bool(self.partitions)
        )

    def mavlink_for(self, agent: int) -> LinkSpec:
        return self.agent.get(agent, self.mavlink)

    def mavlink_link(self, agent: int, direction: str) -> ImpairedLink | None:
        """``direction``: ``up`` (ground station -> vehicle) or ``down``."""
        spec = self.mavlink_for(agent)
        if not spec.active:
            return None
        return ImpairedLink(f"mavlink/{agent}/{direction}", spec, self.seed)

    def zenoh_link(self, sender: int, receiver: int) -> ImpairedLink | None:
        if not (self.zenoh.active or self.partitions):
            return None
        return ImpairedLink(
            f"zenoh/{sender}->{receiver}",
            self.zenoh,
            self.seed,
            self.partitions,
            (sender, receiver),
        )

    def worst_mavlink_delay_s(self, agents: Iterable[int]) -> float:
        return max(
            (
                self.mavlink_for(a).mean_delay_s + self.mavlink_for(a).jitter_ms * 1e-3
                for a in agents
            ),
            default=0.0,
        )

    def loop_delay_s(self, agents: Iterable[int]) -> float:
        """The extra delay the formation loop sees: telemetry down, the neighbours' outputs
        over zenoh, the setpoint up (latency + jitter bound, reordering hold on average)."""
        z = self.zenoh.mean_delay_s + self.zenoh.jitter_ms * 1e-3 if self.zenoh.active else 0.0
        return 2.0 * self.worst_mavlink_delay_s(agents) + z

    def describe(self) -> str:
        parts = [f"seed {self.seed}"]
        if self.mavlink.active:
            parts.append(f"MAVLink: {self.mavlink.describe()}")
        if self.zenoh.active:
            parts.append(f"zenoh: {self.zenoh.describe()}")
        parts += [f"agent {a} MAVLink: {s.describe()}" for a, s in sorted(self.agent.items())]
        for p in self.partitions:
            groups = " | ".join(",".join(map(str, sorted(g))) for g in p.groups)
            parts.append(f"partition {groups} at {p.t_s:g} s for {p.duration_s:g} s")
        return "; ".join(parts)

    def to_dict(self) -> dict:
        return {
            "seed": self.seed,
            "mavlink": self.mavlink.to_dict(),
            "zenoh": self.zenoh.to_dict(),
            "agent": {str(a): s.to_dict() for a, s in self.agent.items()},
            "partitions": [p.to_dict() for p in self.partitions],
        }

    @classmethod
    def from_mapping(cls, d: Mapping, agents: Iterable[int] = ()) -> LinkPlan:
        known = {"seed", "mavlink", "zenoh", "agent", "partition", "all"}
        extra = set(d) - known
        if extra:
            raise LinkSpecError(
                f"links: unknown key {sorted(extra)[0]!r} (expected {', '.join(sorted(known))})"
            )
        seed = d.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise LinkSpecError(f"links.seed: expected an integer, got {seed!r}")
        base = dict(d.get("all", {}))
        mav = LinkSpec.from_mapping({**base, **d.get("mavlink", {})}, "links.mavlink")
        zen = LinkSpec.from_mapping({**base, **d.get("zenoh", {})}, "links.zenoh")
        per: dict[int, LinkSpec] = {}
        agent_ids = set(agents)
        for k, v in dict(d.get("agent", {})).items():
            try:
                a = int(k)
            except ValueError:
                raise LinkSpecError(f"links.agent.{k}: not an agent id") from None
            if agent_ids and a not in agent_ids:
                raise LinkSpecError(f"links.agent.{k}: agent {a} is not in the mission")
            if not isinstance(v, Mapping):
                raise LinkSpecError(f"links.agent.{k}: expected a table")
            per[a] = LinkSpec.from_mapping(
                {**base, **d.get("mavlink", {}), **v}, f"links.agent.{k}"
            )
        parts = d.get("partition", [])
        if not isinstance(parts, Sequence):
            raise LinkSpecError("links.partition: expected [[links.partition]] tables")
        partitions = []
        for i, p in enumerate(parts):
            if not isinstance(p, Mapping):
                raise LinkSpecError(f"links.partition[{i}]: expected a table")
            part = Partition.from_mapping(p, f"links.partition[{i}]")
            unknown = set().union(*part.groups) - agent_ids if agent_ids else set()
            if unknown:
                raise LinkSpecError(
                    f"links.partition[{i}].groups: agent {sorted(unknown)[0]} not in the mission"
                )
            partitions.append(part)
        return cls(seed, mav, zen, per, tuple(partitions))

    def with_cli(self, items: Sequence[str], agents: Iterable[int] = ()) -> LinkPlan:
        """Apply ``--link WHICH:SPEC`` items: WHICH is ``all``, ``mavlink``, ``zenoh`` or an
        agent id (its MAVLink link); SPEC as :meth:`LinkSpec.parse`."""
        plan = self
        agent_ids = set(agents)
        for item in items:
            which, colon, text = item.partition(":")
            if not colon:
                raise LinkSpecError(f"--link {item!r}: expected WHICH:SPEC, e.g. all:loss=20")
            spec = LinkSpec.parse(text, f"--link {which}")
            if which == "all":
                plan = replace(plan, mavlink=spec, zenoh=spec, agent={})
            elif which == "mavlink":
                plan = replace(plan, mavlink=spec, agent={})
            elif which == "zenoh":
                plan = replace(plan, zenoh=spec)
            else:
                try:
                    a = int(which)
                except ValueError:
                    raise LinkSpecError(
                        f"--link {item!r}: WHICH must be all, mavlink, zenoh or an agent id"
                    ) from None
                if agent_ids and a not in agent_ids:
                    raise LinkSpecError(f"--link {item!r}: agent {a} is not in the mission")
                plan = replace(plan, agent={**plan.agent, a: spec})
        return plan
