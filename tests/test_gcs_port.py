"""Any ground station on one port (issue 16, point 5): ``--gcs URL`` on ``tiltswarm sitl`` and
``tiltswarm up`` adds a link that sends to a ground station's port, so that one GCS there -
here MAVProxy, listening on one UDP port - sees every vehicle of the swarm with its system id,
as PX4's multi-vehicle SITL sends every instance to UDP 14550."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
from dataclasses import replace

import pytest
import tomli_w
from pymavlink import mavutil

from ground_station.generate import pinned_for, ring_mission
from ground_station.mission import parse_mission
from ground_station.runtime.up import mavlink_lines
from ground_station.runtime.vehicle_link import VehicleLink
from sitl.launch import gcs_url, sitl_argv
from tests.conftest import up_out
from tests.sitl_helpers import Sitl, free_udp_port, tiltswarm_cmd, wait_until
from tiltswarm.lockstep import VehicleClock
from tiltswarm.mavlink import batched, mav

MAVPROXY = shutil.which("mavproxy.py")


def test_gcs_url_forms():
    assert gcs_url("udpout:127.0.0.1:14550") == "udpout:127.0.0.1:14550"
    assert gcs_url("udp:127.0.0.1:14550") == "udpout:127.0.0.1:14550"  # send to, as MAVProxy
    assert gcs_url("localhost:14550") == "udpout:127.0.0.1:14550"  # resolved once, here
    for bad, why in [
        ("14550", "expected"),
        (":14550", "expected"),
        ("udpin:127.0.0.1:14550", "listens"),
        ("tcp:127.0.0.1:5760", "expected"),
        ("udpout:14550", "expected"),
        ("127.0.0.1:port", "not a number"),
        ("127.0.0.1:0", "out of range"),
        ("127.0.0.1:65536", "out of range"),
        ("no-such-host.invalid:14550", "unknown host"),
    ]:
        with pytest.raises(ValueError, match=why) as exc:
            gcs_url(bad)
        assert repr(bad) in str(exc.value)


@pytest.mark.parametrize("n", [3, 12, 13, 100])
def test_up_lists_every_vehicle_url_compactly(n):
    """Every vehicle's port and system id, a line each up to 12 vehicles, then sysid:port
    pairs on lines of at most 100 characters (100 vehicles: 10 to 13 lines)."""
    m = parse_mission(ring_mission(n, 20.0, pinned=pinned_for(n)))
    ports = {a.sysid: 20000 + 7 * a.sysid for a in m.agents}
    flown = replace(
        m, agents=tuple(replace(a, mavlink=f"udpout:127.0.0.1:{ports[a.sysid]}") for a in m.agents)
    )
    lines = mavlink_lines(flown, ["udpout:127.0.0.1:14550"])
    assert "mavproxy.py --master udpin:127.0.0.1:14550" in lines[1]
    listing = lines[2:]
    if n <= 12:
        assert listing == [
            f"vehicle {s}: udpin:127.0.0.1:{p} (sysid {s})" for s, p in ports.items()
        ]
        return
    assert all(len(ln) <= 100 for ln in listing)
    assert len(listing) <= 2 + n // 8
    pairs = " ".join(listing).split(": ", 1)[1].split()
    assert pairs == [f"{a}:{p}" for a, p in ports.items()]


@pytest.mark.parametrize("command", ["up", "sitl"])
def test_bad_gcs_url_is_a_one_line_error_before_anything_starts(tmp_path, command):
    log = tmp_path / "logs"
    args = ["--sysid", "1"] if command == "sitl" else ["--clock", "lockstep"]
    r = subprocess.run(
        [*tiltswarm_cmd(), command, *args, "--log", str(log), "--gcs", "udpout:127.0.0.1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    errors = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert errors == [
        f"tiltswarm {command}: error: argument --gcs: 'udpout:127.0.0.1': expected "
        "udpout:HOST:PORT, udp:HOST:PORT or HOST:PORT"
    ]
    assert r.stdout == ""
    assert not log.exists()  # nothing started: no vehicle, no log folder


@pytest.mark.slow
def test_vehicle_flies_on_when_nothing_listens_on_its_gcs_port(tmp_path):
    """Nothing listens on the ``--gcs`` port: the vehicle flies on, on its other link, sending
    there all the while (a GCS that starts late gets the streams at once and its commands are
    obeyed); then the port goes dead again and nothing changes for the vehicle. Its udpout
    socket is not connected, so the kernel reports no ICMP port unreachable to it; a reported
    one would be a lost frame (tiltswarm.mavlink.MavLink)."""
    port = free_udp_port()
    s = Sitl(tmp_path, sysid=4, extra=["--gcs", f"127.0.0.1:{port}"])  # bare HOST:PORT
    g = s.gcs
    late = None
    try:
        s.fly_to_hover(2.0)
        t0 = g.state.latest["LOCAL_POSITION_NED"].time_boot_ms
        g.wait_for(  # 5 s of flight more with the port dead
            "flying on",
            lambda st: st.latest["LOCAL_POSITION_NED"].time_boot_ms > t0 + 5000,
            timeout_s=20,
        )
        assert abs(g.state.latest["LOCAL_POSITION_NED"].z + 2.0) < 0.05
        assert g.armed
        late = VehicleLink(f"udpin:127.0.0.1:{port}", 4, sysid=250)  # a GCS starts there
        hb = late.wait_message("HEARTBEAT", timeout_s=10)
        assert hb.get_srcSystem() == 4 and hb.type == mav.MAV_TYPE_TRICOPTER
        late.wait_for("streams", lambda st: "LOCAL_POSITION_NED" in st.latest, 10)
        assert late.land().accepted  # a command from the --gcs link is obeyed
        g.wait_for("landed", lambda st: not g.armed, 40)
        late.close()  # the port is dead again
        late = None
        t1 = g.state.latest["LOCAL_POSITION_NED"].time_boot_ms
        g.wait_for(
            "on after the GCS left",
            lambda st: st.latest["LOCAL_POSITION_NED"].time_boot_ms > t1 + 2000,
            timeout_s=10,
        )
        assert s.alive()
    finally:
        if late is not None:
            late.close()
        code = s.stop()
    assert code == 0, s.stderr()[-2000:]
    assert "Traceback" not in s.stderr() and "Error" not in s.stderr()


def test_lockstep_vehicle_answers_on_the_link_a_command_came_on(tmp_path):
    """Two ground stations of system id 255 (ours, and a QGroundControl or MAVProxy on a
    ``--gcs`` port: a udpout link, as here) on two links of a lockstep vehicle: our command's
    COMMAND_ACK comes back to us, not to the other, also when the other's heartbeat is read
    after our command in the same step. The vehicle is held (SIGSTOP) while both arrive, so
    that it reads both links in one pass, ours first - the order that answered on the other's
    link before."""
    vport, gport = free_udp_port(), free_udp_port()
    argv = sitl_argv(1, vport, "lockstep", None, ["--mavlink", f"udpout:127.0.0.1:{gport}"])
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    ours = VehicleLink(f"udpout:127.0.0.1:{vport}", 1)
    other = VehicleLink(f"udpin:127.0.0.1:{gport}", 1)
    ours.send_heartbeats = other.send_heartbeats = False
    clock = VehicleClock({1: ours.link}, 0.02)
    request = (mav.MAV_CMD_REQUEST_MESSAGE, float(mav.MAVLINK_MSG_ID_HOME_POSITION))
    try:
        for step in range(30):
            for m in clock.collect(step):
                ours.absorb(m)
            assert not clock.dead, clock.events
            other.poll()  # takes the vehicle's telemetry (and so learns where it is)
            if step != 10:
                clock.end_step(step, last=step == 29)
                continue
            assert other.state.received > 0  # the second link streams under lockstep
            os.kill(proc.pid, signal.SIGSTOP)
            try:
                with batched([ours.link]):
                    ours.command(*request)
                    clock.end_step(step)
                other.heartbeat()
            finally:
                os.kill(proc.pid, signal.SIGCONT)
        assert proc.wait(30) == 0, proc.stderr.read()[-2000:]
        other.poll()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        ours.close()
        other.close()
    assert [(a.command, a.accepted) for a in ours.state.acks] == [(request[0], True)]
    assert other.state.acks == []
    assert other.state.counts.get("HEARTBEAT", 0) > 0


def _bound(port: int) -> bool:
    """Someone has bound UDP ``port`` on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def _heartbeat_senders(tlog) -> set[int]:
    """System ids of the vehicles (MAV_TYPE_TRICOPTER) whose HEARTBEATs a tlog holds."""
    conn = mavutil.mavlink_connection(str(tlog), dialect="common")
    out = set()
    try:
        while (m := conn.recv_match(type="HEARTBEAT")) is not None:
            if m.type == mav.MAV_TYPE_TRICOPTER:
                out.add(m.get_srcSystem())
    finally:
        conn.close()
    return out


@pytest.mark.slow
@pytest.mark.skipif(
    MAVPROXY is None, reason="MAVProxy is part of the test extra: pip install -e '.[test]'"
)
def test_mavproxy_on_one_port_sees_every_vehicle(tmp_path):
    """MAVProxy listens on one UDP port; ``tiltswarm up --gcs`` flies three agents in lockstep,
    each vehicle also sending there (and to a second --gcs port where nothing listens): the
    mission completes, MAVProxy's telemetry log holds every vehicle's heartbeats under its
    system id, and ``up`` said where each vehicle listens."""
    port, dead = free_udp_port(), free_udp_port()
    tlog = tmp_path / "mav.tlog"
    out = tmp_path / "mavproxy.out"
    mission = tmp_path / "three.toml"
    mission.write_bytes(tomli_w.dumps(ring_mission(3, 10.0, pinned=pinned_for(3))).encode())
    with open(out, "w") as out_f:
        mavproxy = subprocess.Popen(
            [
                MAVPROXY,
                f"--master=udpin:127.0.0.1:{port}",
                "--mav20",
                "--default-modules=link,param",
                f"--logfile={tlog}",
                f"--state-basedir={tmp_path}",
            ],
            stdin=subprocess.PIPE,
            stdout=out_f,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=tmp_path,
        )
    try:
        wait_until("MAVProxy listening", lambda: _bound(port) or mavproxy.poll() is not None, 30)
        assert mavproxy.poll() is None, out.read_text()[-2000:]
        summary, _, printed = up_out(
            tmp_path,
            str(mission),
            "--no-figures",
            *("--gcs", f"udpout:127.0.0.1:{port}", "--gcs", f"udp:127.0.0.1:{dead}"),
        )
        wait_until(  # MAVProxy's log writer flushes on its own schedule
            "every vehicle's heartbeat in MAVProxy's tlog",
            lambda: tlog.exists() and _heartbeat_senders(tlog) == {1, 2, 3},
            30,
            0.5,
        )
    finally:
        if mavproxy.poll() is None:
            mavproxy.terminate()  # its clean shutdown ('exit' only with its requireexit set)
            try:
                mavproxy.wait(15)
            except subprocess.TimeoutExpired:
                mavproxy.kill()
                mavproxy.wait()
    assert summary["completed"], summary["failure"]
    assert summary["vehicle_exit_codes"] == {"1": 0, "2": 0, "3": 0}
    assert summary["clock_dead"] == []
    said = out.read_text()
    for sysid in (1, 2, 3):
        assert f"Detected vehicle {sysid}:1" in said, said[-3000:]
    lines = printed.splitlines()
    for sysid in (1, 2, 3):
        mine = [ln for ln in lines if ln.startswith(f"vehicle {sysid}: udpin:127.0.0.1:")]
        assert len(mine) == 1 and mine[0].endswith(f"(sysid {sysid})"), printed[:3000]
    for p in (port, dead):
        assert any(f"every vehicle also sends to udpout:127.0.0.1:{p}" in ln for ln in lines)
