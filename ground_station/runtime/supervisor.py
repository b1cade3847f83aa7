"""The supervisor: the decision-making unit of paper Section 6.2, pure (no sockets).

Consumes (from the ground station that owns it): each agent's MAVLink HEARTBEAT (arrival time
on the ground-station clock, ``system_status``, ``custom_mode``), the arrival time of any other
message from its vehicle, and the zenoh liveliness of its formation node.
Publishes: :class:`~tiltswarm.swarm_keys.Topology` decisions (the caller puts them on
``S/supervisor/topology``) and an event list with the reason of every decision.

An agent is *lost* when any of these holds (the first one found is the reason):

- the link silent - no HEARTBEAT nor any other message - for ``missed_heartbeats /
  heartbeat_rate_hz`` seconds *while the station was listening* (the mission's window: a
  random loss of a few heartbeats on a lossy link is not a loss while the telemetry streams
  get through);
- no HEARTBEAT (which carries the status) for three windows, counted the same way, while other
  messages arrive;
- its vehicle reports ``system_status`` EMERGENCY (hardware fault) or CRITICAL (a failsafe);
- its node's liveliness token is gone;
- its vehicle left OFFBOARD (it is not flying the formation law any more).

The station tells the supervisor when it was not listening (:meth:`Supervisor.deaf`: its loop
did not look at its sockets - a long tick, a collection, the scheduler, a SIGSTOP): silence in
those intervals is not counted against a vehicle, so a station that pauses does not declare
its swarm lost, and a vehicle that really went silent during the pause is declared one window
of listening after it (messages are stamped with their kernel arrival, so what came in during
the pause counts at its time). For :data:`STALL_MODE_GRACE_S` after a pause of a window or
more, a vehicle out of OFFBOARD is not a fault: it held on its own rule while the station was
away, and the station takes it back.

On a loss: ``sigma_i = 0`` at once (Proposition 1: the agent is open-loop and drops out), then,
at the next update (one control period later, so that agents lost in the same or adjacent
ticks make one change), a new topology over the healthy agents from
:func:`ground_station.analysis.reconfigure.reconfigure` -
connected, pinned, re-checked by the design's sigma* gate before it is applied. If the gate
refuses, every healthy agent is pinned and the gate asked again; if it still refuses, the
sigma_i = 0 topology stays and the refusal is logged. An agent whose vehicle again beats,
reports ACTIVE, flies OFFBOARD and whose node is alive, for one whole heartbeat window,
rejoins; its edges and pinning come back from the mission graph.

The supervisor also watches the formation itself (:class:`DivergenceDetector`, fed each agent's
error to its slot every control period): a formation that diverges - an oscillation that grows
or does not decay, an error that grows window after window, a vehicle below the altitude floor
- is *diverged*. Then every sigma_i goes to 0 at once (each vehicle holds where it is), no
topology is decided any more, and the ground station holds the swarm, then lands it
(``docs/formation.md``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from itertools import pairwise

from ground_station.analysis.reconfigure import reconfigure
from ground_station.mission import Mission
from tiltswarm.swarm_keys import Topology

MAV_STATE_ACTIVE, MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 4, 5, 6
MODE_OFFBOARD = 3
#: Telemetry that keeps coming while the HEARTBEATs (with the vehicle's status) do not: lost
#: after this many windows.
HEARTBEAT_WINDOWS = 3
#: After a station pause of a heartbeat window or more, a vehicle out of OFFBOARD is not a
#: fault for this long [s of ground-station time] (it held on its own timeout; the shard asks
#: it back to OFFBOARD with its next setpoint, RETRY_S apart).
STALL_MODE_GRACE_S = 1.5
#: Deaf intervals are kept this many heartbeat windows back (the longest silence a rule looks
#: at is HEARTBEAT_WINDOWS windows).
DEAF_KEEP_WINDOWS = 2 * HEARTBEAT_WINDOWS + 2


def merge_interval(spans: list[tuple[float, float]], t0: float, t1: float) -> None:
    """Add ``[t0, t1]`` to the sorted, disjoint ``spans`` in place (merging overlaps)."""
    if t1 <= t0:
        return
    out: list[tuple[float, float]] = []
    placed = False
    for a, b in spans:
        if b < t0 or placed:
            out.append((a, b))
        elif a > t1:
            out.append((t0, t1))
            out.append((a, b))
            placed = True
        else:
            t0, t1 = min(a, t0), max(b, t1)
    if not placed:
        out.append((t0, t1))
    spans[:] = sorted(out)


def overlap(spans: list[tuple[float, float]], t0: float, t1: float) -> float:
    """How much of ``[t0, t1]`` the disjoint ``spans`` cover."""
    return sum(max(0.0, min(b, t1) - max(a, t0)) for a, b in spans)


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
    kind: str  # "lost" | "rejoined" | "topology" | "refused" | "diverged"
    agent: int | None
    reason: str


@dataclass
class Loss:
    agent: int
    t_last_heard_s: float
    t_detected_s: float
    reason: str
    t_rejoined_s: float | None = None


#: The divergence rule (:class:`DivergenceDetector`). An oscillation: a swing is a move of one
#: position channel of an agent's slot error from one extremum to the next of at least
#: SWING_M (peak to peak, with that much hysteresis); SWINGS of them within SWING_WINDOW_S
#: whose last is at least SWING_DECAY of the largest (growing, or not decaying) trip.
SWING_M = 0.2
SWINGS = 5
SWING_WINDOW_S = 8.0
SWING_DECAY = 0.8
#: Growth: the largest error in each of GROWTH_WINDOWS consecutive windows of GROWTH_WINDOW_S
#: at least GROWTH times the one before, the first at least GROWTH_START_M (out of the 5 cm
#: settling band: an error that rises from a settled formation - the transient after agents
#: rejoin and the slots re-space - is not a divergence until it keeps growing from there), the
#: last at least GROWTH_FLOOR_M.
GROWTH_WINDOW_S = 1.0
GROWTH_WINDOWS = 3
GROWTH = 1.25
GROWTH_FLOOR_M = 0.3
GROWTH_START_M = 0.05
#: A vehicle flying the formation lower than this above its take-off point [m].
ALTITUDE_FLOOR_M = 0.5
#: A slot error that changes faster than this between two samples [m/s] is a jump of the slot
#: (a formation step, re-spaced offsets), not a flight: that agent's history starts again.
JUMP_SPEED_M_S = 5.0


@dataclass(frozen=True)
class Trip:
    """One agent's divergence as the detector saw it: ``rule`` is ``oscillation``, ``growth``
    or ``altitude``; ``figure`` the growth factor (oscillation: last swing / first swing;
    growth: last window / first) or the altitude [m]."""

    t_s: float
    agent: int
    rule: str
    figure: float
    text: str


class _Swings:
    """The confirmed extrema of one channel (peak detection with hysteresis ``swing_m``)."""

    def __init__(self, swing_m: float, keep: int) -> None:
        self.swing_m = swing_m
        self.lo = self.hi = self.ext = None  # (t, value)
        self.dir = 0
        self.extrema: deque[tuple[float, float]] = deque(maxlen=keep)

    def add(self, t: float, v: float) -> bool:
        """One sample; True when it confirms an extremum."""
        if self.dir == 0:
            if self.lo is None:
                self.lo = self.hi = (t, v)
                return False
            self.lo = min(self.lo, (t, v), key=lambda p: p[1])
            self.hi = max(self.hi, (t, v), key=lambda p: p[1])
            if self.hi[1] - self.lo[1] < self.swing_m:
                return False
            first, last = sorted((self.lo, self.hi))
            self.extrema.append(first)
            self.dir, self.ext = (1 if last is self.hi else -1), last
            return True
        if (v - self.ext[1]) * self.dir > 0:
            self.ext = (t, v)
        elif (self.ext[1] - v) * self.dir >= self.swing_m:
            self.extrema.append(self.ext)
            self.dir, self.ext = -self.dir, (t, v)
            return True
        return False


class _Track:
    def __init__(self, d: DivergenceDetector) -> None:
        self.window = None
        self.last: tuple[float, tuple[float, ...]] | None = None
        self.wmax = 0.0
        self.envelopes: deque[float] = deque(maxlen=d.growth_windows + 1)
        self.channels = [_Swings(d.swing_m, d.swings + 1) for _ in range(3)]


@dataclass
class DivergenceDetector:
    """Is the formation diverging? Fed each agent's slot error ``y - (r + h_i)`` (x, y, z) and
    altitude every control period while it flies the formation; :meth:`add` returns a
    :class:`Trip` (None: nothing seen). Three rules (constants above):

    - *oscillation*: ``swings`` swings of one channel, each at least ``swing_m`` peak to peak,
      within ``swing_window_s``, the last at least ``swing_decay`` times the largest: a
      stable loop's overshoot decays faster than that, a loop past sigma* oscillates on or grows
      (the SITL's speed limits and the law's clip turn the linear growth into a limit cycle);
    - *growth*: the error's envelope (its largest value per window of ``growth_window_s``)
      grows by ``growth`` or more ``growth_windows`` windows in a row, from ``growth_start_m``
      or more to ``growth_floor_m`` or more: a divergence without oscillation (a DC loop gain
      above 1);
    - *altitude*: below ``altitude_floor_m`` above the take-off point.

    A formation step is a commanded jump of every slot: the history starts again at each of
    ``steps`` (mission times) and at :meth:`restart` (a new topology re-spaces the slots).
    An agent that does not fly the formation is forgotten until it flies again.
    """

    steps: Iterable[float] = ()
    swing_m: float = SWING_M
    swings: int = SWINGS
    swing_window_s: float = SWING_WINDOW_S
    swing_decay: float = SWING_DECAY
    growth_window_s: float = GROWTH_WINDOW_S
    growth_windows: int = GROWTH_WINDOWS
    growth: float = GROWTH
    growth_floor_m: float = GROWTH_FLOOR_M
    growth_start_m: float = GROWTH_START_M
    altitude_floor_m: float = ALTITUDE_FLOOR_M
    jump_speed_m_s: float = JUMP_SPEED_M_S

    def __post_init__(self) -> None:
        self.steps = sorted(float(t) for t in self.steps)
        self._next_step = 0
        self._tracks: dict[int, _Track] = {}

    def restart(self) -> None:
        """Forget every agent's history (the slots jumped)."""
        self._tracks.clear()

    def add(
        self, agent: int, t_s: float, d_xyz, flying: bool = True, altitude_m: float = math.inf
    ) -> Trip | None:
        while self._next_step < len(self.steps) and t_s >= self.steps[self._next_step] - 1e-9:
            self._next_step += 1
            self.restart()
        if not flying:
            self._tracks.pop(agent, None)
            return None
        if altitude_m < self.altitude_floor_m:
            return Trip(
                t_s,
                agent,
                "altitude",
                altitude_m,
                f"agent {agent} at {altitude_m:.2f} m, below the floor of "
                f"{self.altitude_floor_m:g} m",
            )
        tr = self._tracks.get(agent)
        if tr is not None and tr.last is not None:
            dt = t_s - tr.last[0]
            jump = max(abs(float(v) - w) for v, w in zip(d_xyz, tr.last[1], strict=True))
            if dt <= 0 or jump > self.jump_speed_m_s * dt:
                tr = None  # faster than a vehicle flies: the slot jumped, start again
        if tr is None:
            tr = self._tracks[agent] = _Track(self)
        tr.last = (t_s, tuple(float(v) for v in d_xyz))
        err = math.sqrt(sum(v * v for v in d_xyz))
        w = math.floor(t_s / self.growth_window_s + 1e-9)
        if tr.window is None:
            tr.window, tr.wmax = w, err
        elif w != tr.window:
            tr.envelopes.append(tr.wmax)
            tr.window, tr.wmax = w, err
            trip = self._growth(agent, t_s, tr.envelopes)
            if trip is not None:
                return trip
        else:
            tr.wmax = max(tr.wmax, err)
        for k, sw in enumerate(tr.channels):
            if sw.add(t_s, float(d_xyz[k])):
                trip = self._oscillation(agent, t_s, "xyz"[k], sw.extrema)
                if trip is not None:
                    return trip
        return None

    def _growth(self, agent: int, t_s: float, env) -> Trip | None:
        n = self.growth_windows
        if len(env) < n + 1 or env[-1] < self.growth_floor_m:
            return None
        e = list(env)[-(n + 1) :]
        if e[0] < self.growth_start_m:
            return None
        if not all(e[k + 1] >= self.growth * e[k] for k in range(n)):
            return None
        fig = e[-1] / max(e[0], 1e-9)
        return Trip(
            t_s,
            agent,
            "growth",
            fig,
            f"agent {agent}: error x{fig:.2f} in {n} windows of {self.growth_window_s:g} s "
            f"({e[0]:.2f} -> {e[-1]:.2f} m)",
        )

    def _oscillation(self, agent: int, t_s: float, ch: str, ext) -> Trip | None:
        if len(ext) < self.swings + 1:
            return None
        pts = list(ext)
        span = pts[-1][0] - pts[0][0]
        if span > self.swing_window_s:
            return None
        sw = [abs(b[1] - a[1]) for a, b in pairwise(pts)]
        if sw[-1] < self.swing_decay * max(sw):
            return None
        fig = sw[-1] / sw[0]
        return Trip(
            t_s,
            agent,
            "oscillation",
            fig,
            f"agent {agent}: {len(sw)} swings of {min(sw):.2f}-{max(sw):.2f} m in {ch} within "
            f"{span:.1f} s, last / first x{fig:.2f}",
        )


@dataclass(frozen=True)
class Divergence:
    """The supervisor's finding that the formation diverged (the summary's ``diverged``)."""

    t_s: float  # ground-station time of the decision
    agents: tuple[int, ...]
    rule: str
    figure: float
    text: str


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
    #: the formation's divergence watch (None: not watched)
    detector: DivergenceDetector | None = None
    diverged: Divergence | None = None

    def __post_init__(self) -> None:
        m = self.mission
        self._trips: list[Trip] = []
        #: per agent: when the station was not listening (sorted, disjoint, station time)
        self._deaf: dict[int, list[tuple[float, float]]] = {a: [] for a in m.sysids}
        #: agents lost (and back) at the last update whose new graph is decided at this one
        self._pending: tuple[list[int], list[int]] | None = None
        #: per agent: end of the last deaf interval of a window or more
        self._long_deaf_end: dict[int, float] = dict.fromkeys(m.sysids, -math.inf)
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

    def deaf(self, t0_s: float, t1_s: float, agents: Iterable[int] | None = None) -> None:
        """The station (for ``agents``, None: all) did not listen from ``t0_s`` to ``t1_s``:
        silence then is not counted (module doc)."""
        window = self.mission.heartbeat_window_s
        for a in self.mission.sysids if agents is None else agents:
            spans = self._deaf.get(a)
            if spans is None:
                continue
            merge_interval(spans, t0_s, t1_s)
            keep = t1_s - DEAF_KEEP_WINDOWS * window
            spans[:] = [(x, y) for x, y in spans if y >= keep]
            if t1_s - t0_s >= window:
                self._long_deaf_end[a] = max(self._long_deaf_end[a], t1_s)

    def listened(self, agent: int, t0_s: float, t1_s: float) -> float:
        """How long of ``[t0_s, t1_s]`` the station listened for ``agent``."""
        if not math.isfinite(t0_s):
            return math.inf
        return (t1_s - t0_s) - overlap(self._deaf.get(agent, []), t0_s, t1_s)

    def liveliness(self, agent: int, alive: bool) -> None:
        h = self.health.get(agent)
        if h is not None:
            h.alive = alive

    def formation_error(
        self, agent: int, t_s: float, d_xyz, flying: bool, altitude_m: float = math.inf
    ) -> None:
        """One agent's slot error ``y - (r + h_i)`` (x, y, z) and altitude at mission time
        ``t_s`` (every control period while the formation flies) to the divergence watch."""
        if self.detector is None or self.diverged is not None:
            return
        trip = self.detector.add(agent, t_s, d_xyz, flying, altitude_m)
        if trip is not None:
            self._trips.append(trip)

    # ---------------------------------------------------------------- decisions
    @property
    def healthy(self) -> list[int]:
        return [a for a in self.mission.sysids if not self.health[a].lost]

    def _fault(self, h: AgentHealth, now_s: float, check_mode: bool = True) -> str | None:
        window = self.mission.heartbeat_window_s
        a = h.agent
        if (
            now_s - h.last_heard_s > window
            and (heard := self.listened(a, h.last_heard_s, now_s)) > window
        ):
            since = now_s - h.last_heard_s
            deaf = "" if heard >= since - 1e-9 else f", {heard:.2f} s of it listening"
            return f"link silent: nothing for {since:.2f} s{deaf} (window {window:.2f} s)"
        if now_s - h.last_heartbeat_s > HEARTBEAT_WINDOWS * window and (
            self.listened(a, h.last_heartbeat_s, now_s) > HEARTBEAT_WINDOWS * window
        ):
            since = now_s - h.last_heartbeat_s
            return f"heartbeat: none for {since:.2f} s while other messages arrive"
        if h.system_status == MAV_STATE_EMERGENCY:
            return "vehicle EMERGENCY (hardware fault)"
        if h.system_status == MAV_STATE_CRITICAL:
            return "vehicle CRITICAL (failsafe)"
        if not h.alive:
            return "liveliness: formation node gone"
        if check_mode and now_s - self._long_deaf_end[a] < STALL_MODE_GRACE_S:
            check_mode = False  # held on its own rule while the station was away
        if check_mode and h.mode != MODE_OFFBOARD:
            return f"vehicle left OFFBOARD (mode {h.mode})"
        return None

    def update(self, now_s: float, check_mode: bool = True) -> list[Topology]:
        """Check every agent at ``now_s``; returns the topologies decided (in order).
        ``check_mode`` False: a vehicle not in OFFBOARD is not (yet) a fault (the formation's
        first moments, while the vehicles switch)."""
        lost_now, back_now = [], []
        for a in self.mission.sysids:
            h = self.health[a]
            why = self._fault(h, now_s, check_mode)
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
        if self._trips and self.diverged is None:
            return [self._diverge(now_s)]
        if self.diverged is not None:
            return out  # held: no topology is decided any more
        if (lost_now or back_now) and self.detector is not None:
            self.detector.restart()  # the slots are re-spaced
        pending, self._pending = self._pending, None
        if lost_now and pending is None:
            # sigma_i = 0 at once; the new graph waits one tick for the agents lost with them
            t = self.topology
            sig = {a: (0.0 if a in lost_now else s) for a, s in t.sigma.items()}
            out.append(
                self._decide(
                    Topology(
                        t.version + 1,
                        t.agents,
                        t.edges,
                        t.pinning,
                        sig,
                        f"agent {', '.join(map(str, lost_now))} lost: sigma = 0",
                    ),
                    now_s,
                )
            )
            self._pending = (lost_now, back_now)
            return out
        if pending is not None:
            lost_now, back_now = pending[0] + lost_now, pending[1] + back_now
        if lost_now or back_now:
            what = (f"lost {sorted(lost_now)}" if lost_now else "") + (
                f" rejoined {sorted(back_now)}" if back_now else ""
            )
            new = self._reconfigured(now_s, what.strip())
            if new is not None:
                out.append(new)
        return out

    def _diverge(self, now_s: float) -> Topology:
        """The formation diverged: sigma = 0 for every agent, in one decision."""
        trips, self._trips = self._trips, []
        agents = tuple(sorted({tr.agent for tr in trips}))
        worst = max(trips, key=lambda tr: (tr.rule != "altitude", tr.figure))
        low = [tr for tr in trips if tr.rule == "altitude"]
        if low:
            worst = min(low, key=lambda tr: tr.figure)
        names = ", ".join(map(str, agents))
        text = f"formation diverged ({worst.rule}; agent {names}): {worst.text}"
        self.diverged = Divergence(now_s, agents, worst.rule, worst.figure, text)
        self.events.append(Event(now_s, "diverged", agents[0] if len(agents) == 1 else None, text))
        t = self.topology
        return self._decide(
            Topology(
                t.version + 1,
                t.agents,
                t.edges,
                t.pinning,
                dict.fromkeys(t.agents, 0.0),
                f"formation diverged (agent {names}): sigma = 0, every vehicle holds",
            ),
            now_s,
        )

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
