"""Lockstep determinism under CPU load: the same seed must give the same logs, to the byte.

Repeats the determinism scenarios ``--reps`` times (default 10), each repetition with CPU
burners running, and compares every log of every repetition with the first one's - byte for
byte, and message for message when the bytes differ (to say where):

* ``single``: one ``tiltswarm sitl --clock lockstep --seed 7`` flown by the scripted lockstep
  ground station of the determinism test (``tests/lockstep_gcs.py``: arm, take off, an offboard
  ramp, land; 900 steps), one log ``vehicle1.mcap``;
* ``swarm:<mission>``: ``tiltswarm up MISSION --clock lockstep`` (six vehicles, the ground
  station's nodes over zenoh, the supervisor), every log: ``gs.mcap`` and ``vehicle<N>.mcap``.
  By default ``tests/missions/short_impaired.toml`` (every link impairment at once, the swarm
  determinism test's mission) and ``tests/missions/link_drop_and_kill.toml`` (a 3 s blackout,
  the supervisor's exclusion and re-admission, a ``kill -9``: the killed vehicle's cut log too).

The load varies between repetitions (``LOADS``, in turn): ``os.cpu_count()`` busy loops as
the test runs them, twice as many, and as many again that burn and sleep for random spans
(5-200 ms, seeded by the repetition) so the scheduler's pattern changes within a run.

Prints one line per run and the figures; writes ``bench/results/lockstep_stress.json``:
repetitions, identical runs per scenario, the first difference of any run that differs, wall
time per run.

    python bench/lockstep_stress.py [--reps 10] [--scenarios single,swarm] [--missions A,B]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_result
from ground_station.mission import load_mission
from sitl.launch import tiltswarm_argv
from tiltswarm.flightlog import log_difference, read_flight_log

ROOT = Path(__file__).resolve().parents[1]

MISSIONS = (
    ROOT / "tests" / "missions" / "short_impaired.toml",
    ROOT / "tests" / "missions" / "link_drop_and_kill.toml",
)
#: Load of repetition k: LOADS[k % len(LOADS)] = (busy loops per core, bursty).
LOADS = ((1, False), (2, False), (1, True))

# the burners stop by themselves when this script is gone (however it ended)
_BUSY = """
import os
parent = os.getppid()
while os.getppid() == parent:
    for _ in range(100_000):
        pass
"""
_BURSTY = """
import os, random, sys, time
r = random.Random(int(sys.argv[1]))
parent = os.getppid()
while os.getppid() == parent:
    t = time.monotonic() + r.uniform(0.005, 0.2)
    while time.monotonic() < t:
        pass
    time.sleep(r.uniform(0.005, 0.2))
"""


class Burners:
    """``per_core * os.cpu_count()`` CPU burners (busy, or bursty seeded by ``seed``)."""

    def __init__(self, per_core: int, bursty: bool, seed: int) -> None:
        n = per_core * (os.cpu_count() or 2)
        self.describe = f"{n} {'bursty' if bursty else 'busy'} loops"
        self.procs = [
            subprocess.Popen([sys.executable, "-c", _BURSTY if bursty else _BUSY, str(seed + i)])
            for i in range(n)
        ]

    def __enter__(self) -> Burners:
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.kill()
        for p in self.procs:
            p.wait()


@dataclass
class Run:
    scenario: str
    rep: int
    load: str
    wall_s: float
    logs: dict[str, Path]
    messages: int = 0
    bytes: int = 0
    differences: dict[str, str] = field(default_factory=dict)  # log name -> first difference
    problem: str = ""  # the run itself failed (a dead participant, a non-zero exit, ...)

    @property
    def identical(self) -> bool:
        return not self.problem and not self.differences


def run_single(out: Path, rep: int) -> dict[str, Path]:
    from tests.lockstep_gcs import fly_scripted_vehicle

    log, result = fly_scripted_vehicle(out)
    if result["dead"]:
        raise RuntimeError(f"clock declared dead: {result['dead']} ({result['events']})")
    return {log.name: log}


def run_swarm(mission: Path, out: Path) -> dict[str, Path]:
    log, summary = out / "logs", out / "summary.json"
    argv = [*tiltswarm_argv(), "up", str(mission), "--clock", "lockstep", "--no-figures"]
    argv += ["--log", str(log), "--summary-json", str(summary)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError(f"tiltswarm up exited {r.returncode}: {r.stderr[-500:]}")
    s = json.loads(summary.read_text())
    killed = sorted(f"vehicle/{f.agent}" for f in load_mission(mission).faults if f.kind == "kill")
    if s.get("clock_dead") != killed:  # the clock gives up on the killed vehicles, only them
        raise RuntimeError(f"clock declared dead: {s.get('clock_dead')} (killed: {killed})")
    if not s.get("completed"):
        raise RuntimeError(f"mission not completed: {s.get('failure')}")
    for out_file in sorted(log.glob("vehicle*.out")):  # a wall-clock timeout taken on the way
        text = out_file.read_text(errors="replace")
        if "Traceback" in text or "no marker" in text or "no clock grant" in text:
            raise RuntimeError(f"{out_file.name}: {text.strip().splitlines()[-1]}")
    gs_events = read_flight_log(log / "gs.mcap").topic("/gs/events")
    late = [m.data["text"] for m in gs_events if m.data["kind"] == "warning"]
    if late:
        raise RuntimeError(f"gs.mcap: {late[0]}")
    return {p.name: p for p in sorted(log.glob("*.mcap"))}


def compare(run: Run, first: Run) -> None:
    """Every log of ``run`` against the same log of ``first``."""
    for name in sorted(set(first.logs) | set(run.logs)):
        if name not in run.logs or name not in first.logs:
            run.differences[name] = "missing in one of the runs"
            continue
        diff = log_difference(first.logs[name], run.logs[name])
        if diff is not None:
            run.differences[name] = diff


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=10, help="repetitions of each scenario")
    ap.add_argument("--scenarios", default="single,swarm", help="single, swarm or both")
    ap.add_argument(
        "--missions",
        default=",".join(str(m.relative_to(ROOT)) for m in MISSIONS),
        help="missions of the swarm scenario",
    )
    ap.add_argument("--keep", type=Path, help="keep the logs in this folder")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # clean up the burners on the way
    if args.reps < 2:
        ap.error("--reps must be at least 2 (every repetition is compared with the first)")
    kinds = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    scenarios: list[str] = []
    for k in kinds:
        if k == "single":
            scenarios.append("single")
        elif k == "swarm":
            scenarios += [f"swarm:{m.strip()}" for m in args.missions.split(",") if m.strip()]
        else:
            ap.error(f"--scenarios: {k!r} is not single or swarm")
    tmp = None if args.keep else tempfile.TemporaryDirectory(prefix="lockstep-stress-")
    base = args.keep if args.keep else Path(tmp.name)
    runs: dict[str, list[Run]] = {s: [] for s in scenarios}
    t_start = time.monotonic()
    try:
        for rep in range(args.reps):
            per_core, bursty = LOADS[rep % len(LOADS)]
            for sc in scenarios:
                out = base / sc.replace("/", "_").replace(":", "-") / f"rep{rep:02d}"
                out.mkdir(parents=True, exist_ok=True)
                with Burners(per_core, bursty, seed=1000 * rep) as load:
                    t0 = time.monotonic()
                    run = Run(sc, rep, load.describe, 0.0, {})
                    try:
                        if sc == "single":
                            run.logs = run_single(out, rep)
                        else:
                            run.logs = run_swarm(ROOT / sc.split(":", 1)[1], out)
                    except Exception as exc:  # reported, and the run counts as not identical
                        run.problem = f"{type(exc).__name__}: {exc}"
                    run.wall_s = time.monotonic() - t0
                run.messages = sum(len(read_flight_log(p).messages) for p in run.logs.values())
                run.bytes = sum(p.stat().st_size for p in run.logs.values())
                if runs[sc] and not run.problem:
                    compare(run, runs[sc][0])
                runs[sc].append(run)
                verdict = (
                    "reference"
                    if rep == 0 and not run.problem
                    else ("identical" if run.identical else "DIFFERENT")
                )
                print(
                    f"{sc:<45} rep {rep:2d} {run.load:<18} {run.wall_s:6.1f} s wall  "
                    f"{len(run.logs)} logs {run.messages:7d} messages  {verdict}",
                    flush=True,
                )
                for name, d in run.differences.items():
                    print(f"    {name}: {d[:300]}", flush=True)
                if run.problem:
                    print(f"    {run.problem}", flush=True)
    finally:
        if tmp is not None:
            tmp.cleanup()
    total_s = time.monotonic() - t_start
    metrics: dict = {"total_wall_s": round(total_s, 1), "scenarios": {}}
    all_ok = True
    print()
    for sc, rs in runs.items():
        ok = rs[0].problem == "" and all(r.identical for r in rs[1:])
        all_ok &= ok
        same = sum(r.identical for r in rs[1:])
        walls = [r.wall_s for r in rs]
        metrics["scenarios"][sc] = {
            "repetitions": len(rs),
            "identical_to_first": same,
            "compared": len(rs) - 1,
            "logs_per_run": len(rs[0].logs),
            "messages_per_run": rs[0].messages,
            "bytes_per_run": rs[0].bytes,
            "wall_s_median": round(statistics.median(walls), 1),
            "wall_s_max": round(max(walls), 1),
            "loads": [r.load for r in rs],
            "differences": {str(r.rep): r.differences for r in rs if r.differences},
            "problems": {str(r.rep): r.problem for r in rs if r.problem},
        }
        print(
            f"{sc}: {len(rs)} runs, {same} of {len(rs) - 1} identical to the first "
            f"({len(rs[0].logs)} logs, {rs[0].messages} messages each), "
            f"{statistics.median(walls):.1f} s wall median"
        )
    print(f"total {total_s / 60:.1f} min wall; {'ALL IDENTICAL' if all_ok else 'DIFFERENCES'}")
    metrics["all_identical"] = all_ok
    params = {"reps": args.reps, "scenarios": scenarios, "loads": [list(x) for x in LOADS]}
    path = write_result("lockstep_stress", metrics, params)
    print(f"wrote {path}")
    return 0 if all_ok else 1


if __name__ == "__main__":
    sys.exit(main())
