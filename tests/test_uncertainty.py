"""Uncertainty in the mission and the design: checks, the class U, the gate under delta, the
setpoint-path laws, the vehicle arguments and the linear prediction (all pure but the last,
which flies)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground_station.analysis.formation_law import FormationNode
from ground_station.analysis.uncertainty import class_u, perturb
from ground_station.design.gate import (
    DesignError,
    ModeLoop,
    _zoh,
    builtin_model_path,
    char_poly,
    design,
    law_controller,
    law_predictor,
    load_model,
    network_matrix,
)
from ground_station.mission import (
    MissionError,
    check_clock,
    default_mission_doc,
    load_mission,
    mission_doc,
    parse_mission,
    write_mission,
)

PAPER_DELTA = {"agents": "all", "channels": "all", "kind": "input", "num": [1.0], "den": [1, 1, 1]}


def mission(**law):
    doc = default_mission_doc()
    doc["law"].update(law)
    return doc


def with_delta(doc, *entries):
    doc["uncertainty"] = list(entries)
    return doc


def error_of(doc) -> str:
    with pytest.raises(MissionError) as exc:
        parse_mission(doc)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


# ------------------------------------------------------------------------------ bad input
def test_unstable_delta_is_one_line_naming_the_entry():
    bad = {**PAPER_DELTA, "den": [1.0, -1.0]}
    msg = error_of(with_delta(mission(), PAPER_DELTA | {"channels": ["x"]}, bad | {"agents": [2]}))
    assert msg.startswith("uncertainty[1].den: not stable") and "negative real part" in msg


def test_improper_delta():
    msg = error_of(with_delta(mission(), {**PAPER_DELTA, "num": [1.0, 0.0, 0.0], "den": [1, 1]}))
    assert msg.startswith("uncertainty[0]: improper") and "deg num <= deg den" in msg


def test_unknown_channel_and_unknown_agent():
    msg = error_of(with_delta(mission(), {**PAPER_DELTA, "channels": ["x", "w"]}))
    assert msg == "uncertainty[0].channels: unknown channel 'w' (one of x y z phi theta psi)"
    msg = error_of(with_delta(mission(), {**PAPER_DELTA, "agents": [1, 9]}))
    assert msg.startswith("uncertainty[0].agents: 9 is not a mission agent")


def test_two_deltas_on_one_agent_and_channel_are_refused():
    msg = error_of(with_delta(mission(), PAPER_DELTA, {**PAPER_DELTA, "agents": [3]}))
    assert "agent 3 channel x already has uncertainty[0]" in msg


def test_airframe_parameter_out_of_range_names_agent_field_and_range():
    doc = mission()
    doc["agents"][3]["params"] = {"SIM_MASS": 200}
    assert error_of(doc) == "agents[3] (sysid 4).params.SIM_MASS: 0.05..100 kg, got 200"
    doc["agents"][3]["params"] = {"SIM_MAZZ": 1.0}
    assert error_of(doc).startswith("agents[3] (sysid 4).params.SIM_MAZZ: not a SIM_ / SENS_")


def test_turbulence_without_seed_under_lockstep():
    doc = mission()
    doc["wind"] = {"turbulence": "dryden", "turbulence_m_s": 0.5}
    m = parse_mission(doc)
    check_clock(m, "realtime")  # a realtime flight need not repeat
    with pytest.raises(MissionError, match=r"^wind\.seed: an integer 0\.\.\d+ is required"):
        check_clock(m, "lockstep")
    doc["wind"]["seed"] = 3
    check_clock(parse_mission(doc), "lockstep")


def test_up_refuses_unseeded_gusts_before_anything_starts(tmp_path):
    from ground_station.runtime.up import up

    doc = mission()
    doc["wind"] = {"gust_m_s": 3.0}
    with pytest.raises(MissionError, match=r"wind\.seed"):
        up(parse_mission(doc), clock="lockstep", log_dir=tmp_path / "logs")
    assert not (tmp_path / "logs").exists()


def test_wind_ranges_come_from_the_vehicle_parameters():
    doc = mission()
    doc["wind"] = {"steady_ned_m_s": [0.0, 40.0, 0.0]}
    assert error_of(doc) == "wind.steady_ned_m_s[1]: -30..30 m/s, got 40"
    doc["wind"] = {"gust_m_s": -1.0}
    assert error_of(doc).startswith("wind.gust_m_s: 0..")


# ------------------------------------------------------------------------------ class U
def test_paper_delta_is_in_class_u():
    cu = class_u([1.0], [1.0, 1.0, 1.0])
    assert cu.in_u and cu.dc == 1.0
    assert -math.pi - 1e-6 <= cu.phase_min_rad < -math.pi + 0.01  # tends to -180 deg
    assert cu.phase_max_rad <= 1e-9


def test_delta_with_phase_above_90_deg_or_negative_dc_is_flagged():
    lead = class_u(np.polymul([1, 1], [1, 1]), np.polymul([0.1, 1], [0.1, 1]))
    assert not lead.in_u and "above 90 deg" in lead.reason
    assert math.degrees(lead.phase_max_rad) == pytest.approx(109.8, abs=0.5)
    neg = class_u([-0.3], [1.0, 1.0])
    assert not neg.in_u and "not positive" in neg.reason
    d = design(
        parse_mission(
            with_delta(mission(form="predictor"), {**PAPER_DELTA, "num": [-0.3], "den": [1, 1]})
        )
    )
    assert any("not in the class U" in w for w in d.warnings)


# ------------------------------------------------------------------------------ the gate
def test_incremental_law_with_the_paper_delta_is_refused_with_the_reason():
    with pytest.raises(DesignError) as exc:
        design(parse_mission(with_delta(mission(), PAPER_DELTA)))
    msg = str(exc.value)
    assert "DC gain M(0) (1 + delta(0)) = 2" in msg and "y -> u = y + sigma K e -> y" in msg
    assert "gain 2 > 1 at DC" in msg


def test_incremental_law_with_dc_gain_2_has_a_real_root_outside_for_small_sigma():
    """The toolkit's check of the issue's claim: for every small sigma a real root > 1."""
    m = parse_mission(mission())
    dt, lams = m.control_period_s, np.linalg.eigvalsh(m.pinned_laplacian())
    nm, dm = load_model(builtin_model_path())["x"]
    md = _zoh(*perturb(nm, dm, "input", [1.0], [1, 1, 1]), dt)
    kd = law_controller([1.0, 3.0], [1.0, 1.0], "incremental", dt)
    for sigma in (1e-3, 1e-2, 0.1, 1.0):
        roots = np.roots(char_poly(md, kd, sigma * lams.min(), "incremental", 3))
        real = roots[np.abs(roots.imag) < 1e-9].real
        assert real.max() > 1.0


@pytest.mark.parametrize("form", ["predictor", "setpoint"])
def test_setpoint_forms_certify_the_paper_delta_stable_below_unstable_above(form):
    m = parse_mission(with_delta(mission(form=form), PAPER_DELTA))
    d = design(m)
    assert 0 < d.sigma_star < math.inf and d.sigma == pytest.approx(d.sigma_star / 2)
    # independent of the gate's state matrices: the roots of the characteristic polynomial
    ch = d.limiting_channel
    dt, lams = m.control_period_s, np.linalg.eigvalsh(m.pinned_laplacian())
    model = load_model(builtin_model_path())
    md = _zoh(*perturb(*model[ch], "input", [1.0], [1, 1, 1]), dt)
    kd = law_controller(*m.controller[ch], form, dt)
    pred = law_predictor(form, _zoh(*model[ch], dt), d.delay_steps)

    def radius(sigma):
        return max(
            np.abs(np.roots(char_poly(md, kd, sigma * lam, form, d.delay_steps, pred))).max()
            for lam in lams
        )

    assert radius(0.99 * d.sigma_star) < 1.0 < radius(1.01 * d.sigma_star)


def test_nominal_predictor_law_is_the_incremental_loop():
    inc = design(parse_mission(mission()))
    pre = design(parse_mission(mission(form="predictor")))
    assert pre.sigma_star == pytest.approx(inc.sigma_star, rel=1e-6)
    assert pre.slowest_radius == pytest.approx(inc.slowest_radius, abs=1e-9)


def test_network_state_space_agrees_with_the_per_eigenvalue_loci():
    m = parse_mission(mission(form="predictor"))
    d = design(m)
    L = m.pinned_laplacian()
    dt = m.control_period_s
    model = load_model(builtin_model_path())
    md = _zoh(*model["y"], dt)
    kd = law_controller(*m.controller["y"], "predictor", dt)
    pred = law_predictor("predictor", md, d.delay_steps)
    sig = 1.3
    A = network_matrix(L, sig, [md] * 6, kd, "predictor", d.delay_steps, pred)
    per_mode = ModeLoop(md, kd, "predictor", d.delay_steps, pred).radius(
        sig * np.linalg.eigvalsh(L)
    )
    assert np.abs(np.linalg.eigvals(A)).max() == pytest.approx(per_mode, abs=1e-9)


def test_agents_with_different_deltas_are_checked_on_the_whole_network():
    doc = with_delta(mission(form="predictor"), {**PAPER_DELTA, "agents": [2, 5]})
    d = design(parse_mission(doc))
    assert all(c.method == "network" for c in d.channels.values())
    assert "whole network" in d.channels["x"].note
    assert d.channels["x"].dc_gain_min == 1.0 and d.channels["x"].dc_gain_max == 2.0
    assert 0 < d.sigma_star < math.inf
    L = parse_mission(doc).pinned_laplacian()
    assert d.radius(L, 0.99 * d.sigma_star) < 1.0 < d.radius(L, 1.01 * d.sigma_star)


def test_force_flies_a_refused_sigma_and_says_so():
    d0 = design(parse_mission(mission()))
    with pytest.raises(DesignError, match=r"law\.force = true flies it anyway"):
        design(parse_mission(mission(sigma=3 * d0.sigma_star)))
    d = design(parse_mission(mission(sigma=3 * d0.sigma_star, force=True)))
    assert d.forced and d.to_dict()["forced"] and "not below sigma*" in d.refusal
    assert d.warnings[0].startswith("FORCED (law.force = true)")
    assert d.slowest_radius > 1.0


# ------------------------------------------------------------------------------ the law
def test_setpoint_forms_start_from_the_measured_output_and_reset():
    import control

    from tiltswarm.lti import diagonal_tf

    K = diagonal_tf([control.tf([1.0, 3.0], [1.0, 1.0])] * 6)
    node = FormationNode(1, K, 0.02, "setpoint", limit=[0.5] * 6)
    y = np.array([1.0, 2.0, -2.0, 0.0, 0.0, 0.1])
    u0 = node.setpoint_from_error(y, np.zeros(6), 1.0)
    assert np.allclose(u0, y)  # bumpless: the first setpoint is where the vehicle is
    u1 = node.setpoint_from_error(y + 5.0, np.ones(6), 1.0)  # integrates on u, not on y
    assert np.allclose(u1, y + 0.02 * 1.0)  # sigma dt K(inf) e with K's D = 1
    node.reset()
    assert np.allclose(node.setpoint_from_error(y + 5.0, np.zeros(6), 1.0), y + 5.0)


# ------------------------------------------------------------------------------ vehicle argv
def test_vehicle_arguments_carry_params_wind_and_uncertainty():
    from ground_station.runtime.up import vehicle_args

    doc = with_delta(
        mission(form="predictor"), {**PAPER_DELTA, "agents": [2], "channels": ["x", "psi"]}
    )
    doc["agents"][1]["params"] = {"SIM_MASS": 1.2, "SENS_POS_NSE": 0.01}
    doc["wind"] = {"steady_ned_m_s": [1.0, -2.0, 0.0], "gust_m_s": 3.0, "seed": 7}
    m = parse_mission(doc)
    argv = vehicle_args(m, 2)
    assert argv == [
        "--param", "SIM_MASS=1.2",
        "--param", "SENS_POS_NSE=0.01",
        "--param", "SIM_WIND_N=1.0",
        "--param", "SIM_WIND_E=-2.0",
        "--param", "SIM_WIND_D=0.0",
        "--param", "SIM_WIND_GUST=3.0",
        "--param", "SIM_WIND_GUST_T=10.0",
        "--param", "SIM_WIND_GUST_DUR=2.0",
        "--param", "SIM_WIND_SEED=7002",
        "--uncertainty", "x:input:1.0:1.0,1.0,1.0",
        "--uncertainty", "psi:input:1.0:1.0,1.0,1.0",
    ]  # fmt: skip
    assert "--uncertainty" not in vehicle_args(m, 3)
    assert "SIM_WIND_SEED=7003" in vehicle_args(m, 3)
    from sitl.uncertainty import parse_specs

    parse_specs([argv[-3], argv[-1]])  # the vehicle reads what we write


# ------------------------------------------------------------------------------ round trip
def test_round_trip_of_the_new_fields(tmp_path):
    doc = with_delta(
        mission(form="predictor", force=True, sigma=0.5),
        {**PAPER_DELTA, "agents": [1, 2], "channels": ["x", "y"], "kind": "output"},
        {"agents": "all", "channels": ["z"], "kind": "additive", "num": [0.2], "den": [1.0, 2.0]},
    )
    doc["agents"][0]["params"] = {"SIM_MASS": 1.05, "SIM_RATE_HZ": 800}
    doc["wind"] = {"steady_ned_m_s": [1.0, 0.0, 0.0], "turbulence": "dryden",
                   "turbulence_m_s": 0.4, "seed": 11}  # fmt: skip
    m = parse_mission(doc)
    assert parse_mission(mission_doc(m)) == m
    path = write_mission(m, tmp_path / "m.toml")
    back = load_mission(path)
    assert back.uncertainty == m.uncertainty and back.wind == m.wind and back.force
    assert back.agents[0].params == (("SIM_MASS", 1.05), ("SIM_RATE_HZ", 800))


# ------------------------------------------------------------------------------ prediction
def small_mission(form: str, delta=None) -> dict:
    doc = {
        "duration_s": 25.0,
        "law": {"form": form, "sigma": "auto"},
        "controller": {
            c: {"num": [1.0, 3.0], "den": [1.0, 1.0]}
            for c in ("x", "y", "z", "phi", "theta", "psi")
        },
        "agents": [{"sysid": 1, "start": [0.0, 0.0]}, {"sysid": 2, "start": [0.0, 2.0]}],
        "graph": {"edges": [[1, 2, 1.0]], "pinning": {"1": 1.0}},
        "reference": [{"t": 0.0, "r": [0.2, 0.3, -2.0, 0.0, 0.0, 0.0]}],
        "formation": [{"t": 0.0, "offsets": {"1": [0, 0, 0, 0, 0, 0], "2": [0, 1, 0, 0, 0, 0]}}],
    }
    if delta is not None:
        doc["uncertainty"] = [delta]
    return doc


@pytest.mark.parametrize(
    ("num", "den", "dc"), [([0.5], [0.5, 1.0], 1.5), ([-0.3], [1.0, 1.0], 0.7)]
)
def test_predictor_law_has_zero_steady_error_with_a_dc_gain_error(num, den, dc):
    from ground_station.design.sampled import simulate_sampled

    delta = {"agents": "all", "channels": "all", "kind": "input", "num": num, "den": den}
    m = parse_mission(small_mission("predictor", delta))
    assert design(m).channels["x"].dc_gain_max == pytest.approx(dc)
    resp = simulate_sampled(m)
    assert np.abs(resp.error[-1]).max() < 1e-3
    # the incremental law on the same vehicle keeps a steady error (dc 0.7) or is refused
    inc = parse_mission(small_mission("incremental", delta))
    if dc < 1:
        assert np.abs(simulate_sampled(inc).error[-1, :, :3]).max() > 1e-2
    else:
        with pytest.raises(DesignError, match="DC gain"):
            design(inc)


def test_predict_gives_the_summary_phase_table():
    from ground_station.design.predict import predict_phases
    from ground_station.design.sampled import simulate_sampled

    m = parse_mission(small_mission("predictor"))
    (ph,) = predict_phases(m, channels=True)
    assert ph["settle_s"] is not None and 0 < ph["settle_s"] < 25
    assert set(ph["channels"]) == {"x", "y", "z", "phi", "theta", "psi"}
    assert simulate_sampled(m).sigma == pytest.approx(design(m).sigma)
