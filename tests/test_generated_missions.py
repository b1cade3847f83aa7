"""Generated missions (ground_station/generate.py): valid and feasible by construction, and
flown by ``tiltswarm up --clock lockstep`` with 12, 24 and 48 agents - every phase settles
within 5 cm, nobody is lost, every vehicle exits 0."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import time

import numpy as np
import pytest
import tomli_w

from ground_station.generate import (
    SLOT_SPACING_M,
    START_OUT_M,
    connect_timeout_for,
    min_phase_s,
    pinned_for,
    pins,
    ring_mission,
    ring_radius,
)
from ground_station.mission import parse_mission
from tests.conftest import settled, up_cmd


def _min_separation(offsets: dict) -> float:
    pts = [np.array(v[:3]) for v in offsets.values()]
    return min(float(np.linalg.norm(a - b)) for a, b in itertools.combinations(pts, 2))


@pytest.mark.parametrize("n", [2, 3, 5, 6, 12, 24, 48, 100, 254])
def test_generated_mission_parses_and_is_feasible(n):
    doc = ring_mission(n, 40.0, pinned=pinned_for(n))
    m = parse_mission(doc, f"ring{n}")
    assert m.sysids == list(range(1, n + 1))
    assert m.duration_s == 40.0
    assert [name for _, name in m.formation_steps] == ["circle", "ellipse"]
    assert [t for t, _ in m.formation_steps] == [0.0, 20.0]
    for _, h in m.formation:  # slots far enough apart for the airframes
        assert _min_separation(h) >= SLOT_SPACING_M - 1e-3
    r = ring_radius(n)
    for a in m.agents:  # take-off outside the circle slots, the starts further apart still
        assert math.hypot(*a.start) == pytest.approx(r + START_OUT_M, abs=1e-3)
    starts = {str(a.sysid): [*a.start, 0.0] for a in m.agents}
    assert _min_separation(starts) >= SLOT_SPACING_M
    assert m.reference == ((0.0, (0.0, 0.0, -2.0, 0.0, 0.0, 0.0)),)
    assert m.connect_timeout_s == connect_timeout_for(n)


def test_graph_is_the_ring_with_chords():
    m = parse_mission(ring_mission(12), "ring12")
    edges = {(min(i, j), max(i, j)) for i, j, _ in m.edges}
    assert {(i, i % 12 + 1) if i < 12 else (1, 12) for i in range(1, 13)} <= edges
    assert (1, 7) in edges and (6, 12) in edges  # chords i -> i + n/2, across the ring
    assert len(edges) == len(m.edges) == 18


def test_pinning_spread_around_the_ring():
    assert pins(12, 3) == [1, 5, 9]
    assert pins(48, 8) == [1, 7, 13, 19, 25, 31, 37, 43]
    assert pins(5, 9) == [1, 2, 3, 4, 5]
    doc = ring_mission(24, pinned=4)
    assert doc["graph"]["pinning"] == {"1": 1.0, "7": 1.0, "13": 1.0, "19": 1.0}
    assert ring_mission(24)["graph"]["pinning"] == {"1": 1.0, "9": 1.0, "17": 1.0}  # default 3
    assert [pinned_for(n) for n in (6, 12, 24, 48, 100)] == [3, 3, 4, 8, 17]


def test_parameters():
    one = parse_mission(ring_mission(6, 12.0, formations=1, altitude_m=3.5), "one")
    assert [name for _, name in one.formation_steps] == ["circle"]
    assert one.reference[0][1][2] == -3.5 and one.duration_s == 12.0
    assert connect_timeout_for(100) > connect_timeout_for(12) >= 20.0
    assert min_phase_s(48) > min_phase_s(12)
    wide = ring_mission(12, spacing_m=3.0)
    assert _min_separation(parse_mission(wide).formation[1][1]) >= 3.0 - 1e-3
    for bad in ({"n": 1}, {"n": 255}, {"n": 6, "formations": 3}, {"n": 6, "flight_s": 0}):
        with pytest.raises(ValueError):
            ring_mission(**bad)


# --------------------------------------------------------------------------------- flights
def flight_s(n: int) -> float:
    """Two phases, each long enough to settle (generate.min_phase_s, rounded up to 1 s)."""
    return 2.0 * math.ceil(min_phase_s(n) + 1.0)


def _fly(tmp_path, n: int) -> tuple[dict, float]:
    """``tiltswarm up ring<n>.toml --clock lockstep --no-figures --quiet``: (the summary, the
    wall time). As conftest's ``up_out``, with room for a large swarm on a loaded machine."""
    doc = ring_mission(n, flight_s(n), pinned=pinned_for(n))
    mfile = tmp_path / f"ring{n}.toml"
    mfile.write_bytes(tomli_w.dumps(doc).encode())
    summary = tmp_path / "summary.json"
    t0 = time.monotonic()
    r = subprocess.run(
        [
            *up_cmd(str(mfile), "--no-figures", "--quiet"),
            *("--log", str(tmp_path / "logs"), "--summary-json", str(summary)),
        ],
        capture_output=True,
        text=True,
        timeout=1800,
    )
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (tmp_path / "stdout.txt").write_text(f"{r.stdout}\nwall {wall:.1f} s\n")
    return json.loads(summary.read_text()), wall


@pytest.mark.slow
@pytest.mark.parametrize("n", [12, 24, 48])
def test_generated_mission_flies_and_settles(tmp_path, n):
    s, wall = _fly(tmp_path, n)
    print(f"{n} agents: {wall:.1f} s wall, phases {s['phases']}")
    assert s["completed"], s["failure"]
    assert s["losses"] == []
    assert s["vehicle_exit_codes"] == {str(a): 0 for a in range(1, n + 1)}
    assert s["clock_dead"] == []
    assert s["design"]["settle_estimate_s"] < flight_s(n) / 2  # the slowest mode fits a phase
    assert [p["name"] for p in s["phases"]] == ["circle", "ellipse"]
    for p in s["phases"]:
        settled(p)  # settle_s a number, before the phase's end; err_max <= 5 cm after
