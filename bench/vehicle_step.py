"""Cost of one physics + onboard step of one vehicle, and the real-time factor at 400 Hz.

Flies the spiral with sensor noise on (the default vehicle), with the flight controller
ticking every physics step, and times ``VehicleSim.step`` over whole seconds of simulation.
The median of several repeats is reported; physics alone and flight software alone are
timed the same way for the breakdown.

    python bench/vehicle_step.py [--seconds 20] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_result
from sitl.trajectories import Spiral
from sitl.vehicle import VehicleSim


def _time_steps(seconds: float) -> tuple[float, float, float]:
    """Microseconds per step: whole step, physics only, flight software only."""
    traj = Spiral()
    sim = VehicleSim()
    sim.hover_at(*traj.start)
    n = round(seconds * sim.physics.rate_hz)
    step = sim.step
    fc, ph = sim.fc, sim.physics
    t0 = time.perf_counter()
    for i in range(n):
        if i % 8 == 0:  # a new spiral setpoint every 20 ms, as a ground station would send
            fc.set_setpoint(traj(ph.time_s))
        step()
    whole = (time.perf_counter() - t0) / n * 1e6
    cmd, est = sim.command, sim.estimate
    t0 = time.perf_counter()
    for _ in range(n):
        ph.step(cmd.rotor_speed_rad_s, cmd.tilt_rad)
    physics = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(n):
        fc.update(est)
    onboard = (time.perf_counter() - t0) / n * 1e6
    return whole, physics, onboard


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    runs = [_time_steps(args.seconds) for _ in range(args.repeats)]
    whole = statistics.median(r[0] for r in runs)
    physics = statistics.median(r[1] for r in runs)
    onboard = statistics.median(r[2] for r in runs)
    rate_hz = 400
    metrics = {
        "us_per_step": round(whole, 2),
        "realtime_factor": round(1e6 / (whole * rate_hz), 1),
        "us_per_physics_step": round(physics, 2),
        "us_per_onboard_step": round(onboard, 2),
        "us_per_step_min": round(min(r[0] for r in runs), 2),
        "us_per_step_max": round(max(r[0] for r in runs), 2),
    }
    path = write_result(
        "vehicle_step",
        metrics,
        {"rate_hz": rate_hz, "seconds": args.seconds, "repeats": args.repeats},
    )
    print(
        f"physics + onboard step: {whole:.2f} us  ->  {metrics['realtime_factor']}x real time "
        f"at {rate_hz} Hz (one core)"
    )
    print(f"  physics alone {physics:.2f} us, flight software alone {onboard:.2f} us")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
