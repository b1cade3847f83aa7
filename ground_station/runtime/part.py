"""What the mission's coordinator and a shard share (:class:`StationPart`): the mission clock,
the stage and how long it has lasted, the pilot's abort, and the lateness of the realtime
loop. Each keeps what is its own: the coordinator logs its stages as the mission's, a shard
as its own; before anything flies an abort ends the coordinator's mission at once, and a
shard's sequence from any stage before take-off."""

from __future__ import annotations

import math

from ground_station.runtime.station import Stage


class StationPart:
    """A base for :class:`~ground_station.runtime.coordinator.Coordinator` and
    :class:`~ground_station.runtime.shard.Shard`. It holds no state of its own: it reads and
    sets ``now_s``, ``t0_s``, ``lockstep``, ``wall``, ``stage``, ``_stage_since`` and
    ``_stage_since_wall``, ``t_land_mission_s``, ``aborted``, ``jitter_s``, ``late_ticks`` and
    ``late_max_s``, which each sets up, and calls its ``_event`` and ``_set_stage``."""

    #: an abort in these stages ends at once (nothing flies yet)
    STAGES_BEFORE_FLIGHT: tuple[Stage, ...] = (Stage.CONNECT,)
    #: the first tick more than a control period late is an event of its own
    SAYS_LATENESS = False

    @property
    def t_mission_s(self) -> float:
        """Mission time now (-inf before the mission clock starts)."""
        return -math.inf if self.t0_s is None else self.now_s - self.t0_s

    def _start_clock(self) -> float:
        """The clock of the start-up waits: granted time under lockstep, else wall time."""
        return self.now_s if self.lockstep else self.wall()

    def _enter_stage(self, stage: Stage) -> None:
        """``stage`` begins now (the mission's landing time is kept at the first landing)."""
        if stage is Stage.LAND and self.t0_s is not None and self.t_land_mission_s is None:
            self.t_land_mission_s = self.now_s - self.t0_s
        self.stage = stage
        self._stage_since = self.now_s
        self._stage_since_wall = self._start_clock()

    def abort(self, why: str) -> None:
        """Ctrl-C: land whatever flies (the caller keeps ticking until DONE)."""
        if self.stage in (Stage.LAND, Stage.DONE):
            return
        self._event("abort", why)
        self.aborted = why
        if self.stage in self.STAGES_BEFORE_FLIGHT:
            self._end_before_flight(why)
        else:
            self._set_stage(Stage.LAND, why)

    def _end_before_flight(self, why: str) -> None:
        self._set_stage(Stage.DONE, why)

    def note_lateness(self, late_s: float, period_s: float) -> None:
        """Realtime: this tick started ``late_s`` of wall time after its due time. The worst so
        far is the station's jitter; a tick more than a control period late is counted (and,
        where :data:`SAYS_LATENESS`, the first one is said, with the figure)."""
        self.jitter_s = max(self.jitter_s, late_s)
        if late_s <= period_s:
            return
        self.late_ticks += 1
        self.late_max_s = max(self.late_max_s, late_s)
        if self.SAYS_LATENESS and self.late_ticks == 1:
            self._event(
                "warning",
                f"ground station behind its control period: a tick {late_s * 1e3:.0f} ms late "
                f"(period {period_s * 1e3:.0f} ms of wall time); this machine may not fly "
                "this swarm in real time (--clock lockstep does, at its own pace)",
            )
