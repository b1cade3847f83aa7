"""The swarm as a 3D scene, in Foxglove's well-known schemas, for the ground station's log and
its live view (``--foxglove``).

Consumes (from the coordinator): every agent's formation record (its output y, its slot r + h,
sigma, its rotors' tilt angles when its vehicle streams them), the supervisor's topology, the
links' statistics, the events, the leader reference.
Publishes, every :data:`SCENE_PERIOD_S` of ground-station time, to a sink with ``write(topic,
time_ns, message)`` (the ``gs.mcap`` writer, the live server or both):

``/gs/tf``               ``foxglove.FrameTransforms``: ``map`` -> ``ned`` -> ``agent<N>``
``/gs/scene``            ``foxglove.SceneUpdate``: each tricopter drawn as itself (three arms,
                         the propeller discs at their tilt angles, its id above it), coloured by
                         its state (in the formation, held out of it, lost: a red ``LOST`` at
                         its last pose; taking off or landing: grey, from the poses the shards
                         report outside the formation); its slot (a translucent sphere, a
                         thin line from the vehicle); the graph's edges by link health
``/gs/slots``            ``foxglove.PosesInFrame``: the agents' slots r + h_i
``/gs/reference_pose``   ``foxglove.PosesInFrame``: the leader reference r_0
``/gs/agent<N>/fix``     ``foxglove.LocationFix``: agent N on the globe (from the home position),
                         every :data:`FIX_PERIOD_S`
``/gs/log``              ``foxglove.Log``: the ground station's events, as they happen

Link health of an edge i-j (the worse of its two directions, ``zenoh/<j>-><i>`` of the link
statistics): green below :data:`LINK_POOR_PCT` loss, amber up to :data:`LINK_BAD_PCT`, red
above, and red when either end's record is :data:`STALE_S` older than the newest agent's (its
vehicle went silent). An edge of the mission graph that the supervisor took out (an end lost)
is drawn thin and red. Outside the formation no edge is drawn.
"""

from __future__ import annotations

import math

from foxglove import messages as fm

from ground_station.mission import Mission
from tiltswarm import viewer
from tiltswarm.airframe import TricopterGeometry
from tiltswarm.geo import DEFAULT_HOME
from tiltswarm.swarm_keys import Topology

#: Scene rate [s of ground-station time]: 10 Hz, as the vehicles' logs.
SCENE_PERIOD_S = 0.1
#: The fixes' rate [s]: 2 Hz is plenty for a map, and N messages a scene were a fifth of the
#: ground station's log writes (bench/scene.py).
FIX_PERIOD_S = 0.5
LINK_POOR_PCT = 5.0
LINK_BAD_PCT = 50.0
#: A record older than this [s] makes its agent's edges red.
STALE_S = 1.0
#: The airframe drawn (the simulator's default, docs/airframe.md: SIM_ARM 0.30 m).
GEOMETRY = TricopterGeometry(arm_m=0.30, k_t=1.2e-5, k_d=1.9e-7)
#: How the agent's event kinds map to MAVLink severities (for ``foxglove.Log`` levels).
EVENT_SEVERITY = {"error": 3, "failsafe": 3, "lost": 4, "diverged": 3, "refused": 4, "fault": 4}


def scene_topics(agents) -> dict:
    """The scene's topic specs (:mod:`tiltswarm.flightlog`) for the mission's ``agents``."""
    topics = {
        "/gs/tf": viewer.FrameTransforms,
        "/gs/scene": viewer.SceneUpdate,
        "/gs/slots": viewer.PosesInFrame,
        "/gs/reference_pose": viewer.PosesInFrame,
        "/gs/log": viewer.Log,
    }
    topics.update({f"/gs/agent{a}/fix": viewer.LocationFix for a in agents})
    return topics


def _point(v) -> fm.Point3:
    return fm.Point3(x=v[0], y=v[1], z=v[2])


_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _at(v) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=v[0], y=v[1], z=v[2]), orientation=_IDENTITY)


def _next_due(due_s: float, now_s: float, period_s: float) -> float:
    """The next time on the grid of ``period_s`` after ``due_s``; from ``now_s`` when more
    than a period behind (a stall, or the first)."""
    nxt = due_s + period_s
    return nxt if nxt > now_s else now_s + period_s


class SceneRecorder:
    """Keeps the latest of each agent and writes the scene (module doc) when it is due."""

    def __init__(self, mission: Mission, sink, home=DEFAULT_HOME) -> None:
        self.mission, self.sink, self.home = mission, sink, tuple(home)
        self.agents = list(mission.sysids)
        self._latest: dict[int, dict] = {}
        self._seen_s: dict[int, float] = {}
        self._topology: Topology | None = None
        #: agents the supervisor declared lost and has not re-admitted
        self.lost: set[int] = set()
        self._loss_pct: dict[tuple[int, int], float] = {}
        #: when the next scene and the next fixes are due: on a grid of their periods, so that a
        #: tick a little late (realtime) does not stretch the period
        self._due_s = self._fix_due_s = -math.inf
        self.scenes = 0

    # ---------------------------------------------------------------- inputs
    def record(self, rec: dict, now_s: float) -> None:
        """An agent's formation record (``agent``, ``y``, ``slot``, ``flying``, ``tilt_rad``)."""
        a = rec["agent"]
        self._latest[a] = rec
        self._seen_s[a] = now_s

    def pose(self, a: int, pose: list[float], now_s: float) -> None:
        """Agent ``a``'s vehicle outside the formation (take-off, landing): its pose (6) and
        tilt angles (3, if known) as streamed; drawn in the ``transit`` colour, no slot."""
        if len(pose) < 6 or not all(math.isfinite(x) for x in pose):
            return
        tilt = pose[6:9] if len(pose) >= 9 else None
        self._latest[a] = {
            "agent": a,
            "y": pose[:6],
            "slot": None,
            "tilt_rad": tilt,
            "transit": True,
        }
        self._seen_s[a] = now_s

    def topology(self, topo: Topology) -> None:
        self._topology = topo

    def links(self, stats: dict) -> None:
        """Link statistics (``zenoh/<j>-><i>`` -> {``loss_pct``, ...})."""
        for name, st in stats.items():
            if not name.startswith("zenoh/"):
                continue
            try:
                j, i = (int(x) for x in name[len("zenoh/") :].split("->"))
            except ValueError:
                continue
            loss = st.get("loss_pct")
            if isinstance(loss, (int, float)) and math.isfinite(loss):
                self._loss_pct[(j, i)] = float(loss)

    def event(self, time_ns: int, kind: str, agent: int | None, text: str) -> None:
        """An event (the supervisor's ``lost`` and ``rejoined`` mark the agent)."""
        if agent is not None and kind == "lost":
            self.lost.add(agent)
        elif kind == "rejoined":
            self.lost.discard(agent)
        who = f"agent {agent}: " if agent is not None else ""
        self.sink.write(
            "/gs/log",
            time_ns,
            viewer.log_entry(time_ns, "gs", f"{kind}: {who}{text}", EVENT_SEVERITY.get(kind, 6)),
        )

    # ---------------------------------------------------------------- output
    def state_of(self, a: int) -> str:
        if a in self.lost:
            return "lost"
        rec = self._latest.get(a)
        if rec is not None and rec.get("transit"):
            return "transit"
        return "flying" if rec is not None and rec.get("flying") else "held"

    def tick(self, now_s: float, reference: tuple[float, ...] | None) -> bool:
        """Write the scene at ``now_s`` if one is due (and any agent has been seen)."""
        if now_s < self._due_s - 1e-9 or not self._latest:
            return False
        self._due_s = _next_due(self._due_s, now_s, SCENE_PERIOD_S)
        fixes = now_s >= self._fix_due_s - 1e-9
        if fixes:
            self._fix_due_s = _next_due(self._fix_due_s, now_s, FIX_PERIOD_S)
        t = max(0, round(now_s * 1e9))
        agents = [a for a in self.agents if a in self._latest]
        states = {a: self.state_of(a) for a in agents}
        tfs = [viewer.ned_in_map(t)]
        entities = []
        slots = []
        for a in agents:
            rec, frame = self._latest[a], f"agent{a}"
            y, slot = rec["y"], rec.get("slot")
            tfs.append(
                viewer.body_transform(t, frame, y[:3], viewer.quaternion_from_euler(*y[3:6]))
            )
            state = states[a]
            label = f"{a} LOST" if state == "lost" else str(a)
            entities.append(
                viewer.tricopter_entity(
                    t, frame, frame, GEOMETRY, rec.get("tilt_rad"), state, label=label
                )
            )
            if slot is not None and state != "lost":
                slots.append(viewer.pose(slot))
                entities.append(self._slot_entity(t, a, y, slot))
            if fixes:
                self.sink.write(
                    f"/gs/agent{a}/fix",
                    t,
                    viewer.location_fix(t, frame, self.home, y[:3], viewer.COLORS[state]),
                )
        entities.append(self._edges_entity(t, now_s, agents))
        self.sink.write("/gs/tf", t, fm.FrameTransforms(transforms=tfs))
        self.sink.write("/gs/scene", t, fm.SceneUpdate(entities=entities))
        self.sink.write(
            "/gs/slots",
            t,
            fm.PosesInFrame(timestamp=viewer.stamp(t), frame_id=viewer.NED_FRAME, poses=slots),
        )
        if reference is not None:
            self.sink.write(
                "/gs/reference_pose",
                t,
                fm.PosesInFrame(
                    timestamp=viewer.stamp(t),
                    frame_id=viewer.NED_FRAME,
                    poses=[viewer.pose(reference)],
                ),
            )
        self.scenes += 1
        return True

    def _slot_entity(self, t: int, a: int, y, slot) -> fm.SceneEntity:
        return fm.SceneEntity(
            timestamp=viewer.stamp(t),
            frame_id=viewer.NED_FRAME,
            id=f"slot{a}",
            spheres=[
                fm.SpherePrimitive(
                    pose=_at(slot),
                    size=fm.Vector3(x=0.2, y=0.2, z=0.2),
                    color=viewer.color("slot"),
                )
            ],
            lines=[
                fm.LinePrimitive(
                    type=fm.LinePrimitiveLineType.LineStrip,
                    thickness=0.01,
                    points=[_point(y), _point(slot)],
                    color=viewer.color("slot"),
                )
            ],
        )

    def health(self, i: int, j: int, now_s: float) -> str:
        """``link_ok`` / ``link_poor`` / ``link_bad`` of edge i-j (module doc)."""
        newest = max(self._seen_s.values(), default=now_s)
        if any(newest - self._seen_s.get(a, -math.inf) > STALE_S for a in (i, j)):
            return "link_bad"
        loss = max(self._loss_pct.get((i, j), 0.0), self._loss_pct.get((j, i), 0.0))
        if loss > LINK_BAD_PCT:
            return "link_bad"
        return "link_poor" if loss > LINK_POOR_PCT else "link_ok"

    def _edges_entity(self, t: int, now_s: float, agents: list[int]) -> fm.SceneEntity:
        """The topology's edges by link health; the mission graph's edges it took out, red."""
        where = {a: self._latest[a]["y"] for a in agents if not self._latest[a].get("transit")}
        topo = self._topology
        live = [(i, j) for i, j, _ in (topo.edges if topo is not None else self.mission.edges)]
        up = {(min(i, j), max(i, j)) for i, j in live}
        gone = [(i, j) for i, j, _ in self.mission.edges if (min(i, j), max(i, j)) not in up]

        def line(i: int, j: int, thickness: float, health: str) -> fm.LinePrimitive:
            return fm.LinePrimitive(
                type=fm.LinePrimitiveLineType.LineStrip,
                thickness=thickness,
                points=[_point(where[i]), _point(where[j])],
                color=viewer.color(health),
            )

        drawn = [(i, j) for i, j in live if i in where and j in where]
        lines = [line(i, j, 0.03, self.health(i, j, now_s)) for i, j in drawn]
        lines += [line(i, j, 0.01, "link_bad") for i, j in gone if i in where and j in where]
        return fm.SceneEntity(
            timestamp=viewer.stamp(t), frame_id=viewer.NED_FRAME, id="links", lines=lines
        )
