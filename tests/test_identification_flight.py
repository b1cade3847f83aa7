"""An excitation flight on a real ``tiltswarm sitl`` and ``tiltswarm identify`` on its log."""

import json
import subprocess
import tomllib

import numpy as np
import pytest

from identification.flight_data import load_flight_data
from identification.subspace import IdentificationError
from tests.sitl_helpers import tiltswarm_cmd
from tiltswarm.flightlog import VEHICLE_TOPICS, FlightLogWriter

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("excite")
    r = subprocess.run(
        [*tiltswarm_cmd(), "excite", "--start-sitl", "--log", str(d), "--clock", "speedup:20"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert "exciting psi (6/6)" in r.stdout and "landed" in r.stdout
    return d / "vehicle1.mcap"


def test_excitation_flight_gives_six_ni_models(flight_log, tmp_path):
    model = tmp_path / "MODEL.toml"
    summary = tmp_path / "model.json"
    r = subprocess.run(
        [
            *tiltswarm_cmd(),
            "identify",
            str(flight_log),
            "--out",
            str(model),
            "--json",
            str(summary),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    doc = json.loads(summary.read_text())
    assert set(doc["channels"]) == {"x", "y", "z", "phi", "theta", "psi"}
    for ch, s in doc["channels"].items():
        assert s["is_ni"], ch
        assert s["fit_percent"] >= 90.0, (ch, s["fit_percent"])
        for key in (
            "order",
            "laguerre_pole",
            "fit_percent_unconstrained",
            "num",
            "den",
            "singular_values",
        ):
            assert key in s
        assert all(re < 0 for re, _ in s["poles"])
        dc = s["num"][-1] / s["den"][-1]
        assert 0.9 < dc < 1.1, (ch, dc)  # the SMC closed loop has unit DC gain
    toml = tomllib.loads(model.read_text())
    A = np.array(toml["channels"]["x"]["A"])
    P = np.array(toml["channels"]["x"]["certificate_P"])
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.linalg.eigvalsh(A @ P + P @ A.T).max() <= 1e-6 * np.abs(A).max() * np.abs(P).max()
    for name in ("identified_bode.png", "identified_validation.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"


def test_truncated_log_is_used_as_far_as_it_goes(flight_log, tmp_path):
    data = flight_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    fd = load_flight_data(cut)
    assert not fd.complete and fd.problem
    assert 0 < len(fd.records) < 6  # the later channels were lost with the tail


def test_log_without_the_topics_is_refused(tmp_path):
    p = tmp_path / "empty.mcap"
    with FlightLogWriter(p, VEHICLE_TOPICS) as w:
        w.write(
            "/vehicle/battery",
            0,
            {"voltage_v": 16.0, "current_a": 1.0, "remaining_pct": 99.0, "consumed_mah": 1.0},
        )
    with pytest.raises(IdentificationError, match="/vehicle/setpoint"):
        load_flight_data(p)
    r = subprocess.run(
        [*tiltswarm_cmd(), "identify", str(p)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 2 and "/vehicle/setpoint" in r.stderr
