"""``tiltswarm identify`` on the built-in mission's vehicle logs: a formation flight, every
channel moving at once from the first OFFBOARD sample (issue 12, section 4). The positions move
in every log; roll and pitch move where the tilted triangle tilts the agent (agent 4 is lost
before it; the pattern gives agents 2 and 5 no roll); yaw never moves."""

import json
import subprocess
import tomllib
import warnings

import pytest

from identification.from_log import identify_log
from tests.sitl_helpers import tiltswarm_cmd

pytestmark = pytest.mark.slow


def test_every_vehicle_log_gives_position_models(default_up_run):
    _, log = default_up_run
    paths = sorted(log.glob("vehicle*.mcap"))
    assert len(paths) == 6
    attitude_models = 0
    for p in paths:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data, results = identify_log(p)
        assert {"x", "y", "z"} <= set(results), p.name
        assert "psi" in data.not_excited, p.name
        assert set(results) | set(data.not_excited) == {"x", "y", "z", "phi", "theta", "psi"}
        attitude_models += len({"phi", "theta"} & set(results))
        for ch, r in results.items():
            s = r["summary"]
            assert s["fit_percent"] >= 85.0, (p.name, ch, s["fit_percent"])
            assert s["is_ni"] and not s["poor"], (p.name, ch)
            assert s["dc_gain"] == pytest.approx(1.0, abs=0.05), (p.name, ch)
    assert attitude_models >= 4  # the tilted triangle's roll and pitch, identified as NI


def test_identify_command_on_a_formation_log(default_up_run, tmp_path):
    _, log = default_up_run
    model, summary = tmp_path / "MODEL.toml", tmp_path / "m.json"
    cmd = [*tiltswarm_cmd(), "identify", str(log / "vehicle2.mcap"), "--out", str(model)]
    r = subprocess.run(
        [*cmd, "--json", str(summary)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "psi: not excited" in r.stdout
    channels = set(tomllib.loads(model.read_text())["channels"])
    assert {"x", "y", "z"} <= channels and "psi" not in channels
    doc = json.loads(summary.read_text())
    assert all(doc["channels"][c]["fit_percent"] >= 85.0 for c in channels)
