"""Uncertainty on board (``tiltswarm sitl --uncertainty``) and unlike vehicles (``--param``).

Pure: the Routh-Hurwitz test, the spec parser, the Tustin filter against the continuous step
response of the paper's delta = 1/(s^2+s+1). Spawned: bad specs and out-of-range parameters are
one-line errors with exit status 2. Slow: a lockstep vehicle hovering in OFFBOARD with a delta
on each kind settles where the kind says (delta(0) = 1 doubles the channel's DC gain).
"""

from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest

from onboard.commander import FlightMode
from sitl.launch import free_udp_port, tiltswarm_argv
from sitl.process import VehicleConfig, split_params
from sitl.uncertainty import DiscreteFilter, OnboardUncertainty, hurwitz, parse_spec, parse_specs
from tests.lockstep_gcs import offboard_script, run_lockstep_flight
from tiltswarm.flightlog import read_flight_log

# ------------------------------------------------------------------ pure


def test_hurwitz_agrees_with_the_roots():
    rng = np.random.default_rng(3)
    for _ in range(3000):
        n = int(rng.integers(1, 7))
        d = rng.normal(size=n + 1)
        if rng.random() < 0.5:
            d = np.abs(d)  # more stable cases
        assert hurwitz(d.tolist()) == bool(np.all(np.roots(d).real < 0)), d
    assert not hurwitz([1, 0, 1])  # roots on the imaginary axis: not in the open LHP
    assert not hurwitz([1, 0])  # a root at 0
    assert hurwitz([-1, -1, -1])  # the sign of the polynomial does not matter


def test_tustin_step_response_matches_the_continuous_one():
    """delta = 1/(s^2+s+1) at the 400 Hz control tick: the discrete step response is within
    7e-4 of y(t) = 1 - exp(-t/2) (cos(wd t) + sin(wd t)/sqrt(3)), wd = sqrt(3)/2 (Tustin's half
    tick on a step: |y'| <= 0.55 times 1.25 ms), and its DC gain is exactly 1."""
    dt = 1 / 400
    f = DiscreteFilter.from_continuous([1], [1, 1, 1], dt)
    wd = math.sqrt(3) / 2
    worst = 0.0
    for k in range(400 * 30):
        t = k * dt
        y = f.step(1.0)
        yc = 1 - math.exp(-t / 2) * (math.cos(wd * t) + math.sin(wd * t) / math.sqrt(3))
        worst = max(worst, abs(y - yc))
    assert worst < 7e-4
    assert abs(y - 1.0) < 1e-6
    # a filter of another order: (s + 2)/(s^2 + 3s + 2) = 1/(s + 1) -> 1 - exp(-t), whose
    # slope of 1 at t = 0 makes the half tick 1.25e-3
    g = DiscreteFilter.from_continuous([1, 2], [1, 3, 2], dt)
    worst = max(abs(g.step(1.0) - (1 - math.exp(-k * dt))) for k in range(4000))
    assert worst < 1.3e-3
    # biproper: 2 (s + 1)/(s + 1) is a gain of 2 at every tick
    h = DiscreteFilter.from_continuous([2, 2], [1, 1], dt)
    assert all(abs(h.step(x) - 2 * x) < 1e-9 for x in (1.0, -3.0, 0.5))


def test_parse_errors_name_the_field():
    cases = {
        "x:input:1": "CHANNEL:KIND:NUM:DEN",
        "w:input:1:1,1": "channel 'w'",
        "x:gain:1:1,1": "kind 'gain'",
        "x:input:1,0,0:1,1": "improper",
        "x:input:1:1,-1,1": "unstable",
        "x:input:1:1,0,1": "unstable",
        "x:input:inf:1,1": "non-finite",
        "x:input:1:nan,1": "non-finite",
        "x:input:1:0": "DEN is zero",
        "x:input:a:1": "not a comma-separated list",
    }
    for spec, what in cases.items():
        with pytest.raises(ValueError, match=what):
            parse_spec(spec)
    with pytest.raises(ValueError, match="channel x already given"):
        parse_specs(["x:input:1:1,1,1", "x:output:1:1,1"])
    s = parse_spec("theta:additive:0.5:2,1")
    assert (s.index, s.kind, s.dc_gain) == (4, "additive", 0.5)


def test_kinds_act_on_their_signal_and_idle_resets():
    specs = parse_specs(["x:input:1:1,1", "y:output:1:1,1", "z:additive:1:1,1"])
    d = OnboardUncertainty(specs, 1 / 400)
    u = (1.0, 2.0, -2.0, 0.0, 0.0, 0.0)
    y = (0.5, 4.0, -3.0, 0.0, 0.0, 0.0)
    for _ in range(400 * 20):
        d.tick(u, y)
    assert d.input[0] == pytest.approx(1.0, abs=1e-6)  # delta * u_x
    assert d.output[1] == pytest.approx(4.0, abs=1e-6)  # delta * y_y
    assert d.output[2] == pytest.approx(-2.0, abs=1e-6)  # delta * u_z
    assert d.input[1:] == [0.0] * 5 and d.output[0] == 0.0
    d.idle()
    assert not d.active and d.input == [0.0] * 6 and d.output == [0.0] * 6
    d.tick(u, y)  # restarts from a zero state
    assert 0.0 < d.input[0] < 0.01


def test_no_uncertainty_builds_no_filter(tmp_path):
    """Without --uncertainty the vehicle has no delta at all (its control tick steps none)."""
    from sitl.process import SitlVehicle

    v = SitlVehicle(VehicleConfig(1, ["udpin:127.0.0.1:0"], log_dir=None))
    try:
        assert v.delta is None
        assert v.physics.wind is None  # and no wind model: the physics step is the plain one
        assert v.physics.step.__func__ is type(v.physics).step
    finally:
        v.close()


def test_unlike_vehicle_keeps_the_nominal_belief():
    """A heavier airframe (SIM_MASS) is the truth only: the flight software still believes in
    the nominal one unless its own parameters are set."""
    sim, _, veh = split_params({"SIM_MASS": 1.95, "SIM_JXX": 0.04, "SIM_KT": 1.1e-5})
    assert (sim["SIM_MASS"], sim["SIM_JXX"], sim["SIM_KT"]) == (1.95, 0.04, 1.1e-5)
    assert (veh["SMC_MASS"], veh["SMC_JXX"], veh["MIX_KT"]) == (1.5, 0.030, 1.2e-5)
    _, _, told = split_params({"SIM_MASS": 1.95, "SMC_MASS": 1.95})
    assert told["SMC_MASS"] == 1.95


# ------------------------------------------------------------------ spawned, exit early


def _sitl_error(*args: str) -> str:
    argv = [*tiltswarm_argv(), "sitl", "--sysid", "3", "--no-log", "--duration", "0.01", *args]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (args, r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--uncertainty", "q:input:1:1,1"), ("--uncertainty", "channel 'q'", "x, y, z")),
        (("--uncertainty", "x:input:1:1,-1,1"), ("--uncertainty", "unstable")),
        (("--uncertainty", "x:input:1,1,1:1,1"), ("--uncertainty", "improper")),
        (
            ("--uncertainty", "x:input:1:1,1", "--uncertainty", "x:additive:1:1,1"),
            ("channel x already given",),
        ),
        (("--param", "SIM_MASS=120"), ("SIM_MASS", "[0.05, 100.0] kg")),
        (("--param", "SIM_WIND_TURB=11"), ("SIM_WIND_TURB", "[0.0, 10.0] m/s")),
        (("--param", "SENS_POS_NSE=-1"), ("SENS_POS_NSE", "[0.0, 10.0] m")),
        (("--param", "SIM_WIND_SEED=1.5"), ("SIM_WIND_SEED", "whole number")),
        (
            ("--clock", "lockstep", "--param", "SIM_WIND_GUST=3"),
            ("SIM_WIND_SEED", "lockstep", "[1, 2147483647]"),
        ),
    ],
)
def test_bad_vehicle_input_is_one_line_exit_2(args, words):
    line = _sitl_error(*args)
    for w in words:
        assert w in line, line


def test_every_sim_and_sens_parameter_out_of_range_names_its_range():
    """Every declared SIM_ / SENS_ parameter refuses a value above its maximum at start, with
    its name and range (checked on the tables the vehicle builds at start, not one process
    each: a spawn per parameter would take a minute)."""
    from sitl.params import SENS_SPECS, SIM_SPECS
    from tiltswarm.params import ParamError

    for spec in (*SIM_SPECS, *SENS_SPECS):
        with pytest.raises(ParamError) as exc:
            split_params({spec.name: spec.maximum + 1})
        msg = str(exc.value)
        assert spec.name in msg and f"[{spec.minimum}, {spec.maximum}]" in msg, msg
        assert "\n" not in msg


# ------------------------------------------------------------------ lockstep flights


def _fly_hover_offboard(tmp_path, extra: list[str], steps: int = 1600):
    """A lockstep vehicle: arm, take off to 2 m, OFFBOARD at (1, 1, -2) from 6 s to the end
    (32 s); returns the log and the last LOCAL_POSITION_NED the GCS received."""
    udp = free_udp_port()
    argv = [*tiltswarm_argv(), "sitl", "--sysid", "1", "--clock", "lockstep"]
    argv += ["--mavlink", f"udpin:127.0.0.1:{udp}", "--log", str(tmp_path), *extra]

    script = offboard_script(lambda step: (1.0, 1.0, -2.0))
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    try:
        result = run_lockstep_flight(udp, 1, steps, script)
        assert proc.wait(60) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert result["state"].latest["HEARTBEAT"].custom_mode == FlightMode.OFFBOARD
    return read_flight_log(tmp_path / "vehicle1.mcap"), result["state"].latest["LOCAL_POSITION_NED"]


def _settled_true_position(log, last_s: float = 3.0) -> np.ndarray:
    st = log.topic("/vehicle/state")
    t_end = st[-1].time_ns
    pos = [m.data["position_ned_m"] for m in st if m.time_ns >= t_end - last_s * 1e9]
    return np.array(pos)


@pytest.mark.slow
def test_lockstep_delta_doubles_the_dc_gain_where_its_kind_says(tmp_path):
    """delta = 1/(s^2+s+1) (delta(0) = 1) in OFFBOARD at (1, 1, -2): on x's input the vehicle
    goes to north 2; on y's output it stays at east 1 and reports 2; additive on z it stays at
    down -2 and reports -2 + (-2) = -4. Within 5 cm over the last 3 s of 26 s in OFFBOARD."""
    spec = ["x:input:1:1,1,1", "y:output:1:1,1,1", "z:additive:1:1,1,1"]
    extra = [a for s in spec for a in ("--uncertainty", s)]
    log, reported = _fly_hover_offboard(tmp_path, extra)
    pos = _settled_true_position(log)
    assert np.all(np.abs(pos - [2.0, 1.0, -2.0]) < 0.05), pos[[0, -1]]
    assert (reported.x, reported.y, reported.z) == pytest.approx((2.0, 2.0, -4.0), abs=0.05)
    assert log.metadata["uncertainty"] == ";".join(parse_spec(s).text for s in spec)
    unc = log.topic("/vehicle/uncertainty")
    assert not unc[0].data["active"]  # take-off flies the nominal vehicle
    last = unc[-1].data
    assert last["active"]
    assert last["input"][0] == pytest.approx(1.0, abs=0.02)
    assert last["output"][1] == pytest.approx(1.0, abs=0.02)
    assert last["output"][2] == pytest.approx(-2.0, abs=0.02)
    out = log.topic("/vehicle/output")[-1].data  # the log keeps the estimate itself
    assert (out["x_m"], out["y_m"]) == pytest.approx((2.0, 1.0), abs=0.05)


@pytest.mark.slow
def test_lockstep_nominal_vehicle_settles_at_the_setpoint(tmp_path):
    log, reported = _fly_hover_offboard(tmp_path, [])
    pos = _settled_true_position(log)
    assert np.all(np.abs(pos - [1.0, 1.0, -2.0]) < 0.05), pos[[0, -1]]
    assert (reported.x, reported.y, reported.z) == pytest.approx((1.0, 1.0, -2.0), abs=0.05)
    assert "uncertainty" not in log.metadata and "/vehicle/uncertainty" not in log.topics


@pytest.mark.slow
def test_heavier_vehicle_flies_on_the_nominal_belief(tmp_path):
    """SIM_MASS 1.65 kg (1.1 x) with the SMC believing 1.5 kg: it hovers within 5 cm of the
    setpoint, its rotors spinning for the true weight. (The SMC's z integral removes the steady
    offset the boundary layer alone would leave; 0.7 x and 1.3 x: tests/test_smc_integral.py.)"""
    log, _ = _fly_hover_offboard(tmp_path, ["--param", "SIM_MASS=1.65"], steps=900)
    pos = _settled_true_position(log, 2.0)
    assert np.all(np.abs(pos - [1.0, 1.0, -2.0]) < 0.05), pos[[0, -1]]
    assert abs(np.mean(pos[:, 2]) + 2.0) < 0.01  # the z integral takes up the mismatch
    rotors = log.topic("/vehicle/actuators")[-1].data["rotor_speed_rad_s"]
    # hover needs sqrt(1.1) x the nominal rotor speed (639.7 rad/s)
    assert np.mean(rotors) == pytest.approx(639.7 * math.sqrt(1.1), rel=0.02)
