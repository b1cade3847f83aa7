"""Ground-station cost and latency in realtime, on real ``tiltswarm sitl`` processes.

For each swarm size N (a ring graph with chords, agent 1 pinned, a circle formation; the
ground station runs in this process through ``ground_station.runtime.up.up``):

* ``latency_ms`` end to end: a vehicle's telemetry timestamp to that vehicle receiving the
  setpoint computed from it (the ground station stamps each setpoint with the telemetry time;
  the vehicle logs receive time - stamp in ``/vehicle/setpoint_rx``), p50 / p99 / max over
  the formation flight, all vehicles;
* ``processing_ms``: inside the ground station, telemetry datagram arrival to setpoint sent;
* ``gs_cpu_pct_per_agent``: CPU time of this process (the ground station alone: the vehicles
  are other processes) per wall second of formation flight, per agent, in % of one core;
* ``control_rate_hz``: setpoints each vehicle received per second of formation flight
  (median and worst vehicle); N holds 50 Hz when the worst vehicle gets >= 49 Hz.

    python bench/ground_station.py [--counts 6,12,18] [--flight 10]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import resource
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_result
from ground_station.generate import pinned_for, ring_mission
from ground_station.mission import parse_mission
from tiltswarm.flightlog import read_flight_log


def run(n: int, flight_s: float) -> dict:
    from ground_station.runtime import shard as shard_mod
    from ground_station.runtime.station import Stage
    from ground_station.runtime.up import up

    mission = parse_mission(ring_mission(n, flight_s, pinned_for(n)), f"ring{n}")
    cpu = {}
    orig = shard_mod.Shard._set_stage

    def timed_stage(self, stage, why=""):  # CPU of this process over the formation flight
        if stage is Stage.FORMATION:
            cpu["t0"] = resource.getrusage(resource.RUSAGE_SELF)
            cpu["w0"] = self.now_s
        elif "t0" in cpu and "t1" not in cpu:
            cpu["t1"] = resource.getrusage(resource.RUSAGE_SELF)
            cpu["w1"] = self.now_s
        orig(self, stage, why)

    shard_mod.Shard._set_stage = timed_stage
    captured = {}
    orig_close = shard_mod.Shard.close

    def keep(self):
        captured["processing_s"] = list(self.processing_s)
        captured["t0_s"] = self.t0_s
        orig_close(self)

    shard_mod.Shard.close = keep
    try:
        with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()):
            res = up(mission, "realtime", Path(tmp), seed=0)
            ages, rates = [], []
            t0 = captured["t0_s"]
            missing = [a for a in mission.sysids if not (res.log_dir / f"vehicle{a}.mcap").exists()]
            if missing or not res.summary["completed"]:
                raise RuntimeError(
                    f"N = {n}: the flight did not complete ({res.summary.get('failure')}); "
                    f"no log of vehicles {missing}"
                )
            for a in mission.sysids:
                log = read_flight_log(res.log_dir / f"vehicle{a}.mcap", {"/vehicle/setpoint_rx"})
                rx = [m for m in log.messages if m.time_s >= t0 + 1.0]  # vehicle clock ~ ours
                ages += [m.data["age_ms"] for m in rx]
                if len(rx) > 1:
                    rates.append((len(rx) - 1) / (rx[-1].time_s - rx[0].time_s))
    finally:
        shard_mod.Shard._set_stage = orig
        shard_mod.Shard.close = orig_close
    u0, u1 = cpu["t0"], cpu["t1"]
    busy = (u1.ru_utime - u0.ru_utime) + (u1.ru_stime - u0.ru_stime)
    wall = cpu["w1"] - cpu["w0"]
    proc = np.array(captured["processing_s"]) * 1e3
    ages = np.array(ages)
    return {
        "agents": n,
        "completed": res.summary["completed"],
        "latency_ms": {
            "p50": float(np.percentile(ages, 50)),
            "p99": float(np.percentile(ages, 99)),
            "max": float(ages.max()),
        },
        "processing_ms": {
            "p50": float(np.percentile(proc, 50)),
            "p99": float(np.percentile(proc, 99)),
            "max": float(proc.max()),
        },
        "gs_cpu_pct_per_agent": 100.0 * busy / wall / n,
        "gs_cpu_pct_of_one_core": 100.0 * busy / wall,
        "control_rate_hz": {"median": statistics.median(rates), "worst": min(rates)},
        "holds_50hz": min(rates) >= 49.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--counts", default="6,12,18")
    ap.add_argument("--flight", type=float, default=10.0, help="formation flight [s]")
    args = ap.parse_args()
    runs = []
    for n in (int(x) for x in args.counts.split(",")):
        r = run(n, args.flight)
        runs.append(r)
        print(
            f"N = {n:2d}: latency p50 {r['latency_ms']['p50']:.1f} / p99 "
            f"{r['latency_ms']['p99']:.1f} / max {r['latency_ms']['max']:.1f} ms; ground "
            f"station {r['processing_ms']['p50']:.2f} / {r['processing_ms']['p99']:.2f} / "
            f"{r['processing_ms']['max']:.2f} ms; CPU {r['gs_cpu_pct_per_agent']:.2f} % of a "
            f"core per agent; rate {r['control_rate_hz']['worst']:.1f} Hz worst "
            f"({'holds' if r['holds_50hz'] else 'misses'} 50 Hz)",
            flush=True,
        )
    six = next((r for r in runs if r["agents"] == 6), runs[0])
    largest = max((r["agents"] for r in runs if r["holds_50hz"]), default=0)
    metrics = {
        "p50_ms": six["latency_ms"]["p50"],
        "p99_ms": six["latency_ms"]["p99"],
        "max_ms": six["latency_ms"]["max"],
        "gs_processing_p99_ms": six["processing_ms"]["p99"],
        "gs_cpu_pct_per_agent": six["gs_cpu_pct_per_agent"],
        "largest_swarm_at_50hz": largest,
        "runs": runs,
    }
    print(f"largest swarm holding 50 Hz (of {args.counts}): {largest}")
    print(f"wrote {write_result('ground_station', metrics, vars(args))}")


if __name__ == "__main__":
    main()
