"""The supervisor's divergence watch (ground_station/runtime/supervisor.py): the detector on
synthetic error series (fast), the supervisor's decision, and - slow, real processes under lockstep
- the built-in mission flown at 3 x sigma* with ``law.force``: the supervisor sees the formation
diverge, holds every vehicle, lands them, and the summary says ``diverged``."""

import json
import math
import subprocess

import numpy as np
import pytest

from ground_station.mission import default_mission, default_mission_doc, parse_mission
from ground_station.runtime.supervisor import (
    MODE_OFFBOARD,
    SWING_M,
    SWINGS,
    DivergenceDetector,
    Supervisor,
)
from tests.conftest import up_cmd
from tiltswarm.flightlog import read_flight_log

DT = 0.02  # the built-in mission's control period [s]


def _feed(det: DivergenceDetector, series, agent: int = 1, t0: float = 0.0, alt=None):
    """Feed ``series`` (N x 3 slot errors, one per control period); the first trip or None and
    the period it came in."""
    for k, d in enumerate(series):
        trip = det.add(agent, t0 + k * DT, d, True, 2.0 if alt is None else alt[k])
        if trip is not None:
            return trip, k
    return None, None


def _oscillation(amp0: float, growth_per_s: float, period_s: float, seconds: float):
    t = np.arange(0.0, seconds, DT)
    x = amp0 * np.exp(math.log(growth_per_s) * t) * np.sin(2 * math.pi * t / period_s)
    return np.c_[x, np.zeros_like(x), np.zeros_like(x)]


def test_a_decaying_oscillation_does_not_trip():
    # 0.6 m amplitude, damped to half every 2 s, period 1 s: the swings shrink 16 % each
    trip, _ = _feed(DivergenceDetector(), _oscillation(0.6, 0.5**0.5, 1.0, 20.0))
    assert trip is None


def test_an_oscillation_that_does_not_decay_trips_within_its_swings():
    # the SITL past sigma*: a limit cycle of 0.15 m amplitude (0.3 m peak to peak), period 1.8 s
    series = _oscillation(0.15, 1.0, 1.8, 20.0)
    trip, k = _feed(DivergenceDetector(), series)
    assert trip is not None and trip.rule == "oscillation" and trip.agent == 1
    # SWINGS swings of half a period each, confirmed SWING_M past the last extremum: within
    # (SWINGS + 1) half periods plus one more
    half = round(0.9 / DT)
    assert k <= (SWINGS + 2) * half, k
    assert trip.figure == pytest.approx(1.0, abs=0.05)
    assert "swings" in trip.text and "in x" in trip.text


def test_a_growing_oscillation_trips_within_stated_periods():
    # from 2 cm, growing x1.5 a second, period 0.8 s: it trips once its swings pass SWING_M,
    # within SWINGS + 2 half periods of that
    series = _oscillation(0.02, 1.5, 0.8, 30.0)
    trip, k = _feed(DivergenceDetector(), series)
    assert trip is not None and trip.rule == "oscillation"
    assert trip.figure > 1.0
    swing = 2 * np.abs(series[:, 0])  # peak to peak at each time, from the envelope
    first_big = int(np.argmax(swing >= SWING_M))
    assert k - first_big <= (SWINGS + 2) * round(0.4 / DT), (k, first_big)


def test_a_rise_from_a_settled_formation_that_then_decays_does_not_trip():
    # the transient after agents rejoin: the error rises from a settled 2 mm to 0.6 m in 3.2 s
    # (x300: three windows of more than x1.25 each) and decays; growth counts from 5 cm up
    t = np.arange(0.0, 12.0, DT)
    rise = 0.002 * np.exp(t * math.log(0.61 / 0.002) / 3.2)
    err = np.where(t < 3.2, rise, 0.61 * np.exp(-(t - 3.2) / 1.5))
    trip, _ = _feed(DivergenceDetector(), np.c_[err, np.zeros_like(t), np.zeros_like(t)])
    assert trip is None, trip


def test_a_monotone_divergence_trips_on_growth():
    # no oscillation: the error grows x1.6 a second from 5 cm (a loop gain above 1 at DC)
    t = np.arange(0.0, 10.0, DT)
    series = np.c_[0.05 * 1.6**t, 0.5 * 0.05 * 1.6**t, np.zeros_like(t)]
    trip, k = _feed(DivergenceDetector(), series)
    assert trip is not None and trip.rule == "growth"
    assert trip.figure >= 1.25**3
    assert k * DT <= 6.0  # three growing windows after the error passes the 0.3 m floor


def test_a_formation_step_and_its_approach_do_not_trip():
    """The slot jumps 2.6 m (faster than a vehicle flies: the history starts again), the
    vehicle approaches it at its speed limit and overshoots once by 10 cm."""
    t = np.arange(0.0, 20.0, DT)
    x = np.where(t < 2.0, 0.01, -2.6 + 0.71 * (t - 2.0))
    x = np.where(x > 0.0, 0.1 * np.exp(-(t - 2.0 - 2.6 / 0.71)), x)
    series = np.c_[x, np.zeros_like(x), np.zeros_like(x)]
    trip, _ = _feed(DivergenceDetector(), series)
    assert trip is None


def test_the_altitude_floor_trips_at_once_and_an_agent_out_of_the_formation_is_forgotten():
    det = DivergenceDetector()
    assert det.add(2, 0.0, (0, 0, 0), True, 0.6) is None
    trip = det.add(2, DT, (0, 0, 0), True, 0.45)
    assert trip.rule == "altitude" and trip.figure == pytest.approx(0.45)
    assert "below the floor of 0.5 m" in trip.text
    # not flying the formation (sigma = 0): neither the floor nor the history counts
    assert det.add(3, 0.0, (0, 0, 0), False, 0.1) is None
    series = _oscillation(0.15, 1.0, 1.8, 20.0)
    for k, d in enumerate(series):
        assert det.add(4, k * DT, d, k % 200 != 199, 2.0) is None  # forgotten every 4 s


def _healthy_supervisor(m) -> Supervisor:
    sup = Supervisor(m, 1.0, detector=DivergenceDetector())
    for a in m.sysids:
        sup.heartbeat(a, 0.0, 4, MODE_OFFBOARD)
    return sup


def test_the_supervisor_holds_every_agent_once_and_decides_nothing_after():
    m = default_mission()
    sup = _healthy_supervisor(m)
    series = _oscillation(0.15, 1.0, 1.8, 20.0)
    topologies = []
    for k, d in enumerate(series):
        t = k * DT
        for a in m.sysids:
            sup.heartbeat(a, t, 4, MODE_OFFBOARD)
            sup.formation_error(a, t, d if a == 3 else (0.0, 0.0, 0.0), True, 2.0)
        topologies += sup.update(t)
        if sup.diverged is not None:
            break
    (topo,) = topologies
    assert set(topo.sigma.values()) == {0.0} and "diverged" in topo.reason
    assert sup.diverged.agents == (3,) and sup.diverged.rule == "oscillation"
    (ev,) = [e for e in sup.events if e.kind == "diverged"]
    assert ev.agent == 3 and "agent 3" in ev.reason and "swings" in ev.reason
    # a loss after the hold: recorded, but no topology (sigma stays 0 for everyone)
    t = sup.diverged.t_s + 1.0
    assert sup.update(t) == []
    assert sup.losses and sup.topology is topo


@pytest.mark.slow
def test_the_nominal_replay_margin(default_up_run):
    """The built-in mission's flight (the session's shared run) replayed through the detector:
    it does not trip with the rule as it is, nor with its swing size halved (0.1 m), nor with
    its growth factor lowered to 1.1; and the live summary says nothing diverged."""
    summary, log = default_up_run
    assert summary["diverged"] is None
    m = default_mission()
    gs = read_flight_log(log / "gs.mcap")
    recs = sorted(
        (msg.data["t_mission_s"], a, msg.data)
        for a in m.sysids
        for msg in gs.topic(f"/gs/agent{a}")
    )
    steps = [t for t, _ in m.formation] + [t for t, _ in m.reference]
    topo = sorted(
        e.data["t_mission_s"] for e in gs.topic("/gs/events") if e.data["kind"] == "topology"
    )
    for kw in ({}, {"swing_m": SWING_M / 2}, {"growth": 1.1}):
        det = DivergenceDetector(steps, **kw)
        nxt = 0
        for t, a, d in recs:
            while nxt < len(topo) and t > topo[nxt] + 1e-9:
                det.restart()
                nxt += 1
            err = [d["y"][k] - d["slot"][k] for k in range(3)]
            trip = det.add(a, t, err, d["flying"], -d["y"][2])
            assert trip is None, (kw, trip)


@pytest.mark.slow
def test_forced_sigma_above_sigma_star_is_held_and_landed(tmp_path):
    """The built-in mission at sigma = 3 sigma* with ``law.force``: the design gate would refuse
    it; flown anyway, the formation oscillates; the supervisor holds every vehicle, lands them,
    and the summary says ``diverged``. No vehicle hits the ground hard: each one's last
    touchdown is a landing (under 1 m/s), and each ends disarmed on the ground."""
    import tomli_w

    from ground_station.design.gate import design

    sigma_star = design(default_mission()).sigma_star
    doc = default_mission_doc()
    doc["law"] = {**doc["law"], "sigma": 3 * sigma_star, "force": True}
    parse_mission(doc)  # a mission file that parses
    path = tmp_path / "forced.toml"
    path.write_text(tomli_w.dumps(doc))
    log, sj = tmp_path / "logs", tmp_path / "summary.json"
    r = subprocess.run(
        [*up_cmd(str(path)), "--log", str(log), "--summary-json", str(sj)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-3000:]  # not completed
    assert "diverged" in r.stderr
    s = json.loads(sj.read_text())
    div = s["diverged"]
    assert div is not None and not s["completed"], s["failure"]
    assert div["agents"] and div["rule"] in ("oscillation", "growth", "altitude")
    assert 2.0 <= div["t_mission_s"] <= 15.0, div
    assert div["t_land_s"] == pytest.approx(div["t_mission_s"] + 3.0, abs=0.05)
    assert "DIVERGED" in r.stdout and any(p["name"] == "held (diverged)" for p in s["phases"])
    kinds = [e["kind"] for e in s["events"]]
    assert "diverged" in kinds and "failsafe" in kinds
    gs = read_flight_log(log / "gs.mcap")
    topo = [msg.data for msg in gs.topic("/gs/topology")]
    assert set(topo[-1]["sigma"].values()) == {0.0} and "diverged" in topo[-1]["reason"]
    for a in default_mission().sysids:
        v = read_flight_log(log / f"vehicle{a}.mcap")
        states = v.topic("/vehicle/state")
        z = np.array([msg.data["position_ned_m"][2] for msg in states])
        vz = np.array([msg.data["velocity_ned_m_s"][2] for msg in states])
        ground = np.array([msg.data["on_ground"] for msg in states])
        assert z.max() <= 0.01, a  # never below the ground
        touch = np.nonzero(ground[1:] & ~ground[:-1])[0]
        assert touch.size >= 1 and vz[touch[-1]] < 1.0, (a, vz[touch])
        texts = [msg.data["text"] for msg in v.topic("/vehicle/events")]
        assert texts[-1] == "disarmed: landed", (a, texts[-3:])
