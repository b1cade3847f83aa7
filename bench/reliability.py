"""Detection latency of a lost agent: MAVLink heartbeats at 1 / 5 / 10 Hz and zenoh liveliness,
measured on real processes, against the fixed windows of the stacks this project is compared to.

What is measured (every latency on this process's ``time.monotonic`` clock, failure to the
moment a real :class:`ground_station.runtime.supervisor.Supervisor` declares the agent lost):

* **heartbeat, kill -9**: a fresh ``tiltswarm sitl`` process per kill (realtime clock,
  ``--no-log``), a ground-station :class:`~ground_station.runtime.vehicle_link.VehicleLink` to it,
  its streams set with ``MAV_CMD_SET_MESSAGE_INTERVAL`` as ``Shard._configure`` sets them
  (HEARTBEAT at the rate, LOCAL_POSITION_NED and ATTITUDE at 50 Hz); the supervisor is built
  from the built-in mission cut down to that one agent with ``[health] heartbeat_rate_hz =
  RATE, missed_heartbeats = 3`` and is driven as ``ground_station.runtime.drivers.run_realtime``
  drives the station: a tick every control period (20 ms) and, in between, the links polled as soon
  as a datagram arrives and what came in handed over by the real ``Shard.observe`` and the
  coordinator's ``apply_health``, stamped with its arrival time (the supervisor still decides
  only at ticks, as in ``run_realtime``).
  The process is killed (SIGKILL) at a uniformly random phase after a heartbeat arrived.
* **heartbeat, silent link**: the vehicle stays alive but cuts its MAVLink both ways
  (``MAV_CMD_INJECT_FAILURE``, ``FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL``, for window + 0.25 s),
  also at a random phase after a heartbeat; the ground station keeps polling and beating. The
  latency runs from the arrival of the last message before the silence (the COMMAND_ACK of the
  cut, or telemetry the vehicle sent before its next link poll applied it); ``from_ack`` and
  ``from_command`` give it from the ACK and from the command sent. One vehicle process per rate
  serves every cut; each cut gets a fresh supervisor. With arrival stamps a cut is declared
  at the first tick more than the window after the last message, so within window + one
  control period + how late that tick ran (``detecting_tick_late``: the scheduling delay).
* **zenoh liveliness**: a child Python process opens a peer session (explicit
  ``tcp/127.0.0.1`` endpoints, connecting to this process's listening session) and declares
  ``tiltswarm/agent/<id>/alive``, as a ground-station node does; this process subscribes
  (``history=True``), waits for the PUT, kills the child with SIGKILL and measures until the
  DELETE (``delete_arrival``) and until the supervisor, fed that DELETE as
  ``Coordinator._on_alive`` feeds it, declares the agent lost (``kill``). A killed process's
  TCP socket is closed by its kernel, so this is zenoh noticing a closed link.
* **zenoh liveliness, frozen** (``--parts frozen``): the same with SIGSTOP (socket open,
  nothing sent): noticed when the lease the frozen node announced expires. ``--frozen N``
  nodes on the tiltswarm lease (``tiltswarm.zenoh_util.LEASE_MS``, target <= 1 s) and, as the
  reference, ``--frozen-reference N`` on zenoh's default lease (10 s), all beside
  ``--burners`` busy loops per core; then ``--soak`` seconds of four live nodes beside the same
  load. A live token deleted during the part (a lease expired by mistake) is counted in
  ``spurious_losses`` and fails the target.

The vehicles sit disarmed on the ground, so the supervisor (:class:`BenchSupervisor`) takes
their heartbeats with ``mode = OFFBOARD``: only its MAVLink rule (whatever
``ground_station/runtime/supervisor.py`` says at run time - nothing heard for the window, or no
HEARTBEAT for it; the JSON counts the reasons it gave) or the liveliness token decides. In
the liveliness case the heartbeat window is 500 s (0.2 Hz, 100 missed) so that only the token
does.

Targets: a killed process detected in <= 0.5 s; a silent link within 3 missed heartbeats plus
one control period (3 / rate + 20 ms). Fixed windows for comparison (cited, not measured):
MAVSDK declares a system disconnected after 3 s without HEARTBEAT
(``HEARTBEAT_TIMEOUT_S = 3.0``, ``src/mavsdk/core/system_impl.h``); ArduPilot's GCS failsafe
``FS_GCS_TIMEOUT`` defaults to 5 s; PX4's ``COM_DL_LOSS_T`` (GCS connection loss) defaults
to 10 s (``src/modules/commander/commander_params.yaml``).

    python bench/reliability.py [--parts heartbeat,liveliness,frozen] [--kills 20] [--rates 1,5,10]
        [--frozen 10] [--frozen-reference 1] [--soak 20] [--burners 1]
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import random
import select
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import read_result, write_result
from ground_station.mission import Mission, default_mission_doc, parse_mission
from ground_station.runtime.coordinator_intake import apply_health
from ground_station.runtime.shard import Shard
from ground_station.runtime.shard_vehicles import _AgentSeq, health_report
from ground_station.runtime.supervisor import MAV_STATE_ACTIVE, MODE_OFFBOARD, Supervisor
from ground_station.runtime.vehicle_link import VehicleLink
from sitl.launch import free_tcp_port, free_udp_port, sitl_argv
from tiltswarm.mavlink import mav
from tiltswarm.swarm_keys import DEFAULT_SWARM, agent_of_key, alive_key

ROOT = Path(__file__).resolve().parents[1]
MISSED = 3
#: How the supervisor words a MAVLink loss (nothing heard / no HEARTBEAT for the window).
LINK_REASONS = ("heartbeat", "link silent")
TARGET_KILL_S = 0.5
#: A frozen node (SIGSTOP) detected within this [s] (issue 14, point 5).
TARGET_FROZEN_S = 1.0
#: A link cut lasts the window plus this [s]: long enough to be declared, no longer.
CUT_MARGIN_S = 0.25
ANCHORS = {
    "mavsdk_heartbeat_timeout_s": {
        "window_s": 3.0,
        "what": "MAVSDK: a system is disconnected after 3 s without HEARTBEAT",
        "source": "mavlink/MAVSDK src/mavsdk/core/system_impl.h HEARTBEAT_TIMEOUT_S = 3.0",
    },
    "ardupilot_fs_gcs_timeout_s": {
        "window_s": 5.0,
        "what": "ArduPilot GCS failsafe: FS_GCS_TIMEOUT, default 5 s",
        "source": "https://ardupilot.org/sub/docs/gcs-failsafe.html (FS_GCS_TIMEOUT)",
    },
    "px4_com_dl_loss_t_s": {
        "window_s": 10.0,
        "what": "PX4 GCS connection loss: COM_DL_LOSS_T, default 10 s",
        "source": "PX4/PX4-Autopilot src/modules/commander/commander_params.yaml COM_DL_LOSS_T",
    },
}

#: Children see this checkout first (an editable install may point at another tree).
CHILD_ENV = dict(
    os.environ,
    PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
)

NODE_CHILD = r"""
import sys, time
import zenoh
from tiltswarm.zenoh_util import session_config
lease = {"transport/link/tx/lease": sys.argv[3]}
session = zenoh.open(session_config(connect=[sys.argv[1]], extra_json5=lease))
token = session.liveliness().declare_token(sys.argv[2])
print("ready", flush=True)
while True:
    time.sleep(3600)
"""


# ---------------------------------------------------------------------------- the supervisor
def lone_mission(sysid: int, rate_hz: float, missed: int) -> Mission:
    """The built-in mission cut down to agent ``sysid`` with the given heartbeat health."""
    doc = copy.deepcopy(default_mission_doc())
    doc.update(
        name=f"reliability bench, agent {sysid}",
        agents=[{"sysid": sysid, "start": [0.0, 0.0]}],
        graph={"edges": [], "pinning": {str(sysid): 1.0}},
        formation=[{"t": 0.0, "name": "point", "offsets": {str(sysid): [0.0] * 6}}],
        health={"heartbeat_rate_hz": rate_hz, "missed_heartbeats": missed},
        faults=[],
    )
    return parse_mission(doc, "reliability")


class Gate:
    """sigma and the sigma* re-check of the built-in mission, as the ground station has them."""

    sigma: float = 1.0
    check: Callable | None = None

    @classmethod
    def load(cls) -> None:
        from ground_station.design.gate import design
        from ground_station.mission import default_mission

        d = design(default_mission())
        cls.sigma, cls.check = d.sigma, d.check


class BenchSupervisor(Supervisor):
    """The real supervisor, told every heartbeat is in OFFBOARD (the vehicles sit disarmed)."""

    def heartbeat(self, agent: int, now_s: float, system_status: int, mode: int) -> None:
        super().heartbeat(agent, now_s, system_status, MODE_OFFBOARD)


def new_supervisor(mission: Mission) -> Supervisor:
    return BenchSupervisor(mission, Gate.sigma, Gate.check)


class StationView:
    """What ``Shard.observe`` reads of its shard, and that method itself, then the shard's
    health report handed to the supervisor as the coordinator hands it (``apply_health``):
    the bench feeds the supervisor through the ground station's own code path."""

    _observe = Shard.observe

    def observe(self) -> None:
        self._observe()
        apply_health(
            self.supervisor, self._seen, self.links, health_report(self.seq, self.now_s), self.now_s
        )

    def __init__(self, sup: Supervisor, links: dict[int, VehicleLink]) -> None:
        self.supervisor, self.links = sup, links
        # what is in already was handed over before (the trials prime the supervisor)
        self.seq = {
            a: _AgentSeq(
                heartbeats_seen=lk.state.counts.get("HEARTBEAT", 0),
                messages_seen=sum(lk.state.counts.values()),
            )
            for a, lk in links.items()
        }
        self._seen = {a: s.heartbeats_seen for a, s in self.seq.items()}
        self.now_s = 0.0
        #: the bench's station time is the monotonic clock itself: each message counts at its
        #: arrival stamp, as in the station (``Shard.station_time``)
        self.station_time = lambda wall_s: wall_s
        self._stamps_said = False
        self.events: list[tuple[str, str]] = []

    def _event(self, kind: str, text: str, agent=None, forward: bool = True) -> None:
        self.events.append((kind, text))


class Loop:
    """A supervisor driven as ``run_realtime`` drives the station: a tick every control period
    (poll the links, ``Shard.observe`` and ``apply_health``, ``update``) and, in between, the
    links read as soon as a datagram arrives and observed at once, stamped with the arrival
    time (the ``time.monotonic()`` taken before the poll). ``hooks(now)`` run after every
    poll, with that stamp."""

    def __init__(self, sup: Supervisor, links: dict[int, VehicleLink]) -> None:
        self.sup, self.links = sup, links
        self.period_s = sup.mission.control_period_s
        self.station = StationView(sup, links)
        self.hooks: list[Callable[[float], None]] = []
        #: how late (after its due time) the last tick ran: the one that declared a loss,
        #: once ``run`` returns True
        self.tick_late_s = 0.0

    def _poll(self, now: float) -> None:
        self.station.now_s = now
        for lk in self.links.values():
            lk.poll()
        self.station.observe()  # stamped on arrival, as run_realtime does
        for h in self.hooks:
            h(now)

    def tick(self, now: float) -> None:
        self._poll(now)
        self.sup.update(now)

    def run(
        self,
        done: Callable[[], bool],
        timeout_s: float,
        action: tuple[Callable[[], float | None], Callable[[], None]] | None = None,
    ) -> bool:
        """Tick until ``done()`` (True) or ``timeout_s`` (False). ``action = (due, fn)``: ``fn()``
        runs once at the time ``due()`` returns (``due()`` is None while not known yet)."""
        socks = [lk.link.sock for lk in self.links.values()]
        t0 = time.monotonic()
        k, due = 0, None
        while True:
            now = time.monotonic()
            self.tick_late_s = now - (t0 + k * self.period_s)  # scheduling delay of this tick
            self.tick(now)
            if done():
                return True
            if now - t0 > timeout_s:
                return False
            k += 1
            next_tick = t0 + k * self.period_s
            while True:
                if action is not None and due is None:
                    due = action[0]()
                now = time.monotonic()
                if action is not None and due is not None and now >= due:
                    action[1]()
                    action, due = None, None
                    continue
                left = next_tick - now
                if left <= 0:
                    break
                wait = left if due is None else min(left, max(0.0, due - now))
                if socks:
                    ready, _, _ = select.select(socks, [], [], wait)
                    if ready:
                        self._poll(time.monotonic())
                else:
                    time.sleep(wait)


# ---------------------------------------------------------------------------- processes
class Vehicle:
    """A ``tiltswarm sitl`` process (realtime, no log) and a ground-station link to it."""

    def __init__(self, sysid: int, tmp: Path) -> None:
        self.sysid = sysid
        self.port = free_udp_port()
        self._err = open(tmp / f"sitl-{self.port}.stderr", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            sitl_argv(sysid, self.port, "realtime", None),
            env=CHILD_ENV,
            stdout=subprocess.DEVNULL,
            stderr=self._err,
            start_new_session=True,
        )
        self.link = VehicleLink(f"udpout:127.0.0.1:{self.port}", sysid)

    def configure(self, rate_hz: float) -> None:
        lk = self.link
        try:
            lk.wait_message("HEARTBEAT", timeout_s=30.0)
        except TimeoutError:
            raise RuntimeError(f"sitl on {self.port} silent: {self.stderr()[-400:]}") from None
        period_s = lone_mission(self.sysid, rate_hz, MISSED).control_period_s
        for mid, iv in (  # the stream rates Shard._configure sets
            (mav.MAVLINK_MSG_ID_HEARTBEAT, 1e6 / rate_hz),
            (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 * period_s),
            (mav.MAVLINK_MSG_ID_ATTITUDE, 1e6 * period_s),
        ):
            if not lk.set_message_interval(mid, iv).accepted:
                raise RuntimeError(f"interval {iv} us of message {mid} refused")
        lk.wait_message("HEARTBEAT", timeout_s=2.0 / rate_hz + 5.0)  # on the new schedule

    def kill(self) -> float:
        t = time.monotonic()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        return t

    def stderr(self) -> str:
        self._err.flush()
        return Path(self._err.name).read_text(errors="replace")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.kill()
        self.proc.wait(10)
        self.link.close()
        self._err.close()


class Pool:
    """Processes started ``ahead`` of use, so that one boots while another is measured."""

    def __init__(self, make: Callable[[], object], ahead: int = 2) -> None:
        self.make, self.ahead = make, ahead
        self.waiting: deque = deque()

    def take(self):
        if not self.waiting:
            self.waiting.append(self.make())
        item = self.waiting.popleft()
        while len(self.waiting) < self.ahead:
            self.waiting.append(self.make())
        return item

    def close(self) -> None:
        while self.waiting:
            self.waiting.popleft().close()


# ---------------------------------------------------------------------------- heartbeat runs
def _trial(v: Vehicle, rate_hz: float, rng: random.Random):
    """A fresh supervisor told of the heartbeat that has just arrived (configure /
    wait_message return on one), its loop, and when the failure is due: a random phase of
    one heartbeat period after that heartbeat."""
    lk = v.link
    sup = new_supervisor(lone_mission(v.sysid, rate_hz, MISSED))
    hb = lk.state.latest["HEARTBEAT"]
    sup.heartbeat(v.sysid, lk.state.heartbeat_wall_s, hb.system_status, MODE_OFFBOARD)
    loop = Loop(sup, {v.sysid: lk})
    return lk, sup, loop, lk.state.heartbeat_wall_s, rng.uniform(0.0, 1.0 / rate_hz), {}


def kill_trial(v: Vehicle, rate_hz: float, rng: random.Random) -> dict:
    v.configure(rate_hz)
    lk, sup, loop, t_ref, phase, rec = _trial(v, rate_hz, rng)

    def due() -> float:
        return t_ref + phase

    def kill() -> None:
        rec["t_kill"] = v.kill()
        rec["after_heartbeat_s"] = rec["t_kill"] - lk.state.heartbeat_wall_s

    window = sup.mission.heartbeat_window_s
    if not loop.run(lambda: bool(sup.losses), window + 3.0 / rate_hz + 10.0, (due, kill)):
        raise RuntimeError(f"kill at {rate_hz} Hz: no loss declared")
    loss = sup.losses[0]
    if "t_kill" not in rec or not loss.reason.startswith(LINK_REASONS):
        raise RuntimeError(f"kill at {rate_hz} Hz: lost before the kill ({loss.reason})")
    return {"latency_s": loss.t_detected_s - rec["t_kill"], **rec, "reason": loss.reason}


def silent_trial(v: Vehicle, rate_hz: float, rng: random.Random, cut_s: float) -> dict:
    v.link.wait_message("HEARTBEAT", timeout_s=cut_s + 3.0 / rate_hz + 10.0)  # link up again
    lk, sup, loop, t_ref, phase, rec = _trial(v, rate_hz, rng)

    def due() -> float:
        return t_ref + phase

    def cut() -> None:
        rec["n_acks"] = len(lk.state.acks)
        rec["t_send"] = time.monotonic()
        lk.command(
            mav.MAV_CMD_INJECT_FAILURE,
            mav.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL,
            mav.FAILURE_TYPE_OFF,
            1,
            cut_s,
        )

    n_seen = [sum(lk.state.counts.values())]

    def on_poll(now: float) -> None:
        n = sum(lk.state.counts.values())
        if n != n_seen[0]:  # something arrived: the link is not silent yet
            n_seen[0], rec["t_last_rx"] = n, now
        if "t_send" in rec and "t_ack" not in rec:
            acks = lk.state.acks[rec["n_acks"] :]
            new = [a for a in acks if a.command == mav.MAV_CMD_INJECT_FAILURE]
            if new:
                rec["t_ack"], rec["accepted"], rec["n_at_ack"] = now, new[0].accepted, n

    loop.hooks.append(on_poll)
    window = sup.mission.heartbeat_window_s
    if not loop.run(lambda: bool(sup.losses), window + cut_s + 3.0 / rate_hz + 10.0, (due, cut)):
        raise RuntimeError(f"silent link at {rate_hz} Hz: no loss declared")
    loss = sup.losses[0]
    if "t_send" not in rec or not loss.reason.startswith(LINK_REASONS):
        raise RuntimeError(f"silent link at {rate_hz} Hz: lost before the cut ({loss.reason})")
    if rec.get("accepted") is False:
        raise RuntimeError("MAV_CMD_INJECT_FAILURE (MAVLink signal) refused")
    t_det = loss.t_detected_s
    t_ack = rec.get("t_ack", rec["t_send"])
    return {
        # the silence starts after the last message in: the vehicle applies the cut at its
        # next link poll, a few ms (up to its 20 ms wake period) after it sent the COMMAND_ACK
        "latency_s": t_det - rec["t_last_rx"],
        "from_ack_s": t_det - t_ack,
        "from_command_s": t_det - rec["t_send"],
        "ack_seen": "t_ack" in rec,
        "messages_after_ack": n_seen[0] - rec["n_at_ack"] if "t_ack" in rec else None,
        "cut_after_ack_s": rec["t_last_rx"] - t_ack,
        "tick_late_s": loop.tick_late_s,
        "reason": loss.reason,
    }


def heartbeat_runs(rate_hz: float, kills: int, silent: int, tmp: Path, seed: int) -> dict:
    rng = random.Random(seed)
    pool = Pool(lambda: Vehicle(1, tmp), ahead=2)
    kill_rows, silent_rows = [], []
    window = MISSED / rate_hz
    try:
        for _ in range(kills):
            v = pool.take()
            try:
                kill_rows.append(kill_trial(v, rate_hz, rng))
            finally:
                v.close()
        pool.ahead = 0
        if silent:
            v = pool.take()
            try:
                v.configure(rate_hz)
                cut_s = window + CUT_MARGIN_S
                for _ in range(silent):
                    silent_rows.append(silent_trial(v, rate_hz, rng, cut_s))
            finally:
                v.close()
    finally:
        pool.close()
    out = {
        "rate_hz": rate_hz,
        "missed_heartbeats": MISSED,
        "window_s": window,
        "kill": stats([r["latency_s"] for r in kill_rows]),
    }
    out["kill"]["after_heartbeat_s"] = stats([r["after_heartbeat_s"] for r in kill_rows])
    out["kill"]["reasons"] = reasons(kill_rows)
    if silent_rows:
        out["silent_link"] = stats([r["latency_s"] for r in silent_rows])
        sl = out["silent_link"]
        sl["from_ack"] = stats([r["from_ack_s"] for r in silent_rows])
        sl["from_command"] = stats([r["from_command_s"] for r in silent_rows])
        sl["last_message_after_ack"] = stats([r["cut_after_ack_s"] for r in silent_rows])
        # the detecting tick ran this late: latency <= window + control period + this
        sl["detecting_tick_late"] = stats([r["tick_late_s"] for r in silent_rows])
        sl["acks_seen"] = sum(r["ack_seen"] for r in silent_rows)
        sl["messages_after_ack"] = sum(r["messages_after_ack"] or 0 for r in silent_rows)
        sl["cut_s"] = window + CUT_MARGIN_S
        sl["reasons"] = reasons(silent_rows)
    return out


# ---------------------------------------------------------------------------- liveliness
class Node:
    """A child process holding the liveliness token of agent ``agent``; its session announces
    the lease ``lease_ms`` (the frozen side's lease is the one that counts). ``on_signal(agent)``
    runs before every signal sent to it (its token may go from then on)."""

    def __init__(
        self, agent: int, endpoint: str, lease_ms: int, on_signal: Callable[[int], None]
    ) -> None:
        self.agent, self.lease_ms, self.on_signal = agent, lease_ms, on_signal
        self.key = alive_key(DEFAULT_SWARM, agent)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", NODE_CHILD, endpoint, self.key, str(lease_ms)],
            env=CHILD_ENV,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )

    def signal(self, sig: int) -> float:
        self.on_signal(self.agent)
        t = time.monotonic()
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.proc.pid, sig)
        return t

    def close(self) -> None:
        if self.proc.poll() is None:
            self.signal(signal.SIGKILL)
            self.signal(signal.SIGCONT)  # a stopped process dies only once continued
        self.proc.wait(10)


class Watcher:
    """This process's session (listening, the tiltswarm lease) and its liveliness subscriber on
    ``S/agent/*/alive``, fed to the supervisor of the agent under trial as
    ``Coordinator._on_alive`` feeds it, every sample stamped with its arrival time. A DELETE
    of an agent that was not signalled is a live token lost by mistake (``spurious``)."""

    def __init__(self) -> None:
        import zenoh

        from tiltswarm.zenoh_util import open_session

        self.endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.session = open_session(listen=[self.endpoint])
        self.lock = threading.Lock()
        self.seen: dict[int, list[tuple[bool, float]]] = {}
        self.current: dict[int, Supervisor] = {}
        self.signalled: set[int] = set()
        self.spurious: list[int] = []
        put = zenoh.SampleKind.PUT

        def on_alive(sample) -> None:
            t = time.monotonic()
            agent = agent_of_key(str(sample.key_expr))
            alive = sample.kind == put
            with self.lock:
                self.seen.setdefault(agent, []).append((alive, t))
                if not alive and agent not in self.signalled:
                    self.spurious.append(agent)
                sup = self.current.get(agent)
            if sup is not None:
                sup.liveliness(agent, alive)

        self.sub = self.session.liveliness().declare_subscriber(
            f"{DEFAULT_SWARM}/agent/*/alive", on_alive, history=True
        )

    def wait_alive(self, node: Node, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not any(alive for alive, _ in self.seen.get(node.agent, [])):
            if time.monotonic() > deadline or node.proc.poll() is not None:
                raise RuntimeError(f"liveliness token of agent {node.agent} never seen")
            time.sleep(0.005)

    def trial(self, pool: Pool, sig: int, timeout_s: float, rng: random.Random) -> dict:
        """Signal the next node of ``pool`` at a random phase of a control period and measure
        to its DELETE and to the supervisor declaring it lost."""
        node = pool.take()
        a = node.agent
        try:
            self.wait_alive(node)
            sup = new_supervisor(lone_mission(a, 0.2, 100))  # window 500 s: the token decides
            sup.heartbeat(a, time.monotonic(), MAV_STATE_ACTIVE, MODE_OFFBOARD)
            with self.lock:
                self.current[a] = sup
            loop = Loop(sup, {})
            rec = {}
            t_hit_at = time.monotonic() + rng.uniform(0.05, 0.05 + loop.period_s)

            def hit() -> None:
                rec["t"] = node.signal(sig)

            if not loop.run(lambda: bool(sup.losses), timeout_s, (lambda: t_hit_at, hit)):
                raise RuntimeError(f"liveliness of agent {a}: no loss within {timeout_s} s")
            loss = sup.losses[0]
            if "t" not in rec or not loss.reason.startswith("liveliness"):
                raise RuntimeError(f"agent {a} lost before the signal ({loss.reason})")
            with self.lock:
                t_del = next(t for alive, t in self.seen[a] if not alive)
            return {"latency_s": loss.t_detected_s - rec["t"], "delete_s": t_del - rec["t"]}
        finally:
            node.close()
            with self.lock:
                self.current.pop(a, None)

    def node(self, agent: int, lease_ms: int) -> Node:
        """A node process connecting to this session; its token may go once it is signalled."""
        return Node(agent, self.endpoint, lease_ms, self._signalled)

    def _signalled(self, agent: int) -> None:
        with self.lock:
            self.signalled.add(agent)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def liveliness_runs(
    kills: int, frozen: int = 0, seed: int = 0, w: Watcher | None = None, agents=None
) -> dict:
    """Node processes killed (SIGKILL): their kernel closes the TCP link. ``frozen`` > 0 adds
    :func:`frozen_runs` of that many nodes (no reference, no soak, no load) as ``"frozen"``.
    Without ``w``, a watcher session of its own."""
    from tiltswarm.zenoh_util import LEASE_MS

    own = w is None
    w = Watcher() if w is None else w
    agents = iter(range(1, 255)) if agents is None else agents
    rng = random.Random(seed)
    pool = Pool(lambda: w.node(next(agents), LEASE_MS), ahead=2)
    try:
        rows = [w.trial(pool, signal.SIGKILL, 10.0, rng) for _ in range(kills)]
        pool.close()
        out = {
            "kill": stats([r["latency_s"] for r in rows]),
            "delete_arrival": stats([r["delete_s"] for r in rows]),
        }
        if frozen:
            out["frozen"] = frozen_runs(w, agents, frozen, 0, 0.0, 0, seed + 1)
    finally:
        pool.close()
        if own:
            w.close()
    return out


def frozen_runs(
    w: Watcher, agents, frozen: int, reference: int, soak_s: float, burners: int, seed: int
) -> dict:
    """Node processes frozen (SIGSTOP: socket open, nothing sent) with the tiltswarm lease and,
    for reference, with zenoh's default lease; then ``soak_s`` of live nodes holding their
    tokens. All of it beside ``burners`` busy loops per core: a live token that vanishes is
    counted (``spurious_losses``)."""
    import zenoh

    from bench.lockstep_stress import Burners
    from tiltswarm.zenoh_util import KEEP_ALIVES_PER_LEASE, LEASE_MS

    default_ms = int(zenoh.Config().get_json("transport/link/tx/lease"))
    rng = random.Random(seed)
    out: dict = {"lease_s": LEASE_MS / 1e3, "keep_alive": KEEP_ALIVES_PER_LEASE}
    with Burners(burners, False, seed) as load:
        out["load"] = load.describe if burners else "none"
        n_spurious = len(w.spurious)
        pool = Pool(lambda: w.node(next(agents), LEASE_MS), ahead=min(2, frozen))
        try:
            rows = [
                w.trial(pool, signal.SIGSTOP, 3 * LEASE_MS / 1e3 + 10.0, rng) for _ in range(frozen)
            ]
        finally:
            pool.close()
        out["tiltswarm_lease"] = stats([r["latency_s"] for r in rows])
        out["tiltswarm_lease"]["delete_arrival"] = stats([r["delete_s"] for r in rows])
        pool = Pool(lambda: w.node(next(agents), default_ms), ahead=min(1, reference))
        try:
            ref = [
                w.trial(pool, signal.SIGSTOP, 3 * default_ms / 1e3 + 10.0, rng)
                for _ in range(reference)
            ]
        finally:
            pool.close()
        out["zenoh_default_lease"] = {
            "lease_s": default_ms / 1e3,
            **stats([r["latency_s"] for r in ref]),
        }
        soak = [w.node(next(agents), LEASE_MS) for _ in range(4 if soak_s > 0 else 0)]
        try:
            for node in soak:
                w.wait_alive(node)
            t_end = time.monotonic() + soak_s
            while time.monotonic() < t_end:
                time.sleep(0.1)
        finally:
            for node in soak:
                node.close()
        out["soak"] = {"nodes": len(soak), "duration_s": soak_s}
        with w.lock:
            out["spurious_losses"] = len(w.spurious) - n_spurious
    return out


# ---------------------------------------------------------------------------- report
def stats(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0}
    return {
        "median_s": statistics.median(xs),
        "max_s": max(xs),
        "min_s": min(xs),
        "n": len(xs),
        "samples_s": [round(x, 5) for x in xs],
    }


def reasons(rows: list[dict]) -> dict[str, int]:
    """How many losses the supervisor gave each reason (its words up to the colon)."""
    out: dict[str, int] = {}
    for r in rows:
        k = r["reason"].split(":")[0]
        out[k] = out.get(k, 0) + 1
    return out


def fmt(s: dict | None, digits: int = 3) -> str:
    if not s or not s.get("n"):
        return "-"
    return f"{s['median_s']:.{digits}f} / {s['max_s']:.{digits}f}"


def table(metrics: dict, control_s: float) -> str:
    rows = [("method", "window", "kill -9: median / max", "silent link: median / max", "n")]
    rates = sorted(m["rate_hz"] for k, m in metrics.items() if k.startswith("heartbeat_"))
    for r in rates:
        m = metrics[key_of(r)]
        rows.append(
            (
                f"MAVLink HEARTBEAT {r:g} Hz, {MISSED} missed (Supervisor)",
                f"{m['window_s']:.2f} s",
                fmt(m["kill"]) + " s",
                (fmt(m.get("silent_link")) + " s") if m.get("silent_link") else "-",
                f"{m['kill']['n']} / {m.get('silent_link', {}).get('n', 0)}",
            )
        )
    lv = metrics.get("liveliness")
    if lv:
        rows.append(
            (
                "zenoh liveliness, node process killed (TCP closed) -> Supervisor",
                "-",
                fmt(lv["kill"]) + " s",
                "-",
                f"{lv['kill']['n']}",
            )
        )
        rows.append(
            ("  the same, DELETE arrival alone", "-", fmt(lv["delete_arrival"], 4) + " s", "-", "")
        )
    fr = metrics.get("frozen")
    if fr:
        ts, ref = fr["tiltswarm_lease"], fr["zenoh_default_lease"]
        rows.append(
            (
                f"zenoh liveliness, node frozen (SIGSTOP, socket open) -> Supervisor, {fr['load']}",
                f"lease {fr['lease_s']:g} s",
                "-",
                fmt(ts, 3) + " s",
                f"{ts['n']}",
            )
        )
        rows.append(
            ("  the same, DELETE arrival alone", "", "-", fmt(ts["delete_arrival"], 3) + " s", "")
        )
        if ref.get("n"):
            rows.append(
                (
                    "  reference: zenoh's default lease",
                    f"lease {ref['lease_s']:g} s",
                    "-",
                    fmt(ref, 2) + " s",
                    f"{ref['n']}",
                )
            )
    for a in ANCHORS.values():
        w = f"{a['window_s']:g} s"
        rows.append((a["what"] + " (fixed, cited)", w, f"<= {w}", f"<= {w}", ""))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    t = metrics["targets_met"]
    lines.append("")
    if t["kill_le_0_5_s"]:
        lines.append(
            f"target kill -9 detected <= {TARGET_KILL_S} s (max): "
            + ", ".join(f"{k} {'met' if v else 'NOT met'}" for k, v in t["kill_le_0_5_s"].items())
        )
    if t["silent_le_3_missed"]:
        lines.append(
            f"target silent link <= {MISSED} missed heartbeats + one control period "
            f"({control_s * 1e3:.0f} ms) (max): "
            + ", ".join(
                f"{k} {'met' if v else 'NOT met'}" for k, v in t["silent_le_3_missed"].items()
            )
        )
    if "frozen_le_1_s" in t:
        lines.append(
            f"target frozen node detected <= {TARGET_FROZEN_S:g} s (max), no live token lost: "
            + ("met" if t["frozen_le_1_s"] else "NOT met")
            + f" ({fr['spurious_losses']} live tokens lost during the part, "
            f"{fr['soak']['nodes']} nodes held {fr['soak']['duration_s']:g} s beside the load)"
        )
    return "\n".join(lines)


def key_of(rate_hz: float) -> str:
    return f"heartbeat_{rate_hz:g}hz"


PARTS = ("heartbeat", "liveliness", "frozen")


def targets(metrics: dict, control_s: float) -> dict:
    hb = {k: m for k, m in metrics.items() if k.startswith("heartbeat_")}
    out: dict = {
        "kill_le_0_5_s": {k: m["kill"]["max_s"] <= TARGET_KILL_S for k, m in hb.items()},
        "silent_le_3_missed": {
            k: m["silent_link"]["max_s"] <= MISSED / m["rate_hz"] + control_s
            for k, m in hb.items()
            if "silent_link" in m
        },
    }
    if "liveliness" in metrics:
        out["kill_le_0_5_s"]["liveliness"] = metrics["liveliness"]["kill"]["max_s"] <= TARGET_KILL_S
    if "frozen" in metrics:
        fr = metrics["frozen"]
        out["frozen_le_1_s"] = (
            fr["tiltswarm_lease"]["max_s"] <= TARGET_FROZEN_S and fr["spurious_losses"] == 0
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--parts",
        default=",".join(PARTS),
        help=f"which parts to run, comma-separated ({', '.join(PARTS)}); the stored figures of "
        "the others are kept in the JSON",
    )
    ap.add_argument("--kills", type=int, default=20, help="kills (and link cuts) per method")
    ap.add_argument("--rates", default="1,5,10", help="HEARTBEAT rates [Hz]")
    ap.add_argument("--silent", type=int, default=None, help="link cuts per rate (default --kills)")
    ap.add_argument("--frozen", type=int, default=10, help="SIGSTOPped nodes, tiltswarm lease")
    ap.add_argument(
        "--frozen-reference", type=int, default=1, help="SIGSTOPped nodes, zenoh's default lease"
    )
    ap.add_argument(
        "--soak", type=float, default=20.0, help="live nodes held this long beside the load [s]"
    )
    ap.add_argument(
        "--burners", type=int, default=1, help="busy loops per core during the frozen part"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-write", action="store_true", help="print only, no results JSON")
    args = ap.parse_args()
    parts = [p for p in args.parts.split(",") if p]
    if not parts or set(parts) - set(PARTS):
        ap.error(f"--parts: a comma-separated choice of {', '.join(PARTS)}")
    if not 1 <= args.kills <= 200:
        ap.error("--kills: 1..200")
    if args.frozen < 1 or args.frozen_reference < 0 or args.soak < 0 or args.burners < 0:
        ap.error("--frozen >= 1, --frozen-reference, --soak and --burners >= 0")
    silent = args.kills if args.silent is None else args.silent
    rates = [float(x) for x in args.rates.split(",")]
    t_wall = time.monotonic()
    Gate.load()
    control_s = lone_mission(1, 10.0, MISSED).control_period_s
    stored = read_result("reliability") if parts != list(PARTS) and not args.no_write else None
    metrics: dict = dict(stored["metrics"]) if stored else {}
    if "heartbeat" in parts:
        for k in [k for k in metrics if k.startswith("heartbeat_")]:
            del metrics[k]
        with tempfile.TemporaryDirectory() as tmp:
            for k, r in enumerate(rates):
                t = time.monotonic()
                m = heartbeat_runs(r, args.kills, silent, Path(tmp), args.seed + k)
                metrics[key_of(r)] = m
                print(
                    f"HEARTBEAT {r:g} Hz: kill {fmt(m['kill'])} s, silent link "
                    f"{fmt(m.get('silent_link'))} s ({time.monotonic() - t:.0f} s)",
                    flush=True,
                )
    if "liveliness" in parts or "frozen" in parts:
        w = Watcher()
        agents = iter(range(1, 255))
        try:
            if "liveliness" in parts:
                t = time.monotonic()
                metrics["liveliness"] = lv = liveliness_runs(
                    args.kills, 0, args.seed + 100, w, agents
                )
                print(f"liveliness: kill {fmt(lv['kill'])} s ({time.monotonic() - t:.0f} s)")
            if "frozen" in parts:
                t = time.monotonic()
                metrics["frozen"] = fr = frozen_runs(
                    w,
                    agents,
                    args.frozen,
                    args.frozen_reference,
                    args.soak,
                    args.burners,
                    args.seed + 200,
                )
                print(
                    f"frozen: lease {fr['lease_s']:g} s {fmt(fr['tiltswarm_lease'])} s, "
                    f"reference lease {fr['zenoh_default_lease']['lease_s']:g} s "
                    f"{fmt(fr['zenoh_default_lease'], 2)} s, {fr['spurious_losses']} live tokens "
                    f"lost ({fr['load']}; {time.monotonic() - t:.0f} s)",
                    flush=True,
                )
        finally:
            w.close()
    metrics["anchors"] = ANCHORS
    metrics["targets_met"] = targets(metrics, control_s)
    metrics["control_period_s"] = control_s
    metrics["wall_s"] = time.monotonic() - t_wall
    metrics["parts_run"] = parts
    print()
    print(table(metrics, control_s))
    print(f"\nwall time {metrics['wall_s']:.0f} s")
    if not args.no_write:
        print(f"wrote {write_result('reliability', metrics, vars(args))}")


if __name__ == "__main__":
    main()
