import json
import os
import subprocess
from pathlib import Path

# before numpy loads, here and in every process a test starts: the suite's matrices are tall
# and thin (a record's samples by a few dozen columns), where OpenBLAS's threads gain little on
# an idle machine and, on the shared 2-core machine the suite runs on, spin against the other
# processes - a QR of 6000 x 36 then takes 0.3-1.5 s instead of 0.02 s (the vehicle processes
# already set it, sitl/commands.py)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest

from sitl.params import noiseless_sensor_params
from sitl.vehicle import VehicleSim


def pytest_sessionstart(session) -> None:
    """The flight kernels compiled (a clean clone's first run: 15-40 s) or loaded once, before
    any test starts a vehicle process: a test's deadline is for what it checks, not for the
    compiler (``python -m sitl.warm``, as ``tiltswarm up`` does it)."""
    import sys

    subprocess.run([sys.executable, "-m", "sitl.warm"], check=False)


@pytest.fixture
def hovering():
    """A noiseless vehicle in trimmed hover at 2 m altitude, as a factory of fresh sims."""

    def make(**kw) -> VehicleSim:
        sim = VehicleSim(sensors=noiseless_sensor_params(), **kw)
        sim.hover_at(0.0, 0.0, -2.0)
        return sim

    return make


def up_cmd(*args: str) -> list[str]:
    """``tiltswarm up ARGS --clock lockstep`` (the rest of the command line follows)."""
    from tests.sitl_helpers import tiltswarm_cmd

    return [*tiltswarm_cmd(), "up", *args, "--clock", "lockstep"]


def up_start(tmp_path: Path, *args: str) -> tuple[subprocess.Popen, Path]:
    """Start ``tiltswarm up ARGS --clock lockstep`` with logs in ``tmp_path/logs`` and return
    at once: (the process, ``tmp_path``), for :func:`up_wait`. Runs started together share
    the machine; lockstep flights are the same whatever the load."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(
        [
            *up_cmd(*args),
            *("--log", str(tmp_path / "logs"), "--summary-json", str(tmp_path / "summary.json")),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, tmp_path


def up_wait(started: tuple[subprocess.Popen, Path]) -> tuple[dict, Path, str]:
    """The end of a run :func:`up_start` began: as :func:`up_out`."""
    proc, tmp_path = started
    try:
        out, err = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise
    assert proc.returncode == 0, out[-3000:] + err[-3000:]
    (tmp_path / "stdout.txt").write_text(out)  # what a pipe gets (tests read it)
    return json.loads((tmp_path / "summary.json").read_text()), tmp_path / "logs", out


def up_out(tmp_path: Path, *args: str) -> tuple[dict, Path, str]:
    """``tiltswarm up ARGS --clock lockstep`` with logs in ``tmp_path/logs``: (the summary JSON,
    the log folder, what it printed). Fails the test if ``up`` fails."""
    return up_wait(up_start(tmp_path, *args))


def up_run(tmp_path: Path, *mission: str) -> tuple[dict, Path]:
    """:func:`up_out` with figures (in ``LOG/figures``), without the printout."""
    summary, log, _ = up_out(tmp_path, *mission)
    return summary, log


def phase(summary: dict, name: str) -> dict:
    return next(p for p in summary["phases"] if p["name"] == name)


def settled(p: dict, tolerance_m: float = 0.05) -> None:
    """The phase settled before its end, every agent within ``tolerance_m`` after."""
    assert p["settle_s"] is not None, p
    assert p["t_start_s"] + p["settle_s"] < p["t_end_s"], p
    assert p["err_max_m"] <= tolerance_m, p


@pytest.fixture(scope="session")
def default_up_run(tmp_path_factory) -> tuple[dict, Path]:
    """The built-in mission flown once per test session (``tiltswarm up --clock lockstep``,
    about 30 s): (the summary dict, the log folder with the MCAP logs and ``figures/``).
    Shared by every module that needs a real run; the tests using it are ``slow``."""
    return up_run(tmp_path_factory.mktemp("up-default"))


@pytest.fixture(scope="module")
def mission_design():
    """The built-in mission and its design."""
    from ground_station.design.gate import design
    from ground_station.mission import default_mission

    m = default_mission()
    return m, design(m)
