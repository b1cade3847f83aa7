"""Rigid-body physics (eq. 1-9): free fall, sign conventions, integrator, actuators."""

import math

import numpy as np
import pytest

from onboard.allocation import Allocator
from sitl.params import GRAVITY_M_S2, sim_params
from sitl.physics import STATE_INDEX, RigidBodyState, TricopterPhysics, dynamics


def test_free_fall_with_rotors_off_gives_g():
    ph = TricopterPhysics(sim_params(SIM_DRAG=0.0), RigidBodyState.at(down_m=-100.0))
    assert not ph.armed
    n = 2 * ph.rate_hz  # 2 s
    for _ in range(n):
        ph.step((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    t = ph.time_s
    st = ph.state
    assert st.vd_m_s == pytest.approx(GRAVITY_M_S2 * t, rel=1e-12)
    assert st.down_m == pytest.approx(-100.0 + 0.5 * GRAVITY_M_S2 * t * t, rel=1e-12)
    assert abs(st.north_m) + abs(st.east_m) < 1e-12
    xdot = dynamics(0.0, st.to_array(), np.zeros(6), sim_params(SIM_DRAG=0.0))
    assert xdot[STATE_INDEX["vd_m_s"]] == pytest.approx(GRAVITY_M_S2)


def test_linear_drag_gives_terminal_velocity():
    ph = TricopterPhysics(sim_params(SIM_DRAG=1.5), RigidBodyState.at(down_m=-1e4))
    for _ in range(40 * ph.rate_hz):
        ph.step((0.0,) * 3, (0.0,) * 3)
    assert ph.state.vd_m_s == pytest.approx(1.5 * GRAVITY_M_S2 / 1.5, rel=1e-3)


def test_ground_stops_a_falling_vehicle_and_records_touchdown_speed():
    ph = TricopterPhysics(sim_params(SIM_DRAG=0.0), RigidBodyState.at(down_m=-1.0))
    for _ in range(ph.rate_hz):
        ph.step((0.0,) * 3, (0.0,) * 3)
    assert ph.on_ground and ph.state.down_m == 0.0 and ph.state.vd_m_s == 0.0
    assert ph.last_touchdown_speed_m_s == pytest.approx(math.sqrt(2 * GRAVITY_M_S2), rel=0.02)


def _hovering_physics() -> TricopterPhysics:
    ph = TricopterPhysics(sim_params(SIM_DRAG=0.0), RigidBodyState.at(down_m=-10.0))
    ph.armed = True
    w, a = ph.hover_rotor_speed_rad_s, ph.hover_tilt_rad
    ph.actuators.rotor_speed_rad_s[:] = [w] * 3
    ph.actuators.tilt_rad[:] = [a] * 3
    return ph


def test_trimmed_hover_is_an_equilibrium():
    ph = _hovering_physics()
    w, a = ph.hover_rotor_speed_rad_s, ph.hover_tilt_rad
    assert np.allclose(ph.wrench(), (0, 0, -1.5 * GRAVITY_M_S2, 0, 0, 0), atol=1e-12)
    for _ in range(4 * ph.rate_hz):
        ph.step((w,) * 3, (a,) * 3)
    st = ph.state
    assert abs(st.down_m + 10.0) < 1e-9 and max(map(abs, st.euler_rad)) < 1e-12


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_positive_torque_gives_positive_rate(axis):
    """Sign conventions: +tau_phi -> +p (right wing down), +tau_theta -> +q (nose up),
    +tau_psi -> +r (nose right), all in FRD."""
    ph = _hovering_physics()
    alloc = Allocator.from_params()
    U = [0.0, 0.0, -1.5 * GRAVITY_M_S2, 0.0, 0.0, 0.0]
    U[3 + axis] = 0.05
    cmd = alloc.allocate(U)
    for _ in range(int(0.2 * ph.rate_hz)):
        ph.step(cmd.rotor_speed_rad_s, cmd.tilt_rad)
    rates = (ph.state.p_rad_s, ph.state.q_rad_s, ph.state.r_rad_s)
    assert rates[axis] > 0.01
    for other in {0, 1, 2} - {axis}:
        assert abs(rates[other]) < 0.02 * rates[axis]


def test_rk4_converges_at_fourth_order():
    """A tumbling body with a constant wrench: halving dt cuts the error ~16x."""

    def run(rate):
        ph = TricopterPhysics(sim_params(SIM_RATE_HZ=rate, SIM_DRAG=0.3))
        ph.state = RigidBodyState(down_m=-50, vn_m_s=1.0, p_rad_s=2.0, q_rad_s=-1.0, r_rad_s=3.0)
        wr = (0.5, -0.3, -10.0, 0.02, -0.01, 0.03)
        for _ in range(rate // 2):
            ph._rk4(wr)
        return np.array(ph._s)

    ref = run(6400)
    e1 = np.abs(run(400) - ref).max()
    e2 = np.abs(run(800) - ref).max()
    assert e1 / e2 > 12


def test_rotor_lag_limits_and_servo_rate_limit():
    p = sim_params()
    ph = TricopterPhysics(p, RigidBodyState.at(down_m=-100.0))
    ph.armed = True
    for _ in range(2 * ph.rate_hz):
        ph.step((5000.0, 0.0, 700.0), (1.5, -1.5, 0.0))
    w = ph.actuators.rotor_speed_rad_s
    assert w[0] == pytest.approx(p["SIM_W_MAX"], rel=1e-6)  # command clipped at max
    assert w[1] == pytest.approx(p["SIM_W_MIN"], rel=1e-6)  # armed: idle speed
    assert w[2] == pytest.approx(700.0, rel=1e-6)
    assert ph.actuators.tilt_rad[0] == pytest.approx(p["SIM_TILT_MAX"])
    # time constant: after one tau the lag covers 63 %
    ph2 = TricopterPhysics(p, RigidBodyState.at(down_m=-100.0))
    ph2.armed = True
    for _ in range(round(p["SIM_MOT_TAU"] * ph2.rate_hz)):
        ph2.step((1000.0,) * 3, (0.0,) * 3)
    assert ph2.actuators.rotor_speed_rad_s[0] == pytest.approx(1000 * (1 - math.exp(-1)), rel=1e-6)
    # servo slew: 0.1 s at 6 rad/s can move at most 0.6 rad
    ph3 = TricopterPhysics(p, RigidBodyState.at(down_m=-100.0))
    for _ in range(round(0.1 * ph3.rate_hz)):
        ph3.step((0.0,) * 3, (0.7, 0.0, 0.0))
    assert ph3.actuators.tilt_rad[0] <= p["SIM_TILT_RATE"] * 0.1 + 1e-12


def test_dynamics_checks_shapes():
    with pytest.raises(ValueError, match="13"):
        dynamics(0.0, np.zeros(12), np.zeros(6))
    with pytest.raises(ValueError, match="6"):
        dynamics(0.0, RigidBodyState().to_array(), np.zeros(5))


def test_wind_pushes_a_drifting_body_toward_wind_speed():
    ph = TricopterPhysics(sim_params(SIM_DRAG=0.5, SIM_WIND_N=3.0, SIM_GROUND=0))
    for _ in range(60 * ph.rate_hz):
        ph.step((0.0,) * 3, (0.0,) * 3)
    assert ph.state.vn_m_s == pytest.approx(3.0, rel=1e-3)
