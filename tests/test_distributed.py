"""One mission over several ground-station processes (issue 14): the coordinator and its
shards, real ``tiltswarm gs`` / ``tiltswarm up`` processes on loopback, real zenoh sessions.

- Lockstep across shards: the built-in mission flown with one shard and with three gives the
  same formation record (every agent's y_i, u_i, h_i, sigma_i at every step) and the same
  vehicle logs, byte for byte.
- Refusals before anything takes off: a shard of another mission, of another swarm, an agent
  claimed twice, a second coordinator, a shard with no coordinator (its vehicle stays on the
  ground).
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from ground_station.mission import default_mission
from ground_station.runtime.up import up
from tests.sitl_helpers import Sitl, free_tcp_port, free_udp_port, tiltswarm_cmd
from tiltswarm.flightlog import log_difference, read_flight_log

pytestmark = pytest.mark.slow


def _mission(path: Path, ports, name="two", swarm="tiltswarm", connect_s=20.0) -> Path:
    path.write_text(
        f'name = "{name}"\nswarm = "{swarm}"\nduration_s = 10.0\n[controller]\n'
        + "".join(
            f"{c} = {{ num = [1.0, 3.0], den = [1.0, 1.0] }}\n"
            for c in ("x", "y", "z", "phi", "theta", "psi")
        )
        + "".join(
            f'[[agents]]\nsysid = {i + 1}\nmavlink = "udpout:127.0.0.1:{port}"\n'
            f"start = [{2.0 * i}, 0.0]\n"
            for i, port in enumerate(ports)
        )
        + '[graph]\nedges = [[1, 2, 1.0]]\npinning = { "1" = 1.0 }\n'
        + "[[reference]]\nt = 0.0\nr = [0.0, 0.0, -2.0, 0.0, 0.0, 0.0]\n"
        + '[[formation]]\nt = 0.0\noffsets = { "1" = [1.0, 0, 0, 0, 0, 0], '
        + '"2" = [-1.0, 0, 0, 0, 0, 0] }\n'
        + f"[health]\nconnect_timeout_s = {connect_s}\n"
    )
    return path


def _gs(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*tiltswarm_cmd(), "gs", *args, "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _done(p: subprocess.Popen, timeout_s: float = 60.0) -> tuple[int, str, str]:
    try:
        out, err = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        raise AssertionError(f"still running after {timeout_s} s: {err[-2000:]}") from None
    return p.returncode, out, err


def _stop(*procs: subprocess.Popen) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.communicate()


def _endpoints():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    return ep, ["--zenoh-listen", ep], ["--zenoh-connect", ep]


# ---------------------------------------------------------------- lockstep across shards
def _formation_record(log_dir: Path) -> dict[str, list]:
    log = read_flight_log(log_dir / "gs.mcap")
    return {
        t: [(m.time_s, m.data) for m in log.topic(t)]
        for t in sorted({m.topic for m in log.messages})
        if t.startswith("/gs/agent") or t in ("/gs/topology", "/gs/reference")
    }


def test_lockstep_gives_the_same_formation_record_with_one_shard_and_with_three(tmp_path):
    m = default_mission()
    runs = {}
    for k in (1, 3):
        res = up(m, "lockstep", tmp_path / f"k{k}", seed=3, echo=lambda *a: None, gs_processes=k)
        assert res.summary["completed"], res.summary["failure"]
        assert res.summary["gs_processes"] == k
        runs[k] = res
    one, three = (_formation_record(runs[k].log_dir) for k in (1, 3))
    assert sorted(one) == sorted(three)
    assert len(one) == len(m.sysids) + 2  # every agent, the topology and the reference
    for topic in one:
        assert one[topic], f"{topic}: no record"
        assert one[topic] == three[topic], f"{topic}: the record differs with three shards"
    # the fault of the built-in mission was injected by its shard and seen by the coordinator
    assert [x["agent"] for x in runs[3].summary["losses"]] == [4]
    assert runs[1].summary["losses"] == runs[3].summary["losses"]
    for a in m.sysids:  # and every vehicle flew the same flight, byte for byte
        name = f"vehicle{a}.mcap"
        assert log_difference(runs[1].log_dir / name, runs[3].log_dir / name) is None
    # three shard processes ran, each with its agents, and ended by themselves
    assert runs[3].summary["gs_exit_codes"] == {"gs-1": 0, "gs-2": 0, "gs-3": 0}
    joined = [e["text"] for e in runs[3].summary["events"] if e["kind"] == "shard"]
    assert sorted(joined) == [
        "shard gs-1 joined: agents [1, 2]",
        "shard gs-2 joined: agents [3, 4]",
        "shard gs-3 joined: agents [5, 6]",
    ]


# ---------------------------------------------------------------- refusals
def test_a_shard_of_another_mission_is_refused_with_both_names(tmp_path):
    ports = [free_udp_port(), free_udp_port()]
    ours = _mission(tmp_path / "a.toml", ports, name="ours")
    theirs = _mission(tmp_path / "b.toml", ports, name="theirs")
    _ep, listen, connect = _endpoints()
    coord = _gs(str(ours), "--coordinator", *listen)
    shard = _gs(str(theirs), "--agents", "1,2", *connect)
    try:
        code, _, err = _done(shard)
        assert code == 1
        assert "'ours'" in err and "'theirs'" in err and "refusing" in err, err
    finally:
        _stop(coord, shard)


def test_a_shard_of_another_swarm_names_both_swarms(tmp_path):
    ports = [free_udp_port(), free_udp_port()]
    ours = _mission(tmp_path / "a.toml", ports)
    other = _mission(tmp_path / "b.toml", ports, swarm="elsewhere", connect_s=3.0)
    _ep, listen, connect = _endpoints()
    coord = _gs(str(ours), "--coordinator", *listen)
    shard = _gs(str(other), "--agents", "1,2", *connect)
    try:
        code, _, err = _done(shard)
        assert code == 1
        assert "no coordinator for swarm 'elsewhere'" in err, err
        assert "'tiltswarm'" in err and "nothing took off" in err, err
    finally:
        _stop(coord, shard)


def _coordinator_visible(ep: str, timeout_s: float = 30.0) -> None:
    """Wait until a session on ``ep`` sees a coordinator's token of swarm ``tiltswarm``."""
    from tiltswarm.zenoh_util import open_session

    session = open_session(connect=[ep])
    try:
        deadline = time.monotonic() + timeout_s
        while not list(session.liveliness().get("tiltswarm/gs/coordinator/*", timeout=0.5)):
            assert time.monotonic() < deadline, "the first coordinator's token never showed"
    finally:
        session.close()


def test_a_second_coordinator_refuses_to_start(tmp_path):
    m = _mission(tmp_path / "m.toml", [free_udp_port(), free_udp_port()])
    ep, listen, connect = _endpoints()
    first = _gs(str(m), "--coordinator", *listen)
    try:
        _coordinator_visible(ep)
        second = subprocess.run(
            [*tiltswarm_cmd(), "gs", str(m), "--coordinator", *connect, "--quiet"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert second.returncode == 2, second.stderr
        assert "a coordinator for swarm 'tiltswarm' already runs" in second.stderr
        assert first.poll() is None  # the first one goes on
    finally:
        _stop(first)


def test_of_two_coordinators_started_together_one_yields(tmp_path):
    m = _mission(tmp_path / "m.toml", [free_udp_port(), free_udp_port()])
    _ep, listen, connect = _endpoints()
    a = _gs(str(m), "--coordinator", *listen)
    b = _gs(str(m), "--coordinator", *connect)
    try:
        deadline = time.monotonic() + 30
        while a.poll() is None and b.poll() is None:
            assert time.monotonic() < deadline, "neither coordinator yielded"
            time.sleep(0.05)
        gone, stays = (a, b) if a.poll() is not None else (b, a)
        code, _, err = _done(gone)
        assert code in (1, 2) and "a coordinator for swarm 'tiltswarm' already runs" in err, err
        time.sleep(1.0)  # the other does not yield as well
        assert stays.poll() is None
    finally:
        _stop(a, b)


def test_an_agent_claimed_by_two_shards_is_refused_before_take_off(tmp_path):
    m = _mission(tmp_path / "m.toml", [free_udp_port(), free_udp_port()])
    _ep, listen, connect = _endpoints()
    summary = tmp_path / "coord.json"
    coord = _gs(str(m), "--coordinator", *listen, "--summary-json", str(summary))
    a = _gs(str(m), "--agents", "1,2", "--shard-name", "alpha", *connect)
    b = _gs(str(m), "--agents", "2", "--shard-name", "beta", *connect)
    try:
        code, _, err = _done(coord)
        assert code == 1
        assert "agent 2 claimed by shards alpha and beta: refused" in err, err
        s = json.loads(summary.read_text())
        assert not any(e["kind"] == "stage" for e in s["events"])  # nothing took off
        for shard in (a, b):
            code, _, err = _done(shard)
            assert code == 1 and "agent 2 claimed by shards alpha and beta" in err, err
    finally:
        _stop(coord, a, b)


def test_a_shard_without_its_coordinator_keeps_its_vehicle_on_the_ground(tmp_path):
    v = Sitl(tmp_path, sysid=1, clock="realtime", log=False)
    try:
        v.wait_heartbeat()
        m = _mission(tmp_path / "m.toml", [v.port, free_udp_port()], connect_s=4.0)
        summary = tmp_path / "shard.json"
        shard = _gs(str(m), "--agents", "1", "--summary-json", str(summary))
        code, _, err = _done(shard)
        assert code == 1 and "no coordinator for swarm 'tiltswarm' in 4 s" in err, err
        texts = [e["text"] for e in json.loads(summary.read_text())["events"]]
        assert any("no coordinator for swarm 'tiltswarm' yet" in t for t in texts), texts
        assert any(t.endswith(": ready: waiting for the coordinator's take-off") for t in texts)
        assert not any(": arm" in t for t in texts), texts
        hb = v.wait_heartbeat()  # the vehicle never armed
        from tiltswarm.mavlink import mav

        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        v.stop()


def test_the_default_split_fits_the_machine():
    from ground_station.runtime.up import default_gs_processes, split_agents

    assert default_gs_processes(6, cores=2) == 1
    assert default_gs_processes(100, cores=2) == 1  # two cores: one process is faster
    assert default_gs_processes(100, cores=8) == 3
    assert default_gs_processes(30, cores=8) == 1
    assert split_agents([1, 2, 3, 4, 5, 6, 7], 3) == [[1, 2, 3], [4, 5], [6, 7]]
    with pytest.raises(ValueError, match=r"1\.\.2 \(one agent"):
        split_agents([1, 2], 3)
