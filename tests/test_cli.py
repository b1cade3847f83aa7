"""The ``tiltswarm`` console script, run as a user would."""

import json
import shutil
import subprocess
import sys

import pytest

from tiltswarm import __version__


def tiltswarm(*args: str, cwd=None) -> subprocess.CompletedProcess:
    exe = shutil.which("tiltswarm")
    cmd = [exe] if exe else [sys.executable, "-m", "tiltswarm"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=300, cwd=cwd)


def test_version_and_help():
    r = tiltswarm("--version")
    assert r.returncode == 0 and __version__ in r.stdout
    r = tiltswarm("--help")
    assert r.returncode == 0 and "demo" in r.stdout
    r = tiltswarm("demo", "spiral", "--help")
    assert r.returncode == 0 and "--duration" in r.stdout


def test_no_subcommand_is_a_usage_error():
    r = tiltswarm()
    assert r.returncode == 2 and "usage" in r.stderr


def test_bad_duration_is_one_line_error():
    r = tiltswarm("demo", "spiral", "--duration", "-3")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--duration" in r.stderr


@pytest.mark.slow
def test_spiral_demo_writes_figures_and_json(tmp_path):
    r = tiltswarm("demo", "spiral", "--out", str(tmp_path), "--duration", "30")
    assert r.returncode == 0, r.stderr
    for name in ("spiral.png", "spiral_attitude.png", "spiral.json"):
        assert (tmp_path / name).stat().st_size > 1000
    assert (tmp_path / "spiral.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((tmp_path / "spiral.json").read_text())
    assert data["metrics"]["position_rms_m"] < 0.05
    assert data["metrics"]["attitude_max_deg"] < 1.0
    assert len(data["series"]["t_s"]) == len(data["series"]["out_north_m"]) > 500
    assert "RMS" in r.stdout


@pytest.mark.slow
def test_boundary_layer_demo(tmp_path):
    r = tiltswarm("demo", "boundary-layer", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr
    data = json.loads((tmp_path / "boundary_layer.json").read_text())
    runs = data["runs"]
    bl, sgn = runs["boundary layer"], runs["sgn"]
    assert bl["tilt_variation_rad_s"] < 1e-2 * sgn["tilt_variation_rad_s"]
    assert (tmp_path / "boundary_layer.png").exists()
