"""One mission over several ground-station processes (issue 14): the built-in mission and a
generated 24-agent one with K = 1, 2, 3 shard processes, realtime and lockstep.

Each run is ``tiltswarm up [MISSION] --gs-processes K --clock realtime|lockstep --no-figures
--quiet --summary-json``: with K = 1 the coordinator and the one shard share ``up``'s process,
with K > 1 the coordinator stays in ``up`` and each shard is a ``tiltswarm gs --agents ...``
process on the same zenoh session's peers. Figures of each run:

* ``setpoint_age_ms`` p50 / p99: vehicle receive time - the telemetry stamp the setpoint
  answers (``age_ms`` of every vehicle log's ``/vehicle/setpoint_rx``, from 1 s after its first
  setpoint): the median over agents of each agent's p50, the worst agent's p99;
* ``gs_cpu_pct_per_agent``: CPU of every ground-station process (``up`` itself, its vehicles
  left out, and the shard processes; /proc, all threads) per wall second of the formation
  flight (from ``up``'s ``stage: formation`` line to its ``stage: land``), per agent, % of one
  core;
* ``lockstep_factor``: the summary's ``clock.achieved_median`` (simulated seconds per wall
  second) under lockstep; the realtime runs give their achieved factor too.

Before the runs it measures the machine reference of ``bench/_common.py`` (a fixed Python loop,
a UDP round trip, a zenoh put-get), written beside the figures. The three-host part
(``--parts hosts``: a cut-off host's detection, the re-formation without it, its re-admission
after the restore, the re-formation with it; mission times from the coordinator's summary)
runs the three-host scenario of ``tests/test_hosts.py`` (network namespaces, root only) and
reads the figures it prints.

Writes ``bench/results/distributed.json``.

    python3 bench/distributed.py [--parts shards,hosts] [--counts builtin,24] [--ks 1,2,3]
                                 [--clocks realtime,lockstep] [--flight S]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import tomli_w

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import cpu_s, machine_reference, proc_tree, read_result, write_result
from bench.scale import setpoint_stats
from ground_station.generate import pinned_for, ring_mission
from ground_station.mission import default_mission
from sitl.launch import tiltswarm_argv


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def gs_pids(root: int) -> list[int]:
    """``up`` itself and its ``tiltswarm gs`` children (its vehicles left out)."""
    return [p for p in proc_tree(root) if p == root or " gs " in _cmdline(p)]


class GsCpu:
    """CPU seconds of the ground-station processes of an ``up`` over its formation flight:
    a snapshot when its plain progress says ``stage: formation`` and one at ``stage: land``
    (the processes' CPU from /proc, all threads)."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.marks: dict[str, tuple[float, float]] = {}

    def mark(self, name: str) -> None:
        total = 0.0
        for p in gs_pids(self.pid):
            with contextlib.suppress(OSError):
                total += cpu_s(p)
        self.marks[name] = (time.monotonic(), total)

    def busy(self) -> tuple[float, float] | None:
        """(wall seconds, CPU seconds) from the formation's start to the landing."""
        if "formation" not in self.marks or "land" not in self.marks:
            return None
        (w0, c0), (w1, c1) = self.marks["formation"], self.marks["land"]
        return w1 - w0, c1 - c0


def run_one(which: str, k: int, clock: str, flight_s: float, tmp: Path) -> dict:
    run = tmp / f"{which}_k{k}_{clock}"
    run.mkdir(parents=True)
    argv = [*tiltswarm_argv(), "up", "--clock", clock, "--gs-processes", str(k)]
    # (no --quiet: the plain progress marks the formation flight for the CPU figure)
    argv += ["--no-figures", "--summary-json", str(run / "s.json")]
    argv += ["--log", str(run / "logs")]
    if which == "builtin":
        sysids = list(default_mission().sysids)
    else:
        n = int(which)
        doc = ring_mission(n, flight_s, pinned_for(n), formations=2)
        doc["health"]["connect_timeout_s"] = 120.0
        (run / "m.toml").write_text(tomli_w.dumps(doc))
        argv.append(str(run / "m.toml"))
        sysids = list(range(1, n + 1))
    t0 = time.monotonic()
    with open(run / "up.out", "w") as out:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        cpu = GsCpu(proc.pid)
        for line in proc.stdout:  # the plain progress of a pipe: one line an event
            out.write(line)
            for stage in ("formation", "land"):
                if f"] stage: {stage}" in line and stage not in cpu.marks:
                    cpu.mark(stage)
        proc.wait()
        busy = cpu.busy()
    wall = time.monotonic() - t0
    res = {"mission": which, "agents": len(sysids), "k": k, "clock": clock}
    res["wall_s"] = round(wall, 1)
    try:
        s = json.loads((run / "s.json").read_text())
    except (OSError, ValueError):
        tail = (run / "up.out").read_text(errors="replace").strip().splitlines()[-3:]
        res.update(completed=False, failure=" / ".join(tail))
        return res
    res["completed"] = bool(s.get("completed"))
    res["failure"] = s.get("failure")
    res["achieved_factor_median"] = s["clock"].get("achieved_median")
    if clock == "lockstep":
        res["lockstep_factor"] = s["clock"].get("achieved_median")
    if busy is not None:
        span, cpu_total = busy
        res["gs_cpu_pct_of_one_core"] = round(100.0 * cpu_total / span, 2)
        res["gs_cpu_pct_per_agent"] = round(100.0 * cpu_total / span / len(sysids), 3)
    sp = setpoint_stats(run / "logs", sysids)
    if sp["p99"]:
        res["setpoint_age_ms"] = {
            "p50_median": round(statistics.median(sp["p50"].values()), 2),
            "p99_worst": round(max(sp["p99"].values()), 2),
            "p99_median": round(statistics.median(sp["p99"].values()), 2),
        }
    if sp["rates"]:
        res["setpoint_rate_worst_hz"] = round(min(sp["rates"].values()), 2)
    return res


def part_shards(counts, ks, clocks, flight_s) -> list[dict]:
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for which in counts:
            for clock in clocks:
                for k in ks:
                    r = run_one(which, k, clock, flight_s, Path(tmp))
                    runs.append(r)
                    print(_line(r), flush=True)
    return runs


def _line(r: dict) -> str:
    age = r.get("setpoint_age_ms", {})
    nan = float("nan")
    parts = [
        f"{r['mission']:>7} K={r['k']} {r['clock']:<8}",
        "completed" if r.get("completed") else f"NOT completed ({r.get('failure')})",
        f"age p50 {age.get('p50_median', nan):.1f} / p99 {age.get('p99_worst', nan):.1f} ms",
        f"gs {r.get('gs_cpu_pct_per_agent', float('nan')):.2f} %/agent",
        f"factor {r.get('achieved_factor_median') or float('nan'):.2f}x",
        f"wall {r['wall_s']:.0f} s",
    ]
    return " | ".join(parts)


def part_hosts() -> dict:
    """The three-host run of ``tests/test_hosts.py`` (network namespaces, one router, two
    vehicles and a shard a host, the coordinator on host 1; host 3 cut off mid-formation and
    restored): its measured line, parsed."""
    import re

    argv = [sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider"]
    argv += ["tests/test_hosts.py", "-k", "host_cut_off_is_lost", "-m", "slow"]
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(argv, capture_output=True, text=True, cwd=root, timeout=900)
    line = next((ln for ln in r.stdout.splitlines() if "A: detected" in ln), None)
    if line is None:
        return {"completed": False, "why": (r.stdout + r.stderr).strip().splitlines()[-3:]}
    num = r"([\d.]+) s"
    detect = [float(x) for x in re.findall(r"\d: " + num, line.split(";")[0])]
    out = {
        "completed": r.returncode == 0,
        "detect_latency_s": detect,
        "reform_without_s": float(re.search(r"without 5, 6 settled " + num, line).group(1)),
        "cut_s": float(re.search(r"link restored after " + num, line).group(1)),
        "readmit_after_detection_s": [
            float(x) for x in re.findall(r"\d: " + num, line.split("rejoined")[1].split(";")[0])
        ],
        "reform_with_s": float(re.search(r"the six settled " + num, line).group(1)),
        "line": line.strip(),
    }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--parts", default="shards,hosts")
    ap.add_argument("--counts", default="builtin,24")
    ap.add_argument("--ks", default="1,2,3")
    ap.add_argument("--clocks", default="realtime,lockstep")
    ap.add_argument("--flight", type=float, default=20.0, help="generated missions' flight [s]")
    args = ap.parse_args(argv)
    parts = args.parts.split(",")
    old = (read_result("distributed") or {}).get("metrics", {})
    ref = machine_reference()
    print(f"reference: {ref}", flush=True)
    metrics = dict(old)
    metrics["reference"] = ref
    if "shards" in parts:
        metrics["runs"] = part_shards(
            args.counts.split(","),
            [int(k) for k in args.ks.split(",")],
            args.clocks.split(","),
            args.flight,
        )
    if "hosts" in parts:
        metrics["hosts"] = part_hosts()
        print(f"hosts: {metrics['hosts']}", flush=True)
    path = write_result("distributed", metrics, vars(args))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
