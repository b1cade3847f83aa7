"""Generated missions of N agents (issue 13: scaling), as the document
:func:`ground_station.mission.parse_mission` takes (write it with ``tomli_w`` for a file).

:func:`ring_mission`: a ring ``i -> i + 1`` with chords ``i -> i + n // 2`` across it, a few
pinned agents spread around the ring, a hover reference at a chosen altitude, a circle
formation and - half-way through the flight - an ellipse; the vehicles take off outside
their circle slots, so the formation law brings them in.

Feasible by construction:

* slots at least :data:`SLOT_SPACING_M` apart in every formation (the airframe spans
  2 (l0 + prop radius) = 0.85 m tip to tip, docs/airframe.md; each vehicle may stray 5 cm
  from its slot once settled and more on the way; the built-in mission's closest slots are
  1.73 m apart), start positions further apart still;
* each formation step is a move of a few metres at most for the larger swarms (the SMC's
  terminal speed is 0.71 m/s: a few metres take ~9 s, docs/formation.md), and
  :func:`pinned_for` pins enough agents that the design's slowest linear mode settles in well
  under 10 s (with 3 pinned a 48-ring's slowest mode needs ~30 s);
* ``health.connect_timeout_s`` grows with N: the vehicles of a large swarm start on a shared
  machine in tens of seconds (:func:`connect_timeout_for`).

:func:`min_phase_s` says how long a phase should last for it to settle within 5 cm.
"""

from __future__ import annotations

import math

from ground_station.mission import CHANNELS

#: Closest two slots of a generated formation may be [m] (module doc).
SLOT_SPACING_M = 1.5
#: Take-off positions lie this far outside the circle slots [m].
START_OUT_M = 1.0
#: The ellipse's semi-axes, in circle radii: along north and along east. The east axis is the
#: short one, so the circle's radius is chosen for the ellipse's spacing there.
ELLIPSE_AXES = (1.15, 0.87)
#: Connection time allowed at start: this much plus :data:`CONNECT_S_PER_AGENT` per agent
#: [wall s] (a vehicle process costs ~0.3 s of CPU to start; 100 of them on two shared cores).
CONNECT_BASE_S = 20.0
CONNECT_S_PER_AGENT = 1.0
#: The SMC's terminal speed in a large move (docs/formation.md) [m/s].
SMC_TERMINAL_SPEED_M_S = 0.71
#: Settling of the formation law after a speed-limited move, and margin [s] (the built-in
#: mission: a 2.4 m move settles in 10.2 s; 1 m moves in 7.6 s).
SETTLE_AFTER_MOVE_S = 8.0


def pinned_for(n: int) -> int:
    """Pinned agents for a ring of ``n`` whose slowest linear mode settles (2 %) in well under
    10 s: one every six agents, at least 3 (the design's estimate for these rings: 12 agents
    with 3 pinned 7.1 s, 24 with 4 7.5 s, 48 with 8 7.5 s, 100 with 17 7.4 s; with 3 pinned
    48 agents need 29 s, 100 with 5 pinned 40 s)."""
    return max(3, min(n, math.ceil(n / 6)))


def connect_timeout_for(n: int) -> float:
    """``health.connect_timeout_s`` for ``n`` agents (wall seconds)."""
    return CONNECT_BASE_S + CONNECT_S_PER_AGENT * n


def ring_radius(n: int, spacing_m: float = SLOT_SPACING_M, formations: int = 2) -> float:
    """Circle radius with neighbouring slots ``spacing_m`` apart in every formation."""
    if n < 2:
        return spacing_m
    shrink = min(ELLIPSE_AXES) if formations >= 2 else 1.0
    return max(spacing_m, spacing_m / (2.0 * shrink * math.sin(math.pi / n)))


def pins(n: int, pinned: int) -> list[int]:
    """The pinned agents, spread evenly around the ring, agent 1 first (as
    bench/ground_station.py has always chosen them)."""
    k = max(1, min(pinned, n))
    return sorted({1 + (j * n) // k for j in range(k)})


def ring_edges(n: int) -> list[list]:
    """The ring ``i -> i + 1`` and the chords across it ``i -> i + n // 2`` for i <= n / 2
    (n > 4), weight 1, each undirected edge once."""
    edges = [[i, i % n + 1, 1.0] for i in range(1, n + 1)]
    edges += [[i, (i + n // 2 - 1) % n + 1, 1.0] for i in range(1, n // 2 + 1) if n > 4]
    seen, uniq = set(), []
    for i, j, w in edges:
        if i != j and (min(i, j), max(i, j)) not in seen:
            seen.add((min(i, j), max(i, j)))
            uniq.append([i, j, w])
    return uniq


def _round(x: float) -> float:
    return round(x, 4) + 0.0  # no -0.0 in the file


def _ring(n: int, radius: float, ax: float, ay: float) -> dict[str, list[float]]:
    out = {}
    for k in range(n):
        a = 2 * math.pi * k / n
        x, y = _round(ax * radius * math.cos(a)), _round(ay * radius * math.sin(a))
        out[str(k + 1)] = [x, y, 0.0, 0.0, 0.0, 0.0]
    return out


def largest_move_m(n: int, formations: int = 2, spacing_m: float = SLOT_SPACING_M) -> float:
    """Longest way a vehicle has to go in one phase: from its start into the circle, or from
    the circle to the ellipse [m]."""
    r = ring_radius(n, spacing_m, formations)
    move = START_OUT_M
    if formations >= 2:
        move = max(move, r * max(abs(ELLIPSE_AXES[0] - 1.0), abs(ELLIPSE_AXES[1] - 1.0)))
    return move


def min_phase_s(n: int, formations: int = 2, spacing_m: float = SLOT_SPACING_M) -> float:
    """How long each phase should last for every agent to settle within 5 cm: the largest
    move at the SMC's terminal speed plus the settling after it (module doc). It assumes
    :func:`pinned_for` pinning (fewer pinned agents leave slower modes: see the design's
    "slowest linear mode" before take-off)."""
    return largest_move_m(n, formations, spacing_m) / SMC_TERMINAL_SPEED_M_S + SETTLE_AFTER_MOVE_S


def ring_mission(
    n: int,
    flight_s: float = 40.0,
    pinned: int = 3,
    formations: int = 2,
    *,
    altitude_m: float = 2.0,
    spacing_m: float = SLOT_SPACING_M,
    name: str | None = None,
) -> dict:
    """A mission document for ``n`` agents (module doc).

    ``flight_s``: the formation flight (``duration_s``; landing follows). ``pinned``: that many
    agents, spread around the ring (agent 1 first), see the reference (:func:`pinned_for`
    gives enough for a large ring). ``formations``: 1, a circle; 2, the circle then an ellipse
    at ``flight_s / 2``. ``altitude_m``: the reference altitude above home. ``spacing_m``:
    the closest two slots of any formation.
    """
    if n < 2:
        raise ValueError(f"a ring needs at least 2 agents, got {n}")
    if n > 254:
        raise ValueError(f"at most 254 agents (MAVLink system ids), got {n}")
    if formations not in (1, 2):
        raise ValueError(f"formations: 1 or 2, got {formations}")
    if not flight_s > 0 or not altitude_m > 0 or not spacing_m > 0:
        raise ValueError("flight_s, altitude_m and spacing_m must be positive")
    radius = ring_radius(n, spacing_m, formations)
    schedule = [{"t": 0.0, "name": "circle", "offsets": _ring(n, radius, 1.0, 1.0)}]
    if formations >= 2:
        schedule.append(
            {
                "t": round(flight_s / 2, 3),
                "name": "ellipse",
                "offsets": _ring(n, radius, *ELLIPSE_AXES),
            }
        )
    starts = _ring(n, radius + START_OUT_M, 1.0, 1.0)
    return {
        "name": name or f"ring of {n}",
        "duration_s": float(flight_s),
        "law": {"form": "incremental", "sigma": "auto", "gain_margin": 2.0},
        "controller": {c: {"num": [1.0, 3.0], "den": [1.0, 1.0]} for c in CHANNELS},
        "agents": [{"sysid": k + 1, "start": starts[str(k + 1)][:2]} for k in range(n)],
        "graph": {"edges": ring_edges(n), "pinning": {str(p): 1.0 for p in pins(n, pinned)}},
        "reference": [{"t": 0.0, "r": [0.0, 0.0, -float(altitude_m), 0.0, 0.0, 0.0]}],
        "formation": schedule,
        "health": {
            "heartbeat_rate_hz": 10.0,
            "missed_heartbeats": 3,
            "connect_timeout_s": connect_timeout_for(n),
        },
    }
