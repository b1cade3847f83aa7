"""What a wake-up costs on this machine: the same work done back to back and after a sleep.

A realtime vehicle wakes 50 times a second (``sitl/process.py``, ``WAKE_PERIOD_S``), steps its
simulation 8 times and sends one telemetry datagram; a realtime ground station wakes two to
four times a period. On a virtual machine an idle vCPU halts, and the work after a sleep runs
with cold caches: this script measures by how much, so the vehicle's and the station's CPU
figures (``bench/scale.py``) can be read against the machine they were taken on.

For each sleep before the work (0 = back to back, then 1, 5 and 20 ms) it times, per call:
one UDP ``sendto`` on loopback (to a socket of this process, drained between calls), one pipe
``write``, and 8 steps of one vehicle's simulation and flight software (``sitl.vehicle``, as a
realtime vehicle does per wake-up). Medians over ``--reps`` calls.

    python3 bench/wake_cost.py [--reps 200]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_result
from sitl.vehicle import VehicleSim

SLEEPS_MS = (0, 1, 5, 20)
STEPS_PER_WAKE = 8


def _drain(sock: socket.socket, fd: int) -> None:
    try:
        while True:
            sock.recv(2048, socket.MSG_DONTWAIT)
    except BlockingIOError:
        pass
    with contextlib.suppress(BlockingIOError):
        os.read(fd, 65536)


def measure(reps: int) -> dict:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    addr = rx.getsockname()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    pr, pw = os.pipe()
    os.set_blocking(pr, False)
    data = b"\xfd" + bytes(119)  # about a telemetry datagram
    sim = VehicleSim()
    sim.hover_at(0.0, 0.0, -2.0)
    step = sim.step

    def steps():
        for _ in range(STEPS_PER_WAKE):
            step()

    ops = {
        "udp_sendto_us": lambda: tx.sendto(data, addr),
        "pipe_write_us": lambda: os.write(pw, data),
        "vehicle_8_steps_us": steps,
    }
    out: dict[str, dict[str, float]] = {name: {} for name in ops}
    for sleep_ms in SLEEPS_MS:
        for name, op in ops.items():
            times = []
            for _ in range(reps):
                if sleep_ms:
                    time.sleep(sleep_ms / 1e3)
                t0 = time.perf_counter()
                op()
                times.append((time.perf_counter() - t0) * 1e6)
                _drain(rx, pr)
            out[name][f"after_{sleep_ms}ms"] = round(statistics.median(times), 2)
    rx.close()
    tx.close()
    os.close(pr)
    os.close(pw)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=200, help="calls per operation and sleep")
    args = ap.parse_args(argv)
    res = measure(args.reps)
    print(f"{'median per call [us]':<22}" + "".join(f"{f'after {s} ms':>14}" for s in SLEEPS_MS))
    for name, row in res.items():
        print(f"{name:<22}" + "".join(f"{row[f'after_{s}ms']:>14.1f}" for s in SLEEPS_MS))
    ratios = {name: round(row["after_20ms"] / row["after_0ms"], 2) for name, row in res.items()}
    print("after 20 ms / back to back: " + ", ".join(f"{k} x{v}" for k, v in ratios.items()))
    path = write_result(
        "wake_cost",
        {**res, "ratio_20ms_to_back_to_back": ratios},
        {"reps": args.reps, "sleeps_ms": list(SLEEPS_MS), "steps_per_wake": STEPS_PER_WAKE},
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
