"""``tiltswarm up``: the SITL swarm and the ground station from one command.

Starts one ``tiltswarm sitl`` per mission agent (each on a free loopback UDP port, at its
start position, logging to ``LOG/vehicle<N>.mcap``), a zenoh peer session on a free loopback
TCP port, the mission's coordinator (``LOG/gs.mcap``) and its ground-station shards: in this
process (``gs_processes = 1``) or as ``tiltswarm gs --agents ...`` processes attached to this
one's zenoh session (``LOG/mission.toml``, output in ``LOG/gs-<k>.out``); flies the mission;
lands; stops every process (also on Ctrl-C, after landing); writes the summary and the figures.
``zenoh_auth`` (``--zenoh-auth``) protects the session and goes to the shard processes.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

from ground_station.design.gate import Design
from ground_station.mission import Mission, write_mission
from ground_station.runtime.coordinator import serve_kills
from ground_station.runtime.fly import Flight, conclude, fly, prepare, start_live, stop_requests
from ground_station.runtime.station import Stage
from ground_station.view.progress import Progress
from sitl.launch import SIGNING_KEY_ENV, free_tcp_port, free_udp_port, sitl_argv, tiltswarm_argv
from tiltswarm.zenoh_util import ZenohAuth, open_session

STOP_TIMEOUT_S = 10.0
#: One ground-station process carries this many agents before ``up`` splits the station
#: (issue 13: 0.7-1.2 % of a core an agent at 50 Hz), and a split needs two cores a shard: on
#: this 2-core machine every split measured slower than one process (``bench/distributed.py``:
#: lockstep 4.4x -> 3.0x -> 2.5x for K = 1, 2, 3; realtime 24 agents setpoint age p99 up to
#: 3x), since the shards then compete with their vehicles for the same cores.
AGENTS_PER_GS_PROCESS = 48
CORES_PER_GS_PROCESS = 2
#: ``up(figures=LOG_FIGURES)``: the figures go to the run's own log folder (``LOG/figures``,
#: whatever name the run's folder gets).
LOG_FIGURES = "LOG/figures"


@dataclass
class UpResult:
    summary: dict
    log_dir: Path
    returncodes: dict[int, int | None]


def warm_kernels() -> subprocess.Popen:
    """Start ``python -m sitl.warm``: the flight kernels loaded from numba's on-disk cache, or
    compiled into it when it is cold (a first run), once, before the vehicle processes start
    (they then load them instead of waiting on one another to compile)."""
    return subprocess.Popen(
        [sys.executable, "-m", "sitl.warm"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def warmed(proc: subprocess.Popen, say=print) -> None:
    """Wait for :func:`warm_kernels`; what it said (compiling, and how long it took) is said
    on, and so is a failure (the vehicles then compile or fall back on their own)."""
    _, err = proc.communicate()
    for line in err.splitlines():
        if line.strip():
            say(line.strip())
    if proc.returncode:
        say(f"warning: warming the flight kernels failed (exit {proc.returncode})")


def vehicle_args(mission: Mission, sysid: int) -> list[str]:
    """The mission's part of agent ``sysid``'s ``tiltswarm sitl`` command line: ``--param
    NAME=VALUE`` for its airframe / sensor parameters and the wind, ``--uncertainty
    CHANNEL:KIND:NUM:DEN`` for its deltas (``ground_station/analysis/uncertainty.py``)."""
    from ground_station.analysis.uncertainty import sitl_args

    agent = next(a for a in mission.agents if a.sysid == sysid)
    params = list(agent.params)
    if mission.wind is not None:
        params += mission.wind.vehicle_params(sysid)
    out = []
    for name, v in params:
        out += ["--param", f"{name}={v!r}"]
    return out + sitl_args(mission.uncertainty, sysid, mission.sysids)


#: ``up`` runs its vehicle processes this much nicer than itself (``os.setpriority``): the
#: ground station, which every vehicle depends on, gets the CPU first when both want it. On a
#: machine the swarm overloads (24 realtime vehicles wanted ~1.8 of the 2 cores here, the
#: station ~0.45 more), the vehicles at the same priority left the station a quarter of a core
#: and it did not read its sockets for 0.3-1.9 s at a time; at +10 it reads every 60 ms at
#: worst and the vehicles fall behind their clock instead, which the station follows and
#: reports (docs/performance.md). Where nothing overloads the machine it changes nothing.
#: Not under lockstep: there the station waits for its vehicles anyway, and a vehicle process
#: that flies several vehicles, niced, got a tenth of a core beside other busy processes.
VEHICLE_NICE = 10


def lower_priority(pid: int, by: int = VEHICLE_NICE) -> None:
    """Make process ``pid`` ``by`` nicer than this one (where the platform allows)."""
    with contextlib.suppress(OSError, AttributeError):
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        os.setpriority(os.PRIO_PROCESS, pid, min(19, mine + by))


def _start_vehicles(
    mission: Mission,
    clock: str,
    log_dir: Path,
    seed: int,
    signing_key: bytes | None = None,
    gcs: Iterable[str] = (),
    per_process: int = 1,
):
    """The vehicles' ``tiltswarm sitl`` processes, ``per_process`` agents each (the last may
    hold fewer), every vehicle listening on a free loopback port of its own and also sending to
    every ``gcs`` URL (``--gcs``); returns the processes (sysid -> :class:`_Vehicle`) and the
    mission with the vehicles' URLs as the ground station reaches them."""
    procs, agents = {}, []
    gcs_args = [x for url in gcs for x in ("--gcs", url)]
    env = dict(os.environ)
    env.pop(SIGNING_KEY_ENV, None)
    if signing_key is not None:  # in the environment, not on the command line (ps shows it)
        env[SIGNING_KEY_ENV] = signing_key.hex()
    ports: set[int] = set()
    group = list(mission.agents)
    for at in range(0, len(group), per_process):
        packed = group[at : at + per_process]
        ids, extra = [], []
        for a in packed:
            port = free_udp_port(exclude=ports)
            ports.add(port)
            own = [f"--start={a.start[0]},{a.start[1]}", "--seed", str(seed + a.sysid)]
            own += vehicle_args(mission, a.sysid)
            if len(packed) > 1:  # each value for this vehicle of the process: SYSID:VALUE
                own = [_for_vehicle(a.sysid, x) for x in own]
                own += [f"--mavlink={a.sysid}:udpin:127.0.0.1:{port}"]
            extra += own
            ids.append(a.sysid)
            agents.append(replace(a, mavlink=f"udpout:127.0.0.1:{port}"))
        name = f"vehicle{ids[0]}" if len(ids) == 1 else f"vehicles{ids[0]}-{ids[-1]}"
        out = open(log_dir / f"{name}.out", "wb")  # noqa: SIM115 (closed in _stop)
        if len(ids) == 1:
            argv = sitl_argv(ids[0], port, clock, log_dir, extra + gcs_args)
        else:
            argv = [
                *tiltswarm_argv(),
                "sitl",
                "--sysid",
                ",".join(map(str, ids)),
                "--clock",
                clock,
                "--log",
                str(log_dir),
                "--control-stdin",
                *extra,
                *gcs_args,
            ]
        proc = subprocess.Popen(
            argv,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.PIPE if len(ids) > 1 else subprocess.DEVNULL,
            env=env,
        )
        if not clock.startswith("lockstep"):  # under lockstep nothing is late: all go as one
            lower_priority(proc.pid)
        for sysid in ids:
            procs[sysid] = _Vehicle(proc, out, ids)
    return procs, replace(mission, agents=tuple(agents))


def _for_vehicle(sysid: int, arg: str) -> str:
    """A ``tiltswarm sitl`` argument for one vehicle of a process: ``--opt=VALUE`` becomes
    ``--opt=SYSID:VALUE``, a value after its ``--opt`` ``SYSID:VALUE``, an option alone stays."""
    if arg.startswith("--"):
        name, sep, value = arg.partition("=")
        return f"{name}={sysid}:{value}" if sep else arg
    return f"{sysid}:{arg}"


@dataclass
class _Vehicle:
    """A vehicle's process as ``up`` holds it: ``proc`` may host several (``sysids``)."""

    proc: subprocess.Popen
    out: object
    sysids: list[int]
    killed: bool = False

    def __iter__(self):  # (process, output file), as _first_exit and _stop read it
        return iter((self.proc, self.out))

    def kill(self, sysid: int) -> None:
        """A mission's ``kill`` fault: SIGKILL of the process, or - for a vehicle sharing
        its process - its host ends it as SIGKILL would (``--control-stdin``)."""
        self.killed = True
        if len(self.sysids) == 1:
            self.proc.kill()
            return
        self.proc.stdin.write(f"kill {sysid}\n".encode())
        self.proc.stdin.flush()

    def running(self) -> bool:
        return not self.killed and self.proc.poll() is None


#: Up to this many vehicles, ``up`` lists each vehicle's MAVLink URL on a line of its own;
#: beyond it, ``sysid:port`` pairs, several a line (:func:`mavlink_lines`).
URL_LINE_VEHICLES = 12
LISTING_WIDTH = 100


def mavlink_lines(flown: Mission, gcs: Iterable[str] = ()) -> list[str]:
    """Where a ground-control station reaches the vehicles of ``flown`` (the mission with the
    ports its vehicles listen on, as :func:`_start_vehicles` returns it, all on one host): how
    to attach, then each vehicle's ``udpin`` URL with its system id - a line each up to
    :data:`URL_LINE_VEHICLES` vehicles, else ``sysid:port`` pairs, several a line - and, with
    ``gcs``, the ports every vehicle also sends to."""
    import textwrap

    from tiltswarm.mavlink import parse_url

    ports = {a.sysid: parse_url(a.mavlink)[1:] for a in flown.agents}
    host = next(iter(ports.values()))[0] if ports else "127.0.0.1"
    lines = [
        "MAVLink: each vehicle listens on its udpin URL; a GCS attaches to one with "
        f"mavproxy.py --master udpout:{host}:PORT"
    ]
    lines += [
        f"MAVLink: every vehicle also sends to {url} (--gcs): a GCS listening there sees all "
        f"{len(ports)} (mavproxy.py --master {url.replace('udpout:', 'udpin:', 1)}, 'vehicle N')"
        for url in gcs
    ]
    if len(ports) <= URL_LINE_VEHICLES:
        return lines + [f"vehicle {s}: udpin:{h}:{p} (sysid {s})" for s, (h, p) in ports.items()]
    pairs = " ".join(f"{s}:{p}" for s, (_, p) in ports.items())
    text = f"vehicles (sysid:port on udpin:{host}): {pairs}"
    return lines + textwrap.wrap(
        text, LISTING_WIDTH, subsequent_indent="  ", break_on_hyphens=False
    )


def holds_run(folder: Path) -> list[str]:
    """The log files of an earlier run in ``folder`` (empty: none, or no such folder)."""
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.glob("*.mcap"))


def fresh_log_dir(log_dir: Path, echo=print) -> Path:
    """``log_dir``, or - if it holds a run already - the first free ``log_dir-N``: a run never
    overwrites a log, and its vehicle and station logs keep their names side by side."""
    target = log_dir
    n = 0
    while holds_run(target):
        n += 1
        target = log_dir.with_name(f"{log_dir.name}-{n}")
    if target != log_dir:
        echo(
            f"logs: {log_dir}/ holds an earlier run ({', '.join(holds_run(log_dir)[:3])}...): "
            f"this run logs to {target}/"
        )
    target.mkdir(parents=True, exist_ok=True)
    return target


def _first_exit(procs, what: str = "vehicle {}") -> str | None:
    """Why the mission cannot start if one of ``procs`` (key -> (process, output file
    ``LOG/<name>.out``)) has already exited: ``what`` names it, with its last output line."""
    for key, (p, out) in procs.items():
        if p.poll() is not None:
            path = Path(out.name)
            lines = path.read_text(errors="replace").strip().splitlines() if path.exists() else []
            last = lines[-1] if lines else "no output"
            return f"{what.format(key)} exited at start (exit code {p.returncode}): {last}"
    return None


def _stop(procs, ending: Iterable[int] = ()) -> dict[int, int | None]:
    """Stop every vehicle process. The ``ending`` ones end by themselves (under lockstep, at
    the station's last step: a SIGTERM during their exit would kill them half-way): they get
    :data:`STOP_TIMEOUT_S` to do so first. Then SIGTERM, and after :data:`STOP_TIMEOUT_S`
    SIGKILL. The exit codes by key; a vehicle a ``kill`` fault ended in a process it shared,
    -9 (what its own process would have given)."""
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for a in ending:
        p, _ = procs[a]
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(max(0.0, deadline - time.monotonic()))
    for p, _ in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes = {}
    for key, entry in procs.items():
        p, out = entry
        try:
            codes[key] = p.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[key] = p.wait()
        if getattr(entry, "killed", False) and len(entry.sysids) > 1:
            codes[key] = -signal.SIGKILL
        out.close()
        if p.stdin is not None:
            with contextlib.suppress(OSError):
                p.stdin.close()
    return codes


@dataclass
class _Processes:
    """The processes ``up`` starts beside its own: the vehicles (``procs``: sysid ->
    :class:`_Vehicle`) and, with more than one ground-station process, the shards and the kill
    service they ask."""

    procs: dict
    shards: dict = field(default_factory=dict)
    kills: object = None
    codes: dict = field(default_factory=dict)
    shard_codes: dict = field(default_factory=dict)

    def kill(self, a: int) -> None:
        self.procs[a].kill(a)

    def running(self, a: int) -> bool:
        return self.procs[a].running()

    def local_shard(self, signing_key: bytes | None) -> dict:
        """The arguments of the shard ``up`` runs in its own process (one ground-station
        process): it kills and watches these vehicles."""
        return dict(
            name="gs-1", kill_hook=self.kill, start_check=self.start_check, signing_key=signing_key
        )

    def start_check(self) -> str | None:
        return _first_exit(self.procs) or _first_exit(self.shards, "ground-station shard {}")

    def stop(self, flight, lockstep: bool) -> None:
        """Every process stopped once the flight is over (:func:`_stop`): under lockstep a
        vehicle (and a shard process) the clock still paced ends by itself after the last
        step."""
        c = flight.coordinator
        done = lockstep and c is not None and c.stage is Stage.DONE
        dead = flight.vclock.dead if flight.vclock is not None else set()
        self.shard_codes = _stop(self.shards, list(self.shards) if c is not None else ())
        self.codes = _stop(self.procs, [a for a in self.procs if a not in dead] if done else ())
        if self.kills is not None:
            self.kills.undeclare()

    def extra(self, flight, log_dir: Path, k: int) -> dict:
        """The summary's fields of ``up``'s own: the log folder, the exit codes."""
        out = {
            "log_dir": str(log_dir),
            "vehicle_exit_codes": {str(a): v for a, v in self.codes.items()},
            "gs_processes": k,
        }
        if self.shard_codes:
            out["gs_exit_codes"] = self.shard_codes
        if flight.vclock is not None:
            out["clock_dead"] = [f"vehicle/{a}" for a in sorted(flight.vclock.dead)]
        return out


#: In real time ``up`` starts at most this many vehicle processes a core and packs the swarm
#: into them: a vehicle process pays about 1.5 s of CPU to start (numba and the compiled
#: kernels), so 30 processes of one vehicle took 23 s from launch to the last first HEARTBEAT
#: and 4 processes of 8 took 3.1 s (100 vehicles in 4: 3.3 s); packed vehicles also share
#: their process's wake-ups (docs/performance.md).
REALTIME_PROCESSES_PER_CORE = 2
#: Under lockstep, vehicle processes a core: the vehicles of a step fly in parallel, one
#: process a core keeps every core busy, more only adds start-up and wake-ups.
LOCKSTEP_PROCESSES_PER_CORE = 1


def default_vehicles_per_process(
    n_agents: int, clock_kind: str, cores: int | None = None
) -> tuple[int, str]:
    """How many vehicles a ``tiltswarm sitl`` process flies, and why (``up`` says it)."""
    from ground_station.runtime.capacity import available_cores

    cores = available_cores() if cores is None else cores
    lockstep = clock_kind == "lockstep"
    procs = max(
        1, cores * (LOCKSTEP_PROCESSES_PER_CORE if lockstep else REALTIME_PROCESSES_PER_CORE)
    )
    per = math.ceil(n_agents / procs)
    what = "lockstep" if lockstep else "real time"
    return per, f"{what}: at most {procs} vehicle processes for {cores} cores"


def packing(n_agents: int, clock_kind: str, asked: int | None, say=print, warming=None) -> int:
    """Vehicles a process: ``asked`` (``--vehicles-per-process``) or the default, said with
    its reason; once the flight kernels are ready (``warming``: :func:`warm_kernels`)."""
    if warming is not None:
        warmed(warming, say)
    if asked is None:
        per, why = default_vehicles_per_process(n_agents, clock_kind)
    else:
        per, why = asked, "--vehicles-per-process"
    per = max(1, min(per, n_agents))
    say(f"vehicles: {n_agents} in {math.ceil(n_agents / per)} processes, {per} a process ({why})")
    return per


def default_gs_processes(n_agents: int, cores: int | None = None) -> int:
    """Ground-station processes for ``n_agents``: one up to :data:`AGENTS_PER_GS_PROCESS`,
    then one more a block of that many, at most one a :data:`CORES_PER_GS_PROCESS` cores (one
    on a 2-core machine)."""
    from ground_station.runtime.capacity import available_cores

    cores = available_cores() if cores is None else cores
    by_agents = math.ceil(n_agents / AGENTS_PER_GS_PROCESS)
    return max(1, min(cores // CORES_PER_GS_PROCESS, by_agents))


def split_agents(sysids: list[int], k: int) -> list[list[int]]:
    """``sysids`` in ``k`` contiguous groups as even as they come (shard ``i`` gets group i)."""
    if not 1 <= k <= len(sysids):
        raise ValueError(f"--gs-processes: 1..{len(sysids)} (one agent a process at most), got {k}")
    base, extra = divmod(len(sysids), k)
    out, at = [], 0
    for i in range(k):
        n = base + (1 if i < extra else 0)
        out.append(list(sysids[at : at + n]))
        at += n
    return out


def _start_shards(
    flown: Mission,
    groups: list[list[int]],
    clock: str,
    log_dir: Path,
    endpoint: str,
    signing_key: bytes | None,
    zenoh_auth: ZenohAuth | None,
) -> dict[str, tuple[subprocess.Popen, object]]:
    """One ``tiltswarm gs --agents ...`` process a group, attached to ``endpoint``."""
    path = write_mission(flown, log_dir / "mission.toml")
    env = dict(os.environ)
    env.pop(SIGNING_KEY_ENV, None)
    if signing_key is not None:
        env[SIGNING_KEY_ENV] = signing_key.hex()
    procs = {}
    for k, agents in enumerate(groups, 1):
        name = f"gs-{k}"
        argv = [
            *tiltswarm_argv(),
            "gs",
            str(path),
            "--agents",
            ",".join(map(str, agents)),
            "--shard-name",
            name,
            "--clock",
            clock,
            "--zenoh-connect",
            endpoint,
            # each listens too: zenoh peers route nothing for each other, and gossip links
            # every shard to every other through the endpoints they offer
            "--zenoh-listen",
            f"tcp/127.0.0.1:{free_tcp_port()}",
            "--quiet",
        ]
        if zenoh_auth is not None:
            if zenoh_auth.source is None:
                raise ValueError("--gs-processes with zenoh authentication needs its file")
            argv += ["--zenoh-auth", str(zenoh_auth.source)]
        out = open(log_dir / f"{name}.out", "wb")  # noqa: SIM115 (closed in _stop)
        procs[name] = (
            subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=env),
            out,
        )
    return procs


def up(
    mission: Mission,
    clock: str = "realtime",
    log_dir: Path | str = Path("logs"),
    summary_json: Path | str | None = None,
    figures: Path | str | None = None,
    seed: int = 0,
    the_design: Design | None = None,
    echo=print,
    zenoh_auth: ZenohAuth | None = None,
    signing_key: bytes | None = None,
    gcs: Iterable[str] = (),
    progress: Progress | None = None,
    gs_processes: int | None = None,
    foxglove: int | None = None,
    vehicles_per_process: int | None = None,
) -> UpResult:
    """Fly ``mission`` (module doc; :mod:`ground_station.runtime.fly` flies it). ``progress``:
    the pilot's display (None: its lines go to ``echo``). ``gcs``: ``udpout:`` URLs every
    vehicle also streams to and obeys (``--gcs``; said first, :func:`mavlink_lines`).
    ``figures``: a folder, :data:`LOG_FIGURES` (the log folder's ``figures/``) or None.
    ``gs_processes``: shard processes (None: :func:`default_gs_processes`).
    ``vehicles_per_process``: :func:`packing`. ``foxglove``: a port of 127.0.0.1 to serve the
    station's topics on live (0: any; None: none)."""
    k = default_gs_processes(len(mission.agents)) if gs_processes is None else gs_processes
    groups = split_agents(list(mission.sysids), k)
    say = progress.say if progress is not None else echo
    warming = warm_kernels()  # meanwhile: the vehicles' compiled step, loaded or compiled once
    kind, speed, d = prepare(mission, clock, say, the_design, vehicles_here=True)
    log_dir = fresh_log_dir(Path(log_dir), say)
    figures = log_dir / "figures" if figures == LOG_FIGURES else figures
    live = start_live(foxglove, mission, progress.announce if progress is not None else echo)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(listen=[endpoint], auth=zenoh_auth)
    per = packing(len(mission.agents), kind, vehicles_per_process, say, warming)
    procs, flown = _start_vehicles(mission, clock, log_dir, seed, signing_key, gcs, per)
    for line in mavlink_lines(flown, gcs):
        say(line)
    fleet = _Processes(procs)

    def started(flight: Flight) -> None:
        if k > 1:
            fleet.kills = serve_kills(session, flown.swarm, fleet.kill)
            fleet.shards = _start_shards(
                flown, groups, clock, log_dir, endpoint, signing_key, zenoh_auth
            )
            flight.coordinator.start_check = fleet.start_check

    def ending(flight: Flight) -> None:
        if progress is not None:
            progress.close()
        fleet.stop(flight, kind == "lockstep")

    try:
        with stop_requests(threading.Event(), say) as stop:
            flight = fly(
                flown,
                d,
                session,
                kind,
                speed,
                coordinator={"log_path": log_dir / "gs.mcap"},
                shard=fleet.local_shard(signing_key) if k == 1 else None,
                live=live,
                on_tick=progress.update if progress is not None else None,
                should_stop=stop.is_set,
                started=started,
                ending=ending,
                lockstep_options={"running": fleet.running, "shards": None if k == 1 else k},
            )
    finally:
        if live is not None:
            live.close()
        session.close()
    extra = fleet.extra(flight, log_dir, k)
    summary = conclude(flight.coordinator, clock, extra, echo, summary_json)
    if figures is not None:
        _figures(log_dir, Path(figures), summary, echo)
    echo(f"logs: {log_dir}/")
    return UpResult(summary, log_dir, fleet.codes)


def _figures(log_dir: Path, folder: Path, summary: dict, echo) -> None:
    from ground_station.view.figures import mission_figures

    written = mission_figures(log_dir / "gs.mcap", folder, summary)
    echo(f"figures: {', '.join(str(p) for p in written)}")
