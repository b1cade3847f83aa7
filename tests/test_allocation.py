"""Effectiveness model (eq. 5-7) and the allocator."""

import math

import numpy as np
import pytest

from onboard.allocation import Allocator, effectiveness_matrix
from onboard.params import onboard_params
from sitl.params import sim_params
from sitl.physics import _Constants, rotor_wrench
from tiltswarm.airframe import GRAVITY_M_S2, TricopterGeometry

P = onboard_params()
GEO = TricopterGeometry(arm_m=P["MIX_ARM"], k_t=P["MIX_KT"], k_d=P["MIX_KD"])


def paper_M(kt: float, kd: float, l0: float) -> np.ndarray:
    """The matrix M as printed in Section 3.1."""
    r3 = math.sqrt(3) / 2
    return np.array(
        [
            [-r3 * kt, r3 * kt, 0, 0, 0, 0],
            [0.5 * kt, 0.5 * kt, -kt, 0, 0, 0],
            [0, 0, 0, -kt, -kt, -kt],
            [-r3 * kd, r3 * kd, 0, -r3 * kt * l0, r3 * kt * l0, 0],
            [0.5 * kd, 0.5 * kd, -kd, 0.5 * kt * l0, 0.5 * kt * l0, -kt * l0],
            [kt * l0, kt * l0, kt * l0, -kd, -kd, -kd],
        ]
    )


def test_effectiveness_from_geometry_is_the_papers_M():
    M = effectiveness_matrix(GEO)
    assert np.allclose(M, paper_M(GEO.k_t, GEO.k_d, GEO.arm_m), rtol=0, atol=1e-18)


def test_physics_wrench_agrees_with_effectiveness_model():
    """The simulator's per-rotor r x f computation and U = M Omega are independent."""
    c = _Constants.from_params(sim_params())
    M = effectiveness_matrix(GEO)
    rng = np.random.default_rng(3)
    for _ in range(200):
        w = rng.uniform(150, 1100, 3)
        a = rng.uniform(-0.7, 0.7, 3)
        om = np.concatenate([w**2 * np.sin(a), w**2 * np.cos(a)])
        assert np.allclose(rotor_wrench(c, w, a), M @ om, rtol=1e-12, atol=1e-12)


def random_feasible_wrenches(n: int, seed: int = 7):
    alloc = Allocator.from_params(P)
    rng = np.random.default_rng(seed)
    for _ in range(n):
        w = rng.uniform(P["MIX_W_MIN"] * 1.01, P["MIX_W_MAX"] * 0.99, 3)
        a = rng.uniform(-0.99, 0.99, 3) * P["MIX_TILT_MAX"]
        yield alloc, np.array(alloc.wrench(tuple(w), tuple(a)))


def test_mixer_round_trip_U_Omega_U():
    for alloc, U in random_feasible_wrenches(1000):
        res = alloc.allocate(tuple(U))
        assert not res.saturated
        U2 = np.array(alloc.wrench(res.rotor_speed_rad_s, res.tilt_rad))
        assert np.max(np.abs(U2 - U)) < 1e-9


def test_hover_trim_matches_analytic_speeds_and_tilts():
    alloc = Allocator.from_params(P)
    mg = P["SMC_MASS"] * GRAVITY_M_S2
    res = alloc.allocate((0.0, 0.0, -mg, 0.0, 0.0, 0.0))
    # Analytic: each rotor carries mg/3 along z; the tilt moment k_t l0 sum(w^2 sin a)
    # cancels the drag torque k_d sum(w^2 cos a): tan(a) = k_d / (k_t l0).
    a_hover = math.atan(GEO.k_d / (GEO.k_t * GEO.arm_m))
    w_hover = math.sqrt(mg / (3 * GEO.k_t * math.cos(a_hover)))
    assert np.allclose(res.rotor_speed_rad_s, w_hover, rtol=1e-12)
    assert np.allclose(res.tilt_rad, a_hover, rtol=1e-12)
    assert 600 < w_hover < 700 and 0.04 < a_hover < 0.07  # plausible airframe numbers


def test_saturation_gives_up_lateral_force_before_attitude():
    alloc = Allocator.from_params(P)
    mg = P["SMC_MASS"] * GRAVITY_M_S2
    U = (30.0, 0.0, -mg, 0.3, -0.2, 0.0)  # lateral force far beyond the tilt limit
    res = alloc.allocate(U)
    assert res.saturated and not res.clipped
    assert res.lateral_scale < 0.5
    assert res.tilt_torque_scale == 1.0 and res.yaw_scale == 1.0
    got = np.array(alloc.wrench(res.rotor_speed_rad_s, res.tilt_rad))
    assert np.allclose(got[2:], U[2:], atol=1e-6)  # thrust and torques delivered exactly
    assert got[0] == pytest.approx(res.lateral_scale * U[0], rel=1e-9)
    assert max(abs(a) for a in res.tilt_rad) <= P["MIX_TILT_MAX"] + 1e-12


def test_saturation_gives_up_yaw_before_roll_pitch():
    alloc = Allocator.from_params(P)
    mg = P["SMC_MASS"] * GRAVITY_M_S2
    U = (0.0, 0.0, -mg, 0.5, 0.0, 20.0)
    res = alloc.allocate(U)
    assert res.saturated and res.yaw_scale < 1.0 and res.tilt_torque_scale == 1.0
    got = np.array(alloc.wrench(res.rotor_speed_rad_s, res.tilt_rad))
    assert got[2] == pytest.approx(-mg, rel=1e-9)
    assert got[3] == pytest.approx(0.5, rel=1e-9)


@pytest.mark.parametrize("fz", [-200.0, 5.0])
def test_impossible_thrust_is_clipped_and_reported(fz):
    alloc = Allocator.from_params(P)
    res = alloc.allocate((0.0, 0.0, fz, 0.0, 0.0, 0.0))
    assert res.clipped and res.saturated
    for w in res.rotor_speed_rad_s:
        assert P["MIX_W_MIN"] - 1e-9 <= w <= P["MIX_W_MAX"] + 1e-9
