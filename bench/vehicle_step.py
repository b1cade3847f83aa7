"""Cost of one physics + onboard step of one vehicle, compiled and plain, and the real-time
factor at 400 Hz, raw and normalised to a reference machine.

Flies the spiral with sensor noise on (the default vehicle), with the flight controller
ticking every physics step, and times ``VehicleSim.step`` over whole seconds of simulation:
compiled (``jit=True``, one compiled call a step, :mod:`sitl.fused`) and plain Python
(``jit=False``: the same kernels run by the interpreter, the reference). A new spiral
setpoint reaches the flight controller every 8 steps (20 ms, as a ground station sends them);
the spiral itself is evaluated before the timed loop (it is the ground station's work). The
compiled ``VehicleSim.steps(8)`` between setpoints (n steps in one call) is timed too. The
median of several repeats is reported (and the best, which a busy machine distorts least, as
the reference loop is a best of 5); physics alone and flight software alone are timed the
same way for the breakdown.

The normalised real-time factor is the raw factor times ``python_loop_ms / 100``
(``bench._common.python_loop_ms``, measured in the same run): the factor on a machine whose
reference loop takes 100 ms, so that figures of different days and machines compare.

    python bench/vehicle_step.py [--seconds 20] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import python_loop_ms, write_result
from sitl.fused import CONTROL, PHYSICS
from sitl.trajectories import Spiral
from sitl.vehicle import VehicleSim
from tiltswarm import jit as flight_jit

RATE_HZ = 400
SETPOINT_EVERY = 8  # steps: 20 ms at 400 Hz
REFERENCE_LOOP_MS = 100.0


def _vehicle(jit: bool, seconds: float):
    traj = Spiral()
    sim = VehicleSim(jit=jit)
    sim.hover_at(*traj.start)
    n = round(seconds * sim.physics.rate_hz)
    n -= n % SETPOINT_EVERY
    dt = sim.physics.dt
    setpoints = [traj(i * dt) for i in range(0, n, SETPOINT_EVERY)]
    return sim, n, setpoints


def _time_steps(jit: bool, seconds: float) -> tuple[float, float, float]:
    """Microseconds per step: whole step, physics only, flight software only."""
    sim, n, setpoints = _vehicle(jit, seconds)
    step, set_setpoint = sim.step, sim.fc.set_setpoint
    t0 = time.perf_counter()
    for sp in setpoints:
        set_setpoint(sp)
        for _ in range(SETPOINT_EVERY):
            step()
    whole = (time.perf_counter() - t0) / n * 1e6
    ph, fc, f = sim.physics, sim.fc, sim.fused
    if f is not None:
        run = f.run
        t0 = time.perf_counter()
        for _ in range(n):
            run(PHYSICS)
        physics = (time.perf_counter() - t0) / n * 1e6
        t0 = time.perf_counter()
        for _ in range(n):
            run(CONTROL)
        onboard = (time.perf_counter() - t0) / n * 1e6
        return whole, physics, onboard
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


def _time_batched(seconds: float) -> float:
    """Microseconds per step of the compiled ``VehicleSim.steps(8)`` between setpoints."""
    sim, n, setpoints = _vehicle(True, seconds)
    steps, set_setpoint = sim.steps, sim.fc.set_setpoint
    t0 = time.perf_counter()
    for sp in setpoints:
        set_setpoint(sp)
        steps(SETPOINT_EVERY)
    return (time.perf_counter() - t0) / n * 1e6


def _factor(us: float) -> float:
    return 1e6 / (us * RATE_HZ)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    if not flight_jit.available():
        print("numba is not installed: nothing compiled to measure", file=sys.stderr)
        return 1
    flight_jit.warm()
    loop_ms = python_loop_ms()
    norm = loop_ms / REFERENCE_LOOP_MS
    med = statistics.median
    results = {}
    for name, on in (("compiled", True), ("plain", False)):
        runs = [_time_steps(on, args.seconds) for _ in range(args.repeats)]
        results[name] = {
            "us_per_step": round(med(r[0] for r in runs), 3),
            "us_per_step_min": round(min(r[0] for r in runs), 3),
            "us_per_step_max": round(max(r[0] for r in runs), 3),
            "us_per_physics_step": round(med(r[1] for r in runs), 3),
            "us_per_onboard_step": round(med(r[2] for r in runs), 3),
        }
        r = results[name]
        r["realtime_factor"] = round(_factor(r["us_per_step"]), 1)
        r["realtime_factor_normalised"] = round(r["realtime_factor"] * norm, 1)
        # best of the repeats, as the reference loop is: what a busy machine distorts least
        r["realtime_factor_normalised_best"] = round(_factor(r["us_per_step_min"]) * norm, 1)
    batched = med(_time_batched(args.seconds) for _ in range(args.repeats))
    c, p = results["compiled"], results["plain"]
    metrics = {
        "us_per_step": c["us_per_step"],
        "realtime_factor": c["realtime_factor"],
        "realtime_factor_normalised": c["realtime_factor_normalised"],
        "python_loop_ms": round(loop_ms, 1),
        "normalised_to_python_loop_ms": REFERENCE_LOOP_MS,
        "compiled": c,
        "plain": p,
        "speedup": round(p["us_per_step"] / c["us_per_step"], 1),
        "compiled_steps8_us_per_step": round(batched, 3),
        "compiled_steps8_realtime_factor": round(_factor(batched), 1),
        "compiled_steps8_realtime_factor_normalised": round(_factor(batched) * norm, 1),
    }
    path = write_result(
        "vehicle_step",
        metrics,
        {
            "rate_hz": RATE_HZ,
            "seconds": args.seconds,
            "repeats": args.repeats,
            "setpoint_every_steps": SETPOINT_EVERY,
            "normalised": "raw factor x python_loop_ms / 100: the factor on a machine whose "
            "reference loop (bench._common.python_loop_ms) takes 100 ms",
        },
    )
    print(f"Python loop reference: {loop_ms:.1f} ms (normalised figures: x {norm:.3f})")
    for name, r in (("compiled", c), ("plain Python", p)):
        print(
            f"{name:>13}: {r['us_per_step']:.2f} us a physics + onboard step -> "
            f"{r['realtime_factor']}x real time at {RATE_HZ} Hz (one core), "
            f"{r['realtime_factor_normalised']}x normalised; physics alone "
            f"{r['us_per_physics_step']:.2f} us, flight software alone "
            f"{r['us_per_onboard_step']:.2f} us; best of {args.repeats}: "
            f"{r['us_per_step_min']:.2f} us, {r['realtime_factor_normalised_best']}x normalised"
        )
    print(
        f"     compiled, steps(8) between setpoints: {batched:.2f} us a step -> "
        f"{metrics['compiled_steps8_realtime_factor']}x, "
        f"{metrics['compiled_steps8_realtime_factor_normalised']}x normalised"
    )
    print(
        f"compiled / plain: {metrics['speedup']}x faster; normalised = raw x python_loop_ms / "
        f"{REFERENCE_LOOP_MS:.0f} (a machine whose reference loop takes 100 ms)"
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
