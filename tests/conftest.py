import json
import subprocess
from pathlib import Path

import pytest

from sitl.params import noiseless_sensor_params
from sitl.vehicle import VehicleSim


@pytest.fixture
def hovering():
    """A noiseless vehicle in trimmed hover at 2 m altitude, as a factory of fresh sims."""

    def make(**kw) -> VehicleSim:
        sim = VehicleSim(sensors=noiseless_sensor_params(), **kw)
        sim.hover_at(0.0, 0.0, -2.0)
        return sim

    return make


def up_run(tmp_path: Path, *mission: str) -> tuple[dict, Path]:
    """``tiltswarm up [MISSION] --clock lockstep`` with logs (and figures) in ``tmp_path/logs``:
    (the summary JSON, the log folder). Fails the test if the mission is not completed."""
    from tests.sitl_helpers import tiltswarm_cmd

    log = tmp_path / "logs"
    summary = tmp_path / "summary.json"
    r = subprocess.run(
        [
            *tiltswarm_cmd(),
            "up",
            *mission,
            "--clock",
            "lockstep",
            "--log",
            str(log),
            "--summary-json",
            str(summary),
        ],
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(summary.read_text()), log


@pytest.fixture(scope="session")
def default_up_run(tmp_path_factory) -> tuple[dict, Path]:
    """The built-in mission flown once per test session (``tiltswarm up --clock lockstep``,
    about 30 s): (the summary dict, the log folder with the MCAP logs and ``figures/``).
    Shared by every module that needs a real run; the tests using it are ``slow``."""
    return up_run(tmp_path_factory.mktemp("up-default"))
