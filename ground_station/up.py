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
from dataclasses import dataclass, replace
from pathlib import Path

from ground_station.design import Design, design
from ground_station.mission import Mission
from ground_station.progress import Progress
from ground_station.run import GCS_PARTICIPANT, run_lockstep, run_realtime
from ground_station.station import GroundStation
from ground_station.summary import station_clock, summarize, table, write_json
from sitl.launch import SIGNING_KEY_ENV, free_tcp_port, free_udp_port, sitl_argv
from sitl.process import parse_clock
from tiltswarm.clock_rate import clock_warning
from tiltswarm.lockstep import ClockMaster, ClockParticipant
from tiltswarm.zenoh_util import ZenohAuth, open_session

#: Lockstep: a vehicle that has not acknowledged a step in this much wall time is dead.
ACK_TIMEOUT_S = 3.0
STOP_TIMEOUT_S = 10.0
#: ``up(figures=LOG_FIGURES)``: the figures go to the run's own log folder (``LOG/figures``,
#: whatever name the run's folder gets).
LOG_FIGURES = "LOG/figures"


@dataclass
class UpResult:
    summary: dict
    log_dir: Path
    returncodes: dict[int, int | None]


def preflight(mission: Mission, d: Design, echo=print) -> None:
    """What the pilot hears before take-off: the design, its warnings, the link impairment."""
    echo(
        f"design: sigma {d.sigma:.3f} = sigma* {d.sigma_star:.3f} / {d.gain_margin:g} "
        f"(limiting channel {d.limiting_channel}), slowest linear mode 2 % in "
        f"{d.settle_estimate_s:.2f} s"
    )
    for w in d.warnings:
        echo(f"design warning: {w}")
    if mission.links.active:
        echo(f"simulated link impairment: {mission.links.describe()}")


def _start_vehicles(
    mission: Mission,
    clock: str,
    log_dir: Path,
    endpoint: str,
    seed: int,
    auth_file=None,
    signing_key: bytes | None = None,
):
    procs, agents = {}, []
    env = dict(os.environ)
    env.pop(SIGNING_KEY_ENV, None)
    if signing_key is not None:  # in the environment, not on the command line (ps shows it)
        env[SIGNING_KEY_ENV] = signing_key.hex()
    for a in mission.agents:
        port = free_udp_port()
        extra = [
            f"--start={a.start[0]},{a.start[1]}",
            "--seed",
            str(seed + a.sysid),
            "--swarm",
            mission.swarm,
        ]
        if clock == "lockstep":
            extra += ["--zenoh-connect", endpoint]
            if auth_file is not None:
                extra += ["--zenoh-auth", str(auth_file)]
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


def _stop(procs) -> dict[int, int | None]:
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
    preflight(mission, d, say)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    if zenoh_auth is not None and zenoh_auth.source is None:
        raise ValueError("zenoh_auth: the vehicles need the file it was loaded from (source)")
    session = open_session(listen=[endpoint], auth=zenoh_auth)
    auth_file = zenoh_auth.source if zenoh_auth is not None else None
    procs, flown = _start_vehicles(mission, clock, log_dir, endpoint, seed, auth_file, signing_key)
    stop_flag = threading.Event()
    old = signal.getsignal(signal.SIGINT)

    def on_sigint(signum, frame):
        if stop_flag.is_set():
            raise KeyboardInterrupt
        stop_flag.set()
        say("interrupted: landing every vehicle (Ctrl-C again to stop at once)")

    with contextlib.suppress(ValueError):  # not in the main thread: no handler
        signal.signal(signal.SIGINT, on_sigint)
    master = part = station = None
    on_tick = progress.update if progress is not None else None
    try:
        station = GroundStation(
            flown,
            d,
            session,
            log_path=log_dir / "gs.mcap",
            lockstep=kind == "lockstep",
            kill_hook=lambda a: procs[a][0].kill(),
            start_check=lambda: _exited(procs, log_dir),
            signing_key=signing_key,
        )
        if kind == "lockstep":
            vehicles = [f"vehicle/{a}" for a in flown.sysids]
            master = ClockMaster(
                session,
                flown.swarm,
                {**dict.fromkeys(vehicles, 0), GCS_PARTICIPANT: 1},
                {**{v: [GCS_PARTICIPANT] for v in vehicles}, GCS_PARTICIPANT: vehicles},
                step_s=flown.control_period_s,
                ack_timeout_s=ACK_TIMEOUT_S,
                start_timeout_s=60.0,
            )
            part = ClockParticipant(session, flown.swarm, GCS_PARTICIPANT, phase=1)
            errors: list[BaseException] = []

            def serve():
                try:
                    run_lockstep(station, part, lambda: set(master.dead), on_tick)
                except BaseException as exc:  # reported below
                    errors.append(exc)

            th = threading.Thread(target=serve, name="gcs", daemon=True)
            th.start()
            master.wait_ready()
            if GCS_PARTICIPANT in master.dead:
                raise RuntimeError("the ground station did not join the clock")
            aborted = False
            while th.is_alive() and GCS_PARTICIPANT not in master.dead:
                if stop_flag.is_set() and not aborted:
                    station.abort("interrupted: landing")
                    aborted = True
                if not master.grant():  # the station acknowledged its last step
                    break
            th.join(5.0)
            if errors:
                raise errors[0]
        else:
            run_realtime(station, speed, stop_flag.is_set, on_tick)
    finally:
        if progress is not None:
            progress.close()
        if master is not None:
            master.stop()
        codes = _stop(procs)
        if station is not None:
            station.close()
        if part is not None:
            part.close()
        if master is not None:
            master.close()
        session.close()
        with contextlib.suppress(ValueError):
            signal.signal(signal.SIGINT, old)
    extra = {
        "clock": station_clock(station, clock),
        "log_dir": str(log_dir),
        "vehicle_exit_codes": {str(k): v for k, v in codes.items()},
    }
    if master is not None:
        extra["clock_dead"] = sorted(master.dead)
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
