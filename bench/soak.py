"""Chaos soak: one realtime ``tiltswarm up`` of a generated ring, with faults drawn from a seed
and injected while it flies, then the invariants a flight stack must keep.

    python3 bench/soak.py --minutes M --agents N --seed S [--log DIR] [--out FILE]

What it injects, one fault at a time (each followed by time to recover, so every outcome is
the fault's), drawn from the seed:

* ``kill``: ``kill -9`` of a vehicle process (at most a quarter of the swarm over the run);
* ``vehicle_stop``: SIGSTOP of a vehicle for 0.1-0.2 s (shorter than the 0.3 s heartbeat
  window, less two telemetry periods: no loss allowed) or 0.5-2 s (a real silence: a loss,
  then re-admission). Pauses between the two are left out: whether their silence passes the
  window depends on the vehicle's telemetry phase, not on the station;
* ``mavlink_blackout``: a vehicle's MAVLink link dark for 0.1-0.2 s or 0.5-2 s (the mission's
  simulated radio, ``[links.agent.N] blackouts``), the same two classes;
* ``zenoh_blackout``: every zenoh link dark for 0.2-2 s (``[links.zenoh] blackouts``): the
  nodes leave each other out, nobody is lost;
* ``burners``: 1-2 CPU-bound processes for 2-6 s;
* ``station_stop``: SIGSTOP of the ``up`` process (the ground station) for 0.1-1 s.

Then, from the run's summary and its MCAP logs, one line per violation of:

1. every real loss (kill, long pause, long blackout) is detected within the heartbeat window
   plus one control period of the last message heard, the station's own reported pauses in
   between left out (plus the two periods a pause must exceed to be one, ``STALL_PERIODS``);
2. no agent is lost for anything else (a station pause, a short vehicle pause or blackout, a
   zenoh blackout, the burners);
3. every agent whose real loss ends (a pause, a blackout) is re-admitted;
4. every vehicle still running ends on the ground and disarmed;
5. every log is readable, and complete but for the killed vehicles' (cut short by the kill);
6. the summary agrees with the logs (``tiltswarm report``: the same losses and phases);
7. no process is left behind.

Prints the schedule, the figures and the violations; writes ``bench/results/soak.json``
(``--out``). Exits 1 if any invariant was violated.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import tomli_w

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_result
from ground_station.generate import pinned_for, ring_mission
from ground_station.runtime.drivers import STALL_PERIODS
from ground_station.runtime.up import VEHICLE_NICE
from sitl.launch import tiltswarm_argv

WINDOW_S = 0.3  # 10 Hz heartbeats, 3 missed
PERIOD_S = 0.02
SHORT = (0.1, 0.2)  # a pause or blackout shorter than the window, two periods to spare
LONG = (0.5, 2.0)
#: faults start this long into the formation and end this long before the mission does [s]
WARMUP_S, COOLDOWN_S = 12.0, 8.0
#: after each fault's end, the next waits this long (re-admission takes a window of health,
#: then the formation re-forms) [s]
RECOVER_S = (4.0, 7.0)
KINDS = {  # kind: weight
    "vehicle_stop": 3,
    "mavlink_blackout": 3,
    "station_stop": 3,
    "zenoh_blackout": 1,
    "burners": 1,
    "kill": 1,
}
#: a loss pairs with a fault whose start lies within this of its last-heard time [s]
PAIR_TOL_S = 0.5
#: re-admission within this of the fault's end [s]
REJOIN_S = 6.0


@dataclass
class Fault:
    kind: str
    t_s: float  # mission time it starts
    duration_s: float = 0.0
    agent: int | None = None
    count: int = 0  # burners
    t_wall: float | None = None  # when the soak injected it (wall, monotonic)
    t_mission_s: float | None = None  # ... and the mission time it mapped to
    notes: list[str] = field(default_factory=list)

    @property
    def real_loss(self) -> bool:
        """It silences one vehicle for longer than the window."""
        if self.kind == "kill":
            return True
        return self.kind in ("vehicle_stop", "mavlink_blackout") and self.duration_s >= LONG[0]


def schedule(minutes: float, agents: int, seed: int) -> tuple[list[Fault], float]:
    """The faults of a run, in mission time, and the mission's duration."""
    rng = random.Random(seed)
    duration = WARMUP_S + minutes * 60.0
    kills_left = max(1, agents // 4)
    alive = list(range(1, agents + 1))
    faults: list[Fault] = []
    t = WARMUP_S
    kinds, weights = zip(*KINDS.items(), strict=True)
    while True:
        kind = rng.choices(kinds, weights)[0]
        if kind == "kill" and (not kills_left or len(alive) <= 3):
            kind = "vehicle_stop"
        f = Fault(kind, round(t, 2))
        if kind in ("vehicle_stop", "mavlink_blackout"):
            lo, hi = SHORT if rng.random() < 0.4 else LONG
            f.duration_s = round(rng.uniform(lo, hi), 3)
            f.agent = rng.choice(alive)
        elif kind == "kill":
            f.agent = rng.choice(alive)
            alive.remove(f.agent)
            kills_left -= 1
        elif kind == "zenoh_blackout":
            f.duration_s = round(rng.uniform(0.2, 2.0), 3)
        elif kind == "burners":
            f.duration_s = round(rng.uniform(2.0, 6.0), 3)
            f.count = rng.choice((1, 2))
        elif kind == "station_stop":
            f.duration_s = round(rng.uniform(0.1, 1.0), 3)
        end = t + f.duration_s
        if end > duration - COOLDOWN_S:
            break
        faults.append(f)
        t = end + rng.uniform(*RECOVER_S)
    return faults, duration + 10.0  # and time to land the last of it


def mission_doc(agents: int, duration_s: float, faults: list[Fault]) -> dict:
    doc = ring_mission(agents, duration_s, pinned_for(agents), formations=2, name="chaos soak")
    # a battery for the whole soak: the SITL's 3300 mAh reaches its 15 % landing after about
    # 700 s of flight (a 30-minute soak's first run landed every vehicle at mission time 670 s)
    cap = SIM_BAT_CAP_MAH * max(1.0, (duration_s + BATTERY_MARGIN_S) / BATTERY_FLIGHT_S)
    for a in doc["agents"]:
        a["params"] = {**a.get("params", {}), "SIM_BAT_CAP": math.ceil(cap)}
    doc["health"] = {**doc.get("health", {}), "heartbeat_rate_hz": 10.0, "missed_heartbeats": 3}
    links: dict = {}
    for f in faults:
        if f.kind == "mavlink_blackout":
            spec = links.setdefault("agent", {}).setdefault(str(f.agent), {"blackouts": []})
            spec["blackouts"].append([f.t_s, f.duration_s])
        elif f.kind == "zenoh_blackout":
            links.setdefault("zenoh", {"blackouts": []})["blackouts"].append([f.t_s, f.duration_s])
    if links:
        doc["links"] = links
    return doc


#: The SITL's battery and how long it flies a ring (to the 15 % landing), and the margin a
#: soak's battery leaves beyond the flight (take-off, landing) [mAh, s].
SIM_BAT_CAP_MAH = 3300.0
BATTERY_FLIGHT_S = 600.0
BATTERY_MARGIN_S = 180.0


class MissionClock:
    """Mission time as ``up``'s plain output says it: each ``[t  12.34 s]`` line read, with
    the wall time it was read; between lines, wall time on from the last."""

    LINE = re.compile(r"^\[t\s+(-?[0-9.]+) s\]")

    def __init__(self, stream, echo) -> None:
        self.pairs: list[tuple[float, float]] = []
        self.lines: list[str] = []
        self._echo = echo
        self._cv = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            now = time.monotonic()
            line = line.rstrip("\n")
            with self._cv:
                self.lines.append(line)
                m = self.LINE.match(line)
                if m:
                    self.pairs.append((now, float(m.group(1))))
                self._cv.notify_all()
            self._echo(line)

    def now(self) -> float | None:
        with self._cv:
            if not self.pairs:
                return None
            wall, t = self.pairs[-1]
        return t + (time.monotonic() - wall)

    def wait_until(self, t_mission: float, alive) -> bool:
        """Block until mission time ``t_mission``; False if ``alive()`` goes false first."""
        while alive():
            now = self.now()
            if now is not None and now >= t_mission:
                return True
            left = 0.05 if now is None else min(0.05, max(0.001, t_mission - now))
            time.sleep(left)
        return False

    def at(self, wall: float) -> float | None:
        """Mission time at wall time ``wall``, once the run is over: interpolated between the
        lines read before and after it (the station's clock may run slower than the wall
        clock: it follows the slowest vehicle heard, and a vehicle resumed after a pause is
        behind), at 1x past the last line."""
        with self._cv:
            pairs = list(self.pairs)
        before = [(w, t) for w, t in pairs if w <= wall]
        after = [(w, t) for w, t in pairs if w > wall]
        if not before:
            return None
        w0, t0 = before[-1]
        if not after:
            return t0 + (wall - w0)
        w1, t1 = after[0]
        return t0 + (t1 - t0) * (wall - w0) / (w1 - w0)

    def join(self) -> None:
        self._thread.join(30)


def _pids(log_dir: Path, what: str) -> dict[int, int]:
    """``tiltswarm sitl`` processes of this run: sysid -> pid (``what == "sitl"``), or any
    process whose command line names the log folder (``what == "any"``)."""
    out = {}
    key = str(log_dir).encode()
    mine = _ancestors()  # this soak and what started it (a shell, timeout) name the folder too
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            argv = Path(f"/proc/{d}/cmdline").read_bytes().split(b"\0")
            state = Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state == "Z" or int(d) in mine or not any(key in a for a in argv):
            continue
        if what == "any":
            out[int(d)] = int(d)
        elif b"sitl" in argv and b"--sysid" in argv:
            out[int(argv[argv.index(b"--sysid") + 1])] = int(d)
    return out


def _ancestors() -> set[int]:
    """This process and its parents, up to init."""
    out, pid = set(), os.getpid()
    while pid > 1 and pid not in out:
        out.add(pid)
        try:
            pid = int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            break
    return out


def _burn() -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def inject(f: Fault, up: subprocess.Popen, vehicles: dict[int, int]) -> None:
    """Carry fault ``f`` out now (the blackouts are the mission's own: nothing to do)."""
    if f.kind == "kill":
        os.kill(vehicles[f.agent], signal.SIGKILL)
    elif f.kind in ("vehicle_stop", "station_stop"):
        pid = up.pid if f.kind == "station_stop" else vehicles[f.agent]
        t0 = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(f.duration_s)  # the fault's length, not a wait for an outcome
        finally:
            os.kill(pid, signal.SIGCONT)
        f.notes.append(f"stopped {1e3 * (time.monotonic() - t0):.0f} ms")
    elif f.kind == "burners":
        procs = [_burn() for _ in range(f.count)]
        try:
            time.sleep(f.duration_s)
        finally:
            for p in procs:
                p.kill()
                p.wait(10)


def _deaf_s(spans, t0: float, t1: float) -> float:
    """The station's reported pauses (``[t_start, ms]``) overlapping [t0, t1]."""
    total = 0.0
    for ts, ms in spans:
        if ts is None:
            continue
        total += max(0.0, min(ts + ms / 1e3, t1) - max(ts, t0))
    return total


def check(faults: list[Fault], summary: dict, doc: dict, killed: set[int], left: dict) -> tuple:
    """The invariants (module doc): violations (text lines) and figures."""
    bad: list[str] = []
    losses = list(summary.get("losses", []))
    spans = summary.get("clock", {}).get("station_stall_spans", [])
    paired: set[int] = set()
    latencies = []
    for f in faults:
        if f.t_mission_s is None:
            bad.append(f"{f.kind} at t {f.t_s:.2f} s was never injected (the mission ended)")
            continue
        if f.agent is None:
            continue
        t0, t1 = f.t_mission_s, f.t_mission_s + f.duration_s
        mine = [
            i
            for i, x in enumerate(losses)
            if x["agent"] == f.agent
            and i not in paired
            and t0 - PAIR_TOL_S <= x["t_last_heard_s"] <= t1 + PAIR_TOL_S
        ]
        if not f.real_loss:
            continue
        if not mine:
            bad.append(f"real loss not detected: {f.kind} of agent {f.agent} at t {t0:.2f} s")
            continue
        i = mine[0]
        paired.add(i)
        x = losses[i]
        lat = x["t_detected_s"] - x["t_last_heard_s"]
        deaf = _deaf_s(spans, x["t_last_heard_s"], x["t_detected_s"])
        allowed = WINDOW_S + PERIOD_S + STALL_PERIODS * PERIOD_S + deaf + 1e-3
        latencies.append(
            {"kind": f.kind, "agent": f.agent, "latency_s": round(lat, 4), "deaf_s": round(deaf, 4)}
        )
        if lat > allowed:
            bad.append(
                f"late detection: agent {f.agent} ({f.kind} at t {t0:.2f} s) detected "
                f"{lat:.3f} s after last heard (allowed {allowed:.3f} s with "
                f"{deaf:.3f} s of station pauses)"
            )
        if f.kind != "kill":
            back = x.get("t_rejoined_s")
            if back is None or back > t1 + REJOIN_S:
                bad.append(
                    f"not re-admitted: agent {f.agent} ({f.kind} {t0:.2f}-{t1:.2f} s), "
                    f"rejoined {back}"
                )
    for i, x in enumerate(losses):
        if i not in paired:
            bad.append(
                f"false loss: agent {x['agent']} at t {x['t_detected_s']:.2f} s ({x['reason']})"
            )
    # 4. on the ground and disarmed
    for a, v in sorted(doc.get("vehicles", {}).items(), key=lambda kv: int(kv[0])):
        if int(a) in killed:
            continue
        modes = [e.get("mode") for e in v.get("events", []) if e.get("mode")]
        if not modes or modes[-1] != "DISARMED":
            bad.append(f"vehicle {a} did not end disarmed (last mode {modes[-1:]})")
        if v.get("touchdown", {}).get("airborne_at_end", True):
            bad.append(f"vehicle {a} did not end on the ground")
    # 5. logs
    for lg in doc.get("logs", []):
        name = lg["file"]
        m = re.match(r"vehicle(\d+)\.mcap", name)
        if not lg["messages"]:
            bad.append(f"{name}: no message readable")
        if not lg["complete"] and not (m and int(m.group(1)) in killed):
            bad.append(f"{name}: cut short ({lg['problem']})")
    # 6. the summary and the logs
    want = sorted((x["agent"], round(x["t_detected_s"], 2)) for x in losses)
    got = sorted((x["agent"], round(x["t_detected_s"], 2)) for x in doc.get("losses") or [])
    if want != got:
        bad.append(f"summary and logs disagree on the losses: {want} vs {got}")
    names = [p["name"] for p in summary.get("phases", [])]
    rnames = [p["name"] for p in doc.get("phases") or []]
    if names != rnames:
        bad.append(f"summary and logs disagree on the phases: {names} vs {rnames}")
    # 7. processes
    for pid in left:
        bad.append(f"process {pid} left behind: {Path(f'/proc/{pid}/cmdline').read_bytes()!r}")
    stalls = summary.get("station_stalls", [])
    figures = {
        "faults": {k: sum(f.kind == k for f in faults) for k in KINDS},
        "real_losses": sum(f.real_loss for f in faults),
        "real_losses_detected": len(latencies),
        "detect_latency_s": {
            "median": _q(latencies, 0.5),
            "max": max((x["latency_s"] for x in latencies), default=None),
        },
        "false_losses": len(losses) - len(paired),
        "losses": len(losses),
        "stalls_over_window": len(stalls),
        "stall_max_ms": summary.get("clock", {}).get("station_stall_max_ms"),
        "stall_count": summary.get("clock", {}).get("station_stall_count"),
        "station_late_max_ms": summary.get("clock", {}).get("station_late_max_ms"),
        "achieved_clock_min": summary.get("clock", {}).get("achieved_min"),
        "completed": summary.get("completed"),
    }
    return bad, figures, latencies


def _q(rows, q):
    v = sorted(x["latency_s"] for x in rows)
    if not v:
        return None
    return v[min(len(v) - 1, math.floor(q * len(v)))]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--agents", type=int, default=6)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--log", type=Path, help="log folder (default: a temporary one)")
    ap.add_argument("--out", type=Path, help="result JSON (default bench/results/soak.json)")
    ap.add_argument("--verbose", action="store_true", help="echo up's output")
    args = ap.parse_args(argv)
    faults, duration = schedule(args.minutes, args.agents, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        log = (args.log or Path(tmp) / "logs").resolve()
        log.parent.mkdir(parents=True, exist_ok=True)
        return run(args, faults, duration, log, Path(tmp))


def run(args, faults: list[Fault], duration: float, log: Path, tmp: Path) -> int:
    from ground_station.view.report import build_report, read_logs

    print(
        f"soak: {args.agents} agents, {args.minutes:g} min, seed {args.seed}: {len(faults)} faults"
    )
    for f in faults:
        what = f"agent {f.agent} " if f.agent else ""
        print(f"  t {f.t_s:8.2f} s  {f.kind:<17}{what}{f.duration_s:g} s")
    mission = tmp / "soak.toml"
    mission.write_text(tomli_w.dumps(mission_doc(args.agents, duration - 10.0, faults)))
    summary_path = tmp / "summary.json"
    # one vehicle a process: a SIGSTOP or a kill of the soak is one vehicle's
    argv = [*tiltswarm_argv(), "up", str(mission), "--log", str(log), "--vehicles-per-process", "1"]
    argv += ["--summary-json", str(summary_path), "--no-figures"]
    t_start = time.monotonic()
    up = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    echo = print if args.verbose else (lambda s: None)
    clock = MissionClock(up.stdout, echo)
    killed: set[int] = set()
    try:
        vehicles: dict[int, int] = {}
        for f in faults:
            if not clock.wait_until(f.t_s, lambda: up.poll() is None):
                break
            if f.kind in ("kill", "vehicle_stop") and f.agent not in vehicles:
                vehicles.update(_pids(log, "sitl"))
            f.t_wall, f.t_mission_s = time.monotonic(), clock.now()
            inject(f, up, vehicles)
            if f.kind == "kill":
                killed.add(f.agent)
        rc = up.wait(duration * 3 + 300)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(30)
        clock.join()
    for f in faults:  # the mission time of each injection, now that the lines after it are in
        if f.t_wall is not None:
            # a link blackout is the mission file's own, at its mission time exactly
            link = f.kind in ("mavlink_blackout", "zenoh_blackout")
            f.t_mission_s = f.t_s if link else clock.at(f.t_wall)
    wall = time.monotonic() - t_start
    if rc != 0:
        print("\n".join(clock.lines[-30:]))
        print(f"VIOLATION: tiltswarm up exited {rc}")
        return 1
    left = {}
    deadline = time.monotonic() + 10.0
    while (left := _pids(log, "any")) and time.monotonic() < deadline:
        time.sleep(0.1)  # exiting children: wait on their going, with a deadline
    summary = json.loads(summary_path.read_text())
    doc = build_report(read_logs(log))
    bad, figures, latencies = check(faults, summary, doc, killed, left)
    if not summary.get("completed"):
        bad.append(f"mission not completed: {summary.get('failure')}")
    figures["wall_s"] = round(wall, 1)
    for name, v in figures.items():
        print(f"{name}: {v}")
    for line in bad:
        print(f"VIOLATION: {line}")
    print(f"{len(bad)} violation(s)")
    metrics = {**figures, "violations": bad, "latencies": latencies}
    params = {
        "minutes": args.minutes,
        "agents": args.agents,
        "seed": args.seed,
        "vehicle_nice": VEHICLE_NICE,
        "faults": [asdict(f) for f in faults],
    }
    if args.out is None:
        print(f"written: {write_result('soak', metrics, params)}")
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"bench": "soak", "metrics": metrics, "params": params}))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
