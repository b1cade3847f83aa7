"""A shard following the mission's coordinator (:class:`CoordinatorFollower`, a part of
:class:`~ground_station.runtime.shard.Shard`): its word taken - stage, mission clock, topology
- and its silence handled (realtime: the vehicles hold where they are, then land); and the
zenoh link to a coordinator in another process (:class:`ShardLink`)."""

from __future__ import annotations

import time

from ground_station.runtime.station import Stage, StartError
from tiltswarm.swarm_keys import MissionState, PayloadError, ShardReport

#: Realtime: the coordinator is silent after this much wall time without a mission state [s].
COORDINATOR_LOST_S = 1.0
#: ... and the shard's flying vehicles hold where they are this long before they land [s]. Long
#: enough for a host cut off from the coordinator to come back after the rest of the swarm has
#: re-formed without it (that takes 6-8 s: 7.5 s for four agents in tests/test_hosts.py, where
#: 5 s landed the host's vehicles before the other four had settled).
COORDINATOR_HOLD_S = 15.0


class CoordinatorFollower:
    """What the coordinator says, and what its silence means (module doc)."""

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
                from ground_station.runtime.coordinator_intake import coordinators_seen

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
