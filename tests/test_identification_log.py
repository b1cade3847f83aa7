"""``tiltswarm identify`` on generated flight logs: data chosen by mode and excitation, poor
models refused unless ``--allow-poor``, unexcited channels left out or taken from
``--prior``, bad logs named (issue 12, section 4). No flight: the logs are written here."""

import json
import subprocess
import tomllib

import control
import numpy as np
import pytest

from identification.flight_data import load_flight_data
from identification.subspace import IdentificationError
from tests.sitl_helpers import tiltswarm_cmd
from tiltswarm.flightlog import VEHICLE_TOPICS, FlightLogWriter

DT_S = 0.02
FIELDS = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")
CLOSED_LOOP = 2.0 / (control.tf("s") ** 2 + 2.4 * control.tf("s") + 2.0)  # unit DC gain


def _prbs(n: int, bit: int, seed: int, amp: float) -> np.ndarray:
    bits = np.random.default_rng(seed).choice([-amp, amp], size=n // bit + 1)
    return np.repeat(bits, bit)[:n]


def write_log(path, *, duration_s=60.0, hold_s=2.0, poor_y=False):
    """A vehicle log: HOLD, then OFFBOARD from the first sample moving x and y at once (a PRBS
    setpoint through a second-order closed loop, from a trim and not from rest), z held,
    attitude setpoints jittering by less than the output noise. ``poor_y``: the y output is
    unrelated to its setpoint (a model of it cannot validate)."""
    n = round(duration_s / DT_S)
    t = np.arange(n) * DT_S
    rng = np.random.default_rng(0)
    sys_d = control.c2d(CLOSED_LOOP, DT_S, "zoh")
    sp = {f: np.zeros(n) for f in FIELDS}
    out = {f: np.zeros(n) for f in FIELDS}
    sp["x_m"] = 1.0 + _prbs(n, 60, 1, 0.5)
    sp["y_m"] = -2.0 + _prbs(n, 45, 2, 0.4)
    sp["z_m"][:] = -2.0
    for f in ("x_m", "y_m", "z_m"):
        x0 = sp[f][0] + 0.3  # mid-motion at the start
        resp = control.forced_response(sys_d, t, sp[f] - sp[f][0]).outputs
        free = control.forced_response(sys_d, t, np.zeros(n), X0=[0.0, 0.0]).outputs
        out[f] = sp[f][0] + np.asarray(resp) + free + (x0 - sp[f][0]) * np.exp(-1.2 * t)
        out[f] += rng.normal(scale=0.003, size=n)
    if poor_y:
        walk = np.cumsum(rng.normal(size=n)) * 0.05
        out["y_m"] = -2.0 + walk - np.linspace(0, walk[-1], n) + rng.normal(scale=0.003, size=n)
    for f in ("roll_rad", "pitch_rad", "yaw_rad"):
        sp[f] = rng.normal(scale=0.01, size=n)
        out[f] = rng.normal(scale=0.003, size=n)
    with FlightLogWriter(path, VEHICLE_TOPICS) as w:
        for i in range(n):
            tn = round(float(t[i]) * 1e9)
            mode = "HOLD" if t[i] < hold_s else "OFFBOARD"
            rec = {f: float(sp[f][i]) for f in FIELDS}
            w.write(
                "/vehicle/setpoint",
                tn,
                {**rec, "vel_ned_m_s": [0.0] * 3, "acc_ned_m_s2": [0.0] * 3, "mode": mode},
            )
            rec = {f: float(out[f][i]) for f in FIELDS}
            w.write(
                "/vehicle/output",
                tn,
                {**rec, "vel_ned_m_s": [0.0] * 3, "euler_rate_rad_s": [0.0] * 3},
            )
    return path


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("idlogs")
    return {
        "good": write_log(d / "good.mcap"),
        "poor": write_log(d / "poor.mcap", poor_y=True),
    }


def identify_cli(*args):
    return subprocess.run(
        [*tiltswarm_cmd(), "identify", *map(str, args)], capture_output=True, text=True, timeout=300
    )


def test_channels_are_chosen_by_offboard_and_excitation(logs):
    fd = load_flight_data(logs["good"])
    assert set(fd.records) == {"x", "y"}
    assert set(fd.not_excited) == {"z", "phi", "theta", "psi"}
    assert fd.offboard_s[0] == pytest.approx(2.0, abs=0.03)  # the HOLD part is not used
    for ch in ("phi", "theta", "psi"):  # jitter below the output noise: not an excitation
        assert fd.not_excited[ch].ratio < 3
    assert fd.records["x"].excitation.ratio > 30


@pytest.mark.slow  # several identifications of a whole log: seconds each
def test_a_log_that_moves_every_channel_from_the_start_gives_models(logs, tmp_path):
    model, summary = tmp_path / "MODEL.toml", tmp_path / "m.json"
    r = identify_cli(logs["good"], "--out", model, "--json", summary)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(summary.read_text())
    for ch in ("x", "y"):
        s = doc["channels"][ch]
        assert s["fit_percent"] >= 95.0, (ch, s)
        assert s["is_ni"] and not s["poor"]
        assert s["dc_gain"] == pytest.approx(1.0, abs=0.03)
        assert s["bandwidth_rad_s"] == pytest.approx(control.bandwidth(CLOSED_LOOP), rel=0.1)
    assert doc["not_excited"] == ["z", "phi", "theta", "psi"]
    assert "phi: not excited" in r.stdout and "left out" in r.stdout
    assert set(tomllib.loads(model.read_text())["channels"]) == {"x", "y"}


@pytest.mark.slow  # several identifications of a whole log: seconds each
def test_unexcited_channels_come_from_the_prior_and_are_compared(logs, tmp_path):
    from ground_station.design.gate import builtin_model_path, load_model

    model, summary = tmp_path / "MODEL.toml", tmp_path / "m.json"
    prior = builtin_model_path()
    r = identify_cli(logs["good"], "--out", model, "--json", summary, "--prior", prior)
    assert r.returncode == 0, r.stdout + r.stderr
    chans = tomllib.loads(model.read_text())["channels"]
    assert set(chans) == {"x", "y", "z", "phi", "theta", "psi"}
    assert chans["phi"]["from_prior"] == str(prior) and "from_prior" not in chans["x"]
    assert set(load_model(model)) == set(chans)  # the ground station takes it
    doc = json.loads(summary.read_text())
    assert set(doc["comparison"]) == {"x", "y"}
    c = doc["comparison"]["x"]
    assert c["bandwidth_ratio"] == pytest.approx(c["bandwidth_rad_s"] / c["bandwidth_prior_rad_s"])
    assert doc["channels"]["phi"]["from_prior"] == str(prior)


@pytest.mark.slow  # several identifications of a whole log: seconds each
def test_a_poor_model_is_not_written_unless_allowed(logs, tmp_path):
    model, summary = tmp_path / "MODEL.toml", tmp_path / "m.json"
    r = identify_cli(logs["poor"], "--out", model, "--json", summary)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "below 80 %" in r.stderr and "y" in r.stderr and "--allow-poor" in r.stderr
    assert not model.exists()
    doc = json.loads(summary.read_text())
    assert doc["poor"] == ["y"] and doc["channels"]["y"]["fit_percent"] < 80
    assert any("below 80" in w for w in doc["warnings"]["y"])
    assert "warning:" in r.stdout
    r = identify_cli(logs["poor"], "--out", model, "--allow-poor")
    assert r.returncode == 0, r.stdout + r.stderr
    chans = tomllib.loads(model.read_text())["channels"]
    assert chans["y"]["poor"] and not chans["x"]["poor"]


def test_bad_logs_and_priors_are_named(logs, tmp_path):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(logs["good"].read_bytes()[:3000])
    r = identify_cli(cut)
    assert r.returncode == 2 and "cut.mcap" in r.stderr and "truncated" in r.stderr, r.stderr
    hold = write_log(tmp_path / "hold.mcap", duration_s=10.0, hold_s=20.0)
    with pytest.raises(IdentificationError, match="no OFFBOARD stretch"):
        load_flight_data(hold)
    short = write_log(tmp_path / "short.mcap", duration_s=6.0)
    r = identify_cli(short)
    assert r.returncode == 2 and "short" in r.stderr, r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[channels.phi]\nnum = [1.0]\n")
    r = identify_cli(logs["good"], "--out", tmp_path / "M.toml", "--prior", bad)
    assert r.returncode == 2 and "channels.phi has no num / den" in r.stderr
    r = identify_cli(logs["good"], "--initial-condition", "zero")
    assert r.returncode == 2 and "--initial-condition" in r.stderr
