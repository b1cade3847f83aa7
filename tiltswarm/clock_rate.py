"""The achieved clock factor: simulated seconds per wall second, as Gazebo's real-time factor.

A :class:`RateMeter` takes ``(sim_s, wall_s)`` pairs - a vehicle's telemetry stamp and the wall
time it arrived, or the ground station's tick count times its period and the wall time of the
tick - and gives the factor over everything it saw (:attr:`RateMeter.factor`) and over the last
``window_s`` of wall time (:attr:`RateMeter.recent`). Pure: the caller reads the wall clock.
Only the summary and the pilot's display use it, never a log: under lockstep a flight must not
depend on wall time.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field

#: A factor this far below the requested one is reported as not held (Gazebo users read their
#: real-time factor the same way).
SHORTFALL = 0.10


@dataclass
class RateMeter:
    """Simulated seconds per wall second, overall and over the last ``window_s`` [s wall]."""

    window_s: float = 5.0
    first: tuple[float, float] | None = None
    last: tuple[float, float] | None = None
    _recent: deque = field(default_factory=deque, repr=False)

    def add(self, sim_s: float, wall_s: float) -> None:
        if not (math.isfinite(sim_s) and math.isfinite(wall_s)):
            return
        if self.last is not None and sim_s < self.last[0]:
            return  # a stamp older than the last (reordered on the way): not clock progress
        if self.first is None:
            self.first = (sim_s, wall_s)
        self.last = (sim_s, wall_s)
        q = self._recent
        q.append((sim_s, wall_s))
        while len(q) > 2 and wall_s - q[1][1] >= self.window_s:
            q.popleft()

    @staticmethod
    def _rate(a: tuple[float, float] | None, b: tuple[float, float] | None) -> float | None:
        if a is None or b is None or b[1] - a[1] < 1e-3:
            return None
        return (b[0] - a[0]) / (b[1] - a[1])

    @property
    def factor(self) -> float | None:
        """Over everything seen (None until two samples at least a millisecond apart)."""
        return self._rate(self.first, self.last)

    @property
    def recent(self) -> float | None:
        """Over about the last ``window_s`` of wall time."""
        if not self._recent:
            return None
        return self._rate(self._recent[0], self._recent[-1])

    @property
    def recent_span_s(self) -> float:
        """Wall time covered by :attr:`recent` [s]."""
        return self._recent[-1][1] - self._recent[0][1] if self._recent else 0.0


def requested_factor(clock: str) -> float | None:
    """The factor a ``--clock`` asks for: 1 for realtime, F for speedup:F, None for lockstep
    (as fast as the processes go)."""
    if clock == "realtime":
        return 1.0
    if clock.startswith("speedup:"):
        return float(clock.split(":", 1)[1])
    return None


def clock_summary(clock: str, station: float | None, vehicles: dict[int, float | None]) -> dict:
    """The summary's ``clock`` record (DESIGN.md contract): requested, achieved min / median over
    the station and every vehicle, each one's factor, and whether the request was held."""
    got = [f for f in (station, *vehicles.values()) if f is not None]
    want = requested_factor(clock)
    lo = min(got) if got else None
    held = None if want is None or lo is None else lo >= (1 - SHORTFALL) * want
    return {
        "requested": clock,
        "requested_factor": want,
        "achieved_min": None if lo is None else round(lo, 4),
        "achieved_median": round(statistics.median(got), 4) if got else None,
        "station": None if station is None else round(station, 4),
        "vehicles": {str(a): None if f is None else round(f, 4) for a, f in vehicles.items()},
        "held": held,
    }


def clock_warning(rec: dict) -> str | None:
    """A line for the pilot when the requested factor was not held (None when it was)."""
    if rec.get("held") is not False:
        return None
    lo = rec["achieved_min"]
    who = [f"vehicle {a}" for a, f in rec["vehicles"].items() if f is not None and f <= lo + 1e-9]
    if rec["station"] is not None and rec["station"] <= lo + 1e-9:
        who.insert(0, "the ground station")
    return (
        f"clock: asked for {rec['requested']} but achieved {rec['achieved_min']:.2f}x at worst "
        f"({', '.join(who)}; median {rec['achieved_median']:.2f}x): this machine cannot hold "
        "the speed-up, so the flight ran slower than asked"
    )
