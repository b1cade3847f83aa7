"""The SMC's integral action on the translational channels (``SMC_<X|Y|Z>_I``, docs/smc.md).

Pure: the integral runs only while airborne and inside the boundary layer, is clamped, and is
reset on the ground; with it a vehicle 0.7 x / 1.3 x the believed mass hovers at the setpoint
(without it, it does not); the nominal z step response is within 1.5 % of the response without
it. Slow: a lockstep ``tiltswarm sitl`` 0.7 x and 1.3 x takes off, holds within 2 cm and
follows a 3 m north step as the nominal vehicle does.
"""

from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest

from onboard.estimate import StateEstimate
from onboard.params import onboard_params
from onboard.setpoint import Setpoint6
from onboard.smc import SlidingModeController
from sitl.launch import free_udp_port, tiltswarm_argv
from sitl.params import sensor_params, sim_params
from sitl.vehicle import VehicleSim
from tests.lockstep_gcs import offboard_script, run_lockstep_flight
from tiltswarm.flightlog import read_flight_log


def _est(down_m: float = -2.0, vd_m_s: float = 0.0) -> StateEstimate:
    return StateEstimate(0.0, 0.0, 0.0, down_m, 0.0, 0.0, vd_m_s, *(0.0,) * 9)


# ------------------------------------------------------------------ pure
def test_integral_is_b_dot_equals_i_s_inside_the_layer_only():
    p = onboard_params()
    smc = SlidingModeController(p)
    sp = Setpoint6(0.0, 0.0, -2.0)
    dt = 1.0 / p["SMC_RATE_HZ"]
    e = 0.05  # 5 cm low: s = lambda e = 0.07 m/s, inside BL = 0.175
    out = smc.update(_est(-2.0 + e), sp)
    s = out.sliding[2]
    assert s == pytest.approx(1.4 * e)
    assert out.integral[2] == pytest.approx(p["SMC_Z_I"] * s * dt)
    assert out.integral[:2] == (0.0, 0.0)  # x, y default to no integral action
    # the term acts on the commanded acceleration: more upward (negative down) acceleration
    assert out.accel_cmd[2] == pytest.approx(-p["SMC_Z_K"] * s / p["SMC_Z_BL"] - out.integral[2])
    before = smc.integral[2]
    smc.update(_est(-2.0 + 1.0), sp)  # 1 m low: s = 1.4, outside the layer: the integral holds
    assert smc.integral[2] == before


def test_integral_is_clamped_and_reset_on_the_ground():
    smc = SlidingModeController(onboard_params(SMC_Z_I=100.0, SMC_Z_IMAX=0.5))
    sp = Setpoint6(0.0, 0.0, -2.0)
    for _ in range(400):
        smc.update(_est(-2.0 + 0.1), sp)
    assert smc.integral[2] == 0.5
    smc.set_airborne(False)
    assert smc.integral == [0.0, 0.0, 0.0]
    for _ in range(10):
        out = smc.update(_est(-2.0 + 0.1), sp)
    assert out.integral == (0.0, 0.0, 0.0)  # not integrating on the ground
    smc.set_airborne(True)
    assert smc.update(_est(-2.0 + 0.1), sp).integral[2] > 0.0


def test_zero_gain_gives_the_law_without_integral():
    a = SlidingModeController(onboard_params(SMC_Z_I=0.0))
    b = SlidingModeController(onboard_params(SMC_Z_I=0.0, SMC_Z_IMAX=0.0))
    sp = Setpoint6(0.3, -0.2, -2.0)
    for k in range(50):
        est = _est(-2.0 + 0.05 * math.sin(k / 5.0))
        assert a.update(est, sp) == b.update(est, sp)
    assert a.integral == [0.0, 0.0, 0.0]


def _hover(mass_kg: float, duration_s: float, setpoint: Setpoint6 | None = None, **onboard):
    sim = VehicleSim(sim=sim_params(SIM_MASS=mass_kg), sensors=sensor_params(), seed=3,
                     onboard=onboard_params(**onboard))  # fmt: skip
    sim.hover_at(0.0, 0.0, -2.0)
    return sim.run(duration_s, setpoint or Setpoint6(0.0, 0.0, -2.0))


@pytest.mark.parametrize("mass_kg", [1.05, 1.95])
def test_wrong_mass_hovers_at_the_setpoint_with_the_integral_only(mass_kg):
    """0.7 x / 1.3 x of the believed 1.5 kg: within 2 cm over the last 3 s of 12 s with the
    defaults; with SMC_Z_I = 0 the boundary layer leaves a steady offset of about 10 cm."""
    rec = _hover(mass_kg, 12.0)
    z = rec.output[rec.t_s > rec.t_s[-1] - 3.0, 2]
    assert np.abs(z + 2.0).max() < 0.02
    rec = _hover(mass_kg, 12.0, SMC_Z_I=0.0)
    z = rec.output[rec.t_s > rec.t_s[-1] - 3.0, 2]
    assert abs(z.mean() + 2.0) > 0.05
    assert np.sign(z.mean() + 2.0) == (1.0 if mass_kg > 1.5 else -1.0)  # heavy sags, light rises


@pytest.mark.parametrize("amp_m", [0.03, 0.2])
def test_nominal_z_step_barely_changes_with_the_integral(amp_m):
    """The integral's pole nearly cancels its zero (near -I / (k / BL) = -0.4 rad/s): on the
    nominal vehicle a z step differs from the response without it by < 1.5 % of the step."""
    sp = Setpoint6(0.0, 0.0, -2.0 - amp_m)
    with_i = _hover(1.5, 10.0, sp).output[:, 2]
    without = _hover(1.5, 10.0, sp, SMC_Z_I=0.0).output[:, 2]
    assert np.abs(with_i - without).max() < 0.015 * amp_m
    assert abs(with_i[-1] + 2.0 + amp_m) < 0.05 * amp_m


# ------------------------------------------------------------------ lockstep
def _fly(tmp_path, mass_kg: float):
    """Lockstep: arm, take off to 2 m, OFFBOARD at (0, 0, -2), at 16 s a step to (3, 0, -2);
    26 s in all. Returns the true positions (t, n, e, d) of /vehicle/state."""
    udp = free_udp_port()
    argv = [*tiltswarm_argv(), "sitl", "--sysid", "1", "--clock", "lockstep"]
    argv += ["--mavlink", f"udpin:127.0.0.1:{udp}", "--log", str(tmp_path)]
    argv += ["--param", f"SIM_MASS={mass_kg}"]

    script = offboard_script(lambda step: (3.0 if step >= 800 else 0.0, 0.0, -2.0))
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    try:
        run_lockstep_flight(udp, 1, 1300, script)
        assert proc.wait(60) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    st = read_flight_log(tmp_path / "vehicle1.mcap").topic("/vehicle/state")
    return np.array([(m.time_ns * 1e-9, *m.data["position_ned_m"]) for m in st])


def _settle_s(x: np.ndarray, t: np.ndarray, target: float, band: float = 0.05) -> float:
    out = np.where(np.abs(x - target) > band)[0]
    return float(t[out[-1]] - t[0]) if len(out) else 0.0


@pytest.mark.slow
def test_lockstep_unlike_masses_take_off_hold_and_step_like_the_nominal(tmp_path):
    """1.05 kg and 1.95 kg (0.7 x, 1.3 x) believed 1.5 kg: both lift off within 2 s, hold
    within 2 cm from 13 s to 16 s, and settle the 3 m step (5 cm band) within 0.5 s of the
    nominal vehicle's time, ending within 2 cm."""
    runs = {m: _fly(tmp_path / str(m), m) for m in (1.5, 1.05, 1.95)}
    settle = {}
    for m, a in runs.items():
        t, pos = a[:, 0], a[:, 1:]
        assert t[np.argmax(pos[:, 2] < -0.05)] < 2.0, m
        hold = (t > 13.0) & (t < 16.0)
        assert np.abs(pos[hold] - [0.0, 0.0, -2.0]).max() < 0.02, (m, pos[hold][[0, -1]])
        after = t >= 16.0
        settle[m] = _settle_s(pos[after, 0], t[after], 3.0)
        assert np.abs(pos[after, 2] + 2.0).max() < 0.02, m  # z held through the step
        assert np.abs(pos[t > t[-1] - 2.0] - [3.0, 0.0, -2.0]).max() < 0.02, m
    for m in (1.05, 1.95):
        assert abs(settle[m] - settle[1.5]) < 0.5, settle
