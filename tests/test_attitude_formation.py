"""6-DOF formations: attitude offsets held while the formation holds position. What the
allocator can hold (one agent rolled under lockstep), the built-in mission's tilted triangle,
and the summary's attitude figures beside the position ones."""

import math

import numpy as np
import pytest
import tomli_w

from ground_station.mission import TILTED_ATTITUDE_RAD, default_mission, default_mission_doc
from ground_station.summary import (
    ATT_SETTLE_TOLERANCE_RAD,
    attitude_error,
    formation_lines,
    phase_table,
)
from tests.conftest import phase, settled, up_run
from tiltswarm.flightlog import read_flight_log

SIM_TILT_MAX = 0.785  # the tilt servo's limit (sitl/params.py)


def test_the_built_in_mission_has_a_tilted_phase_within_the_allocator():
    m = default_mission()
    assert m.formation_names == ("diamond", "triangle", "tilted triangle")
    t, tilted = m.formation[2]
    _, triangle = m.formation[1]
    assert t == 36.0 and m.duration_s == 52.0
    for a in m.sysids:
        assert tilted[a][:3] == triangle[a][:3]  # the same slots, only the attitude changes
        roll, pitch, yaw = tilted[a][3:]
        assert math.hypot(roll, pitch) == pytest.approx(TILTED_ATTITUDE_RAD, abs=1e-5)
        assert yaw == 0.0
    # every agent tilted in its own direction: the paper's pattern of the diamond
    dirs = {round(math.atan2(tilted[a][3], tilted[a][4]), 3) for a in m.sysids}
    assert len(dirs) == len(m.sysids)


def test_attitude_error_wraps_each_angle():
    y = (0, 0, 0, 0.1, -0.2, math.pi - 0.01)
    slot = (5, 5, 5, 0.05, 0.0, -math.pi + 0.01)
    e = attitude_error(y, slot)
    assert e == pytest.approx((0.05, -0.2, -0.02))


def test_phase_table_reports_attitude_beside_position():
    """Two agents, 50 Hz: the position is held throughout, the roll converges on its offset
    in 1 s (exponentially from 0.1 rad off), then noise of 0.005 rad."""
    dt, samples = 0.02, []
    rng = np.random.default_rng(1)
    for k in range(500):
        t = k * dt
        for a in (1, 2):
            roll = 0.1 * math.exp(-4 * t) + 0.005 * rng.standard_normal()
            samples.append((t, 0.01, True, a, (roll, -0.5 * roll, 0.0)))
    (p,) = phase_table(samples, [(0.0, "tilted")], 10.0)
    assert p["settle_s"] == 0.0 and p["err_max_m"] == pytest.approx(0.01)
    # settled when |roll| stays within the tolerance: 0.1 e^-4t = 0.02 at 0.4 s, noise later
    assert 0.3 <= p["att_settle_s"] <= 1.5
    rms, mx = p["att_err_rms_rad"], p["att_err_max_rad"]
    assert len(rms) == len(mx) == 3
    assert rms[0] == pytest.approx(0.005, rel=0.3) and rms[2] == 0.0
    assert max(mx) <= ATT_SETTLE_TOLERANCE_RAD
    assert p["att_err_max_during_rad"] > 0.09
    # without attitude (a report from an old log): the fields are there, None
    (q,) = phase_table([s[:4] for s in samples], [(0.0, "tilted")], 10.0)
    assert q["att_settle_s"] is None and q["att_err_rms_rad"] is None
    header, row = formation_lines([p], [])
    assert "att settle s" in header and "att rms deg" in header and "att max deg" in header
    assert f"{math.degrees(max(rms)):.2f}" in row


def _one_agent_rolled(rolls, phase_s: float) -> dict:
    doc = default_mission_doc()
    doc["name"] = "one agent rolled"
    doc["agents"] = [{"sysid": 1, "start": [0.0, 0.0]}]
    doc["graph"] = {"edges": [], "pinning": {"1": 1.0}}
    doc["reference"] = [{"t": 0.0, "r": [0.0, 0.0, -2.0, 0.0, 0.0, 0.0]}]
    doc["formation"] = [
        {"t": k * phase_s, "name": f"roll {r:g}", "offsets": {"1": [0, 0, 0, r, 0, 0]}}
        for k, r in enumerate(rolls)
    ]
    doc["faults"] = []
    doc["duration_s"] = len(rolls) * phase_s
    return doc


@pytest.mark.slow
def test_one_agent_rolled_where_the_allocator_saturates(tmp_path):
    """One agent held at roll 0.1, 0.2, 0.3 and 0.4 rad (6 s each, lockstep): up to 0.3 rad
    the allocator holds it without saturating and the position stays put; at 0.4 rad a tilt
    servo sits at its limit and the allocator saturates (46 % of the ticks measured)."""
    rolls, phase_s = (0.1, 0.2, 0.3, 0.4), 6.0
    path = tmp_path / "rolled.toml"
    path.write_text(tomli_w.dumps(_one_agent_rolled(rolls, phase_s)))
    summary, log = up_run(tmp_path, str(path))
    assert summary["completed"]
    v = read_flight_log(log / "vehicle1.mcap")
    t0 = summary["mission_start_s"]  # the vehicles' log times are simulation time, as is this
    act = v.topic("/vehicle/actuators")
    states = v.topic("/vehicle/state")
    for k, r in enumerate(rolls):
        lo, hi = t0 + k * phase_s + 3.0, t0 + (k + 1) * phase_s  # the last 3 s of the phase
        sat = [m.data["saturated"] for m in act if lo <= m.time_s < hi]
        tilt = max(max(map(abs, m.data["tilt_rad"])) for m in act if lo <= m.time_s < hi)
        st = [m.data for m in states if lo <= m.time_s < hi]
        roll = np.mean([s["euler_rad"][0] for s in st])
        if r <= 0.3:
            assert not any(sat), (r, np.mean(sat))
            assert tilt < SIM_TILT_MAX - 0.05, (r, tilt)
            assert roll == pytest.approx(r, abs=0.01)
            xy = np.array([s["position_ned_m"][:2] for s in st])
            assert np.abs(xy).max() < 0.05, r  # the position held while rolled
        else:
            assert np.mean(sat) > 0.2, (r, np.mean(sat))
            assert tilt >= SIM_TILT_MAX - 1e-3, (r, tilt)


@pytest.mark.slow
def test_the_tilted_triangle_holds_position_and_attitude(default_up_run):
    summary, log = default_up_run
    p = phase(summary, "tilted triangle")
    settled(p)
    assert p["att_settle_s"] is not None and p["att_settle_s"] < 5.0, p
    assert max(p["att_err_max_rad"]) <= ATT_SETTLE_TOLERANCE_RAD, p
    assert max(p["att_err_rms_rad"]) < 0.005, p
    for q in summary["phases"]:
        assert len(q["att_err_rms_rad"]) == 3, q  # beside every phase's position figures
    m = default_mission()
    _, tilted = m.formation[2]
    t0 = summary["mission_start_s"]
    for a in m.sysids:
        if a == 4:  # lost at 25 s
            continue
        v = read_flight_log(log / f"vehicle{a}.mcap")
        lo, hi = t0 + 45.0, t0 + 52.0
        st = [s.data for s in v.topic("/vehicle/state") if lo <= s.time_s < hi]
        roll = np.mean([s["euler_rad"][0] for s in st])
        pitch = np.mean([s["euler_rad"][1] for s in st])
        assert (roll, pitch) == pytest.approx(tilted[a][3:5], abs=0.01), a
        sat = [s.data["saturated"] for s in v.topic("/vehicle/actuators") if lo <= s.time_s < hi]
        assert not any(sat), a
