"""``tiltswarm up``: the SITL swarm and the ground station from one command.

Starts one ``tiltswarm sitl`` per mission agent (each on a free loopback UDP port, at its
start position, logging to ``LOG/vehicle<N>.mcap``), a zenoh peer session on a free loopback
TCP port, the ground station (nodes + supervisor, ``LOG/gs.mcap``) and, with
``--clock lockstep``, the clock master; flies the mission; lands; stops every process (also on
Ctrl-C, after landing); writes the summary and the figures. ``zenoh_auth`` (``--zenoh-auth``)
protects the session and goes to the vehicles with ``--zenoh-connect``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path

from ground_station.design import Design, design
from ground_station.mission import Mission
from ground_station.progress import Progress
from ground_station.run import run_lockstep, run_realtime
from ground_station.station import GroundStation, Stage
from ground_station.summary import station_clock, summarize, table, write_json
from sitl.launch import SIGNING_KEY_ENV, free_tcp_port, free_udp_port, sitl_argv
from sitl.process import parse_clock
from tiltswarm.clock_rate import clock_warning
from tiltswarm.zenoh_util import ZenohAuth, open_session

STOP_TIMEOUT_S = 10.0
#: ``up(figures=LOG_FIGURES)``: the figures go to the run's own log folder (``LOG/figures``,
#: whatever name the run's folder gets).
LOG_FIGURES = "LOG/figures"


@dataclass
class UpResult:
    summary: dict
    log_dir: Path
    returncodes: dict[int, int | None]


def preflight(mission: Mission, d: Design, echo=print, clock: str | None = None) -> None:
    """What the pilot hears before take-off: the design, its warnings, the link impairment.
    With ``clock`` (``up``: the vehicles start here), whether the machine carries the swarm
    (``ground_station.capacity``: may raise the open-file limit, warn, or refuse with a
    :class:`~ground_station.capacity.CapacityError` before anything starts)."""
    echo(
        f"design: sigma {d.sigma:.3f} = sigma* {d.sigma_star:.3f} / {d.gain_margin:g} "
        f"(limiting channel {d.limiting_channel}), slowest linear mode 2 % in "
        f"{d.settle_estimate_s:.2f} s"
    )
    for w in d.warnings:
        echo(f"design warning: {w}")
    if mission.links.active:
        echo(f"simulated link impairment: {mission.links.describe()}")
    if clock is not None:
        from ground_station.capacity import check

        check(len(mission.agents), clock, echo)


def _start_vehicles(
    mission: Mission, clock: str, log_dir: Path, seed: int, signing_key: bytes | None = None
):
    procs, agents = {}, []
    env = dict(os.environ)
    env.pop(SIGNING_KEY_ENV, None)
    if signing_key is not None:  # in the environment, not on the command line (ps shows it)
        env[SIGNING_KEY_ENV] = signing_key.hex()
    ports: set[int] = set()
    for a in mission.agents:
        port = free_udp_port(exclude=ports)
        ports.add(port)
        extra = [f"--start={a.start[0]},{a.start[1]}", "--seed", str(seed + a.sysid)]
        out = open(log_dir / f"vehicle{a.sysid}.out", "wb")  # noqa: SIM115 (closed in _stop)
        procs[a.sysid] = (
            subprocess.Popen(
                sitl_argv(a.sysid, port, clock, log_dir, extra),
                stdout=out,
                stderr=subprocess.STDOUT,
                env=env,
            ),
            out,
        )
        agents.append(replace(a, mavlink=f"udpout:127.0.0.1:{port}"))
    return procs, replace(mission, agents=tuple(agents))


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


def _exited(procs, log_dir: Path) -> str | None:
    """Why the mission cannot start if a vehicle process has already exited (its last line)."""
    for sysid, (p, _) in procs.items():
        if p.poll() is not None:
            out = log_dir / f"vehicle{sysid}.out"
            lines = out.read_text(errors="replace").strip().splitlines() if out.exists() else []
            last = lines[-1] if lines else "no output"
            return f"vehicle {sysid} exited at start (exit code {p.returncode}): {last}"
    return None


def _stop(procs, ending: Iterable[int] = ()) -> dict[int, int | None]:
    """Stop every vehicle process. The ``ending`` ones end by themselves (under lockstep, at
    the station's last step: a SIGTERM during their exit would kill them half-way): they get
    :data:`STOP_TIMEOUT_S` to do so first. Then SIGTERM, and after :data:`STOP_TIMEOUT_S`
    SIGKILL."""
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for a in ending:
        with contextlib.suppress(subprocess.TimeoutExpired):
            procs[a][0].wait(max(0.0, deadline - time.monotonic()))
    for p, _ in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes = {}
    for sysid, (p, out) in procs.items():
        try:
            codes[sysid] = p.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[sysid] = p.wait()
        out.close()
    return codes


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
    progress: Progress | None = None,
) -> UpResult:
    """Fly ``mission`` (module doc). ``progress``: the pilot's display before and during the
    flight (None: those lines go to ``echo``); the final summary goes to ``echo``.
    ``figures``: a folder, :data:`LOG_FIGURES` (the run's log folder's ``figures/``) or None."""
    kind, speed = parse_clock(clock)
    say = progress.say if progress is not None else echo
    log_dir = fresh_log_dir(Path(log_dir), say)
    if figures == LOG_FIGURES:
        figures = log_dir / "figures"
    d = the_design or design(mission)
    preflight(mission, d, say, clock=clock)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(listen=[endpoint], auth=zenoh_auth)
    procs, flown = _start_vehicles(mission, clock, log_dir, seed, signing_key)
    stop_flag = threading.Event()
    old = signal.getsignal(signal.SIGINT)

    def on_sigint(signum, frame):
        if stop_flag.is_set():
            raise KeyboardInterrupt
        stop_flag.set()
        say("interrupted: landing every vehicle (Ctrl-C again to stop at once)")

    with contextlib.suppress(ValueError):  # not in the main thread: no handler
        signal.signal(signal.SIGINT, on_sigint)
    station = vclock = None
    dead: set[int] = set()  # lockstep: vehicles the clock no longer waits for

    def kill(a: int) -> None:
        procs[a][0].kill()
        dead.add(a)  # killed: no step waits for its marker

    on_tick = progress.update if progress is not None else None
    try:
        station = GroundStation(
            flown,
            d,
            session,
            log_path=log_dir / "gs.mcap",
            lockstep=kind == "lockstep",
            kill_hook=kill,
            start_check=lambda: _exited(procs, log_dir),
            signing_key=signing_key,
        )
        if kind == "lockstep":
            vclock = run_lockstep(
                station,
                dead=dead,
                on_tick=on_tick,
                should_stop=stop_flag.is_set,
                running=lambda a: procs[a][0].poll() is None,
            )
        else:
            run_realtime(station, speed, stop_flag.is_set, on_tick)
    finally:
        if progress is not None:
            progress.close()
        # lockstep: a vehicle the clock still paced ends by itself after the last step
        done = vclock is not None and station.stage is Stage.DONE
        codes = _stop(procs, [a for a in procs if a not in vclock.dead] if done else ())
        if station is not None:
            station.close()
        session.close()
        with contextlib.suppress(ValueError):
            signal.signal(signal.SIGINT, old)
    extra = {
        "clock": station_clock(station, clock),
        "log_dir": str(log_dir),
        "vehicle_exit_codes": {str(k): v for k, v in codes.items()},
    }
    if vclock is not None:
        extra["clock_dead"] = [f"vehicle/{a}" for a in sorted(vclock.dead)]
    summary = summarize(station, extra)
    echo(table(summary))
    warn = clock_warning(summary["clock"])
    if warn:
        echo(f"warning: {warn}")
    if summary_json is not None:
        write_json(summary, summary_json)
    if figures is not None:
        from ground_station.figures import mission_figures

        written = mission_figures(log_dir / "gs.mcap", Path(figures), summary)
        echo(f"figures: {', '.join(str(p) for p in written)}")
    echo(f"logs: {log_dir}/")
    return UpResult(summary, log_dir, codes)
