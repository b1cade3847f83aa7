"""Hosts that leave and come back (issue 14 point 4): three network namespaces on one bridge
(:mod:`sitl.hosts`) as three hosts, each with a ``tiltswarm router``, two ``tiltswarm sitl``
vehicles (realtime, on the host's loopback) and one ``tiltswarm gs`` shard flying them as a
zenoh client of its router; the mission's coordinator (``tiltswarm gs --coordinator``) on
host 1. One six-agent mission: a ring, agent 1 pinned, one formation.

- A: host 3 cut off mid-formation: its agents 5 and 6 are lost within the heartbeat window,
  the four others re-form and settle; host 3's shard says the coordinator is silent and holds
  its vehicles; the link restored before the hold runs out: 5 and 6 are re-admitted, the six
  re-form, the mission completes.
- B: the coordinator's host cut off: the shards of hosts 2 and 3 say the coordinator is
  silent, hold, then land their vehicles (and say why); the vehicles end disarmed.
- C: 20 % random kernel loss (nftables in host 2, on what arrives from host 1) for the whole
  mission: it completes, and the rule's counter shows what it dropped.

Routers: router k connects to the routers of hosts 1..k-1 only (host 1's listens, host 3's
connects to both). Each pair of routers then has one TCP link. When both sides of a pair
connect, zenoh (eclipse-zenoh 1.10.2) puts both TCP links in one transport, and it closes the
second link only after zenoh's 10 s default lease, not the 0.8 s tiltswarm sets. A router that
was cut off was then seen gone 10.8 s after the cut instead of 0.8 s (measured).

Root, iproute2 and a kernel with bridges and veth are needed (the tests skip with the reason
elsewhere); C also needs nftables (installed with apt-get as root when missing, else skipped,
naming why).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sitl import hosts
from sitl.launch import sitl_argv, tiltswarm_argv

pytestmark = pytest.mark.slow

ROUTER_PORT = 7447
#: agents of host k: 2k-1 and 2k; vehicle N listens on udpin:127.0.0.1:14540+N inside its host
AGENTS = {1: (1, 2), 2: (3, 4), 3: (5, 6)}
#: mission heartbeat window (the default: 3 missed at 10 Hz) [s]
WINDOW_S = 0.3
#: hexagon of radius 1.5 m, agent 1 at angle 0 (the vehicles start under their slots)
RADIUS_M = 1.5


def _slot(a: int) -> tuple[float, float]:
    ang = 2 * math.pi * (a - 1) / 6
    return round(RADIUS_M * math.cos(ang), 6), round(RADIUS_M * math.sin(ang), 6)


def write_mission(path: Path, name: str, duration_s: float) -> Path:
    """The six-agent mission: ring graph, agent 1 pinned, the hexagon, realtime defaults."""
    lines = [
        f'name = "{name}"',
        f"duration_s = {duration_s}",
        "[controller]",
        *(
            f"{c} = {{ num = [1.0, 3.0], den = [1.0, 1.0] }}"
            for c in ("x", "y", "z", "phi", "theta", "psi")
        ),
    ]
    for a in range(1, 7):
        n, e = _slot(a)
        lines += [
            "[[agents]]",
            f"sysid = {a}",
            f'mavlink = "udpout:127.0.0.1:{14540 + a}"',
            f"start = [{n}, {e}]",
        ]
    ring = ", ".join(f"[{a}, {a % 6 + 1}, 1.0]" for a in range(1, 7))
    offsets = ", ".join(f'"{a}" = [{_slot(a)[0]}, {_slot(a)[1]}, 0, 0, 0, 0]' for a in range(1, 7))
    lines += [
        "[graph]",
        f"edges = [{ring}]",
        'pinning = { "1" = 1.0 }',
        "[[reference]]",
        "t = 0.0",
        "r = [0.0, 0.0, -2.0, 0.0, 0.0, 0.0]",
        "[[formation]]",
        "t = 0.0",
        'name = "hexagon"',
        f"offsets = {{ {offsets} }}",
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------- processes in the hosts
class Proc:
    """A process in a host: stdout read line by line (kept, and queued for :meth:`wait_line`),
    stderr to a file."""

    def __init__(self, host: hosts.Host, argv: list[str], name: str, tmp: Path) -> None:
        self.name = name
        self.err_path = tmp / f"{name}.stderr"
        self._err = open(self.err_path, "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            host.argv(argv),
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line.rstrip("\n"))
        self._q.put(None)

    def wait_line(self, pattern: str, timeout_s: float) -> tuple[str, float]:
        """The next stdout line matching ``pattern`` (a regex) and the monotonic time it was
        read; AssertionError after ``timeout_s`` or when the process ends first."""
        deadline = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(
                    f"{self.name}: no line /{pattern}/ in {timeout_s:g} s; last lines:\n"
                    + "\n".join(self.lines[-15:])
                    + f"\nstderr: {self.stderr()[-1500:]}"
                )
            try:
                line = self._q.get(timeout=min(left, 0.2))
            except queue.Empty:
                continue
            if line is None:
                raise AssertionError(
                    f"{self.name} ended (exit {self.proc.wait()}) before /{pattern}/; last "
                    "lines:\n" + "\n".join(self.lines[-15:]) + f"\nstderr: {self.stderr()[-1500:]}"
                )
            if rx.search(line):
                return line, time.monotonic()

    def stderr(self) -> str:
        if not self._err.closed:
            self._err.flush()
        return self.err_path.read_text(errors="replace")

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(
                f"{self.name} still running after {timeout_s:g} s; last lines:\n"
                + "\n".join(self.lines[-15:])
            ) from None

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)
        self._reader.join(5)
        self._err.close()


class Swarm:
    """Three hosts, their routers, vehicles and shards, and the coordinator on host 1."""

    def __init__(self, lan: hosts.Lan, tmp: Path, mission: Path) -> None:
        self.lan, self.tmp, self.mission = lan, tmp, mission
        self.procs: list[Proc] = []
        self.shards: dict[int, Proc] = {}
        self.coordinator: Proc | None = None

    def _start(self, host: hosts.Host, argv: list[str], name: str) -> Proc:
        p = Proc(host, argv, name, self.tmp)
        self.procs.append(p)
        return p

    def endpoint(self, host: hosts.Host) -> str:
        return f"tcp/{host.addr}:{ROUTER_PORT}"

    def start(self) -> None:
        ts = tiltswarm_argv()
        routers = []
        for h in self.lan.hosts:
            argv = [*ts, "router", "--listen", self.endpoint(h)]
            for o in self.lan.hosts[: h.number - 1]:  # one link a pair (module doc)
                argv += ["--connect", self.endpoint(o)]
            routers.append(self._start(h, argv, f"router{h.number}"))
        for r in routers:
            r.wait_line(r"^tiltswarm router .*: listening on", 30.0)
        for h in self.lan.hosts:
            for a in AGENTS[h.number]:
                n, e = _slot(a)
                argv = sitl_argv(a, 14540 + a, "realtime", None, [f"--start={n},{e}"])
                self._start(h, argv, f"vehicle{a}")
        h1 = self.lan.hosts[0]
        self.coordinator = self._start(
            h1,
            [
                *ts,
                "gs",
                str(self.mission),
                "--coordinator",
                *("--zenoh-mode", "client", "--zenoh-connect", self.endpoint(h1)),
                *("--summary-json", str(self.tmp / "coordinator.json")),
                *("--log", str(self.tmp / "logs")),
            ],
            "coordinator",
        )
        for h in self.lan.hosts:
            agents = ",".join(map(str, AGENTS[h.number]))
            self.shards[h.number] = self._start(
                h,
                [
                    *ts,
                    "gs",
                    str(self.mission),
                    *("--agents", agents, "--shard-name", f"host{h.number}"),
                    *("--zenoh-mode", "client", "--zenoh-connect", self.endpoint(h)),
                    *("--summary-json", str(self.tmp / f"shard{h.number}.json")),
                    "--quiet",
                ],
                f"shard{h.number}",
            )

    def summary(self, name: str) -> dict:
        path = self.tmp / f"{name}.json"
        assert path.exists(), f"no {path.name}: {self.find(name).stderr()[-1500:]}"
        return json.loads(path.read_text())

    def find(self, name: str) -> Proc:
        return next(p for p in self.procs if p.name == name)

    def stop(self) -> None:
        for p in self.procs:
            p.stop()


@pytest.fixture
def lan(request):
    """Three hosts on a bridge (deleted at teardown, with whatever still runs inside)."""
    reason = hosts.probe()
    if reason is not None:
        pytest.skip(reason)
    lan = hosts.Lan(3)
    request.addfinalizer(lan.delete)
    return lan.create()


@pytest.fixture
def swarm(lan, tmp_path, request):
    """``swarm(mission)``: the swarm of the module doc started on ``lan``; stopped at
    teardown (before the hosts go)."""

    def start(mission: Path) -> Swarm:
        s = Swarm(lan, tmp_path, mission)
        request.addfinalizer(s.stop)
        s.start()
        return s

    return start


def _formation_flies(s: Swarm, timeout_s: float = 90.0) -> None:
    s.coordinator.wait_line(r"stage: formation: mission clock starts", timeout_s)
    s.coordinator.wait_line(r"phase hexagon: every agent within 5 cm", 20.0)


def _events(summary: dict, kind: str) -> list[dict]:
    return [e for e in summary["events"] if e["kind"] == kind]


# ---------------------------------------------------------------- A: a host leaves, returns
def _agents_said(proc, label: str, expected: set[int], timeout_s: float) -> set[int]:
    """The agents of ``label`` lines (``LOST agent 5: ...``, or ``LOST agents 5, 6: ...`` for
    agents declared in the same or adjacent ticks) until ``expected`` are all said (or as many
    lines as agents): either may come first, alone or together."""
    said: set[int] = set()
    for _ in expected:
        if expected <= said:
            break
        line, _t = proc.wait_line(rf"{label} agents? [\d, ]+: ", timeout_s)
        got = re.search(rf"{label} agents? ([\d, ]+):", line).group(1)
        said |= {int(a) for a in got.split(", ")}
    return said


def test_a_host_cut_off_is_lost_the_rest_reform_and_it_is_readmitted(lan, swarm, tmp_path):
    from ground_station.runtime.shard_follow import COORDINATOR_HOLD_S, COORDINATOR_LOST_S

    s = swarm(write_mission(tmp_path / "m.toml", "three hosts, one leaves", 28.0))
    c, h3 = s.coordinator, lan.hosts[2]
    _formation_flies(s)
    t_cut = time.monotonic()
    h3.cut()
    lost = _agents_said(c, "LOST", {5, 6}, 5.0)
    assert lost == {5, 6}, lost
    # the four re-form without 5 and 6: one phase when both are declared in the same or adjacent
    # ticks ('without 5, 6'), else the phase of the later loss
    _, t_settled = c.wait_line(r"phase without (5, 6|[56]): every agent within 5 cm", 25.0)
    hold_left = t_cut + COORDINATOR_LOST_S + COORDINATOR_HOLD_S - time.monotonic()
    assert hold_left > 2.0, f"re-formed with {hold_left:.1f} s of the hold left"
    t_restore = time.monotonic()
    h3.restore()
    back = _agents_said(c, "rejoined", {5, 6}, 10.0)
    assert back == {5, 6}, back
    c.wait_line(r"phase [\d, ]+ rejoined: every agent within 5 cm", 30.0)
    assert c.wait(60.0) == 0, c.stderr()[-2000:]
    sm = s.summary("coordinator")
    assert sm["completed"], sm["failure"]
    losses = {x["agent"]: x for x in sm["losses"]}
    assert sorted(losses) == [5, 6], sm["losses"]
    for x in losses.values():
        assert "link silent" in x["reason"], x
        assert 0 < x["detect_latency_s"] <= WINDOW_S + 0.2, x
        assert x["t_rejoined_s"] is not None and x["t_rejoined_s"] > x["t_detected_s"], x
    last = sm["losses"][-1]  # in detection order: its phase runs to the rejoin
    assert last["t_reformed_s"] is not None, last  # the phase it opened settled
    assert sorted(e["agent"] for e in _events(sm, "rejoined")) == [5, 6]
    topo = [e["text"] for e in _events(sm, "topology")]
    assert any("rejoined [5, 6]" in t and "graph over [1, 2, 3, 4, 5, 6]" in t for t in topo), topo
    phases = {p["name"]: p for p in sm["phases"]}
    without = "without 5, 6" if "without 5, 6" in phases else f"without {last['agent']}"
    rejoined = [p["name"] for p in sm["phases"] if p["name"].endswith("rejoined")][-1]
    for name in (without, rejoined):
        assert phases[name]["settle_s"] is not None, phases[name]
    # host 3's shard held its vehicles while the coordinator was silent, then followed it again
    assert s.shards[3].wait(30.0) == 0, s.shards[3].stderr()[-2000:]
    s3 = s.summary("shard3")
    said = [e["text"] for e in _events(s3, "coordinator")]
    assert any("the coordinator is silent" in t and "hold" in t for t in said), said
    assert any("the coordinator is back" in t for t in said), said
    assert s3["completed"], s3["failure"]
    for k in (1, 2):
        assert s.shards[k].wait(30.0) == 0, s.shards[k].stderr()[-2000:]
    first = min(x["t_detected_s"] for x in losses.values())
    print(
        "A: detected "
        + ", ".join(f"{a}: {x['detect_latency_s']:.3f} s" for a, x in sorted(losses.items()))
        + f"; without 5, 6 settled {phases[without]['settle_s']:.2f} s after detection"
        + f" (wall {t_settled - t_cut:.2f} s after the cut); link restored after "
        f"{t_restore - t_cut:.2f} s; rejoined "
        + ", ".join(f"{a}: {x['t_rejoined_s'] - first:.2f} s" for a, x in sorted(losses.items()))
        + f" after detection; the six settled {phases[rejoined]['settle_s']:.2f} s after"
    )


# ---------------------------------------------------------------- B: the coordinator's host
def test_the_coordinators_host_cut_off_the_shards_hold_then_land(lan, swarm, tmp_path):
    from ground_station.runtime.shard_follow import COORDINATOR_HOLD_S, COORDINATOR_LOST_S

    s = swarm(write_mission(tmp_path / "m.toml", "three hosts, coordinator cut", 40.0))
    _formation_flies(s)
    t_cut = time.monotonic()
    lan.hosts[0].cut()
    budget = COORDINATOR_LOST_S + COORDINATOR_HOLD_S + 40.0  # hold, then land
    for k in (2, 3):
        assert s.shards[k].wait(budget - (time.monotonic() - t_cut)) == 1
    for k in (2, 3):
        sm = s.summary(f"shard{k}")
        assert not sm["completed"]
        assert sm["failure"].startswith("the coordinator silent for "), sm["failure"]
        said = [e["text"] for e in _events(sm, "coordinator")]
        assert any("the coordinator is silent" in t for t in said), said
        stages = [e["text"] for e in sm["events"] if e["kind"] == "shard"]
        assert any("land: failsafe: the coordinator silent" in t for t in stages), stages
        assert "failsafe: the coordinator silent" in s.shards[k].stderr() or (
            "the coordinator silent" in s.shards[k].stderr()
        )
        assert any(e["kind"] == "shard" and "done" in e["text"] for e in sm["events"])
    # the vehicles of hosts 2 and 3 are on the ground, disarmed
    for k in (2, 3):
        for a in AGENTS[k]:
            hb = _heartbeat_in(lan.hosts[k - 1], a)
            assert hb["armed"] is False, (a, hb)


def _heartbeat_in(host: hosts.Host, sysid: int) -> dict:
    """The HEARTBEAT of vehicle ``sysid`` as a GCS inside ``host`` reads it."""
    code = (
        "import json, sys\n"
        "from ground_station.runtime.vehicle_link import VehicleLink\n"
        "from tiltswarm.mavlink import mav\n"
        f"g = VehicleLink('udpout:127.0.0.1:{14540 + sysid}', {sysid})\n"
        "hb = g.wait_message('HEARTBEAT', timeout_s=10.0)\n"
        "print(json.dumps({'armed': bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),"
        " 'mode': int(hb.custom_mode)}))\n"
    )
    r = subprocess.run(
        host.argv([sys.executable, "-c", code]),
        capture_output=True,
        text=True,
        timeout=30,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert r.returncode == 0, r.stderr[-1500:]
    return json.loads(r.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------- C: kernel loss between hosts
def _nft_or_skip() -> None:
    if shutil.which("nft") is None and os.geteuid() == 0 and shutil.which("apt-get"):
        subprocess.run(
            ["apt-get", "install", "-y", "nftables"], capture_output=True, text=True, timeout=300
        )
    reason = hosts.probe(nft=True)
    if reason is not None:
        pytest.skip(reason)


def test_twenty_percent_kernel_loss_between_two_hosts(lan, swarm, tmp_path):
    _nft_or_skip()
    h1, h2, _ = lan.hosts
    h2.nft_loss(20, from_host=h1)
    s = swarm(write_mission(tmp_path / "m.toml", "three hosts, a lossy link", 12.0))
    c = s.coordinator
    assert c.wait(120.0) == 0, c.stderr()[-2000:]
    sm = s.summary("coordinator")
    assert sm["completed"], sm["failure"]
    packets, _bytes = h2.nft_dropped()
    assert packets > 50, f"the nft rule dropped {packets} packets"
    for k in (1, 2, 3):
        assert s.shards[k].wait(30.0) == 0, s.shards[k].stderr()[-2000:]
    print(
        f"C: nft dropped {packets} packets from host 1 at host 2; losses "
        f"{[(x['agent'], x['reason']) for x in sm['losses']]}"
    )
