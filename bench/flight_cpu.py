"""Where a flight's CPU goes: every process of ``tiltswarm up``, and by part within them.

Runs ``tiltswarm up MISSION --clock lockstep --quiet --no-figures`` (the built-in mission
without ``--mission``), samples the user and system CPU of ``up`` and every process it starts
from /proc every 0.1 s (the last sample of each process is its total), and divides by the
vehicle-steps flown (one 400 Hz physics step of one vehicle: the sum over the vehicle logs of
their last time, times ``SIM_RATE_HZ``). With ``--py-spy RAW`` (a ``py-spy record --gil
--nonblocking --subprocesses -r 100 -f raw`` profile of the same command, taken apart) it also
splits each side's CPU by part: the profile's shares, scaled to the /proc totals. ``--gil``
samples only the thread holding the interpreter lock, that is running Python: without it
py-spy counts a thread that waits in ``select``, or is runnable but not running, as busy (a
``sendto`` is preempted by the process it wakes, which under lockstep is at once). Samples whose
innermost frame still waits or sends are left out and reported apart; the /proc system time is
what the system calls cost.

    python3 bench/flight_cpu.py [--mission M.toml] [--vehicles-per-process K] [--py-spy RAW]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import machine_reference, proc_tree, write_result

CLK_TCK = os.sysconf("SC_CLK_TCK")
#: Innermost frames that wait, or send and are preempted by the receiver they wake.
IDLE = (
    r"select",
    r"sleep",
    r"wait \(threading",
    r"_wait_for_tstate_lock",
    r"^Thread\.run ",
    r"MarkerTracker\.collect \(tiltswarm/lockstep\.py:15[45]\)",
)
SENDS = (r"_send_datagram", r"sendto", r"_sendto")


def _any(*patterns: str) -> str:
    return "|".join(patterns)


START = _any(r"_find_and_load", r"<frozen importlib", r"jit\.py", r"sitl/warm", r"_sitl_configs")
VEHICLE_PARTS = [
    ("start-up (imports, numba, kernels, parse, open)", _any(START, r"SitlVehicle\.__init__")),
    (
        "physics, sensors, SMC, allocation (compiled or plain)",
        _any(r"sitl/(physics|sensors|fused)\.py", r"onboard/(smc|allocation|flight_controller)"),
    ),
    ("battery, wind", r"sitl/battery.py|sitl/wind.py"),
    ("commander", r"onboard/commander.py"),
    ("MCAP log", r"tiltswarm/flightlog.py|mcap/|orjson|zstandard"),
    ("MAVLink framing (pymavlink and ours)", r"pymavlink/|MavLink\.(pack|_decode|_take|_frame)"),
    ("MAVLink server (telemetry, commands)", r"onboard/mavlink_server.py"),
    ("sockets", r"tiltswarm/mavlink.py"),
    ("lockstep protocol, host loop", _any(r"tiltswarm/lockstep", r"sitl/(lockstep_vehicle|host)")),
    ("3D scene records", r"tiltswarm/viewer.py"),
    ("the vehicle's tick (sitl/process.py)", r"sitl/process.py"),
]
STATION_PARTS = [
    ("start-up, design gate", _any(START, r"design/", r"analysis/(loci|uncertainty)")),
    ("MAVLink framing (pymavlink and ours)", r"pymavlink/|MavLink\.(pack|_decode|_take|_frame)"),
    ("vehicle links", r"runtime/vehicle_link.py|tiltswarm/mavlink.py"),
    ("laws", r"runtime/node.py|analysis/formation_law.py|shard_nodes.py"),
    ("supervisor", r"runtime/supervisor.py"),
    ("3D scene", r"view/scene.py|tiltswarm/viewer.py"),
    ("MCAP log", r"tiltswarm/flightlog.py|mcap/|orjson|zstandard"),
    ("coordinator (intake, record, tick)", r"coordinator"),
    ("shard (report, vehicles, tick)", r"shard"),
    ("zenoh", r"zenoh"),
    ("lockstep driver", r"runtime/drivers.py|tiltswarm/lockstep.py"),
    ("summary, figures, exit", r"summary.py|view/"),
]


def run(argv: list[str]) -> tuple[float, dict]:
    """Run ``argv``; (wall s, {pid: (cmdline, user s, system s)}) of it and its descendants."""
    t0 = time.monotonic()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL)
    seen: dict[int, tuple[str, float, float]] = {}
    while proc.poll() is None:
        for pid in proc_tree(proc.pid):
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fl = f.read().rsplit(")", 1)[1].split()
                with open(f"/proc/{pid}/cmdline") as f:
                    cl = f.read().replace("\0", " ").strip()
            except OSError:
                continue
            old = seen.get(pid)
            seen[pid] = (
                cl or (old[0] if old else ""),
                int(fl[11]) / CLK_TCK,
                int(fl[12]) / CLK_TCK,
            )
        time.sleep(0.1)
    return time.monotonic() - t0, seen


def vehicle_steps(log_dir: Path) -> float:
    from tiltswarm.flightlog import read_flight_log

    total = 0.0
    for p in sorted(log_dir.glob("vehicle*.mcap")):
        log = read_flight_log(p)
        total += log.last_time_s * float(log.metadata.get("sim_rate_hz", 400))
    return total


def split(raw: Path) -> dict:
    """Samples by side (vehicle, station) and part, and the left-out ones (module doc)."""
    parts = {"vehicle": collections.Counter(), "station": collections.Counter()}
    left = {"waiting": collections.Counter(), "sending": collections.Counter()}
    for line in raw.read_text().splitlines():
        m = re.match(r"^(.*) (\d+)$", line)
        if not m:
            continue
        stack, n = m.group(1).split(";"), int(m.group(2))
        procs = [f for f in stack if f.startswith("process ")]
        frames = [f for f in stack if not f.startswith("process ")]
        side = "vehicle" if procs and " sitl " in procs[-1] else "station"
        if not frames or any(re.search(x, frames[-1]) for x in IDLE):
            left["waiting"][side] += n
            continue
        if any(re.search(x, frames[-1]) for x in SENDS):
            left["sending"][side] += n
            continue
        rules = VEHICLE_PARTS if side == "vehicle" else STATION_PARTS
        name = "other"
        if any(re.search(rules[0][1], f) for f in frames):
            name = rules[0][0]
        else:
            for f in reversed(frames):
                hit = next((c for c, rx in rules if re.search(rx, f)), None)
                if hit:
                    name = hit
                    break
        parts[side][name] += n
    return {"parts": parts, "left": left}


def main(argv: list[str] | None = None) -> int:
    from sitl.launch import tiltswarm_argv

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mission", help="mission file (default: the built-in mission)")
    ap.add_argument("--vehicles-per-process", type=int)
    ap.add_argument("--py-spy", type=Path, metavar="RAW", help="a py-spy raw profile to split by")
    ap.add_argument("--tag", default="builtin", help="name of the result in the JSON")
    args = ap.parse_args(argv)
    ref = machine_reference()
    with tempfile.TemporaryDirectory() as tmp:
        log, summary = Path(tmp) / "logs", Path(tmp) / "summary.json"
        cmd = [*tiltswarm_argv(), "up", *([args.mission] if args.mission else [])]
        cmd += ["--clock", "lockstep", "--quiet", "--no-figures", "--log", str(log)]
        cmd += ["--summary-json", str(summary)]
        if args.vehicles_per_process:
            cmd += ["--vehicles-per-process", str(args.vehicles_per_process)]
        wall, procs = run(cmd)
        steps = vehicle_steps(log)
        factor = json.loads(summary.read_text())["clock"]["achieved_median"]
    cpu = {"vehicle": [0.0, 0.0], "station": [0.0, 0.0]}
    n_vehicle_procs = 0
    for cl, user, system in procs.values():
        side = "vehicle" if " sitl " in f" {cl} " else "station"
        n_vehicle_procs += side == "vehicle"
        cpu[side][0] += user
        cpu[side][1] += system
    out = {
        "wall_s": round(wall, 2),
        "achieved_factor": factor,
        "vehicle_steps": steps,
        "vehicle_processes": n_vehicle_procs,
    }
    print(
        f"{' '.join(cmd[1:])}\n  wall {wall:.1f} s, lockstep {factor}x, {steps:,.0f} vehicle-steps"
    )
    for side, (user, system) in cpu.items():
        us = 1e6 * (user + system) / steps
        out[f"{side}_cpu_s"] = round(user + system, 2)
        out[f"{side}_system_s"] = round(system, 2)
        out[f"{side}_us_per_vehicle_step"] = round(us, 1)
        cpu_s = user + system
        print(f"  {side}: {cpu_s:.1f} s of CPU ({system:.1f} system) = {us:.1f} us a vehicle-step")
    if args.py_spy is not None:
        sp = split(args.py_spy)
        for side in ("vehicle", "station"):
            total = sum(sp["parts"][side].values())
            rows = {}
            print(f"\n  {side} by part (py-spy shares of the running samples, of the /proc CPU):")
            print("  | part | share | us a vehicle-step |\n  |---|---|---|")
            for name, n in sp["parts"][side].most_common():
                us = 1e6 * out[f"{side}_cpu_s"] * n / total / steps
                rows[name] = round(us, 1)
                print(f"  | {name} | {100 * n / total:.1f} % | {us:.1f} |")
            out[f"{side}_parts_us"] = rows
            out[f"{side}_samples_left_out"] = {k: v[side] for k, v in sp["left"].items()}
    path = write_result(f"flight_cpu_{args.tag}", out, {"argv": cmd[1:], "reference": ref})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
