"""Scaling of the swarm (issue 13): ground station, vehicles, lockstep and launch against N.

Every run first measures the machine it runs on (``reference``), so that figures taken on
different days of this shared VM compare: (a) a fixed plain-Python arithmetic loop of 1e6
iterations, best of 5 [ms]; (b) one UDP round trip on loopback to an echo thread, p50 of 2000
[us]; (c) one zenoh put -> subscriber -> put back between two peer sessions of this process
over explicit ``tcp/127.0.0.1`` endpoints (publishers as the lockstep clock's: reliable,
blocking, express), p50 of 1000 [us]. Figures are also given as ratios to the reference they
scale with (``ratios``).

Parts (``--parts``, each can run alone; the JSON keeps the other parts' last results, and
within a part the figures of sizes not measured this time):

* ``gs``: the ground station in this process (``ground_station.runtime.up.up``, realtime, 50 Hz;
  ``ground_station.generate.ring_mission``, ``pinned_for(n)`` pinned) flying N real ``tiltswarm
  sitl`` processes. CPU of this process (getrusage: every thread, zenoh's included) per wall
  second of formation flight, per agent, % of one core (target <= 1 %); the worst vehicle's
  setpoint rate (setpoints received per second, from its log's ``/vehicle/setpoint_rx``).
  N = 6, 12, 24. When the station cannot hold 50 Hz (starved: it then spends less), the
  figure is scaled to 50 Hz by the median vehicle's setpoint rate (the measured share is kept
  as ``measured_pct_per_agent``; ``why`` says so). The formation window is the time the
  station says it flies the formation (``station.flying_formation``, read by the
  ``progress`` hook ``up`` calls every tick).
* ``realtime``: the same runs (vehicles and station on the machine together) for N = 30
  (and ``--counts``, default 6, 12, 24, 30): setpoint age = vehicle receive time - the
  telemetry stamp the setpoint answers (``age_ms`` of ``/vehicle/setpoint_rx``) from 1 s after
  each vehicle's first setpoint on; p99 per agent; max over agents (target <= 20 ms), spread
  max p99 - min p99 (target <= 20 ms, one control period), median p99, worst setpoint rate.
* ``vehicle``: one ``tiltswarm sitl`` in realtime with its log on, hovering at 2 m in offboard
  mode with the mission's streams (LOCAL_POSITION_NED and ATTITUDE at 50 Hz, HEARTBEAT at
  10 Hz, as ``GroundStation._configure`` asks), this script its ground station: a setpoint
  for every new LOCAL_POSITION_NED, GCS heartbeats at 10 Hz. CPU % of one core of the vehicle
  process (/proc) over the window (>= 10 s; target <= 2.5 %).
* ``lockstep``: ``tiltswarm up --clock lockstep --no-figures --quiet --summary-json``: the
  built-in mission (target >= 5x), a generated 24-agent mission (``ground_station.generate``:
  ring with chords, ``pinned_for(n)`` pinned agents, a circle then an ellipse; target >= 1x)
  and a 100-agent one (target: it
  completes, peak memory < 8 GB). Realtime factor = the summary's ``clock.achieved_median``
  (simulated seconds per wall second); also the wall time of the whole command and the whole
  run's factor (the station's last event time / that wall time). Memory: the sum of RSS over
  the ``up`` process and all its descendants, sampled every 0.5 s from /proc (PSS sum from
  ``smaps_rollup`` every 2 s: RSS counts shared pages once per process). Each run has a
  wall-time limit (``--limit``, 15 min for 100 agents); on expiry the process group is
  killed and the figure says why it did not complete.
* ``launch``: N ``tiltswarm sitl`` processes started at once (``bench/sitl_swarm.py``'s
  ``Swarm``), from the first launch to the first HEARTBEAT of the last one (target <= 5 s at
  N = 30; also N = 1, 12).

The machine is shared: each run and part also records ``others_cpu_cores``, the CPU the rest
of the machine used meanwhile (/proc/stat busy time minus this process's and its children's),
mean cores out of the machine's ``cpu_count``; figures taken with others busy read worse.

Writes ``bench/results/scale.json`` (each figure with its target, pass flag and the reference
of the run that produced it) and ``bench/results/scale.png`` (each figure against N, target
dashed).

    python3 bench/scale.py [--parts gs,realtime,vehicle,lockstep,launch] [--counts 6,12]
                           [--quick] [--limit S]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import resource
import select
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import (
    RESULTS,
    OthersCpu,
    cpu_s,
    machine_reference,
    read_result,
    tree_memory_mb,
    write_result,
)
from ground_station.generate import pinned_for, ring_mission

NAME = "scale"
PARTS = ("gs", "realtime", "vehicle", "lockstep", "launch")
DEFAULT_COUNTS = {
    "gs": [6, 24, 100],
    "realtime": [6, 24, 30, 100],
    "lockstep": ["builtin@1", "builtin", 24, 100, 300],
    "launch": [1, 30, 100],
}
QUICK_COUNTS = {
    "gs": [6, 12],
    "realtime": [6, 12],
    "lockstep": ["builtin", 12],
    "launch": [1, 12],
}
#: Lockstep: a run whose logs have not grown for this long (wall) has stalled [s].
STALL_S = 180.0
#: figure -> (comparison, target, unit)
TARGETS = {
    "gs_cpu_pct_per_agent": ("<=", 0.5, "% of a core per agent"),
    "setpoint_rate_worst_hz": (">=", 49.0, "Hz"),
    "setpoint_age_p99_max_ms": ("<=", 20.0, "ms"),
    #: vehicles packed several a process: 30 ms (issue 25)
    "setpoint_age_p99_max_ms_packed": ("<=", 30.0, "ms"),
    "setpoint_age_p99_spread_ms": ("<=", 20.0, "ms"),
    "vehicle_cpu_pct": ("<=", 2.5, "% of a core"),
    #: the built-in mission with one vehicle a process (``builtin@1``) and packed (``builtin``)
    "lockstep_factor_builtin_alone": (">=", 10.0, "x realtime"),
    "lockstep_factor_builtin": (">=", 25.0, "x realtime"),
    "lockstep_factor": (">=", 6.0, "x realtime"),  # 24 generated agents
    "lockstep_factor_large": (">=", 2.0, "x realtime"),  # 100
    "lockstep_factor_huge": (">", 0.0, "x realtime"),  # 300: it completes
    "lockstep_completed": ("==", True, ""),
    "lockstep_peak_rss_gb": ("<", 4.0, "GB"),
    "launch_s": ("<=", 5.0, "s"),
}


def utc() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def figure(kind: str, value, ref: dict, ratios: dict | None = None, **extra) -> dict:
    """One figure: value, target, pass flag, the reference of this run, ratios to it."""
    op, target, unit = TARGETS[kind]
    if value is None:
        ok = False
    elif op == "<=":
        ok = value <= target
    elif op == "<":
        ok = value < target
    elif op == ">=":
        ok = value >= target
    elif op == ">":
        ok = value > target
    else:
        ok = value == target
    out = {
        "kind": kind,
        "value": value,
        "unit": unit,
        "target": f"{op} {target}",
        "pass": bool(ok),
    }
    if ratios:
        out["ratios"] = {k: (None if v is None else round(v, 4)) for k, v in ratios.items()}
    out.update(extra)
    out["reference"] = ref
    return out


def _per_loop(x, ref):  # CPU-bound figures scale with the Python loop's time
    if x is None or not ref.get("python_loop_ms"):
        return None
    return x / ref["python_loop_ms"]


def _fmt(name: str, f: dict) -> str:
    v = f["value"]
    vs = f"{v:.3g}" if isinstance(v, float) else str(v)
    why = f" ({f['why']})" if f.get("why") else ""
    return (
        f"  {name:38s} {vs:>9s} {f['unit']:22s} target {f['target']:8s} "
        f"{'PASS' if f['pass'] else 'FAIL'}{why}"
    )


# ---------------------------------------------------------------- realtime: GS + vehicles
class _Watch:
    """The ``progress`` object of ``up``: silent; notes wall time and this process's CPU when
    the station starts and stops flying the formation."""

    def __init__(self) -> None:
        self.t0 = self.t1 = None

    def say(self, text: str) -> None:
        pass

    announce = say  # where a live view would be announced (none here)

    def close(self) -> None:
        if self.t0 is not None and self.t1 is None:
            self.t1 = self._now()

    @staticmethod
    def _now():
        u = resource.getrusage(resource.RUSAGE_SELF)
        return time.monotonic(), u.ru_utime + u.ru_stime

    def update(self, station) -> None:
        flying = bool(getattr(station, "flying_formation", False))
        if flying and self.t0 is None:
            self.t0 = self._now()
        elif not flying and self.t0 is not None and self.t1 is None:
            self.t1 = self._now()


def setpoint_stats(log_dir: Path, sysids, skip_s: float = 1.0) -> dict:
    """Per vehicle, from its log's ``/vehicle/setpoint_rx``: setpoints received per second and
    the p99 setpoint age, from ``skip_s`` after its first setpoint (the start transient)."""
    from tiltswarm.flightlog import read_flight_log

    rates, p99s, p50s, missing = {}, {}, {}, []
    for a in sysids:
        path = Path(log_dir) / f"vehicle{a}.mcap"
        if not path.exists():
            missing.append(a)
            continue
        log = read_flight_log(path, {"/vehicle/setpoint_rx"})
        rx = list(log.messages)
        if len(rx) < 3:
            rates[a] = 0.0
            continue
        t_first = rx[0].time_s
        rx = [m for m in rx if m.time_s >= t_first + skip_s]
        if len(rx) < 3:
            rates[a] = 0.0
            continue
        rates[a] = (len(rx) - 1) / (rx[-1].time_s - rx[0].time_s)
        ages = np.array([m.data["age_ms"] for m in rx], dtype=float)
        p99s[a] = float(np.percentile(ages, 99))
        p50s[a] = float(np.percentile(ages, 50))
    return {"rates": rates, "p99": p99s, "p50": p50s, "missing": missing}


def realtime_run(which, flight_s: float) -> dict:
    """Fly the ring mission of ``n`` agents in realtime, the station in this process
    (``which``: ``n``, or ``"n@k"`` for k vehicles a process; else ``up``'s default)."""
    n_s, _, per = str(which).partition("@")
    n = int(n_s)
    from ground_station.mission import parse_mission
    from ground_station.runtime.up import up

    mission = parse_mission(ring_mission(n, flight_s, pinned_for(n)), f"ring{n}")
    watch = _Watch()
    others = OthersCpu()
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                res = up(
                    mission,
                    "realtime",
                    Path(tmp),
                    seed=0,
                    echo=lambda s: None,
                    progress=watch,
                    vehicles_per_process=int(per) if per else None,
                )
            completed, failure = bool(res.summary.get("completed")), res.summary.get("failure")
            log_dir = res.log_dir
        except Exception as exc:  # the figures say why
            completed, failure, log_dir = False, f"{type(exc).__name__}: {exc}", Path(tmp)
        sp = setpoint_stats(log_dir, mission.sysids)
    from ground_station.runtime.up import default_vehicles_per_process

    out = {
        "agents": n,
        "vehicles_per_process": int(per) if per else default_vehicles_per_process(n, "realtime")[0],
        "completed": completed,
        "failure": failure or None,
        "wall_s": round(time.monotonic() - t_start, 1),
        "others_cpu_cores": others.cores(),  # the rest of the shared machine, mean
    }
    if watch.t0 is not None and watch.t1 is not None:
        (w0, c0), (w1, c1) = watch.t0, watch.t1
        busy = 100.0 * (c1 - c0) / (w1 - w0)
        out.update(
            formation_wall_s=round(w1 - w0, 2),
            gs_cpu_pct_of_one_core=round(busy, 2),
            gs_cpu_pct_per_agent=round(busy / n, 3),
        )
    rates, p99 = list(sp["rates"].values()), list(sp["p99"].values())
    if rates:
        out["setpoint_rate_hz"] = {
            "worst": round(min(rates), 2),
            "median": round(statistics.median(rates), 2),
            "vehicles_below_49": sum(r < 49.0 for r in rates),
        }
    if p99:
        out["setpoint_age_p99_ms"] = {
            "max": round(max(p99), 2),
            "min": round(min(p99), 2),
            "median": round(statistics.median(p99), 2),
            "spread": round(max(p99) - min(p99), 2),
            "worst_agent": max(sp["p99"], key=sp["p99"].get),
        }
        out["setpoint_age_p50_ms_median"] = round(statistics.median(sp["p50"].values()), 2)
    if sp["missing"]:
        out["logs_missing"] = sp["missing"]
    return out


def part_gs(counts, flight_s, ref, cache) -> dict:
    runs, figs = [], {}
    for which in counts:
        r = cache.get(which) or cache.setdefault(which, realtime_run(which, flight_s))
        agents, per = r["agents"], r["vehicles_per_process"]
        n = f"{agents}_k{per}" if "@" in str(which) else agents
        runs.append(r)
        raw = r.get("gs_cpu_pct_per_agent")
        rates = r.get("setpoint_rate_hz", {})
        med, worst = rates.get("median"), rates.get("worst")
        # the target is at 50 Hz: a starved station that sends fewer setpoints spends less;
        # its figure is scaled to 50 Hz by the setpoints it did deliver (median vehicle)
        if raw is not None and not med:  # no setpoint delivered: no cost per setpoint stream
            cpu, why = None, r.get("failure") or "no setpoint received"
        else:
            cpu = raw if raw is None else round(raw * 50.0 / min(50.0, med), 3)
            why = None if cpu is not None else (r.get("failure") or "no formation window")
        if cpu is not None and worst is not None and worst < 49.0:
            why = f"50 Hz not held (worst vehicle {worst:.1f} Hz): scaled from {raw:.3g} %"
        figs[f"gs_cpu_pct_per_agent_n{n}"] = figure(
            "gs_cpu_pct_per_agent",
            cpu,
            ref,
            {"per_python_loop_ms": _per_loop(cpu, ref)},
            agents=agents,
            measured_pct_per_agent=raw,
            gs_cpu_pct_of_one_core=r.get("gs_cpu_pct_of_one_core"),
            setpoint_rate_median_hz=med,
            why=why,
        )
        figs[f"setpoint_rate_worst_hz_n{n}"] = figure(
            "setpoint_rate_worst_hz",
            worst,
            ref,
            agents=agents,
            why=None if worst is not None else (r.get("failure") or "no setpoint received"),
        )
        print(f"  gs N={n}: {json.dumps({k: v for k, v in r.items() if k != 'failure'})}")
    return {"runs": runs, "figures": figs}


def part_realtime(counts, flight_s, ref, cache) -> dict:
    runs, figs = [], {}
    rtt_ms = ref["udp_rtt_us"] / 1e3
    for which in counts:
        shared = which in cache
        r = cache.get(which) or cache.setdefault(which, realtime_run(which, flight_s))
        agents, per = r["agents"], r["vehicles_per_process"]
        n = f"{agents}_k{per}" if "@" in str(which) else agents
        runs.append(r)
        age = r.get("setpoint_age_p99_ms", {})
        why = None if age else (r.get("failure") or "no setpoint received")
        figs[f"setpoint_age_p99_max_ms_n{n}"] = figure(
            "setpoint_age_p99_max_ms" + ("_packed" if per > 1 else ""),
            age.get("max"),
            ref,
            {"in_udp_rtts": age.get("max") and age["max"] / rtt_ms},
            agents=agents,
            median_p99_ms=age.get("median"),
            min_p99_ms=age.get("min"),
            why=why,
        )
        figs[f"setpoint_age_p99_spread_ms_n{n}"] = figure(
            "setpoint_age_p99_spread_ms", age.get("spread"), ref, agents=agents, why=why
        )
        worst = r.get("setpoint_rate_hz", {}).get("worst")
        figs[f"setpoint_rate_worst_hz_n{n}"] = figure(
            "setpoint_rate_worst_hz", worst, ref, agents=agents, why=why
        )
        if shared:
            print(f"  realtime N={n}: the run of part gs")
        else:
            brief = {k: v for k, v in r.items() if k != "failure"}
            print(f"  realtime N={n}: {json.dumps(brief)}")
    return {"runs": runs, "figures": figs}


# ---------------------------------------------------------------- one vehicle
def part_vehicle(window_s: float, ref) -> dict:
    from bench.sitl_swarm import Swarm
    from ground_station.runtime.supervisor import MODE_OFFBOARD
    from tiltswarm.mavlink import mav

    rate_hz, hb_rate_hz = 50.0, 10.0
    with tempfile.TemporaryDirectory() as tmp:
        sw = Swarm(1, "realtime", Path(tmp))
        lk, proc = sw.links[0], sw.procs[0]
        lk.heartbeat_period_s = 1.0 / hb_rate_hz  # the station's GCS heartbeat rate
        sent, why = 0, None
        try:
            if not sw.first_heartbeats(30.0):
                raise TimeoutError("no HEARTBEAT in 30 s")
            for mid, iv in (
                (mav.MAVLINK_MSG_ID_HEARTBEAT, 1e6 / hb_rate_hz),
                (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 / rate_hz),
                (mav.MAVLINK_MSG_ID_ATTITUDE, 1e6 / rate_hz),
            ):
                assert lk.set_message_interval(mid, iv).accepted, f"stream {mid} refused"
            sw.hover()
            last_stamp, t_end, t_settle = -1, None, None
            t_offboard = time.monotonic() + 30.0
            while t_end is None or time.monotonic() < t_end:
                select.select([lk.link.sock], [], [], 0.02)
                lk.poll()
                lp = lk.state.latest.get("LOCAL_POSITION_NED")
                if lp is not None and lp.time_boot_ms != last_stamp:
                    last_stamp = lp.time_boot_ms
                    lk.setpoint(0.0, 0.0, -2.0, time_boot_ms=last_stamp)
                    sent += 1
                    if lk.mode != MODE_OFFBOARD and sent % 10 == 1:
                        lk.set_mode_async(MODE_OFFBOARD)
                if t_end is None and lk.mode == MODE_OFFBOARD:
                    if t_settle is None:  # 2 s in offboard before the window opens
                        t_settle = time.monotonic() + 2.0
                    elif time.monotonic() >= t_settle:
                        c0, w0, n0 = cpu_s(proc.pid), time.monotonic(), sent
                        t_end = w0 + window_s
                elif t_end is None and time.monotonic() > t_offboard:
                    raise TimeoutError("the vehicle did not take offboard mode in 30 s")
            c1, w1 = cpu_s(proc.pid), time.monotonic()
            cpu = 100.0 * (c1 - c0) / (w1 - w0)
            sp_rate = (sent - n0) / (w1 - w0)
            alt = -lk.state.latest["LOCAL_POSITION_NED"].z
        except Exception as exc:
            cpu, sp_rate, alt, why = None, None, None, f"{type(exc).__name__}: {exc}"
        finally:
            sw.close()
        rx = setpoint_stats(Path(tmp), [1]) if why is None else {"rates": {}}
    fig = figure(
        "vehicle_cpu_pct",
        None if cpu is None else round(cpu, 2),
        ref,
        {"per_python_loop_ms": _per_loop(cpu, ref)},
        window_s=window_s,
        setpoints_sent_hz=sp_rate and round(sp_rate, 1),
        setpoints_received_hz=rx["rates"].get(1) and round(rx["rates"][1], 1),
        altitude_m=alt and round(alt, 2),
        why=why,
    )
    return {"figures": {"vehicle_cpu_pct": fig}}


# ---------------------------------------------------------------- lockstep
def _kill_group(proc: subprocess.Popen) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(10.0)
            return
        except subprocess.TimeoutExpired:
            continue


def lockstep_run(which, flight_s: float, limit_s: float, tmp: Path) -> dict:
    """``tiltswarm up --clock lockstep`` of the built-in mission (``which`` = "builtin") or of
    a generated ring of ``which`` agents, with a wall-time limit and the memory of its tree."""
    import tomli_w

    from sitl.launch import tiltswarm_argv

    which, _, per = str(which).partition("@")
    run_dir = tmp / f"lockstep_{which}_{per or 'default'}"
    run_dir.mkdir(parents=True, exist_ok=True)
    summary_path = run_dir / "summary.json"
    argv = [
        *tiltswarm_argv(),
        "up",
        "--clock",
        "lockstep",
        "--no-figures",
        "--quiet",
        "--summary-json",
        str(summary_path),
        "--log",
        str(run_dir / "logs"),
    ]
    if per:
        argv += ["--vehicles-per-process", per]
    n = 6
    if which != "builtin":
        n = int(which)
        doc = ring_mission(n, flight_s, pinned_for(n), formations=2)
        doc["health"]["connect_timeout_s"] = 120.0
        mfile = run_dir / "mission.toml"
        mfile.write_bytes(tomli_w.dumps(doc).encode())
        argv.append(str(mfile))
    out_path = run_dir / "up.out"
    peak = {"rss_mb": 0.0, "pss_mb": None, "procs": 0}
    stop = threading.Event()
    others = OthersCpu()
    t0 = time.monotonic()
    with open(out_path, "wb") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)

        def sample():
            k = 0
            while not stop.is_set():
                m = tree_memory_mb(proc.pid) if k % 4 == 0 else _rss_only(proc.pid)
                peak["rss_mb"] = max(peak["rss_mb"], m["rss_mb"])
                peak["procs"] = max(peak["procs"], m["procs"])
                if m.get("pss_mb") is not None:
                    peak["pss_mb"] = max(peak["pss_mb"] or 0.0, m["pss_mb"])
                k += 1
                stop.wait(0.5)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        timed_out = stalled = False
        size, grown = -1, time.monotonic()
        try:
            while proc.poll() is None:
                now = time.monotonic()
                if now - t0 > limit_s:
                    timed_out = True
                    break
                if (sz := _tree_bytes(run_dir / "logs")) != size:
                    size, grown = sz, now
                elif now - grown > STALL_S:  # lockstep logs grow with simulated time
                    stalled = True
                    break
                time.sleep(1.0)
        finally:
            wall = time.monotonic() - t0
            if proc.poll() is None:
                _kill_group(proc)
            stop.set()
            th.join(5.0)
    res = {
        "mission": which,
        "agents": n,
        "vehicles_per_process": int(per) if per else None,
        "packing": next((ln for ln in _lines(out_path) if ln.startswith("vehicles:")), None),
        "wall_s": round(wall, 1),
        "returncode": proc.returncode,
        "peak_rss_mb": round(peak["rss_mb"], 1),
        "peak_pss_mb": peak["pss_mb"] and round(peak["pss_mb"], 1),
        "peak_procs": peak["procs"],
        "limit_s": limit_s,
        "others_cpu_cores": others.cores(),
    }
    summary = None
    if summary_path.exists():
        with contextlib.suppress(ValueError):
            summary = json.loads(summary_path.read_text())
    tail = out_path.read_text(errors="replace").strip().splitlines()[-5:]
    if summary is not None:
        clock = summary.get("clock", {})
        res["factor_median"] = clock.get("achieved_median")
        res["factor_min"] = clock.get("achieved_min")
        t_last = max((e.get("t_s") or 0.0 for e in summary.get("events", [])), default=None)
        if t_last:
            res["sim_s"] = round(t_last, 2)
            res["whole_run_factor"] = round(t_last / wall, 3)
        res["completed"] = bool(summary.get("completed"))
        if not res["completed"]:
            res["why"] = f"mission failed: {summary.get('failure')}"
    else:
        res["completed"] = False
        if timed_out:
            why = f"killed after the {limit_s:g} s wall-time limit"
        elif stalled:
            why = (
                f"killed: stalled (no log grew for {STALL_S:g} s of wall time; "
                f"{size / 2**20:.1f} MB of logs)"
            )
        else:
            why = f"exit code {proc.returncode}, no summary"
        res["why"] = why + (f"; last output: {' | '.join(tail)}" if tail else "")
    res["timed_out"], res["stalled"] = timed_out, stalled
    res["log_mb"] = round(_tree_bytes(run_dir / "logs") / 2**20, 1)
    return res


def _lines(path: Path) -> list[str]:
    return path.read_text(errors="replace").splitlines() if path.exists() else []


def _tree_bytes(folder: Path) -> int:
    total = 0
    with contextlib.suppress(OSError):
        for p in folder.rglob("*"):
            with contextlib.suppress(OSError):
                total += p.stat().st_size
    return total


def _rss_only(pid: int) -> dict:
    from bench._common import proc_tree

    rss, n = 0.0, 0
    for p in proc_tree(pid):
        try:
            with open(f"/proc/{p}/statm") as f:
                rss += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
                n += 1
        except (OSError, ValueError, IndexError):
            continue
    return {"rss_mb": rss, "procs": n}


def lockstep_figures(r: dict, ref: dict) -> dict:
    """The figures of one :func:`lockstep_run`: factor (target >= 5x for the built-in
    mission, >= 1x up to 24 agents; above that reported against > 0: it ran), completion and
    peak memory (target < 8 GB on the RSS sum; ``pass_on_pss`` on the PSS sum)."""
    f = r.get("factor_median") if r["completed"] else None
    ratios = {
        "x_python_loop_ms": f and f * ref["python_loop_ms"],
        "x_zenoh_rtt_ms": f and ref.get("zenoh_rtt_us") and f * ref["zenoh_rtt_us"] / 1e3,
    }
    extra = dict(
        agents=r["agents"],
        wall_s=r["wall_s"],
        whole_run_factor=r.get("whole_run_factor"),
        why=r.get("why"),
    )
    builtin = r["mission"] == "builtin"
    alone = r.get("vehicles_per_process") == 1
    tag = ("builtin_alone" if alone else "builtin") if builtin else f"n{r['agents']}"
    extra["packing"] = r.get("packing")
    if builtin:
        kind = "lockstep_factor_builtin_alone" if alone else "lockstep_factor_builtin"
    else:
        kind = (
            "lockstep_factor"
            if r["agents"] <= 24
            else "lockstep_factor_large"
            if r["agents"] <= 100
            else "lockstep_factor_huge"
        )
    target = TARGETS["lockstep_peak_rss_gb"][1]
    pss = r["peak_pss_mb"] and round(r["peak_pss_mb"] / 1024, 3)
    return {
        f"lockstep_factor_{tag}": figure(kind, f, ref, ratios, **extra),
        f"lockstep_completed_{tag}": figure(
            "lockstep_completed",
            r["completed"],
            ref,
            agents=r["agents"],
            wall_s=r["wall_s"],
            why=r.get("why"),
        ),
        f"lockstep_peak_rss_gb_{tag}": figure(
            "lockstep_peak_rss_gb",
            round(r["peak_rss_mb"] / 1024, 3),
            ref,
            agents=r["agents"],
            peak_pss_gb=pss,
            pass_on_pss=None if pss is None else pss < target,
            procs=r["peak_procs"],
        ),
    }


def part_lockstep(counts, flight_s, limit_s, ref) -> dict:
    runs, figs = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for which in counts:
            size = str(which).partition("@")[0]
            big = size != "builtin" and int(size) > 30
            lim = limit_s if limit_s else (900.0 if big else 600.0)
            r = lockstep_run(which, flight_s, lim, Path(tmp))
            runs.append(r)
            print(f"  lockstep {which}: {json.dumps(r)}")
            figs.update(lockstep_figures(r, ref))
    return {"runs": runs, "figures": figs}


# ---------------------------------------------------------------- launch
def part_launch(counts, ref) -> dict:
    from bench.sitl_swarm import Swarm
    from ground_station.runtime.up import default_vehicles_per_process

    runs, figs = [], {}
    for n in counts:
        per, _ = default_vehicles_per_process(n, "realtime")  # as tiltswarm up would
        with tempfile.TemporaryDirectory() as tmp:
            sw = Swarm(n, "realtime", Path(tmp), per_process=per)
            try:
                heard_s = sw.first_heartbeats(60.0)
                got = len(heard_s)
                # first_heartbeats: each from its own launch; here from the first launch
                last = max((sw.t_launch[i] + s for i, s in enumerate(heard_s)), default=None)
            finally:
                sw.close()
        total = None if got < n else round(last - sw.t_launch[0], 3)
        r = {
            "agents": n,
            "vehicles_per_process": per,
            "launch_to_last_heartbeat_s": total,
            "heard": got,
            "popen_spread_s": round(sw.t_launch[-1] - sw.t_launch[0], 3),
            "per_vehicle_median_s": round(statistics.median(heard_s), 3) if heard_s else None,
        }
        runs.append(r)
        print(f"  launch N={n}: {json.dumps(r)}")
        figs[f"launch_s_n{n}"] = figure(
            "launch_s",
            total,
            ref,
            {"per_python_loop_ms": _per_loop(total, ref)},
            agents=n,
            why=None if total is not None else f"only {got} of {n} vehicles heard in 60 s",
        )
    return {"runs": runs, "figures": figs}


# ---------------------------------------------------------------- plots
def _n_of(name: str, f: dict):
    if "agents" in f:
        return f["agents"]
    return 1 if name == "vehicle_cpu_pct" else 6


def plot(metrics: dict, path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    panels = [
        ("gs", "gs_cpu_pct_per_agent", "GS CPU per agent [% core]"),
        ("gs", "setpoint_rate_worst_hz", "worst setpoint rate, GS part [Hz]"),
        ("realtime", "setpoint_age_p99_max_ms", "setpoint age p99, max over agents [ms]"),
        ("realtime", "setpoint_age_p99_spread_ms", "setpoint age p99 spread [ms]"),
        ("vehicle", "vehicle_cpu_pct", "one vehicle CPU [% core]"),
        ("lockstep", "lockstep_factor", "lockstep factor [x] (targets 6x: 24, 2x: 100 agents)"),
        ("lockstep", "lockstep_peak_rss_gb", "lockstep peak memory, RSS sum [GB]"),
        ("launch", "launch_s", "launch to last HEARTBEAT [s]"),
    ]
    fig, axes = plt.subplots(2, 4, figsize=(17, 7.5))
    for ax, (part, kind, title) in zip(axes.flat, panels, strict=True):
        figs = metrics.get(part, {}).get("figures", {})
        pts, targets = [], set()
        for name, f in figs.items():
            k = f.get("kind") or re.sub(r"_(n\d+|builtin)$", "", name)
            family = kind.startswith(("lockstep_factor", "setpoint_age"))
            if k == kind or (family and k.startswith(kind)):
                n = _n_of(name, f)
                pts.append((n, f["value"], f["pass"], f["target"]))
                if k != "lockstep_factor_huge":
                    targets.add((f["target"], n if "builtin" in k or "packed" in k else None))
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("agents N")
        good = [(n, v, ok) for n, v, ok, _ in pts if isinstance(v, (int, float))]
        good.sort()
        if good:
            ax.plot([g[0] for g in good], [g[1] for g in good], "-", color="0.6")
            for n, v, ok in good:
                ax.plot(n, v, "o", color="tab:green" if ok else "tab:red")
                ax.annotate(
                    f"{v:.3g}", (n, v), textcoords="offset points", xytext=(4, 4), fontsize=7
                )
        if kind == "lockstep_peak_rss_gb":  # PSS: shared pages counted once
            pss = sorted(
                (_n_of(k, f), f["peak_pss_gb"])
                for k, f in figs.items()
                if f.get("kind") == kind and f.get("peak_pss_gb") is not None
            )
            if pss:
                ax.plot(*zip(*pss, strict=True), "s--", mfc="none", color="0.4", label="PSS sum")
                ax.legend(fontsize=7, loc="upper left")
        if kind == "lockstep_factor":
            for name, f in figs.items():
                if f.get("kind") == "lockstep_factor_builtin" and f["value"] is not None:
                    ax.annotate(
                        "built-in packed (target 25x)",
                        (_n_of(name, f), f["value"]),
                        textcoords="offset points",
                        xytext=(6, -10),
                        fontsize=7,
                    )
        bad = [n for n, v, _, _ in pts if not isinstance(v, (int, float))]
        for k, n in enumerate(bad):
            ax.annotate(
                f"N={n}: no figure (did not complete)",
                (0.03, 0.92 - 0.07 * k),
                xycoords="axes fraction",
                color="tab:red",
                fontsize=8,
            )
        for tgt, n_only in sorted(targets, key=str):
            val = float(tgt.split()[-1])
            if n_only is not None:  # the built-in mission's own target
                ax.plot([n_only - 5, n_only + 5], [val, val], "--", color="tab:blue")
            else:
                ax.axhline(val, ls="--", color="tab:blue", lw=1)
        if kind == "lockstep_factor" and good:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    ref = metrics.get("reference", {})
    fig.suptitle(
        f"tiltswarm scale ({metrics.get('updated', '')}); reference: Python loop "
        f"{ref.get('python_loop_ms')} ms, UDP RTT {ref.get('udp_rtt_us')} us, zenoh RTT "
        f"{ref.get('zenoh_rtt_us')} us; dashed: target; green pass, red fail",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


# ---------------------------------------------------------------- main
def _summarize(metrics: dict) -> None:
    metrics["summary"] = {
        name: {"value": f["value"], "target": f["target"], "pass": f["pass"], "part": pt}
        for pt in PARTS
        if pt in metrics
        for name, f in metrics[pt]["figures"].items()
    }


def _run_key(r: dict):
    return r.get("mission", r.get("agents"))


def merge_part(old: dict | None, new: dict) -> dict:
    """A part's new results over its stored ones: figures and runs of the sizes measured now
    replace the stored ones, those of other sizes stay (each figure keeps the reference of
    the run that produced it)."""
    if not old:
        return new
    out = dict(new)
    out["figures"] = {**old.get("figures", {}), **new["figures"]}
    if "runs" in new or "runs" in old:
        keys = {_run_key(r) for r in new.get("runs", [])}
        kept = [r for r in old.get("runs", []) if _run_key(r) not in keys]
        out["runs"] = kept + new.get("runs", [])
    return out


def _stored_ref(part: dict, figs: dict, tag: str) -> dict:
    """The reference of the run that made the stored figures of ``tag`` (a size)."""
    for name, f in figs.items():
        if name.endswith(f"_{tag}") and "reference" in f:
            return f["reference"]
    return part["reference"]


def refigure() -> int:
    doc = read_result(NAME)
    if doc is None:
        print("no stored results")
        return 1
    metrics = doc["metrics"]
    for part in ("gs", "realtime", "lockstep"):
        if part not in metrics:
            continue
        m = metrics[part]
        old = m.get("figures", {})

        figs = {}
        with contextlib.redirect_stdout(io.StringIO()):
            for r in m["runs"]:
                if part == "lockstep":
                    tag = "builtin" if r["mission"] == "builtin" else f"n{r['agents']}"
                    figs.update(lockstep_figures(r, _stored_ref(m, old, tag)))
                else:
                    n = r["agents"]
                    fn = part_gs if part == "gs" else part_realtime
                    figs.update(fn([n], None, _stored_ref(m, old, f"n{n}"), {n: r})["figures"])
        m["figures"] = figs
        for name, f in figs.items():
            print(_fmt(name, f))
    _summarize(metrics)
    path = write_result(NAME, metrics, doc.get("params"))
    png = plot(metrics, RESULTS / f"{NAME}.png")
    print(f"wrote {path}" + (f" and {png}" if png else ""))
    return 0


def code_version() -> dict:
    """The commit measured and whether the work tree differed from it (other people's
    uncommitted changes are measured too)."""
    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            [
                "git",
                "-C",
                str(root),
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                ".",
                ":!bench",
            ],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.split("\n")
        return {
            "commit": commit or None,
            "modified_outside_bench": sorted(x[3:] for x in dirty if x.strip()),
        }
    except (OSError, subprocess.SubprocessError):
        return {"commit": None}


def _counts(spec: str) -> list:
    """``--counts``: sizes (``24``), ``builtin``, and for lockstep ``SIZE@K``: K vehicles a
    process (``builtin@1``: one a process)."""
    return [c if (c == "builtin" or "@" in c) else int(c) for c in spec.split(",") if c]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", default=",".join(PARTS), help=f"of {','.join(PARTS)}")
    ap.add_argument("--counts", help="swarm sizes of the parts run (lockstep: 'builtin' too)")
    ap.add_argument("--quick", action="store_true", help="fewer, smaller, shorter runs")
    ap.add_argument("--flight", type=float, help="realtime formation flight [s] (default 10)")
    ap.add_argument("--lockstep-flight", type=float, help="lockstep formation flight [s] (12)")
    ap.add_argument("--window", type=float, help="vehicle CPU window [s wall] (12)")
    ap.add_argument(
        "--limit",
        type=float,
        help="wall-time limit of each lockstep run [s] (default 600, 900 above 30 agents)",
    )
    ap.add_argument(
        "--refigure",
        action="store_true",
        help="measure nothing: rebuild the figures of the stored gs, realtime and lockstep "
        "runs (with their own reference) after a change of targets or figures",
    )
    args = ap.parse_args(argv)
    if args.refigure:
        return refigure()
    parts = [p for p in args.parts.split(",") if p]
    bad = sorted(set(parts) - set(PARTS))
    if bad:
        ap.error(f"unknown part {bad[0]!r}")
    flight = args.flight or (6.0 if args.quick else 10.0)
    ls_flight = args.lockstep_flight or (6.0 if args.quick else 12.0)
    window = args.window or (5.0 if args.quick else 12.0)

    print("machine reference ...", flush=True)
    ref = machine_reference()
    ref["utc"] = utc()
    ref["loadavg_1m"] = round(os.getloadavg()[0], 2)  # others' work on this shared machine
    print(
        f"  Python loop 1e6 (best of 5) {ref['python_loop_ms']} ms; UDP RTT p50 "
        f"{ref['udp_rtt_us']} us; zenoh put-get p50 {ref['zenoh_rtt_us']} us",
        flush=True,
    )
    ref["code"] = code_version()
    old = read_result(NAME) or {}
    metrics = dict(old.get("metrics", {}))
    params = dict(old.get("params", {}))
    cache: dict[int, dict] = {}
    for part in parts:
        counts = (
            _counts(args.counts)
            if args.counts
            else (QUICK_COUNTS if args.quick else DEFAULT_COUNTS).get(part, [])
        )
        if part == "lockstep" and args.counts is None and args.quick:
            counts = QUICK_COUNTS["lockstep"]
        print(f"part {part} {counts if counts else ''} ...", flush=True)
        t0, others = time.monotonic(), OthersCpu()
        if part == "gs":
            res = part_gs([c for c in counts if "builtin" not in str(c)], flight, ref, cache)
            p = {"counts": counts, "flight_s": flight}
        elif part == "realtime":
            runs = [c for c in counts if "builtin" not in str(c)]
            res = part_realtime(runs, flight, ref, cache)
            p = {"counts": counts, "flight_s": flight}
        elif part == "vehicle":
            res = part_vehicle(window, ref)
            p = {"window_s": window}
        elif part == "lockstep":
            res = part_lockstep(counts, ls_flight, args.limit, ref)
            p = {"counts": counts, "flight_s": ls_flight, "limit_s": args.limit}
        else:
            res = part_launch([int(c) for c in counts if isinstance(c, int)], ref)
            p = {"counts": counts}
        p["quick"] = args.quick
        res["utc"] = utc()
        res["bench_wall_s"] = round(time.monotonic() - t0, 1)
        res["reference"] = ref
        res["loadavg_1m_end"] = round(os.getloadavg()[0], 2)
        res["others_cpu_cores"] = others.cores()
        print(f"  (the rest of the machine used {res['others_cpu_cores']} cores meanwhile)")
        metrics[part] = merge_part(metrics.get(part), res)
        params[part] = p
        for name, f in res["figures"].items():
            print(_fmt(name, f), flush=True)
        metrics["reference"] = ref
        metrics["updated"] = utc()
        _summarize(metrics)
        path = write_result(NAME, metrics, params)  # after each part: a crash keeps the rest
    png = plot(metrics, RESULTS / f"{NAME}.png")
    print(f"wrote {path}" + (f" and {png}" if png else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
