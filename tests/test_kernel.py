"""The compiled vehicle step is the plain one: the same flight, sample for sample.

One flight script is flown three ways on the same seeds - the kernels as plain Python
(``jit=False``), compiled one call per step (``VehicleSim.step``), and compiled in batches
(``VehicleSim.steps``) - with sensor noise, gusts and turbulence, a setpoint step large enough
to saturate the allocator and the SMC's boundary layers, a frozen estimate, a stuck tilt servo
and a dead rotor. Every recorded sample must agree to 1e-9; in fact they agree exactly:
numba compiles without fastmath (no reassociation, no fused multiply-add), the C library's
sin, cos, atan2, asin, tan, exp and sqrt are the ones CPython calls, and ``math.hypot``, which
CPython computes its own way, is ported (``onboard.allocation._cpython_hypot``).
"""

from __future__ import annotations

import math
import random
import sys
import warnings

import numpy as np
import pytest

from onboard.allocation import _cpython_hypot, hypot
from onboard.params import CHANNELS, onboard_params
from onboard.setpoint import Setpoint6
from sitl.fused import CONTROL, ESTIMATE, PHYSICS
from sitl.params import sim_params
from sitl.vehicle import VehicleSim
from tiltswarm import jit
from tiltswarm.jit import entry, pick

pytestmark = pytest.mark.skipif(not jit.available(), reason="numba is not installed")

RATE_HZ = 400
DURATION_S = 60.0
WIND = {
    "SIM_WIND_N": 1.5,
    "SIM_WIND_E": -0.5,
    "SIM_WIND_GUST": 2.0,
    "SIM_WIND_GUST_T": 4.0,
    "SIM_WIND_TURB": 0.6,
    "SIM_WIND_SEED": 11,
}
GAINS = {"SMC_X_I": 4.0, "SMC_Y_I": 4.0, "SMC_X_IMAX": 0.05, "SMC_Y_IMAX": 0.05}  # clamps run
STEP_SP = Setpoint6(9.0, -7.0, -22.0, yaw_rad=2.5)  # from hover at (0, 0, -10): saturates
EVENTS = {  # step number -> what happens before it
    round(5.0 * RATE_HZ): "step",
    round(20.0 * RATE_HZ): "freeze",
    round(21.5 * RATE_HZ): "thaw",
    round(24.0 * RATE_HZ): "back",
    round(35.0 * RATE_HZ): "stuck",
    round(48.0 * RATE_HZ): "dead",
}


def _vehicle(jit_on: bool) -> VehicleSim:
    sim = VehicleSim(sim_params(**WIND), onboard=onboard_params(**GAINS), seed=5, jit=jit_on)
    sim.hover_at(0.0, 0.0, -10.0)
    return sim


def _event(sim: VehicleSim, what: str) -> None:
    ph = sim.physics
    if what == "step":
        sim.fc.set_setpoint(STEP_SP)
    elif what == "freeze":
        sim.sensors.frozen = sim.sensors.estimate(ph.time_s, ph._s)
    elif what == "thaw":
        sim.sensors.frozen = None
    elif what == "back":
        sim.fc.set_setpoint(Setpoint6(0.0, 0.0, -10.0))
    elif what == "stuck":
        ph.tilt_stuck[1] = True
    elif what == "dead":
        ph.rotor_dead[2] = True


def _sample(sim: VehicleSim) -> list[float]:
    """Everything a step leaves behind: true state, actuators, the estimate, the command with
    the SMC's and the allocator's reports, the integrals, the wind, the ground."""
    ph, cmd, est = sim.physics, sim.command, sim.estimate
    a, smc = cmd.allocation, cmd.smc
    return [
        ph.time_s,
        *ph._s,
        *ph.actuators.rotor_speed_rad_s,
        *ph.actuators.tilt_rad,
        *est,
        *cmd.rotor_speed_rad_s,
        *cmd.tilt_rad,
        a.lateral_scale,
        a.yaw_scale,
        a.tilt_torque_scale,
        float(a.clipped),
        *smc.wrench,
        *smc.sliding,
        *smc.accel_cmd,
        *smc.integral,
        *sim.fc.smc.integral,
        *ph._pm[9:12],
        float(ph.on_ground),
    ]


def _fly_per_step(jit_on: bool) -> np.ndarray:
    sim = _vehicle(jit_on)
    out = []
    for k in range(round(DURATION_S * RATE_HZ)):
        if k in EVENTS:
            _event(sim, EVENTS[k])
        sim.step()
        out.append(_sample(sim))
    return np.array(out)


def _fly_batched() -> np.ndarray:
    """The same script by ``VehicleSim.steps``, sampled every 250 ms."""
    sim = _vehicle(True)
    out = []
    marks = sorted({*EVENTS, *range(100, round(DURATION_S * RATE_HZ) + 1, 100)})
    at = 0
    for k in marks:
        sim.steps(k - at)
        at = k
        out.append((k, _sample(sim)))
        if k in EVENTS:
            _event(sim, EVENTS[k])
    return out


@pytest.fixture(scope="module")
def flights():
    jit.warm()
    return _fly_per_step(False), _fly_per_step(True)


def test_compiled_and_plain_fly_the_same_flight(flights):
    plain, compiled = flights
    assert plain.shape == compiled.shape
    assert np.isfinite(plain).all()
    diff = np.abs(plain - compiled).max()
    assert diff <= 1e-9, f"largest difference {diff}"
    assert np.array_equal(plain, compiled)  # and in fact bit for bit


def test_the_flight_visits_every_path(flights):
    plain, _ = flights
    n_state = 1 + 13 + 6 + 16 + 6
    scales = plain[:, n_state : n_state + 3]
    clipped = plain[:, n_state + 3]
    sliding = plain[:, n_state + 4 + 6 : n_state + 4 + 12]
    assert (scales < 1.0).any(), "the allocator's bisection never ran"
    assert clipped.any(), "no rotor was ever clipped"
    integral = plain[:, n_state + 4 + 18 : n_state + 4 + 21]
    p = onboard_params(**GAINS)
    bl = np.array([p[f"SMC_{c}_BL"] for c in CHANNELS])
    assert (np.abs(sliding) > bl).any(axis=0).all(), "some channel never left its boundary layer"
    assert (np.abs(integral[:, :2]) == 0.05).any(axis=0).all(), "an integral clamp never ran"
    wind_n = plain[:, -4]
    assert wind_n.std() > 0.1, "no gusts or turbulence"
    assert plain[-1, -1] == 1.0, "the vehicle with a dead rotor did not come down"


def test_batched_steps_fly_the_same_flight(flights):
    _, compiled = flights
    for k, sample in _fly_batched():
        assert np.array_equal(np.array(sample), compiled[k - 1]), f"differs after step {k}"


def test_the_fused_parts_called_one_by_one_fly_the_same_flight(flights):
    """The SITL process's sequence (``sitl.fused.FusedVehicle``'s docstring): the estimate,
    the control and the physics step as three calls."""
    _, compiled = flights
    sim = _vehicle(True)
    f = sim.fused
    assert sim.control_divisor == 1
    for k in range(round(DURATION_S * RATE_HZ)):
        if k in EVENTS:
            _event(sim, EVENTS[k])
        f.run(ESTIMATE)
        f.run(CONTROL)
        f.run(PHYSICS)
        sim._ticked = True
        if k % 50 == 49:
            assert np.array_equal(np.array(_sample(sim)), compiled[k]), f"differs at step {k}"


@entry
def _hypot_many(x, y, out) -> None:
    for i in range(x.size):
        out[i] = hypot(x[i], y[i])


def test_the_compiled_hypot_is_cpythons():
    rng = random.Random(3)
    xs = [rng.gauss(0, 1) * 10 ** rng.uniform(-3, 7) for _ in range(100_000)]
    ys = [rng.gauss(0, 1) * 10 ** rng.uniform(-3, 7) for _ in range(100_000)]
    xs += [0.0, -0.0, 3.0, math.inf, 5e-324, 1e-310, 1e308, 0.0]
    ys += [0.0, 4.0, -4.0, 1.0, 5e-324, 3e-310, 1e308, math.nan]
    ref = [math.hypot(x, y) for x, y in zip(xs, ys, strict=True)]
    port = [_cpython_hypot(x, y) for x, y in zip(xs, ys, strict=True)]
    out = np.zeros(len(xs))
    pick(_hypot_many)(np.array(xs), np.array(ys), out)
    np.testing.assert_array_equal(port, ref)
    np.testing.assert_array_equal(out, ref)


def test_without_numba_the_kernels_run_as_python_with_one_warning(monkeypatch):
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba fails
    monkeypatch.setattr(jit, "_state", {"tried": False, "warned": False})
    monkeypatch.setattr(jit, "_numba", None)
    with pytest.warns(RuntimeWarning, match="run as plain Python"):
        sim = VehicleSim(seed=1)
    assert sim.fused is None and not sim.physics.jit and not sim.fc.jit
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        VehicleSim(seed=1).steps(10)  # no second warning
    assert jit.warm() == 0.0
