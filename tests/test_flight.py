"""Closed-loop flights of physics + onboard SMC + allocation (paper Section 3.3)."""

import math

import numpy as np
import pytest

from onboard.estimate import StateEstimate
from onboard.params import CHANNELS, onboard_params
from onboard.setpoint import Setpoint6
from onboard.smc import SlidingModeController
from sitl.demos import spiral_metrics
from sitl.trajectories import Spiral
from sitl.vehicle import VehicleSim

DEG = math.pi / 180


def test_hover_at_2m_holds_within_1cm_for_60s(hovering):
    rec = hovering().run(60.0)
    assert np.abs(rec.error[:, :3]).max() < 0.01
    assert np.abs(rec.output[:, 3:]).max() < 0.5 * DEG


STEPS = {
    "x": (Setpoint6(1.0, 0.0, -2.0), 0),
    "y": (Setpoint6(0.0, 1.0, -2.0), 1),
    "z": (Setpoint6(0.0, 0.0, -3.0), 2),
    "roll": (Setpoint6(0.0, 0.0, -2.0, roll_rad=10 * DEG), 3),
    "pitch": (Setpoint6(0.0, 0.0, -2.0, pitch_rad=10 * DEG), 4),
    "yaw": (Setpoint6(0.0, 0.0, -2.0, yaw_rad=30 * DEG), 5),
}


@pytest.mark.parametrize("channel", list(STEPS))
def test_step_in_each_channel_converges_without_steady_error(hovering, channel):
    sp, idx = STEPS[channel]
    rec = hovering().run(20.0, sp)
    late = rec.t_s > 15.0
    e = np.abs(rec.error[late])
    assert e[:, :3].max() < 0.01, f"position error {e[:, :3].max():.4f} m"
    assert e[:, 3:].max() < 0.5 * DEG, f"attitude error {np.degrees(e[:, 3:].max()):.3f} deg"
    # and it really moved: the channel went most of the way
    moved = abs(rec.output[-1, idx] - rec.output[0, idx])
    assert moved > 0.9 * abs(sp.values6[idx] - rec.output[0, idx])


def test_step_speed_respects_the_sliding_terminal_velocity(hovering):
    """Far from the surface the reaching law caps speed near k / lambda (0.71 m/s in x)."""
    sim = hovering()
    rec = sim.run(12.0, Setpoint6(5.0, 0.0, -2.0))
    speed = np.gradient(rec.output[:, 0], rec.t_s)
    assert 0.6 < speed.max() < 0.75


@pytest.mark.parametrize("noise", [False, True])
def test_spiral_with_zero_attitude_is_tracked(noise):
    traj = Spiral()
    sim = VehicleSim(sensors=None if noise else onboard_noiseless(), seed=4)
    sim.hover_at(*traj.start)
    rec = sim.run(60.0, traj)
    m = spiral_metrics(rec)
    assert m["position_rms_m"] < 0.05
    assert m["attitude_max_deg"] < 1.0
    assert m["saturated_ticks"] == 0


def onboard_noiseless():
    from sitl.params import noiseless_sensor_params

    return noiseless_sensor_params()


def test_sideways_translation_holds_level_attitude(hovering):
    """The 6-DOF property: a 2 m translation without tilting the body."""
    rec = hovering().run(15.0, Setpoint6(0.0, 2.0, -2.0))
    assert abs(rec.output[-1, 1] - 2.0) < 0.01
    assert np.abs(rec.output[:, 3:5]).max() < 0.5 * DEG


def test_nan_setpoint_rejected_and_last_valid_kept(hovering):
    sim = hovering()
    good = Setpoint6(0.5, 0.0, -2.0)
    assert sim.fc.set_setpoint(good) is None
    reason = sim.fc.set_setpoint(Setpoint6(math.nan, 0.0, -2.0))
    assert reason is not None and "north_m" in reason
    reason = sim.fc.set_setpoint(Setpoint6(0.0, 0.0, -2.0, vel_ned_m_s=(0.0, math.inf, 0.0)))
    assert "vel_ned_m_s[1]" in reason
    assert sim.fc.rejected_setpoints == 2
    assert sim.fc.setpoint == good
    rec = sim.run(15.0)
    assert abs(rec.output[-1, 0] - 0.5) < 0.01
    assert np.all(np.isfinite(rec.output))


def test_boundary_layer_default_removes_chattering(hovering):
    sgn = onboard_params(**{f"SMC_{c}_BL": 0.0 for c in CHANNELS})
    runs = {}
    for label, params in (("sgn", sgn), ("bl", None)):
        rec = hovering(onboard=params).run(6.0, Setpoint6(0.3, 0.0, -2.0))
        late = rec.t_s > 4.0
        runs[label] = np.abs(np.diff(rec.tilt_rad[late], axis=0)).sum()
    assert runs["sgn"] > 1.0  # rad of tilt travel in 2 s: the sgn law chatters
    assert runs["bl"] < 1e-3 * runs["sgn"]


def _estimate(roll=0.0, pitch=0.0, yaw=0.0):
    return StateEstimate(
        0.0, 0.1, -0.2, -2.0, 0.05, 0.0, 0.1, roll, pitch, yaw, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    )


@pytest.mark.parametrize("sp", [Setpoint6(0.3, 0.2, -2.5), Setpoint6(-2.0, 1.0, -1.0)])
def test_paper_force_law_equals_exact_inversion_at_zero_attitude(sp):
    exact = SlidingModeController(onboard_params())
    paper = SlidingModeController(onboard_params(SMC_FORCE_LAW=1))
    est = _estimate()
    assert np.allclose(exact.update(est, sp).wrench, paper.update(est, sp).wrench, atol=1e-12)


def test_paper_force_law_flies_the_steps_too(hovering):
    """Eq. (21)-(23) as printed still converge near zero attitude (their design point)."""
    sim = hovering(onboard=onboard_params(SMC_FORCE_LAW=1))
    rec = sim.run(15.0, Setpoint6(1.0, -1.0, -3.0))
    assert np.abs(rec.error[-1, :3]).max() < 0.01


def test_exact_force_law_gives_the_commanded_acceleration_when_tilted():
    from tiltswarm.airframe import GRAVITY_M_S2
    from tiltswarm.rotation import body_to_ned, quat_from_euler

    smc = SlidingModeController(onboard_params())
    est = _estimate(roll=0.2, pitch=-0.15, yaw=1.2)
    out = smc.update(est, Setpoint6(0.3, 0.2, -2.5))
    f_ned = body_to_ned(*quat_from_euler(0.2, -0.15, 1.2), out.wrench[:3])
    m = onboard_params()["SMC_MASS"]
    acc = np.array(f_ned) / m + (0.0, 0.0, GRAVITY_M_S2)
    assert np.allclose(acc, out.accel_cmd[:3], atol=1e-12)


def test_reference_derivatives_are_used():
    """Feed-forward: on the surface (zero error) the command is the reference acceleration."""
    smc = SlidingModeController(onboard_params())
    est = StateEstimate(
        0.0, 1.0, 2.0, -3.0, 0.5, -0.2, 0.1, 0.0, 0.0, 0.3, 0.0, 0.0, 0.1, 0.0, 0.0, 0.1
    )
    sp = Setpoint6(
        1.0,
        2.0,
        -3.0,
        0.0,
        0.0,
        0.3,
        vel_ned_m_s=(0.5, -0.2, 0.1),
        acc_ned_m_s2=(0.7, -0.4, 0.2),
        euler_rate_rad_s=(0.0, 0.0, 0.1),
        euler_acc_rad_s2=(0.0, 0.0, -0.3),
    )
    out = smc.update(est, sp)
    assert np.allclose(out.sliding, 0.0, atol=1e-12)
    assert np.allclose(out.accel_cmd, (0.7, -0.4, 0.2, 0.0, 0.0, -0.3), atol=1e-12)


def test_same_seed_same_flight_different_seed_different_noise():
    def fly(seed):
        sim = VehicleSim(seed=seed)
        sim.hover_at(0.0, 0.0, -2.0)
        return sim.run(2.0).output

    a, b, c = fly(1), fly(1), fly(2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
