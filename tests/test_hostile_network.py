"""The swarm on a hostile network: ``tiltswarm up`` on real processes under the lockstep clock
with the simulated link impairment (tiltswarm.impair) and faults; every figure is read from the
summary JSON and the MCAP logs the run leaves.

Every scenario also checks that no process crashed, that each MCAP file reads back (a killed
vehicle's to within its last second), and that every refused input left a counted trace."""

import re
from pathlib import Path

import numpy as np
import pytest

from ground_station.mission import default_mission, load_mission
from ground_station.view.report import build_report, read_logs
from tests.conftest import phase, settled, up_out, up_start, up_wait
from tiltswarm.flightlog import log_difference, read_flight_log

pytestmark = pytest.mark.slow
MISSIONS = Path(__file__).parent / "missions"
SLOT_TOLERANCE_M = 0.05  # the summary's settling band


def up(tmp_path: Path, *args: str) -> tuple[dict, Path, str]:
    return up_out(tmp_path, *args, "--no-figures")


def vehicle_output(log: Path, sysid: int) -> Path:
    """The output file of the process that flew vehicle ``sysid``: ``vehicle<N>.out``, or
    ``vehicles<A>-<B>.out`` of a process that flew several (``--vehicles-per-process``)."""
    alone = log / f"vehicle{sysid}.out"
    if alone.exists():
        return alone
    for p in log.glob("vehicles*-*.out"):
        lo, hi = (int(x) for x in p.stem.removeprefix("vehicles").split("-"))
        if lo <= sysid <= hi:
            return p
    raise FileNotFoundError(f"no output of vehicle {sysid} in {log}")


def intact(summary: dict, log: Path, killed: dict[int, float] | None = None) -> dict:
    """No crash, every log readable (a killed vehicle's to within a second of the kill);
    returns the ground station's last /gs/links record."""
    killed = killed or {}
    for a in summary["agents"]:
        code = summary["vehicle_exit_codes"][str(a)]
        out = vehicle_output(log, a).read_text(errors="replace")
        assert "Traceback" not in out, out[-2000:]
        v = read_flight_log(log / f"vehicle{a}.mcap")
        if a in killed:
            assert code == -9
            assert v.last_time_s >= summary["mission_start_s"] + killed[a] - 1.0
        else:
            assert code == 0, (a, out[-2000:])
            assert v.complete, (a, v.problem)
            assert len(v.topic("/vehicle/link")) > 10
    gs = read_flight_log(log / "gs.mcap")
    assert gs.complete, gs.problem
    # tiltswarm report tells the same story from the logs alone
    doc = build_report(read_logs(log))
    assert [p["name"] for p in doc["phases"]] == [p["name"] for p in summary["phases"]]
    for p, q in zip(doc["phases"], summary["phases"], strict=True):
        assert p["settle_s"] == q["settle_s"] and p["err_max_m"] == pytest.approx(q["err_max_m"])
    assert [x["agent"] for x in doc["losses"]] == [x["agent"] for x in summary["losses"]]
    assert doc["gs_links"]["rejected"] == gs.topic("/gs/links")[-1].data["rejected"]
    return gs.topic("/gs/links")[-1].data


def test_twenty_percent_loss_everywhere(tmp_path, default_up_run):
    """20 % random loss on every link for the whole mission: the formation error stays within
    twice the nominal run's; no agent is lost but the built-in mission's faulty one."""
    nominal, _ = default_up_run
    summary, log, _ = up(tmp_path, "--link", "all:loss=20")
    assert summary["completed"]
    assert [x["agent"] for x in summary["losses"]] == [4]  # only the hardware fault
    for name in ("diamond", "triangle", "without 4"):
        p, p0 = phase(summary, name), phase(nominal, name)
        settled(p)
        assert p["err_rms_m"] <= 2.0 * p0["err_rms_m"], (p, p0)
        assert p["settle_s"] <= 2.0 * p0["settle_s"], (p, p0)
    rec = intact(summary, log)
    links = rec["links"]
    assert len(links) == 6 * 2 + 6 * 5  # MAVLink up + down per agent, zenoh node to node
    for name, st in links.items():
        assert st["offered"] > 100, name
        assert 17.0 < st["loss_pct"] < 23.0, (name, st)
        assert st["lost"] == st["lost_random"]


def test_latency_and_jitter_everywhere(tmp_path):
    """200 ms +- 50 ms latency on every link (2 % reordered): the design step counts the link
    latency in the loop delay, lowers sigma and warns before take-off that the formation will
    be slow; the formation stays stable (measured: errors shrink, nobody is lost)."""
    summary, log, out = up(tmp_path, "--link", "all:latency=200,jitter=50,reorder=2")
    assert re.search(r"design warning: link latency adds 75\d ms", out), out[:2000]
    assert "design warning: delay margin too small" in out
    d = summary["design"]
    assert d["link_delay_s"] == pytest.approx(0.75, abs=0.005) and d["sigma"] < 0.2
    assert summary["completed"]
    assert [x["agent"] for x in summary["losses"]] == [4]
    gs = read_flight_log(log / "gs.mcap")
    # stable: each flying agent's distance from its slot shrinks over the last formation
    # phase (no growing oscillation), and never exceeds the largest formation move
    t_fault = 25.0
    for a in (1, 2, 3, 5, 6):
        rec = [m.data for m in gs.topic(f"/gs/agent{a}") if m.data["flying"]]
        t = np.array([r["t_mission_s"] for r in rec])
        e = np.array([r["err_m"] for r in rec])
        assert e.max() < 4.0, a  # the largest formation move is 3.6 m
        late = e[t > summary["phases"][-1]["t_end_s"] - 3.0]
        early = e[(t > t_fault + 1.0) & (t < t_fault + 4.0)]
        assert late.max() < early.max(), a
    rec = intact(summary, log)
    for name, st in rec["links"].items():
        assert 0.19 < st["mean_delay_ms"] / 1e3 < 0.23, (name, st)
        assert st["delay_max_s"] <= 0.25 + 0.04 + 0.021, (name, st)  # + reorder hold + step
    # overtaken setpoints and telemetry were refused, and counted where they arrived
    by_reason = {}
    for a in summary["agents"]:
        link = read_flight_log(log / f"vehicle{a}.mcap").topic("/vehicle/link")[-1].data
        for k, v in link["by_reason"].items():
            by_reason[k] = by_reason.get(k, 0) + v
    assert by_reason.get("setpoint: out of order", 0) > 0
    assert sum(r["telemetry_out_of_order"] for r in rec["rejected"].values()) > 0
    assert sum(r["zenoh_overtaken"] for r in rec["rejected"].values()) > 0


@pytest.fixture(scope="module")
def losses_run(tmp_path_factory):
    return up(tmp_path_factory.mktemp("losses"), str(MISSIONS / "hostile_losses.toml"))


def test_rotor_failure_alarm_excluded_lands_others_reform(losses_run):
    summary, log, _ = losses_run
    assert summary["completed"]
    rotor = summary["losses"][0]
    assert rotor["agent"] == 4 and "EMERGENCY" in rotor["reason"]
    assert rotor["t_lost_s"] == pytest.approx(12.0, abs=0.03)
    assert rotor["detect_latency_s"] <= 0.5
    v4 = read_flight_log(log / "vehicle4.mcap")
    texts = [m.data["text"] for m in v4.topic("/vehicle/events")]
    assert any(t.startswith("mode LAND: hardware fault: rotor 2") for t in texts), texts
    assert texts[-1] == "disarmed: landed"
    assert v4.topic("/vehicle/state")[-1].data["on_ground"]
    gs = read_flight_log(log / "gs.mcap")
    topo = [m.data for m in gs.topic("/gs/topology")]
    after = next(t for t in topo if "lost [4]" in t["reason"])
    assert after["sigma"]["4"] == 0.0 and all(4 not in e[:2] for e in after["edges"])
    intact(summary, log, killed={1: 20.0, 3: 36.0, 5: 36.0})


def test_pinned_agent_lost_another_is_pinned_and_tracks(losses_run):
    summary, log, _ = losses_run
    pinned = next(x for x in summary["losses"] if x["agent"] == 1)
    assert pinned["detect_latency_s"] <= 0.3 + 0.02 + 1e-6
    gs = read_flight_log(log / "gs.mcap")
    topo = next(m.data for m in gs.topic("/gs/topology") if "lost [1]" in m.data["reason"])
    assert topo["pinning"]["1"] == 0.0
    assert sum(g > 0 for g in topo["pinning"].values()) >= 1  # someone else follows the leader
    # the leader reference moves at 25 s, after the loss: the four track it into their slots
    p = phase(summary, "without 1")
    settled(p)
    assert p["t_start_s"] + p["settle_s"] > 25.0
    mission = load_mission(MISSIONS / "hostile_losses.toml")
    r = np.array(mission.reference_at(30.0)[:3])
    for a in (2, 3, 5, 6):
        last = [m.data for m in gs.topic(f"/gs/agent{a}") if m.data["t_mission_s"] < 36.0][-1]
        assert np.allclose(last["slot"][:3], r + np.array(last["h"][:3]))
        assert last["err_m"] < SLOT_TOLERANCE_M, (a, last)


def test_two_agents_lost_at_the_same_instant(losses_run):
    summary, log, _ = losses_run
    both = [x for x in summary["losses"] if x["agent"] in (3, 5)]
    assert len(both) == 2
    assert all(x["t_lost_s"] == pytest.approx(36.0, abs=0.03) for x in both)
    assert all(x["detect_latency_s"] <= 0.3 + 0.02 + 1e-6 for x in both)
    gs = read_flight_log(log / "gs.mcap")
    topo = [m.data for m in gs.topic("/gs/topology")]
    final = topo[-1]
    assert "lost [3, 5]" in final["reason"]  # one decision for both
    assert {a for a, s in final["sigma"].items() if s > 0} == {"2", "6"}
    assert not any(p["name"] in ("without 3", "without 5") for p in summary["phases"])
    settled(phase(summary, "without 3, 5"))  # one phase for both


def test_zenoh_partition_for_five_seconds_then_healed(tmp_path):
    """The zenoh peer graph split into two halves for 5 s, then healed (flown with MAVLink 2
    signing on, as ``tiltswarm up --signing-key`` sets it up for every vehicle)."""
    key = bytes(range(100, 132)).hex()
    summary, log, _ = up(tmp_path, str(MISSIONS / "zenoh_partition.toml"), "--signing-key", key)
    assert summary["completed"] and summary["losses"] == []  # nobody is lost to a partition
    settled(phase(summary, "diamond"))
    tri = phase(summary, "triangle")
    settled(tri)  # the whole formation restored after the heal at 19 s
    assert tri["t_start_s"] + tri["settle_s"] > 19.0
    # while split: the half with the pinned agent 1 goes on into its slots, the other half
    # (no pinned agent, no neighbour outputs from across) holds together: nobody runs off
    gs = read_flight_log(log / "gs.mcap")
    for a in range(1, 7):
        rec = [m.data for m in gs.topic(f"/gs/agent{a}")]
        t = np.array([r["t_mission_s"] for r in rec])
        e = np.array([r["err_m"] for r in rec])
        at = {x: float(np.interp(x, t, e)) for x in (14.0, 19.0)}
        split = e[(t >= 14.0) & (t <= 19.0)]
        if a in (1, 2, 3):
            assert at[19.0] < 0.25, (a, at)
        else:
            assert split.max() <= at[14.0] + 0.05, (a, at)
    rec = intact(summary, log)
    links = rec["links"]
    # the cut edges of the graph, both ways (2-4, 2-5, 3-5, 3-6): 5 s of 50 Hz outputs each
    for j, i in ((2, 4), (4, 2), (2, 5), (5, 2), (3, 5), (5, 3), (3, 6), (6, 3)):
        st = links[f"zenoh/{j}->{i}"]
        assert 0.9 * 250 <= st["lost_partition"] <= 1.1 * 250, (j, i, st)
    within = links["zenoh/1->2"]
    assert within["lost"] == 0
    for a in summary["agents"]:  # every vehicle signed, and nothing was refused either way
        v = read_flight_log(log / f"vehicle{a}.mcap")
        assert v.metadata["signing"] == "on"
        assert v.topic("/vehicle/link")[-1].data["bad_signature"] == 0
        assert rec["rejected"][str(a)]["mavlink_bad_signature"] == 0
    events = summary["events"]
    stale = [e for e in events if e["kind"] == "stale"]
    fresh = [e for e in events if e["kind"] == "fresh"]
    assert stale and all(14.0 <= e["t_mission_s"] <= 14.5 for e in stale)
    assert fresh and all(19.0 <= e["t_mission_s"] <= 19.5 for e in fresh)
    assert {e["agent"] for e in stale} == {2, 3, 4, 5, 6}  # 1 has no neighbour across
    assert {e["agent"] for e in fresh} == {2, 3, 4, 5, 6}


def test_default_mission_has_no_impairment():
    assert not default_mission().links.active


def test_impaired_lockstep_runs_are_identical(tmp_path):
    """Seeded impairment under the lockstep clock: two runs of the same mission and seed give
    the same flight, message for message, and the same fate to every message of every link:
    the same logs, byte for byte (bench/lockstep_stress.py repeats it under CPU load). Only
    the summary's wall-clock figures may differ: it is compared on the flight's content. The
    two runs fly at the same time, each under the other's load."""
    mission = str(MISSIONS / "short_impaired.toml")
    started = [up_start(tmp_path / f"run{k}", mission, "--no-figures") for k in (0, 1)]
    runs = [up_wait(s) for s in started]
    (s0, log0, _), (s1, log1, _) = runs
    assert s0["phases"] == s1["phases"] and s0["losses"] == s1["losses"] == []
    l0, l1 = (intact(s, lg) for s, lg, _ in runs)
    assert l0 == l1
    assert all(st["lost_burst"] > 0 for n, st in l0["links"].items() if n.startswith("mavlink"))
    assert sum(st["reordered"] for st in l0["links"].values()) > 0
    assert s0["clock_dead"] == s1["clock_dead"] == []
    # every log whole, to the byte: the ground station's (events, /gs/links counters, nodes)
    # and every vehicle's, from the start-up greeting (counted nowhere) to the last step
    # (the station's last: the clock grants nothing after it)
    names = sorted(p.name for p in log0.glob("*.mcap"))
    assert names == ["gs.mcap", *(f"vehicle{a}.mcap" for a in s0["agents"])]
    assert names == sorted(p.name for p in log1.glob("*.mcap"))
    for name in names:
        assert log_difference(log0 / name, log1 / name) is None, (
            name,
            log_difference(log0 / name, log1 / name),
        )
    out = read_flight_log(log0 / "vehicle1.mcap").topic("/vehicle/output")
    assert len(out) > 1000
    # the run ends at the step the coordinator decided it is done: its next grant is the last
    # (the shards see the decision a step later, as every decision), so the vehicles' last
    # records are of that step (a step integrates from t_k to t_k+1; the log ticks at t_k),
    # none after it
    done = read_flight_log(log0 / "gs.mcap").topic("/gs/events")[-1]
    assert done.data["text"] == "done: every vehicle on the ground", done
    for a in s0["agents"]:
        last_s = read_flight_log(log0 / f"vehicle{a}.mcap").last_time_s
        assert done.time_s - 1e-6 <= last_s < done.time_s + 0.02 - 1e-6, (a, last_s, done.time_s)
